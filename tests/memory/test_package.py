"""Package hygiene: light import, one-way imports, public names."""

import pathlib
import subprocess
import sys

import memory

ROOT = pathlib.Path(memory.__file__).resolve().parents[1]


def test_import_is_light():
    code = (
        "import sys, memory; heavy = [m for m in ('peft', 'sentence_transformers', 'transformers', "
        "'vlapro_envs', 'policies', 'wrappers') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_memory_imports_no_upper_floor():
    for path in pathlib.Path(memory.__file__).parent.glob("*.py"):
        text = path.read_text()
        for pkg in ("vlapro_envs", "policies", "wrappers"):
            assert f"import {pkg}" not in text and f"from {pkg}" not in text, (path, pkg)


def test_public_names():
    for name in ("ProceduralState", "ProceduralStateError", "ProceduralMemoryBank", "attach", "PrototypeBank",
                 "MiniLMEmbedder", "ExactMatchEmbedder", "Embedder", "RetrievalConfig", "MemoryBankError",
                 "BankFormatError", "ChecksumError", "AdapterShapeError", "SchemaVersionError"):
        assert name in memory.__all__ and hasattr(memory, name)
    assert issubclass(memory.MemoryBankError, ValueError)
    from memory.lora import make_lora, save_adapter  # noqa: F401
