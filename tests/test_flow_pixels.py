"""The frame-reading flow policy (``BehaviorVLAConfig.flow_obs``): every table-3 row can see pixels.

Real MuJoCo frames (32x32, scripted-expert demos of reach and push), tiny models, a dozen stage-2
steps. The default (``flow_obs="state"``) is checked against numbers recorded from the code before
the option existed.
"""

from __future__ import annotations

import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

from behavior_support import hand_rollout, record_pixel_episode
from pipeline_support import HASH
from vlapro_envs.experts import make_expert
from vlapro_envs.policies.base import InstructionEncoder
from vlapro_envs.policies.behavior_data import BehaviorSequences
from vlapro_envs.policies.behavior_config import ABLATIONS, PROPRIO_DIMS, BehaviorVLAConfig
from vlapro_envs.policies.behavior_vla import BehaviorVLA, build_prototype_bank, load_behavior_vla, save_behavior_vla
from vlapro_envs.errors import ConfigError
from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy
from vlapro_envs.policies.stage2 import train_stage2
from vlapro_envs.policies.flow import FlowConfig, FlowPolicy, FrameShapeError
from vlapro_envs.policies.stage1 import Stage1Config, train_stage1
from vlapro_envs.policies.vbe import VBEConfig

EMBED = InstructionEncoder(HASH)
HW = 32


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _record(task, seed, steps=20, **visual):
    return record_pixel_episode(task, seed, steps=steps, size=HW, **visual)


def _s1_cfg(vision="state"):
    return Stage1Config(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2, vision=vision, cnn_width=4), steps=3,
                        batch_size=4, head_hidden=16, head_out=8, query_hidden=16, lr=3e-3, vision_lr=3e-3,
                        progress=False)


def _cfg(name, flow_obs="pixels", **kw):
    v, p = ABLATIONS[name]
    base = dict(use_vbe=v, use_pbd=p, steps=12, batch_size=16, lr=3e-3, flow_hidden=16, flow_layers=1, pbd_hidden=16,
                context_hidden=16, context_dim=8, K=2, horizon=4, euler_steps=3, progress=False, flow_obs=flow_obs,
                flow_cnn_width=4, flow_image_dim=8)
    base.update(kw)
    return BehaviorVLAConfig(**base)


@pytest.fixture(scope="module")
def demos():
    """Two real pixel demos per task, a state-VBE stage 1 and its bank, and one scene seen clean and randomised."""
    torch.set_num_threads(1)
    eps = [_record(t, s) for t in ("reach", "push") for s in (0, 1)]
    data = BehaviorSequences(eps, frame_skip=4, pixels=True)
    s1 = train_stage1(data, EMBED, _s1_cfg())
    bank = build_prototype_bank(s1, data, EMBED)
    scene = {}
    for key, visual in (("clean", {}), ("shifted", {"visual": "randomized"})):
        env = gym.make("VLAPro/reach-v0", obs_mode="state+pixels", height=HW, width=HW, **visual)
        obs, info = env.reset(seed=7)
        env.close()
        scene[key] = obs
    scene["instruction"] = info["instruction"]
    return data, s1, bank, scene


def _model(demos, name, flow_obs="pixels", stage1=None, **kw):
    data, s1, bank, _ = demos
    cfg = _cfg(name, flow_obs, **kw)
    s1 = stage1 or s1
    m = BehaviorVLA(cfg, obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled,
                    stage1=s1 if cfg.use_vbe else None,
                    bank=(build_prototype_bank(s1, data, EMBED) if stage1 else bank) if cfg.use_vbe else None)
    train_stage2(m, data, EMBED)
    return m


def _chunk(model, state, frames, instruction, steps=4):
    """A whole chunk of actions for B envs that share one state and flow-noise seed but see ``frames``."""
    B = len(frames)
    pol = BehaviorVLAPolicy(model, EMBED)
    pol.reset(np.repeat(state[None], B, 0), [instruction] * B, seeds=[0] * B, pixels=np.stack(frames))
    return np.stack([pol.act(np.repeat(state[None], B, 0), np.stack(frames)) for _ in range(steps)])


# -- (a) the frame reaches the actions in pixels mode, and only there -----------------------------


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_actions_follow_the_frame_only_when_the_flow_reads_pixels(demos, name):
    _, _, _, scene = demos
    clean, shifted = scene["clean"], scene["shifted"]
    np.testing.assert_array_equal(clean["state"], shifted["state"])  # visual randomisation leaves the state alone
    assert not np.array_equal(clean["pixels"], shifted["pixels"])
    frames = [clean["pixels"], shifted["pixels"]]
    px = _model(demos, name, "pixels")
    assert px.flow_reads_pixels and px.needs_pixels and px.image_shape == (HW, HW)
    # each frame in a batch of its own: the same computation for both, so only the frame can differ
    # (rows of one batch need not agree bitwise: a CPU's matmul kernels may sum rows in different orders)
    a = [_chunk(px, clean["state"], [f], scene["instruction"]) for f in frames]
    # same state, same noise, another frame: other actions (a small change after 12 steps, but far above
    # float32 rounding, and the state flow below gives bitwise equal actions)
    assert np.abs(a[0] - a[1]).max() > 1e-6
    st = _model(demos, name, "state")
    assert not st.flow_reads_pixels and not st.needs_pixels
    b = [_chunk(st, clean["state"], [f], scene["instruction"]) for f in frames]
    np.testing.assert_array_equal(b[0], b[1])  # the state flow (and the state VBE) never read the frame


def test_pixels_mode_keeps_proprioception_and_drops_object_positions():
    cfg = dict(obs_dim=39, instruction_dim=8, horizon=4, hidden=16, n_layers=1, vision="pixels", cnn_width=4,
               image_dim=8)
    pol = FlowPolicy(FlowConfig(**cfg, state_dims=PROPRIO_DIMS), seed=0)
    full = FlowPolicy(FlowConfig(**cfg), seed=0)
    assert pol.cond_net[0].in_features == len(PROPRIO_DIMS) + 8 + 8
    assert full.cond_net[0].in_features == 39 + 8 + 8
    obs, instr = torch.zeros(1, 39), torch.ones(1, 8)
    frame = torch.randint(0, 255, (1, 3, HW, HW), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)
    base = pol.condition(obs, instr, pixels=frame)
    obj = obs.clone()
    obj[0, [4, 5, 6, 36, 37, 38]] = 0.3  # object and goal positions: not read
    assert torch.equal(pol.condition(obj, instr, pixels=frame), base)
    assert not torch.equal(full.condition(obj, instr, pixels=frame), full.condition(obs, instr, pixels=frame))
    hand = obs.clone()
    hand[0, 0] = 0.3  # hand position: read
    assert not torch.equal(pol.condition(hand, instr, pixels=frame), base)
    assert not torch.equal(pol.condition(obs, instr, pixels=255 - frame), base)


# -- (b) checkpoints ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name, vbe_vision", [("flow", "state"), ("behaviorvla", "pixels")])
def test_checkpoint_round_trip_gives_identical_actions(demos, tmp_path, name, vbe_vision):
    data, _, _, scene = demos
    s1 = train_stage1(data, EMBED, _s1_cfg(vbe_vision)) if vbe_vision == "pixels" else None
    m = _model(demos, name, "pixels", stage1=s1)
    save_behavior_vla(m, tmp_path / name)
    meta = json.loads((tmp_path / name / "behavior_vla.json").read_text())
    assert meta["config"]["flow_obs"] == "pixels"
    back = load_behavior_vla(tmp_path / name)
    assert back.config == m.config and back.flow.config == m.flow.config
    assert back.flow.config.state_dims == PROPRIO_DIMS and back.flow.image_shape == (HW, HW)
    frames = [scene["clean"]["pixels"], scene["shifted"]["pixels"]]
    np.testing.assert_array_equal(_chunk(back, scene["clean"]["state"], frames, scene["instruction"]),
                                  _chunk(m, scene["clean"]["state"], frames, scene["instruction"]))


def test_flow_config_round_trips_the_new_fields():
    cfg = FlowConfig(vision="pixels", state_dims=(0, 3, 18), cnn_width=4, image_dim=8)
    assert FlowConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    for kw, field in ((dict(vision="rgb"), "vision"), (dict(state_dims=(0, 39)), "state_dims"),
                      (dict(state_dims=(1, 1)), "state_dims"), (dict(state_dims=()), "state_dims"),
                      (dict(image_dim=0), "image_dim")):
        with pytest.raises(ConfigError) as ei:
            FlowConfig(**kw)
        assert ei.value.field == f"FlowConfig.{field}"
    assert FlowConfig(vision="pixels", state_dims=()).state_width == 0  # the frame alone
    with pytest.raises(ConfigError, match="flow_obs"):
        BehaviorVLAConfig(flow_obs="rgb")


# -- (c) wrong frames --------------------------------------------------------------------------------


def test_wrong_frames_raise_a_typed_error_naming_the_expected_shape(demos):
    data, _, _, scene = demos
    m = _model(demos, "flow+pbd", "pixels", steps=2)
    state = np.repeat(scene["clean"]["state"][None], 2, 0)
    pol = BehaviorVLAPolicy(m, EMBED)
    pol.reset(state, [scene["instruction"]] * 2)
    small = np.zeros((2, 16, 16, 3), np.uint8)
    with pytest.raises(FrameShapeError, match=r"\(2, 32, 32, 3\)") as ei:
        pol.act(state, small)
    assert isinstance(ei.value, ValueError) and ei.value.expected == (2, HW, HW, 3) and ei.value.got == small.shape
    assert "height=32, width=32" in str(ei.value)
    with pytest.raises(FrameShapeError):
        pol.act(state, np.zeros((1, HW, HW, 3), np.uint8))  # one frame for two envs
    with pytest.raises(ValueError, match="flow reads frames"):
        pol.act(state)
    with pytest.raises(FrameShapeError, match=r"\(1, 3, 32, 32\)"):
        m.flow.sample(torch.zeros(1, 39), torch.zeros(1, 384), pixels=torch.zeros(1, 3, 16, 16))
    with pytest.raises(ValueError, match="pixels given"):
        _model(demos, "flow", "state", steps=1).flow.condition(torch.zeros(1, 39), torch.zeros(1, 384),
                                                               pixels=torch.zeros(1, 3, HW, HW))
    # training: frames of another size than the model's, or no frames at all
    eps = [{"observations": {"state": s, "pixels": p[:, :16, :16]}, "actions": a, "task": t, "instruction": i}
           for s, p, a, t, i in zip(data.obs, data.pixels, data.actions, data.task_names, data.instructions)]
    with pytest.raises(FrameShapeError, match="32x32"):
        train_stage2(m, BehaviorSequences(eps, frame_skip=4, pixels=True), EMBED)
    with pytest.raises(ConfigError, match="pixels=True"):
        train_stage2(m, BehaviorSequences([{**e, "observations": e["observations"]["state"]} for e in eps]), EMBED)


# -- (d) the default is today's state flow, number for number -----------------------------------------

# recorded with the code before flow_obs existed (same setup as below)
GOLDEN_FLOW = [-0.38121, 0.52829, -0.58435, -0.93273, -1.31832, -0.54722, 0.05673, -0.01754, -0.81606, -1.358,
               -1.0022, -0.45757, -0.04869, -0.47128, -0.18572, 0.26636, 0.28077, 1.36144, 0.18258, -0.3866, 0.38923,
               0.90652, 0.45651, 1.37542, 0.02663, 0.11587, -0.17953, 0.06487, 0.89262, 0.61117, 0.76265, 1.15322]
GOLDEN_KEYS = ['action_embed.bias', 'action_embed.weight', 'blocks.0.cond.bias', 'blocks.0.cond.weight',
               'blocks.0.fc1.bias', 'blocks.0.fc1.weight', 'blocks.0.fc2.bias', 'blocks.0.fc2.weight',
               'blocks.0.norm.bias', 'blocks.0.norm.weight', 'cond_net.0.bias', 'cond_net.0.weight', 'cond_net.2.bias',
               'cond_net.2.weight', 'in_proj.bias', 'in_proj.weight', 'obs_mean', 'obs_std', 'out.bias', 'out.weight',
               'out_norm.bias', 'out_norm.weight', 'time_net.0.bias', 'time_net.0.weight', 'time_net.2.bias',
               'time_net.2.weight']
GOLDEN_ROWS = {
    "flow": (1.129951, [-1, -1, -0.37457, -0.51859, -1, -0.06579, -0.20959, -1, 0.53772, 0.62953, 0.27543, -1, 0.01887,
                        -0.48272, -0.45744, -1, 0.45291, -1, 0.04481, 0.14079, -0.50193, -0.12643, -0.95503, -0.12284,
                        -0.16106, 1, 0.31121, -0.9656, 0.09842, 1, -0.24956, 0.18302, -1, -1, 0.60949, 0.27608,
                        -0.23184, -1, 0.81875, -0.04638, 0.3337, -1, 0.13823, 1, 0.53099, 0.17566, -0.60233,
                        0.55392]),
    "flow+pbd": (23.92363, [-1, -1, -0.13963, -0.96224, -0.6613, -0.09262, -0.25271, -1, 0.48539, 0.60827, 0.14081, -1,
                            0.21665, 0.00901, -0.80277, -1, 0.63801, -1, 0.21567, -0.41221, -0.7078, 0.19747, -0.32619,
                            -0.21354, -0.096, 1, 1, -0.53928, -0.37562, 1, 0.58047, 0.76015, -1, -1, 0.60183, 0.66231,
                            -0.36882, -1, 0.64225, 0.69913, 0.33119, -1, 0.05983, 1, 0.89737, 0.83913, -0.20616, 1]),
    "behaviorvla": (15.188014, [-1, -1, -0.04656, -0.72686, -0.93909, -0.44476, -0.04121, -0.87319, 0.41103, 0.67728,
                                -0.28952, -1, -0.23797, -0.48188, -1, -1, -0.12639, -1, 0.29024, -0.46742, -0.62389, 1,
                                -0.15491, -0.12799, -0.29632, 0.92672, 1, -0.80632, -0.42082, 1, 0.36362, 0.91049,
                                -0.95637, -1, 0.59399, 0.4705, -0.66867, -1, 0.72509, 0.13489, 0.37218, -1, -0.33958,
                                1, 1, 0.54087, -0.28777, 1]),
}


def _synthetic():
    rng = np.random.default_rng(0)
    eps = []
    for k, task in enumerate(("a", "b")):
        for _ in range(2):
            obs = np.cumsum(rng.normal(size=(19, 39)) * 0.05, 0) + k
            act = np.tanh(rng.normal(size=(18, 4)) * 0.5 + (0.5 if k else -0.5)).astype(np.float32)
            eps.append({"observations": obs, "actions": act, "task": task, "instruction": f"do {task}"})
    return BehaviorSequences(eps, frame_skip=4)


def test_default_config_gives_the_state_flow_of_before(tmp_path):
    assert BehaviorVLAConfig().flow_obs == "state" and FlowConfig().vision == "state"
    pol = FlowPolicy(FlowConfig(obs_dim=39, instruction_dim=8, horizon=4, hidden=16, n_layers=1), seed=0)
    assert sorted(pol.state_dict()) == GOLDEN_KEYS and not pol.reads_pixels and pol.image_shape is None
    obs, instr = torch.linspace(-1, 1, 2 * 39).reshape(2, 39), torch.linspace(0, 1, 16).reshape(2, 8)
    a = pol.sample(obs, instr, steps=3, noise=torch.linspace(-1, 1, 32).reshape(2, 4, 4))
    np.testing.assert_allclose(a.flatten().numpy(), GOLDEN_FLOW, atol=1e-4)

    data = _synthetic()
    s1 = train_stage1(data, EMBED, replace(_s1_cfg(), steps=3))
    bank = build_prototype_bank(s1, data, EMBED)
    for name, (loss, actions) in GOLDEN_ROWS.items():
        v, p = ABLATIONS[name]
        cfg = BehaviorVLAConfig(use_vbe=v, use_pbd=p, steps=12, batch_size=16, lr=3e-3, flow_hidden=16, flow_layers=1,
                                pbd_hidden=16, context_hidden=16, context_dim=8, K=2, horizon=4, euler_steps=3,
                                progress=False)
        m = BehaviorVLA(cfg, obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled,
                        stage1=s1 if v else None, bank=bank if v else None)
        log = train_stage2(m, data, EMBED)

        def run(model):
            pol = BehaviorVLAPolicy(model, EMBED)
            pol.reset(np.stack([data.obs[0][0], data.obs[2][0]]), [data.instructions[0], data.instructions[2]],
                      seeds=[0, 1])
            return np.stack([pol.act(np.stack([data.obs[0][t], data.obs[2][t]])) for t in range(6)])

        assert abs(log[-1]["loss"] - loss) < 1e-4, name
        np.testing.assert_allclose(run(m).flatten(), actions, atol=1e-4, err_msg=name)
        if name == "flow":  # a checkpoint written before the field existed loads as the state flow
            save_behavior_vla(m, tmp_path / name)
            meta_file = tmp_path / name / "behavior_vla.json"
            meta = json.loads(meta_file.read_text())
            for k in ("flow_obs", "flow_cnn_width", "flow_image_dim"):
                del meta["config"][k]
            meta_file.write_text(json.dumps(meta))
            back = load_behavior_vla(tmp_path / name)
            assert back.config.flow_obs == "state"
            np.testing.assert_array_equal(run(back), run(m))


def test_the_engine_runs_a_pixel_flow_row_on_frame_envs(demos, tmp_path):
    """A behaviorvla job whose flow (not its VBE) reads frames gets state+pixels envs at the training frame size."""
    from vlapro_envs.experiments.engine import Job, Method, run_job

    model = _model(demos, "flow", "pixels")
    path = save_behavior_vla(model, tmp_path / "flow-px")
    recs = run_job(Job(Method("behaviorvla"), "reach", (3, 4), 0, str(path), max_steps=8, options=(("embedder", "hash"),)))
    _same_as_by_hand(recs, model, path, (3, 4), 8)
    again = run_job(Job(Method("behaviorvla"), "reach", (3, 4), 0, str(path), max_steps=8, options=(("embedder", "hash"),)))
    assert [r.to_dict() for r in again] == [r.to_dict() for r in recs]  # seeded: same episodes
    # the frames reach the actions: the same seeds in randomised scenes (same states, other pixels) act otherwise
    shifted = [hand_rollout(model, EMBED, "reach", s, 8, obs_mode="state+pixels", height=HW, width=HW,
                            visual="randomized") for s in (3, 4)]
    clean = [hand_rollout(model, EMBED, "reach", s, 8, obs_mode="state+pixels", height=HW, width=HW) for s in (3, 4)]
    assert all(np.abs(a["actions"] - b["actions"]).max() > 1e-6 for a, b in zip(shifted, clean))


def _same_as_by_hand(recs, model, path, seeds, max_steps):
    """The engine's records equal the model stepped by hand on 32x32 state+pixels envs: bit for bit for a
    one-episode job (the same computation), to rounding for the batched one."""
    from vlapro_envs.experiments.engine import Job, Method, run_job

    for r, s in zip(recs, seeds):
        hand = hand_rollout(model, EMBED, "reach", s, max_steps, obs_mode="state+pixels", height=HW, width=HW)
        (alone,) = run_job(Job(Method("behaviorvla"), "reach", (s,), 0, str(path), max_steps=max_steps,
                               options=(("embedder", "hash"),)))
        assert (alone.seed, alone.success, alone.steps, alone.reward) == (s, hand["success"], hand["steps"], hand["reward"])
        assert (r.seed, r.success, r.steps) == (s, hand["success"], hand["steps"])
        assert abs(r.reward - hand["reward"]) < 1e-3 * max(1.0, abs(hand["reward"]))  # batched matmuls may round differently


# -- (e) the frame encoder pretrained on the demo states (flow_image_pretrain) ------------------------


def _encoder_state(m):
    return {k: v.clone() for k, v in m.flow.image_encoder.state_dict().items()}


def test_pretrained_frame_encoder_learns_the_targets_and_a_frozen_one_stays_fixed(demos, tmp_path):
    data, _, _, scene = demos
    pre = dict(flow_image_pretrain=150, flow_image_targets=(0, 1, 2), flow_cnn_width=8, flow_image_dim=16)  # the hand
    untrained = BehaviorVLA(_cfg("flow", **pre), obs_dim=39, action_dim=4, instruction_dim=384,
                            pooled=data.pooled)
    m = _model(demos, "flow", **pre, flow_image_frozen=True)
    losses = [r["readout"] for r in m.readout_log]
    assert m.readout_log[-1]["step"] == 149 and np.mean(losses[-2:]) < 0.8 * losses[0]
    # the frozen encoder is the one pretraining left: stage 2 changed the flow, not the encoder
    again = _model(demos, "flow", **pre, flow_image_frozen=True, steps=1)
    for k, v in _encoder_state(m).items():
        torch.testing.assert_close(v, again.flow.image_encoder.state_dict()[k], rtol=0, atol=0)
    head = {k: v for k, v in m.flow.state_dict().items() if not k.startswith("image_encoder.")}
    assert any(not torch.equal(v, again.flow.state_dict()[k]) for k, v in head.items())
    assert not any(torch.equal(v, untrained.flow.image_encoder.state_dict()[k]) for k, v in _encoder_state(m).items()
                   if v.numel() > 1)
    # the seed alone decides the pretraining: another global random stream gives the same encoder
    torch.manual_seed(123)
    other = _model(demos, "flow", **pre, flow_image_frozen=True, steps=1)
    for k, v in _encoder_state(m).items():
        torch.testing.assert_close(v, other.flow.image_encoder.state_dict()[k], rtol=0, atol=0)
    # not frozen: stage 2 goes on training the encoder
    free = _model(demos, "flow", flow_image_pretrain=5, steps=6)
    once = _model(demos, "flow", flow_image_pretrain=5, steps=1)
    assert any(not torch.equal(v, once.flow.image_encoder.state_dict()[k]) for k, v in _encoder_state(free).items())
    save_behavior_vla(m, tmp_path / "m")
    back = load_behavior_vla(tmp_path / "m")
    assert back.config == m.config and back.readout_log == m.readout_log
    frames = [scene["clean"]["pixels"], scene["shifted"]["pixels"]]
    np.testing.assert_array_equal(_chunk(back, scene["clean"]["state"], frames, scene["instruction"]),
                                  _chunk(m, scene["clean"]["state"], frames, scene["instruction"]))


def test_pretraining_options_refuse_bad_input(demos):
    for kw, field in ((dict(flow_image_frozen=True), "flow_image_frozen"),
                      (dict(flow_image_pretrain=-1), "flow_image_pretrain"),
                      (dict(flow_image_pretrain=5, flow_obs="state"), "flow_image_pretrain"),
                      (dict(flow_image_targets=()), "flow_image_targets"),
                      (dict(flow_image_targets=(4, 4)), "flow_image_targets")):
        with pytest.raises(ConfigError) as ei:
            _cfg("flow", **kw)
        assert ei.value.field == f"BehaviorVLAConfig.{field}"
    cfg = _cfg("flow", flow_image_pretrain=5, flow_image_targets=[4, 5])  # JSON lists read back as tuples
    assert cfg.flow_image_targets == (4, 5)
    assert BehaviorVLAConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match=r"indices \[39\] are outside the 39-dim state"):
        _model(demos, "flow", flow_image_pretrain=5, flow_image_targets=(4, 39))


# -- (f) the pretraining's readout kept: a state policy acting on positions read from frames --------


@pytest.fixture(scope="module")
def readout_model(demos):
    """A flow whose frozen frame encoder was pretrained to read the hand's xyz (slots 0-2) from frames."""
    return _model(demos, "flow", flow_image_pretrain=150, flow_image_targets=(0, 1, 2), flow_cnn_width=8,
                  flow_image_dim=16, flow_image_frozen=True, steps=1)


def test_the_kept_readout_reads_the_targets_in_state_units(demos, readout_model, tmp_path):
    data = demos[0]
    m = readout_model
    frames = np.concatenate(data.pixels)
    truth = np.concatenate(data.obs)[:, :3]
    std = truth.std(0)
    err = (((m.read_targets(frames) - truth) / std) ** 2).mean()
    assert err < 0.8 * m.readout_log[0]["readout"]  # in state units: mean and scale restored
    save_behavior_vla(m, tmp_path / "m")
    back = load_behavior_vla(tmp_path / "m")
    assert back.has_frame_readout
    np.testing.assert_array_equal(back.read_targets(frames[:5]), m.read_targets(frames[:5]))
    plain = _model(demos, "flow", steps=1)
    assert not plain.has_frame_readout
    with pytest.raises(ConfigError, match="keeps no frame readout"):
        plain.read_targets(frames[:2])


def test_a_pretrained_checkpoint_without_the_readout_still_loads(readout_model, tmp_path):
    import copy

    old = copy.deepcopy(readout_model)  # saved as the build before the readout was kept saved it
    old.readout_head = None
    del old.readout_mean, old.readout_std
    path = save_behavior_vla(old, tmp_path / "m")
    back = load_behavior_vla(path)
    assert back.config.flow_image_pretrain == 150 and not back.has_frame_readout
    for k, v in readout_model.flow.state_dict().items():
        torch.testing.assert_close(back.flow.state_dict()[k], v, rtol=0, atol=0)


def test_perceived_state_replaces_the_read_slots_and_their_previous_frame_copies(readout_model):
    from vlapro_envs.wrappers import PerceivedStateWrapper

    m = readout_model
    base = gym.make("VLAPro/reach-v0", obs_mode="state+pixels", height=HW, width=HW, max_episode_steps=5)
    env = PerceivedStateWrapper(base, m)
    assert env.observation_space == base.observation_space["state"] and env.spec is None
    import warnings

    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # wrapped-env advice, not failures
        check_env(env, skip_render_check=True)
    sb3_check_env(env)  # a flat Box: any SB3 state policy runs on it
    obs, _ = env.reset(seed=3)
    prev = env.last_reading.copy()
    assert obs.shape == (39,) and env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs[:3], prev)
    np.testing.assert_array_equal(obs[18:21], prev)  # at reset the previous frame is the current one
    ref = gym.make("VLAPro/reach-v0", obs_mode="state+pixels", height=HW, width=HW, max_episode_steps=5)
    true, _ = ref.reset(seed=3)
    keep = [i for i in range(39) if i not in (0, 1, 2, 18, 19, 20)]
    np.testing.assert_array_equal(obs[keep], true["state"][keep])
    np.testing.assert_array_equal(prev, m.read_targets(true["pixels"][None])[0])
    first_true = true["state"][:3].copy()
    a = np.array([0.5, -0.5, 0.2, 0.0], np.float32)
    obs, _, _, _, info = env.step(a)
    true, *_ = ref.step(a)
    np.testing.assert_array_equal(obs[:3], m.read_targets(true["pixels"][None])[0])
    np.testing.assert_array_equal(obs[18:21], prev)  # the previous step's reading
    np.testing.assert_array_equal(obs[keep], true["state"][keep])
    seen = info["perceived_state"]
    np.testing.assert_array_equal(seen["read"], obs[:3])
    np.testing.assert_array_equal(seen["true"], true["state"][:3])
    first = np.abs(prev - first_true)
    np.testing.assert_allclose(seen["mean_abs_error"], (first + np.abs(obs[:3] - true["state"][:3])) / 2, rtol=1e-6)
    # a subset of the readout's slots: the others keep the simulator's values
    part = PerceivedStateWrapper(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", height=HW, width=HW), m, slots=(1,))
    obs, info = part.reset(seed=3)
    true, _ = ref.reset(seed=3)
    np.testing.assert_array_equal(obs[1], m.read_targets(true["pixels"][None])[0][1])
    np.testing.assert_array_equal(obs[19], obs[1])
    keep = [i for i in range(39) if i not in (1, 19)]
    np.testing.assert_array_equal(obs[keep], true["state"][keep])
    assert info["perceived_state"]["slots"] == [1]
    for bad in ((), (4,), (1, 1)):
        with pytest.raises(ValueError, match=r"distinct slots the readout reads, \[0, 1, 2\]"):
            PerceivedStateWrapper(part.env, m, slots=bad)
    for e in (env, ref, part):
        e.close()


def test_perceived_state_refuses_envs_and_models_it_cannot_read(demos, readout_model):
    from vlapro_envs.wrappers import PerceivedStateWrapper

    state_env = gym.make("VLAPro/reach-v0")
    with pytest.raises(TypeError, match="obs_mode='state\\+pixels'"):
        PerceivedStateWrapper(state_env, readout_model)
    px = gym.make("VLAPro/reach-v0", obs_mode="state+pixels", height=HW, width=HW)
    with pytest.raises(TypeError, match="flow_image_pretrain > 0"):
        PerceivedStateWrapper(px, _model(demos, "flow", steps=1))
    big = gym.make("VLAPro/reach-v0", obs_mode="state+pixels", height=2 * HW, width=2 * HW)
    with pytest.raises(ValueError, match=f"height={HW}, width={HW}"):
        PerceivedStateWrapper(big, readout_model)
    for e in (state_env, px, big):
        e.close()


def test_the_engine_runs_a_state_model_on_positions_read_from_frames(demos, readout_model, tmp_path):
    from vlapro_envs.experiments.behavior import BehaviorBuildError
    from vlapro_envs.experiments.engine import Job, Method, run_job

    state = save_behavior_vla(_model(demos, "flow", "state"), tmp_path / "state")
    reader = save_behavior_vla(readout_model, tmp_path / "reader")
    opts = (("embedder", "hash"),)

    def job(run, **extra):
        return Job(Method("behaviorvla"), "reach", (3, 4), 0, str(run), max_steps=8, options=opts + tuple(extra.items()))

    plain = run_job(job(state))
    fed = run_job(job(state, positions_from=str(reader)))
    assert [r.steps for r in fed] == [8, 8]
    assert all(r.extra["perceived_slots"] == [0, 1, 2] and len(r.extra["perceived_mean_abs_error"]) == 3 for r in fed)
    assert all(0 < e < 1 for r in fed for e in r.extra["perceived_mean_abs_error"])  # metres
    only_y = run_job(job(state, positions_from=str(reader), positions_slots=(1,)))
    assert [r.extra["perceived_slots"] for r in only_y] == [[1], [1]]
    assert [r.reward for r in fed] != [r.reward for r in plain]  # the read hand position reaches the actions
    assert [r.to_dict() for r in run_job(job(state, positions_from=str(reader)))] == [r.to_dict() for r in fed]
    with pytest.raises(BehaviorBuildError, match="keeps no frame readout"):
        run_job(job(state, positions_from=str(state)))
    with pytest.raises(BehaviorBuildError, match="reads frames itself"):
        run_job(job(reader, positions_from=str(reader)))


def test_wandering_frames_show_the_hand_away_from_its_start_and_are_seeded():
    from vlapro_envs.experiments.behavior import wandering_frames

    frames, states = wandering_frames(["reach"], 2, frame_size=HW, waypoints=1, steps=6, seed=9)
    assert frames.shape == (2 * 7, HW, HW, 3) and frames.dtype == np.uint8 and states.shape == (14, 39)
    assert np.linalg.norm(states[6, :3] - states[0, :3]) > 0.02  # the hand went somewhere
    again, again_states = wandering_frames(["reach"], 2, frame_size=HW, waypoints=1, steps=6, seed=9)
    np.testing.assert_array_equal(again, frames)
    np.testing.assert_array_equal(again_states, states)
    other, _ = wandering_frames(["reach"], 2, frame_size=HW, waypoints=1, steps=6, seed=10)
    assert not np.array_equal(other, frames)
    varied, varied_states = wandering_frames(["reach"], 2, frame_size=HW, waypoints=1, steps=6, seed=9,
                                             visual="randomized")
    np.testing.assert_array_equal(varied_states, states)  # the look changes the frames, not the scene's physics
    assert np.abs(varied.astype(int) - frames).mean() > 5.0
    np.testing.assert_array_equal(wandering_frames(["reach"], 2, frame_size=HW, waypoints=1, steps=6, seed=9,
                                                   visual="randomized")[0], varied)


def test_expert_frames_follow_the_scripted_expert_in_any_look_and_are_seeded():
    from vlapro_envs.experiments.behavior import BehaviorBuildError, expert_frames

    frames, states = expert_frames(["reach"], 2, frame_size=HW, seed=9, every=3, max_steps=12)
    assert frames.shape == (2 * 4, HW, HW, 3) and frames.dtype == np.uint8 and states.shape == (8, 39)
    env = gym.make("VLAPro/reach-v0", max_episode_steps=12)
    obs, _ = env.reset(seed=9)
    expert, want = make_expert("reach"), []
    for t in range(12):  # the expert's own episode, every 3rd step
        if t % 3 == 0:
            want.append(obs)
        obs = env.step(expert(obs))[0]
    np.testing.assert_allclose(states[:4], np.stack(want), atol=1e-6)
    np.testing.assert_array_equal(expert_frames(["reach"], 2, frame_size=HW, seed=9, every=3, max_steps=12)[0], frames)
    varied, varied_states = expert_frames(["reach"], 2, frame_size=HW, seed=9, every=3, max_steps=12,
                                          visual="randomized")
    np.testing.assert_array_equal(varied_states, states)  # the look changes the frames, not the physics
    assert np.abs(varied.astype(int) - frames).mean() > 5.0
    with pytest.raises(BehaviorBuildError, match="every must be an int >= 1"):
        expert_frames(["reach"], 1, frame_size=HW, every=0)


def test_extra_pretraining_frames_join_the_readout_and_bad_ones_are_refused(demos):
    data = demos[0]
    pre = dict(flow_image_pretrain=20, flow_image_targets=(0, 1, 2), flow_image_frozen=True, steps=1)
    frames, states = np.concatenate(data.pixels)[:6], np.concatenate(data.obs)[:6].copy()
    states[:, :3] += 1.0  # labels far from the demos': the statistics and the encoder must see them
    plain = _model(demos, "flow", **pre)
    cfg = _cfg("flow", **pre)

    def build():
        return BehaviorVLA(cfg, obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled)

    m = build()
    train_stage2(m, data, EMBED, pretrain_frames=(frames, states))
    extra_mean = torch.from_numpy(states[:, :3].mean(0))
    assert bool(((m.readout_mean > plain.readout_mean) & (m.readout_mean < extra_mean)).all())  # the pooled rows
    assert any(not torch.equal(v, plain.flow.image_encoder.state_dict()[k]) for k, v in _encoder_state(m).items())
    with pytest.raises(ValueError, match=r"states must be \(N, 39\) for N = 6"):
        train_stage2(build(), data, EMBED, pretrain_frames=(frames, states[:, :5]))
    with pytest.raises(FrameShapeError):
        train_stage2(build(), data, EMBED, pretrain_frames=(frames[:, :16, :16], states))
    with pytest.raises(ConfigError, match="pretrains no frame encoder"):
        bare = BehaviorVLA(_cfg("flow", steps=1), obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled)
        train_stage2(bare, data, EMBED, pretrain_frames=(frames, states))


# -- (g) one pretrained frame encoder shared by a table's rows -------------------------------------


def test_a_shared_frame_encoder_equals_the_flow_rows_own_and_is_copied_into_every_row(demos, tmp_path):
    from vlapro_envs.policies.frame_encoder import PretrainedFrameEncoder, load_frame_encoder, save_frame_encoder
    from vlapro_envs.policies.stage2 import pretrain_shared_frame_encoder

    data = demos[0]
    pre = dict(flow_image_pretrain=20, flow_image_targets=(0, 1, 2), flow_image_frozen=True, steps=3)
    frames, states = np.concatenate(data.pixels)[:6], np.concatenate(data.obs)[:6]

    def bare(name, **kw):
        c = _cfg(name, **{**pre, **kw})
        return BehaviorVLA(c, obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled,
                           stage1=demos[1] if c.use_vbe else None, bank=demos[2] if c.use_vbe else None)

    enc = pretrain_shared_frame_encoder(bare("flow"), data, EMBED, pretrain_frames=(frames, states))
    assert enc.extra_frames == 6 and enc.readout_log[-1]["step"] == 19
    save_frame_encoder(enc, tmp_path / "enc")
    back = load_frame_encoder(tmp_path / "enc")
    assert back.recipe == enc.recipe and back.image_shape == enc.image_shape and back.readout_log == enc.readout_log
    for k, v in enc.tensors.items():
        assert torch.equal(v, back.tensors[k])
    with pytest.raises(FrameShapeError):
        back.read_targets(frames[:, :8])
    # the plain flow row on the copy is the flow row that pretrained itself, weight for weight
    own = bare("flow")
    train_stage2(own, data, EMBED, pretrain_frames=(frames, states))
    shared = bare("flow")
    train_stage2(shared, data, EMBED, frame_encoder=back)
    for k, v in own.state_dict().items():
        assert torch.equal(v, shared.state_dict()[k]), k
    assert shared.readout_log == own.readout_log
    # a PBD row pretraining itself draws another encoder; on the copy it reads frames as the flow row does
    pbd_own = bare("flow+pbd")
    train_stage2(pbd_own, data, EMBED, pretrain_frames=(frames, states))
    pbd = bare("flow+pbd")
    train_stage2(pbd, data, EMBED, frame_encoder=back)
    assert any(not torch.equal(v, pbd_own.flow.image_encoder.state_dict()[k]) for k, v in _encoder_state(own).items())
    for k, v in _encoder_state(own).items():
        assert torch.equal(v, pbd.flow.image_encoder.state_dict()[k])
    torch.testing.assert_close(pbd.read_targets(frames), own.read_targets(frames), rtol=0, atol=0)
    np.testing.assert_allclose(back.read_targets(frames), own.read_targets(frames), rtol=0, atol=1e-6)  # no model needed
    # refused: another recipe, another frame size, a model that pretrains nothing, both sources at once
    with pytest.raises(ConfigError, match="flow_image_pretrain 20 vs 21"):
        train_stage2(bare("flow", flow_image_pretrain=21), data, EMBED, frame_encoder=back)
    with pytest.raises(ConfigError, match="other settings"):
        train_stage2(bare("flow", seed=1), data, EMBED, frame_encoder=back)
    small = PretrainedFrameEncoder(back.recipe, (16, 16), back.tensors, back.readout_log)
    with pytest.raises(ConfigError, match=r"pretrained on \(16, 16\) frames"):
        train_stage2(bare("flow"), data, EMBED, frame_encoder=small)
    with pytest.raises(ConfigError, match="pretrains no frame encoder"):
        plain = BehaviorVLA(_cfg("flow", steps=1), obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled)
        train_stage2(plain, data, EMBED, frame_encoder=back)
    with pytest.raises(ValueError, match="not both"):
        train_stage2(bare("flow"), data, EMBED, frame_encoder=back, pretrain_frames=(frames, states))
    with pytest.raises(ConfigError, match="no pretrained frame encoder"):
        PretrainedFrameEncoder.from_model(bare("flow"))


def test_build_behavior_gives_every_pretraining_row_the_built_frame_encoder(demos, tmp_path):
    from vlapro_envs.experiments.behavior import BehaviorBuildError, build_behavior, build_frame_encoder

    eps = [_record(t, 0) for t in ("reach", "push")]
    pre = dict(flow_image_pretrain=10, flow_image_targets=(0, 1, 2), flow_image_frozen=True, steps=2)
    build_frame_encoder(eps, tmp_path / "enc", _cfg("flow", **pre), seed=3, embed=EMBED, stage1=_s1_cfg())
    cfgs = {n: _cfg(n, **pre) for n in ("flow", "flow+pbd")}
    r = build_behavior(eps, tmp_path / "rows", seed=3, embed=EMBED, configs=cfgs, progress=False,
                       frame_encoder=tmp_path / "enc")
    own = build_behavior(eps, tmp_path / "own", seed=3, embed=EMBED, configs={"flow": cfgs["flow"]}, progress=False)
    for k, v in own["models"]["flow"].state_dict().items():
        assert torch.equal(v, r["models"]["flow"].state_dict()[k]), k
    for k, v in _encoder_state(r["models"]["flow"]).items():
        assert torch.equal(v, r["models"]["flow+pbd"].flow.image_encoder.state_dict()[k])
    with pytest.raises(BehaviorBuildError, match="pretrain_frames must be None"):
        build_behavior(eps, tmp_path / "x", seed=3, embed=EMBED, configs=cfgs, progress=False,
                       frame_encoder=tmp_path / "enc", pretrain_frames=(eps[0]["observations"]["pixels"],
                                                                        eps[0]["observations"]["state"]))


def test_the_pixel_vbe_can_start_from_the_shared_frame_encoder(demos, tmp_path):
    from vlapro_envs.experiments.behavior import BehaviorBuildError, build_behavior
    from vlapro_envs.policies.stage2 import pretrain_shared_frame_encoder
    from vlapro_envs.policies.frame_encoder import save_frame_encoder

    data = demos[0]
    cfg = _cfg("flow", flow_image_pretrain=10, flow_image_targets=(0, 1, 2), flow_image_frozen=True,
               flow_image_dim=16, flow_image_encoder="light_cnn")  # the VBE's kind and widths (_s1_cfg)
    model = BehaviorVLA(cfg, obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled)
    enc = pretrain_shared_frame_encoder(model, data, EMBED)
    init = enc.encoder_state()
    s1 = train_stage1(data, EMBED, replace(_s1_cfg("pixels"), vision_lr=1e-9), vision_init=init)
    for net in (s1.model.vbe.vision_embed, s1.model.target_vision):  # started there, and the paper's small rate keeps it
        for k, v in net.state_dict().items():
            torch.testing.assert_close(v, init[k], rtol=0, atol=1e-6)
    scratch = train_stage1(data, EMBED, replace(_s1_cfg("pixels"), vision_lr=1e-9))
    assert any(not torch.allclose(v, init[k], atol=1e-3) for k, v in scratch.model.vbe.vision_embed.state_dict().items())
    with pytest.raises(ConfigError, match="must read pixels"):
        train_stage1(data, EMBED, _s1_cfg("state"), vision_init=init)
    wide = replace(_s1_cfg("pixels"), vbe=replace(_s1_cfg("pixels").vbe, d_model=32, n_heads=2))
    with pytest.raises(ConfigError, match="does not fit"):
        train_stage1(data, EMBED, wide, vision_init=init)
    save_frame_encoder(enc, tmp_path / "enc")
    with pytest.raises(BehaviorBuildError, match="vbe_encoder"):
        build_behavior([], tmp_path / "run", seed=0, embed=EMBED, vbe_encoder=True)


# -- (h) the frame context of the rows without the VBE reads frames (context_obs="frame") -----------------


def _prior_means(model, state, frame0, frames, instruction):
    """The prior's mean for one env that starts on ``frame0`` and then sees each of ``frames`` at the same state."""
    from vlapro_envs.policies.online_prior import OnlinePrior

    online = OnlinePrior(model, EMBED)
    pix = model.prior_reads_pixels
    out = []
    for f in frames:
        online.begin(state[None], [instruction], pixels=frame0[None] if pix else None)
        out.append(online.observe(state[None], None, f[None] if pix else None)[1].mean.numpy())
    return out


def test_a_frame_context_reads_the_scene_in_the_frames_and_a_state_context_does_not(demos, tmp_path):
    _, _, _, scene = demos
    clean, shifted, instr = scene["clean"], scene["shifted"], scene["instruction"]
    frames = [clean["pixels"], shifted["pixels"]]
    fc = _model(demos, "flow+pbd", "pixels", context_obs="frame")
    assert fc.context_reads_frames and fc.prior_reads_pixels and fc.needs_pixels
    # its context reads the flow's own features: the kept state slots plus the frame encoder's
    assert fc.context.phase[0].in_features == fc.flow.frame_feature_dim == len(PROPRIO_DIMS) + 8
    a, b = _prior_means(fc, clean["state"], clean["pixels"], frames, instr)
    assert np.abs(a - b).max() > 1e-6  # same state, another frame at O_t: another prior
    from vlapro_envs.policies.online_prior import OnlinePrior

    stand_in = []
    for f0 in frames:  # another first frame: another z_proto stand-in
        online = OnlinePrior(fc, EMBED)
        online.begin(clean["state"][None], [instr], pixels=f0[None])
        stand_in.append(online._ctx_proto.numpy())
        with torch.no_grad():  # exactly the context's proto head on the flow's features of (O_0, frame_0) and L
            feats = fc.flow.frame_features(torch.from_numpy(clean["state"][None].astype(np.float32)),
                                           torch.from_numpy(f0[None].transpose(0, 3, 1, 2).copy()))
            want = fc.context.proto(torch.cat([feats, online.instruction], -1)).numpy()
        np.testing.assert_array_equal(stand_in[-1], want)
    assert not np.array_equal(stand_in[0], stand_in[1])  # deterministic, so any difference is the frame's
    sc = _model(demos, "flow+pbd", "pixels")  # the default: the frame context reads states
    assert not sc.context_reads_frames and not sc.prior_reads_pixels and sc.needs_pixels
    a, b = _prior_means(sc, clean["state"], clean["pixels"], frames, instr)
    np.testing.assert_array_equal(a, b)
    # checkpoints keep the field, and acting needs the first frame as well
    back = load_behavior_vla(save_behavior_vla(fc, tmp_path / "fc"))
    assert back.config.context_obs == "frame"
    np.testing.assert_array_equal(_prior_means(back, clean["state"], clean["pixels"], frames, instr),
                                  _prior_means(fc, clean["state"], clean["pixels"], frames, instr))
    np.testing.assert_array_equal(_chunk(back, clean["state"], frames[:1], instr), _chunk(fc, clean["state"], frames[:1], instr))
    with pytest.raises(ValueError, match="frame context reads frames"):
        OnlinePrior(fc, EMBED).begin(clean["state"][None], [instr])


def _count_encodings(model):
    """A forward hook on the flow's frame encoder; the list holds the batch size of each call."""
    calls = []
    handle = model.flow.image_encoder.register_forward_hook(lambda mod, args, out: calls.append(args[0].shape[0]))
    return calls, handle


def test_a_frame_context_and_the_flow_encode_each_frame_once_with_the_same_result(demos):
    from vlapro_envs.policies.online_prior import OnlinePrior
    from vlapro_envs.policies.behavior_frames import frame_batch
    from vlapro_envs.policies.stage2 import stage2_features, stage2_loss

    data, _, _, scene = demos
    clean, shifted, instr = scene["clean"], scene["shifted"], scene["instruction"]
    fc = _model(demos, "flow+pbd", "pixels", context_obs="frame")
    states = np.stack([clean["state"], shifted["state"]])
    frames = np.stack([clean["pixels"], shifted["pixels"]])
    B, steps = 2, 2 * fc.replan + 1  # three chunks
    calls, handle = _count_encodings(fc)
    pol = BehaviorVLAPolicy(fc, EMBED)
    pol.reset(states, [instr] * B, seeds=[3, 4], pixels=frames)
    got = np.stack([pol.act(states, frames) for _ in range(steps)])
    handle.remove()
    assert calls == [B] * 4  # the first frames, then one encoding per chunk for the context and Phi together
    # the same actions as the context and the flow each encoding the frame themselves
    online = OnlinePrior(fc, EMBED)
    online.begin(states, [instr] * B, pixels=frames)
    px = torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))
    gens = [torch.Generator().manual_seed(s) for s in (3, 4)]
    want, a_prev = [], None
    for t in range(steps):
        if t % fc.replan == 0:
            _, prior = online.observe(states, a_prev, frames)
            noise = torch.stack([torch.randn((fc.config.horizon, 4), generator=g) for g in gens])
            chunk = fc.flow.sample(torch.from_numpy(states.astype(np.float32)), online.instruction,
                                   prior_mean=prior.mean, guidance=fc.config.guidance, noise=noise, pixels=px).numpy()
        a_prev = np.clip(chunk[:, t % fc.replan], -1, 1).astype(np.float32)
        want.append(a_prev)
    np.testing.assert_array_equal(got, np.stack(want))
    # stage 2 reads the frame at O_t once too, and its loss is the two-encoding one
    feats = stage2_features(fc, data, EMBED)
    idx = torch.arange(8)
    fc.eval()
    calls, handle = _count_encodings(fc)
    with torch.no_grad():
        loss = stage2_loss(fc, feats, idx, torch.Generator().manual_seed(0))["flow"]
    handle.remove()
    assert calls == [8, 8]  # O_0's frames, then O_t's for the context and the flow
    ep = feats["episode"][idx]
    instr_t = feats["instructions"][feats["instruction_ids"][idx]]
    at_t = frame_batch(feats, idx)
    with torch.no_grad():
        z_proto, z_phase = fc.context(fc.flow.frame_features(feats["obs0_state"][ep], frame_batch(feats, idx, first=True)),
                                      instr_t, fc.flow.frame_features(feats["obs"][idx], at_t))
        ref = fc.flow.loss(feats["chunks"][idx], feats["obs"][idx], instr_t, prior_mean=fc.prior(z_proto, z_phase).mean,
                           action_mask=feats["chunk_mask"][idx], generator=torch.Generator().manual_seed(0), pixels=at_t)
    assert torch.equal(loss, ref)


def test_precomputed_frame_features_are_checked(demos):
    from vlapro_envs.policies.online_prior import OnlinePrior

    _, _, _, scene = demos
    clean, instr = scene["clean"], scene["instruction"]
    fc = _model(demos, "flow+pbd", "pixels", context_obs="frame")
    px = torch.from_numpy(np.ascontiguousarray(clean["pixels"][None].transpose(0, 3, 1, 2)))
    feats = fc.flow.image_features(px)
    assert feats.shape == (1, fc.flow.config.image_dim)
    obs = torch.from_numpy(clean["state"][None].astype(np.float32))
    torch.testing.assert_close(fc.flow.frame_features(obs, image_features=feats), fc.flow.frame_features(obs, px),
                               rtol=0, atol=0)
    with pytest.raises(ValueError, match="not both"):
        fc.flow.frame_features(obs, px, image_features=feats)
    with pytest.raises(ValueError, match="image_features must have shape"):
        fc.flow.frame_features(obs, image_features=feats[:, :3])
    with pytest.raises(FrameShapeError):
        fc.flow.image_features(px[0])
    sc = _model(demos, "flow+pbd", "pixels")  # its context reads states: it has no use for frame features
    online = OnlinePrior(sc, EMBED)
    online.begin(clean["state"][None], [instr])
    with pytest.raises(ValueError, match="read only by a frame context"):
        online.observe(clean["state"][None], None, image_features=feats)
    with pytest.raises(ValueError, match="needs FlowConfig"):
        _model(demos, "flow", "state").flow.image_features(px)


def test_context_obs_refuses_bad_values():
    with pytest.raises(ConfigError, match="context_obs"):
        _cfg("flow+pbd", "state", context_obs="frame")  # a state flow has no frame encoder to read with
    with pytest.raises(ConfigError, match="must be one of"):
        _cfg("flow+pbd", "pixels", context_obs="pixels")
    assert BehaviorVLAConfig().context_obs == "state"


def test_the_engine_runs_a_frame_context_row(demos, tmp_path):
    from vlapro_envs.experiments.engine import Job, Method, run_job

    model = _model(demos, "flow+pbd", "pixels", context_obs="frame")
    path = save_behavior_vla(model, tmp_path / "fc")
    job = Job(Method("behaviorvla"), "reach", (3, 4), 0, str(path), max_steps=8, options=(("embedder", "hash"),))
    recs = run_job(job)
    _same_as_by_hand(recs, model, path, (3, 4), 8)  # the engine feeds the first frame to the context, as the hand loop does
    assert [r.to_dict() for r in run_job(job)] == [r.to_dict() for r in recs]


def test_phase_prior_wrapper_runs_a_frame_context_model_on_frame_envs_only(demos):
    from vlapro_envs.wrappers import PhasePriorWrapper

    model = _model(demos, "flow+pbd", "pixels", context_obs="frame")
    with pytest.raises(ValueError, match="context_obs='frame'"):
        PhasePriorWrapper(gym.make("VLAPro/reach-v0"), model, EMBED)
    env = PhasePriorWrapper(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", height=HW, width=HW,
                                     max_episode_steps=10), model, EMBED)
    obs, _ = env.reset(seed=0)
    again, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["prior_mean"], again["prior_mean"])  # seeded
    for _ in range(4):
        obs, *_ = env.step(np.zeros(4, np.float32))
    assert np.isfinite(obs["prior_mean"]).all() and not np.array_equal(obs["z_phase"], again["z_phase"])
    env.close()
