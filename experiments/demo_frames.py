"""The frames of recorded demonstrations, as the perception backbone sees them, with the simulator's labels.

:func:`record_demo_frames` replays every episode of each task's recorded dataset behind
:class:`~vlapro_envs.wrappers.perceived_state.PerceivedStateWrapper` (through
:func:`.demo_perceive.replay_episode`: ``reset(seed)``, the recorded actions, the physics checked
against the recording at every step) and keeps, for every step, the RGB-D frame the wrapper fed
the backbone (uint8 RGB and uint16 millimetre depth at the backbone's resolution and crop) with the
recording's labels: the object, goal and hand xyz and the gripper opening (which the replay check
holds equal to the simulator's). Episodes alternate clean and ``visual="randomized"`` frames
(:data:`.demo_perceive.TRAIN_VISUALS`), as the perceived demos do.

The dataset is in the frame format of :mod:`vlapro_envs.policies.frame_shards` (``index.json``,
``vlapro-frames/1``, and one ``shards/<task>-0000.safetensors`` per task, written atomically through
:mod:`vlapro_envs.storage`), so :func:`~vlapro_envs.policies.frame_shards.load_frames` reads it; its
rows are each episode's ``T + 1`` steps in the recording's episode order, with ``seed`` and ``step``
columns, and its index says ``"kind": "demo-frames"`` and where the demos came from. A rerun over
the same demos, visuals and camera keeps the finished shards; a folder of other settings is refused
(:class:`~.frames.FramesExistError`) unless ``overwrite``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlapro_envs.policies.perception import Perception

from .demo_errors import DemosArgumentError
from .demo_perceive import ReplayMismatchError

__all__ = ["record_demo_frames", "DEMO_FRAMES_KIND", "demo_frames_fingerprint"]

DEMO_FRAMES_KIND = "demo-frames"
"""``index.json``'s ``kind`` of a :func:`record_demo_frames` dataset."""


class _FrameTap(Perception):
    """The backbone, which also keeps each frame the wrapper asks it to read (the wrapper's own input)."""

    def __init__(self, model: Perception) -> None:
        super().__init__(model.config, model.net, model.log, model.info)
        self.frames: list[tuple[np.ndarray, np.ndarray]] = []

    def predict(self, rgb: Any, depth: Any = None, *, batch: int = 256) -> dict[str, np.ndarray]:
        self.frames.append((np.array(rgb[0], dtype=np.uint8), np.array(depth[0], dtype=np.uint16)))
        return super().predict(rgb, depth, batch=batch)


def _visual_name(v: str | None) -> str:
    return "clean" if v is None else str(v)


def demo_frames_fingerprint(source_meta: dict[str, Any], visuals: Sequence[str | None], camera: dict[str, Any]) -> str:
    """What a shard's frames depend on: the recording (its metadata's ``vlapro`` block), the visuals, the camera."""
    from vlapro_envs.storage import sha256_bytes

    blob = json.dumps({"recording": source_meta, "visual": [_visual_name(v) for v in visuals], "camera": camera},
                      sort_keys=True, default=str)
    return sha256_bytes(blob.encode())[:16]


def record_demo_frames(
    tasks: Sequence[str],
    source: str | Path,
    out: str | Path,
    *,
    perception: Any = "default",
    visual: Any = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write the frames of ``tasks``' recorded demos under ``source`` to the frame dataset ``out`` (module doc).

    ``perception``: the backbone whose camera, resolution and crop the frames have (``"default"``, a
    checkpoint folder or a loaded :class:`Perception`); ``visual``: per-episode visual conditions, cycled
    (``None``: :data:`.demo_perceive.TRAIN_VISUALS`). Returns ``out``.
    """
    import gymnasium as gym
    from safetensors.numpy import save

    from vlapro_envs.catalog import get_task
    from vlapro_envs.policies.frame_shards import DEPTH_SCALE, FRAMES_FORMAT, read_index
    from vlapro_envs.storage import atomic_write_bytes, atomic_write_text, dumps_json, path_lock, sha256_bytes
    from vlapro_envs.visual import resolve_visual
    from vlapro_envs.wrappers.perceived_state import PerceivedStateWrapper

    from .demo_load import load_demos
    from .demo_perceive import TRAIN_VISUALS, _visuals, backbone, replay_episode
    from .demo_record import MAX_EPISODE_STEPS
    from .frames import FramesExistError, _existing_shard
    from .minari_format import dataset_folder_metadata, dataset_id, resolve_root

    if isinstance(tasks, str) or not tasks or len(set(tasks)) != len(tasks):
        raise DemosArgumentError(f"tasks must be a non-empty list of distinct task names, got {tasks!r}")
    visuals = _visuals(TRAIN_VISUALS if visual is None else visual)
    model, name, digest = backbone(perception)
    camera = model.config.geometry.to_dict()
    src, out = resolve_root(source), Path(out)
    if out.exists() and not out.is_dir():
        raise FramesExistError(f"{out}: is a file, not a frame dataset folder; choose another out")
    specs = [get_task(t) for t in tasks]
    episodes = {s.name: load_demos(s.name, src) for s in specs}  # every source checked before any work
    metas = {s.name: dataset_folder_metadata(src / dataset_id(s.name))["vlapro"] for s in specs}
    config = {"source": "recorded demonstrations (vlapro_envs.experiments.demo_frames)",
              "tasks": [s.name for s in specs], "visual": [_visual_name(v) for v in visuals], "camera_name":
              model.info.get("camera_name", "corner2"), "perception": name, "perception_sha256": digest}
    if (out / "index.json").is_file() and not overwrite:
        old = read_index(out)
        if old.get("kind") != DEMO_FRAMES_KIND or old.get("camera") != camera or old["config"].get("visual") != config["visual"]:
            raise FramesExistError(f"{out}: holds a frame dataset of other settings; pass overwrite=True (--overwrite) "
                                   "to replace it, or choose another out")
    index: dict[str, Any] = {"format": FRAMES_FORMAT, "kind": DEMO_FRAMES_KIND, "config": config,
                             "visuals": {_visual_name(v): None if resolve_visual(v) is None else resolve_visual(v).to_dict()
                                         for v in visuals},
                             "modes": ["demo"], "depth_scale": DEPTH_SCALE, "camera": camera, "tasks": {}, "shards": []}
    total = sum(len(e) for e in episodes.values())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="demo frames", unit="ep", dynamic_ncols=True, file=sys.stderr)
    try:
        with path_lock(out, "a frame dataset"):
            (out / "shards").mkdir(parents=True, exist_ok=True)
            for spec in specs:
                eps = episodes[spec.name]
                rel = f"shards/{spec.name}-0000.safetensors"
                fingerprint = demo_frames_fingerprint(metas[spec.name], visuals, camera)
                done = None if overwrite else _existing_shard(out / rel, fingerprint)
                if done is None:
                    data = save(_task_frames(spec, eps, visuals, model, gym, PerceivedStateWrapper,
                                             replay_episode, MAX_EPISODE_STEPS, bar),
                                metadata={"vlapro": json.dumps({"format": FRAMES_FORMAT, "fingerprint": fingerprint,
                                                                "task": spec.name}, sort_keys=True)})
                    atomic_write_bytes(out / rel, data)
                    done = {"frames": sum(len(e) + 1 for e in eps), "sha256": sha256_bytes(data)}
                elif bar is not None:
                    bar.update(len(eps))
                index["shards"].append({"file": rel, "task": spec.name, "role": "train", "episodes": [0, len(eps)],
                                        "seeds": [int(e.seed) for e in eps], "fingerprint": fingerprint, **done})
                index["tasks"][spec.name] = {"split": spec.split, "role": "train",
                                             "procedural_states": [p.to_dict() if hasattr(p, "to_dict") else dict(p)
                                                                   for p in spec.procedural_states]}
            atomic_write_text(out / "index.json", dumps_json(index))
    finally:
        if bar is not None:
            bar.close()
    return out


def _task_frames(spec: Any, eps: list[Any], visuals: list[str | None], model: Perception, gym: Any, wrapper: Any,
                 replay: Any, max_steps: int, bar: Any) -> dict[str, np.ndarray]:
    """One task's shard: every episode replayed (clean / randomised cycled), each step's frame and labels."""
    tap = _FrameTap(model)
    envs: dict[Any, Any] = {}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("hand", "grip", "obj", "goal", "episode", "seed", "step",
                                                         "visual", "stage")}
    try:
        for i, ep in enumerate(eps):
            v = visuals[i % len(visuals)]
            if v not in envs:
                kw = {"max_episode_steps": max_steps} | ({"visual": v} if v is not None else {})
                envs[v] = wrapper(gym.make(spec.env_id, **kw), tap, privileged="zero")
            start = len(tap.frames)
            replay(envs[v], ep)
            n = len(ep.actions) + 1
            if len(tap.frames) - start != n:
                raise ReplayMismatchError(f"{spec.name!r} seed {ep.seed}: the wrapper read {len(tap.frames) - start} frames "
                                   f"for {n} steps")
            rec = np.asarray(ep.observations, dtype=np.float32)  # the replay check holds these equal to the simulator's
            cols["hand"].append(rec[:, 0:3])
            cols["grip"].append(rec[:, 3])
            cols["obj"].append(rec[:, 4:7])
            cols["goal"].append(rec[:, 36:39])
            cols["episode"].append(np.full(n, i, dtype=np.int32))
            cols["seed"].append(np.full(n, ep.seed, dtype=np.int64))
            cols["step"].append(np.arange(n, dtype=np.int16))
            cols["visual"].append(np.full(n, visuals.index(v), dtype=np.uint8))
            cols["stage"].append(np.asarray(ep.stages, dtype=np.int16))
            if bar is not None:
                bar.update(1)
    finally:
        for env in envs.values():
            env.close()
    out = {k: np.ascontiguousarray(np.concatenate(v)) for k, v in cols.items()}
    out["rgb"] = np.ascontiguousarray(np.stack([f[0] for f in tap.frames]))
    out["depth"] = np.ascontiguousarray(np.stack([f[1] for f in tap.frames]))
    return out
