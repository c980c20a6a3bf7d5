"""VLA-Pro's procedural memory bank ``M = {(D_i, dtheta_i)}``: states, adapters, retrieval, storage.

On disk a bank is one directory (saved atomically, see :mod:`vlapro_envs.storage`)::

    bank.json                  format and schema versions, embedder id, retrieval config,
                               entries (task, D_i, adapter path, sha256 of its files),
                               sha256 of the embedding cache
    embeddings.safetensors     the cached unit vectors of every field text ("embeddings": (n, d))
    embedding_texts.json       the n texts, in row order
    adapters/<NNN>/            one peft adapter per task (adapter_config.json,
                               adapter_model.safetensors)

No pickle anywhere: loading a bank runs no code from it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from .embedders import Embedder, EmbeddingCache, MiniLMEmbedder, schema_texts
from .errors import (
    AdapterShapeError,
    BankFormatError,
    ChecksumError,
    DuplicateTaskError,
    EmbeddingError,
    EmptyBankError,
    MemoryBankError,
    RetrievalError,
    SchemaVersionError,
    UnknownTaskError,
)
from .lora import LoRAAdapter
from .retrieval import (
    ProceduralIndex,
    RetrievalConfig,
    VALUE_CODES,
    RetrievedMemory,
    SoftProceduralState,
    action_weights,
    check_k,
    fusion_weights,
    validate_method,
)
from vlapro_envs.schema import SCHEMA, SCHEMA_VERSION, SCORED_FIELDS, ProceduralState, ProceduralStateError
from vlapro_envs.errors import short_repr

from vlapro_envs.storage import (
    as_path,
    atomic_directory,
    dumps_json,
    inside,
    path_lock,
    prepare_save,
    read_bytes,
    read_json,
    read_saved,
    sha256_bytes,
    sha256_file,
)

__all__ = ["ProceduralMemoryBank", "BANK_FORMAT", "coerce_state"]

BANK_FORMAT = "vlapro-memory-bank/1"
_EMB_FILE = "embeddings.safetensors"
_TEXTS_FILE = "embedding_texts.json"


def coerce_state(state: Any) -> ProceduralState:
    """A :class:`ProceduralState` from itself, a mapping with the five keys, or strict JSON text."""
    if isinstance(state, ProceduralState):
        return state
    if isinstance(state, str):
        return ProceduralState.from_json(state)
    if isinstance(state, Mapping):
        return ProceduralState.from_dict(state)
    raise ProceduralStateError(
        f"expected a ProceduralState, a mapping or JSON text, got {type(state).__name__}: {short_repr(state)}"
    )


class ProceduralMemoryBank:
    """Procedural memories of seen tasks: each a state sequence ``D_i`` and a LoRA (VLA-Pro sec. 3.1-3.3).

    Retrieval scores the query against every state (eq. 5), keeps each task's best (eq. 4),
    takes the top k and turns their scores into fusion weights with a softmax (eq. 6). Exact
    ties at the k-th score never go by insertion order: by default every tied memory is fused
    (``RetrievalConfig.ties``, :mod:`vlapro_envs.memory.retrieval`).

    Args:
        embedder: field-text embedder (:class:`~vlapro_envs.memory.embedders.Embedder`); default
            :class:`~vlapro_envs.memory.embedders.MiniLMEmbedder`, loaded on first use. Every allowed field
            value is embedded once, on first use, and cached in the bank.
        config: :class:`~vlapro_envs.memory.retrieval.RetrievalConfig` (paper defaults).

    Example:
        >>> import torch
        >>> from vlapro_envs.memory.embedders import ExactMatchEmbedder
        >>> bank = ProceduralMemoryBank(ExactMatchEmbedder())
        >>> lora = {"0.lora_A.weight": torch.zeros(1, 3), "0.lora_B.weight": torch.zeros(2, 1)}
        >>> s = lambda a, o: ProceduralState("", a, o, "vertical", "center")
        >>> bank.add("pick-puck", [s("pick", "upright_cylindrical"), s("place", "cuboid")], lora, lora_alpha=1)
        >>> bank.add("press-button", [s("press", "button")], lora, lora_alpha=1)
        >>> [(r.task, round(r.score, 2)) for r in bank.retrieve(s("pick", "upright_cylindrical"), k=2)]
        [('pick-puck', 1.0), ('press-button', 0.3)]
    """

    def __init__(self, embedder: Embedder | None = None, config: RetrievalConfig | None = None) -> None:
        if config is None:
            config = RetrievalConfig()
        if not isinstance(config, RetrievalConfig):
            raise MemoryBankError(f"config must be a RetrievalConfig, got {short_repr(config)}")
        self._init(EmbeddingCache(embedder if embedder is not None else MiniLMEmbedder()), config)

    def _init(self, cache: EmbeddingCache, config: RetrievalConfig) -> None:
        self.config = config
        self._cache = cache
        self._layer_shapes: dict[str, tuple[int, int]] = {}
        self._tasks: list[str] = []
        self._task_row: dict[str, int] = {}
        self._states: list[list[ProceduralState]] = []
        self._codes: list[np.ndarray] = []
        self._adapters: list[LoRAAdapter] = []
        self._index: ProceduralIndex | None = None
        self._rank: np.ndarray | None = None

    # ----------------------------------------------------------------- contents
    @property
    def embedder_id(self) -> str:
        return self._cache.embedder_id

    @property
    def tasks(self) -> list[str]:
        return list(self._tasks)

    def __len__(self) -> int:
        return len(self._tasks)

    def __contains__(self, task: object) -> bool:
        return task in self._task_row

    @property
    def n_states(self) -> int:
        return int(sum(len(c) for c in self._codes))

    def states(self, task: str) -> list[ProceduralState]:
        return list(self._states[self._row(task)])

    def adapter(self, task: str) -> LoRAAdapter:
        return self._adapters[self._row(task)]

    def adapters(self) -> dict[str, LoRAAdapter]:
        """``{task: LoRAAdapter}`` in insertion order (what :func:`vlapro_envs.memory.attach` stacks)."""
        return dict(zip(self._tasks, self._adapters))

    def _row(self, task: str) -> int:
        try:
            return self._task_row[task]
        except (KeyError, TypeError):
            raise UnknownTaskError(f"task {short_repr(task)} is not in the bank; it holds {short_repr(self._tasks)}") from None

    def add(
        self,
        task: str,
        states: Iterable[Any],
        adapter: Any,
        *,
        lora_alpha: float | None = None,
    ) -> None:
        """Add one memory: ``task``'s procedural states ``D_i`` and its LoRA ``dtheta_i``.

        ``adapter``: a peft adapter directory, a ``PeftModel``, a :class:`LoRAAdapter`, or a peft
        LoRA state dict (then ``lora_alpha`` is required). ``states``: procedural states (objects,
        mappings or JSON text), at least one.
        """
        if not isinstance(task, str) or not task:
            raise MemoryBankError(f"task must be a non-empty string, got {short_repr(task)}")
        if task in self._task_row:
            raise DuplicateTaskError(f"task {short_repr(task)} is already in the bank")
        if isinstance(states, (str, bytes, Mapping, ProceduralState)):
            raise MemoryBankError(f"states of {task!r} must be a sequence of procedural states, got one {type(states).__name__}")
        states = [coerce_state(s) for s in states]
        if not states:
            raise MemoryBankError(f"states of {task!r} must hold at least one procedural state, got none")
        ad = LoRAAdapter.coerce(adapter, lora_alpha=lora_alpha, where=f"adapter of task {task!r}")
        for name, layer in ad.layers.items():
            shape = (int(layer.A.shape[1]), int(layer.B.shape[0]))
            known = self._layer_shapes.get(name, shape)
            if known != shape:
                raise AdapterShapeError(
                    f"adapter of task {task!r}: layer {name!r} maps {shape[0]} -> {shape[1]} features; "
                    f"the bank's other adapters give it {known[0]} -> {known[1]} (another architecture?)"
                )
        memo: dict[tuple, tuple] = {}
        codes = np.empty((len(states), 4), dtype=np.int16)
        for m, z in enumerate(states):
            key = z.key()
            c = memo.get(key)
            if c is None:
                c = memo[key] = tuple(VALUE_CODES[f][v] for f, v in zip(SCORED_FIELDS, key))
            codes[m] = c
        for name, layer in ad.layers.items():
            self._layer_shapes[name] = (int(layer.A.shape[1]), int(layer.B.shape[0]))
        self._task_row[task] = len(self._tasks)
        self._tasks.append(task)
        self._states.append(states)
        self._codes.append(codes)
        self._adapters.append(ad)
        self._index = None
        self._rank = None

    def without(self, tasks: Iterable[str]) -> "ProceduralMemoryBank":
        """A bank of every memory but ``tasks`` (leave-one-task-out), sharing this one's adapters,
        embeddings and retrieval config (nothing is copied); this bank is unchanged.

        Example:
            >>> import torch
            >>> from vlapro_envs.memory.embedders import ExactMatchEmbedder
            >>> from vlapro_envs.schema import ProceduralState
            >>> bank = ProceduralMemoryBank(ExactMatchEmbedder())
            >>> lora = {"0.lora_A.weight": torch.zeros(1, 3), "0.lora_B.weight": torch.zeros(2, 1)}
            >>> z = ProceduralState("", "push", "cuboid", "vertical", "back")
            >>> for t in ("push", "push-back"):
            ...     bank.add(t, [z], lora, lora_alpha=1)
            >>> bank.without(["push"]).tasks, bank.tasks
            (['push-back'], ['push', 'push-back'])
        """
        drop = [tasks] if isinstance(tasks, str) else list(tasks)
        for t in drop:
            self._row(t)  # an unknown task is an error, not a silent no-op
        out = type(self).__new__(type(self))
        out._init(self._cache, self.config)
        for task, states, ad in zip(self._tasks, self._states, self._adapters):
            if task not in drop:
                out.add(task, states, ad)
        return out

    # ----------------------------------------------------------------- retrieval
    def _name_rank(self) -> np.ndarray:
        """Each stored task's rank by name: the order-free secondary key of tie handling."""
        if self._rank is None or len(self._rank) != len(self._tasks):
            rank = np.empty(len(self._tasks), dtype=np.int64)
            rank[np.argsort(np.array(self._tasks, dtype=object), kind="stable")] = np.arange(len(self._tasks))
            self._rank = rank
        return self._rank

    def _get_index(self) -> ProceduralIndex:
        if self._index is None:
            self._cache.ensure(schema_texts())
            starts = np.cumsum([0] + [len(c) for c in self._codes[:-1]]) if self._codes else np.zeros(0, int)
            codes = np.concatenate(self._codes) if self._codes else np.zeros((0, 4), np.int16)
            self._index = ProceduralIndex(codes, starts, self._cache.field_tables())
        return self._index

    def retrieve(
        self, query: Any, k: int | None = None, *, method: str = "auto", config: RetrievalConfig | None = None
    ) -> list[RetrievedMemory]:
        """Top-k memories for ``query`` with eq. 6 fusion weights, best first.

        ``config`` (default: the bank's own) gives the weights, ``k``, temperature and floor for
        this call only, so several callers with different settings can share one bank.
        ``k`` defaults to ``config.k`` (capped at the bank size); an explicit ``k`` larger than
        the bank raises :class:`~vlapro_envs.memory.errors.RetrievalError`. ``method``: ``"exact"``,
        ``"index"`` or ``"auto"`` (index from ``config.index_min_states`` states). Returns ``[]``
        when ``config.min_score`` rejects every candidate (the caller runs the base model).
        With ``config.ties="fuse"`` (default) memories tied with the k-th score are all
        returned, so the list can be longer than ``k``; order: score, then task name.
        A :class:`~vlapro_envs.memory.retrieval.SoftProceduralState` query is scored by the expected
        eq. 5 similarity under its per-field probabilities (:mod:`vlapro_envs.memory.retrieval`).
        """
        cfg = self.config if config is None else config
        if not isinstance(cfg, RetrievalConfig):
            raise RetrievalError(f"config must be a RetrievalConfig, got {type(cfg).__name__}")
        validate_method(method)
        query = coerce_state(query)
        if not self._tasks:
            raise EmptyBankError("the bank holds no memories; add tasks before retrieving")
        k = min(cfg.k, len(self._tasks)) if k is None else check_k(k, len(self._tasks))
        index = self._get_index()
        if method == "auto":
            method = "index" if index.n_states >= cfg.index_min_states else "exact"
        soft = None
        if isinstance(query, SoftProceduralState):  # expected eq. 5 under the query's per-field distributions
            table = np.asarray([action_weights(a, cfg) for a in SCHEMA["action"]], dtype=np.float64)
            soft = index.soft_value_cosines(query, table)
        tasks, scores, rows = index.search(query, action_weights(query.action, cfg), k, method,
                                           name_rank=self._name_rank(), ties=cfg.ties, value_cosines=soft)
        if cfg.min_score is not None:
            keep = scores >= cfg.min_score
            tasks, scores, rows = tasks[keep], scores[keep], [r for r, kp in zip(rows, keep) if kp]
            if len(tasks) == 0:
                return []
        alphas = fusion_weights(scores, cfg.temperature)
        starts = index.task_starts
        return [
            RetrievedMemory(self._tasks[t], float(s), float(a), self._states[t][r - starts[t]], rank)
            for rank, (t, s, a, r) in enumerate(zip(tasks, scores, alphas, rows))
        ]

    # ----------------------------------------------------------------- storage
    def save(self, path: str | Path) -> Path:
        """Write the bank to directory ``path`` atomically (old content kept if this fails or is killed).

        Refuses (:class:`~vlapro_envs.storage.SaveTargetError`) a regular file, a symlink
        or a non-empty folder that holds no bank; a second process saving to the same path gets
        :class:`~vlapro_envs.storage.SaveLockedError`. Leftovers of killed saves are
        cleaned first (see :mod:`vlapro_envs.storage`).
        """
        from safetensors.numpy import save as st_save

        path = as_path(path, "save(path)", error=BankFormatError)
        self._cache.ensure(schema_texts())
        with path_lock(path, "a memory bank"):
            prepare_save(path, bank_is_complete, marker="bank.json", what="memory bank")
            self._write(path, st_save)
        return path

    def _write(self, path: Path, st_save: Any) -> None:
        with atomic_directory(path) as tmp:
            entries = []
            for i, (task, states, ad) in enumerate(zip(self._tasks, self._states, self._adapters)):
                rel = f"adapters/{i:03d}"
                shas = ad.write(tmp / rel)
                entries.append(
                    {"task": task, "states": [z.to_dict() for z in states], "adapter": rel,
                     "sha256": shas, "shapes": ad.shapes()}
                )
            emb = st_save({"embeddings": self._cache.matrix}, metadata={"embedder_id": self.embedder_id})
            texts = dumps_json(self._cache.texts).encode()
            (tmp / _EMB_FILE).write_bytes(emb)
            (tmp / _TEXTS_FILE).write_bytes(texts)
            meta = {
                "format": BANK_FORMAT,
                "schema_version": SCHEMA_VERSION,
                "embedder_id": self.embedder_id,
                "embedding_dim": self._cache.dim,
                "embeddings": {"file": _EMB_FILE, "sha256": sha256_bytes(emb),
                               "texts_file": _TEXTS_FILE, "texts_sha256": sha256_bytes(texts)},
                "retrieval_config": self.config.to_dict(),
                "entries": entries,
            }
            (tmp / "bank.json").write_text(dumps_json(meta))

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        embedder: Embedder | None = None,
        module: Any = None,
        config: RetrievalConfig | None = None,
    ) -> "ProceduralMemoryBank":
        """Load a bank saved by :meth:`save`, checking versions, checksums and (with ``module``) shapes.

        ``embedder`` is optional (the cache holds every field text); if given, its ``id`` must
        match the recorded one. ``config`` overrides the saved retrieval config. Raises
        :class:`BankFormatError`, :class:`ChecksumError`, :class:`SchemaVersionError`,
        :class:`AdapterShapeError` or :class:`EmbeddingError`, naming the file and the problem.
        Only regular files are read (a FIFO is refused, never waited on); a load during another
        process's save reads the old bank or the new one (:func:`vlapro_envs.storage.read_saved`).
        """
        return read_saved(path, bank_is_complete,  # read-only: the next save() repairs the disk
                          lambda asked, found: cls._read(found, embedder, module, config), "memory bank",
                          error=BankFormatError)

    @classmethod
    def _read(cls, path: Path, embedder: Embedder | None, module: Any, config: RetrievalConfig | None) -> "ProceduralMemoryBank":
        from safetensors import SafetensorError
        from safetensors.numpy import load as st_load

        meta_path = inside(path, "bank.json", path, error=BankFormatError)
        meta = read_json(meta_path, "bank.json", error=BankFormatError)
        if not isinstance(meta, dict):
            raise BankFormatError(f"{meta_path}: must be a JSON object, got {type(meta).__name__}")
        need = ("format", "schema_version", "embedder_id", "embedding_dim", "embeddings", "retrieval_config", "entries")
        missing = [k for k in need if k not in meta]
        if missing:
            raise BankFormatError(f"{meta_path}: missing keys {missing}")
        if meta["format"] != BANK_FORMAT:
            raise SchemaVersionError(f"{meta_path}: format {short_repr(meta['format'])} is not supported; this code reads {BANK_FORMAT!r}")
        if meta["schema_version"] != SCHEMA_VERSION:
            raise SchemaVersionError(
                f"{meta_path}: written under procedural-state schema {short_repr(meta['schema_version'])}; "
                f"this code uses {SCHEMA_VERSION!r}"
            )
        if not isinstance(meta["embedder_id"], str) or not meta["embedder_id"]:
            raise BankFormatError(f"{meta_path}: 'embedder_id' must be a non-empty string, got {short_repr(meta['embedder_id'])}")
        if isinstance(meta["embedding_dim"], bool) or not isinstance(meta["embedding_dim"], int) or meta["embedding_dim"] < 1:
            raise BankFormatError(f"{meta_path}: 'embedding_dim' must be an int >= 1, got {short_repr(meta['embedding_dim'])}")
        if embedder is not None and getattr(embedder, "id", None) != meta["embedder_id"]:
            raise EmbeddingError(
                f"{meta_path}: the bank was embedded with {short_repr(meta['embedder_id'])}, "
                f"the embedder given is {short_repr(getattr(embedder, 'id', None))}"
            )
        try:
            cfg = config if config is not None else RetrievalConfig.from_dict(meta["retrieval_config"])
        except MemoryBankError as exc:
            raise BankFormatError(f"{meta_path}: retrieval_config: {exc}") from None
        bank = cls.__new__(cls)
        bank._init(EmbeddingCache(embedder, embedder_id=str(meta["embedder_id"])), cfg)

        emb_meta = meta["embeddings"]
        if not isinstance(emb_meta, dict) or not {"file", "sha256", "texts_file", "texts_sha256"} <= set(emb_meta):
            raise BankFormatError(f"{meta_path}: 'embeddings' must give file, sha256, texts_file, texts_sha256")
        blobs = {}
        for fkey, skey in (("file", "sha256"), ("texts_file", "texts_sha256")):
            fpath = inside(path, emb_meta[fkey], meta_path, error=BankFormatError)
            data = read_bytes(fpath, "embedding cache file", error=BankFormatError)
            if sha256_bytes(data) != emb_meta[skey]:
                raise ChecksumError(
                    f"{fpath}: sha256 is {sha256_bytes(data)}, bank.json records {emb_meta[skey]}; "
                    "the file is corrupt or was changed"
                )
            blobs[fkey] = (fpath, data)
        fpath, data = blobs["file"]
        try:
            matrix = st_load(data)["embeddings"]
        except (SafetensorError, KeyError, ValueError, OSError) as exc:
            raise BankFormatError(f"{fpath}: not a safetensors file with an 'embeddings' tensor: {exc!r}") from None
        tpath, tdata = blobs["texts_file"]
        texts = read_json(tpath, "embedding texts", tdata, error=BankFormatError)
        if not isinstance(texts, list) or not all(isinstance(t, str) for t in texts):
            raise BankFormatError(f"{tpath}: must be a JSON list of strings")
        if matrix.dtype.kind != "f":
            raise BankFormatError(f"{fpath}: tensor 'embeddings' has dtype {matrix.dtype}; embeddings are unit "
                                  "vectors of floating-point numbers (float16, float32 or float64)")
        if matrix.ndim != 2 or matrix.shape != (len(texts), meta["embedding_dim"]):
            raise BankFormatError(
                f"{fpath}: embeddings have shape {matrix.shape}, expected ({len(texts)}, {meta['embedding_dim']})"
            )
        if not np.isfinite(matrix).all():
            raise BankFormatError(f"{fpath}: embeddings hold NaN or inf")
        absent = [t for t in schema_texts() if t not in set(texts)]
        if absent:
            raise BankFormatError(f"{tpath}: the cache lacks field texts {absent[:5]} of schema {SCHEMA_VERSION!r}")
        bank._cache.set(texts, matrix)

        entries = meta["entries"]
        if not isinstance(entries, list):
            raise BankFormatError(f"{meta_path}: 'entries' must be a list")
        for i, entry in enumerate(entries):
            where = f"{meta_path}: entries[{i}]"
            if not isinstance(entry, dict) or not {"task", "states", "adapter", "sha256", "shapes"} <= set(entry):
                raise BankFormatError(f"{where} must be an object with task, states, adapter, sha256, shapes")
            if not isinstance(entry["states"], list):
                raise BankFormatError(f"{where}: 'states' must be a list")
            try:
                states = [ProceduralState.from_dict(s) for s in entry["states"]]
            except ProceduralStateError as exc:
                raise BankFormatError(f"{where} (task {short_repr(entry['task'])}): {exc}") from None
            if not isinstance(entry["sha256"], dict):
                raise BankFormatError(f"{where}: 'sha256' must map file names to digests")
            ad = LoRAAdapter.from_dir(inside(path, entry["adapter"], meta_path, error=BankFormatError), expected_sha256=entry["sha256"], within=path)
            if ad.shapes() != entry["shapes"]:
                raise BankFormatError(
                    f"{where}: 'shapes' records {short_repr(entry['shapes'])}, the adapter files hold "
                    f"{short_repr(ad.shapes())}; bank.json or the adapter was edited"
                )
            if module is not None:
                ad.check_module(module, where=f"{path / str(entry['adapter'])} (task {short_repr(entry['task'])})")
            bank.add(entry["task"], states, ad)
        return bank

    def __repr__(self) -> str:
        return f"ProceduralMemoryBank(tasks={len(self)}, states={self.n_states}, embedder={self.embedder_id!r})"


def bank_is_complete(path: Path) -> bool:
    """Whether the folder holds a whole saved bank: ``bank.json`` parses and every file it names is
    present, inside the folder, with its recorded sha256 (what recovery checks before picking a copy)."""
    try:
        meta = read_json(inside(path, "bank.json", path, error=BankFormatError), "bank.json", error=BankFormatError)
        emb = meta["embeddings"]
        files = [(emb["file"], emb["sha256"]), (emb["texts_file"], emb["texts_sha256"])]
        for entry in meta["entries"]:
            digests = entry["sha256"]
            if set(digests) != {"adapter_config.json", "adapter_model.safetensors"}:
                return False
            files += [(f"{entry['adapter']}/{name}", sha) for name, sha in digests.items()]
        return all(sha256_file(inside(path, rel, path, error=BankFormatError)) == sha for rel, sha in files)
    except (OSError, MemoryBankError, KeyError, TypeError, ValueError, AttributeError):
        return False

