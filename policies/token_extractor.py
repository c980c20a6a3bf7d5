"""The learned extractor, mended (issue 38, item 2): token attention, recombined instructions, a stage from the scene, soft queries.

:class:`TokenExtractor` (the ``learned_tokens`` row) is trained on the seen tasks' demonstrations
like :class:`~vlapro_envs.policies.learned_extractor.LearnedExtractor` (kept unchanged as the
``learned`` row), with four changes:

1. **Token-level features.** The instruction is read as its text embedder's token vectors
   (MiniLM's contextual token embeddings, :meth:`vlapro_envs.memory.MiniLMEmbedder.token_embeddings`;
   any other embedder: one vector per word). Each field pools the tokens with its own attention
   (a learned query; the action's and target point's queries also depend on the observation, so a
   place stage can look at the relation words and a pick stage at the verb), and scores the pooled
   vector against the embedded descriptions of every schema value (the zero-shot extractor's
   :data:`~vlapro_envs.policies.zero_shot_extractor.VALUE_TEXTS`): ``logit_f(v) = s_f max_d
   cos(P_f h_f, E(d))`` over the descriptions ``d`` of ``v``, with ``P_f`` a low-rank residual map
   (identity at the start). A value that no seen task holds (``spherical``, ``plate``, ``end``)
   keeps its descriptions, so it can still be predicted.
2. **Recombined instructions.** Every epoch, each training sample's instruction is replaced, with
   probability :attr:`TokenExtractorConfig.augment_prob`, by a recombination of its task's
   instruction (:func:`recombinations`): its object phrase swapped for another seen instruction's
   or a schema description's ("the ball"), its relation phrase for another's ("behind the blue
   marker", "off the edge"), a push's verb for another push verb; the labels follow the swapped
   phrases (entity from the object, target point of the non-pick stages from the relation, the
   orientation of a push from its verb and object as the zero-shot's descriptions and keywords give
   it). The observation stays the template task's, whose stages the action labels follow.
3. **An observation signal for the stage.** :func:`stage_features` reads the hand, gripper,
   object and goal slots of the state vector (0-6 and 36-38, what the perception backbone fills;
   never the hidden slots 7-17 or 25-35) and the episode's first observation: grasp distance,
   lift, displacement, the object-to-goal direction. The action and the target point add a small
   network over these, the action history and the text scores to their text logits. Goal-direction
   instructions ("slide the window open") are mirrored in training (x and y flipped with left/right
   and back/front) so the target point learns the direction from the scene.
4. **Soft queries.** :meth:`TokenExtractor.__call__` returns a
   :class:`~vlapro_envs.memory.retrieval.SoftProceduralState`: the argmax state carrying every
   field's softmax probabilities, which the bank scores by the expected eq. 5 similarity
   (:func:`vlapro_envs.memory.retrieval.expected_value_cosines`; ``soft=False``: a plain state).

Stored in the project's one checkpoint format (``extractor.json`` + ``model.safetensors``). torch
is imported on first use.
"""

from __future__ import annotations

import logging
import math
import re
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from vlapro_envs.config import from_dict
from vlapro_envs.errors import check_bool, check_int, check_number, short_repr
from vlapro_envs.schema import SCHEMA, SCHEMA_VERSION, SCORED_FIELDS, ProceduralState

from .extractors import (ExtractorArgumentError, ExtractorFormatError, ExtractorStateError, append_dedup, as_state,
                         FieldAccuracy, episode_parts, image_of)
from .learned_extractor import _cosine_warmup, state_codes
from .token_augment import DIRECTIONS, Recombination, direction_codes, plane_symmetries, recombinations, templates
from .zero_shot_extractor import GOAL_DIRECTION, VALUE_TEXTS

__all__ = [
    "TokenExtractor",
    "TokenExtractorConfig",
    "Recombination",
    "recombinations",
    "stage_features",
    "instruction_tokens",
    "STAGE_FEATURES",
    "READ_SLOTS",
]

logger = logging.getLogger(__name__)

_FORMAT = "vlapro-token-extractor/1"
_CONFIG_FILE = "extractor.json"
_WEIGHTS_FILE = "model.safetensors"
_SIZES = tuple(len(SCHEMA[f]) for f in SCORED_FIELDS)
_N_ACTIONS = len(SCHEMA["action"])
ACTION_HISTORY_DIM = 2 * _N_ACTIONS + 1
"""``[multi-hot of the history's actions | one-hot of the last one | history empty]``."""

READ_SLOTS = (0, 1, 2, 3, 4, 5, 6, 36, 37, 38)
"""The only state slots read: hand xyz, gripper, object xyz, goal xyz (what the perception backbone
fills and proprioception holds); the hidden slots 7-17 and 25-35 are never read."""

STAGE_FEATURES = ("grip", "hand_obj_dist", "obj_minus_hand_x", "obj_minus_hand_y", "obj_minus_hand_z", "obj_lift",
                  "obj_moved_xy", "hand_lift", "goal_minus_obj_x", "goal_minus_obj_y", "goal_minus_obj_z",
                  "goal_obj_dist", "goal_minus_obj0_x", "goal_minus_obj0_y", "goal_minus_obj0_z")
"""Names of :func:`stage_features`' columns."""
_X_COLS = tuple(i for i, n in enumerate(STAGE_FEATURES) if n.endswith("_x"))
_Y_COLS = tuple(i for i, n in enumerate(STAGE_FEATURES) if n.endswith("_y"))
# Fields whose token attention and logits also read the observation (the others: the instruction only).
_SCENE_FIELDS = ("action", "target_point")


def stage_features(obs: np.ndarray, first: np.ndarray) -> np.ndarray:
    """The stage signal of one observation, from :data:`READ_SLOTS` of it and of the episode's first one.

    Columns :data:`STAGE_FEATURES`: the gripper opening, the hand-to-object offset and distance, the
    object's lift and horizontal displacement since the start, the hand's lift, the object-to-goal
    offset and distance now and from the object's starting place. float64, shape (15,).
    """
    hand, grip, o, goal = obs[0:3], obs[3], obs[4:7], obs[36:39]
    o0, h0 = first[4:7], first[0:3]
    rel = o - hand
    g = goal - o
    return np.array([grip, np.linalg.norm(rel), *rel, o[2] - o0[2], np.linalg.norm(o[:2] - o0[:2]), hand[2] - h0[2],
                     *g, np.linalg.norm(g), *(goal - o0)], dtype=np.float64)


def _action_history(actions: Sequence[str]) -> np.ndarray:
    out = np.zeros(ACTION_HISTORY_DIM, dtype=np.float32)
    if not actions:
        out[-1] = 1.0
        return out
    idx = SCHEMA["action"]
    for a in actions:
        out[idx.index(a)] = 1.0
    out[_N_ACTIONS + idx.index(actions[-1])] = 1.0
    return out


def instruction_tokens(embedder: Any, texts: Sequence[str]) -> tuple[list[np.ndarray], str]:
    """Token vectors of each text and the mode used: ``"tokens"`` (the embedder's ``token_embeddings``,
    MiniLM's contextual tokens) or ``"words"`` (any other embedder: each word embedded on its own)."""
    fn = getattr(embedder, "token_embeddings", None)
    if callable(fn):
        out = [np.asarray(t, dtype=np.float32) for t in fn(list(texts))]
        if len(out) != len(texts) or any(t.ndim != 2 or len(t) == 0 or not np.all(np.isfinite(t)) for t in out):
            raise ExtractorArgumentError(f"embedder {short_repr(getattr(embedder, 'id', embedder))} gave bad token embeddings")
        return out, "tokens"
    from vlapro_envs.memory.embedders import embed_texts

    words = [re.findall(r"[a-z]+", t.lower()) or [t.lower() or "."] for t in texts]
    vocab = list(dict.fromkeys(w for ws in words for w in ws))
    table = dict(zip(vocab, embed_texts(embedder, vocab)))
    return [np.stack([table[w] for w in ws]).astype(np.float32) for ws in words], "words"


# ----------------------------------------------------------------------------------------------
# The configuration
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TokenExtractorConfig:
    """Settings of :meth:`TokenExtractor.fit` (validated; a dict goes through :meth:`from_dict`).

    Args:
        epochs, seed, lr, weight_decay, batch_size, warmup_frac: AdamW with linear warm-up then cosine decay.
        hidden: width of the scene networks (action and target point).
        rank: rank of each field's residual map ``P_f`` of the pooled token vector.
        init_scale: the starting logit scale ``s_f`` of the description cosines.
        history_lag: a sample's history is the ground-truth actions up to 1..``history_lag`` steps earlier.
        augment_prob: probability that a sample's instruction is replaced by a recombination, per epoch.
        recombinations: how many recombined instructions are drawn per seen task.
        mirror_prob: probability that a goal-direction sample ("slide the window open") is mirrored.
        std_floor: floor of the stage features' training std.
        soft: return a :class:`~vlapro_envs.memory.retrieval.SoftProceduralState` (per-field probabilities
            in the query); ``False``: the argmax state only.
    """

    epochs: int = 15
    seed: int = 0
    lr: float = 3e-3
    weight_decay: float = 1e-4
    batch_size: int = 256
    warmup_frac: float = 0.05
    hidden: int = 64
    rank: int = 16
    init_scale: float = 20.0
    history_lag: int = 16
    augment_prob: float = 0.5
    recombinations: int = 40
    mirror_prob: float = 0.5
    std_floor: float = 1e-2
    soft: bool = True

    def __post_init__(self) -> None:
        for name, low, high in (("epochs", 1, 100_000), ("seed", 0, 2**32 - 1), ("batch_size", 1, 1 << 20),
                                ("hidden", 1, 4096), ("rank", 1, 1024), ("history_lag", 1, 100_000),
                                ("recombinations", 0, 100_000)):
            check_int(f"TokenExtractorConfig.{name}", getattr(self, name), low=low, high=high)
        for name in ("lr", "init_scale", "std_floor"):
            check_number(f"TokenExtractorConfig.{name}", getattr(self, name), low=0.0, low_open=True, high=1e6)
        check_number("TokenExtractorConfig.weight_decay", self.weight_decay, low=0.0, high=10.0)
        check_number("TokenExtractorConfig.warmup_frac", self.warmup_frac, low=0.0, high=0.99)
        for name in ("augment_prob", "mirror_prob"):
            check_number(f"TokenExtractorConfig.{name}", getattr(self, name), low=0.0, high=1.0)
        check_bool("TokenExtractorConfig.soft", self.soft)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "TokenExtractorConfig":
        return from_dict(cls, data)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ----------------------------------------------------------------------------------------------
# The network
# ----------------------------------------------------------------------------------------------
def _value_descriptions(field_name: str) -> list[tuple[int, str]]:
    """(value index, description) of every schema value of a field; the target point's goal-direction
    descriptions come last with index ``len(SCHEMA[f])`` (a feature of the scene network, not a value)."""
    out = [(i, d) for i, v in enumerate(SCHEMA[field_name]) for d in VALUE_TEXTS[field_name].get(v, (v.replace("_", " "),))]
    if field_name == "target_point":
        out += [(len(SCHEMA[field_name]), d) for d in VALUE_TEXTS[field_name][GOAL_DIRECTION]]
    return out


def _build_net(dim: int, g_dim: int, hidden: int, rank: int, init_scale: float, desc_counts: Mapping[str, Sequence[int]]):
    import torch
    from torch import nn

    class _TokenNet(nn.Module):
        """Per field: attention over tokens -> low-rank residual map -> max cosine with each value's descriptions."""

        def __init__(self) -> None:
            super().__init__()
            self.dim = dim
            self.n_out = {f: len(SCHEMA[f]) + (1 if f == "target_point" else 0) for f in SCORED_FIELDS}
            self.query = nn.ParameterDict({f: nn.Parameter(torch.zeros(dim)) for f in SCORED_FIELDS})
            self.cond = nn.ModuleDict({f: nn.Linear(g_dim, dim, bias=False) for f in _SCENE_FIELDS})
            self.down = nn.ModuleDict({f: nn.Linear(dim, rank, bias=False) for f in SCORED_FIELDS})
            self.up = nn.ModuleDict({f: nn.Linear(rank, dim, bias=False) for f in SCORED_FIELDS})
            self.log_scale = nn.ParameterDict({f: nn.Parameter(torch.tensor(math.log(init_scale))) for f in SCORED_FIELDS})
            for f in SCORED_FIELDS:
                nn.init.zeros_(self.up[f].weight)  # P_f starts as the identity
                n = int(sum(desc_counts[f]))
                self.register_buffer(f"desc_{f}", torch.zeros(n, dim))  # filled from the descriptions (and saved)
                seg = np.full((self.n_out[f], max(desc_counts[f])), n, dtype=np.int64)
                k = 0
                for i, c in enumerate(desc_counts[f]):
                    seg[i, :c] = np.arange(k, k + c)
                    k += c
                self.register_buffer(f"seg_{f}", torch.from_numpy(seg), persistent=False)
            for f in _SCENE_FIELDS:
                nn.init.zeros_(self.cond[f].weight)
            a_in = g_dim + self.n_out["action"]
            self.scene = nn.ModuleDict({
                "action": nn.Sequential(nn.Linear(a_in, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                        nn.Linear(hidden, len(SCHEMA["action"]))),
                "target_point": nn.Sequential(nn.Linear(a_in + self.n_out["target_point"], hidden), nn.GELU(),
                                              nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, len(SCHEMA["target_point"]))),
            })

        def text_scores(self, f: str, tokens: Any, mask: Any, g: Any) -> Any:
            q = self.query[f].expand(tokens.shape[0], -1)
            if f in self.cond:
                q = q + self.cond[f](g)
            att = torch.einsum("bld,bd->bl", tokens, q) / math.sqrt(self.dim)
            att = att.masked_fill(~mask, float("-inf")).softmax(-1)
            h = torch.einsum("bl,bld->bd", att, tokens)
            h = h + self.up[f](self.down[f](h))
            h = nn.functional.normalize(h, dim=-1)
            desc = getattr(self, f"desc_{f}")
            cos = torch.cat([h @ desc.T, torch.full((h.shape[0], 1), -2.0)], dim=1)  # column n: padding
            return self.log_scale[f].exp() * cos[:, getattr(self, f"seg_{f}")].amax(-1)

        def forward(self, tokens: Any, mask: Any, g: Any) -> dict[str, Any]:
            text = {f: self.text_scores(f, tokens, mask, g) for f in SCORED_FIELDS}
            out = {f: text[f] for f in ("entity_shape", "ee_orientation")}
            out["action"] = text["action"] + self.scene["action"](torch.cat([g, text["action"]], 1))
            n_p = len(SCHEMA["target_point"])
            out["target_point"] = text["target_point"][:, :n_p] + self.scene["target_point"](
                torch.cat([g, text["action"], text["target_point"]], 1))
            return {f: out[f] for f in SCORED_FIELDS}

    return _TokenNet()


def _pad(tokens: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    n, d = max(len(t) for t in tokens), tokens[0].shape[1]
    out = np.zeros((len(tokens), n, d), dtype=np.float32)
    mask = np.zeros((len(tokens), n), dtype=bool)
    for i, t in enumerate(tokens):
        out[i, :len(t)] = t
        mask[i, :len(t)] = True
    return out, mask


# ----------------------------------------------------------------------------------------------
# The extractor
# ----------------------------------------------------------------------------------------------
class TokenExtractor(FieldAccuracy):
    """``E(O_t, l, H_<t)`` (VLA-Pro eq. 3), learned on seen tasks with token attention, recombined
    instructions, a scene signal for the stage and soft per-field outputs (module docstring).

    Build one with :meth:`fit` or :meth:`load`. ``reset(instruction)`` embeds the instruction's
    tokens (memoised); each call reads :data:`READ_SLOTS` of the state vector (``obs`` or
    ``obs["state"]``), the episode's first observation and the actions of ``history``. ``info`` is
    never read. Returns a :class:`~vlapro_envs.memory.retrieval.SoftProceduralState` (or a plain
    state with ``config.soft=False``); :meth:`probabilities` gives the distributions alone.
    """

    def __init__(self, net: Any, embedder: Any, *, g_mean: np.ndarray, g_std: np.ndarray,
                 subtasks: Mapping[tuple[str, ...], str], config: TokenExtractorConfig, meta: Mapping[str, Any],
                 losses: Sequence[float] = ()) -> None:
        self.net = net.eval()
        self.embedder = embedder
        self.g_mean = np.asarray(g_mean, dtype=np.float64)
        self.g_std = np.asarray(g_std, dtype=np.float64)
        self.subtasks = dict(subtasks)
        self.config = config
        self.meta = dict(meta)
        self.losses = list(losses)
        self.instruction: str | None = None
        self._first: np.ndarray | None = None
        self._tok_cache: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------- features
    def _tokens(self, text: str) -> np.ndarray:
        if text not in self._tok_cache:
            (tok,), mode = instruction_tokens(self.embedder, [text])
            if mode != self.meta["token_mode"] or tok.shape[1] != self.meta["embedding_dim"]:
                raise ExtractorArgumentError(f"embedder {short_repr(getattr(self.embedder, 'id', None))} gives {mode} of "
                                             f"dimension {tok.shape[1]}; the extractor was trained on {self.meta['token_mode']} "
                                             f"of dimension {self.meta['embedding_dim']}")
            self._tok_cache[text] = tok
        return self._tok_cache[text]

    @staticmethod
    def _state_vector(obs: Any) -> np.ndarray:
        if isinstance(obs, Mapping):
            obs = obs.get("state")
        if obs is None or image_of(obs) is not None:
            raise ExtractorArgumentError("TokenExtractor reads a state vector (obs, or obs['state'] of a Dict observation); "
                                         "this observation has none")
        x = np.asarray(obs, dtype=np.float64).reshape(-1)
        if x.size < 39 or not np.all(np.isfinite(x[list(READ_SLOTS)])):
            raise ExtractorArgumentError(f"the state vector must hold 39 values (Meta-World's layout) with finite slots "
                                         f"{list(READ_SLOTS)}, got shape {np.shape(obs)}")
        return x

    def _g(self, feats: np.ndarray, hist: np.ndarray) -> np.ndarray:
        x = (feats - self.g_mean) / self.g_std
        return np.concatenate([x.astype(np.float32), hist.astype(np.float32)], axis=-1)

    def _forward(self, tokens: np.ndarray, mask: np.ndarray, g: np.ndarray) -> dict[str, np.ndarray]:
        import torch

        with torch.no_grad():
            out = self.net(torch.from_numpy(tokens), torch.from_numpy(mask), torch.from_numpy(np.ascontiguousarray(g)))
        return {f: out[f].double().softmax(-1).numpy() for f in SCORED_FIELDS}

    # ------------------------------------------------------------------- extractor API
    def reset(self, instruction: str) -> None:
        if not isinstance(instruction, str) or not instruction.strip():
            raise ExtractorArgumentError(f"instruction must be a non-empty string, got {short_repr(instruction)}")
        self._tokens(instruction)
        self.instruction = instruction
        self._first = None  # rebound, not mutated: a copy.copy of this extractor shares nothing live

    def probabilities(self, obs: Any, history: Sequence[ProceduralState]) -> dict[str, np.ndarray]:
        """Per scored field, the probability of each of its values (SCHEMA order) for this observation."""
        if self.instruction is None:
            raise ExtractorStateError("TokenExtractor: call reset(instruction) at the start of the episode first")
        x = self._state_vector(obs)
        if self._first is None:
            self._first = x.copy()
        hist = _action_history([as_state(s, "history entry").action for s in history])
        tok = self._tokens(self.instruction)
        g = self._g(stage_features(x, self._first), hist)[None]
        return {f: p[0] for f, p in self._forward(tok[None], np.ones((1, len(tok)), dtype=bool), g).items()}

    def __call__(self, obs: Any, info: Mapping[str, Any], history: Sequence[ProceduralState]) -> ProceduralState:
        from vlapro_envs.memory.retrieval import SoftProceduralState

        probs = self.probabilities(obs, history)
        key = tuple(SCHEMA[f][int(np.argmax(probs[f]))] for f in SCORED_FIELDS)
        subtask = self.subtasks.get(key, "")
        if not self.config.soft:
            return ProceduralState(subtask, *key)
        rows = tuple(tuple(float(v) for v in probs[f] / probs[f].sum()) for f in SCORED_FIELDS)
        return SoftProceduralState(subtask, *key, probabilities=rows)

    # ------------------------------------------------------------------- training
    @classmethod
    def fit(cls, episodes: Iterable[Any], embedder: Any, config: TokenExtractorConfig | Mapping[str, Any] | None = None, *,
            task_states: Mapping[str, Sequence[Any]] | None = None, progress: bool = False, **overrides: Any) -> "TokenExtractor":
        """Train on seen-task demonstrations (:class:`~vlapro_envs.experiments.demos.DemoEpisode` s with their
        ``procedural_states`` and ``task``); ``config`` (or keyword overrides of its fields) as
        :class:`TokenExtractorConfig`. Seeded: the same arguments give the same weights on one machine
        and thread count. Per-epoch mean losses in ``.losses``."""
        import torch
        from tqdm.auto import tqdm

        if config is None:
            config = TokenExtractorConfig()
        elif isinstance(config, Mapping):
            config = TokenExtractorConfig.from_dict(config)
        elif not isinstance(config, TokenExtractorConfig):
            raise ExtractorArgumentError(f"config must be a TokenExtractorConfig or a mapping, got {type(config).__name__}")
        if overrides:
            config = TokenExtractorConfig.from_dict({**config.to_dict(), **overrides})
        c = config
        if not (callable(embedder) and isinstance(getattr(embedder, "id", None), str)):
            raise ExtractorArgumentError(f"embedder must be callable as embedder(list[str]) -> array with a string `id`, got {short_repr(embedder)}")
        eps = list(episodes)
        parts = [episode_parts(ep, i, task_states) for i, ep in enumerate(eps)]
        if not parts:
            raise ExtractorArgumentError("no episodes given; the token extractor needs at least one demonstration")
        tasks = []
        for i, ep in enumerate(eps):
            t = ep.get("task") if isinstance(ep, Mapping) else getattr(ep, "task", None)
            tasks.append(t if isinstance(t, str) else parts[i][2])  # no task name: the instruction names the template
        if any(p[0].shape[1] < 39 for p in parts):
            raise ExtractorArgumentError("episodes must hold Meta-World's 39-slot state observations")

        # Every distinct (task, instruction) with its stage sequence; their recombinations.
        entries = list({(t, instr): (t, instr, _dedup_keys(states)) for t, (_, states, instr) in zip(tasks, parts)}.values())
        recs = recombinations(entries, c.recombinations, c.seed)
        texts = list(dict.fromkeys([p[2] for p in parts] + [r.text for r in recs]))
        toks, mode = instruction_tokens(embedder, texts)
        tok_arr, mask_arr = _pad(toks)
        text_id = {t: i for i, t in enumerate(texts)}
        rec_by_task: dict[str, list[int]] = {}
        for j, r in enumerate(recs):
            rec_by_task.setdefault(r.template, []).append(j)

        # Samples: every step of every demonstration.
        feats, labels, instr_id, task_of, steps, ep_start, base_text = [], [], [], [], [], [], []
        actions_hist: list[list[str]] = []
        offset = 0
        for (obs, states, instr), t in zip(parts, tasks):
            first = obs[0]
            feats += [stage_features(o, first) for o in obs]
            labels += [state_codes(s) for s in states]
            base_text += [text_id[instr]] * len(states)
            task_of += [t] * len(states)
            steps += range(len(states))
            ep_start += [offset] * len(states)
            actions_hist += [[s.action for s in states]] * len(states)
            offset += len(states)
        feats = np.asarray(feats, dtype=np.float64)
        labels = np.asarray(labels, dtype=np.int64)
        steps, ep_start, base_text = (np.asarray(a) for a in (steps, ep_start, base_text))
        n = len(feats)
        g_mean = feats.mean(0)
        g_std = np.maximum(feats.std(0), c.std_floor)

        # Goal-direction samples (no relation, or "open"/"closed") are transformed by a random symmetry of the
        # table plane (the 8 of the square: flips of x and y, their swap), features and target point together.
        templ = {(tp.task, e[1]): tp for e in entries for tp in templates([e])}
        tp_codes = {f: {v: i for i, v in enumerate(SCHEMA[f])} for f in SCORED_FIELDS}
        P = SCORED_FIELDS.index("target_point")
        instr_of = [p[2] for p in parts for _ in p[1]]
        directional = np.zeros(n, dtype=bool)
        for i in range(n):
            tp = templ.get((task_of[i], instr_of[i]))
            if tp is not None and not tp.relation and tp.kind == "push":
                directional[i] = SCHEMA["target_point"][labels[i, P]] in DIRECTIONS
        views, maps = plane_symmetries(feats, _X_COLS, _Y_COLS)
        gx, gy = STAGE_FEATURES.index("goal_minus_obj0_x"), STAGE_FEATURES.index("goal_minus_obj0_y")
        scene_dir = np.stack([direction_codes(v[:, gx], v[:, gy]) for v in views])  # (8, n): the scene's direction per view
        # Action-history prefix tables (as the learned extractor's, actions only: recombination never changes them).
        prefix_rows, run_idx, prefix_base = [], [], []
        base = 0
        for _, states, _ in parts:
            runs: list[ProceduralState] = []
            for s in states:
                append_dedup(runs, s)
                run_idx.append(len(runs) - 1)
            prefix_rows += [_action_history([s.action for s in runs[:m]]) for m in range(len(runs) + 1)]
            prefix_base += [base] * len(states)
            base += len(runs) + 1
        prefix_table = np.stack(prefix_rows)
        run_idx, prefix_base = np.asarray(run_idx), np.asarray(prefix_base)

        # Recombined labels, per (sample's task, recombination).
        A, O, E = (SCORED_FIELDS.index(f) for f in ("action", "entity_shape", "ee_orientation"))
        pick = tp_codes["action"]["pick"]
        push = tp_codes["action"]["push"]
        rec_entity = np.array([tp_codes["entity_shape"][r.entity] for r in recs] + [-1], dtype=np.int64)
        rec_orient = np.array([-1 if r.orientation is None else tp_codes["ee_orientation"][r.orientation] for r in recs] + [-1])
        rec_target = np.array([-1 if r.target is None else -2 if r.target == GOAL_DIRECTION else tp_codes["target_point"][r.target]
                               for r in recs] + [-1])
        rec_text = np.array([text_id[r.text] for r in recs] + [0])
        cand = [rec_by_task.get(t, []) for t in task_of]

        counts: dict[tuple[str, ...], Counter] = {}
        for _, states, _ in parts:
            for s in states:
                counts.setdefault(s.key(), Counter())[s.subtask] += 1
        subtasks = {k: min(v, key=lambda t: (-v[t], t)) for k, v in counts.items()}

        descs = {f: _value_descriptions(f) for f in SCORED_FIELDS}
        desc_texts = list(dict.fromkeys(d for f in SCORED_FIELDS for _, d in descs[f]))
        from vlapro_envs.memory.embedders import embed_texts

        dvec = dict(zip(desc_texts, embed_texts(embedder, desc_texts)))
        n_out = {f: len(SCHEMA[f]) + (1 if f == "target_point" else 0) for f in SCORED_FIELDS}
        desc_counts = {f: [sum(1 for i, _ in descs[f] if i == v) for v in range(n_out[f])] for f in SCORED_FIELDS}
        dim = int(tok_arr.shape[2])
        g_dim = len(STAGE_FEATURES) + ACTION_HISTORY_DIM
        rng = np.random.default_rng(c.seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(c.seed)
            net = _build_net(dim, g_dim, c.hidden, c.rank, c.init_scale, desc_counts)
        with torch.no_grad():
            for f in SCORED_FIELDS:
                order = sorted(range(len(descs[f])), key=lambda k: descs[f][k][0])  # stable: grouped by value
                getattr(net, f"desc_{f}").copy_(torch.from_numpy(np.stack([dvec[descs[f][k][1]] for k in order])))
        opt = torch.optim.AdamW(net.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        per_epoch = math.ceil(n / c.batch_size)
        total = per_epoch * c.epochs
        warmup = max(1, int(round(c.warmup_frac * total))) if c.warmup_frac > 0 else 0
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: _cosine_warmup(step, total, warmup))
        tok_t, mask_t = torch.from_numpy(tok_arr), torch.from_numpy(mask_arr)
        norm = lambda a: ((a - g_mean) / g_std).astype(np.float32)  # noqa: E731
        losses: list[float] = []
        net.train()
        bar = tqdm(range(c.epochs), desc="token extractor", unit="epoch", disable=not progress, leave=False)
        for epoch in bar:
            lag = rng.integers(1, c.history_lag + 1, size=n)
            src = steps - lag
            n_prefix = np.where(src >= 0, run_idx[np.maximum(src, 0) + ep_start] + 1, 0)
            hist = prefix_table[prefix_base + n_prefix]
            # instruction of each sample this epoch: its own, or one recombination of its task
            use = rng.random(n) < c.augment_prob
            pick_rec = np.array([cs[rng.integers(len(cs))] if (u and cs) else len(recs) for u, cs in zip(use, cand)])
            text_ep = np.where(pick_rec < len(recs), rec_text[pick_rec], base_text)
            y = labels.copy()
            has = pick_rec < len(recs)
            y[has, O] = rec_entity[pick_rec[has]]
            ro = rec_orient[pick_rec]
            m = has & (ro >= 0) & (y[:, A] == push)
            y[m, E] = ro[m]
            rt = rec_target[pick_rec]
            m = has & (rt >= 0) & (y[:, A] != pick)
            y[m, P] = rt[m]
            # goal-direction samples under a random symmetry of the plane; a recombined goal direction's
            # target is the scene's direction (in the sample's view)
            scene = has & (rt == -2) & (y[:, A] != pick)
            mir = ((directional & ~has) | scene) & (rng.random(n) < c.mirror_prob)
            view = np.where(mir, rng.integers(1, len(views), size=n), 0)
            for k in range(1, len(views)):
                sel = (view == k) & ~scene
                y[sel, P] = maps[k][y[sel, P]]
            y[scene, P] = scene_dir[view[scene], np.flatnonzero(scene)]
            g_all = np.choose(view[:, None], [norm(v) for v in views])
            g_t = torch.from_numpy(np.concatenate([g_all, hist], axis=1).astype(np.float32))
            y_t = torch.from_numpy(y)
            text_t = torch.from_numpy(text_ep)
            order = torch.from_numpy(rng.permutation(n))
            total_loss = 0.0
            for b in range(per_epoch):
                idx = order[b * c.batch_size:(b + 1) * c.batch_size]
                ti = text_t[idx]
                out = net(tok_t[ti], mask_t[ti], g_t[idx])
                loss = sum(torch.nn.functional.cross_entropy(out[f], y_t[idx, j]) for j, f in enumerate(SCORED_FIELDS))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total_loss += float(loss.detach()) * len(idx)
            losses.append(total_loss / n)
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
            logger.info("token extractor epoch %d/%d: loss %.5f", epoch + 1, c.epochs, losses[-1])
        meta = {"embedder_id": embedder.id, "embedding_dim": dim, "token_mode": mode, "g_dim": g_dim,
                "desc_counts": desc_counts, "stage_features": list(STAGE_FEATURES), "read_slots": list(READ_SLOTS),
                "episodes": len(parts), "samples": int(n), "recombinations": [asdict(r) for r in recs]}
        ext = cls(net, embedder, g_mean=g_mean, g_std=g_std, subtasks=subtasks, config=c, meta=meta, losses=losses)
        ext._tok_cache = {t: toks[i] for t, i in text_id.items() if t in {p[2] for p in parts}}
        return ext

    # ------------------------------------------------------------------- evaluation
    # ------------------------------------------------------------------- storage
    def save(self, path: str | Path) -> Path:
        """Write ``extractor.json`` and ``model.safetensors`` into directory ``path`` atomically
        (:func:`vlapro_envs.checkpoint.save_checkpoint`)."""
        import torch

        from vlapro_envs.checkpoint import save_checkpoint

        tensors = {f"net.{k}": v for k, v in self.net.state_dict().items()}
        tensors["g_mean"] = torch.from_numpy(self.g_mean.copy())
        tensors["g_std"] = torch.from_numpy(self.g_std.copy())
        meta = {"schema_version": SCHEMA_VERSION, "fields": list(SCORED_FIELDS),
                "values": {f: list(SCHEMA[f]) for f in SCORED_FIELDS}, "config": self.config.to_dict(), **self.meta,
                "subtasks": [[*k, v] for k, v in sorted(self.subtasks.items())], "losses": self.losses}
        return save_checkpoint(path, format=_FORMAT, meta=meta, tensors=tensors, meta_file=_CONFIG_FILE, weights_file=_WEIGHTS_FILE)

    @classmethod
    def load(cls, path: str | Path, embedder: Any) -> "TokenExtractor":
        """Load a directory written by :meth:`save`; ``embedder`` must have the recorded ``id``.
        Raises :class:`~vlapro_envs.policies.extractors.ExtractorFormatError` naming the file and the problem."""
        from vlapro_envs.checkpoint import CheckpointNotFoundError, check_tensors, load_checkpoint

        path = Path(path)
        cfg_path, w_path = path / _CONFIG_FILE, path / _WEIGHTS_FILE
        try:
            meta, tensors = load_checkpoint(path, format=_FORMAT, meta_file=_CONFIG_FILE, weights_file=_WEIGHTS_FILE,
                                            error=ExtractorFormatError)
        except CheckpointNotFoundError as exc:
            raise ExtractorFormatError(f"{exc}: missing; {path} is not a saved TokenExtractor") from None
        if meta.get("schema_version") != SCHEMA_VERSION or meta.get("values") != {f: list(SCHEMA[f]) for f in SCORED_FIELDS}:
            raise ExtractorFormatError(f"{cfg_path}: trained under procedural-state schema {short_repr(meta.get('schema_version'))}; "
                                       f"this code uses {short_repr(SCHEMA_VERSION)} (retrain the extractor)")
        need = ("config", "embedder_id", "embedding_dim", "token_mode", "g_dim", "desc_counts", "subtasks", "losses")
        missing = [k for k in need if k not in meta]
        if missing:
            raise ExtractorFormatError(f"{cfg_path}: missing keys {missing}")
        if getattr(embedder, "id", None) != meta["embedder_id"]:
            raise ExtractorFormatError(f"{cfg_path}: trained with embedder {short_repr(meta['embedder_id'])}, the embedder given is "
                                       f"{short_repr(getattr(embedder, 'id', None))}")
        try:
            config = TokenExtractorConfig.from_dict(meta["config"])
            g_mean, g_std = tensors.pop("g_mean").numpy(), tensors.pop("g_std").numpy()
            net = _build_net(int(meta["embedding_dim"]), int(meta["g_dim"]), config.hidden, config.rank, config.init_scale,
                             {f: [int(x) for x in meta["desc_counts"][f]] for f in SCORED_FIELDS})
            own = {k[len("net."):]: v for k, v in tensors.items() if k.startswith("net.")}
            check_tensors(own, net.state_dict(), file=w_path, error=ExtractorFormatError)
            net.load_state_dict(own, strict=True)
            subtasks = {tuple(row[:4]): str(row[4]) for row in meta["subtasks"]}
        except ExtractorFormatError:
            raise
        except (KeyError, RuntimeError, TypeError, ValueError, IndexError) as exc:
            raise ExtractorFormatError(f"{w_path}: does not fit the recorded config: {exc}") from None
        if g_mean.shape != (len(STAGE_FEATURES),) or g_std.shape != g_mean.shape or not (g_std > 0).all():
            raise ExtractorFormatError(f"{w_path}: g_mean/g_std must be ({len(STAGE_FEATURES)},) with std > 0")
        keep = {k: meta[k] for k in ("embedder_id", "embedding_dim", "token_mode", "g_dim", "desc_counts", "stage_features",
                                     "read_slots", "episodes", "samples", "recombinations") if k in meta}
        return cls(net, embedder, g_mean=g_mean, g_std=g_std, subtasks=subtasks, config=config, meta=keep, losses=meta["losses"])

    def __repr__(self) -> str:
        return (f"TokenExtractor(embedder={self.meta.get('embedder_id')!r}, tokens={self.meta.get('token_mode')!r}, "
                f"soft={self.config.soft})")


class _ArgError(ExtractorArgumentError):
    """``check_int``'s error signature (field, value, message) as an :class:`ExtractorArgumentError`."""

    def __init__(self, field: str, value: Any, message: str) -> None:
        super().__init__(f"{field} {message}; got {short_repr(value)}")


def _dedup_keys(states: Sequence[ProceduralState]) -> list[ProceduralState]:
    out: list[ProceduralState] = []
    for s in states:
        append_dedup(out, s)
    return out
