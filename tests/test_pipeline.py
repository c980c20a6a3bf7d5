"""VLA-Pro Algorithm 1 end to end (vlapro_envs.experiments.pipeline): demos -> backbone -> LoRAs -> bank -> rollouts."""

from __future__ import annotations

import json

import pytest
import torch

from vlapro_envs.memory import LoRAAdapter, ProceduralMemoryBank, attach
from vlapro_envs.memory.embedders import ExactMatchEmbedder
from vlapro_envs.memory.errors import EmbeddingError
from vlapro_envs.policies.base import InstructionEncoder, PolicyRunner, load_policy
from vlapro_envs import get_task
from vlapro_envs.experiments.engine import EngineError, Job, LocalBackend, Method, run_job
from vlapro_envs.experiments.pipeline import PipelineConfig, PipelineError, build, evaluate

from pipeline_support import HASH, tiny_pipeline as _tiny


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    return build(root, train_seeds=[0], config=_tiny(), embedder=ExactMatchEmbedder(), instruction_embedder=HASH, progress=False)


def test_build_writes_every_artifact(built):
    run = built.runs[0]
    for key in ("backbone", "base_lora", "policy", "bank"):
        assert run[key].is_dir(), key
    for t in ("reach", "push"):
        d = run["task_loras"] / t
        assert (d / "adapter_config.json").is_file() and (d / "adapter_model.safetensors").is_file()
        assert (d / "train_log.json").is_file()
    summary = json.loads(built.summary_path.read_text())
    stages = summary["stages"]["seed_0"]
    assert set(stages["task_loras"]) == {"reach", "push"}
    assert stages["pretrain"]["steps"] == 20 and len(stages["base_lora"]["losses"]) == 3
    assert summary["config"]["seen_tasks"] == ["reach", "push"]
    assert {r["task"] for r in summary["stages"]["demos"]["tasks"]} == {"reach", "push", "push-back"}
    assert not list(built.root.rglob("*.pt")) and not list(built.root.rglob("*.pkl"))  # no pickle anywhere


def test_bank_loads_and_attaches_to_the_policy(built):
    run = built.runs[0]
    policy = load_policy(run["policy"])
    bank = ProceduralMemoryBank.load(run["bank"], module=policy)
    assert bank.tasks == ["reach", "push"]
    assert [z.key() for z in bank.states("push")] == [z.key() for z in get_task("push").procedural_states]
    assert bank.retrieve(get_task("push").procedural_states[-1], k=1)[0].task == "push"
    obs, lang = torch.randn(3, 39), torch.randn(3, 384)
    with torch.no_grad():
        base = policy(obs, lang)
        handle = attach(policy, bank)
        with handle.fused({"push": 1.0}):
            fused = policy(obs, lang)
        assert torch.equal(policy(obs, lang), base)
        # the bank's memory on the baseline == the paper's task LoRA on the backbone (eq. 6)
        backbone = load_policy(run["backbone"])
        ref = attach(backbone, {"push": LoRAAdapter.from_dir(run["task_loras"] / "push")})
        with ref.fused({"push": 1.0}):
            want = backbone(obs, lang)
    torch.testing.assert_close(fused, want, rtol=1e-4, atol=1e-5)
    handle.detach(), ref.detach()


def _artifacts(root):
    """Every file a build wrote under ``root``, by relative path (train logs and the summary hold wall times)."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in ("train_log.json", "summary.json")}


def _losses(root):
    return {p.relative_to(root).as_posix(): json.loads(p.read_text())["log"] for p in sorted(root.rglob("train_log.json"))}


def test_two_builds_into_two_roots_are_bit_for_bit_on_one_worker_or_two(built, tmp_path):
    """A second, independent build (its own demos, its own root), its demos and task LoRAs on two spawned
    worker processes (a thread each, instructions from the parent's table), writes the bytes the serial
    build wrote; another seed does not (next test)."""
    again = build(tmp_path / "again", train_seeds=[0], config=_tiny(), embedder=ExactMatchEmbedder(), instruction_embedder=HASH,
                  progress=False, workers=2)
    assert all(r["recorded"] for r in again.summary["stages"]["demos"]["tasks"])  # nothing shared with `built`
    a, b = _artifacts(built.root), _artifacts(again.root)
    assert len(a) > 20 and any(k.endswith(".hdf5") for k in a) and any(k.endswith(".safetensors") for k in a)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []  # demos, backbone, LoRAs, policy, bank: the same bytes
    assert _losses(built.root) == _losses(again.root)


def test_rebuild_reuses_datasets_and_the_training_seed_changes_the_weights(built, tmp_path):
    other = build(tmp_path / "other", train_seeds=[1], config=_tiny(), embedder=ExactMatchEmbedder(), instruction_embedder=HASH,
                  progress=False, datasets=built.datasets)
    assert not any(r["recorded"] for r in other.summary["stages"]["demos"]["tasks"])
    assert not (other.root / "datasets").exists()
    for part in ("backbone/model.safetensors", "task_loras/reach/adapter_model.safetensors"):
        assert (built.runs[0]["run"] / part).read_bytes() != (other.runs[0]["run"] / part).read_bytes(), part


def _hand_rollout(run, task, seed, fused=None, max_steps=500):
    """``(success, steps, reward)`` of the baseline policy (with ``fused`` memories from the bank) from
    reset(seed), stepped by hand outside the engine."""
    import gymnasium as gym

    policy = load_policy(run / "policy").eval()
    handle = attach(policy, ProceduralMemoryBank.load(run / "bank", module=policy))
    runner = PolicyRunner(policy, InstructionEncoder(HASH))
    env = gym.make(get_task(task).env_id, max_episode_steps=max_steps, terminate_on_success=True)
    obs, info = env.reset(seed=seed)
    success, steps, reward = False, 0, 0.0
    try:
        with handle.fused(fused or {}):
            for _ in range(max_steps):
                obs, r, term, trunc, info = env.step(runner.act(obs, info["instruction"]))
                success, steps, reward = success or bool(info.get("success")), steps + 1, reward + float(r)
                if term or trunc:
                    break
    finally:
        env.close()
        handle.detach()
    return success, steps, reward


def test_evaluate_runs_base_and_memory_on_the_engine(built):
    run = built.runs[0]
    policy = load_policy(run["policy"])
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    res = evaluate(run["run"], seen=["push"], unseen=["soccer"], episode_seeds=[0, 1], ceiling=True, embedder="hash",
                   backend=LocalBackend(1), progress=False)
    assert [r["memory"] for r in res["rows"]] == ["push", "push"]
    assert all(r["n"] == 2 for r in res["rows"])
    push = res["rows"][0]  # the engine's episodes equal the same seeds stepped by hand, one at a time
    opts = (("embedder", "hash"),)
    for kind, fused, flags in (("base", None, push["base_flags"]), ("source_lora", {"push": 1.0}, push["memory_flags"])):
        recs = run_job(Job(Method(kind), "push", (0, 1), 0, str(run["run"].resolve()), options=opts))
        assert flags == [r.success for r in recs]
        for r, s in zip(recs, (0, 1)):
            success, steps, reward = _hand_rollout(run["run"], "push", s, fused=fused)
            assert (r.success, r.steps) == (success, steps)
            assert abs(r.reward - reward) < 1e-3 * max(1.0, abs(reward))  # batched matmuls may round differently
    assert push["base"] == sum(push["base_flags"]) and push["memory_fused"] == sum(push["memory_flags"])
    assert res["rows"][0]["expert_of_memory"] == 2  # push's own expert solves push
    assert set(res["means"]) == {"seen", "unseen"}
    assert all(torch.equal(before[k], v) for k, v in load_policy(run["policy"]).state_dict().items())
    with pytest.raises(EngineError, match="not in the bank"):
        evaluate(run["run"], seen=[], unseen=["door-close"], episode_seeds=[0], embedder="hash", backend=LocalBackend(1),
                 progress=False)
    with pytest.raises(PipelineError, match="seeds"):
        evaluate(run["run"], episode_seeds=3)


def test_an_encoder_from_a_table_answers_its_texts_bit_for_bit_and_refuses_others():
    enc = InstructionEncoder(HASH)
    twin = InstructionEncoder.from_table(enc.table(["push the puck", "reach the goal"]), enc.id)
    assert twin.id == enc.id
    assert torch.equal(twin(["reach the goal", "push the puck"]), enc(["reach the goal", "push the puck"]))
    with pytest.raises(EmbeddingError, match="not in this encoder's table"):
        twin(["open the door"])


def test_config_errors_name_the_problem(tmp_path):
    with pytest.raises(PipelineError, match="unknown task 'nope'"):
        PipelineConfig(seen_tasks=("nope",)).resolved()
    with pytest.raises(PipelineError, match="in the unseen split"):
        PipelineConfig(seen_tasks=("soccer",)).resolved()
    with pytest.raises(PipelineError, match="not among seen_tasks"):
        PipelineConfig(seen_tasks=("push",), memory_tasks=("reach",)).resolved()
    with pytest.raises(PipelineError, match="seeds"):
        build(tmp_path, train_seeds=[], config=_tiny())
    with pytest.raises(PipelineError, match="workers must be an int >= 1, got 0"):
        build(tmp_path, config=_tiny(), workers=0)
    assert PipelineConfig.quick().resolved()[0][0] == "pick-place"


def test_cli_has_a_train_command(capsys):
    from vlapro_envs.experiments.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
    assert exc.value.code == 0 and "--quick" in capsys.readouterr().out
