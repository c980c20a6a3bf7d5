"""MuJoCo's warnings to the ``vlapro_envs.mujoco`` logger instead of ``MUJOCO_LOG.TXT`` in the cwd.

MuJoCo's default warning handler prints the warning and appends it to ``MUJOCO_LOG.TXT`` in the
current working directory (e.g. "Nan, Inf or huge value in QACC ... The simulation is
unstable"). Every call of the suite into MuJoCo (env construction, ``reset``, ``step``) runs
inside :class:`mujoco_warnings_to_logging`, which installs a handler that logs the warning on
the ``vlapro_envs.mujoco`` logger at WARNING level and restores MuJoCo's default on exit
(0.5 us a call). A handler the user installed with ``mujoco.set_mju_user_warning`` is left
alone: their choice wins. Nothing process-wide is changed outside the ``with`` block.

Example:
    >>> import mujoco
    >>> with mujoco_warnings_to_logging():
    ...     mujoco.get_mju_user_warning() is not None
    True
    >>> mujoco.get_mju_user_warning() is None
    True
"""

from __future__ import annotations

import logging

import mujoco

__all__ = ["mujoco_warnings_to_logging", "LOGGER_NAME"]

LOGGER_NAME = "vlapro_envs.mujoco"
_LOG = logging.getLogger(LOGGER_NAME)


def _log_warning(message: str) -> None:
    _LOG.warning("MuJoCo: %s", str(message).strip())


class mujoco_warnings_to_logging:
    """Context manager: MuJoCo warnings raised inside go to the ``vlapro_envs.mujoco`` logger."""

    __slots__ = ("_installed",)

    def __enter__(self) -> "mujoco_warnings_to_logging":
        self._installed = mujoco.get_mju_user_warning() is None
        if self._installed:
            mujoco.set_mju_user_warning(_log_warning)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            mujoco.set_mju_user_warning(None)
