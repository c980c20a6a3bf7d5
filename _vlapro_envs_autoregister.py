"""Registers the ``VLAPro/...`` ids the first time ``gymnasium`` is imported; keeps the old import names (stdlib only).

Gymnasium 1.x no longer loads entry-point plugins, so the wheel (and the editable wheel of
``pip install -e .``, see setup.py) ships ``vlapro_envs_autoregister.pth``, which imports this
module at interpreter start; so do SubprocVecEnv and AsyncVectorEnv workers. It costs one
entry on ``sys.meta_path``: nothing is imported until a program imports ``gymnasium`` itself,
and then only the JSON catalog is read. Set ``VLAPRO_ENVS_NO_AUTOREGISTER=1`` to turn it off.

It also keeps, for one release, the old top-level names ``memory``, ``policies`` and ``wrappers``
(now ``vlapro_envs.memory`` and so on) with a ``DeprecationWarning``. That finder sits at the
*end* of ``sys.meta_path``: it answers only when nothing else provides the name, so a user's own
``memory.py`` beside their script wins and breaks nothing of ours.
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


OLD_NAMES = ("memory", "policies", "wrappers")


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, target: str) -> None:
        self.target = target

    def create_module(self, spec):  # noqa: ANN001
        import importlib
        import warnings

        if "." not in spec.name:
            warnings.warn(f"`import {spec.name}` is deprecated and goes away in the next release; "
                          f"use `import {self.target}`", DeprecationWarning, stacklevel=3)
        return importlib.import_module(self.target)

    def exec_module(self, module) -> None:  # noqa: ANN001
        pass


class _OldNames(importlib.abc.MetaPathFinder):
    """``memory[.x]`` -> ``vlapro_envs.memory[.x]`` (and policies, wrappers) when nothing else has the name.

    Two instances: the last finder answers for the top-level name (so anything else on
    ``sys.path`` wins); the first answers for submodules, only once the top-level name is our
    alias (else Python would load a second copy of ``vlapro_envs/memory/schema.py`` as
    ``memory.schema``).
    """

    def __init__(self, submodules: bool) -> None:
        self.submodules = submodules

    def find_spec(self, fullname, path, target=None):  # noqa: ANN001
        top, dot, _ = fullname.partition(".")
        if top not in OLD_NAMES or bool(dot) != self.submodules:
            return None
        if dot and sys.modules.get(top) is not sys.modules.get("vlapro_envs." + top):
            return None  # `memory` is the user's own module, not our alias
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader("vlapro_envs." + fullname), is_package=not dot)


def install() -> None:
    if not any(isinstance(f, _OldNames) for f in sys.meta_path):
        sys.meta_path.insert(0, _OldNames(submodules=True))
        sys.meta_path.append(_OldNames(submodules=False))
    if os.environ.get("VLAPRO_ENVS_NO_AUTOREGISTER") or "gymnasium" in sys.modules:
        return
    if not any(isinstance(f, _AfterGymnasium) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())


install()
