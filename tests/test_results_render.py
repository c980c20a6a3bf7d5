"""The committed tables re-render from their committed JSON byte for byte, through the code that wrote them.

A reader can trust a table in ``docs/results/`` only if the numbers in it are the ones its JSON
holds; these tests re-run the package's own renderers on the committed JSON and compare the text.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from vlapro_envs.experiments.behavior_report import ablation_markdown
from vlapro_envs.experiments.evaluation import format_markdown as table1_markdown

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
TABLE1 = sorted((RESULTS / "vlapro_table1").glob("*.json"))


def test_there_are_tables_to_check():
    assert len(TABLE1) >= 3


@pytest.mark.parametrize("path", TABLE1, ids=lambda p: p.stem)
def test_vlapro_table1_rerenders_from_its_json(path):
    result = json.loads(path.read_text())
    title = f"VLA-Pro table 1 on vlapro-envs, {result['track']} track"
    expected = f"# {title}\n\nCommand: `{result['command']}`\n\n" + table1_markdown(result)
    assert path.with_suffix(".md").read_text() == expected


def test_behaviorvla_ablation_rerenders_from_its_json():
    path = RESULTS / "behaviorvla_ablation" / "behaviorvla_ablation.json"
    md = ablation_markdown(json.loads(path.read_text()),
                           earlier_build="docs/results/previous_build/behaviorvla_ablation.json")
    assert path.with_suffix(".md").read_text() == md


MACHINE_PATH = re.compile(r"(?<![\w.])(/tmp|/work|/root|/home|/Users|/private|/var/folders)/")


def test_committed_results_and_docs_name_no_machine_path():
    """Results and docs name paths relative to the repo (or a root the user chose), never this machine's."""
    repo = RESULTS.parents[1]
    files = [*RESULTS.rglob("*.json"), *RESULTS.rglob("*.md"), *(repo / "docs").glob("*.md"), repo / "README.md",
             *(repo / "vlapro_envs" / "data" / "perception").glob("*.*")]
    bad = [f"{f.relative_to(repo)}: {m.group(0)}..." for f in files if f.suffix in (".json", ".md")
           for m in MACHINE_PATH.finditer(f.read_text(encoding="utf-8"))]
    assert not bad, bad


def test_run_line_writes_paths_under_the_working_directory_relative_to_it(tmp_path, monkeypatch):
    from vlapro_envs.experiments.results import run_line

    monkeypatch.chdir(tmp_path)
    line = run_line("x.py", ["--root", str(tmp_path / "artifacts" / "q"), f"--out={tmp_path / 'o'}", "/elsewhere/p"])
    assert line == "`python benchmarks/x.py --root artifacts/q --out=o /elsewhere/p`"
