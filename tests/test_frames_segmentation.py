"""Segmentation masks of the frame dataset: FastRenderer.render_segmentation and FramesConfig(segmentation=True)."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

pytest.importorskip("safetensors")

from vlapro_envs.experiments.frames import FramesConfig, _fingerprint, generate_frames  # noqa: E402
from vlapro_envs.policies.frame_shards import (SEGMENTATION_CLASSES, FramesColumnError, FramesFormatError,  # noqa: E402
                                               load_frames, read_index)
from vlapro_envs.rendering import CameraGeometry, FastRenderer  # noqa: E402

CLS = {name: i for i, name in enumerate(SEGMENTATION_CLASSES)}
# 64 px rendered, the 48 px window of the workspace kept: the mask must be cut like the RGB and depth
BASE = dict(tasks=("reach",), bimanual=False, episodes=2, steps=2, every=1, size=64, crop=(8, 8, 48, 48),
            episodes_per_shard=1)
XML = """<mujoco><worldbody><camera name="corner2" pos="0 -1 1" xyaxes="1 0 0 0 0.7 0.7"/>
<light pos="0 0 2"/><geom name="box" type="box" size=".2 .2 .2" rgba=".8 .2 .2 1"/>
<site name="marker" pos=".35 0 0" size=".08" rgba="0 1 0 1"/></worldbody></mujoco>"""


def _write(tmp_path, name, **kw):
    return load_frames(generate_frames(FramesConfig(**{**BASE, **kw}), tmp_path / name, progress=False))


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("seg")
    out = {v: _write(tmp, v, visuals=(v,), segmentation=True) for v in ("clean", "textures", "colors", "distractors")}
    out["plain"] = _write(tmp, "plain", visuals=("clean",))
    return out


def test_the_renderer_decodes_geoms_sites_and_decorations_and_leaves_rgb_unchanged():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    extra = {"on": False}

    def decorate(scene):
        if extra["on"]:
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.08, 0, 0]),
                                np.array([-0.35, 0.0, 0.0]), np.eye(3).ravel(), np.array([0, 0, 1, 1], np.float32))
            scene.ngeom += 1

    r = FastRenderer(model, width=48, height=40, decorate=decorate)
    try:
        before = r.render(data)
        seg = r.render_segmentation(data)
        assert seg.shape == (40, 48, 2) and seg.dtype == np.int32
        after = r.render(data)
        assert before.tobytes() == after.tobytes()  # the flags are back: the RGB frame is unchanged
        pairs = {tuple(p) for p in seg.reshape(-1, 2).tolist()}
        assert pairs == {(-1, -1), (0, int(mujoco.mjtObj.mjOBJ_GEOM)), (0, int(mujoco.mjtObj.mjOBJ_SITE))}
        # pixel for pixel: the box's pixels are exactly the red ones of the frame, the site's the green ones
        rgb = before.astype(int)
        red = (rgb[..., 0] > rgb[..., 1] + 30) & (rgb[..., 0] > rgb[..., 2] + 30)
        green = (rgb[..., 1] > rgb[..., 0] + 30) & (rgb[..., 1] > rgb[..., 2] + 30)
        assert red.any() and np.array_equal(red, seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)
        assert green.any() and np.array_equal(green, seg[..., 1] == mujoco.mjtObj.mjOBJ_SITE)
        extra["on"] = True
        seg = r.render_segmentation(data)  # a decoration: (its order, mjOBJ_UNKNOWN), nothing taken from the rest
        deco = seg[..., 1] == mujoco.mjtObj.mjOBJ_UNKNOWN
        assert deco.any() and np.all(seg[deco][:, 0] == 0)
        assert np.array_equal(seg[~deco], r.render_segmentation(data)[~deco])
    finally:
        r.close()


def test_the_mask_has_the_frames_shape_and_holds_the_object_and_hand_where_they_project(sets):
    d = sets["clean"]
    assert d["segmentation"].dtype == np.uint8 and d["segmentation"].shape == d["rgb"].shape[:3] == (4, 48, 48)
    assert d["index"]["segmentation_classes"] == SEGMENTATION_CLASSES and "segmentation" in d["index"]["labels"]
    cam = CameraGeometry.from_dict(d["index"]["camera"])
    visible = 0
    for i in range(len(d["rgb"])):
        mask = d["segmentation"][i]
        u, v, depth = cam.project(d["obj"][i][None])[0]
        u, v = int(round(u)), int(round(v))
        if abs(d["depth"][i][v, u] / 1000.0 - depth) < 0.03:  # the object's centre is not hidden
            visible += 1
            assert mask[v, u] == CLS["object"], (i, mask[v, u])
        u, v, _ = cam.project(d["hand"][i][None])[0]  # between the fingers: the gripper within 2 px
        near = mask[int(round(v)) - 2:int(round(v)) + 3, int(round(u)) - 2:int(round(u)) + 3]
        assert np.isin(near, [CLS["arm"], CLS["gripper"]]).any(), near
        u, v, _ = cam.project(d["goal"][i][None])[0]  # reach's goal site is drawn
        assert mask[int(round(v)), int(round(u))] == CLS["goal"]
    assert visible >= 2
    assert set(np.unique(d["segmentation"])) <= {CLS[k] for k in ("scene", "arm", "gripper", "object", "goal")}


def test_the_mask_reads_geometry_not_colour_and_leaves_the_rgb_bytes_alone(sets):
    clean = sets["clean"]
    for look in ("textures", "colors"):
        assert not np.array_equal(sets[look]["rgb"], clean["rgb"])  # another look...
        np.testing.assert_array_equal(sets[look]["segmentation"], clean["segmentation"])  # ...the same mask
    dis = sets["distractors"]["segmentation"]
    assert (dis == CLS["distractor"]).any()  # distractors are drawn only: their pixels, the rest as clean
    np.testing.assert_array_equal(dis[dis != CLS["distractor"]], clean["segmentation"][dis != CLS["distractor"]])
    plain = sets["plain"]
    assert "segmentation" not in plain and set(clean) - set(plain) == {"segmentation"}
    for key, value in plain.items():
        if isinstance(value, np.ndarray):
            assert value.tobytes() == clean[key].tobytes(), key  # RGB, depth and labels: byte for byte


def test_same_seed_same_mask_bytes(tmp_path):
    a = generate_frames(FramesConfig(**BASE, segmentation=True), tmp_path / "a", progress=False)
    b = generate_frames(FramesConfig(**BASE, segmentation=True), tmp_path / "b", progress=False)
    assert [s["sha256"] for s in read_index(a)["shards"]] == [s["sha256"] for s in read_index(b)["shards"]]
    assert (a / "index.json").read_bytes() == (b / "index.json").read_bytes()


def test_configs_without_the_field_keep_their_fingerprint_and_index(tmp_path):
    old = dict(tasks=("reach", "pick-place-wall"), bimanual=False, episodes=2, steps=10, every=5, size=32,
               episodes_per_shard=1, visuals=("clean", "medium"))
    cfg = FramesConfig(**old)
    assert "segmentation" not in cfg.to_dict() and FramesConfig.from_dict(cfg.to_dict()) == cfg
    assert _fingerprint(cfg, "reach") == "2173e54ba82f4bbb"  # the value before the field existed
    assert _fingerprint(FramesConfig(**old, segmentation=True), "reach") != "2173e54ba82f4bbb"
    assert FramesConfig.from_dict({**cfg.to_dict(), "segmentation": True}).segmentation
    root = generate_frames(FramesConfig(**{**BASE, "episodes": 1}), tmp_path / "r", progress=False)
    index = json.loads((root / "index.json").read_text())
    assert "segmentation" not in index["labels"] and "segmentation_classes" not in index
    assert "segmentation" not in index["config"]
    with pytest.raises(FramesColumnError, match="--segmentation") as err:
        load_frames(root, require=("segmentation",))
    assert isinstance(err.value, FramesFormatError)
    with pytest.raises(FramesColumnError, match="not a frame column"):
        load_frames(root, require=("masks",))
    assert load_frames(root, require=("rgb", "depth"))["rgb"].shape == (2, 48, 48, 3)


def test_the_cli_flag(tmp_path, capsys):
    from vlapro_envs.experiments.cli import main

    rc = main(["frames", "--out", str(tmp_path / "f"), "--tasks", "reach", "--episodes", "1", "--steps", "2",
               "--every", "1", "--size", "32", "--segmentation", "--no-progress"])
    assert rc == 0 and read_index(tmp_path / "f")["config"]["segmentation"] is True
    assert load_frames(tmp_path / "f", require=("segmentation",))["segmentation"].shape == (2, 32, 32)
