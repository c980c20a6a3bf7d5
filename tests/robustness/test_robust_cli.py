"""CLI flag values: argparse ``type=`` functions refuse bad values with a message that names the flag
and says what is allowed (``--seeds a,b`` said "invalid literal for int() with base 10: 'a'")."""

from __future__ import annotations

import argparse

import pytest

from vlapro_envs.experiments.cliargs import int_list, name_list, nonneg_int, pos_float, pos_int


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vlapro", exit_on_error=False)
    p.add_argument("--seeds", type=int_list)
    p.add_argument("--seed", type=nonneg_int)
    p.add_argument("--max-steps", type=pos_int)
    p.add_argument("--lr", type=pos_float)
    p.add_argument("--tasks", type=name_list)
    return p


BAD = [
    (["--seeds", "a,b"], "--seeds", "'a' is not an int"),
    (["--seeds", "0,-1"], "--seeds", "-1 is not an int >= 0"),
    (["--seeds", ","], "--seeds", "is empty"),
    (["--seeds", "1.5"], "--seeds", "not an int"),
    (["--seeds", "9" * 10_000], "--seeds", "not an int"),  # beyond int()'s digit limit: still ours
    (["--seed", "-1"], "--seed", "-1 is not an int >= 0"),
    (["--seed", "x"], "--seed", "not an int"),
    (["--seed", ""], "--seed", "not an int"),
    (["--max-steps", "-3"], "--max-steps", "-3 is not an int >= 1"),
    (["--max-steps", "0"], "--max-steps", "0 is not an int >= 1"),
    (["--lr", "nan"], "--lr", "finite number > 0"),
    (["--lr", "inf"], "--lr", "finite number > 0"),
    (["--lr=-1e-3"], "--lr", "finite number > 0"),
    (["--lr", "fast"], "--lr", "not a number"),
    (["--tasks", ", ,"], "--tasks", "is empty"),
]


@pytest.mark.parametrize("argv, flag, needle", BAD, ids=[" ".join(a)[:30] for a, _, _ in BAD])
def test_bad_flag_values_name_the_flag(argv, flag, needle):
    with pytest.raises(argparse.ArgumentError) as info:
        parser().parse_args(argv)
    msg = str(info.value)
    assert msg.startswith(f"argument {flag}:") and needle in msg and len(msg) < 400, msg


def test_good_values():
    a = parser().parse_args(["--seeds", "0, 1,2", "--seed", "7", "--max-steps", "3", "--lr", "1e-4", "--tasks", "reach,push"])
    assert (a.seeds, a.seed, a.max_steps, a.lr, a.tasks) == ((0, 1, 2), 7, 3, 1e-4, ("reach", "push"))


def test_exit_message_on_the_command_line(capsys):
    p = argparse.ArgumentParser(prog="vlapro")
    p.add_argument("--seeds", type=int_list)
    with pytest.raises(SystemExit) as info:
        p.parse_args(["--seeds", "a,b"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --seeds: 'a' is not an int" in err and "invalid literal" not in err
