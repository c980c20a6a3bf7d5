"""The ``vlapro`` CLI as a new user meets it: both family spellings, a closed pipe, misspelt flags
and subcommands, unknown tasks pointing at ``vlapro tasks`` (issue 39, item 4)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from vlapro_envs.catalog import family_name, list_families
from vlapro_envs.errors import ConfigError
from vlapro_envs.experiments.cli import main


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's refusals
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_tasks_takes_the_family_in_both_spellings(capsys):
    code, hyphen, _ = _run(["tasks", "--family", "pick-place", "--json"], capsys)
    assert code == 0
    code, underscore, _ = _run(["tasks", "--family", "pick_place", "--json"], capsys)
    assert code == 0 and hyphen == underscore
    names = [t["family"] for t in json.loads(hyphen)]
    assert names and set(names) == {"pick_place"}


def test_family_name_is_the_one_rule_for_family_names():
    assert family_name("pick-place") == family_name("pick_place") == "pick_place"
    assert all(family_name(f.replace("_", "-")) == f for f in list_families())
    with pytest.raises(ConfigError, match="did you mean 'pick_place'"):
        family_name("pick-plce")
    with pytest.raises(ValueError, match="unknown family"):
        family_name(None)
    import gymnasium as gym

    from vlapro_envs.family import VLAProFamilyEnv
    from vlapro_envs.protocols import make_family_vec

    env = VLAProFamilyEnv("pick-place", "unseen")
    assert env.family == "pick_place"
    env.close()
    envs = make_family_vec("pick-place", "unseen", vector_strategy="sync", max_episode_steps=5)
    assert isinstance(envs, gym.vector.VectorEnv) and envs.num_envs == len(list_families()["pick_place"]["unseen"])
    envs.close()


def test_unknown_family_names_the_closest_and_vlapro_families(capsys):
    code, _, err = _run(["tasks", "--family", "pick-plce"], capsys)
    assert code == 2 and "did you mean 'pick_place'" in err and "`vlapro families`" in err


def test_a_closed_pipe_ends_quietly_with_141():
    """``vlapro tasks --json | head -c 1``: the reader goes away after one byte of about 80 kB."""
    proc = subprocess.Popen([sys.executable, "-m", "vlapro_envs.experiments.cli", "tasks", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=os.path.dirname(__file__))
    first = os.read(proc.stdout.fileno(), 1)
    proc.stdout.close()
    _, err = proc.communicate(timeout=120)
    assert first == b"["
    assert proc.returncode == 141, err.decode()[-2000:]
    assert b"Traceback" not in err and b"BrokenPipe" not in err, err.decode()[-2000:]


def test_a_misspelt_flag_suggests_the_right_one_under_the_subcommand_usage(capsys):
    code, _, err = _run(["rollout", "--task", "reach", "--sed", "3"], capsys)
    assert code == 2
    assert "did you mean --seed?" in err and "usage: vlapro rollout" in err, err
    code, _, err = _run(["tasks", "--jsn"], capsys)
    assert code == 2 and "did you mean --json?" in err and "usage: vlapro tasks" in err, err


def test_a_misspelt_subcommand_or_choice_suggests_the_right_one(capsys):
    code, _, err = _run(["taks"], capsys)
    assert code == 2 and "did you mean 'tasks'?" in err, err
    code, _, err = _run(["tasks", "--split", "sen"], capsys)
    assert code == 2 and "did you mean 'seen'?" in err, err


def test_an_unknown_task_points_at_vlapro_tasks_not_a_python_function(capsys):
    code, _, err = _run(["demos", "--tasks", "pik-place", "--episodes", "1"], capsys)
    assert code == 2 and "`vlapro tasks`" in err and "pick-place" in err, err
    assert "list_tasks()" not in err
    code, _, err = _run(["rollout", "--task", "no-such-task"], capsys)
    assert code == 2 and "`vlapro tasks`" in err and "list_tasks()" not in err, err
