"""The one rule that reads a configuration dataclass from a mapping (JSON, a checkpoint, a CLI dict).

:func:`from_dict` is the whole rule, written once for every config dataclass of the project:
the data must be a mapping; a key that is not a field raises :class:`~vlapro_envs.errors.ConfigError`
naming the unknown keys and the allowed ones; a required field that is absent raises the same;
the dataclass is then built from the keys, and each field is validated by the dataclass's own
``__post_init__`` (which raises :class:`~vlapro_envs.errors.ConfigError` for a bad value). A
config class exposes it as ``Cls.from_dict(d)``, a classmethod that delegates here, and may
convert its own JSON forms first (``convert``: e.g. a nested config's dict, a list back to a tuple).
This module imports only the standard library and :mod:`vlapro_envs.errors`.

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Demo:
    ...     horizon: int = 8
    >>> from_dict(Demo, {"horizon": 4})
    Demo(horizon=4)
    >>> try:
    ...     from_dict(Demo, {"horizn": 4})
    ... except ConfigError as e:
    ...     print(e)
    Demo has unknown keys ['horizn'] (allowed: ['horizon']); got ['horizn']
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, TypeVar

from vlapro_envs.errors import ConfigError

__all__ = ["ConfigTypeError", "from_dict"]

T = TypeVar("T")


class ConfigTypeError(ConfigError, TypeError):
    """A configuration given as something other than a mapping (a ``ConfigError`` and a ``TypeError``)."""


def from_dict(cls: type[T], data: Any, *, convert: Mapping[str, Callable[[Any], Any]] | None = None) -> T:
    """``cls(**data)`` for a config dataclass ``cls``, after checking the keys (the project's one rule).

    ``convert`` maps a field name to a function applied to its value when present (JSON forms:
    a nested config's dict, a list that the dataclass holds as a tuple). Unknown keys and missing
    required fields raise :class:`ConfigError`; a non-mapping raises :class:`ConfigTypeError`; the
    values are validated by ``cls.__post_init__``.
    """
    name = cls.__name__
    if not dataclasses.is_dataclass(cls) or not isinstance(cls, type):
        raise ConfigTypeError("from_dict", cls, "takes a dataclass type")
    if not isinstance(data, Mapping):
        raise ConfigTypeError(name, type(data).__name__, "must be read from a mapping (a JSON object)")
    init = [f for f in dataclasses.fields(cls) if f.init]
    allowed = sorted(f.name for f in init)
    unknown = sorted(str(k) for k in data if k not in allowed)
    if unknown:
        raise ConfigError(name, unknown, f"has unknown keys {unknown} (allowed: {allowed})")
    missing = sorted(f.name for f in init if f.name not in data and f.default is dataclasses.MISSING
                     and f.default_factory is dataclasses.MISSING)
    if missing:
        raise ConfigError(name, missing, f"lacks the required keys {missing} (allowed: {allowed})")
    kw = dict(data)
    for key, fn in (convert or {}).items():
        if key in kw:
            kw[key] = fn(kw[key])
    return cls(**kw)
