"""Nothing privileged at inference in a pixel BehaviorVLA (issue 37, item 4): retrieval included.

A pixel VBE's retrieval query reads the first frame (through the VBE's own vision encoder) and
proprioception, never the object or goal slots of the state. The probe: two first observations that share
the frame and the proprioceptive slots but hold another episode's object and goal positions must give the
same retrieval (bank rows, weights, fused prototype) and the same first action chunk. The same probe on the
model of before (``query_input="state"``) sees the difference: the probe can fail.

Real MuJoCo frames (32x32, scripted-expert demos of reach and push), tiny models, a few training steps.
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from pipeline_support import HASH
from vlapro_envs.errors import ConfigError
from vlapro_envs.policies.base import InstructionEncoder
from vlapro_envs.policies.behavior_config import PROPRIO_DIMS, BehaviorVLAConfig
from vlapro_envs.policies.behavior_data import BehaviorSequences
from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy
from vlapro_envs.policies.behavior_vla import BehaviorVLA, build_prototype_bank
from vlapro_envs.policies.errors import PolicyInputError
from vlapro_envs.policies.online_prior import OnlinePrior
from vlapro_envs.policies.stage1 import QUERY_PROPRIO_DIMS, Stage1Config, load_stage1, save_stage1, train_stage1
from vlapro_envs.policies.stage2 import train_stage2
from vlapro_envs.policies.vbe import VBEConfig

EMBED = InstructionEncoder(HASH)
from behavior_support import record_pixel_episode  # noqa: E402

HW = 32
HIDDEN = [i for i in range(39) if i not in PROPRIO_DIMS]  # object, previous object and goal slots

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _record(task, seed, steps=12):
    return record_pixel_episode(task, seed, steps=steps, size=HW)


def _first(task, seed, **visual):
    env = gym.make(f"VLAPro/{task}-v0", obs_mode="state+pixels", height=HW, width=HW, **visual)
    obs, info = env.reset(seed=seed)
    env.close()
    return np.asarray(obs["state"], np.float32), np.asarray(obs["pixels"]), info["instruction"]


def _build(data, query_input):
    s1 = train_stage1(data, EMBED, Stage1Config(
        vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2, vision="pixels", cnn_width=4), steps=3, batch_size=4,
        head_hidden=16, head_out=8, query_hidden=16, lr=3e-3, vision_lr=3e-3, query_input=query_input,
        progress=False))
    cfg = BehaviorVLAConfig(steps=4, batch_size=16, lr=3e-3, flow_hidden=16, flow_layers=1, pbd_hidden=16, K=2,
                            horizon=4, euler_steps=2, progress=False, flow_obs="pixels", flow_cnn_width=4,
                            flow_image_dim=8)
    m = BehaviorVLA(cfg, obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled, stage1=s1,
                    bank=build_prototype_bank(s1, data, EMBED))
    train_stage2(m, data, EMBED)
    return m.eval()


@pytest.fixture(scope="module")
def parts():
    torch.set_num_threads(1)
    data = BehaviorSequences([_record(t, s) for t in ("reach", "push") for s in (0, 1)], frame_skip=4, pixels=True)
    state, frame, instruction = _first("push", 7)
    other, _, _ = _first("push", 8)  # another episode: the object and the goal elsewhere
    moved = state.copy()
    moved[HIDDEN] = other[HIDDEN]  # same frame, same proprioception, other hidden simulator state
    assert np.abs(moved[4:7] - state[4:7]).max() > 1e-3 and np.abs(moved[36:39] - state[36:39]).max() > 1e-3
    return {"data": data, "state": state, "moved": moved, "frame": frame, "instruction": instruction,
            "frame_model": _build(data, None), "state_model": _build(data, "state")}


def _probe(model, state, frame, instruction):
    """What the model does from one first observation: retrieval (rows, weights, fused prototype) and a chunk."""
    online = OnlinePrior(model, EMBED)
    online.begin(state[None], [instruction], pixels=frame[None])
    pol = BehaviorVLAPolicy(model, EMBED)
    pol.reset(state[None], [instruction], seeds=[0], pixels=frame[None])
    acts = np.stack([pol.act(state[None], frame[None]) for _ in range(model.replan)])
    return {"retrieved": online.retrieved, "weights": online.weights.numpy(), "z_proto": online.z_proto.numpy(),
            "actions": acts}


def _same(a, b):
    return a["retrieved"] == b["retrieved"] and all(np.array_equal(a[k], b[k]) for k in ("weights", "z_proto", "actions"))


def test_pixel_vbe_retrieval_and_actions_ignore_the_hidden_object_and_goal(parts):
    m = parts["frame_model"]
    assert m.stage1.model.config.query_reads == "frame" and m.retrieval_reads_frames and m.privileged_inputs == ()
    base = _probe(m, parts["state"], parts["frame"], parts["instruction"])
    moved = _probe(m, parts["moved"], parts["frame"], parts["instruction"])
    assert _same(base, moved)
    # the query is not blind: it reads the frame and the proprioception
    _, shifted, _ = _first("push", 7, visual="randomized")
    assert not np.array_equal(_probe(m, parts["state"], shifted, parts["instruction"])["weights"], base["weights"])
    hand = parts["state"].copy()
    hand[list(QUERY_PROPRIO_DIMS)] += 0.05
    assert not np.array_equal(_probe(m, hand, parts["frame"], parts["instruction"])["weights"], base["weights"])


def test_the_probe_catches_a_query_that_reads_the_state(parts):
    m = parts["state_model"]
    assert not m.retrieval_reads_frames and m.privileged_inputs == ("retrieval",)
    base = _probe(m, parts["state"], parts["frame"], parts["instruction"])
    moved = _probe(m, parts["moved"], parts["frame"], parts["instruction"])
    assert not _same(base, moved)
    assert not np.array_equal(base["weights"], moved["weights"])  # the retrieval read the hidden positions
    assert not np.array_equal(base["actions"], moved["actions"])  # and the actions followed


def test_query_input_is_validated_and_old_checkpoints_load_as_state(parts, tmp_path):
    assert Stage1Config().query_reads == "state"
    assert Stage1Config(vbe=VBEConfig(vision="pixels")).query_reads == "frame"
    with pytest.raises(ConfigError, match="needs a pixel VBE"):
        Stage1Config(query_input="frame")
    with pytest.raises(ConfigError, match="must be None .* or one of"):
        Stage1Config(vbe=VBEConfig(vision="pixels"), query_input="pixels")
    s1 = parts["frame_model"].stage1
    back = load_stage1(save_stage1(s1, tmp_path / "new"))
    assert back.model.config == s1.model.config and back.model.query_reads_frames
    old = parts["state_model"].stage1
    path = save_stage1(old, tmp_path / "old")
    meta = json.loads((path / "stage1.json").read_text())
    del meta["config"]["query_input"]  # a checkpoint from before the field
    (path / "stage1.json").write_text(json.dumps(meta))
    loaded = load_stage1(path)
    assert loaded.model.config.query_input == "state" and not loaded.model.query_reads_frames
    assert loaded.model.query.net[0].in_features == 39 + 384


def test_a_frame_query_needs_the_first_frame(parts):
    online = OnlinePrior(parts["frame_model"], EMBED)
    with pytest.raises(PolicyInputError, match="retrieval query reads the first frame"):
        online.begin(parts["state"][None], [parts["instruction"]])
