"""Online memory expansion (vlapro_envs.experiments.expand, `vlapro memory add`) on a tiny run built here."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest
import torch

from vlapro_envs import get_task
from vlapro_envs.errors import UnknownTaskError
from vlapro_envs.experiments.cli import main
from vlapro_envs.experiments.expand import (
    IncompleteRunError,
    MemoryExistsError,
    OutExistsError,
    RunNotFoundError,
    expand_memory,
)
from vlapro_envs.experiments.pipeline import build
from vlapro_envs.memory import LoRAAdapter, ProceduralMemoryBank, attach
from vlapro_envs.memory.embedders import ExactMatchEmbedder
from vlapro_envs.policies.base import load_policy
from vlapro_envs.storage import leftovers

from pipeline_support import HASH, tiny_pipeline

NEW = "soccer"  # its one state (push, spherical, horizontal, inside) is no seen memory's: a unique top-1


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny trained run (reach, push) and a copy of it with soccer's memory added."""
    root = tmp_path_factory.mktemp("expand")
    built = build(root, train_seeds=[0], config=tiny_pipeline(), embedder=ExactMatchEmbedder(), instruction_embedder=HASH,
                  progress=False)
    run = built.runs[0]["run"]
    before = _digest(run)
    out = expand_memory(run, NEW, episodes=2, out=root / "expanded", embedder="hash", progress=False)
    return {"root": root, "run": run, "out": out, "before": before}


def test_the_new_memory_is_retrieved_top1_and_the_original_run_is_untouched(tiny):
    run, out = tiny["run"], tiny["out"]
    assert _digest(run) == tiny["before"]  # --out: nothing of the source run written
    bank = ProceduralMemoryBank.load(out / "bank", module=load_policy(out / "policy"))
    assert bank.tasks == ["reach", "push", NEW]
    assert [z.key() for z in bank.states(NEW)] == [z.key() for z in get_task(NEW).procedural_states]
    for z in get_task(NEW).procedural_states:
        assert bank.retrieve(z, k=1)[0].task == NEW
    assert ProceduralMemoryBank.load(run / "bank").tasks == ["reach", "push"]
    log = json.loads((out / "expansions.json").read_text())
    assert [e["task"] for e in log] == [NEW] and log[0]["episodes"] == 2 and log[0]["train_seed"] == 0
    assert (out / "demos").is_dir() and not (run / "demos").exists()


def test_the_lora_starts_from_the_base_moves_away_and_changes_the_policy(tiny):
    out = tiny["out"]
    lora = LoRAAdapter.from_dir(out / "task_loras" / NEW)
    base = LoRAAdapter.from_dir(out / "base_lora")
    assert set(lora.layers) == set(base.layers)
    assert any(not torch.allclose(lora.layers[n].delta(), base.layers[n].delta()) for n in lora.layers)
    policy = load_policy(out / "policy").eval()
    handle = attach(policy, ProceduralMemoryBank.load(out / "bank", module=policy))
    obs, lang = torch.randn(4, 39, generator=torch.Generator().manual_seed(0)), torch.randn(4, 384)
    with torch.no_grad():
        plain = policy(obs, lang)
        with handle.fused({NEW: 1.0}):
            fused = policy(obs, lang)
    handle.detach()
    assert not torch.allclose(plain, fused)
    # the same recipe as the pipeline's seen memories (the run's own task-LoRA config)
    cfg = json.loads((out / "task_loras" / NEW / "train_log.json").read_text())["config"]
    assert cfg == json.loads((out / "task_loras" / "push" / "train_log.json").read_text())["config"]


def test_deterministic_for_a_seed(tiny, tmp_path):
    again = expand_memory(tiny["run"], NEW, episodes=2, out=tmp_path / "again", embedder="hash", progress=False)
    a, b = _digest(tiny["out"]), _digest(again)
    same = [k for k in a if k.startswith(("bank/", f"task_loras/{NEW}/adapter_model")) or k.endswith(".hdf5")]
    assert same and all(a[k] == b[k] for k in same)
    other = expand_memory(tiny["run"], NEW, episodes=2, out=tmp_path / "other", seed=1, embedder="hash", progress=False,
                          demos=tiny["out"] / "demos")  # demos loaded, not recorded
    key = f"task_loras/{NEW}/adapter_model.safetensors"
    assert _digest(other)[key] != a[key]
    assert json.loads((other / "expansions.json").read_text())[0]["recorded"] is False


def test_refusals_are_typed_and_clear(tiny, tmp_path):
    run, out = tiny["run"], tiny["out"]
    with pytest.raises(MemoryExistsError, match="already has a memory"):
        expand_memory(out, NEW, episodes=2, embedder="hash", progress=False)
    with pytest.raises(MemoryExistsError):
        expand_memory(run, "push", episodes=2, out=tmp_path / "x", embedder="hash", progress=False)
    with pytest.raises(UnknownTaskError, match="unknown task 'nope'"):
        expand_memory(run, "nope", embedder="hash")
    with pytest.raises(RunNotFoundError):
        expand_memory(tmp_path / "missing", NEW, embedder="hash")
    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    shutil.rmtree(broken / "base_lora")
    with pytest.raises(IncompleteRunError, match="base_lora/adapter_config.json"):
        expand_memory(broken, NEW, embedder="hash")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "f").write_text("x")
    with pytest.raises(OutExistsError):
        expand_memory(run, NEW, out=tmp_path / "full", embedder="hash")
    assert _digest(run) == tiny["before"]


KILLED_EXPANSION = textwrap.dedent("""
    import os, pathlib, signal, sys
    from vlapro_envs.experiments.expand import expand_memory
    run, task, point = sys.argv[1:]
    real_rename, real_write = os.rename, pathlib.Path.write_bytes
    die = lambda: os.kill(os.getpid(), signal.SIGKILL)  # no finally, no clean-up
    def rename(src, dst, *a, **k):  # "swap": between the bank save's two renames (the bank folder is gone)
        if point == "swap" and os.path.basename(str(dst)) == "bank" and ".tmp-" in os.path.basename(str(src)):
            die()
        return real_rename(src, dst, *a, **k)
    def write_bytes(self, data):  # "write": while the new bank's files are written
        if point == "write" and ".bank.tmp-" in self.parent.name:
            die()
        return real_write(self, data)
    os.rename, pathlib.Path.write_bytes = rename, write_bytes
    expand_memory(run, task, episodes=2, embedder="hash", progress=False)
""")


def _killed(run, point):
    p = subprocess.run([sys.executable, "-c", KILLED_EXPANSION, str(run), NEW, point], capture_output=True, text=True,
                       timeout=300, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert p.returncode == -9, p.stderr[-2000:]


def test_a_killed_in_place_save_leaves_a_whole_bank(tiny, tmp_path):
    run = tmp_path / "seed_0"
    shutil.copytree(tiny["run"], run)
    _killed(run, "write")  # killed while the new bank is written: the old bank stays, and a rerun completes
    assert ProceduralMemoryBank.load(run / "bank").tasks == ["reach", "push"]
    expand_memory(run, NEW, episodes=2, embedder="hash", progress=False)
    assert ProceduralMemoryBank.load(run / "bank").tasks == ["reach", "push", NEW]
    assert leftovers(run / "bank") == []
    run2 = tmp_path / "seed_0b"
    shutil.copytree(tiny["run"], run2)
    _killed(run2, "swap")  # killed between the renames: the bank folder is gone, a whole copy (old or new) loads
    assert not (run2 / "bank").exists()
    assert ProceduralMemoryBank.load(run2 / "bank").tasks in (["reach", "push"], ["reach", "push", NEW])


def test_cli_memory_add_evaluates_before_and_after(tiny, tmp_path, capsys):
    run = tmp_path / "seed_0"
    shutil.copytree(tiny["run"], run)
    code = main(["memory", "add", "--root", str(run), "--task", NEW, "--episodes", "2", "--embedder", "hash", "--eval",
                 "--trials", "1", "--workers", "1", "--eval-seed", "0", "--results", str(tmp_path / "res"), "--no-progress"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "| vlapro[oracle,k=1] | after | " in text and "(top-1 new: 100%) |" in text
    res = json.loads((tmp_path / "res" / f"expand_{NEW}.json").read_text())
    assert {(r["method"], r["phase"]) for r in res["eval"]["rows"]} == {
        (m, p) for m in ("base", "vlapro[oracle,k=1]") for p in ("before", "after")}
    after = [r for r in res["eval"]["rows"] if r["phase"] == "after" and r["method"].startswith("vlapro")][0]
    assert after["new_memory_top1"] == 1.0  # in place: the "after" workers read the expanded bank
    assert (tmp_path / "res" / f"expand_{NEW}.md").read_text().startswith("# Online memory expansion")
    assert main(["memory", "add", "--root", str(run), "--task", NEW, "--embedder", "hash"]) == 2
    assert "already has a memory" in capsys.readouterr().err
