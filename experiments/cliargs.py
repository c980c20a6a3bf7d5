"""``argparse`` value types for the ``vlapro`` flags: each refusal names what is wrong and what is allowed.

argparse prefixes the flag (``argument --seeds: ...``), so ``--seeds a,b`` reads
``argument --seeds: 'a' is not an int (a comma-separated list of ints >= 0, e.g. 0,1,2)``.

Example:
    >>> int_list("0, 1,2")
    (0, 1, 2)
    >>> nonneg_int("-1")
    Traceback (most recent call last):
    ...
    vlapro_envs.experiments.cliargs.FlagValueError: -1 is not an int >= 0
"""

from __future__ import annotations

import argparse
import math

from vlapro_envs.errors import VLAProError, short_repr

__all__ = ["FlagValueError", "int_list", "name_list", "nonneg_int", "pos_int", "pos_float"]


class FlagValueError(VLAProError, argparse.ArgumentTypeError):
    """A flag's text that is not of its type; argparse shows the message after ``argument --flag:``."""


def _int(text: str, low: int, what: str) -> int:
    try:
        v = int(text.strip())
    except ValueError:
        raise FlagValueError(f"{short_repr(text)} is not an int ({what})") from None
    if v < low:
        raise FlagValueError(f"{v} is not an int >= {low}")
    return v


def nonneg_int(text: str) -> int:
    """An int >= 0 (a seed)."""
    return _int(text, 0, "an int >= 0")


def pos_int(text: str) -> int:
    """An int >= 1 (a count)."""
    return _int(text, 1, "an int >= 1")


def pos_float(text: str) -> float:
    """A finite number > 0 (a learning rate)."""
    try:
        v = float(text)
    except ValueError:
        raise FlagValueError(f"{short_repr(text)} is not a number (a finite number > 0)") from None
    if not math.isfinite(v) or v <= 0:
        raise FlagValueError(f"{short_repr(text)} is not a finite number > 0")
    return v


def int_list(text: str) -> tuple[int, ...]:
    """A non-empty comma-separated list of ints >= 0 (``0,1,2``)."""
    parts = [p for p in text.split(",") if p.strip()]
    if not parts:
        raise FlagValueError("is empty (a comma-separated list of ints >= 0, e.g. 0,1,2)")
    return tuple(_int(p, 0, "a comma-separated list of ints >= 0, e.g. 0,1,2") for p in parts)


def name_list(text: str) -> tuple[str, ...]:
    """A non-empty comma-separated list of names (``pick-place,push``)."""
    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    if not parts:
        raise FlagValueError("is empty (a comma-separated list of names)")
    return parts
