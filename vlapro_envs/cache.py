"""The one cache folder of vlapro-envs: ``$VLAPRO_CACHE``, else ``$XDG_CACHE_HOME/vlapro-envs``, else ``~/.cache/vlapro-envs``.

Everything vlapro-envs keeps between runs that it can rebuild (today: the native phase-step
kernel, ``native/phase_step-<key>/``) lives under :func:`cache_dir`, in a sub-folder named by a
key of everything that makes a build safe to reuse (:func:`build_key`), so a build made for
another CPU, compiler flags, torch or source is never loaded. Deleting the folder is always
safe. Nothing here reads or sets any other environment variable. Standard library only.

Example:
    >>> import os
    >>> os.environ["VLAPRO_CACHE"] = "/some/where"
    >>> str(cache_dir("native"))
    '/some/where/native'
    >>> del os.environ["VLAPRO_CACHE"]
    >>> len(build_key(b"source", ["-O3"]))
    16
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from pathlib import Path
from typing import Iterable

__all__ = ["CACHE_ENV", "cache_dir", "cpu_features", "build_key"]

CACHE_ENV = "VLAPRO_CACHE"
"""The environment variable that moves the cache folder."""


def cache_dir(*parts: str) -> Path:
    """``<cache root>/<parts...>`` (not created): ``$VLAPRO_CACHE``, ``$XDG_CACHE_HOME/vlapro-envs`` or ``~/.cache/vlapro-envs``."""
    root = os.environ.get(CACHE_ENV)
    if root:
        base = Path(root).expanduser()
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "vlapro-envs"
    return base.joinpath(*parts)


def cpu_features() -> str:
    """What the CPU can run, as text: the ISA flags of ``/proc/cpuinfo`` on Linux, else the
    platform's description. Two machines with the same text run the same ``-march=native`` code."""
    flags = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):  # x86 / arm
                    flags = " ".join(sorted(set(line.split(":", 1)[1].split())))
                    break
    except OSError:
        pass
    return f"{platform.machine()}|{platform.system()}|{platform.processor()}|{flags}"


def build_key(source: bytes, flags: Iterable[str], *extra: str) -> str:
    """16 hex digits of sha256 over the source, the compiler flags, the CPU's features, the
    Python ABI and ``extra`` (e.g. the torch version): equal keys mean a build can be reused."""
    h = hashlib.sha256()
    for part in (source, " ".join(flags).encode(), cpu_features().encode(),
                 f"{sys.implementation.cache_tag}|{sys.version_info[:2]}".encode(), *(e.encode() for e in extra)):
        h.update(len(part).to_bytes(8, "little"))
        h.update(part)
    return h.hexdigest()[:16]
