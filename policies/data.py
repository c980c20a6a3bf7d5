"""Training windows (action chunks) from demonstration datasets: obs history -> the next H actions.

Reads Minari datasets through the project's one Minari reader, :mod:`vlapro_envs.datasets`
(``minari`` is imported only when a dataset is read, ``torch`` only by
:meth:`DemoWindows.torch_dataset`), so it works on any Minari dataset and on the suite's
``vlapro/<task>/expert-v0`` datasets.

One window per action step ``t`` of every episode (``T`` actions, ``T + 1`` observations):

* ``obs``: observations ``t - history + 1 .. t``, shape ``(history, *obs_shape)``; before the
  episode start the first observation is repeated and ``obs_mask`` is False there;
* ``actions``: ``a[t : t + H]``, shape ``(H, action_dim)``; past the episode's end the last
  action is repeated and ``action_mask`` is False there;
* ``stage``: the stage index returned with ``obs[t]`` (``-1`` if the dataset has none);
* ``task_id`` (index into :attr:`DemoWindows.tasks`), ``instruction_id`` (index into
  :attr:`DemoWindows.instructions`), ``instruction`` (the text), ``episode`` and ``t``.

Example:
    >>> import numpy as np
    >>> ep = {"observations": np.arange(4.0)[:, None], "actions": np.arange(3.0)[:, None],
    ...       "stages": np.array([0, 0, 1, 1]), "task": "reach", "instruction": "reach it"}
    >>> w = DemoWindows([ep], horizon=2)
    >>> item = w[2]
    >>> item["actions"][:, 0].tolist(), item["action_mask"].tolist(), int(item["stage"])
    ([2.0, 2.0], [True, False], 1)
"""

from __future__ import annotations

import os
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from vlapro_envs.datasets import iter_episodes, open_minari, read_metadata
from vlapro_envs.errors import VLAProError, short_repr

__all__ = [
    "DemoWindows",
    "load_minari_episodes",
    "make_windows",
    "DemoWindowsError",
    "WindowsArgumentError",
    "WindowIndexError",
]


class DemoWindowsError(VLAProError, ValueError):
    """Episodes that cannot be cut into windows (none, no actions, mismatched lengths or keys, a vocabulary that lacks a name)."""


class WindowsArgumentError(VLAProError, TypeError, ValueError):
    """A bad argument: ``horizon`` / ``history`` not an int >= 1, or a window index that is not an int."""


class WindowIndexError(VLAProError, IndexError):
    """A window index outside ``[-len, len)``."""


class _NoSuchAttribute(VLAProError, AttributeError):
    """The module has no attribute of that name (the module ``__getattr__``'s answer)."""


def _get(ep: Any, *names: str, default: Any = None) -> Any:
    for name in names:
        if isinstance(ep, Mapping):
            if name in ep:
                return ep[name]
        elif hasattr(ep, name):
            return getattr(ep, name)
    return default


def load_minari_episodes(source: Any, root: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """The episodes of one Minari dataset as dicts of arrays, ready for :class:`DemoWindows`.

    ``source``: a ``minari.MinariDataset``, a dataset id (``"vlapro/pick-place/expert-v0"``,
    looked up under ``root`` or Minari's default folder) or a dataset's folder, read through the
    project's one Minari reader (:mod:`vlapro_envs.datasets`). Each dict has ``observations``,
    ``actions``, ``stages`` (``infos["stage"]``, or ``-1`` when absent), ``task`` (the suite's
    ``metadata["vlapro"]["task"]``, else the dataset id), ``instruction`` and ``seed`` (episode
    metadata; ``""`` / ``None`` when absent) and ``success``.
    """
    ds = open_minari(source, root)
    meta = read_metadata(ds)
    vl = meta.get("vlapro") if isinstance(meta.get("vlapro"), dict) else {}
    task = vl.get("task", ds.id)
    out = []
    for ep, em in iter_episodes(ds):
        infos = ep.infos or {}
        stages = np.asarray(infos["stage"]) if "stage" in infos else np.full(len(ep.rewards) + 1, -1)
        out.append({
            "observations": ep.observations,
            "actions": ep.actions,
            "stages": stages,
            "task": task,
            "instruction": str(em.get("instruction", "")),
            "seed": None if em.get("seed") is None else int(em["seed"]),
            "success": bool(em.get("success", True)),
        })
    return out


class DemoWindows:
    """Fixed-length training windows over demonstration episodes (see the module docstring).

    Args:
        episodes: dicts or objects with ``observations`` (``(T+1, ...)`` array or a dict of such
            arrays), ``actions`` (``(T, action_dim)``), optionally ``stages`` (``(T+1,)``),
            ``task`` and ``instruction``: e.g. :func:`load_minari_episodes`'s output or
            ``vlapro_envs.experiments.demos.load_demos``'s episodes. A ``MinariDataset``, a dataset id or
            path, or a list of those, is read with :func:`load_minari_episodes`.
        horizon: ``H``, actions per window (the action chunk).
        history: observations per window (default 1: only ``obs[t]``).
        tasks: task vocabulary for ``task_id`` (default: the episodes' tasks, sorted); keep it
            fixed across datasets so ids agree.
        instructions: instruction vocabulary for ``instruction_id`` (default: sorted).
        root: datasets folder used when ``episodes`` names datasets by id.
    """

    def __init__(self, episodes: Any, horizon: int, history: int = 1, *, tasks: Sequence[str] | None = None,
                 instructions: Sequence[str] | None = None, root: str | os.PathLike | None = None) -> None:
        for name, value in (("horizon", horizon), ("history", history)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise WindowsArgumentError(f"{name} must be an int >= 1, got {short_repr(value)}")
        self.horizon, self.history = int(horizon), int(history)
        eps = self._episodes(episodes, root)
        if not eps:
            raise DemoWindowsError("no episodes given; windows need at least one episode with one action")

        obs_parts: dict[str | None, list[np.ndarray]] = {}
        acts, stages, lengths, task_names, instr = [], [], [], [], []
        for i, ep in enumerate(eps):
            obs = _get(ep, "observations")
            act = np.asarray(_get(ep, "actions"))
            if obs is None or act.ndim < 1 or len(act) == 0:
                raise DemoWindowsError(f"episode {i} needs 'observations' and at least one action, got {len(act)} actions")
            n = len(act)
            obs_d = obs if isinstance(obs, Mapping) else {None: obs}
            if i and set(obs_d) != set(obs_parts):
                raise DemoWindowsError(f"episode {i} has observation keys {sorted(map(str, obs_d))}, "
                                       f"episode 0 has {sorted(map(str, obs_parts))}; all episodes need the same keys")
            for k, v in obs_d.items():
                v = np.asarray(v)
                if len(v) not in (n, n + 1):
                    raise DemoWindowsError(f"episode {i}: {len(v)} observations for {n} actions (need {n} or {n + 1})")
                obs_parts.setdefault(k, []).append(v[:n])
            st = _get(ep, "stages", "stage")
            st = np.full(n, -1, dtype=np.int64) if st is None else np.asarray(st, dtype=np.int64)[:n]
            if len(st) != n:
                raise DemoWindowsError(f"episode {i}: {len(st)} stages for {n} actions (need one per action, or one more)")
            acts.append(act)
            stages.append(st)
            lengths.append(n)
            task_names.append(str(_get(ep, "task", default="")))
            instr.append(str(_get(ep, "instruction", default="")))

        self.tasks: tuple[str, ...] = tuple(tasks) if tasks is not None else tuple(sorted(set(task_names)))
        self.instructions: tuple[str, ...] = (
            tuple(instructions) if instructions is not None else tuple(sorted(set(instr)))
        )
        t_index = {t: j for j, t in enumerate(self.tasks)}
        i_index = {s: j for j, s in enumerate(self.instructions)}
        for name, vocab, arg in ((task_names, t_index, "tasks"), (instr, i_index, "instructions")):
            missing = sorted(set(name) - set(vocab))
            if missing:
                raise DemoWindowsError(f"{arg} vocabulary lacks {missing}; it has {list(vocab)}")

        self._obs = {k: np.concatenate(v) for k, v in obs_parts.items()}
        self._actions = np.concatenate(acts)
        self._stage = np.concatenate(stages)
        lengths_a = np.asarray(lengths)
        starts = np.concatenate([[0], np.cumsum(lengths_a)[:-1]])
        self._episode = np.repeat(np.arange(len(eps)), lengths_a)
        self._t = np.concatenate([np.arange(n) for n in lengths])
        self._start = starts[self._episode]
        self._end = (starts + lengths_a)[self._episode]  # exclusive
        self._task_id = np.asarray([t_index[t] for t in task_names])[self._episode]
        self._instr_id = np.asarray([i_index[s] for s in instr])[self._episode]
        self.num_episodes = len(eps)

    @staticmethod
    def _episodes(episodes: Any, root: Any) -> list[Any]:
        def is_source(x: Any) -> bool:
            return isinstance(x, (str, os.PathLike)) or type(x).__name__ == "MinariDataset"

        if is_source(episodes):
            return load_minari_episodes(episodes, root)
        out: list[Any] = []
        for ep in episodes:
            out.extend(load_minari_episodes(ep, root) if is_source(ep) else [ep])
        return out

    # -- sizes -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._actions)

    @property
    def action_dim(self) -> int:
        return int(self._actions.shape[1]) if self._actions.ndim > 1 else 1

    @property
    def obs_shape(self) -> tuple[int, ...] | dict[str, tuple[int, ...]]:
        if None in self._obs:
            return tuple(self._obs[None].shape[1:])
        return {k: tuple(v.shape[1:]) for k, v in self._obs.items()}

    # -- windows -----------------------------------------------------------------------------
    def _indices(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        g = idx[:, None]
        start, end = self._start[idx][:, None], self._end[idx][:, None]
        a_idx = g + np.arange(self.horizon)[None, :]
        a_mask = a_idx < end
        a_idx = np.minimum(a_idx, end - 1)
        o_idx = g - np.arange(self.history - 1, -1, -1)[None, :]
        o_mask = o_idx >= start
        o_idx = np.maximum(o_idx, start)
        return {"a": a_idx, "a_mask": a_mask, "o": o_idx, "o_mask": o_mask}

    def _gather(self, idx: np.ndarray) -> dict[str, Any]:
        ix = self._indices(idx)
        obs = {k: v[ix["o"]] for k, v in self._obs.items()}
        return {
            "obs": obs[None] if None in obs else obs,
            "obs_mask": ix["o_mask"],
            "actions": self._actions[ix["a"]],
            "action_mask": ix["a_mask"],
            "stage": self._stage[idx],
            "task_id": self._task_id[idx],
            "instruction_id": self._instr_id[idx],
            "episode": self._episode[idx],
            "t": self._t[idx],
        }

    def __getitem__(self, i: int) -> dict[str, Any]:
        """One window as numpy arrays (the batch dimension dropped), plus its ``instruction`` text."""
        n = len(self)
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
            raise WindowsArgumentError(f"window index must be an int, got {type(i).__name__}")
        if not -n <= i < n:
            raise WindowIndexError(f"window {i} out of range for {n} windows (allowed: {-n} .. {n - 1})")
        batch = self._gather(np.asarray([int(i) % n]))
        item = {k: ({kk: vv[0] for kk, vv in v.items()} if isinstance(v, dict) else v[0]) for k, v in batch.items()}
        item["instruction"] = self.instructions[int(item["instruction_id"])]
        return item

    def arrays(self, indices: Iterable[int] | None = None) -> dict[str, Any]:
        """All windows (or ``indices``) stacked: ``obs (N, history, ...)``, ``actions (N, H, A)``, ...

        Materialises every window: for pixel observations prefer indexing or
        :meth:`torch_dataset`, which gather one window at a time.
        """
        idx = np.arange(len(self)) if indices is None else np.asarray(list(indices), dtype=np.int64)
        out = self._gather(idx)
        out["instruction"] = np.asarray(self.instructions, dtype=str)[out["instruction_id"]] if len(idx) else np.asarray([], dtype=str)
        return out

    def torch_dataset(self, float_dtype: Any = None) -> Any:
        """A ``torch.utils.data.Dataset`` of these windows (float arrays as ``float32`` by default)."""
        cls = _torch_windows_class()
        return cls(self, float_dtype)

    def __repr__(self) -> str:
        return (f"DemoWindows({len(self)} windows from {self.num_episodes} episodes, horizon={self.horizon}, "
                f"history={self.history}, obs_shape={self.obs_shape}, tasks={list(self.tasks)})")


def make_windows(episodes: Any, horizon: int, history: int = 1, **kwargs: Any) -> DemoWindows:
    """:class:`DemoWindows` ``(episodes, horizon, history, **kwargs)``."""
    return DemoWindows(episodes, horizon, history, **kwargs)


_TORCH_CLASS: Any = None


def _torch_windows_class() -> Any:
    """``TorchWindows`` (a ``torch.utils.data.Dataset``), built on first use so torch loads lazily."""
    global _TORCH_CLASS
    if _TORCH_CLASS is None:
        import torch

        class TorchWindows(torch.utils.data.Dataset):
            """Windows of a :class:`DemoWindows` as dicts of tensors (``instruction`` stays a str)."""

            def __init__(self, windows: DemoWindows, float_dtype: Any = None) -> None:
                self.windows = windows
                self.float_dtype = torch.float32 if float_dtype is None else float_dtype

            def __len__(self) -> int:
                return len(self.windows)

            def _tensor(self, x: Any) -> Any:
                if isinstance(x, dict):
                    return {k: self._tensor(v) for k, v in x.items()}
                x = np.asarray(x)  # (np.ascontiguousarray would turn a scalar into shape (1,))
                t = torch.as_tensor(x if x.flags.c_contiguous else x.copy())
                return t.to(self.float_dtype) if t.is_floating_point() else t

            def __getitem__(self, i: int) -> dict[str, Any]:
                item = self.windows[i]
                text = item.pop("instruction")
                out = {k: self._tensor(v) for k, v in item.items()}
                out["instruction"] = text
                return out

        TorchWindows.__module__ = __name__
        TorchWindows.__qualname__ = "TorchWindows"
        _TORCH_CLASS = TorchWindows
    return _TORCH_CLASS


def __getattr__(name: str) -> Any:
    if name == "TorchWindows":  # importable (and picklable) once asked for
        return _torch_windows_class()
    raise _NoSuchAttribute(f"module {__name__!r} has no attribute {name!r}; it has {__all__ + ['TorchWindows']}")
