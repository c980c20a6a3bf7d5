"""Typed errors of :mod:`vlapro_envs.wrappers`: a bad argument, an env whose spaces do not fit, an info that breaks the contract.

Each is a :class:`WrapperError` (a :class:`~vlapro_envs.errors.VLAProError`) and keeps the builtin
bases its callers expect: an argument of the wrong type or value is a ``TypeError`` and a
``ValueError``; an observation or action space that does not fit the wrapper or the model is a
``ValueError`` and, where the space is of the wrong kind, a ``TypeError``; an ``info`` without a
usable ``'instruction'`` is a ``KeyError`` and a ``TypeError``. Wrappers also raise the errors of
the floors below where those name the failure: :class:`~vlapro_envs.memory.EmbeddingError` for an
embedder of the wrong dimension, :class:`~vlapro_envs.env.ActionError` for an action of the wrong
shape, :class:`~vlapro_envs.memory.EmptyBankError` and :class:`~vlapro_envs.memory.FusionError`.
"""

from __future__ import annotations

from vlapro_envs.errors import VLAProError

__all__ = ["WrapperError", "WrapperArgumentError", "SpaceMismatchError", "InfoContractError"]


class WrapperError(VLAProError):
    """Root of the errors the wrappers raise themselves."""


class WrapperArgumentError(WrapperError, TypeError, ValueError):
    """A wrapper was given an argument it cannot use (wrong type, or a value out of range); a ``TypeError`` and a ``ValueError``."""


class SpaceMismatchError(WrapperError, ValueError, TypeError):
    """The wrapped env's observation or action space (or frame size) does not fit the wrapper or the model."""


class InfoContractError(WrapperError, KeyError, TypeError):
    """The wrapped env's ``info`` breaks the suite's contract (no ``'instruction'``, or not a non-empty string)."""

    __str__ = Exception.__str__  # KeyError's str() would quote the whole message
