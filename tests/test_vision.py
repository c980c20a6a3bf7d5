"""Image encoders (``policies/vision.py``): the keypoint encoder keeps where things are, the
random shift is DrQ's crop, and the flow's config fields pick them with typed errors."""

from __future__ import annotations

import json

import pytest
import torch

from vlapro_envs.policies.behavior_config import BehaviorVLAConfig
from vlapro_envs.errors import ConfigError
from vlapro_envs.policies.flow import FlowConfig, FlowPolicy
from vlapro_envs.policies.vbe import LightCNN
from vlapro_envs.policies.vision import KeypointCNN, SpatialSoftmax, make_image_encoder, random_shift

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _blob(row: int, col: int, hw: int = 32) -> torch.Tensor:
    """A (1, 3, hw, hw) black frame with a white 3x3 square centred at (row, col)."""
    x = torch.zeros(1, 3, hw, hw)
    x[..., row - 1:row + 2, col - 1:col + 2] = 1.0
    return x


def test_spatial_softmax_returns_the_peak_coordinates():
    maps = torch.full((2, 1, 5, 9), -1e4)
    maps[0, 0, 0, 0] = 0.0  # top left
    maps[1, 0, 4, 6] = 0.0  # bottom, three quarters across
    xy = SpatialSoftmax()(maps)
    assert xy.shape == (2, 2)
    torch.testing.assert_close(xy, torch.tensor([[-1.0, -1.0], [0.5, 1.0]]))
    flat = SpatialSoftmax()(torch.zeros(1, 3, 4, 4))  # a uniform map: the centre
    torch.testing.assert_close(flat, torch.zeros(1, 6))


def test_keypoints_learn_where_an_object_is_and_the_pooled_cnn_does_not():
    """Regress a blob's position from 64 frames, 100 Adam steps: on 32 held-out frames the keypoint
    encoder is far closer than the global-pooled CNN (the reason the keypoint encoder exists)."""
    gen = torch.Generator().manual_seed(0)
    pos = torch.randint(2, 30, (96, 2), generator=gen)
    frames = torch.cat([_blob(int(r), int(c)) for r, c in pos])
    target = pos.float() / 16 - 1
    err = {}
    for name, cls in (("keypoints", KeypointCNN), ("pooled", LightCNN)):
        torch.manual_seed(0)
        enc = cls(3, 2, width=8)
        opt = torch.optim.Adam(enc.parameters(), 3e-3)
        for _ in range(100):
            loss = (enc(frames[:64]) - target[:64]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            err[name] = float((enc(frames[64:]) - target[64:]).pow(2).mean())
    assert err["keypoints"] < 0.01 and err["keypoints"] < 0.1 * err["pooled"], err
    kp = KeypointCNN(3, 16, width=4)
    assert kp(torch.zeros(2, 3, 32, 32, dtype=torch.uint8)).shape == (2, 16)


def test_make_image_encoder_names_the_choices():
    assert isinstance(make_image_encoder("keypoints", 3, 8, 4), KeypointCNN)
    assert isinstance(make_image_encoder("light_cnn", 3, 8, 4), LightCNN)
    with pytest.raises(ValueError, match="light_cnn"):
        make_image_encoder("resnet", 3, 8, 4)


def test_random_shift_is_a_seeded_crop_of_the_padded_frame():
    x = torch.randint(0, 255, (6, 3, 10, 12), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    assert random_shift(x, 0) is x
    a = random_shift(x, 2, torch.Generator().manual_seed(3))
    b = random_shift(x, 2, torch.Generator().manual_seed(3))
    assert a.dtype == torch.uint8 and a.shape == x.shape and torch.equal(a, b)
    dy, dx = torch.randint(0, 5, (2, 6), generator=torch.Generator().manual_seed(3))
    padded = torch.nn.functional.pad(x.float(), (2, 2, 2, 2), mode="replicate").to(torch.uint8)
    for i in range(6):
        assert torch.equal(a[i], padded[i, :, dy[i]:dy[i] + 10, dx[i]:dx[i] + 12])
    assert not torch.equal(a, random_shift(x, 2, torch.Generator().manual_seed(4)))
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="pad"):
            random_shift(x, bad)
    with pytest.raises(ValueError, match="N, C, H, W"):
        random_shift(x[0], 1)


def test_flow_and_behaviorvla_configs_pick_the_encoder():
    cfg = FlowConfig(vision="pixels", cnn_width=4, image_dim=8, image_encoder="keypoints", horizon=2, hidden=8,
                     n_layers=1, instruction_dim=4)
    assert FlowConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert isinstance(FlowPolicy(cfg, seed=0).image_encoder, KeypointCNN)
    assert FlowConfig().image_encoder == "light_cnn"  # the default builds the flow of before
    with pytest.raises(ConfigError) as ei:
        FlowConfig(image_encoder="vit")
    assert ei.value.field == "FlowConfig.image_encoder"
    for kw, field in ((dict(flow_image_encoder="vit"), "flow_image_encoder"),
                      (dict(flow_image_shift=-1), "flow_image_shift"),
                      (dict(flow_image_shift=2.0), "flow_image_shift")):
        with pytest.raises(ConfigError) as ei:
            BehaviorVLAConfig(**kw)
        assert ei.value.field == f"BehaviorVLAConfig.{field}"
