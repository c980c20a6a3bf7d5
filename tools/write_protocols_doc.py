"""Writes the generated tables of docs/protocols.md from the Gymnasium registry and Meta-World's benchmark lists.

    python tools/write_protocols_doc.py

Each table sits between ``<!-- BEGIN name -->`` and ``<!-- END name -->``; the prose around them
is left alone. Counts come from the registry (what ``gym.make`` sees), not from hand-written text.
The file is written through the project's one atomic writer (:func:`vlapro_envs.storage.atomic_write_text`:
temporary file, fsync, rename, directory fsync).
"""

from __future__ import annotations

import re
from pathlib import Path

from vlapro_envs.storage import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "protocols.md"


def counts() -> dict[str, int]:
    """Ids in the registry by kind (single-task, family split, protocol, deprecated alias)."""
    import gymnasium as gym

    import vlapro_envs  # noqa: F401  (registers)
    from vlapro_envs.catalog import NAMESPACE, list_tasks
    from vlapro_envs.protocols import protocol_ids

    ours = [i for i in gym.registry if i.startswith(NAMESPACE + "/")]
    tasks = {t.env_id for t in list_tasks()}
    protocols = set(protocol_ids())
    deprecated = {i for i in ours if "_" in i}
    families = [i for i in ours if i not in tasks | protocols | deprecated and gym.registry[i].entry_point is not None
                and str(gym.registry[i].entry_point).endswith("FamilyEnv")]
    return {"tasks": len(tasks), "family splits": len(families), "protocol ids": len(protocols),
            "deprecated aliases": len(deprecated), "all ids": len(ours)}


def protocol_table() -> str:
    import gymnasium as gym

    from vlapro_envs.protocols import PROTOCOLS, protocol_ids, protocol_tasks

    like = {"MT": "MT10 / MT50", "ML-train": "ML10-train / ML45-train", "ML-test": "ML10-test / ML45-test"}
    rows = ["| id (`gym.make_vec`) | envs (one per task) | split | one-hot task id | ends on success | Meta-World analogue |",
            "|---|---|---|---|---|---|"]
    for name in protocol_ids():
        assert name in gym.registry, name
        stem = name.split("/", 1)[1][:-3]
        protocol = next(p for p in PROTOCOLS if stem == p or stem.endswith("-" + p))
        family = None if stem == protocol else stem[: -len(protocol) - 1]
        fam = None if family is None else family.replace("-", "_")
        split, defaults = PROTOCOLS[protocol]
        n = len(protocol_tasks(protocol, fam))
        rows.append(f"| `{name}` | {n} | {split} | {'yes' if defaults.get('use_one_hot') else 'no'} | "
                    f"{'yes' if defaults.get('terminate_on_success') else 'no'} | {like[protocol]} |")
    return "\n".join(rows)


def overlap_table() -> str:
    """How many of our tasks are built on each stock benchmark's Meta-World envs, per split."""
    import metaworld.env_dict as d

    from vlapro_envs.catalog import list_tasks

    sets = {"MT10": set(d.MT10_V3), "MT50": set(d.MT50_V3), "ML10-train": set(d.ML10_V3["train"]),
            "ML10-test": set(d.ML10_V3["test"]), "ML45-train": set(d.ML45_V3["train"]),
            "ML45-test": set(d.ML45_V3["test"])}
    rows = ["| stock benchmark | its tasks | our seen tasks on them | our unseen tasks on them | our pretrain tasks on them |",
            "|---|---|---|---|---|"]
    for name, envs in sets.items():
        cells = []
        for split in ("seen", "unseen", "pretrain"):
            ours = [t.name for t in list_tasks(split=split) if t.metaworld_env in envs]
            cells.append(str(len(ours)))
        rows.append(f"| {name} | {len(envs)} | " + " | ".join(cells) + " |")
    variants = [t.name for t in list_tasks() if t.metaworld_env not in d.ALL_V3_ENVIRONMENTS]
    rows.append("")
    rows.append(f"{len(variants)} of our tasks are procedural variants with no stock counterpart "
                f"(`vlapro_envs.variants`): {', '.join(sorted(variants))}.")
    ml45_test = sorted(d.ML45_V3["test"])
    placed = {t.metaworld_env: t.split for t in list_tasks() if t.metaworld_env in ml45_test}
    rows.append("")
    rows.append("ML45's five test tasks in our splits: " + ", ".join(
        f"`{e.removesuffix('-v3')}` ({placed.get(e, 'absent')})" for e in ml45_test) + ".")
    return "\n".join(rows)


def family_table() -> str:
    import gymnasium as gym

    from vlapro_envs.catalog import family_env_id, list_families

    rows = ["| family | seen | unseen | pretrain | family-split ids (`gym.make`: a task per reset) |", "|---|---|---|---|---|"]
    for family, splits in sorted(list_families().items()):
        ids = [family_env_id(family, s) for s in ("seen", "unseen", "pretrain") if s in splits]
        assert all(i in gym.registry for i in ids), ids
        n = [str(len(splits.get(s, []))) for s in ("seen", "unseen", "pretrain")]
        rows.append(f"| {family} | " + " | ".join(n) + " | " + ", ".join(f"`{i}`" for i in ids) + " |")
    return "\n".join(rows)


def summary() -> str:
    c = counts()
    return (f"The registry holds **{c['all ids']}** `VLAPro/` ids: {c['tasks']} single-task ids, "
            f"{c['family splits']} family-split ids (catalog, track and bimanual families), {c['protocol ids']} protocol ids and "
            f"{c['deprecated aliases']} deprecated aliases (the old underscore spelling).")


SECTIONS = {"summary": summary, "protocols": protocol_table, "overlap": overlap_table, "families": family_table}


def render(text: str) -> str:
    for name, fn in SECTIONS.items():
        pattern = re.compile(rf"(<!-- BEGIN {name} -->\n)(?:.*?\n)?(<!-- END {name} -->)", re.DOTALL)
        if not pattern.search(text):
            raise SystemExit(f"{DOC} lacks the markers of section {name!r}")
        body = fn()
        text = pattern.sub(lambda m: m.group(1) + body + "\n" + m.group(2), text)
    return text


def main() -> None:
    atomic_write_text(DOC, render(DOC.read_text(encoding="utf-8")))
    print(summary())


if __name__ == "__main__":
    main()
