"""The on-disk format of a labelled frame dataset (``vlapro frames``), and its reader.

A dataset is a folder: ``index.json`` (format :data:`FRAMES_FORMAT`) and ``shards/*.safetensors``.
Each shard holds the frames of some episodes of one task, as flat arrays of one row per frame
(:data:`LABELS`); the index names every shard with its task, role (``"train"`` or ``"test"``: the
test role holds the held-out tasks), frame count and sha256, and records the generator's config,
the visual conditions and arm-motion modes the ``visual`` / ``mode`` columns index, and each task's
procedural state sequence ``D_i`` (``procedural_states[stage]`` is a frame's procedural state).
A dataset written with ``segmentation=True`` also holds a ``segmentation`` column, one uint8
class id of :data:`SEGMENTATION_CLASSES` per pixel (its index records the table as
``segmentation_classes``); ``load_frames(..., require=("segmentation",))`` raises
:class:`FramesColumnError` on one without it.
No pickle anywhere: safetensors and strict JSON. The generator is
:mod:`vlapro_envs.experiments.frames`; :func:`load_frames` reads it back.

Example:
    >>> import tempfile
    >>> from vlapro_envs.experiments.frames import FramesConfig, generate_frames  # doctest: +SKIP
    >>> root = generate_frames(FramesConfig(tasks=("reach",), bimanual=False), tempfile.mkdtemp())  # doctest: +SKIP
    >>> load_frames(root, role="train")["rgb"].shape  # doctest: +SKIP
    (..., 64, 64, 3)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlapro_envs.errors import VLAProError, short_repr
from vlapro_envs.storage import read_bytes, read_json, sha256_bytes

__all__ = ["FRAMES_FORMAT", "LABELS", "ROLES", "DEPTH_SCALE", "SEGMENTATION_CLASSES", "depth_to_mm", "FramesFormatError",
           "FramesColumnError", "FramesNotFoundError", "read_index", "load_frames"]

FRAMES_FORMAT = "vlapro-frames/1"
ROLES = ("train", "test")
DEPTH_SCALE = 1000.0
"""``depth`` is stored as uint16 millimetres (clipped at 65.535 m): metres = value / DEPTH_SCALE."""


def depth_to_mm(depth: Any) -> np.ndarray:
    """Depth in metres (float, any shape) -> the stored uint16 millimetres (rounded, clipped at 65.535 m)."""
    return np.minimum(np.round(np.asarray(depth, dtype=np.float64) * DEPTH_SCALE), 65535).astype(np.uint16)


SEGMENTATION_CLASSES: dict[str, str] = {
    "scene": "nothing drawn, the floor, the table, the walls and what hangs under them",
    "arm": "a robot's links, its hand's subtree excepted",
    "gripper": "the subtree of a robot's hand body: the hand, its claws and pads",
    "object": "the body the obj label is read from, with the bodies welded under it (geoms and sites)",
    "object2": "the body the obj2 label is read from (tasks with a second object)",
    "goal": "the drawn goal: sites, and bodies fixed to the world, at the goal label (a goal site, a bin, a hoop)",
    "distractor": "visual randomisation's distractors (drawn only, not in the model)",
    "fixture": "every other task body: the rest of an articulated object (a drawer's case), walls on the table",
}
"""The ``segmentation`` column's classes: the value of a pixel is the class's position here
(``scene`` 0, ``arm`` 1, ``gripper`` 2, ``object`` 3, ``object2`` 4, ``goal`` 5, ``distractor`` 6, ``fixture`` 7)."""

LABELS: dict[str, str] = {
    "rgb": "uint8 (N, H, W, 3): the upright frame",
    "depth": "uint16 (N, H, W): depth along the camera axis in millimetres (only with depth=True)",
    "segmentation": "uint8 (N, H, W): the class of each pixel, an index into SEGMENTATION_CLASSES (only with segmentation=True)",
    "hand": "float32 (N, 3): the end effector's xyz in metres (obs[0:3], the hand body); the task's primary arm in the bimanual family",
    "grip": "float32 (N,): the gripper opening in [0, 1]",
    "obj": "float32 (N, 3): the task's object point (obs[4:7])",
    "obj_quat": "float32 (N, 4): the object's quaternion (obs[7:11])",
    "obj2": "float32 (N, 3): the second object point (obs[11:14]; 0 where the task has none)",
    "goal": "float32 (N, 3): the goal (obs[36:39])",
    "hand2": "float32 (N, 3): the other arm's hand (bimanual; 0 for one arm)",
    "grip2": "float32 (N,): the other arm's gripper opening (bimanual; 0 for one arm)",
    "arms": "uint8 (N,): 1 or 2",
    "contact": "uint8 (N,): 1 when a gripper geom touches a task object's geom",
    "stage": "int16 (N,): the stage index into the task's procedural_states (the annotation's)",
    "success": "uint8 (N,): the task's success at this frame",
    "episode": "int32 (N,): the episode's index among its task's episodes",
    "step": "int16 (N,): env steps since reset",
    "mode": "uint8 (N,): index into index.json's modes (how the arm moved)",
    "visual": "uint8 (N,): index into index.json's visuals (the visual condition drawn)",
}


class FramesFormatError(VLAProError, ValueError):
    """A frame dataset folder that is malformed, of another format, or corrupt (names the file and what is wrong)."""


class FramesColumnError(FramesFormatError):
    """A column asked of a frame dataset (``require=``) that it does not hold (names the column and how to write it)."""


class FramesNotFoundError(VLAProError, FileNotFoundError):
    """No frame dataset (``index.json``) at the given folder."""


def read_index(root: str | Path) -> dict[str, Any]:
    """The checked ``index.json`` of the dataset at ``root``."""
    root = Path(root)
    path = root / "index.json"
    if not path.is_file():
        raise FramesNotFoundError(f"{root}: no frame dataset here (no index.json); write one with `vlapro frames --out {root}`")
    index = read_json(path, "frame dataset index", error=FramesFormatError)
    if not isinstance(index, dict) or index.get("format") != FRAMES_FORMAT:
        got = index.get("format") if isinstance(index, dict) else index
        raise FramesFormatError(f"{path}: format is {short_repr(got)}, expected {FRAMES_FORMAT!r}")
    for key in ("shards", "tasks", "visuals", "modes", "config"):
        if key not in index:
            raise FramesFormatError(f"{path}: lacks {key!r} (a {FRAMES_FORMAT} index has shards, tasks, visuals, modes, config)")
    return index


def load_frames(root: str | Path, *, role: str | None = None, tasks: Sequence[str] | None = None,
                verify: bool = True, require: Sequence[str] = ()) -> dict[str, Any]:
    """Every frame of the shards of ``role`` (``"train"``, ``"test"``, or ``None``: both) and ``tasks``.

    Returns the :data:`LABELS` arrays the dataset holds (``depth`` and ``segmentation`` where it was
    written with them) concatenated over shards, plus ``task`` (int32 (N,), index into
    ``task_names``), ``task_names`` (list) and ``index`` (the whole index). ``verify`` checks each
    shard's bytes against the sha256 in the index first. ``require`` names columns that must be
    there (``("segmentation",)``): one the dataset lacks raises :class:`FramesColumnError` before any
    shard is read.
    """
    from safetensors.numpy import load

    if role is not None and role not in ROLES:
        raise FramesFormatError(f"role must be None or one of {list(ROLES)}, got {role!r}")
    root = Path(root)
    index = read_index(root)
    names = list(index["tasks"])
    if tasks is not None:
        unknown = sorted(set(tasks) - set(names))
        if unknown:
            raise FramesFormatError(f"{root}: tasks {unknown} are not in this dataset (it holds {names})")
    held = list(index.get("labels") or ())
    for column in require:
        if column not in LABELS:
            raise FramesColumnError(f"require: {column!r} is not a frame column (one of {list(LABELS)})")
        if column not in held:
            flag = {"depth": " (it was written with --no-depth)",
                    "segmentation": "; write one with `vlapro frames --segmentation` (FramesConfig(segmentation=True))"}
            raise FramesColumnError(f"{root}: this frame dataset holds no {column!r} column{flag.get(column, '')}")
    parts: list[dict[str, np.ndarray]] = []
    for shard in index["shards"]:
        if (role is not None and shard["role"] != role) or (tasks is not None and shard["task"] not in tasks):
            continue
        path = root / shard["file"]
        data = read_bytes(path, "frame shard", error=FramesFormatError)
        if verify and sha256_bytes(data) != shard["sha256"]:
            raise FramesFormatError(f"{path}: sha256 differs from the one index.json records (corrupt or edited)")
        try:
            arrays = load(data)
        except Exception as exc:  # safetensors raises its own error types for bad headers
            raise FramesFormatError(f"{path}: not a readable safetensors file ({short_repr(exc)})") from None
        missing = [c for c in require if c not in arrays]
        if missing:
            raise FramesFormatError(f"{path}: lacks the columns {missing} that index.json lists")
        arrays["task"] = np.full(len(arrays["rgb"]), names.index(shard["task"]), dtype=np.int32)
        parts.append(arrays)
    if not parts:
        raise FramesFormatError(f"{root}: no shard has role {role!r} and tasks {short_repr(tasks)}")
    keys = set(parts[0])
    out: dict[str, Any] = {k: np.concatenate([p[k] for p in parts]) for k in sorted(keys)}
    out["task_names"] = names
    out["index"] = index
    return out
