"""Exact snapshots of a suite env's simulator and episode state, for ``pickle`` and ``copy.deepcopy``.

A :class:`~vlapro_envs.env.VLAProTaskEnv` pickles as its constructor arguments plus a snapshot
(:func:`snapshot`): MuJoCo's full integration state and every fixed-size ``MjData`` array, the
model arrays an episode may change (body, geom, site, camera, light and material fields),
Meta-World's Python attributes, and the episode's own state (generator, instruction, stage,
annotation view, visual randomisation). Unpickling rebuilds the env from its arguments and
restores the snapshot (:func:`restore`), then checks that the restored integration state is
bit-for-bit the saved one; if it is not, :class:`EnvCopyError` is raised, never a silent copy
that diverges. ``copy.deepcopy`` takes the same path, so a copy steps exactly as the original.
GL contexts are not copied: a restored env makes its own at its first frame.

:func:`snapshot_episode` / :func:`restore_episode` do the same for the env ``gym.make`` returns
(the suite env under Gymnasium's ``TimeLimit``, ``OrderEnforcing`` and ``PassiveEnvChecker``,
whose step count and flags they carry too), into an env already made with the same arguments:
an episode is branched from a saved step without making an env (:mod:`vlapro_envs.experiments.gate_fit`).

Example:
    >>> import copy, pickle, gymnasium as gym, numpy as np, vlapro_envs
    >>> env = gym.make("VLAPro/reach-v0")
    >>> _ = env.reset(seed=0)
    >>> twin = copy.deepcopy(env)
    >>> a = np.array([0.3, -0.2, 0.1, 0.0])
    >>> bool(np.array_equal(env.step(a)[0], twin.step(a)[0]))
    True
    >>> clone = pickle.loads(pickle.dumps(env))
    >>> bool(np.array_equal(env.step(a)[0], clone.step(a)[0]))
    True
"""

from __future__ import annotations

import copy
from functools import lru_cache
from typing import Any

import mujoco
import numpy as np

from vlapro_envs.errors import VLAProError

__all__ = ["EnvCopyError", "snapshot", "restore", "rebuild", "snapshot_episode", "restore_episode", "EPISODE_WRAPPERS"]

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
_MODEL_PREFIXES = ("body_", "jnt_", "geom_", "site_", "cam_", "light_", "mat_", "eq_", "actuator_", "dof_",
                   "tendon_", "qpos0", "qpos_spring")
"""Model arrays an episode may edit (Meta-World moves bodies and sites on reset; visual
randomisation edits colours, lights and cameras). Meshes and textures are never edited in place
except by :mod:`vlapro_envs.visual`, which restores its own from its seed."""
_MW_SKIP = frozenset({"model", "data", "mujoco_renderer", "_ezpickle_args", "_ezpickle_kwargs"})
_VIEW_FIELDS = ("points", "info", "_init_q")


class EnvCopyError(VLAProError, TypeError):
    """A suite env's state could not be copied exactly (says which part), so no copy was made."""


@lru_cache(maxsize=None)
def _array_names(kind: str) -> tuple[str, ...]:
    obj: Any
    if kind == "model":
        obj = mujoco.MjModel.from_xml_string("<mujoco/>")
        names = [n for n in dir(obj) if n.startswith(_MODEL_PREFIXES)]
    else:
        obj = mujoco.MjData(mujoco.MjModel.from_xml_string("<mujoco/>"))
        names = [n for n in dir(obj) if not n.startswith(("_", "efc_"))]
    return tuple(n for n in names if isinstance(getattr(obj, n, None), np.ndarray))


def _integration_state(model: Any, data: Any) -> np.ndarray:
    out = np.empty(mujoco.mj_stateSize(model, _STATE))
    mujoco.mj_getState(model, data, out, _STATE)
    return out


class _DataView(tuple):
    """``(array name, row)``: an attribute that is a live view into ``MjData`` (Meta-World keeps
    some, e.g. ``init_left_pad`` is ``data.xpos[leftpad]`` and moves with the pad)."""


def _unalias(value: Any, data: Any) -> Any:
    if not isinstance(value, np.ndarray) or value.base is None:
        return value
    for name in _array_names("data"):
        arr = getattr(data, name)
        if arr.size and np.shares_memory(value, arr):
            if value.shape == arr.shape:
                return _DataView((name, None))
            row, rest = divmod(value.ctypes.data - arr.ctypes.data, arr.strides[0])
            if rest == 0 and value.shape == arr.shape[1:] and value.strides == arr.strides[1:]:
                return _DataView((name, int(row)))
            raise EnvCopyError(f"a Meta-World attribute is an unsupported view into MjData.{name}")
    return value


def _realias(value: Any, data: Any) -> Any:
    if isinstance(value, _DataView):
        name, row = value
        return getattr(data, name) if row is None else getattr(data, name)[row]
    return value


def snapshot(env: Any) -> dict[str, Any]:
    """Everything :func:`restore` needs to continue ``env``'s episode exactly (plain arrays and values)."""
    mw = env.unwrapped_metaworld
    model, data = mw.model, mw.data
    try:
        snap = {
            "integration": _integration_state(model, data),
            "data": {n: getattr(data, n).copy() for n in _array_names("data")},
            "model": {n: getattr(model, n).copy() for n in _array_names("model")},
            "metaworld": copy.deepcopy({k: _unalias(v, data) for k, v in mw.__dict__.items() if k not in _MW_SKIP}),
            "view": copy.deepcopy({k: getattr(env._view, k) for k in _VIEW_FIELDS}),
            "stage": int(env._tracker.stage),
            "env": copy.deepcopy({k: env.__dict__[k] for k in env._COPIED if k in env.__dict__}),
        }
    except EnvCopyError:
        raise
    except Exception as exc:
        raise EnvCopyError(f"{env.task.env_id}: its state could not be copied ({type(exc).__name__}: {exc})") from None
    visual = getattr(env, "_visual", None)
    snap["visual"] = None if visual is None else visual.state()
    return snap


def restore(env: Any, snap: dict[str, Any]) -> None:
    """Put ``snap`` (from :func:`snapshot` of an env built with the same arguments) into ``env``."""
    mw = env.unwrapped_metaworld
    model, data = mw.model, mw.data
    try:
        for name, value in snap["model"].items():
            getattr(model, name)[...] = value
        mujoco.mj_setState(model, data, snap["integration"], _STATE)
        for name, value in snap["data"].items():
            target = getattr(data, name)
            if target.shape == value.shape:
                target[...] = value
        mw.__dict__.update({k: _realias(v, data) for k, v in snap["metaworld"].items()})
        for k, v in snap["view"].items():
            setattr(env._view, k, v)
        env._view._contacts = None
        env._tracker.stage = snap["stage"]
        env.__dict__.update(snap["env"])
        if snap.get("visual") is not None and getattr(env, "_visual", None) is not None:
            env._visual.set_state(snap["visual"])
    except Exception as exc:
        raise EnvCopyError(f"{env.task.env_id}: the saved state does not fit this env ({type(exc).__name__}: {exc})") from None
    got = _integration_state(model, data)
    if got.shape != snap["integration"].shape or not np.array_equal(got, snap["integration"], equal_nan=True):
        raise EnvCopyError(f"{env.task.env_id}: the restored MuJoCo state differs from the saved one")


def rebuild(cls: type, kwargs: dict[str, Any]) -> Any:
    """``cls(**kwargs)``: the pickle constructor of suite envs (the snapshot follows as state)."""
    return cls(**kwargs)


EPISODE_WRAPPERS = ("TimeLimit", "OrderEnforcing", "PassiveEnvChecker")
"""Gymnasium's wrappers that ``gym.make`` puts around a suite env: :func:`snapshot_episode` carries their
episode state (``TimeLimit``'s step count, the order and checker flags); any other wrapper is refused."""
_WRAPPER_SKIP = frozenset({"env", "_saved_kwargs", "_action_space", "_observation_space", "_metadata",
                           "_cached_spec", "_reward_range"})


def _layers(env: Any) -> list[Any]:
    layers = [env]
    while hasattr(layers[-1], "env") and not hasattr(layers[-1], "unwrapped_metaworld"):
        layers.append(layers[-1].env)
    bottom = layers[-1]
    if not hasattr(bottom, "unwrapped_metaworld"):
        raise EnvCopyError(f"{type(bottom).__name__} is not a suite env: snapshot_episode copies VLAPro envs only")
    stray = [type(w).__name__ for w in layers[:-1] if type(w).__name__ not in EPISODE_WRAPPERS]
    if stray:
        raise EnvCopyError(f"snapshot_episode copies the suite env under {list(EPISODE_WRAPPERS)} only; this stack also "
                           f"has {stray} (snapshot below them, or carry their state yourself)")
    return layers


def snapshot_episode(env: Any) -> dict[str, Any]:
    """The episode state of ``env`` (a suite env as ``gym.make`` returns it): :func:`snapshot` of the suite
    env plus each Gymnasium wrapper's own attributes (:data:`EPISODE_WRAPPERS`), for :func:`restore_episode`."""
    layers = _layers(env)
    wrappers = [(type(w).__name__, copy.deepcopy({k: v for k, v in vars(w).items() if k not in _WRAPPER_SKIP}))
                for w in layers[:-1]]
    return {"wrappers": wrappers, "env": snapshot(layers[-1])}


def restore_episode(env: Any, snap: dict[str, Any]) -> None:
    """Put :func:`snapshot_episode`'s ``snap`` into ``env``, made by ``gym.make`` with the same arguments
    (the same wrappers, in the same order; :class:`EnvCopyError` otherwise). ``env`` then steps exactly
    as the snapshotted episode did from the saved step (same observations, rewards, ends, step count)."""
    layers = _layers(env)
    names = [type(w).__name__ for w in layers[:-1]]
    if names != [n for n, _ in snap["wrappers"]]:
        raise EnvCopyError(f"the saved episode was under wrappers {[n for n, _ in snap['wrappers']]}, this env is under {names}")
    restore(layers[-1], snap["env"])
    for w, (_, attrs) in zip(layers[:-1], snap["wrappers"]):
        w.__dict__.update(copy.deepcopy(attrs))
