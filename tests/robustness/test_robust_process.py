"""Process-wide effects: every error class derives from VLAProError, nothing we import or build
changes os.environ or writes into the cwd, and the one cache folder is keyed by what makes a build
safe to reuse."""

from __future__ import annotations

import importlib
import inspect
import json
import os
import pkgutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vlapro_envs.errors import VLAProError

PACKAGES = ("vlapro_envs", "vlapro_envs.memory", "vlapro_envs.policies", "vlapro_envs.wrappers",
            "vlapro_envs.experiments")


def all_modules() -> list[str]:
    names: list[str] = []
    for p in PACKAGES:
        pkg = importlib.import_module(p)
        names.append(p)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, p + ".")]
    return sorted(set(names))


def test_every_exception_class_derives_from_the_root():
    modules = all_modules()
    assert len(modules) > 40 and "vlapro_envs.storage" in modules and "vlapro_envs.env" in modules
    checked, bad = 0, []
    for name in modules:
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__ == mod.__name__:
                checked += 1
                if not issubclass(obj, VLAProError):
                    bad.append(f"{name}.{attr}")
    assert checked >= 30  # the walk saw the real error classes, not an empty set
    assert bad == [], f"exception classes outside the VLAProError root: {bad}"


SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    # third-party libraries first: what they set on import is theirs (torch: KMP_*, ...)
    import numpy, torch, gymnasium, mujoco, metaworld, safetensors, sentence_transformers, peft
    import torch.utils.cpp_extension
    for optional in ("pettingzoo", "supersuit", "minari", "matplotlib", "ray", "stable_baselines3", "rliable"):
        try:
            __import__(optional)  # pettingzoo sets SDL_AUDIODRIVER on import: theirs, not ours
        except ImportError:
            pass
    before = dict(os.environ)
    cwd_before = sorted(os.listdir("."))
    import importlib, pkgutil
    for p in %(packages)r:
        pkg = importlib.import_module(p)
        for m in pkgutil.walk_packages(pkg.__path__, p + "."):
            importlib.import_module(m.name)
    import gymnasium as gym, numpy as np
    from vlapro_envs.env import VLAProTaskEnv
    env = gym.make("VLAPro/reach-v0"); env.reset(seed=0); env.step(np.zeros(4)); env.close()
    env = gym.make("VLAPro/press-unseen-v0"); env.reset(seed=1); env.close()
    env = gym.make("VLAPro/reach-v0", obs_mode="pixels", width=32, height=32); env.reset(seed=0); env.close()
    from vlapro_envs.memory import MiniLMEmbedder, ProceduralMemoryBank
    emb = MiniLMEmbedder(); emb(["action: pick"])          # loads the shipped model
    ProceduralMemoryBank(emb)
    from vlapro_envs.policies.phase_kernel import load_extension
    try:
        load_extension()                                     # cached build, or built now
    except Exception as exc:                                 # no compiler here: still no env change
        print("kernel:", type(exc).__name__, file=sys.stderr)
    after = dict(os.environ)
    changed = {k: [before.get(k), after.get(k)] for k in set(before) | set(after) if before.get(k) != after.get(k)}
    print(json.dumps({"changed": changed, "new_files": sorted(set(os.listdir(".")) - set(cwd_before))}))
    """
)


@pytest.mark.slow
@pytest.mark.parametrize("gl", ["egl", None])
def test_no_environment_variable_changed_and_nothing_written_to_cwd(tmp_path, gl):
    env = {k: v for k, v in os.environ.items() if k not in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "MUJOCO_GL")}
    if gl is not None:
        env["MUJOCO_GL"] = gl
    out = subprocess.run([sys.executable, "-c", SCRIPT % {"packages": PACKAGES}], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["changed"] == {}, result["changed"]
    assert result["new_files"] == []  # no MUJOCO_LOG.TXT or cache in the cwd


def test_cache_folder_and_kernel_key(monkeypatch, tmp_path):
    from vlapro_envs import cache
    from vlapro_envs.policies import phase_kernel

    monkeypatch.setenv("VLAPRO_CACHE", str(tmp_path / "c"))
    flags = ["-O3", "-march=native"]
    here = phase_kernel.build_directory(flags)
    assert here.parent == tmp_path / "c" / "native" and here.name.startswith("phase_step-")
    assert phase_kernel.build_directory(flags) == here  # stable
    assert phase_kernel.build_directory(["-O3"]) != here  # flags are part of the key
    monkeypatch.setattr(cache, "cpu_features", lambda: "x86_64|Linux||sse sse2")  # another CPU
    assert phase_kernel.build_directory(flags) != here
    monkeypatch.delenv("VLAPRO_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir("native") == tmp_path / "xdg" / "vlapro-envs" / "native"
    assert "torch_extensions" not in str(phase_kernel.build_directory(flags))


def test_cpu_features_names_the_isa():
    from vlapro_envs.cache import cpu_features

    text = cpu_features()
    if Path("/proc/cpuinfo").is_file():
        assert len(text.split("|")[-1].split()) > 5  # the ISA flags, not just the machine name


def test_minilm_loads_offline_without_touching_environ(monkeypatch):
    from vlapro_envs.memory import embedders

    seen = {}

    class Recorder:
        def __init__(self, path, **kw):
            seen.update(kw, path=path, env=dict(os.environ))

    import sentence_transformers

    monkeypatch.setattr(sentence_transformers, "SentenceTransformer", Recorder)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    before = dict(os.environ)
    embedders.MiniLMEmbedder()._load()
    assert seen["local_files_only"] is True and Path(seen["path"]).is_dir()
    assert dict(os.environ) == before and seen["env"] == before
