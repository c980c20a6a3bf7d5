"""The errors the torch policies raise for a bad argument or a call out of order (all under ``VLAProError``).

A configuration field with a bad value raises :class:`vlapro_envs.errors.ConfigError` (read through
:func:`vlapro_envs.config.from_dict`); a checkpoint, :class:`vlapro_envs.checkpoint.CheckpointError`.
What is left is a bad argument to a model's method (a tensor of the wrong shape, an object of the
wrong type): :class:`PolicyInputError`, both a ``TypeError`` and a ``ValueError`` so that either
``except`` of the builtin it replaces keeps working; a method called before the one it needs:
:class:`PolicyStateError`; a model variant that a fast path does not cover: :class:`UnsupportedModelError`.
"""

from __future__ import annotations

from vlapro_envs.errors import VLAProError

__all__ = ["PolicyInputError", "PolicyStateError", "UnsupportedModelError"]


class PolicyInputError(VLAProError, TypeError, ValueError):
    """A bad argument to a policy or model (its type, shape or value); the message says what is allowed."""


class PolicyStateError(VLAProError, RuntimeError):
    """A policy used out of order (e.g. a per-step call before the per-episode one)."""


class UnsupportedModelError(VLAProError, NotImplementedError):
    """A model variant that an optional fast path does not implement; the message names the path to use."""
