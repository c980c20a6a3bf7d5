"""A base install (no extras) is the suite alone, and every registered id passes the conformance checks there.

Builds a fresh virtualenv, ``pip install``s the repository without extras (gymnasium with MuJoCo,
metaworld, numpy), and in it: torch, peft, minari and the experiments are absent; every
``VLAPro/...`` id makes, resets and passes ``check_suite_env`` (SB3's checker is skipped there,
and the check says so); a user's own ``memory.py`` beside the script breaks nothing. Set
``VLAPRO_SKIP_BASE_INSTALL=1`` to skip (it needs the package index, or pip's cache).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import importlib.util, json, sys, warnings
    warnings.filterwarnings("ignore")
    import gymnasium as gym                                  # registers the ids (the .pth hook)
    import memory                                            # the user's own memory.py, beside this script
    assert memory.MINE == 1, "a user's memory.py must stay theirs"
    for old in ("wrappers", "policies", "experiments"):     # the old top-level names resolve to nothing of ours
        assert importlib.util.find_spec(old) is None, f"`import {old}` must not resolve: {importlib.util.find_spec(old)}"
    assert not [type(f).__name__ for f in sys.meta_path if "vlapro" in type(f).__module__.lower() and type(f).__name__ != "_AfterGymnasium"], sys.meta_path
    from vlapro_envs.registration import registered_ids
    from vlapro_envs.testing import check_suite_env
    absent = [m for m in ("torch", "peft", "minari", "stable_baselines3") if importlib.util.find_spec(m)]
    assert not absent, f"the base install pulled in {absent}"
    ids = registered_ids()
    notes = []
    for env_id in ids:
        env = gym.make(env_id)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_suite_env(env_id, steps=10)
        notes += [str(w.message) for w in caught if "Stable-Baselines3" in str(w.message) or "SB3" in str(w.message)]
    print(json.dumps({"ids": len(ids), "sb3_notes": notes[:1], "experiments": importlib.util.find_spec("vlapro_envs.experiments") is not None}))
""")


@pytest.fixture(scope="module")
def base_venv(tmp_path_factory):
    if os.environ.get("VLAPRO_SKIP_BASE_INSTALL"):
        pytest.skip("VLAPRO_SKIP_BASE_INSTALL is set")
    venv = tmp_path_factory.mktemp("base") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    out = subprocess.run([str(py), "-m", "pip", "install", "--quiet", str(ROOT)], capture_output=True, text=True)
    assert out.returncode == 0, f"pip install . failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return py


def test_base_install_runs_the_suite_alone(base_venv, tmp_path):
    import json

    (tmp_path / "memory.py").write_text("MINE = 1\n")
    (tmp_path / "check.py").write_text(SCRIPT)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "VIRTUAL_ENV"))}
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    out = subprocess.run([str(base_venv), "check.py"], cwd=tmp_path, capture_output=True, text=True, env=env,
                         timeout=1800)
    assert out.returncode == 0, f"{out.stdout[-3000:]}\n{out.stderr[-5000:]}"
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["ids"] >= 78  # 60 tasks + 18 family splits at least
    assert got["sb3_notes"], "check_suite_env must say that SB3's checker was skipped"
