"""The floors of docs/architecture.md, checked on the source: imports flow one way, every import resolves by its path.

Each Python file of the repository is parsed (no import is run) and each ``vlapro_envs...``
import it makes, at any depth, is given the floor it lands on. A floor may import itself and
the floors below it, never one above:

    core (errors, schema, storage, checkpoint, config) < suite (the rest of vlapro_envs/) < memory
    < policies < wrappers < experiments < benchmarks, tools

Benchmarks and tools import only public names (no ``_private`` module or name), no tests, and
no sibling script; nothing edits ``sys.path``.
"""

from __future__ import annotations

import ast
import re
import importlib.util
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FLOORS = ["core", "suite", "memory", "policies", "wrappers", "experiments", "top"]
CORE = {"errors", "schema", "storage", "checkpoint", "config"}
UPPER = {"memory", "policies", "wrappers", "experiments"}


def floor_of_module(name: str) -> str | None:
    """The floor of an importable name (``vlapro_envs.memory.bank`` -> ``memory``); None if not ours."""
    parts = name.split(".")
    if parts[0] != "vlapro_envs":
        return None
    if len(parts) == 1:
        return "suite"
    if parts[1] in UPPER:
        return parts[1]
    return "core" if parts[1] in CORE else "suite"


def floor_of_file(path: Path) -> str:
    rel = path.relative_to(ROOT).parts
    if rel[0] in UPPER:
        return rel[0]
    if rel[0] == "vlapro_envs":
        return "core" if len(rel) == 2 and Path(rel[1]).stem in CORE else "suite"
    return "top"


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("").parts
    if rel[0] in UPPER:
        rel = ("vlapro_envs", *rel)
    return ".".join(rel[:-1] if rel[-1] == "__init__" else rel)


def source_files() -> list[Path]:
    files = []
    for top in ("vlapro_envs", *sorted(UPPER), "benchmarks", "tools"):
        for dirpath, dirnames, filenames in os.walk(ROOT / top):  # not followed: vlapro_envs/<floor> are links
            dirnames[:] = [d for d in dirnames if d != "__pycache__" and not (Path(dirpath) / d).is_symlink()]
            files += [Path(dirpath) / f for f in filenames if f.endswith(".py")]
    return sorted(files)


def imports_of(path: Path) -> list[tuple[int, str, list[str]]]:
    """``(line, module, names)`` for every import in the file, relative ones made absolute."""
    tree = ast.parse(path.read_text(), str(path))
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join([*base, mod] if mod else base)
            out.append((node.lineno, mod, [a.name for a in node.names]))
    return out


FILES = source_files()


def test_the_tree_is_what_the_rule_reads():
    assert len(FILES) > 90
    assert {floor_of_file(f) for f in FILES} == set(FLOORS)


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_flow_down_the_floors(path):
    mine = FLOORS.index(floor_of_file(path))
    bad = []
    for line, mod, names in imports_of(path):
        targets = [mod] + [f"{mod}.{n}" for n in names if floor_of_module(f"{mod}.{n}") != floor_of_module(mod)]
        for target in targets:
            floor = floor_of_module(target)
            if floor is not None and FLOORS.index(floor) > mine:
                bad.append(f"line {line}: {target} ({floor}) from the {FLOORS[mine]} floor")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("path", [f for f in FILES if floor_of_file(f) == "top"], ids=lambda p: str(p.relative_to(ROOT)))
def test_scripts_use_public_names_only(path):
    bad = []
    for line, mod, names in imports_of(path):
        top = mod.split(".")[0]
        if top in ("tests", "benchmarks", "tools", "_common") or importlib.util.find_spec(top) is None and (path.parent / f"{top}.py").exists():
            bad.append(f"line {line}: imports {mod} (a test or a sibling script)")
        if floor_of_module(mod) and any(p.startswith("_") for p in mod.split(".")):
            bad.append(f"line {line}: private module {mod}")
        if floor_of_module(mod):
            bad += [f"line {line}: private name {mod}.{n}" for n in names if n.startswith("_")]
    text = path.read_text()
    if "sys.path.insert" in text or "sys.path.append" in text:
        bad.append("edits sys.path")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("floor", sorted(UPPER))
def test_each_floor_installs_under_the_one_root_by_its_path(floor):
    link = ROOT / "vlapro_envs" / floor
    assert link.is_symlink() and os.readlink(link) == f"../{floor}"
    spec = importlib.util.find_spec(f"vlapro_envs.{floor}")
    assert Path(spec.origin).resolve() == (ROOT / floor / "__init__.py").resolve()
    text = (ROOT / floor / "__init__.py").read_text()
    assert f'check_import_name(__name__, "{floor}")' in text  # `import memory` from the checkout is refused


def test_no_module_renaming_finder_is_installed():
    import sys

    import vlapro_envs.experiments  # noqa: F401  (every floor imported)
    import vlapro_envs.wrappers  # noqa: F401

    ours = [f for f in sys.meta_path if "vlapro" in (getattr(type(f), "__module__", "") or "").lower()]
    assert [type(f).__name__ for f in ours] in ([], ["_AfterGymnasium"])  # the registration hook renames nothing


PRODUCT = [f for f in FILES if floor_of_file(f) != "top"]
BUILTIN_RAISE = re.compile(r"^\s*raise (ValueError|TypeError|KeyError|IndexError|LookupError|RuntimeError|OSError|"
                           r"FileNotFoundError|FileExistsError|PermissionError|AssertionError|ImportError|"
                           r"AttributeError|NotImplementedError)\b")


def test_one_idea_per_module_no_module_over_700_lines():
    long = {str(f.relative_to(ROOT)): n for f in FILES if (n := len(f.read_text().splitlines())) > 700}
    assert not long, long


def test_product_code_raises_project_errors():
    """At most 10 raises of a builtin exception in product code: the module ``__getattr__``'s AttributeError
    and the abstract methods' NotImplementedError; everything else is a VLAProError subclass of the builtin."""
    found = [f"{f.relative_to(ROOT)}:{i}: {line.strip()}" for f in PRODUCT
             for i, line in enumerate(f.read_text().splitlines(), 1) if BUILTIN_RAISE.match(line)]
    assert len(found) <= 10, "\n".join(found)
    assert all("AttributeError" in x or "NotImplementedError" in x for x in found), "\n".join(found)


def test_one_atomic_writer():
    """Only vlapro_envs/storage.py renames files into place (``os.replace``/``os.rename``); every other writer calls it
    (a rename inside the temporary folder that ``storage.atomic_directory`` commits is not a second writer)."""
    renames = [f"{f.relative_to(ROOT)}:{i}" for f in FILES if f.name != "storage.py"
               for i, line in enumerate(f.read_text().splitlines(), 1)
               if re.search(r"\bos\.(replace|rename)\(|\bshutil\.move\(", line)]
    assert not renames, renames
