"""A benchmark's results on disk: JSON, Markdown and PNG written atomically, with the command and software that made them.

Every benchmark script (``benchmarks/``) writes its result the same way: the JSON record and its
Markdown table side by side (:func:`publish`), each through the project's one atomic writer
(:func:`vlapro_envs.storage.atomic_write_text`: temporary file, fsync, rename, directory fsync),
figures through :func:`vlapro_envs.experiments.report.save_figure`. The record names the command
that produced it (:func:`run_line`, pasteable back into a shell) and the software it ran on
(:func:`environment`). A long benchmark caches each unit of work as JSON with the settings that
decide it (``{"fingerprint": ..., ...}``) and reuses it when they match (:func:`cached_json`).

Example:
    >>> from vlapro_envs.experiments.results import markdown_table, seed_spec
    >>> print(markdown_table(["task", "rate"], [["reach", "100%"]]))
    | task | rate |
    |---|---|
    | reach | 100% |
    >>> seed_spec([0, 1, 2])
    '0..2'
"""

from __future__ import annotations

import hashlib
import json
import platform
import shlex
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

from vlapro_envs.errors import ConfigError

__all__ = [
    "SeedSpecError",
    "write_json",
    "write_text",
    "write_png",
    "publish",
    "run_line",
    "markdown_table",
    "environment",
    "pct",
    "digest",
    "cached_json",
    "seed_spec",
    "parse_seeds",
]


class SeedSpecError(ConfigError):
    """A ``--seed-list`` item that is not an integer or an ``a-b`` range of integers."""


def write_json(path: str | Path, obj: Any) -> None:
    """``obj`` as indented JSON (one space, a final newline), written atomically."""
    from vlapro_envs.storage import atomic_write_text

    atomic_write_text(Path(path), json.dumps(obj, indent=1) + "\n")


def write_text(path: str | Path, text: str) -> None:
    """``text`` (a final newline added where missing), written atomically."""
    from vlapro_envs.storage import atomic_write_text

    atomic_write_text(Path(path), text if text.endswith("\n") else text + "\n")


def write_png(fig: Any, path: str | Path, dpi: int = 120) -> str:
    """Save a matplotlib figure as PNG atomically (the project's one figure writer); returns the path."""
    from vlapro_envs.experiments.report import save_figure

    return save_figure(fig, Path(path), dpi=dpi)


def publish(name: str, result: dict[str, Any], md: str, results: str | Path) -> dict[str, Any]:
    """Write ``<results>/<name>.json`` and ``<results>/<name>.md`` atomically, print the Markdown, return ``result``."""
    results = Path(results)
    results.mkdir(parents=True, exist_ok=True)
    write_json(results / f"{name}.json", result)
    write_text(results / f"{name}.md", md)
    print(md)
    return result


def run_line(script: str, argv: Sequence[str] | None = None) -> str:
    """The command that produced a result, in backticks: ``python benchmarks/<script> <args>`` (``argv``, default
    ``sys.argv[1:]``), each argument shell-quoted so the line can be pasted back. ``script`` is the path under
    ``benchmarks/`` (e.g. ``"bench_env.py"``, ``"studies/pixel_readout.py"``). An absolute path under the
    working directory (``/home/me/vlapro-envs/artifacts/quick``, or ``--root=...``) is written relative to
    it, so a committed result names no machine path.

    Example:
        >>> import os
        >>> run_line("x.py", ["--root", os.path.join(os.getcwd(), "artifacts", "q"), "--n=3"])
        '`python benchmarks/x.py --root artifacts/q --n=3`'
    """
    args = [_relative_arg(a) for a in (sys.argv[1:] if argv is None else list(argv))]
    return f"`{shlex.join(['python', f'benchmarks/{script}', *args])}`"


def _relative_arg(arg: str) -> str:
    """``arg`` (or the value of ``--flag=value``) as a path relative to the working directory, if it is an absolute one under it."""
    flag, eq, value = arg.partition("=") if arg.startswith("-") else ("", "", arg)
    path = Path(value)
    if not path.is_absolute():
        return arg
    try:
        rel = path.relative_to(Path.cwd())
    except ValueError:
        return arg
    return f"{flag}{eq}{rel.as_posix() or '.'}"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A GitHub Markdown table; ``None`` cells are left empty."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join("" if c is None else str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def environment() -> dict[str, Any]:
    """The software a result ran on: Python, Meta-World, MuJoCo and the platform."""
    import metaworld
    import mujoco

    return {
        "python": platform.python_version(),
        "metaworld": getattr(metaworld, "__version__", "3.1.1"),
        "mujoco": mujoco.__version__,
        "platform": platform.platform(),
    }


def pct(successes: int, trials: int) -> str:
    """``"93%"``; ``"n/a"`` for no trials."""
    return f"{100.0 * successes / trials:.0f}%" if trials else "n/a"


def digest(obj: Any, length: int = 16) -> str:
    """A short, stable hex name for a JSON-able fingerprint (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:length]


def cached_json(path: str | Path, fingerprint: Any, fresh: bool = False) -> dict | None:
    """The JSON at ``path`` if it records ``fingerprint`` (compared as JSON: tuples were saved as lists); else None
    (also when ``fresh``, when the file is missing, or when it is not valid JSON: the unit is then run again)."""
    path = Path(path)
    if fresh or not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
    except ValueError:
        return None
    return d if d.get("fingerprint") == json.loads(json.dumps(fingerprint)) else None


def seed_spec(seeds: Sequence[int]) -> str | list[int]:
    """``"0..49"`` for a contiguous range, else the list."""
    s = list(seeds)
    if s and s == list(range(s[0], s[0] + len(s))):
        return f"{s[0]}..{s[-1]}"
    return s


def parse_seeds(n: int | None, spec: str | None) -> list[int]:
    """``--seeds N`` -> 0..N-1 (default 50); ``--seed-list 3,7,10-12`` -> that explicit list."""
    if spec:
        out: list[int] = []
        for part in spec.split(","):
            try:
                if "-" in part:
                    a, b = part.split("-")
                    out += range(int(a), int(b) + 1)
                elif part:
                    out.append(int(part))
            except ValueError:
                raise SeedSpecError("--seed-list", part, "must be an integer or a range a-b of integers") from None
        return out
    return list(range(int(n if n is not None else 50)))
