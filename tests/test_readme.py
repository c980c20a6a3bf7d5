"""The README's Python blocks run as written, in order, in one namespace (as a reader pastes them)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.DOTALL)


def test_readme_has_python_blocks_and_two_commands():
    text = README.read_text()
    assert len(_blocks()) >= 4
    assert ".venv/bin/python -m pytest -n 2 tests" in text and "vlapro eval --quick" in text
    assert len(text.splitlines()) <= 250
    assert not re.search(r"(/tmp/|/root/|/home/[a-z]+/)\w", text)


def test_readme_blocks_run(tmp_path, monkeypatch):
    pytest.importorskip("pettingzoo")
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "__readme__"}
    for i, block in enumerate(_blocks()):
        try:
            exec(compile(block, f"README.md python block {i + 1}", "exec"), ns)
        except Exception as exc:  # name the block that broke
            raise AssertionError(f"README python block {i + 1} failed: {type(exc).__name__}: {exc}\n{block}") from exc
