"""Run from a source checkout, ``vlapro_envs.memory`` / ``.policies`` / ``.wrappers`` resolve to the top-level folders.

The wheel installs the repository's fixed top-level folders ``memory/``, ``policies/`` and
``wrappers/`` under this package (pyproject's ``package-dir``). When Python imports
``vlapro_envs`` from the checkout itself instead (``python -m pytest`` run at the repository
root puts the root first on ``sys.path``, before site-packages), those three subpackages would be
missing; this finder maps exactly those names to the folders beside ``vlapro_envs/``, and only
in a checkout (``pyproject.toml`` and ``memory/schema.py`` next to the package). An installed
package never uses it.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
from pathlib import Path

SUBPACKAGES = ("memory", "policies", "wrappers")


class _SourceLayout(importlib.abc.MetaPathFinder):
    def __init__(self, root: Path) -> None:
        self.root = root

    def find_spec(self, fullname, path, target=None):  # noqa: ANN001
        pkg, dot, name = fullname.partition(".")
        if pkg != "vlapro_envs" or name not in SUBPACKAGES:
            return None
        folder = self.root / name
        return importlib.util.spec_from_file_location(fullname, folder / "__init__.py",
                                                      submodule_search_locations=[str(folder)])


def install(package_dir: Path) -> None:
    """Add the finder if ``package_dir`` (the ``vlapro_envs`` folder) sits in a source checkout."""
    root = package_dir.parent
    if (package_dir / "memory").exists() or not ((root / "pyproject.toml").is_file() and (root / "memory" / "schema.py").is_file()):
        return
    if not any(isinstance(f, _SourceLayout) for f in sys.meta_path):
        sys.meta_path.append(_SourceLayout(root))
