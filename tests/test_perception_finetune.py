"""The backbone fine-tuned through the policy's loss (issue 37, item 4, second row).

The demos' frames are the wrapper's own sensor frames of the replayed episodes with the simulator's labels; the joint
step moves the backbone with the policy's BC loss; with no policy weight it is the backbone's own training step; the
saved model is a plain perception checkpoint that names its parent; bad settings and reruns behave as elsewhere.
A tiny untrained backbone (`perception_support.tiny_backbone`), the tiny pipeline's three tasks with two demos each.
"""

from __future__ import annotations

import copy
import json

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from perception_support import ENV, tiny_backbone  # noqa: E402
from pipeline_support import HASH, tiny_pipeline  # noqa: E402
from vlapro_envs.errors import ConfigError  # noqa: E402
from vlapro_envs.experiments.demo_frames import record_demo_frames  # noqa: E402
from vlapro_envs.experiments.demo_perceive import perceived_folder  # noqa: E402
from vlapro_envs.experiments.demos import load_demos, record_demos  # noqa: E402
from vlapro_envs.experiments.eval_config import EvalConfig  # noqa: E402
from vlapro_envs.experiments.frames import FramesExistError  # noqa: E402
from vlapro_envs.experiments.perception_finetune import (FinetuneConfig, FinetuneError, FinetuneExistsError,  # noqa: E402
                                                         JointTrainer, finetune_perception, joint_data, replay_data)
from vlapro_envs.experiments.pipeline import datasets_dir, task_instructions  # noqa: E402
from vlapro_envs.policies.base import BasePolicy, InstructionEncoder, PolicyConfig  # noqa: E402
from vlapro_envs.policies.frame_shards import depth_to_mm, load_frames  # noqa: E402
from vlapro_envs.policies.perception import (frames_to_input, heatmap_loss, load_perception,  # noqa: E402
                                             perception_loss, save_perception)
from vlapro_envs.policies.train import cosine_with_warmup  # noqa: E402
from vlapro_envs.policies.vision import random_shift  # noqa: E402
from vlapro_envs.rendering import crop_frame  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    record_demos("pick-place", 2, root, progress=False)
    model = tiny_backbone(seed=2)
    save_perception(model, root.parent / "backbone")
    frames = record_demo_frames(["pick-place"], root, root.parent / "frames", perception=root.parent / "backbone",
                                progress=False)
    return root, model, root.parent / "backbone", frames


def _trainer(demos, replay=None, **kw):
    root, model, _, frames = demos
    bb = copy.deepcopy(model)
    data = joint_data(load_frames(frames), load_demos("pick-place", root), bb, InstructionEncoder(HASH),
                      task_instructions(["pick-place"]), 4)
    torch.manual_seed(0)
    policy = BasePolicy(PolicyConfig(hidden=(32, 32), language_dim=8, horizon=4))
    policy.fit_normalizer(data.state.numpy())
    return JointTrainer(bb, policy, data, FinetuneConfig(**{"steps": 50, "batch": 16, **kw}), replay), bb, policy, data


def test_demo_frames_are_the_sensor_frames_of_the_replay_with_the_simulator_labels(demos):
    root, model, _, frames = demos
    f = load_frames(frames)
    index = json.loads((frames / "index.json").read_text())
    assert index["kind"] == "demo-frames" and list(index["visuals"]) == ["clean", "randomized"]
    eps = load_demos("pick-place", root)
    assert len(f["rgb"]) == sum(len(e.actions) + 1 for e in eps)
    g = model.config.geometry
    for i, (ep, visual) in enumerate(zip(eps, (None, "randomized"))):  # episodes alternate clean / randomised
        rows = np.flatnonzero((f["seed"] == ep.seed))
        assert (f["visual"][rows] == i).all() and (f["step"][rows] == np.arange(len(rows))).all()
        env = gym.make(ENV, **({} if visual is None else {"visual": visual}))
        obs, _ = env.reset(seed=ep.seed)
        for t in range(len(ep.actions) + 1):
            if t in (0, 7, len(ep.actions)):  # an independent render of the replayed state
                rgb, depth = env.unwrapped.render_rgbd(g.size, g.size)
                np.testing.assert_array_equal(f["rgb"][rows[t]], crop_frame(rgb, g.crop))
                np.testing.assert_array_equal(f["depth"][rows[t]], crop_frame(depth_to_mm(depth), g.crop))
                np.testing.assert_array_equal(f["obj"][rows[t]], obs[4:7].astype(np.float32))
                np.testing.assert_array_equal(f["goal"][rows[t]], obs[36:39].astype(np.float32))
                np.testing.assert_array_equal(f["hand"][rows[t]], obs[0:3].astype(np.float32))
                np.testing.assert_array_equal(f["grip"][rows[t]], np.float32(obs[3]))
            if t < len(ep.actions):
                obs, *_ = env.step(ep.actions[t])
        env.close()


def test_a_rerun_keeps_the_frames_and_other_visuals_are_refused(demos):
    root, _, folder, frames = demos
    shard = next((frames / "shards").iterdir())
    before = shard.stat().st_mtime_ns
    record_demo_frames(["pick-place"], root, frames, perception=folder, progress=False)
    assert shard.stat().st_mtime_ns == before
    with pytest.raises(FramesExistError, match="overwrite"):
        record_demo_frames(["pick-place"], root, frames, perception=folder, visual=["randomized"],
                           progress=False)


def test_the_joint_step_moves_the_backbone_and_lowers_the_bc_loss_on_a_fixed_batch(demos):
    tr, bb, policy, data = _trainer(demos, lr=1e-3, policy_lr=1e-3, aux_weight=0.01, shift=0)
    idx = torch.arange(16)
    w0 = {k: v.clone() for k, v in bb.net.state_dict().items()}
    first = tr.losses(idx)
    for _ in range(40):
        tr.step(idx)
    after = tr.losses(idx)
    assert after["bc"] < first["bc"]
    moved = [k for k, v in bb.net.state_dict().items() if not torch.equal(v, w0[k])]
    assert any(k.startswith(("fine", "coarse", "heat")) for k in moved)
    # the BC loss alone reaches the backbone: its gradient on the readout is not zero
    bb.net.zero_grad()
    tr._losses(idx, 0, None)["bc"].backward()
    assert bb.net.heat.weight.grad.abs().sum() > 0


def test_with_no_policy_weight_the_step_is_the_backbones_own_training_step(demos):
    tr, bb, policy, data = _trainer(demos, policy_weight=0.0, aux_weight=1.0, shift=4, seed=3, grad_clip=10.0)
    ref = copy.deepcopy(bb.net)
    p0 = {k: v.clone() for k, v in policy.state_dict().items()}
    idx = torch.arange(3, 19)
    tr.step(idx)
    # the same step as the perception training writes it (train_perception): same frames, same shift draw
    cfg = bb.config
    gen = torch.Generator().manual_seed(3)
    x, shift = random_shift(frames_to_input(data.rgb[data.row[idx.numpy()]], data.depth[data.row[idx.numpy()]], cfg),
                            4, gen, return_shift=True)
    opt = torch.optim.AdamW(ref.parameters(), tr.config.lr, weight_decay=tr.config.weight_decay)
    torch.optim.lr_scheduler.LambdaLR(opt, cosine_with_warmup(50, 0.1))
    ref.train()
    pred, logits = ref(x, shift, with_logits=True)
    true = data.labels[data.row[idx.numpy()]]
    loss = perception_loss(pred, true, cfg, ref.std) + cfg.heatmap * heatmap_loss(logits, true, cfg, tuple(x.shape[-2:]), shift)
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(ref.parameters(), 10.0)
    opt.step()
    for k, v in ref.state_dict().items():
        torch.testing.assert_close(bb.net.state_dict()[k], v, rtol=1e-5, atol=1e-6)
    assert all(torch.equal(v, p0[k]) for k, v in policy.state_dict().items())  # the policy is not trained


def test_rehearsal_keeps_the_backbone_reading_frames_the_policy_loss_does_not_train_on(demos):
    """With the BC loss alone driving the backbone, rehearsing frames lowers their perception loss; without, it does not."""
    _, model, _, frames = demos
    f = load_frames(frames)
    held = replay_data({k: (v[1::2] if isinstance(v, np.ndarray) else v) for k, v in f.items()}, model)
    common = dict(lr=3e-3, policy_lr=1e-3, aux_weight=0.0, shift=0, seed=1)
    plain, bb_plain, *_ = _trainer(demos, **common)
    rehearse, bb_re, *_ = _trainer(demos, replay=held, replay_weight=1.0, replay_batch=16, **common)
    rows = np.arange(min(32, len(held)))

    def replay_loss(tr):
        tr.backbone.net.eval()
        with torch.no_grad():
            tr.replay = held
            return float(tr._replay_loss(rows, 0, None))

    plain.replay = held
    start = replay_loss(plain)
    plain.replay = None
    idx = torch.arange(16)
    for _ in range(30):
        plain.step(idx)
        out = rehearse.step(idx)
    assert "replay" in out and "replay" not in plain.step(idx)
    with_rehearsal, without = replay_loss(rehearse), replay_loss(plain)
    assert with_rehearsal < 0.7 * start and with_rehearsal < 0.7 * without


def test_rehearsal_needs_both_its_weight_and_its_frames(demos, tmp_path):
    _, model, folder, frames = demos
    held = replay_data(load_frames(frames), model)
    with pytest.raises(FinetuneError, match="give both"):
        _trainer(demos, replay=held)  # frames, no weight
    with pytest.raises(FinetuneError, match="give both"):
        _trainer(demos, replay_weight=0.5)  # a weight, no frames
    with pytest.raises(ConfigError, match="replay_weight"):
        FinetuneConfig(replay_weight=-1.0)
    with pytest.raises(FinetuneError, match="give both"):
        finetune_perception(tmp_path / "root", tmp_path / "out", replay_frames=frames, perception=folder,
                            build=tiny_pipeline(), config=FinetuneConfig(steps=2), progress=False)
    small = {k: (v[:, :20, :20] if k in ("rgb", "depth") else v) for k, v in load_frames(frames).items()}
    with pytest.raises(FinetuneError, match="20x20"):
        replay_data(small, model)
    # a run without rehearsal keeps the config (and so the fingerprint) it had before rehearsal existed
    assert "replay_weight" not in FinetuneConfig().to_dict()
    assert FinetuneConfig(replay_weight=0.5).to_dict()["replay_batch"] == 32


def test_frames_of_other_demos_are_refused(demos, tmp_path):
    root, model, _, frames = demos
    record_demos("pick-place", 2, tmp_path, seed=50, progress=False)
    with pytest.raises(FinetuneError, match="no row"):
        joint_data(load_frames(frames), load_demos("pick-place", tmp_path), model, InstructionEncoder(HASH),
                   task_instructions(["pick-place"]), 4)


@pytest.mark.parametrize("kw, field", [({"steps": 0}, "steps"), ({"policy_weight": 0.0, "aux_weight": 0.0}, "aux_weight"),
                                       ({"lr": -1.0}, "lr"), ({"policy_warmup": 5, "steps": 5}, "policy_warmup"),
                                       ({"warmup_frac": 2.0}, "warmup_frac"), ({"batch": True}, "batch")])
def test_bad_config_values_raise_config_errors_naming_the_field(kw, field):
    with pytest.raises(ConfigError, match=field):
        FinetuneConfig(**kw)


def test_finetune_saves_a_perception_checkpoint_that_names_its_parent_and_reruns_keep_or_refuse(demos, tmp_path):
    _, _, folder, _ = demos
    build = tiny_pipeline()
    root, out = tmp_path / "root", tmp_path / "finetuned"
    cfg = FinetuneConfig(steps=3, batch=8, threads=1, log_every=1)
    kw = dict(frames=tmp_path / "frames", perception=folder, build=build, quick=True, instruction_embedder="hash",
              progress=False, command="vlapro perception finetune ...")
    r = finetune_perception(root, out, config=cfg, **kw)
    assert not r["kept"] and len(r["finetuned"]["log"]) == 3
    model = load_perception(out)
    info = model.info["finetuned"]
    parent_sha = __import__("hashlib").sha256((folder / "perception.safetensors").read_bytes()).hexdigest()
    assert info["parent_sha256"] == parent_sha and info["command"] == "vlapro perception finetune ..."
    assert info["tasks"] == [*build.resolved()[1], *build.resolved()[0]] and info["cpu_s"] >= 0
    assert not str(tmp_path) in json.dumps(info)  # no machine paths
    assert (out / "eval.json").is_file()
    parent = load_perception(folder)
    assert any(not torch.equal(v, parent.net.state_dict()[k]) for k, v in model.net.state_dict().items())
    f = load_frames(tmp_path / "frames")
    want = r["model"].predict(f["rgb"][:5], f["depth"][:5])  # the model as trained, in memory
    again = model.predict(f["rgb"][:5], f["depth"][:5])  # and as loaded: bit-identical
    for t in want:
        np.testing.assert_array_equal(want[t], again[t])
    assert (datasets_dir(root, True)).is_dir()
    mtime = (out / "perception.safetensors").stat().st_mtime_ns
    assert finetune_perception(root, out, config=cfg, **kw)["kept"]
    assert (out / "perception.safetensors").stat().st_mtime_ns == mtime
    with pytest.raises(FinetuneExistsError, match="overwrite"):
        finetune_perception(root, out, config=FinetuneConfig(steps=4, batch=8, threads=1), **kw)
    with pytest.raises(FinetuneError, match="policy"):
        finetune_perception(root, tmp_path / "other", config=cfg, policy=tmp_path, **kw)
    # with rehearsal of a frame dataset's training frames: its own fingerprint, recorded in the metadata
    re_cfg = FinetuneConfig(steps=2, batch=8, threads=1, log_every=1, replay_weight=1.0, replay_batch=4)
    r2 = finetune_perception(root, tmp_path / "rehearsed", config=re_cfg, replay_frames=tmp_path / "frames", **kw)
    rep = r2["finetuned"]["replay"]
    assert rep["count"] == len(f["rgb"]) and len(rep["index_sha256"]) == 64 and "replay" in r2["finetuned"]["log"][0]
    assert r2["finetuned"]["fingerprint"] != info["fingerprint"] and not str(tmp_path) in json.dumps(r2["finetuned"])


def test_another_backbone_gets_its_own_perceived_runs_and_report(demos):
    _, _, folder, _ = demos
    assert perceived_folder("default") == "perceived"
    sha = __import__("hashlib").sha256((folder / "perception.safetensors").read_bytes()).hexdigest()
    assert perceived_folder(folder) == f"perceived-{sha[:12]}"
    a = EvalConfig(quick=True, track="paper", perception="default", train_on="perceived", name=None)
    b = EvalConfig(quick=True, track="paper", perception=str(folder), train_on="perceived", name=None)
    assert a.perceived_runs == "perceived" and b.perceived_runs == f"perceived-{sha[:12]}"
    assert a.name == "vlapro_paper_quick_pixel_table1" and b.name == "vlapro_paper_quick_pixel_backbone_table1"


def test_perceiving_from_the_recorded_frames_gives_the_rendered_route_s_datasets(demos, tmp_path):
    from vlapro_envs.experiments.demo_perceive import perceive_demos

    root, _, folder, frames = demos
    (a,) = perceive_demos(["pick-place"], root, tmp_path / "rendered", perception=folder, progress=False)
    (b,) = perceive_demos(["pick-place"], root, tmp_path / "played", perception=folder, progress=False, frames=frames)
    assert a.median_error_cm == b.median_error_cm
    for x, y in zip(load_demos("pick-place", tmp_path / "rendered"), load_demos("pick-place", tmp_path / "played")):
        np.testing.assert_array_equal(x.observations, y.observations)
    ra = json.loads((tmp_path / "rendered/vlapro/pick-place/expert-v0/data/metadata.json").read_text())
    rb = json.loads((tmp_path / "played/vlapro/pick-place/expert-v0/data/metadata.json").read_text())
    assert ra["vlapro"]["recording"] == rb["vlapro"]["recording"]
    with pytest.raises(Exception, match="demo-frames"):
        perceive_demos(["pick-place"], root, tmp_path / "x", perception=folder, visual=None, progress=False, frames=frames)
