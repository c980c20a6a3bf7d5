"""Every registered id passes the suite's conformance checks (both env checkers, seeding,
annotation against the schema, truncation, bad actions)."""

import pytest

from vlapro_envs.registration import registered_ids
from vlapro_envs.testing import check_suite_env

IDS = registered_ids()


def test_ids_cover_tasks_and_families():
    assert len([i for i in IDS if i.count("-") >= 1]) == len(IDS)
    assert "VLAPro/pick-place-v0" in IDS and "VLAPro/press-seen-v0" in IDS and "VLAPro/press-unseen-v0" in IDS


@pytest.mark.parametrize("env_id", IDS)
def test_conformance(env_id):
    check_suite_env(env_id, steps=100)


def test_fixture_is_installed(suite_env_check):
    suite_env_check("VLAPro/reach-v0", steps=5, sb3=False)
