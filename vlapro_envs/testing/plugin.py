"""pytest plugin (auto-loaded on install): the ``suite_env_check`` fixture.

A user who adds a task runs the suite's own conformance checks in their tests::

    def test_my_task(suite_env_check):
        suite_env_check("VLAPro/my-task-v0")
"""

from __future__ import annotations

from typing import Callable

import pytest


@pytest.fixture
def suite_env_check() -> Callable[..., None]:
    """Returns :func:`vlapro_envs.testing.check_suite_env` (accepts an env or an id)."""
    from vlapro_envs.testing import check_suite_env

    return check_suite_env
