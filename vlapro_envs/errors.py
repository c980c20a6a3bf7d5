"""The project's one error root, one configuration error, shared validators and a bounded formatter.

Every error vlapro-envs raises derives from :class:`VLAProError`, so ``except VLAProError``
catches all of them (each also keeps the builtin base its callers expect: ``ValueError``,
``TypeError``, ``FileExistsError``...). A bad field of a configuration dataclass raises
:class:`ConfigError` with ``field``, ``value`` and ``why``. Messages stay short: a value is shown
through :func:`short_repr`, elided past a few hundred characters, so a 5 MB string gives a
one-line error. The errors that several floors raise live here too: :class:`ArtifactFormatError`
and the one :class:`UnknownTaskError` (a :class:`CatalogError`; the catalog, the memory bank and
the bimanual catalog all raise it). This module imports only the standard library; every floor
may import it.

Example:
    >>> try:
    ...     check_int("PolicyConfig.horizon", 0, low=1)
    ... except ConfigError as e:
    ...     print(e)
    PolicyConfig.horizon must be an int >= 1; got 0
    >>> short_repr("x" * 1000, limit=20)
    "'xxxxxxx...xxxxxxxx'"
"""

from __future__ import annotations

import math
import numbers
from typing import Any, Iterable

__all__ = [
    "VLAProError",
    "ConfigError",
    "ArtifactFormatError",
    "ImportNameError",
    "CatalogError",
    "UnknownTaskError",
    "short_repr",
    "check_int",
    "check_number",
    "check_bool",
    "check_choice",
    "check_seeds",
    "check_import_name",
]

REPR_LIMIT = 200
"""Characters of a value shown in an error message before it is elided."""


class VLAProError(Exception):
    """Root of every error vlapro-envs raises."""


class ImportNameError(VLAProError, ImportError):
    """A floor of the package imported under a name other than its installed one (``import memory``)."""


def check_import_name(name: str, floor: str) -> None:
    """Refuse a top-level folder imported as ``floor`` instead of ``vlapro_envs.<floor>`` (from the checkout's root)."""
    if name != f"vlapro_envs.{floor}":
        raise ImportNameError(f"this folder is the package vlapro_envs.{floor}; `import vlapro_envs.{floor}` "
                              f"instead of `import {name}`")


class ArtifactFormatError(VLAProError, ValueError):
    """A saved artifact (a JSON file, a safetensors file, a folder of them) is missing, malformed or unsafe to read."""


class CatalogError(VLAProError, ValueError):
    """The catalog data breaks one of its rules (names the task and the rule); :mod:`vlapro_envs.catalog` re-exports it."""


class UnknownTaskError(CatalogError, KeyError):
    """A task name (or env id) that is not held where it was looked up; a ``KeyError`` and a ``ValueError``.

    The project's one unknown-task error, here in the core so every floor raises the same class:
    the catalog (``vlapro_envs.catalog.UnknownTaskError``), a memory bank and a fused-LoRA handle
    (``vlapro_envs.memory.UnknownTaskError``) and, through its subclass
    :class:`~vlapro_envs.bimanual.UnknownBimanualTaskError`, the bimanual catalog.
    """

    __str__ = Exception.__str__  # KeyError's str() would quote the whole message


def short_repr(value: Any, limit: int = REPR_LIMIT) -> str:
    """``repr(value)``, cut to about ``limit`` characters; never raises.

    Containers are not walked past ``limit`` (reprlib-style), so a deeply nested or huge value
    costs little to describe.
    """
    import reprlib

    r = reprlib.Repr()
    r.maxstring = r.maxother = max(8, limit)
    r.maxlist = r.maxtuple = r.maxdict = r.maxset = r.maxfrozenset = r.maxdeque = r.maxarray = 8
    r.maxlevel = 3
    try:
        s = r.repr(value)
    except Exception:  # a broken __repr__ must not hide the real error
        s = f"<{type(value).__name__} object>"
    if len(s) > limit:
        s = f"{s[: max(1, limit // 2 - 1)]}...({len(s)} chars)"
    return s


class ConfigError(VLAProError, ValueError):
    """A configuration field (or argument) with a value that cannot be used.

    ``field`` names it (``"PolicyConfig.horizon"``, ``"--seeds"``), ``value`` holds what came and
    ``why`` says what is allowed.
    """

    def __init__(self, field: str, value: Any, why: str) -> None:
        self.field = field
        self.value = value
        self.why = why
        super().__init__(f"{field} {why}; got {short_repr(value)}")

    def __reduce__(self):  # picklable across process pools (the default replays args=(message,))
        return (type(self), (self.field, self.value, self.why))


def check_int(field: str, value: Any, *, low: int | None = None, high: int | None = None,
              error: type[ConfigError] = ConfigError) -> int:
    """``value`` as an ``int`` if it is one (not a bool) within ``[low, high]``; else ``error``."""
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool) and not _is_numpy_bool(value)
    if ok:
        v = int(value)
        ok = (low is None or v >= low) and (high is None or v <= high)
    if not ok:
        raise error(field, value, f"must be an int{_bounds(low, high)}")
    return v


def check_number(field: str, value: Any, *, low: float | None = None, high: float | None = None,
                 low_open: bool = False, error: type[ConfigError] = ConfigError) -> float:
    """``value`` as a finite ``float`` within bounds (``low_open``: strictly above ``low``); else ``error``."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and not _is_numpy_bool(value)
    v = float(value) if ok else math.nan
    ok = ok and math.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v <= high
    if not ok:
        lo = "" if low is None else (f" > {low}" if low_open else f" >= {low}")
        hi = "" if high is None else f" <= {high}"
        raise error(field, value, f"must be a finite number{lo}{' and' if lo and hi else ''}{hi}")
    return v


def check_bool(field: str, value: Any, *, error: type[ConfigError] = ConfigError) -> bool:
    """``value`` if it is a ``bool`` (or numpy bool); strings such as ``'no'`` are refused."""
    if isinstance(value, bool) or _is_numpy_bool(value):
        return bool(value)
    raise error(field, value, "must be True or False")


def check_choice(field: str, value: Any, allowed: Iterable[Any], *, error: type[ConfigError] = ConfigError) -> Any:
    """``value`` if it is one of ``allowed`` (compared by equality, hashable values); else ``error``."""
    allowed = tuple(allowed)
    try:
        ok = value in allowed
    except TypeError:
        ok = False
    if not ok or type(value) is bool and not any(type(a) is bool for a in allowed):
        shown = ", ".join(repr(a) for a in allowed[:20]) + (", ..." if len(allowed) > 20 else "")
        raise error(field, value, f"must be one of {shown}")
    return value


def check_seeds(field: str, value: Any, *, error: type[ConfigError] = ConfigError) -> tuple[int, ...]:
    """A non-empty sequence of ints >= 0 (not a string, not bools) as a tuple."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise error(field, value, "must be a non-empty list of ints >= 0")
    out = tuple(value)
    if not out:
        raise error(field, value, "must be a non-empty list of ints >= 0")
    for v in out:
        check_int(field, v, low=0, error=error)
    return tuple(int(v) for v in out)


def _is_numpy_bool(value: Any) -> bool:
    return type(value).__name__ == "bool_" and type(value).__module__ == "numpy"


def _bounds(low: int | None, high: int | None) -> str:
    if low is not None and high is not None:
        return f" in [{low}, {high}]"
    if low is not None:
        return f" >= {low}"
    if high is not None:
        return f" <= {high}"
    return ""
