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


def _bench_eval():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_eval", README.parent / "benchmarks" / "bench_eval.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_speed_benchmark_times_the_readme_main_job_as_written(tmp_path):
    """bench_eval's part 6 runs the README's own main-job command, step by step, not a copy of it."""
    bench = _bench_eval()
    steps = bench.readme_main_job(README)
    block = next(b for b in re.findall(r"```bash\n(.*?)```", README.read_text(), re.DOTALL) if "vlapro eval" in b)
    assert " && ".join(steps) == " ".join(block.split())
    assert steps[0].startswith("python3 -m venv") and "pip install" in steps[1] and "vlapro eval --quick" in steps[-1]
    other = tmp_path / "README.md"
    other.write_text("# x\n\n```bash\npython3 -m venv .venv && \\\n  .venv/bin/vlapro eval --quick\n```\n")
    assert bench.readme_main_job(other) == ["python3 -m venv .venv", ".venv/bin/vlapro eval --quick"]
    other.write_text("# x\n\n```bash\npytest\n```\n")
    with pytest.raises(SystemExit, match="no ```bash block that runs `vlapro eval`"):
        bench.readme_main_job(other)
