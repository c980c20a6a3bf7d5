"""The perception backbone (vlapro_envs.policies.perception): it learns, it saves and loads exactly, it is validated."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from vlapro_envs.errors import ConfigError  # noqa: E402
from vlapro_envs.policies.perception import (PerceptionConfig, PerceptionNet, evaluate_perception,  # noqa: E402
                                             frames_to_input, inference_ms, load_perception, save_perception,
                                             train_perception)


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


SMALL = dict(width=8, keypoints=8, hidden=32, batch=32, shift=2, targets=("obj",))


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
    assert not (tmp_path / "p" / "perception.safetensors").read_bytes().startswith(b"\x80")  # not pickle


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
    assert not torch.allclose(net.features(x), net.features(far))
    with pytest.raises(ValueError, match="depth"):
        frames_to_input(data["rgb"], None, cfg)
    with pytest.raises(ConfigError, match="targets"):
        PerceptionConfig(targets=("colour",))
    with pytest.raises(ConfigError, match="unknown keys"):
        PerceptionConfig.from_dict({"inputz": "rgb"})


def test_inference_time_is_measured_on_one_thread():
    ms = inference_ms(train_perception(_synthetic(n=8), PerceptionConfig(steps=0, **SMALL)), 24, repeats=5)
    assert 0.0 < ms < 1000.0
