"""BehaviorVLA's training sequences: frame skip, per-task normalisation, padded batches with masks.

BehaviorVLA appendix B.1.1, on the suite's demonstrations (:func:`vlapro_envs.experiments.demos.load_demos`
episodes, or any mapping with ``observations`` (T+1, obs_dim), ``actions`` (T, A), ``task`` and
``instruction``):

* **Normalisation** (:data:`NORMALIZATIONS`, :meth:`BehaviorSequences.stats_for`): per task,
  mean and std of the states and actions (:class:`NormStats`, std floored: the 39-dim Meta-World
  state has all-zero slots), and the pooled statistics of every episode
  (:attr:`BehaviorSequences.pooled`). ``"task"`` normalises each episode by its own task's
  statistics (appendix B.1.1); ``"pooled"`` uses the pooled ones for every episode, so nothing
  downstream depends on task identity (the retrieval query of eq. 6 always reads pooled
  states). Which one the VBE was trained with, and what inference then looks up, is
  :attr:`vlapro_envs.policies.stage1.Stage1Config.normalization` and
  :attr:`vlapro_envs.policies.behavior_config.BehaviorVLAConfig.normalization`.
* **Frame skip** ``k`` (paper: 4): a sequence keeps frames ``o, o + k, o + 2k, ...`` of one
  episode (offset ``o`` in ``0..k-1``, so every step belongs to one offset's sequence). At kept
  frame ``f``: the observation ``O_f``; the previous action ``a_{f-1}`` (the action executed just
  before ``O_f``, so an online encoder stepped every ``k`` env steps sees exactly this; a zero
  vector in normalised units at the episode start); the next action ``a_f`` (eq. 14's action
  target); and the next kept observation ``O_{f+k}`` (eq. 14's latent target; masked where the
  episode has ended).
* **Pixels** (``pixels=True``, for the VBE's light-CNN vision stream): the episodes'
  observations are ``{"state", "pixels"}`` dicts (``obs_mode="state+pixels"`` recordings,
  ``vlapro demos --pixels``); sequences then also hold ``pixels``/``next_pixels`` (n, 3, H, W)
  uint8 at the same frames (the CNN divides by 255). States stay in every sequence: the retrieval
  query and the flow policy read them.
* **Padded batches**: sequences are zero-padded at the end to the longest in the batch, with a
  boolean ``mask`` (True on valid frames) and ``next_mask`` (True where ``O_{f+k}`` exists).

Example:
    >>> import numpy as np
    >>> ep = {"observations": np.arange(10.0)[:, None].repeat(2, 1), "actions": np.ones((9, 1)),
    ...       "task": "t", "instruction": "do t"}
    >>> seq = BehaviorSequences([ep], frame_skip=4)
    >>> [len(seq.frames(0, o)) for o in range(4)]
    [3, 2, 2, 2]
    >>> b = seq.batch([0, 0], offsets=[0, 1])
    >>> b["obs"].shape, b["mask"].tolist()
    ((2, 3, 2), [[True, True, True], [True, True, False]])
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from vlapro_envs.errors import VLAProError

__all__ = ["NormStats", "BehaviorSequences", "BehaviorDataError", "STD_FLOOR", "NORMALIZATIONS"]

STD_FLOOR = 1e-2
NORMALIZATIONS = ("pooled", "task")
"""How training sequences are normalised: every episode by the pooled statistics, or by its own task's."""


class BehaviorDataError(VLAProError, ValueError):
    """Demonstrations or arguments that cannot make BehaviorVLA sequences (the message says why)."""


def _arr(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float32)
    if a.ndim != 1:
        raise BehaviorDataError(f"NormStats.{name} must be a vector, got shape {a.shape}")
    return a


@dataclass(frozen=True)
class NormStats:
    """Mean and (floored) std of states and actions (BehaviorVLA appendix B.1.1)."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray

    @classmethod
    def fit(cls, obs: np.ndarray, actions: np.ndarray, std_floor: float = STD_FLOOR) -> "NormStats":
        obs = np.asarray(obs, dtype=np.float64)
        actions = np.asarray(actions, dtype=np.float64)
        if obs.ndim != 2 or actions.ndim != 2 or not len(obs) or not len(actions):
            raise BehaviorDataError(f"NormStats.fit needs (n, d) arrays, got {obs.shape} and {actions.shape}")
        return cls(obs.mean(0).astype(np.float32), np.maximum(obs.std(0), std_floor).astype(np.float32),
                   actions.mean(0).astype(np.float32), np.maximum(actions.std(0), std_floor).astype(np.float32))

    def norm_obs(self, obs: np.ndarray) -> np.ndarray:
        return ((np.asarray(obs, dtype=np.float32) - self.obs_mean) / self.obs_std).astype(np.float32)

    def norm_act(self, actions: np.ndarray) -> np.ndarray:
        return ((np.asarray(actions, dtype=np.float32) - self.act_mean) / self.act_std).astype(np.float32)

    def denorm_act(self, actions: np.ndarray) -> np.ndarray:
        return (np.asarray(actions, dtype=np.float32) * self.act_std + self.act_mean).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).astype(float).tolist() for k in ("obs_mean", "obs_std", "act_mean", "act_std")}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "NormStats":
        missing = {"obs_mean", "obs_std", "act_mean", "act_std"} - set(d)
        if missing:
            raise BehaviorDataError(f"NormStats dict lacks {sorted(missing)}")
        return cls(*(_arr(d[k], k) for k in ("obs_mean", "obs_std", "act_mean", "act_std")))


def _field(ep: Any, name: str) -> Any:
    if isinstance(ep, Mapping):
        if name not in ep:
            raise BehaviorDataError(f"episode lacks {name!r} (has {sorted(ep)})")
        return ep[name]
    if not hasattr(ep, name):
        raise BehaviorDataError(f"episode {type(ep).__name__} has no attribute {name!r}")
    return getattr(ep, name)


class BehaviorSequences:
    """Demonstrations as frame-skipped, task-normalised sequences for the VBE (appendix B.1.1).

    Args:
        episodes: demonstrations (see the module docstring); state observations only.
        frame_skip: ``k``, paper 4.
        std_floor: floor of every std.
        pixels: also keep the episodes' frames (their observations must be dicts with ``pixels``).
    """

    def __init__(self, episodes: Sequence[Any], frame_skip: int = 4, std_floor: float = STD_FLOOR, *,
                 pixels: bool = False) -> None:
        if isinstance(frame_skip, bool) or not isinstance(frame_skip, int) or frame_skip < 1:
            raise BehaviorDataError(f"frame_skip must be an int >= 1, got {frame_skip!r}")
        episodes = list(episodes)
        if not episodes:
            raise BehaviorDataError("no episodes given")
        if not isinstance(pixels, bool):
            raise BehaviorDataError(f"pixels must be a bool, got {pixels!r}")
        self.frame_skip = frame_skip
        self.has_pixels = pixels
        self.pixels: list[np.ndarray] = []
        self.obs: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.task_names: list[str] = []
        self.instructions: list[str] = []
        for i, ep in enumerate(episodes):
            obs = _field(ep, "observations")
            if pixels:
                if not isinstance(obs, Mapping) or "pixels" not in obs:
                    raise BehaviorDataError(f"episode {i}: pixels=True needs observations {{'state', 'pixels'}} "
                                            f"(record with obs_mode='state+pixels' / `vlapro demos --pixels`)")
                frames = np.asarray(obs["pixels"])
                if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
                    raise BehaviorDataError(f"episode {i}: pixels must be uint8 (T+1, H, W, 3), got "
                                            f"{frames.dtype} {frames.shape}")
                if self.pixels and frames.shape[1:] != self.pixels[0].shape[1:]:
                    raise BehaviorDataError(f"episode {i}: frames {frames.shape[1:]} differ from the first "
                                            f"episode's {self.pixels[0].shape[1:]}")
                self.pixels.append(frames)
            if isinstance(obs, Mapping):
                if "state" not in obs:
                    raise BehaviorDataError(f"episode {i}: observations dict has no 'state' key")
                obs = obs["state"]
            obs = np.asarray(obs, dtype=np.float32)
            act = np.asarray(_field(ep, "actions"), dtype=np.float32)
            if pixels and len(self.pixels[-1]) != len(obs):
                raise BehaviorDataError(f"episode {i}: {len(self.pixels[-1])} frames for {len(obs)} states")
            if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act) + 1 or len(act) < 1:
                raise BehaviorDataError(
                    f"episode {i}: need observations (T+1, d) and actions (T, a) with T >= 1, "
                    f"got {obs.shape} and {act.shape}")
            if self.obs and (obs.shape[1] != self.obs[0].shape[1] or act.shape[1] != self.actions[0].shape[1]):
                raise BehaviorDataError(f"episode {i}: dims {obs.shape[1]}/{act.shape[1]} differ from the first "
                                        f"episode's {self.obs[0].shape[1]}/{self.actions[0].shape[1]}")
            self.obs.append(obs)
            self.actions.append(act)
            self.task_names.append(str(_field(ep, "task")))
            self.instructions.append(str(_field(ep, "instruction")))
        self.tasks: list[str] = sorted(set(self.task_names))
        self.task_ids = np.array([self.tasks.index(t) for t in self.task_names], dtype=np.int64)
        self.stats: dict[str, NormStats] = {}
        for t in self.tasks:
            idx = [i for i, n in enumerate(self.task_names) if n == t]
            self.stats[t] = NormStats.fit(np.concatenate([self.obs[i] for i in idx]),
                                          np.concatenate([self.actions[i] for i in idx]), std_floor)
        self.pooled = NormStats.fit(np.concatenate(self.obs), np.concatenate(self.actions), std_floor)

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_dim(self) -> int:
        return int(self.obs[0].shape[1])

    @property
    def image_shape(self) -> tuple[int, int] | None:
        """(H, W) of the frames, None without pixels."""
        return tuple(self.pixels[0].shape[1:3]) if self.has_pixels else None

    @property
    def action_dim(self) -> int:
        return int(self.actions[0].shape[1])

    def frames(self, i: int, offset: int = 0) -> np.ndarray:
        """Kept frames ``offset, offset + k, ...`` of episode ``i`` (frames with an action after them)."""
        if not 0 <= offset < self.frame_skip:
            raise BehaviorDataError(f"offset must be in 0..{self.frame_skip - 1}, got {offset!r}")
        T = len(self.actions[i])
        return np.arange(offset, T, self.frame_skip)

    def stats_for(self, task: str | None, normalization: str = "task") -> NormStats:
        """The statistics that normalise an episode of ``task`` under ``normalization``.

        ``"pooled"``: :attr:`pooled` whatever the task; ``"task"``: the task's own statistics
        (appendix B.1.1), :attr:`pooled` for a task without any (``None`` or unseen).
        """
        if normalization not in NORMALIZATIONS:
            raise BehaviorDataError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
        if normalization == "pooled" or task is None:
            return self.pooled
        return self.stats.get(task, self.pooled)

    def sequence(self, i: int, offset: int = 0, stats: NormStats | None = None) -> dict[str, np.ndarray]:
        """One episode's sequence at ``offset``, normalised with ``stats`` (default: its task's)."""
        st = self.stats[self.task_names[i]] if stats is None else stats
        f = self.frames(i, offset)
        obs, act = self.obs[i], self.actions[i]
        T = len(act)
        prev = st.norm_act(act[np.maximum(f - 1, 0)])
        prev[f == 0] = 0.0
        nxt = np.minimum(f + self.frame_skip, T)
        extra = {}
        if self.has_pixels:
            px = self.pixels[i]
            extra = {"pixels": np.ascontiguousarray(px[f].transpose(0, 3, 1, 2)),
                     "next_pixels": np.ascontiguousarray(px[nxt].transpose(0, 3, 1, 2))}
        return {
            **extra,
            "frames": f,
            "obs": st.norm_obs(obs[f]),
            "prev_actions": prev,
            "actions": st.norm_act(act[f]),
            "next_obs": st.norm_obs(obs[nxt]),
            "next_mask": (f + self.frame_skip) <= T,
        }

    def batch(self, indices: Sequence[int], offsets: Sequence[int] | None = None,
              normalization: str = "task") -> dict[str, Any]:
        """Padded batch (numpy): ``obs``/``next_obs`` (B, T, d), ``prev_actions``/``actions`` (B, T, a),
        ``mask``/``next_mask`` (B, T) bool, with pixels ``pixels``/``next_pixels`` (B, T, 3, H, W) uint8, ``task_ids`` (B,), ``obs0`` (B, d) pooled-normalised
        first observations, ``instructions`` (list of B str). Sequences are normalised as
        :meth:`stats_for` says for ``normalization``."""
        if normalization not in NORMALIZATIONS:
            raise BehaviorDataError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
        indices = [int(i) for i in indices]
        offsets = [0] * len(indices) if offsets is None else [int(o) for o in offsets]
        if len(offsets) != len(indices):
            raise BehaviorDataError(f"{len(indices)} indices but {len(offsets)} offsets")
        seqs = [self.sequence(i, o, self.stats_for(self.task_names[i], normalization))
                for i, o in zip(indices, offsets)]
        B, Tm = len(seqs), max(len(s["frames"]) for s in seqs)
        d, a = self.obs_dim, self.action_dim
        out = {
            "obs": np.zeros((B, Tm, d), np.float32), "next_obs": np.zeros((B, Tm, d), np.float32),
            "prev_actions": np.zeros((B, Tm, a), np.float32), "actions": np.zeros((B, Tm, a), np.float32),
            "mask": np.zeros((B, Tm), bool), "next_mask": np.zeros((B, Tm), bool),
        }
        keys = ["obs", "next_obs", "prev_actions", "actions", "next_mask"]
        if self.has_pixels:
            shape = seqs[0]["pixels"].shape[1:]
            out["pixels"] = np.zeros((B, Tm, *shape), np.uint8)
            out["next_pixels"] = np.zeros((B, Tm, *shape), np.uint8)
            keys += ["pixels", "next_pixels"]
        for b, s in enumerate(seqs):
            n = len(s["frames"])
            for k in keys:
                out[k][b, :n] = s[k]
            out["mask"][b, :n] = True
        out["task_ids"] = self.task_ids[indices]
        out["obs0"] = self.pooled.norm_obs(np.stack([self.obs[i][0] for i in indices]))
        out["instructions"] = [self.instructions[i] for i in indices]
        return out

    def __repr__(self) -> str:
        px = f", pixels {self.image_shape}" if self.has_pixels else ""
        return (f"BehaviorSequences({len(self)} episodes, {len(self.tasks)} tasks, "
                f"frame_skip={self.frame_skip}{px})")
