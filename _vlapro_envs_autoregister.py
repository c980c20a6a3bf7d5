"""Registers the ``VLAPro/...`` ids the first time ``gymnasium`` is imported (stdlib only).

Gymnasium 1.x no longer loads entry-point plugins, so the wheel (and the editable wheel of
``pip install -e .``, see setup.py) ships ``vlapro_envs_autoregister.pth``, which imports this
module at interpreter start; so do SubprocVecEnv and AsyncVectorEnv workers. It costs one
entry on ``sys.meta_path``: nothing is imported until a program imports ``gymnasium`` itself,
and then only the JSON catalog is read. Set ``VLAPRO_ENVS_NO_AUTOREGISTER=1`` to turn it off.

This is the project's one import hook, and it renames nothing: every module resolves by its path
(see docs/architecture.md, "Imports").
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import sys


class _AfterGymnasium(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path, target=None):  # noqa: ANN001
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)  # one shot; also lets the real finders resolve it
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_register(module):  # noqa: ANN001
            exec_module(module)
            if "vlapro_envs" in sys.modules:
                return  # `import vlapro_envs` pulled gymnasium in; the package registers itself
            try:
                from vlapro_envs.registration import register_envs

                register_envs()
            except Exception as exc:  # never break `import gymnasium` for the user
                import warnings

                warnings.warn(f"vlapro_envs could not register its envs: {exc!r}", stacklevel=2)

        spec.loader.exec_module = exec_then_register
        return spec


def install() -> None:
    if os.environ.get("VLAPRO_ENVS_NO_AUTOREGISTER") or "gymnasium" in sys.modules:
        return
    if not any(isinstance(f, _AfterGymnasium) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())


install()
