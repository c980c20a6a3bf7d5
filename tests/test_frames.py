"""The frame dataset generator (vlapro_envs.experiments.frames) and its format (vlapro_envs.policies.frame_shards)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("safetensors")

from vlapro_envs.experiments.frames import (FramesConfig, FramesExistError, _Scene, generate_frames,  # noqa: E402
                                            iter_episode)
from vlapro_envs.policies.frame_shards import FramesFormatError, load_frames, read_index  # noqa: E402

SMALL = dict(episodes=4, steps=20, every=10, size=32, episodes_per_shard=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    cfg = FramesConfig(tasks=("pick-place", "pick-place-wall", "bimanual-handover"), **SMALL)
    return cfg, generate_frames(cfg, tmp_path_factory.mktemp("frames") / "ds", progress=False)


def test_labels_equal_the_simulator_state():
    cfg = FramesConfig(tasks=("pick-place",), **SMALL)
    scene = _Scene("pick-place", False, cfg)
    try:
        mw = scene.env.unwrapped.unwrapped_metaworld
        rows = 0
        for ep in range(2):
            for row in iter_episode(scene, cfg, "pick-place", ep):
                np.testing.assert_allclose(row["obj"], mw._get_pos_objects()[:3], atol=1e-9)
                np.testing.assert_allclose(row["hand"], mw.get_endeff_pos(), atol=1e-9)
                np.testing.assert_allclose(row["goal"], mw._target_pos, atol=1e-9)
                assert row["stage"][0] == scene.env.unwrapped.stage
                assert row["rgb"].shape == (32, 32, 3) and row["depth"].shape == (32, 32)
                rows += 1
        assert rows == 2 * (SMALL["steps"] // SMALL["every"])
    finally:
        scene.close()


def test_depth_is_metric_and_the_same_under_textures_and_colours():
    base = dict(SMALL, tasks=("reach",))
    clean = load_frames(generate_frames(FramesConfig(**base, visuals=("clean",)), _tmp() / "c", progress=False))
    tex = load_frames(generate_frames(FramesConfig(**base, visuals=("textures",)), _tmp() / "t", progress=False))
    assert not np.array_equal(clean["rgb"], tex["rgb"])  # textures change the look...
    np.testing.assert_array_equal(clean["depth"], tex["depth"])  # ...and not the depth
    # metric: the object's depth along the camera axis is among the frame's depths (its surface), to 2 cm
    scene = _Scene("reach", False, FramesConfig(**base))
    try:
        row = next(iter_episode(scene, FramesConfig(**base, visuals=("clean",)), "reach", 0))
        cam = scene.model.camera("corner2").id
        axis_depth = -(scene.data.cam_xmat[cam].reshape(3, 3).T @ (row["obj"] - scene.data.cam_xpos[cam]))[2]
    finally:
        scene.close()
    near = np.abs(row["depth"] / 1000.0 - axis_depth)
    assert 0.3 < axis_depth < 3.0 and near.min() < 0.02, (axis_depth, near.min())


def _tmp():
    import tempfile
    from pathlib import Path

    return Path(tempfile.mkdtemp())


def test_unseen_tasks_are_held_out_and_every_family_is_covered(dataset):
    cfg, root = dataset
    index = read_index(root)
    roles = {s["task"]: s["role"] for s in index["shards"]}
    assert roles == {"pick-place": "train", "pick-place-wall": "test", "bimanual-handover": "train"}
    test = load_frames(root, role="test")
    assert {test["task_names"][i] for i in np.unique(test["task"])} == {"pick-place-wall"}
    train = load_frames(root, role="train")
    assert len(train["rgb"]) + len(test["rgb"]) == 3 * cfg.episodes * (cfg.steps // cfg.every)
    assert set(np.unique(train["arms"])) == {1, 2}
    assert index["tasks"]["pick-place"]["procedural_states"][0]["action"] == "pick"


def test_modes_and_visual_conditions_cycle_over_episodes(dataset):
    _, root = dataset
    d = load_frames(root, tasks=["pick-place"])
    per_ep = {int(e): (int(m), int(v)) for e, m, v in zip(d["episode"], d["mode"], d["visual"])}
    assert per_ep == {e: (e % 4, e % 9) for e in range(4)}


def test_same_seed_same_shard_bytes_other_seed_other_bytes(dataset, tmp_path):
    cfg, root = dataset
    one = FramesConfig(**{**cfg.to_dict(), "tasks": ("pick-place",)})
    again = generate_frames(one, tmp_path / "again", progress=False)
    a = {s["file"]: s["sha256"] for s in read_index(root)["shards"] if s["task"] == "pick-place"}
    b = {s["file"]: s["sha256"] for s in read_index(again)["shards"]}
    assert a == b  # the other tasks of the first run change nothing
    other = generate_frames(FramesConfig(**{**one.to_dict(), "seed": 1, "episodes": 2}), tmp_path / "other", progress=False)
    first, moved = load_frames(again), load_frames(other)
    n = len(moved["obj"])
    assert not np.allclose(first["obj"][:n], moved["obj"])  # other seed: other object positions


def test_arm_poses_are_decorrelated_from_the_object():
    """In expert frames the hand sits at the object; in the generated ones the distance is spread out."""
    import gymnasium as gym

    from vlapro_envs.experts import make_expert

    env, expert = gym.make("VLAPro/pick-place-v0"), make_expert("pick-place")
    expert_d = []
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        expert.reset()
        for t in range(120):
            obs, *_ = env.step(expert(obs))
            if t >= 40:
                expert_d.append(np.linalg.norm(obs[0:3] - obs[4:7]))
    env.close()
    cfg = FramesConfig(tasks=("pick-place",), episodes=4, steps=120, every=10, size=16, depth=False, episodes_per_shard=4)
    d = load_frames(generate_frames(cfg, _tmp() / "d", progress=False))
    ours = np.linalg.norm(d["hand"] - d["obj"], axis=1)
    expert_d = np.asarray(expert_d)
    assert np.median(expert_d) < 0.05 and np.mean(expert_d < 0.06) > 0.6  # the shortcut a frame encoder learns
    assert np.median(ours) > 2.5 * np.median(expert_d) and np.mean(ours < 0.06) < 0.5
    assert 0.0 < np.mean(ours < 0.06)  # ... while some frames still hold the object in hand


def test_corrupt_shards_and_foreign_folders_are_refused(dataset, tmp_path):
    cfg, root = dataset
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(FramesExistError):
        generate_frames(cfg, tmp_path, progress=False)
    with pytest.raises(FramesExistError, match="another config"):
        generate_frames(FramesConfig(**{**cfg.to_dict(), "seed": 5}), root, progress=False)
    bad = tmp_path / "bad"
    bad.mkdir()
    index = read_index(root)
    index["format"] = "something/9"
    (bad / "index.json").write_text(json.dumps(index))
    with pytest.raises(FramesFormatError, match="format"):
        load_frames(bad)


def test_a_corrupt_shard_fails_its_checksum(tmp_path):
    root = generate_frames(FramesConfig(tasks=("reach",), **{**SMALL, "episodes": 2}), tmp_path / "r", progress=False)
    shard = root / read_index(root)["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    data[-1] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(FramesFormatError, match="sha256"):
        load_frames(root)


def test_config_is_validated_once():
    from vlapro_envs.errors import ConfigError

    with pytest.raises(ConfigError, match="visuals"):
        FramesConfig(visuals=("fog",))
    with pytest.raises(ConfigError, match="tasks"):
        FramesConfig(tasks=("no-such-task",))
    with pytest.raises(ConfigError, match="unknown keys"):
        FramesConfig.from_dict({"episods": 3})
    assert FramesConfig.from_dict(FramesConfig(tasks=("reach",)).to_dict()) == FramesConfig(tasks=("reach",))
