"""A learned procedural state extractor: a small torch classifier of the four scored fields (VLA-Pro eq. 3, ours).

:class:`LearnedExtractor` is trained on seen-task demonstrations (state, instruction embedding,
history features ``H_<t``) with one network per field on its own input view (``"factored"``, the
default: it composes field values never seen together) or one shared trunk (``"shared"``); it is
stored in the project's one checkpoint format (:mod:`vlapro_envs.checkpoint`: ``extractor.json`` +
``model.safetensors``). Only this extractor needs torch, and imports it on first use.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import short_repr
from vlapro_envs.schema import SCHEMA, SCHEMA_VERSION, SCORED_FIELDS, ProceduralState

from .extractors import (ExtractorArgumentError, ExtractorFormatError, ExtractorStateError, append_dedup, as_state,
                         FieldAccuracy, episode_parts)

__all__ = [
    "LearnedExtractor",
    "state_codes",
    "history_features",
    "HISTORY_DIM",
    "ARCHITECTURES",
    "DEFAULT_VIEWS",
    "INPUT_SEGMENTS",
]

logger = logging.getLogger(__name__)

_FORMAT = "vlapro-learned-extractor/1"
_CONFIG_FILE = "extractor.json"
_WEIGHTS_FILE = "model.safetensors"
_SIZES = tuple(len(SCHEMA[f]) for f in SCORED_FIELDS)
_OFFSETS = tuple(int(x) for x in np.cumsum((0,) + _SIZES[:-1]))
HISTORY_DIM = 2 * sum(_SIZES) + 1
"""Length of the history feature (:func:`history_features`)."""


def state_codes(state: ProceduralState) -> tuple[int, int, int, int]:
    """Index of each scored field's value in :data:`~vlapro_envs.schema.SCHEMA`."""
    return tuple(SCHEMA[f].index(getattr(state, f)) for f in SCORED_FIELDS)  # type: ignore[return-value]


def history_features(history: Sequence[ProceduralState]) -> np.ndarray:
    """The learned extractor's view of ``H_<t``: a bag and the last state, per field, one-hot.

    ``[multi-hot of every value in the history | one-hot of the last state | history empty]``,
    each field's block in :data:`~vlapro_envs.schema.SCHEMA` order; :data:`HISTORY_DIM` floats.
    """
    out = np.zeros(HISTORY_DIM, dtype=np.float32)
    if not history:
        out[-1] = 1.0
        return out
    n = sum(_SIZES)
    for i, s in enumerate(history):
        for off, c in zip(_OFFSETS, state_codes(s)):
            out[off + c] = 1.0
            if i == len(history) - 1:
                out[n + off + c] = 1.0
    return out


def _state_vector(obs: Any) -> np.ndarray:
    x = obs["state"] if isinstance(obs, Mapping) else obs
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ExtractorArgumentError(f"LearnedExtractor reads a 1-D state observation (or a Dict with 'state'), got shape {x.shape}")
    return x


def _cosine_warmup(step: int, total: int, warmup: int) -> float:
    """Learning-rate factor: linear warm-up over ``warmup`` steps, then cosine decay to 0."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


ARCHITECTURES = ("factored", "shared")
"""``"factored"``: one network per field, each on its own input view (composes); ``"shared"``: one trunk, four heads."""

INPUT_SEGMENTS = ("obs", "instruction", "history")
"""The parts of the learned extractor's input a field's view may read."""

DEFAULT_VIEWS: Mapping[str, tuple[str, ...]] = {
    "action": ("obs", "instruction", "history"),
    "entity_shape": ("instruction",),
    "ee_orientation": ("instruction", "history"),
    "target_point": ("instruction", "history"),
}
"""Default input view per field of the factored extractor. The state observation identifies
a seen task, and with it every field's value, so only the action (whose stage the state shows:
grasped, lifted, near) reads it; the entity is named by the instruction; orientation and
target point read the instruction and the history (the last state gives the stage). On the
paper track's unseen tasks this view beat giving those two fields the state as well: retrieval
agreement 0.54 vs 0.46, all four 0.38 vs 0.36 (2 seeds; ``benchmarks/studies/extractor_compose.py``)."""


def _segment_index(views: Mapping[str, Sequence[str]], obs_dim: int, emb_dim: int) -> dict[str, list[int]]:
    """Input columns each field reads, from its view (segments in :data:`INPUT_SEGMENTS` order)."""
    spans = {"obs": (0, obs_dim), "instruction": (obs_dim, obs_dim + emb_dim),
             "history": (obs_dim + emb_dim, obs_dim + emb_dim + HISTORY_DIM)}
    return {f: [i for seg in INPUT_SEGMENTS if seg in views[f] for i in range(*spans[seg])] for f in SCORED_FIELDS}


def _check_views(views: Any) -> dict[str, tuple[str, ...]]:
    if views is None:
        return {f: tuple(v) for f, v in DEFAULT_VIEWS.items()}
    if not isinstance(views, Mapping) or set(views) != set(SCORED_FIELDS):
        raise ExtractorArgumentError(f"views must map each of {list(SCORED_FIELDS)} to input segments, got {short_repr(views)}")
    out = {}
    for f in SCORED_FIELDS:
        v = views[f]
        if isinstance(v, str) or not v or not set(v) <= set(INPUT_SEGMENTS):
            raise ExtractorArgumentError(f"views[{f!r}] must be a non-empty list of {list(INPUT_SEGMENTS)}, got {short_repr(v)}")
        out[f] = tuple(seg for seg in INPUT_SEGMENTS if seg in v)
    return out


def _build_net(in_dim: int, hidden: int, architecture: str = "shared", columns: Mapping[str, Sequence[int]] | None = None):
    import torch
    from torch import nn

    if architecture == "factored":

        class _FactoredNet(nn.Module):
            """One small network per field on its own input columns: no hidden unit is shared, so a
            field's prediction cannot carry another field's evidence (and an unseen combination of
            seen values can come out)."""

            def __init__(self) -> None:
                super().__init__()
                for f in SCORED_FIELDS:
                    self.register_buffer(f"cols_{f}", torch.tensor(list(columns[f]), dtype=torch.long), persistent=False)
                self.nets = nn.ModuleDict({
                    f: nn.Sequential(nn.Linear(len(columns[f]), hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                     nn.Linear(hidden, n))
                    for f, n in zip(SCORED_FIELDS, _SIZES)
                })

            def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
                return {f: net(x.index_select(1, getattr(self, f"cols_{f}"))) for f, net in self.nets.items()}

        return _FactoredNet()

    class _Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.trunk = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU())
            self.heads = nn.ModuleDict({f: nn.Linear(hidden, n) for f, n in zip(SCORED_FIELDS, _SIZES)})

        def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
            h = self.trunk(x)
            return {f: head(h) for f, head in self.heads.items()}

    return _Net()


class LearnedExtractor(FieldAccuracy):
    """A learned ``E(O_t, l, H_<t)`` (VLA-Pro eq. 3): a small classifier over the schema's values.

    Input: the state observation normalised by the training mean and std (the std floored at
    ``std_floor``, as constant slots need), the instruction's embedding (any
    :class:`vlapro_envs.memory.Embedder`; :class:`vlapro_envs.memory.MiniLMEmbedder` in real use) and
    :func:`history_features` of ``H_<t``. One softmax output per scored field, over that field's
    values in :data:`~vlapro_envs.schema.SCHEMA`; the prediction is each output's argmax.

    ``architecture="factored"`` (default): one two-layer GELU network per field, each reading
    only its view of the input (:data:`DEFAULT_VIEWS`: the entity from the instruction alone,
    orientation and target point from instruction and history, the action from all three). Nothing is
    shared between fields, so the four predictions can form a combination no seen task has (an
    unseen task's block from "block", its "behind" from "behind"), which one shared trunk,
    learning task identity, does not produce. ``"shared"``: one trunk feeding four heads. ``subtask`` is the most frequent training subtask of the predicted four
    fields, or ``""`` for a combination never seen in training (it is for reading only).

    Build one with :meth:`fit` or :meth:`load`. Training samples every step of every
    demonstration; each sample's history is the deduplicated ground-truth states up to a random
    lag of 1..``history_lag`` steps earlier (redrawn every epoch), because at run time ``H_<t``
    was extracted at earlier chunk boundaries, so its last entry is sometimes the current state
    and sometimes the one before: the model must read the observation to tell.
    """

    def __init__(self, net: Any, embedder: Any, *, obs_mean: np.ndarray, obs_std: np.ndarray,
                 subtasks: Mapping[tuple[str, ...], str], config: Mapping[str, Any],
                 losses: Sequence[float] = ()) -> None:
        self.net = net.eval()
        self.embedder = embedder
        self.obs_mean = np.asarray(obs_mean, dtype=np.float64)
        self.obs_std = np.asarray(obs_std, dtype=np.float64)
        self.subtasks = dict(subtasks)
        self.config = dict(config)
        self.losses = list(losses)
        self.instruction: str | None = None
        self._emb_cache: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------- features
    def _embed(self, texts: Sequence[str]) -> np.ndarray:
        from vlapro_envs.memory.embedders import embed_texts

        new = [t for t in dict.fromkeys(texts) if t not in self._emb_cache]
        if new:
            vecs = embed_texts(self.embedder, new)
            dim = self.config.get("embedding_dim")
            if dim is not None and vecs.shape[1] != dim:
                raise ExtractorArgumentError(f"embedder {short_repr(self.embedder.id)} gives dimension {vecs.shape[1]}, the extractor was trained with {dim}")
            self._emb_cache.update(zip(new, vecs))
        return np.stack([self._emb_cache[t] for t in texts])

    def _inputs(self, obs: np.ndarray, emb: np.ndarray, hist: np.ndarray) -> np.ndarray:
        x = ((obs - self.obs_mean) / self.obs_std).astype(np.float32)
        return np.concatenate([x, emb.astype(np.float32), hist.astype(np.float32)], axis=1)

    def _predict(self, x: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = self.net(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)))
        return np.stack([out[f].argmax(-1).numpy() for f in SCORED_FIELDS], axis=1)

    def _decode(self, codes: Sequence[int]) -> ProceduralState:
        key = tuple(SCHEMA[f][int(c)] for f, c in zip(SCORED_FIELDS, codes))
        return ProceduralState(self.subtasks.get(key, ""), *key)

    # ------------------------------------------------------------------- extractor API
    def reset(self, instruction: str) -> None:
        if not isinstance(instruction, str):
            raise ExtractorArgumentError(f"instruction must be a string, got {type(instruction).__name__}: {short_repr(instruction)}")
        self.instruction = instruction
        self._embed([instruction])

    def __call__(self, obs: Any, info: Mapping[str, Any], history: Sequence[ProceduralState]) -> ProceduralState:
        if self.instruction is None:
            raise ExtractorStateError("LearnedExtractor: call reset(instruction) at the start of the episode first")
        x = _state_vector(obs)
        if x.shape != self.obs_mean.shape:
            raise ExtractorArgumentError(f"state observation has shape {x.shape}, the extractor was trained on {self.obs_mean.shape}")
        hist = history_features([as_state(s, "history entry") for s in history])
        inp = self._inputs(x[None], self._embed([self.instruction]), hist[None])
        return self._decode(self._predict(inp)[0])

    # ------------------------------------------------------------------- training
    @classmethod
    def fit(
        cls,
        episodes: Iterable[Any],
        embedder: Any,
        *,
        epochs: int,
        seed: int,
        lr: float = 3e-3,
        weight_decay: float = 1e-4,
        batch_size: int = 256,
        hidden: int = 128,
        warmup_frac: float = 0.05,
        std_floor: float = 1e-2,
        history_lag: int = 16,
        task_states: Mapping[str, Sequence[Any]] | None = None,
        progress: bool = True,
        architecture: str = "factored",
        views: Mapping[str, Sequence[str]] | None = None,
    ) -> "LearnedExtractor":
        """Train on demonstrations; returns the extractor, its per-epoch mean losses in ``.losses``.

        ``episodes``: :class:`vlapro_envs.experiments.demos.DemoEpisode` s (their ``procedural_states``), or
        :func:`vlapro_envs.policies.data.load_minari_episodes` dicts with ``task_states={task: D_i}`` to
        decode their ``stages``. AdamW (``lr``, ``weight_decay``), linear warm-up over
        ``warmup_frac`` of the steps then cosine decay, summed cross-entropy of the four heads.
        Seeded: the same arguments give the same weights (on one machine and thread count).
        ``architecture`` and ``views``: see the class docstring (``views`` only for ``"factored"``).
        """
        import torch
        from tqdm.auto import tqdm

        for name, value, low in (("epochs", epochs, 1), ("batch_size", batch_size, 1), ("hidden", hidden, 1),
                                 ("history_lag", history_lag, 1), ("seed", seed, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ExtractorArgumentError(f"{name} must be an int >= {low}, got {short_repr(value)}")
        for name, value in (("lr", lr), ("std_floor", std_floor)):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ExtractorArgumentError(f"{name} must be a finite number > 0, got {short_repr(value)}")
        if not isinstance(weight_decay, (int, float)) or not math.isfinite(weight_decay) or weight_decay < 0:
            raise ExtractorArgumentError(f"weight_decay must be a finite number >= 0, got {short_repr(weight_decay)}")
        if not isinstance(warmup_frac, (int, float)) or not 0 <= warmup_frac < 1:
            raise ExtractorArgumentError(f"warmup_frac must be in [0, 1), got {short_repr(warmup_frac)}")
        if architecture not in ARCHITECTURES:
            raise ExtractorArgumentError(f"architecture must be one of {list(ARCHITECTURES)}, got {short_repr(architecture)}")
        views = _check_views(views)
        if not (callable(embedder) and isinstance(getattr(embedder, "id", None), str)):
            raise ExtractorArgumentError(f"embedder must be callable as embedder(list[str]) -> array with a string `id`, got {short_repr(embedder)}")

        parts = [episode_parts(ep, i, task_states) for i, ep in enumerate(episodes)]
        if not parts:
            raise ExtractorArgumentError("no episodes given; the learned extractor needs at least one demonstration")
        dims = {p[0].shape[1] for p in parts}
        if len(dims) != 1:
            raise ExtractorArgumentError(f"episodes have state observations of different sizes {sorted(dims)}")

        obs = np.concatenate([p[0] for p in parts])
        targets = np.asarray([state_codes(s) for p in parts for s in p[1]], dtype=np.int64)
        subtask_counts: dict[tuple[str, ...], Counter] = {}
        for p in parts:
            for s in p[1]:
                subtask_counts.setdefault(s.key(), Counter())[s.subtask] += 1
        subtasks = {k: min(c, key=lambda t: (-c[t], t)) for k, c in subtask_counts.items()}

        # History tables: prefix n of an episode's deduplicated states -> its features, so a
        # sample's history at lag d is one gather (run_idx[t - d] + 1 states of its episode).
        prefix_rows: list[np.ndarray] = []
        run_idx, prefix_base, ep_start, steps = [], [], [], []
        base = offset = 0
        for _, states, _ in parts:
            runs: list[ProceduralState] = []
            for s in states:
                append_dedup(runs, s)
                run_idx.append(len(runs) - 1)
            prefix_rows += [history_features(runs[:m]) for m in range(len(runs) + 1)]
            prefix_base += [base] * len(states)
            ep_start += [offset] * len(states)
            steps += range(len(states))
            base += len(runs) + 1
            offset += len(states)
        prefix_table = np.stack(prefix_rows)
        run_idx, prefix_base, ep_start, steps = (np.asarray(a) for a in (run_idx, prefix_base, ep_start, steps))

        from vlapro_envs.memory.embedders import embed_texts

        texts = list(dict.fromkeys(p[2] for p in parts))
        vecs = embed_texts(embedder, texts)
        emb_cache = dict(zip(texts, vecs))
        emb_rows = np.concatenate([np.repeat(emb_cache[p[2]][None], len(p[1]), axis=0) for p in parts])
        mean = obs.mean(0)
        std = np.maximum(obs.std(0), std_floor)
        static = np.concatenate([((obs - mean) / std).astype(np.float32), emb_rows], axis=1)
        config = {
            "obs_dim": int(obs.shape[1]),
            "embedder_id": embedder.id,
            "embedding_dim": int(vecs.shape[1]),
            "hidden": int(hidden),
            "std_floor": float(std_floor),
            "architecture": architecture,
            "views": {f: list(v) for f, v in views.items()},
            "fit": {"epochs": int(epochs), "seed": int(seed), "lr": float(lr), "weight_decay": float(weight_decay),
                    "batch_size": int(batch_size), "warmup_frac": float(warmup_frac), "history_lag": int(history_lag),
                    "episodes": len(parts), "samples": int(len(obs))},
        }

        rng = np.random.default_rng(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = _build_net(static.shape[1] + HISTORY_DIM, hidden, architecture,
                             _segment_index(views, int(obs.shape[1]), int(vecs.shape[1])))
        opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
        n = len(static)
        per_epoch = math.ceil(n / batch_size)
        total = per_epoch * epochs
        warmup = max(1, int(round(warmup_frac * total))) if warmup_frac > 0 else 0
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: _cosine_warmup(step, total, warmup))
        y = torch.from_numpy(targets)
        static_t = torch.from_numpy(static)
        losses: list[float] = []
        net.train()
        bar = tqdm(range(epochs), desc="learned extractor", unit="epoch", disable=not progress, leave=False)
        for epoch in bar:
            lag = rng.integers(1, history_lag + 1, size=n)
            src = steps - lag
            n_prefix = np.where(src >= 0, run_idx[np.maximum(src, 0) + ep_start] + 1, 0)
            hist_t = torch.from_numpy(prefix_table[prefix_base + n_prefix])
            x_all = torch.cat([static_t, hist_t], dim=1)
            order = torch.from_numpy(rng.permutation(n))
            total_loss = 0.0
            for b in range(per_epoch):
                idx = order[b * batch_size:(b + 1) * batch_size]
                out = net(x_all[idx])
                loss = sum(torch.nn.functional.cross_entropy(out[f], y[idx, j]) for j, f in enumerate(SCORED_FIELDS))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total_loss += float(loss.detach()) * len(idx)
            losses.append(total_loss / n)
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
            logger.info("learned extractor epoch %d/%d: loss %.5f", epoch + 1, epochs, losses[-1])
        ext = cls(net, embedder, obs_mean=mean, obs_std=std, subtasks=subtasks, config=config, losses=losses)
        ext._emb_cache = emb_cache
        return ext

    # ------------------------------------------------------------------- evaluation
    # ------------------------------------------------------------------- storage
    def save(self, path: str | Path) -> Path:
        """Write ``extractor.json`` and ``model.safetensors`` into directory ``path`` atomically.

        The project's one checkpoint format (:func:`vlapro_envs.checkpoint.save_checkpoint`).
        """
        import torch

        from vlapro_envs.checkpoint import save_checkpoint

        tensors = {f"net.{k}": v for k, v in self.net.state_dict().items()}
        tensors["obs_mean"] = torch.from_numpy(self.obs_mean.copy())
        tensors["obs_std"] = torch.from_numpy(self.obs_std.copy())
        meta = {
            "schema_version": SCHEMA_VERSION,
            "fields": list(SCORED_FIELDS),
            "values": {f: list(SCHEMA[f]) for f in SCORED_FIELDS},
            **self.config,
            "subtasks": [[*k, v] for k, v in sorted(self.subtasks.items())],
            "losses": self.losses,
        }
        return save_checkpoint(path, format=_FORMAT, meta=meta, tensors=tensors, meta_file=_CONFIG_FILE,
                               weights_file=_WEIGHTS_FILE)

    @classmethod
    def load(cls, path: str | Path, embedder: Any) -> "LearnedExtractor":
        """Load a directory written by :meth:`save`; ``embedder`` must have the recorded ``id``.

        Raises :class:`ExtractorFormatError` naming the file and the problem (missing, not JSON,
        other format or schema version, wrong tensors, another embedder).
        """
        from vlapro_envs.checkpoint import CheckpointNotFoundError, check_tensors, load_checkpoint

        path = Path(path)
        cfg_path, w_path = path / _CONFIG_FILE, path / _WEIGHTS_FILE
        try:
            meta, tensors = load_checkpoint(path, format=_FORMAT, meta_file=_CONFIG_FILE, weights_file=_WEIGHTS_FILE,
                                            error=ExtractorFormatError)
        except CheckpointNotFoundError as exc:
            raise ExtractorFormatError(f"{exc}: missing; {path} is not a saved LearnedExtractor") from None
        if meta.get("schema_version") != SCHEMA_VERSION or meta.get("values") != {f: list(SCHEMA[f]) for f in SCORED_FIELDS}:
            raise ExtractorFormatError(
                f"{cfg_path}: trained under procedural-state schema {short_repr(meta.get('schema_version'))}; this code uses "
                f"{short_repr(SCHEMA_VERSION)} (retrain the extractor)"
            )
        need = ("obs_dim", "embedder_id", "embedding_dim", "hidden", "subtasks", "losses")
        missing = [k for k in need if k not in meta]
        if missing:
            raise ExtractorFormatError(f"{cfg_path}: missing keys {missing}")
        if getattr(embedder, "id", None) != meta["embedder_id"]:
            raise ExtractorFormatError(
                f"{cfg_path}: trained with embedder {short_repr(meta['embedder_id'])}, the embedder given is "
                f"{short_repr(getattr(embedder, 'id', None))}"
            )
        try:
            mean, std = tensors.pop("obs_mean").numpy(), tensors.pop("obs_std").numpy()
            arch = meta.get("architecture", "shared")  # files written before the factored design
            if arch not in ARCHITECTURES:
                raise ExtractorFormatError(f"architecture {arch!r} is not one of {list(ARCHITECTURES)}")
            views = _check_views(meta.get("views")) if arch == "factored" else _check_views(None)
            net = _build_net(int(meta["obs_dim"]) + int(meta["embedding_dim"]) + HISTORY_DIM, int(meta["hidden"]), arch,
                             _segment_index(views, int(meta["obs_dim"]), int(meta["embedding_dim"])))
            own = {k[len("net."):]: v for k, v in tensors.items() if k.startswith("net.")}
            check_tensors(own, net.state_dict(), file=w_path, error=ExtractorFormatError)
            net.load_state_dict(own, strict=True)
            subtasks = {tuple(row[:4]): str(row[4]) for row in meta["subtasks"]}
        except (KeyError, RuntimeError, TypeError, ValueError, IndexError, ExtractorArgumentError) as exc:
            raise ExtractorFormatError(f"{w_path}: tensors do not fit the recorded config: {exc}") from None
        if mean.shape != (meta["obs_dim"],) or std.shape != mean.shape or not (std > 0).all():
            raise ExtractorFormatError(f"{w_path}: obs_mean/obs_std must be ({meta['obs_dim']},) with std > 0")
        config = {k: meta[k] for k in ("obs_dim", "embedder_id", "embedding_dim", "hidden", "std_floor", "fit",
                                       "architecture", "views") if k in meta}
        config.setdefault("architecture", "shared")
        return cls(net, embedder, obs_mean=mean, obs_std=std, subtasks=subtasks, config=config, losses=meta["losses"])

    def __repr__(self) -> str:
        return (f"LearnedExtractor(obs_dim={self.config.get('obs_dim')}, embedder={self.config.get('embedder_id')!r}, "
                f"hidden={self.config.get('hidden')}, architecture={self.config.get('architecture', 'shared')!r})")
