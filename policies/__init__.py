"""Torch policies and the data they train on; importing the package loads numpy only.

So far: :mod:`policies.data`, fixed-length training windows (action chunks) read from Minari
demonstration datasets (``minari`` and ``torch`` load on first use).
"""

from .data import DemoWindows, load_minari_episodes, make_windows

__all__ = ["DemoWindows", "load_minari_episodes", "make_windows"]
