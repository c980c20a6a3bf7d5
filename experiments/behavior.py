"""BehaviorVLA on the suite: demonstrations -> stage 1 (VBE) -> prototype bank -> stage 2 -> rollouts.

The top floor for BehaviorVLA (it imports ``vlapro_envs.policies``, ``vlapro_envs.memory`` and the suite), as
:mod:`vlapro_envs.experiments.pipeline` is for VLA-Pro. :func:`build_behavior` trains one stage-1 VBE per
training seed and, on it, every requested ablation of the paper's table 3
(:data:`vlapro_envs.policies.behavior_config.ABLATIONS`); the engine's ``behaviorvla`` method
kind (:func:`build_behavior_method`) runs a saved model's
:class:`vlapro_envs.policies.behavior_policy.BehaviorVLAPolicy` over a job's episodes (one batched
policy call per step); :func:`rollout_success` is a one-job shortcut; :func:`wandering_frames` records labelled frames
with the hand away from the objects, and :func:`expert_frames` the scripted experts' own, for a frame encoder's
pretraining (in any scene look).

The default task set (:data:`BEHAVIOR_SEEN`) is the pick-place / push family with its
marker-relative variants (the same 8 seen tasks as VLA-Pro's quick pipeline), so both methods
are measured on the same demonstrations; :data:`BEHAVIOR_UNSEEN` are the family's 4 biased
unseen tasks. :data:`BEHAVIOR_BANKS` names the training banks a build can take:
``relational`` (those 8) and ``wide`` (:data:`BEHAVIOR_SEEN_WIDE`, 21 tasks, the paper's 20-40),
resolved and checked by :func:`training_tasks`.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import VLAProError
from vlapro_envs.tracks import task_set

__all__ = [
    "BEHAVIOR_SEEN",
    "BEHAVIOR_UNSEEN",
    "BEHAVIOR_SEEN_WIDE",
    "BEHAVIOR_BANKS",
    "training_tasks",
    "BehaviorBuildError",
    "load_training_demos",
    "demos_observation",
    "build_behavior",
    "rollout_success",
    "wandering_frames",
    "expert_frames",
    "build_behavior_method",
    "BehaviorController",
    "MEMORY_MODES",
]

BEHAVIOR_SEEN = task_set("relational-seen")
"""The default bank: ``data/tracks.json``'s ``relational-seen`` set (VLA-Pro's quick seen tasks)."""
BEHAVIOR_UNSEEN = task_set("relational-unseen")
"""The family's 4 biased unseen tasks: the ``relational-unseen`` set."""
BEHAVIOR_SEEN_WIDE = task_set("wide-seen")
"""A bank of 21 training tasks (the ``wide-seen`` set): :data:`BEHAVIOR_SEEN` plus every seen and pretraining
task of the suite's ``pick_place``, ``push`` and ``reach`` families (``vlapro_envs.catalog.list_families``), none
of :data:`BEHAVIOR_UNSEEN`: more goals and objects for the readers of ``z_proto`` to generalise from."""
BEHAVIOR_BANKS = {"relational": BEHAVIOR_SEEN, "wide": BEHAVIOR_SEEN_WIDE}
"""Named training banks (:func:`training_tasks`)."""
MEMORY_MODES = ("add", "replace")
"""How a behaviorvla job's ``memory_demos`` enter the bank: beside the training rows, or alone (an oracle of retrieval)."""


class BehaviorBuildError(VLAProError, ValueError):
    """A BehaviorVLA build or rollout argument that cannot be used (the message says what is allowed)."""


def training_tasks(spec: str | Sequence[str], *, must_include: Sequence[str] = (),
                   allow_unseen: bool = False) -> tuple[str, ...]:
    """The training tasks a bank name (:data:`BEHAVIOR_BANKS`) or a comma list / sequence of task names means.

    A sequence of one bank name means that bank. Raises :class:`BehaviorBuildError` for an unknown
    bank or task, a repeated task, one of :data:`BEHAVIOR_UNSEEN` (they would no longer be unseen;
    ``allow_unseen=True`` admits them, for a build that is evaluated on its own training tasks), or
    a task of ``must_include`` (the seen tasks an evaluation reads) that is missing.
    """
    from ..catalog import UnknownTaskError, get_task

    names = tuple(t.strip() for t in spec.split(",") if t.strip()) if isinstance(spec, str) else tuple(spec)
    if len(names) == 1 and names[0] in BEHAVIOR_BANKS:  # one bank name, as a string or a CLI list
        names = BEHAVIOR_BANKS[names[0]]
    if not names:
        raise BehaviorBuildError(f"training tasks {spec!r}: give a bank ({', '.join(BEHAVIOR_BANKS)}) or task names")
    out = []
    for t in names:
        try:
            out.append(get_task(t).name)
        except UnknownTaskError as e:
            raise BehaviorBuildError(f"training tasks: {e} (or give a bank: {', '.join(BEHAVIOR_BANKS)})") from None
    twice = sorted({t for t in out if out.count(t) > 1})
    unseen = [] if allow_unseen else [t for t in out if t in BEHAVIOR_UNSEEN]
    missing = [t for t in must_include if t not in out]
    if twice:
        raise BehaviorBuildError(f"training tasks name {', '.join(twice)} more than once")
    if unseen:
        raise BehaviorBuildError(f"training tasks {', '.join(unseen)} are the unseen tasks ({', '.join(BEHAVIOR_UNSEEN)}); "
                                 "train on other tasks")
    if missing:
        raise BehaviorBuildError(f"training tasks lack {', '.join(missing)}, which the evaluation reads as seen tasks")
    return tuple(out)


def load_training_demos(tasks: Sequence[str], root: str | Path, episodes: int, *, seed: int = 0,
                        pixels: bool = False, frame_size: int | None = None, camera: str | None = None,
                        perceived: bool = False, progress: bool = True) -> list[Any]:
    """The tasks' expert demonstrations under ``root`` (recorded first where missing), ``episodes`` each.

    ``pixels``: record missing datasets with frames (``frame_size`` square, default 224; from
    ``camera``, default the env's) and refuse state-only ones, or ones whose frames are of another
    size or from another camera.

    ``perceived``: the demos must be perceived ones with nothing privileged
    (:func:`vlapro_envs.experiments.demo_perceive.perceive_demos` with ``privileged="zero"``): a missing
    dataset is refused instead of recorded (a recording would hold the simulator's state), and so is one
    that observes anything else (:func:`demos_observation`).
    """
    from ..catalog import get_task
    from ..rendering import DEFAULT_CAMERA
    from .demos import DEFAULT_FRAME_SIZE, dataset_path, load_demos, record_demos, recording_camera

    if perceived and pixels:
        raise BehaviorBuildError("perceived demos hold the perceived state, not frames: pixels=True cannot read them")
    if perceived:  # every dataset there and perceived the same way, before any is read
        demos_observation([get_task(t).name for t in tasks], root, perceived=True)
    out = []
    for t in tasks:
        name = get_task(t).name
        if not (dataset_path(name, root) / "data" / "metadata.json").is_file():
            record_demos(name, n_episodes=episodes, root=root, seed=seed, pixels=pixels, progress=progress,
                         frame_size=frame_size if pixels else None, camera=camera if pixels else None)
        eps = load_demos(name, root=root)
        if pixels and not isinstance(eps[0].observations, Mapping):
            raise BehaviorBuildError(f"{dataset_path(name, root)} has no frames; a pixel VBE needs demos recorded with "
                                     f"pixels (`vlapro demos --tasks {name} --pixels --overwrite`)")
        if pixels:
            side = DEFAULT_FRAME_SIZE if frame_size is None else int(frame_size)
            got = tuple(eps[0].observations["pixels"].shape[1:3])
            if got != (side, side):
                raise BehaviorBuildError(f"{dataset_path(name, root)} holds {got[0]}x{got[1]} frames, {side}x{side} were "
                                         f"asked for; record them with `vlapro demos --tasks {name} --pixels "
                                         f"--frame-size {side} --overwrite` or ask for frame_size={got[0]}")
        if pixels:
            got_cam, want_cam = recording_camera(name, root), camera or DEFAULT_CAMERA
            if got_cam != want_cam:
                raise BehaviorBuildError(f"{dataset_path(name, root)} holds frames from camera {got_cam!r}, {want_cam!r} "
                                         f"was asked for; record them with `vlapro demos --tasks {name} --pixels "
                                         f"--camera {want_cam} --overwrite` or use another demos root")
        if len(eps) < episodes:
            raise BehaviorBuildError(f"{dataset_path(name, root)} holds {len(eps)} episodes, {episodes} were asked "
                                     f"for; record more with `vlapro demos --tasks {name} --episodes {episodes} "
                                     f"--overwrite`")
        out.extend(eps[:episodes])
    return out


def demos_observation(tasks: Sequence[str], root: str | Path, *, perceived: bool = False) -> dict[str, Any] | None:
    """:func:`vlapro_envs.experiments.demo_perceive.demos_observation`, its refusals as :class:`BehaviorBuildError`."""
    from .demo_perceive import ObservationError
    from .demo_perceive import demos_observation as observed

    try:
        return observed(tasks, root, perceived=perceived)
    except ObservationError as exc:
        raise BehaviorBuildError(str(exc)) from None


def build_behavior(demos: Sequence[Any], out: str | Path, *, seed: int, embed: Any,
                   stage1: Any = None, configs: Mapping[str, Any] | None = None,
                   progress: bool = True, stage1_from: str | Path | None = None,
                   pretrain_frames: tuple[Any, Any] | None = None,
                   frame_encoder: str | Path | None = None, vbe_encoder: bool = False) -> dict[str, Any]:
    """Train stage 1 and every configuration in ``configs`` (name -> BehaviorVLAConfig) for one seed.

    Writes ``<out>/<name>/`` checkpoints (:func:`vlapro_envs.policies.behavior_vla.save_behavior_vla`) and
    returns ``{"models": {name: BehaviorVLA}, "stage1": Stage1Result, "bank": PrototypeBank,
    "seconds": {...}}``. ``configs`` default: the four rows of table 3 at the config defaults.
    Without a configuration that uses the VBE no stage 1 is trained (``"stage1"`` and ``"bank"`` are None).

    ``stage1_from``: a saved model folder with a VBE from an earlier build (e.g. ``<out>/behaviorvla``);
    its stage 1 and prototype bank are reused instead of trained, so more configurations (the mask
    sweep, a detached prior) share the table's VBE; ``stage1`` is then ignored.

    ``pretrain_frames``: extra labelled ``(frames, states)`` for the configurations that pretrain
    their frame encoder (``flow_image_pretrain``), e.g. :func:`wandering_frames`.

    ``frame_encoder``: a :func:`build_frame_encoder` folder; the configurations that pretrain their
    frame encoder get a copy of it instead (:class:`~vlapro_envs.policies.frame_encoder.PretrainedFrameEncoder`),
    so they all read frames through one encoder; ``pretrain_frames`` must then be None.
    ``vbe_encoder=True`` also starts the pixel VBE's vision stream from that encoder
    (:func:`~vlapro_envs.policies.stage1.train_stage1` ``vision_init``, trained at the stage-1
    config's ``vision_lr``): the paper's VBE reads frames through a pretrained encoder too.
    """
    from vlapro_envs.memory.prototypes import PrototypeConfig
    from vlapro_envs.policies.behavior_data import BehaviorSequences
    from vlapro_envs.policies.behavior_config import ABLATIONS, BehaviorVLAConfig
    from vlapro_envs.policies.behavior_vla import BehaviorVLA, build_prototype_bank, save_behavior_vla
    from vlapro_envs.policies.frame_encoder import load_frame_encoder
    from vlapro_envs.policies.stage2 import train_stage2
    from vlapro_envs.policies.stage1 import Stage1Config, train_stage1

    if frame_encoder is not None and pretrain_frames is not None:
        raise BehaviorBuildError("frame_encoder is an encoder pretrained already (with its own frames); "
                                 "pretrain_frames must be None with it")
    shared = None if frame_encoder is None else load_frame_encoder(frame_encoder)
    if vbe_encoder and (shared is None or stage1_from is not None):
        raise BehaviorBuildError("vbe_encoder=True starts the VBE being trained here from the shared encoder: give "
                                 "frame_encoder=<folder> and no stage1_from")

    s1cfg = replace(stage1 or Stage1Config(), seed=seed, progress=progress)
    if configs is None:
        configs = {name: BehaviorVLAConfig(use_vbe=v, use_pbd=p) for name, (v, p) in ABLATIONS.items()}
    source = None
    if stage1_from is not None:
        from vlapro_envs.policies.behavior_vla import load_behavior_vla

        source = load_behavior_vla(stage1_from)
        if source.stage1 is None:
            raise BehaviorBuildError(f"stage1_from={stage1_from} is a model without a VBE; give a folder of a "
                                     f"configuration with use_vbe=True (e.g. <build>/behaviorvla)")
    vision = (source.stage1.model.config.vbe.vision if source is not None else s1cfg.vbe.vision)
    pixels = vision == "pixels" or any(getattr(c, "flow_obs", "state") != "state" for c in configs.values())
    frame_skip = source.stage1.frame_skip if source is not None else s1cfg.frame_skip
    data = BehaviorSequences(demos, frame_skip=frame_skip, pixels=pixels)
    out = Path(out)
    secs: dict[str, float] = {}
    t0 = time.perf_counter()
    needs_vbe = any(c.use_vbe for c in configs.values())  # the flow and flow+pbd rows need no stage 1
    init = shared.encoder_state() if vbe_encoder else None
    s1 = source.stage1 if source is not None else train_stage1(data, embed, s1cfg, init) if needs_vbe else None
    secs["stage1"] = time.perf_counter() - t0
    bank = None if source is None else source.bank
    models = {}
    for name, cfg in configs.items():
        cfg = replace(cfg, seed=seed, progress=progress)
        if cfg.use_vbe and bank is None:
            bank = build_prototype_bank(s1, data, embed, PrototypeConfig(K=cfg.K, kappa=cfg.kappa))
        t0 = time.perf_counter()
        model = BehaviorVLA(cfg, obs_dim=data.obs_dim, action_dim=data.action_dim,
                            instruction_dim=s1cfg.instruction_dim, pooled=data.pooled,
                            stage1=s1 if cfg.use_vbe else None, bank=bank if cfg.use_vbe else None)
        pre = cfg.flow_image_pretrain > 0
        train_stage2(model, data, embed, pretrain_frames=pretrain_frames if pre else None,
                     frame_encoder=shared if pre else None)
        secs[name] = time.perf_counter() - t0
        save_behavior_vla(model, out / name)
        models[name] = model
    return {"models": models, "stage1": s1, "bank": bank, "data": data, "seconds": secs}


def build_frame_encoder(demos: Sequence[Any], out: str | Path, config: Any, *, seed: int, embed: Any,
                        stage1: Any = None, pretrain_frames: tuple[Any, Any] | None = None) -> Any:
    """Pretrain one flow frame encoder for several table rows; writes ``out`` and returns it.

    ``config``: a :class:`~vlapro_envs.policies.behavior_config.BehaviorVLAConfig` with a frame-reading
    flow and ``flow_image_pretrain`` > 0. The encoder is pretrained as the plain ``flow`` row's
    (``use_vbe=False, use_pbd=False`` at ``seed``), on the demos' frames plus ``pretrain_frames``
    (:func:`wandering_frames`), and saved by
    :func:`~vlapro_envs.policies.frame_encoder.save_frame_encoder`; :func:`build_behavior`
    ``(frame_encoder=out)`` gives every pretraining row a copy. ``stage1``: the
    :class:`~vlapro_envs.policies.stage1.Stage1Config` the rows are built with (its frame skip and
    instruction width; default the config's defaults), as :func:`build_behavior` takes it.
    """
    from dataclasses import replace

    from vlapro_envs.policies.behavior_data import BehaviorSequences
    from vlapro_envs.policies.behavior_vla import BehaviorVLA
    from vlapro_envs.policies.stage2 import pretrain_shared_frame_encoder
    from vlapro_envs.policies.frame_encoder import save_frame_encoder
    from vlapro_envs.policies.stage1 import Stage1Config

    s1cfg = stage1 or Stage1Config()
    cfg = replace(config, use_vbe=False, use_pbd=False, prior_scale_max=None, seed=seed, progress=False)
    data = BehaviorSequences(demos, frame_skip=s1cfg.frame_skip, pixels=True)
    model = BehaviorVLA(cfg, obs_dim=data.obs_dim, action_dim=data.action_dim, instruction_dim=s1cfg.instruction_dim,
                        pooled=data.pooled)
    enc = pretrain_shared_frame_encoder(model, data, embed, pretrain_frames=pretrain_frames)
    save_frame_encoder(enc, out)
    return enc


def _frame_env(task: str, frame_size: int, camera: str | None, visual: Any, max_steps: int) -> Any:
    """A state env of ``task`` whose ``render()`` gives its square ``frame_size`` frame (``camera``, look ``visual``):
    the frame ``obs_mode="state+pixels"`` would observe, drawn only for the steps a caller keeps."""
    import gymnasium as gym

    from ..catalog import get_task

    kw: dict[str, Any] = {"camera_name": camera} if camera is not None else {}
    if visual is not None:
        kw["visual"] = visual
    return gym.make(get_task(task).env_id, render_mode="rgb_array", height=frame_size, width=frame_size,
                    max_episode_steps=max_steps, **kw)


def wandering_frames(tasks: Sequence[str], episodes: int, *, frame_size: int, camera: str | None = None,
                     seed: int = 5000, waypoints: int = 2, steps: int = 30, visual: Any = None,
                     progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Labelled frames where the hand is away from the objects: ``(frames (N, H, W, 3) uint8, states (N, 39))``.

    Per task, ``episodes`` episodes from ``reset(seed=seed + i)``: the hand is driven to
    ``waypoints`` points drawn uniformly in the workspace (a proportional controller, gripper
    open), ``steps`` env steps each; every frame and its state are kept. In expert demos the hand
    is at the object most of the time, so a frame readout trained on them alone can follow the
    hand; these frames show the scene's objects where the hand is not
    (:func:`vlapro_envs.policies.frame_encoder.pretrain_frame_encoder`'s ``extra``). The default
    first seed, 5000, keeps them apart from the demos' seeds (0, ...) and the benchmarks' episodes
    (1000, ...). ``visual`` is the scenes' look (``gym.make(visual=...)``, e.g. ``"randomized"``;
    default clean): each episode's scene is drawn from its reset seed, so 5000, ... are looks the
    benchmarks' episodes never show. Seeded: the same arguments give the same frames.
    """
    from tqdm.auto import tqdm

    from ..experts import _action, _toward  # the scripted experts' proportional move

    lo, hi = np.array([-0.3, 0.45, 0.05]), np.array([0.3, 0.85, 0.3])  # the hand's reach over the table
    rng = np.random.default_rng(seed)
    frames, states = [], []
    for task in tqdm(tasks, desc="wandering frames", disable=not progress):
        env = _frame_env(task, frame_size, camera, visual, waypoints * steps + 1)
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            frames.append(env.render())
            states.append(obs)
            for _ in range(waypoints):
                goal = rng.uniform(lo, hi)
                for _ in range(steps):
                    a = _action(_toward(obs[:3], goal, p=10.0), -1.0).astype(np.float32)  # gripper open
                    obs = env.step(a)[0]
                    frames.append(env.render())
                    states.append(obs)
        env.close()
    return np.stack(frames), np.stack(states).astype(np.float32)


def expert_frames(tasks: Sequence[str], episodes: int, *, frame_size: int, camera: str | None = None,
                  seed: int = 6000, every: int = 1, max_steps: int = 200, visual: Any = None,
                  progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Labelled frames of the scripted experts at work: ``(frames (N, H, W, 3) uint8, states (N, 39))``.

    Per task, ``episodes`` expert episodes from ``reset(seed=seed + i)`` of at most ``max_steps``
    steps; every ``every``-th step's frame and state are kept (the first is the reset's). Beside
    :func:`wandering_frames` (the hand away from the objects) these show the hand at the object and
    the object carried, which is what a policy's frames show. ``visual``: the scenes' look
    (``gym.make(visual=...)``), drawn from each episode's seed; since a look changes no physics, the
    states are those of the clean scene with the same seed. The default first seed, 6000, keeps them
    apart from the demos' seeds (0, ...), the benchmarks' episodes (1000, ...) and
    :func:`wandering_frames`' (5000, ...). Seeded: the same arguments give the same frames.
    """
    from tqdm.auto import tqdm

    from ..experts import make_expert

    for name, v in (("episodes", episodes), ("every", every), ("max_steps", max_steps)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise BehaviorBuildError(f"expert_frames: {name} must be an int >= 1, got {v!r}")
    frames, states = [], []
    for task in tqdm(tasks, desc="expert frames", disable=not progress):
        env = _frame_env(task, frame_size, camera, visual, max_steps)
        for i in range(episodes):
            expert = make_expert(task)
            obs, _ = env.reset(seed=seed + i)
            for t in range(max_steps):
                if t % every == 0:
                    frames.append(env.render())
                    states.append(obs)
                obs, _, term, trunc, _ = env.step(expert(obs))
                if term or trunc:
                    break
        env.close()
    return np.stack(frames), np.stack(states).astype(np.float32)


class BehaviorController:
    """A :class:`vlapro_envs.policies.behavior_policy.BehaviorVLAPolicy` over a job's episodes: one batched call per step.

    The instruction is each env's own paraphrase (``info["instruction"]``); the flow noise of an
    episode is seeded by its env seed, so a seed gives the same episode in any batch. A model
    whose VBE or flow reads pixels runs on ``obs_mode="state+pixels"`` envs at its training frame size.
    The prior's phase step reads the action the policy executed (eq. 7).
    """

    def __init__(self, policy: Any, seeds: Sequence[int], pixels: bool) -> None:
        self.policy, self.seeds, self.pixels = policy, list(seeds), pixels

    def reset(self, obs: Any, infos: Sequence[Mapping[str, Any]]) -> None:
        state = obs["state"] if self.pixels else obs
        self.policy.reset(np.asarray(state), [str(i["instruction"]) for i in infos], seeds=self.seeds,
                          tasks=[i.get("task") for i in infos],  # "task" normalisation reads the episode's task
                          pixels=np.asarray(obs["pixels"]) if self.pixels else None)  # O_0's frame: pixel-VBE retrieval, frame context

    def act(self, obs: Any, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray:
        state = np.asarray(obs["state"] if self.pixels else obs)
        return self.policy.act(state, np.asarray(obs["pixels"])) if self.pixels else self.policy.act(state)

    def extra(self, i: int, info: Mapping[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        online = self.policy.online
        if online.retrieved and online.retrieved[i]:  # the tasks of the prototypes eq. 6 fused, best first
            out["retrieved"] = list(online.retrieved[i])
        seen = info.get("perceived_state")  # PerceivedStateWrapper (option positions_from)
        if seen is not None:
            out.update({"perceived_slots": list(seen["slots"]),
                        "perceived_mean_abs_error": [float(x) for x in seen["mean_abs_error"]]})
        return out


def _model_and_encoder(job: Any, cache: dict, missing_run: str) -> tuple[Any, Any]:
    """The BehaviorVLA model at ``job.run`` and the instruction encoder of option ``embedder``, once per worker."""
    from .embedders import resolve_embedder

    if job.run is None:
        raise BehaviorBuildError(missing_run)
    model = _cached_model(cache, job.run)
    ekey = ("instruction-encoder", job.option("embedder", "minilm"))
    if ekey not in cache:
        from vlapro_envs.policies.base import InstructionEncoder

        cache[ekey] = InstructionEncoder(resolve_embedder(ekey[1]))
    return model, cache[ekey]


def _cached_model(cache: dict, run: str) -> Any:
    """The BehaviorVLA model saved at ``run``, loaded once per worker."""
    from vlapro_envs.policies.behavior_vla import load_behavior_vla

    key = ("behaviorvla", str(run))
    if key not in cache:
        cache[key] = load_behavior_vla(run)
    return cache[key]


def _model_with_memory(job: Any, cache: dict, model: Any, encoder: Any, n: Any) -> Any:
    """The job's model with ``n`` of ``job.task``'s demonstrations (under option ``memory_root``) in its bank,
    beside its training rows or alone (param ``memory``, :data:`MEMORY_MODES`)."""
    from vlapro_envs.policies.behavior_vla import with_memory

    from ..catalog import get_task
    from .demos import dataset_path, load_demos

    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise BehaviorBuildError(f"param memory_demos must be an int >= 0, got {n!r}")
    mode = job.method.param("memory", "add")
    if mode not in MEMORY_MODES:
        raise BehaviorBuildError(f"param memory must be one of {MEMORY_MODES}, got {mode!r}")
    if n == 0:
        raise BehaviorBuildError(f"param memory={mode!r} needs param memory_demos >= 1")
    if not model.config.use_vbe:
        raise BehaviorBuildError(f"param memory_demos={n}: the model at {job.run} ({model.config.name}) has no "
                                 f"prototype bank; only models with the VBE retrieve")
    root, name = job.option("memory_root"), get_task(job.task).name
    if root is None:
        raise BehaviorBuildError(f"param memory_demos={n} needs option memory_root, a demos root holding {name}'s "
                                 f"demonstrations (`vlapro demos --tasks {name} --episodes {n} --seed 500 --root R`)")
    key = ("memory-model", str(job.run), name, n, mode, str(root))
    if key not in cache:
        if not (dataset_path(name, root) / "data" / "metadata.json").is_file():
            raise BehaviorBuildError(f"option memory_root={root}: no dataset of {name} there; record one with "
                                     f"`vlapro demos --tasks {name} --episodes {n} --seed 500 --root {root}`")
        eps = load_demos(name, root=root)
        if len(eps) < n:
            raise BehaviorBuildError(f"{dataset_path(name, root)} holds {len(eps)} episodes, memory_demos={n} were "
                                     f"asked for")
        cache[key] = with_memory(model, eps[:n], encoder, replace=mode == "replace")
    return cache[key]


def _perceived_wrap(job: Any, cache: dict, model: Any, reader: Any, slots: tuple[int, ...] | None
                    ) -> tuple[Any, tuple[Any, ...]]:
    """``(wrap, identity)`` of a behaviorvla job's perceived-state wrapper (:func:`build_behavior_method`): the
    ``positions_from`` model's readout, or the ``perception`` option's backbone; ``(None, (None,))`` for neither."""
    which = job.option("perception")
    if reader is not None:
        if which:
            raise BehaviorBuildError(f"options positions_from and perception={which!r} both replace the state's "
                                     f"object and goal: give one")
        from vlapro_envs.wrappers import PerceivedStateWrapper

        return (lambda env: PerceivedStateWrapper(env, reader, slots)), ("positions_from", str(job.option("positions_from")),
                                                                         slots)
    if not which:
        if job.option("privileged") is not None:
            raise BehaviorBuildError("option privileged is the perceived-state wrapper's: it needs option perception")
        return None, (None,)
    if model.needs_pixels:
        raise BehaviorBuildError(f"option perception={which!r} feeds a state model the perceived state; the model at "
                                 f"{job.run} reads frames itself")
    from .methods import perceived_state_wrap

    return perceived_state_wrap(job, cache), ("perception", str(which), str(job.option("privileged", "keep")))


def build_behavior_method(job: Any, cache: dict) -> tuple[BehaviorController, Any]:
    """Engine method kind ``behaviorvla``: the model saved at ``job.run`` (a config folder of
    :func:`build_behavior`), guidance ``params["guidance"]`` (lambda; default the config's), ``params["K"]``
    prototypes retrieved (default the config's; ignored without a VBE),
    ``params["memory_demos"]`` (default 0) how many of the evaluated task's own demonstrations, read from
    the demos root given as option ``memory_root``, join the prototype bank
    (:func:`~vlapro_envs.policies.behavior_vla.with_memory`; a VBE model only), ``params["memory"]`` how
    (:data:`MEMORY_MODES`: ``"add"``, the default, beside the training rows; ``"replace"``, alone: an oracle of
    retrieval).

    Job option ``positions_from`` (a model folder whose flow was trained with a frame readout,
    ``flow_image_pretrain`` > 0): a state model then acts on the state with the readout's
    slots read from the frame (:class:`~wrappers.PerceivedStateWrapper`), the envs rendering at
    that model's frame size; option ``positions_slots`` (a subset of its readout's slots) replaces
    only those. Each record's ``extra`` then holds the readings' mean absolute error per slot.

    Job option ``perception`` (``"default"``, the shipped backbone, or a backbone folder;
    :func:`~vlapro_envs.experiments.methods.perceived_state_wrap`, as VLA-Pro's jobs take it) with option
    ``privileged`` (``"zero"`` for a model trained on perceived demos:
    :func:`~vlapro_envs.experiments.behavior_cells.perceived_options` gives both): a state
    model then acts on ``PerceivedStateWrapper(env, backbone, privileged=...)``'s observation, the object and
    goal read from each RGB-D frame, so its flow, its VBE and the VBE's retrieval query at ``reset``
    (:meth:`~vlapro_envs.policies.online_prior.OnlinePrior.begin`) read the perceived state, never the
    simulator's object or goal. Records' ``extra`` hold the readings' mean absolute error per slot too."""
    from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy

    from ..catalog import get_task

    model, encoder = _model_and_encoder(job, cache, "a behaviorvla job needs run=<model folder>")
    guidance = job.method.param("guidance")
    K = job.method.param("K") if model.config.use_vbe else None
    if job.method.param("phase_action") is not None:
        raise BehaviorBuildError("param phase_action is no longer taken: the phase step (eq. 7) reads the action the "
                                 "policy executed; the expert/none diagnostic is a study (benchmarks/studies/)")
    memory = job.method.param("memory_demos", 0)
    if memory or job.method.param("memory") is not None:
        model = _model_with_memory(job, cache, model, encoder, memory)
    policy = BehaviorVLAPolicy(model, encoder, guidance=guidance, K=K,
                               **({"phase_engine": job.option("phase_engine")} if job.option("phase_engine") else {}))
    shape = None
    if model.needs_pixels:  # the VBE's vision stream or the flow (BehaviorVLAConfig.flow_obs) reads frames
        shape = model.image_shape or (224, 224)
    reader, source = None, job.option("positions_from")
    if source is not None:
        if model.needs_pixels:
            raise BehaviorBuildError(f"option positions_from={source!r} feeds a state model; the model at {job.run} "
                                     f"reads frames itself")
        reader = _cached_model(cache, source)
        if not reader.has_frame_readout:
            raise BehaviorBuildError(f"option positions_from={source!r}: that model keeps no frame readout (train it "
                                     f"with flow_image_pretrain > 0)")
    slots = job.option("positions_slots")
    slots = None if slots is None else tuple(int(x) for x in slots)
    if slots is not None and reader is None:
        raise BehaviorBuildError("option positions_slots needs option positions_from (the model whose readout reads them)")
    wrap, wrap_id = _perceived_wrap(job, cache, model, reader, slots)
    frames = shape or (reader.image_shape if reader is not None else None)
    kw = {} if frames is None else {"obs_mode": "state+pixels", "height": int(frames[0]), "width": int(frames[1])}
    kw.update(dict(job.env_kwargs))
    env_id = get_task(job.task).env_id
    from .engine import pooled_env

    def make(i: int) -> Any:
        base = pooled_env(cache, env_id, i, max_steps=job.max_steps, sensor=wrap_id[0] == "perception", **kw)
        if wrap is None:
            return base
        wkey = ("perceived-env", wrap_id, env_id, job.max_steps, tuple(sorted(kw.items())), i)
        if wkey not in cache or cache[wkey].env is not base:  # the pool may have remade its env
            cache[wkey] = wrap(base)
        return cache[wkey]

    make.pooled = True
    return BehaviorController(policy, job.seeds, shape is not None), make


class ResidualController:
    """A residual correction (:class:`vlapro_envs.policies.residual.ResidualCorrection`) over a job's episodes.

    Each env is ``PhasePriorWrapper(residual=True, flat=True)`` around the suite env, so it executes
    ``clip(lambda * mu_t + a)``; ``a`` is the correction's deterministic action for the whole batch in
    one call, or zero without a correction (the prior alone).
    """

    def __init__(self, correction: Any, action_dim: int) -> None:
        self.correction, self.action_dim = correction, int(action_dim)

    def reset(self, obs: Any, infos: Sequence[Mapping[str, Any]]) -> None:
        pass

    def act(self, obs: Any, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray:
        if self.correction is None:
            return np.zeros((len(active), self.action_dim), np.float32)
        return self.correction.predict(np.asarray(obs))

    def extra(self, i: int, info: Mapping[str, Any]) -> dict[str, Any]:
        return {}


def build_residual_method(job: Any, cache: dict) -> tuple[ResidualController, Any]:
    """Engine method kind ``residual``: BehaviorVLA's residual prior corrected by a trained policy.

    ``job.run`` is the prior's model folder (a config folder of :func:`build_behavior`); the job
    option ``correction`` is a :func:`vlapro_envs.policies.residual.save_correction` folder (absent:
    zero correction, the prior's own actions ``clip(lambda * mu_t)``); ``params["guidance"]`` is lambda
    (default 1). The envs are the suite's pooled envs under
    ``PhasePriorWrapper(residual=True, flat=True)``, as the correction was trained.
    """
    from vlapro_envs.policies.residual import ResidualCorrection
    from vlapro_envs.wrappers import PhasePriorWrapper

    from ..catalog import get_task
    from .engine import pooled_env

    model, encoder = _model_and_encoder(job, cache, "a residual job needs run=<the prior's model folder>")
    guidance = float(job.method.param("guidance", 1.0))
    path = job.option("correction")
    correction = None if path is None else ResidualCorrection.load(path)
    env_id = get_task(job.task).env_id
    kw = dict(job.env_kwargs)

    def make(i: int) -> Any:
        wkey = ("residual-env", job.run, guidance, env_id, job.max_steps, tuple(sorted(kw.items())), i)
        if wkey not in cache:
            base = pooled_env(cache, env_id, i, max_steps=job.max_steps, **kw)
            cache[wkey] = PhasePriorWrapper(base, model, encoder, guidance=guidance, residual=True, flat=True)
        return cache[wkey]

    make.pooled = True
    return ResidualController(correction, model.action_dim), make


def rollout_success(run: str | Path, task: str, seeds: Sequence[int], *, guidance: float | None = None,
                    K: int | None = None, max_steps: int = 500, embedder: str = "minilm", backend: Any = None
                    ) -> list[bool]:
    """Success flags of the BehaviorVLA model saved at ``run`` on ``task`` from ``reset(seed=s)``, on the engine."""
    from .engine import Job, Method, run_jobs

    params = tuple((k, v) for k, v in (("guidance", guidance), ("K", K)) if v is not None)
    job = Job(Method("behaviorvla", params=params), task, tuple(seeds), 0, str(Path(run).resolve()), max_steps,
              options=(("embedder", embedder),))
    from .engine import LocalBackend

    return [r.success for r in run_jobs([job], backend or LocalBackend(1), progress=False)]
