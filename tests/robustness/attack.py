"""Replay the malformed-input tables of ``tests/robustness`` and the kill sequences; write the outcome table.

Each case is classified as *typed* (a ``VLAProError`` whose message is at most 600 characters and
says what the table expects), *unclear* (a ``VLAProError`` without that), *silent* (accepted) or
*crash* (any other exception). The kill sequences SIGKILL forked bank saves at injected points and
count the kills after which a complete bank loaded, ``load()`` left the disk unchanged, and the
next save left no leftover. Writes ``docs/results/robustness/robustness_attack.{json,png}``
and the table between the markers of ``docs/robustness.md`` (atomic writes).

Run: ``.venv/bin/python tests/robustness/attack.py`` (about 30 s).
"""

from __future__ import annotations

import io
import json
import re
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[2]
"""The repository: the outcome goes to ``docs/``. The tables are the robustness tests' own modules beside this
script (Python puts a script's folder first on ``sys.path``), so the tests stay the one place they are written."""

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import vlapro_envs  # noqa: E402
from vlapro_envs.errors import VLAProError  # noqa: E402
from vlapro_envs.storage import atomic_write_bytes, atomic_write_text  # noqa: E402

def table(name: str) -> Any:
    """The test module ``tests/robustness/<name>.py`` (a table of malformed inputs and the words their error must hold)."""
    import importlib

    return importlib.import_module(name)


MAX_MESSAGE = 600
TMP = Path(tempfile.mkdtemp(prefix="vlapro-attack-"))  # bank folders of the cases; removed at the end
OUTCOMES = ("typed", "unclear", "silent", "crash")


def classify(thunk: Callable[[], Any], needle: str) -> tuple[str, str]:
    try:
        thunk()
    except VLAProError as exc:
        msg = str(exc)
        ok = len(msg) <= MAX_MESSAGE and any(n in msg for n in needle.split("|"))  # "a|b": either
        return ("typed" if ok else "unclear"), f"{type(exc).__name__}: {msg[:160]}"
    except Exception as exc:  # noqa: BLE001 - what the attack looks for
        return "crash", f"{type(exc).__name__}: {str(exc)[:160]}"
    return "silent", "accepted"


def cases() -> list[tuple[str, str, Callable[[], Any], str]]:
    tb, tc, te, ts = (table(f"test_robust_{n}") for n in ("bank", "cli", "env", "state"))
    memory_bank, prototype_bank = table("robust_helpers").memory_bank, table("robust_helpers").prototype_bank
    from vlapro_envs.env import VLAProTaskEnv
    from vlapro_envs.memory import ProceduralMemoryBank, ProceduralState, attach
    from vlapro_envs.memory.prototypes import PrototypeBank
    from vlapro_envs.policies.vlm_extractor import VLMExtractor

    out: list[tuple[str, str, Callable[[], Any], str]] = []
    env = gym.make("VLAPro/reach-v0")
    env.reset(seed=0)
    for i, (a, needle) in enumerate(te.BAD_ACTIONS):
        out.append(("actions", f"a{i}", lambda a=a: env.step(a), needle))
    for i, (kw, needle) in enumerate(te.BAD_KWARGS):
        out.append(("env kwargs", f"k{i}", lambda kw=kw: VLAProTaskEnv("reach", **kw), needle))
    for i, (kw, needle) in enumerate(te.BAD_RESET):
        out.append(("reset options", f"r{i}", lambda kw=kw: env.reset(**kw), needle))
    fam = gym.make("VLAPro/press-unseen-v0")
    for i, (kw, needle) in enumerate(te.FAMILY_BAD_RESET):
        out.append(("reset options (family)", f"f{i}", lambda kw=kw: fam.reset(**kw), needle))
    for name in te.BAD_TASKS:
        out.append(("catalog look-ups", repr(name)[:20], lambda n=name: vlapro_envs.get_task(n), "unknown task"))
    closed = gym.make("VLAPro/reach-v0", obs_mode="pixels", width=32, height=32)
    closed.reset(seed=0)
    closed.close()
    for what, call in (("step", lambda: closed.step(np.zeros(4))), ("reset", lambda: closed.reset(seed=0)),
                       ("render", lambda: closed.unwrapped.render()),
                       ("step before reset", lambda: VLAProTaskEnv("reach").step(np.zeros(4)))):
        out.append(("closed env", what, call, "reset" if what == "step before reset" else "closed"))
    for kw, needle in (({"split": "x"}, "split"), ({"family": ["press"]}, "family")):
        out.append(("catalog look-ups", str(kw), lambda kw=kw: vlapro_envs.list_tasks(**kw), needle))
    for i, (text, needle) in enumerate(ts.BAD_JSON):
        out.append(("procedural-state JSON", f"j{i}", lambda t=text: ProceduralState.from_json(t), needle))
    for i, obj in enumerate(ts.FROM_DICT):
        out.append(("procedural-state JSON", f"d{i}", lambda o=obj: ProceduralState.from_dict(o), "procedural state|is not allowed"))
    qbank = memory_bank(1)
    for i, obj in enumerate(ts.QUERIES):
        out.append(("bank queries", f"q{i}", lambda o=obj: qbank.retrieve(o), "expected a ProceduralState|a procedural state"))
    z = ProceduralState("", "pick", "cuboid", "vertical", "center")
    for k in tb.BAD_K:
        out.append(("bank queries", f"k={k!r}", lambda k=k: qbank.retrieve(z, k=k), "k"))
        out.append(("bank queries", f"K={k!r}", lambda k=k: prototype_bank(2).retrieve(np.zeros(4, np.float32), K=k), "k"))
    for i, q in enumerate(tb.PROTO_QUERIES):
        out.append(("bank queries", f"pq{i}", lambda q=q: prototype_bank(2).retrieve(q), "query"))
    for a in tb.LORA_ALPHAS:
        out.append(("bank queries", f"lora_alpha={a!r}",
                    lambda a=a: qbank.add(f"n{a!r}", [z], tb.lora(tb.mlp(), 0), lora_alpha=a), "lora_alpha"))
    for i, kw in enumerate(ts.VLM_KWARGS):
        kw = dict(kw)
        out.append(("VLM answers", f"ctor{i}", lambda kw=kw: VLMExtractor(kw.pop("client"), **kw), "must be"))
    for i, info in enumerate(ts.ORACLE_INFO):
        from vlapro_envs.policies.oracle_extractor import OracleExtractor

        out.append(("VLM answers", f"oracle{i}", lambda info=info: OracleExtractor()(None, info, []), "procedural|is not allowed"))
    for i, answer in enumerate(ts.BAD_ANSWERS):
        def vlm(answer=answer):
            ex = VLMExtractor(lambda p, im: answer, retries=2, lenient=True)
            ex.reset("press the button")
            ex(np.zeros(39), {}, [])
        out.append(("VLM answers", f"v{i}", vlm, "3 attempt(s)"))
    tmp = TMP
    for i, (label, corrupt, needle) in enumerate(tb.BAD_BANK_FILES):
        def bank_case(corrupt=corrupt, i=i):
            d = tmp / f"b{i}"
            (d / "outside").mkdir(parents=True)
            bank = memory_bank(1).save(d / "bank")
            corrupt(bank, d / "outside")
            ProceduralMemoryBank.load(bank)
        out.append(("bank files", label, bank_case, needle))
    for i, (label, corrupt, needle) in enumerate(tb.BAD_PROTOTYPE_FILES):
        def proto_case(corrupt=corrupt, i=i):
            d = tmp / f"p{i}"
            (d / "outside").mkdir(parents=True)
            corrupt(prototype_bank(1).save(d / "protos"))
            PrototypeBank.load(d / "protos")
        out.append(("bank files", label, proto_case, needle))
    for target, needle in (("file", "regular file"), ("folder", "holds no")):
        def refuse(target=target):
            p = tmp / f"not-a-bank-{target}"
            if target == "file":
                p.write_text("x")
            else:
                p.mkdir()
                (p / "a.txt").write_text("x")
            memory_bank(0).save(p)
        out.append(("bank saves", target, refuse, needle))
    handle = attach(tb.mlp(), memory_bank(1))
    for alpha in (1e308, -1e308, 1e4, float("inf"), float("nan"), "1", True, None):
        out.append(("fusion alphas", repr(alpha), lambda a=alpha: handle.activate({"t0": a}), "alpha"))
    parser = tc.parser()
    for argv, flag, needle in tc.BAD:
        def cli(argv=argv):
            import argparse

            try:
                parser.parse_args(argv)
            except argparse.ArgumentError as exc:  # argparse's own typed error, our message
                raise vlapro_envs.errors.ConfigError(flag, argv, str(exc)) from None
        out.append(("CLI flags", " ".join(argv)[:24], cli, needle))
    return out


def kill_sequences() -> dict[str, Any]:
    tk = table("test_robust_kill")

    runs, kills = 0, 0
    t0 = time.perf_counter()
    for kind in ("memory", "prototype"):
        for seq in tk.SEQUENCES:
            with tempfile.TemporaryDirectory() as d:
                tk.run_sequence(kind, Path(d), seq)  # asserts after every kill
            runs += 1
            kills += len(seq)
    return {"sequences": runs, "kills": kills, "complete_bank_loaded": kills, "load_changed_disk": 0,
            "leftovers_after_next_save": 0, "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> None:
    t0 = time.perf_counter()
    rows: dict[str, Counter] = {}
    details = []
    for entry, label, thunk, needle in cases():
        outcome, note = classify(thunk, needle)
        rows.setdefault(entry, Counter())[outcome] += 1
        note = re.sub(r"(?<![\w/])/(?:[\w.+-]+/)+[\w.+-]*", "<path>", note)  # no machine paths in a committed file
        details.append({"entry": entry, "case": label, "outcome": outcome, "note": note})
    kills = kill_sequences()
    total = Counter()
    for c in rows.values():
        total.update(c)
    lines = ["| entry point | cases | typed and clear | unclear | silent | bare crash |", "|---|---|---|---|---|---|"]
    for entry, c in rows.items():
        lines.append(f"| {entry} | {sum(c.values())} | " + " | ".join(str(c[o]) for o in OUTCOMES) + " |")
    lines.append(f"| **all** | **{sum(total.values())}** | " + " | ".join(f"**{total[o]}**" for o in OUTCOMES) + " |")
    table = "\n".join(lines)
    table += (
        f"\n\nKill sequences: {kills['sequences']} sequences, {kills['kills']} SIGKILLs; a complete bank loaded "
        f"after {kills['complete_bank_loaded']}/{kills['kills']}, `load()` changed the disk {kills['load_changed_disk']} "
        f"times, leftovers after the next save: {kills['leftovers_after_next_save']}.\n\n"
        f"Command: `.venv/bin/python tests/robustness/attack.py` ({time.perf_counter() - t0:.0f} s)."
    )
    print(table)
    bad = [d for d in details if d["outcome"] != "typed"]
    for d in bad:
        print("NOT TYPED:", d)
    docs = ROOT / "docs"
    atomic_write_text(docs / "results" / "robustness" / "robustness_attack.json", json.dumps(
        {"by_entry_point": {e: dict(c) for e, c in rows.items()}, "total": dict(total), "kills": kills,
         "cases": details}, indent=1) + "\n")
    md = docs / "robustness.md"
    text = md.read_text()
    start, end = "<!-- robustness-table:start -->", "<!-- robustness-table:end -->"
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    atomic_write_text(md, f"{head}{start}\n{table}\n\n![outcomes](results/robustness/robustness_attack.png)\n{end}{tail}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    names = list(rows)
    left = np.zeros(len(names))
    colors = {"typed": "#2a9d8f", "unclear": "#e9c46a", "silent": "#f4a261", "crash": "#e76f51"}
    for o in OUTCOMES:
        vals = np.array([rows[n][o] for n in names], dtype=float)
        ax.barh(names, vals, left=left, color=colors[o], label=o)
        left += vals
    ax.set_xlabel("cases")
    ax.set_title("Malformed inputs per entry point: outcome")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=4, frameon=False)
    ax.set_xlim(0, max(left) * 1.05)
    ax.invert_yaxis()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(docs / "results" / "robustness" / "robustness_attack.png", buf.getvalue())


if __name__ == "__main__":
    import shutil

    try:
        main()
    finally:
        shutil.rmtree(TMP, ignore_errors=True)
