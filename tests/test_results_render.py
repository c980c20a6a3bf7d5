"""The committed tables re-render from their committed JSON byte for byte, through the code that wrote them.

A reader can trust a table in ``docs/results/`` only if the numbers in it are the ones its JSON
holds; these tests re-run the package's own renderers on the committed JSON and compare the text.
"""

from __future__ import annotations

import json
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
