"""The perception backbone (vlapro_envs.policies.perception): it learns, it saves and loads exactly, it is validated;
its camera readout finds points through the pinhole that rendered them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from vlapro_envs.errors import ConfigError  # noqa: E402
from vlapro_envs.policies.perception import (PerceptionConfig, PerceptionNet, backproject,  # noqa: E402
                                             evaluate_perception, frames_to_input, heatmap_loss, inference_ms,
                                             load_perception, save_perception, train_perception)
from vlapro_envs.rendering import CameraGeometry  # noqa: E402


def _synthetic(n: int = 96, size: int = 24, seed: int = 0) -> dict:
    """Frames with a bright square at the object's image position and a depth map: a learnable mapping."""
    rng = np.random.default_rng(seed)
    obj = rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
    rgb = np.full((n, size, size, 3), 40, np.uint8)
    depth = np.full((n, size, size), 1500, np.uint16)
    for i, (x, y, z) in enumerate(obj):
        r, c = int((y + 0.3) / 0.6 * (size - 5)), int((x + 0.3) / 0.6 * (size - 5))
        rgb[i, r:r + 4, c:c + 4] = 250
        depth[i, r:r + 4, c:c + 4] = int(1000 + 1000 * z)
    return {"rgb": rgb, "depth": depth, "obj": obj, "goal": np.zeros((n, 3), np.float32),
            "grip": rng.uniform(0, 1, n).astype(np.float32), "task": np.zeros(n, np.int32), "task_names": ["t"]}


SMALL = dict(width=8, keypoints=8, hidden=32, batch=32, shift=2, targets=("obj",), readout="mlp")
DOWN = CameraGeometry(pos=(0.0, 0.0, 2.0), xmat=np.eye(3), fovy=60.0, size=24, rotate180=False)
"""A camera 2 m above the origin looking straight down (MuJoCo cameras look along their -z)."""


def _rendered(n: int = 128, seed: int = 0, camera: CameraGeometry = DOWN) -> dict:
    """Frames drawn through ``camera``: a bright 3x3 square where each object point projects, its depth
    there, the floor (z = 0) elsewhere; the camera in the index, as `vlapro frames` writes it."""
    rng = np.random.default_rng(seed)
    obj = np.c_[rng.uniform(-0.35, 0.35, (n, 2)), rng.uniform(0.0, 0.3, n)].astype(np.float32)
    uvz = camera.project(obj)
    size = camera.size
    rgb = np.full((n, size, size, 3), 40, np.uint8)
    depth = np.full((n, size, size), 2000, np.uint16)
    for i, (u, v, z) in enumerate(uvz):
        r, c = int(round(v)), int(round(u))
        rgb[i, r - 1:r + 2, c - 1:c + 2] = 250
        depth[i, r - 1:r + 2, c - 1:c + 2] = int(round(z * 1000))
    return {"rgb": rgb, "depth": depth, "obj": obj, "grip": rng.uniform(0, 1, n).astype(np.float32),
            "task": np.zeros(n, np.int32), "task_names": ["t"], "index": {"camera": camera.to_dict()}}


def test_backproject_inverts_the_pinhole_and_the_rendered_depth_agrees():
    rng = np.random.default_rng(0)
    u, _, vt = np.linalg.svd(np.reshape([-0.55, 0.376, 0.746, -0.833, -0.31, -0.458, 0.058, -0.873, 0.484], (3, 3)))
    for g in (DOWN, CameraGeometry((1.3, -0.2, 1.1), u @ vt, 60.0, 128, True, (24, 24, 96, 96))):  # ~ corner2
        pts = rng.uniform([-0.4, 0.4, 0.0], [0.4, 0.9, 0.3], (50, 3))
        back = backproject(torch.as_tensor(g.project(pts)), g).numpy()
        np.testing.assert_allclose(back, pts, atol=1e-9)
    data = _rendered(n=8)  # the drawn square's depth is the point's distance along the axis: 2 m - z
    r, c = np.round(DOWN.project(data["obj"])[:, 1]).astype(int), np.round(DOWN.project(data["obj"])[:, 0]).astype(int)
    np.testing.assert_allclose(data["depth"][np.arange(8), r, c] / 1000, 2.0 - data["obj"][:, 2], atol=1e-3)


def test_the_camera_readout_finds_points_through_the_camera(one_torch_thread):
    cfg = PerceptionConfig(width=8, hidden=32, batch=32, shift=2, targets=("obj", "grip"), steps=200, lr=3e-3)
    model = train_perception(_rendered(), cfg)
    assert model.config.camera == DOWN.to_dict()  # taken from the frames' index
    result = evaluate_perception(model, _rendered(seed=1))["targets"]["obj"]
    # a pixel here is ~10 cm wide at the points and the squares are drawn at whole pixels (+-5 cm)
    assert result["median"] < 0.2 * result["baseline"], result  # cm
    with pytest.raises(ValueError, match="camera"):
        train_perception({k: v for k, v in _rendered(n=8).items() if k != "index"}, cfg)
    with pytest.raises(ConfigError, match="depth"):
        PerceptionConfig(inputs="rgb", readout="camera")


def test_the_random_shift_moves_the_keypoints_back():
    cfg = PerceptionConfig(width=8, hidden=32, targets=("obj",), camera=DOWN.to_dict())
    net = PerceptionNet(cfg).eval()
    x = frames_to_input(*(lambda d: (d["rgb"], d["depth"]))(_rendered(n=4)), cfg)
    shifted = torch.roll(x, shifts=(0, 2), dims=(2, 3))  # content 2 px right (the wrapped columns are floor)
    with torch.no_grad():
        a = net.keypoints(x)[0]
        b = net.keypoints(shifted, torch.tensor([[2.0, 0.0]] * 4))[0]
        c = net.keypoints(shifted)[0]
    # translation-equivariant up to the maps' border: the shift taken back lands nearer than ignoring it
    assert (a - b)[..., 0].abs().mean() < (a - c)[..., 0].abs().mean()


def test_the_heatmap_logits_come_back_from_forward_and_no_batch_stays_on_the_net(one_torch_thread):
    cfg = PerceptionConfig(width=8, hidden=32, batch=16, shift=2, targets=("obj", "grip"), steps=2)
    data = _rendered(n=16)
    model = train_perception(data, cfg)
    without = train_perception(data, replace(cfg, heatmap=0.0))
    assert model.log[-1]["loss"] != without.log[-1]["loss"]  # the heatmap term reached the training loss
    x = frames_to_input(data["rgb"], data["depth"], model.config)
    with torch.no_grad():
        pred, logits = model.net(x, with_logits=True)
        assert torch.equal(pred, model.net(x)) and logits.shape == (16, 1, 12, 12)  # one map per point, half-res
        loss = heatmap_loss(logits, torch.as_tensor(np.c_[data["obj"], data["grip"]]), model.config, (24, 24))
    assert torch.isfinite(loss) and float(loss) > 0
    model.predict(data["rgb"], data["depth"])
    mlp = PerceptionNet(PerceptionConfig(**SMALL))
    assert mlp(x, with_logits=True)[1] is None
    for net in (model.net, mlp):  # no per-batch tensor (nor its graph) is kept on the module
        assert [k for k, v in vars(net).items() if isinstance(v, torch.Tensor)] == [] and not hasattr(net, "_logits")


def test_training_lowers_the_loss_and_beats_the_mean(one_torch_thread):
    data = _synthetic()
    model = train_perception(data, PerceptionConfig(steps=150, lr=3e-3, **SMALL))
    losses = [r["loss"] for r in model.log]
    assert losses[-1] < 0.75 * losses[0] and losses[-1] < 0.6, losses  # 1.0: the standardised mean
    result = evaluate_perception(model, _synthetic(seed=1))["targets"]["obj"]
    assert result["median"] < 0.7 * result["baseline"], result


def test_save_load_round_trip_is_identical(tmp_path, one_torch_thread):
    data = _synthetic(n=32)
    model = train_perception(data, PerceptionConfig(steps=3, **SMALL))
    save_perception(model, tmp_path / "p")
    back = load_perception(tmp_path / "p")
    assert back.config == model.config and back.log == model.log
    for k, v in model.net.state_dict().items():
        assert torch.equal(v, back.net.state_dict()[k]), k
    a, b = model.predict(data["rgb"], data["depth"]), back.predict(data["rgb"], data["depth"])
    np.testing.assert_array_equal(a["obj"], b["obj"])
    raw = (tmp_path / "p" / "perception.safetensors").read_bytes()
    assert raw[8:9] == b"{" and b"\x80\x02" not in raw[:2]  # safetensors: a u64 header length, then JSON; not pickle


def test_a_tampered_checkpoint_is_refused(tmp_path, one_torch_thread):
    model = train_perception(_synthetic(n=32), PerceptionConfig(steps=1, **SMALL))
    save_perception(model, tmp_path / "p")
    w = tmp_path / "p" / "perception.safetensors"
    data = bytearray(w.read_bytes())
    data[-1] ^= 1
    w.write_bytes(bytes(data))
    with pytest.raises(ConfigError, match="sha256"):
        load_perception(tmp_path / "p")


def test_depth_reaches_the_keypoints_and_inputs_are_checked():
    cfg = PerceptionConfig(inputs="rgbd", **SMALL)
    data = _synthetic(n=4)
    x = frames_to_input(data["rgb"], data["depth"], cfg)
    assert x.shape == (4, 4, 24, 24) and float(x.max()) <= 1.0
    net = PerceptionNet(cfg)
    far = x.clone()
    far[:, -1] = 1.0  # same colours, other depth
    assert not torch.allclose(net(x), net(far))
    with pytest.raises(ValueError, match="depth"):
        frames_to_input(data["rgb"], None, cfg)
    with pytest.raises(ConfigError, match="targets"):
        PerceptionConfig(targets=("colour",))
    with pytest.raises(ConfigError, match="unknown keys"):
        PerceptionConfig.from_dict({"inputz": "rgb"})


def test_inference_time_is_measured_on_one_thread():
    ms = inference_ms(train_perception(_synthetic(n=8), PerceptionConfig(steps=0, **SMALL)), 24, repeats=5)
    assert 0.0 < ms < 1000.0
