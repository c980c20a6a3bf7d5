"""Package hygiene: light import, one-way imports, public names."""

import pathlib
import subprocess
import sys

import vlapro_envs.memory

ROOT = pathlib.Path(vlapro_envs.memory.__file__).resolve().parents[1]


def test_import_is_light():
    code = (
        "import sys, vlapro_envs.memory; heavy = [m for m in ('torch', 'peft', 'sentence_transformers', 'transformers', "
        "'vlapro_envs.policies', 'vlapro_envs.wrappers', 'vlapro_envs.experiments') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_memory_imports_no_upper_floor():
    for path in pathlib.Path(vlapro_envs.memory.__file__).parent.glob("*.py"):
        text = path.read_text()
        for line in text.splitlines():
            line = line.strip()
            if line.startswith(("import vlapro_envs", "from vlapro_envs")):
                # memory reads only itself and the core below it (errors, schema, storage, checkpoint)
                assert line.startswith(("from vlapro_envs.memory", "import vlapro_envs.memory", "from vlapro_envs.errors",
                                        "from vlapro_envs.schema", "from vlapro_envs.storage", "from vlapro_envs.checkpoint")), (path, line)


def test_public_names():
    for name in ("ProceduralState", "ProceduralStateError", "ProceduralMemoryBank", "attach", "PrototypeBank",
                 "MiniLMEmbedder", "ExactMatchEmbedder", "Embedder", "RetrievalConfig", "MemoryBankError",
                 "BankFormatError", "ChecksumError", "AdapterShapeError", "SchemaVersionError"):
        assert name in vlapro_envs.memory.__all__ and hasattr(vlapro_envs.memory, name)
    assert issubclass(vlapro_envs.memory.MemoryBankError, ValueError)
    from vlapro_envs.memory.lora import make_lora, save_adapter  # noqa: F401
