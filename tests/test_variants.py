"""Procedural variants: real envs whose procedure differs from a stock task in one field."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from vlapro_envs import get_task, list_tasks
from vlapro_envs.catalog import changed_fields, needed_stage
from vlapro_envs.experts import make_expert
from vlapro_envs.variants import OFFSETS, VARIANTS

VARIANT_TASKS = [t for t in list_tasks() if t.variant_of]


def test_at_least_eight_variants_registered():
    assert len(VARIANT_TASKS) >= 8
    for t in VARIANT_TASKS:
        assert t.metaworld_env in VARIANTS and gym.spec(t.env_id) is not None


@pytest.mark.parametrize("task", [t.name for t in VARIANT_TASKS])
def test_variant_differs_in_exactly_one_field(task):
    t = get_task(task)
    fields = {f for _, f in changed_fields(t, get_task(t.variant_of))}
    assert len(fields) == 1


def test_at_least_four_biased_unseen_tasks():
    seen = list_tasks(split="seen")
    biased = [t for t in list_tasks(split="unseen") if t.biased]
    assert len(biased) >= 4
    for t in biased:
        z = needed_stage(t, seen)
        proc = (z.action, z.ee_orientation, z.target_point)
        holders = [s.name for s in seen if any((y.action, y.ee_orientation, y.target_point) == proc for y in s.procedural_states)]
        assert holders == [t.source_task]
        # ... while the same action toward the marker itself is the seen majority
        dominant = [s for s in seen if any(y.action == z.action and y.target_point in ("center", "top", "inside")
                                           for y in s.procedural_states)]
        assert len(dominant) >= 3 * len(holders)


@pytest.mark.parametrize("task", ["pick-place-behind", "push-behind", "block-place-left"])
def test_marker_is_observed_but_target_is_offset(task):
    t = get_task(task)
    env = gym.make(t.env_id)
    obs, _ = env.reset(seed=0)
    mw = env.unwrapped.unwrapped_metaworld
    offset = np.asarray(OFFSETS[VARIANTS[t.metaworld_env].target])
    assert np.allclose(obs[36:39], mw._target_pos - offset)  # obs shows the marker
    assert np.allclose(mw.model.site("goal").pos, obs[36:39])  # and so does the scene
    env.close()


@pytest.mark.parametrize("task", ["pick-place-behind", "block-push-behind", "pick-place-right"])
def test_going_to_the_marker_fails_the_variant(task):
    """The stock procedure (object onto the marker) does not solve a relative-target variant."""
    t = get_task(task)
    stock = make_expert(VARIANTS[t.metaworld_env].base.removesuffix("-v3"))  # e.g. pick-place's expert
    env = gym.make(t.env_id)
    wins = 0
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        for _ in range(200):
            obs, _, _, _, info = env.step(stock(obs))
            wins += info["success"]
            if info["success"]:
                break
    assert wins == 0
    env.close()


def test_block_variants_swap_the_geometry():
    env = gym.make("VLAPro/block-place-v0")
    env.reset(seed=0)
    geom = env.unwrapped.unwrapped_metaworld.model.geom("objGeom")
    assert int(geom.type[0]) == int(mujoco.mjtGeom.mjGEOM_BOX)
    env.close()
    env = gym.make("VLAPro/pick-place-v0")
    env.reset(seed=0)
    assert int(env.unwrapped.unwrapped_metaworld.model.geom("objGeom").type[0]) == int(mujoco.mjtGeom.mjGEOM_CYLINDER)
    env.close()


@pytest.mark.parametrize("base", sorted({v.base for v in VARIANTS.values()}))
def test_observation_does_not_reveal_the_relation(base):
    """Same seed, same start and marker in every variant of a base: only the instruction differs."""
    names = [t.name for t in VARIANT_TASKS if VARIANTS[t.metaworld_env].base == base]
    assert len(names) >= 3
    for seed in range(4):
        first = None
        for name in names:
            env = gym.make(get_task(name).env_id)
            obs, _ = env.reset(seed=seed)
            env.close()
            # hand, gripper, object x-y and marker x-y (a cube rests 0.5 mm higher than the puck:
            # the shape is meant to be visible, the relation is not)
            visible = np.concatenate([obs[0:6], obs[36:38]])
            if first is None:
                first = visible
            assert np.allclose(visible, first, atol=1e-6), (name, seed)
