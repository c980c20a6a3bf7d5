"""What ``vlapro eval`` measures and how it runs: one :class:`EvalConfig`, validated once, and its presets.

Every setting of an evaluation lives in :class:`EvalConfig`: the rows and tasks, the episode
counts, the training seeds, the build, the backend, the report. The CLI parses its flags into one
(``vlapro eval`` in :mod:`.cli`); :func:`.evaluation.run_eval` reads it and nothing else. A field
left ``None`` takes its value from the config's :class:`EvalPreset`, ``quick`` or ``full``
(:data:`PRESETS`): ``quick`` is read here, in ``__post_init__``, and nowhere else, so the rest of
the code sees concrete values only.

Two kinds of seed, two names: ``train_seeds`` are the training seeds (one pipeline build, one
``seed_<s>`` folder, each); :attr:`EvalConfig.episode_seeds` are the evaluation episodes' reset
seeds, ``eval_seed .. eval_seed + trials - 1``, the same for every row, task and training seed.

Example:
    >>> c = EvalConfig(quick=True, track="open", methods=table1_methods(("base",)))
    >>> c.trials, c.tasks == task_set("relational-unseen"), c.episode_seeds[:2], c.train_seeds
    (10, True, (1000, 1001), (0,))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from vlapro_envs.errors import ConfigError, VLAProError, check_bool, check_choice, check_int, check_number, check_seeds
from vlapro_envs.tracks import task_set

from .engine import BACKENDS, DEFAULT_K, Method

__all__ = [
    "EvalError",
    "TABLE1_KINDS",
    "ROW_KINDS",
    "ABLATION_BUILD",
    "ABLATION_TEMPERATURE",
    "FULL_TASKS",
    "QUICK_TASKS",
    "table1_methods",
    "QUICK_METHODS",
    "EvalPreset",
    "PRESETS",
    "EvalConfig",
    "TRAIN_ON",
    "PERCEIVED_RUNS",
]

TRAIN_ON = ("state", "perceived")
"""What :attr:`EvalConfig.train_on` names: the observations the evaluated runs were trained on."""
PERCEIVED_RUNS = "perceived"
"""The folder under a root that holds the runs trained on perceived demos (``train_on="perceived"``)."""

TABLE1_KINDS = ("base", "vlapro", "source_lora", "reconditioned", "source_expert")
"""The engine method kinds of table 1's rows."""
ROW_KINDS = ("base", "vlapro", "gated", "dropout", "temperature", "source_lora", "reconditioned", "source_expert")
"""What ``--methods`` names: the kinds, plus ``gated`` (``vlapro`` at k=2 with the gate fitted leave
one task out on seen tasks, :mod:`.gating`, per extractor), ``dropout`` (oracle ``vlapro`` at
k=2 on a second build whose LoRAs were trained with instruction dropout, the ablation row) and
``temperature`` (``vlapro`` at k=2 with eq. 6's softmax at :data:`ABLATION_TEMPERATURE`, per
extractor, the ablation row)."""
ABLATION_BUILD = "dropout"
"""``Method.params`` ``build`` value of the dropout-ablation row; its runs live in ``<root>/dropout/``."""
ABLATION_TEMPERATURE = 0.05
"""Eq. 6's softmax temperature in the ``temperature`` ablation row (the paper's, and every other row's, is 1).

From the score spread: MiniLM eq. 4 scores of the retrieved pair lie in 0.89-1.0 and the top-1
minus top-2 gap at the paper track's chunk boundaries (quick run, oracle k=2, 4,114 boundaries)
has quartiles 0.011 / 0.035 / 0.043, so at T=1 the pair is fused at 0.50-0.51 / 0.49-0.50. At
T=0.05 the median gap weighs the top-1 2:1 (0.035 / 0.05 ~ ln 2: 0.67 / 0.33; quartiles 0.55-0.70),
halfway between the near-uniform pair and k=1's top-1 alone; T=0.1 would give 0.59, close to uniform."""
FULL_TASKS = task_set("open-unseen")
"""The open track's unseen tasks (``data/tracks.json``'s ``open-unseen``): the 4 biased relational
unseen tasks and the 5 unseen tasks whose source is in the quick seen set."""
QUICK_TASKS = task_set("relational-unseen")
"""The quick preset's open-track tasks: the 4 biased ones (``relational-unseen``, the first 4 of :data:`FULL_TASKS`)."""


class EvalError(ConfigError):
    """An evaluation argument that cannot be used (``field``, ``value``, what is allowed)."""


def table1_methods(kinds: Sequence[str] = ROW_KINDS, *, extractors: Sequence[str] = ("oracle", "learned"),
                   ks: Sequence[int] = (1, 2, 3), gates: Sequence[str | None] = (None,),
                   k: int = DEFAULT_K) -> tuple[Method, ...]:
    """The rows for ``kinds`` (:data:`ROW_KINDS`); ``vlapro`` expands to every (extractor, k in
    ``ks``, gate), ``gated`` to each extractor at ``k`` with its leave-one-task-out gate,
    ``dropout`` to the oracle at ``k`` on the dropout-ablation build and ``temperature`` to each
    extractor at ``k`` (>= 2: eq. 6 over one memory is 1) with eq. 6 at :data:`ABLATION_TEMPERATURE`.

    Example:
        >>> [m.name for m in table1_methods(("base", "vlapro", "gated", "dropout"), extractors=("oracle",), ks=(1, 2))]
        ['base', 'vlapro[oracle,k=1]', 'vlapro[oracle,k=2]', 'vlapro[oracle,k=2,gate=loto-oracle-k2]', 'vlapro[oracle,k=2,build=dropout]']
        >>> [m.name for m in table1_methods(("temperature",), extractors=("oracle", "learned"))]
        ['vlapro[oracle,k=2,temperature=0.05]', 'vlapro[learned,k=2,temperature=0.05]']
    """
    from .gating import gate_name

    out: list[Method] = []
    for kind in kinds:
        if kind not in ROW_KINDS:
            raise EvalError("methods", kind, f"must be among {list(ROW_KINDS)}")
        if kind == "vlapro":
            out += [Method("vlapro", extractor=e, k=int(kk), gate=g) for e in extractors for kk in ks for g in gates]
        elif kind == "gated":
            out += [Method("vlapro", extractor=e, k=int(k), gate=gate_name(e, k)) for e in extractors]
        elif kind == "dropout":
            out.append(Method("vlapro", extractor="oracle", k=int(k), params=(("build", ABLATION_BUILD),)))
        elif kind == "temperature":
            if int(k) < 2:
                raise EvalError("k", k, "must be >= 2 for the temperature row (eq. 6 over one memory is 1)")
            out += [Method("vlapro", extractor=e, k=int(k), params=(("temperature", ABLATION_TEMPERATURE),))
                    for e in extractors]
        else:
            out.append(Method(kind))
    return tuple(out)


QUICK_METHODS = table1_methods(TABLE1_KINDS, ks=(DEFAULT_K,))
"""The quick preset's rows: every kind at k=2, without the gated and dropout rows (they need
seen-task rollouts and a second build; add them with ``--methods``)."""


@dataclass(frozen=True)
class EvalPreset:
    """The concrete values ``quick`` (or its absence) stands for: what an unset :class:`EvalConfig` field takes.

    Args:
        name: ``"quick"`` or ``"full"``.
        open_tasks: the tasks on the open track (a paper-protocol track always evaluates its own unseen tasks).
        kinds: the row kinds (:data:`ROW_KINDS`).
        ks: memories fused per chunk of the ``vlapro`` rows.
        trials: episodes per task, row and training seed.
        tag: the report name's preset tag (``vlapro_<track><tag>_table1``).
        demos: the folder of the root that holds this preset's demonstrations (its demo counts differ).
    """

    name: str
    open_tasks: tuple[str, ...]
    kinds: tuple[str, ...]
    ks: tuple[int, ...]
    trials: int
    tag: str
    demos: str

    def build_config(self, track: str) -> Any:
        """The pipeline build of this preset on ``track``: :class:`.pipeline.PipelineConfig`'s own preset."""
        from .pipeline import PipelineConfig

        quick = self.name == "quick"
        if track == "open":
            return PipelineConfig.quick() if quick else PipelineConfig()
        return PipelineConfig.for_track(track, quick=quick)


PRESETS = {
    "full": EvalPreset("full", FULL_TASKS, ROW_KINDS, (1, 2, 3), 30, "", "datasets"),
    "quick": EvalPreset("quick", QUICK_TASKS, TABLE1_KINDS, (DEFAULT_K,), 10, "_quick", "datasets-quick"),
}
"""``vlapro eval``'s two presets: the paper's table 1 (30 trials, k = 1, 2, 3, every row) and the quick one
(10 trials, k = 2, no gated or dropout rows, the quick pipeline build)."""


@dataclass(frozen=True)
class EvalConfig:
    """Every setting of one :func:`.evaluation.run_eval`; ``None`` fields come from :attr:`preset`.

    What is measured:
        tasks: unseen tasks with a declared source in the bank (``None``: the track's unseen tasks;
            on the open track the preset's :attr:`EvalPreset.open_tasks`).
        methods: the rows (:class:`Method` values; :func:`table1_methods`). ``None``: built from
            ``kinds``, ``extractors`` and ``ks``; given, it is used as is and those three are ignored.
        kinds / extractors / ks: the row kinds (:data:`ROW_KINDS`; ``None``: the preset's), the
            ``vlapro`` rows' procedural-state extractors and their memories per chunk (``None``: the preset's).
        track: ``"open"`` (every catalog family; sources from the catalog) or a track of
            :mod:`vlapro_envs.tracks` (``"paper"``: VLA-Pro's protocol; sources from the track).
            Tracks are reported side by side, never pooled.
        trials: episodes per task, method and training seed (paper table 1: 30; ``None``: the preset's).
        eval_seed: the first episode seed (:attr:`episode_seeds`).
        max_steps: episode limit (Meta-World: 500).
        learned_epochs: epochs of the learned extractor.
        bootstrap: bootstrap draws for the CIs.
        gate_trials: episodes per seen task of the gate-fitting rollouts (gated rows only, :mod:`.gating`).
        gate_seed: their first episode seed (disjoint from the demos' and the evaluation's).
        gate_fit: how the gated rows' gates are fitted, a :class:`.gate_fit.GateFitConfig` (``None``:
            its defaults: per-chunk success credit at 4 boundaries an episode, leave-one-task-out bases).

    How it runs:
        quick: the quick preset (:data:`PRESETS`) for every field left ``None``.
        train_seeds: training seeds: one build (``<root>/seed_<s>``) each.
        build_config: the :class:`.pipeline.PipelineConfig` of missing runs (``None``: the preset's on the track).
        embedder: the bank's field-text embedder object (``None``: MiniLM).
        instruction_embedder: the policy's instruction embedder by name (``"minilm"``, ``"hash"``,
            ``"module:attribute"``, :mod:`.embedders`), so every worker builds the same one.
        backend / workers / address: the engine backend (``local`` processes or ``ray``), its worker
            count (``None``: all cores) and the Ray address.
        job_timeout: local backend: seconds a job may run before its worker is killed and the job rerun
            once, then reported (``None``: the engine's default, an hour).
        reuse: reuse complete ``seed_<s>`` folders; fresh: re-run every job, ignoring the checkpoints.
        out: report folder (``None``: ``<root>/eval``).
        name: report file stem (``None``: ``vlapro_<track>[_quick]_table1``, the CLI's).
        plots / progress: write the PNGs; show progress bars.
        command: the command line recorded in the report.
        full_records: keep the per-chunk retrieval logs in the written JSON too.
        perception: ``None`` (the policies read the simulator's state: privileged object and goal),
            ``"default"`` (the object and goal read from each frame by the shipped perception
            backbone, :class:`~vlapro_envs.wrappers.PerceivedStateWrapper`) or a backbone folder.
        visual: the envs' ``visual=`` (``None``: clean scenes; ``"randomized"``, or a level of
            :data:`vlapro_envs.visual.LEVELS`): it changes what frames show, never the state.
        train_on: :data:`TRAIN_ON`. ``"state"``: the runs (``<root>/seed_<s>``) are trained on the
            simulator's state, and with ``perception`` act on perceived object and goal (the object's
            quaternion and the second object stay the simulator's). ``"perceived"`` (needs
            ``perception``): the pixel rows: the runs (``<root>/perceived/seed_<s>``) are trained on
            the demos replayed through the same backbone (:func:`.demo_perceive.perceive_demos`,
            frames alternately clean and ``"randomized"``, those slots zeroed) and evaluated the same
            way: no simulator state but proprioception at training or inference.
    """

    tasks: tuple[str, ...] | None = None
    methods: tuple[Method, ...] | None = None
    track: str = "open"
    trials: int | None = None
    eval_seed: int = 1000
    max_steps: int = 500
    learned_epochs: int = 30
    bootstrap: int = 2000
    gate_trials: int = 10
    gate_seed: int = 2000
    gate_fit: Any = None
    quick: bool = False
    kinds: tuple[str, ...] | None = None
    extractors: tuple[str, ...] = ("oracle", "learned")
    ks: tuple[int, ...] | None = None
    train_seeds: tuple[int, ...] = (0,)
    build_config: Any = None
    embedder: Any = None
    instruction_embedder: str = "minilm"
    backend: str = "local"
    workers: int | None = None
    address: str | None = None
    job_timeout: float | None = None
    reuse: bool = True
    fresh: bool = False
    out: str | Path | None = None
    name: str | None = "vlapro_table1"
    plots: bool = True
    progress: bool = True
    command: str = ""
    full_records: bool = False
    perception: str | None = None
    visual: str | None = None
    train_on: str = "state"

    def __post_init__(self) -> None:
        from vlapro_envs.catalog import get_task

        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        check_bool("EvalConfig.quick", self.quick, error=EvalError)
        preset = self.preset
        if self.track != "open":
            from vlapro_envs.tracks import list_tracks

            tracks = list_tracks()
            if self.track not in tracks:
                raise EvalError("EvalConfig.track", self.track, f"must be 'open' or one of {sorted(tracks)}")
        if self.tasks is None:
            set_("tasks", preset.open_tasks if self.track == "open" else tracks[self.track].unseen_tasks)
        if self.trials is None:
            set_("trials", preset.trials)
        if self.methods is None:
            set_("methods", table1_methods(preset.kinds if self.kinds is None else tuple(self.kinds),
                                           extractors=tuple(self.extractors),
                                           ks=preset.ks if self.ks is None else tuple(self.ks)))
        check_choice("EvalConfig.train_on", self.train_on, TRAIN_ON, error=EvalError)
        if self.train_on == "perceived" and self.perception is None:
            raise EvalError("EvalConfig.train_on", self.train_on, "needs perception ('default' or a backbone folder): "
                            "the runs train on demos that backbone perceived")
        observed = {"state": "_perceived", "perceived": "_pixel"}[self.train_on] if self.perception else ""
        seen = observed + ("" if self.visual is None else f"_{self.visual}")
        if self.name is None:  # the CLI's name: another backbone's report (its folder's name) never overwrites the default's
            tag = ("" if self.perception in (None, "default") else
                   "_" + "".join(ch if ch.isalnum() or ch in "-." else "-" for ch in Path(str(self.perception)).name))
            set_("name", f"vlapro_{self.track}{preset.tag}{observed}{tag}{seen[len(observed):]}_table1")
        elif self.name == "vlapro_table1" and seen:  # the default name: a perceived report never overwrites a state one
            set_("name", f"vlapro_table1{seen}")
        if self.build_config is None:
            set_("build_config", preset.build_config(self.track))
        for name in ("tasks", "methods"):
            v = getattr(self, name)
            if isinstance(v, str) or not v:
                raise EvalError(f"EvalConfig.{name}", v, "must be a non-empty list")
            set_(name, tuple(v))
        for m in self.methods:
            if not isinstance(m, Method) or m.kind not in TABLE1_KINDS:
                raise EvalError("EvalConfig.methods", m, f"must be Method values of kinds {list(TABLE1_KINDS)} "
                                "(see table1_methods)")
        names = [m.name for m in self.methods]
        if len(set(names)) != len(names):
            raise EvalError("EvalConfig.methods", names, "must not repeat a row")
        for t in self.tasks:
            try:
                spec = get_task(t)
            except (KeyError, VLAProError):
                raise EvalError("EvalConfig.tasks", t, "must be catalog task names (see `vlapro tasks --split unseen`)") from None
            if self.track == "open" and (spec.split != "unseen" or not spec.source_task):
                raise EvalError("EvalConfig.tasks", t, f"is a {spec.split} task; evaluation runs unseen tasks with a declared source")
            if self.track != "open" and t not in tracks[self.track].unseen_tasks:
                raise EvalError("EvalConfig.tasks", t, f"is not an unseen task of track {self.track!r} "
                                f"({list(tracks[self.track].unseen_tasks)})")
        from .gate_fit import GateFitConfig

        if self.gate_fit is None:
            set_("gate_fit", GateFitConfig())
        if not isinstance(self.gate_fit, GateFitConfig):
            raise EvalError("EvalConfig.gate_fit", self.gate_fit, "must be None or a gate_fit.GateFitConfig")
        for name, low in (("trials", 1), ("max_steps", 1), ("learned_epochs", 1), ("bootstrap", 10), ("eval_seed", 0),
                          ("gate_trials", 1), ("gate_seed", 0)):
            check_int(f"EvalConfig.{name}", getattr(self, name), low=low, error=EvalError)
        if self.visual is not None:
            from vlapro_envs.visual import resolve_visual

            try:
                resolve_visual(self.visual)
            except VLAProError as exc:
                raise EvalError("EvalConfig.visual", self.visual, str(exc)) from None
        if self.perception is not None and (not isinstance(self.perception, str) or not self.perception):
            raise EvalError("EvalConfig.perception", self.perception, "must be None, 'default' or a backbone folder")
        if self.train_on == "perceived" and (self.fitted_gates or self.needs_ablation):
            raise EvalError("EvalConfig.train_on", self.train_on, "does not fit gates or build the dropout ablation on "
                            "perceived demos yet: leave the gated and dropout rows out (--methods), or train_on='state'")
        seeds = check_seeds("EvalConfig.train_seeds", self.train_seeds, error=EvalError)
        if len(set(seeds)) != len(seeds):
            raise EvalError("EvalConfig.train_seeds", list(seeds), "must be distinct training seeds")
        set_("train_seeds", seeds)
        from .pipeline import PipelineConfig

        if not isinstance(self.build_config, PipelineConfig):
            raise EvalError("EvalConfig.build_config", self.build_config, "must be None or a PipelineConfig")
        check_choice("EvalConfig.backend", self.backend, BACKENDS, error=EvalError)
        if self.workers is not None:
            check_int("EvalConfig.workers", self.workers, low=1, error=EvalError)
        if self.job_timeout is not None:
            check_number("EvalConfig.job_timeout", self.job_timeout, low=0, error=EvalError)
            if self.job_timeout == 0 or self.backend != "local":
                raise EvalError("EvalConfig.job_timeout", self.job_timeout, "must be > 0 seconds and applies to backend "
                                "'local' only")
        if self.address is not None and self.backend != "ray":
            raise EvalError("EvalConfig.address", self.address, "applies to backend 'ray' only")
        for name in ("reuse", "fresh", "plots", "progress", "full_records"):
            check_bool(f"EvalConfig.{name}", getattr(self, name), error=EvalError)
        for name in ("instruction_embedder", "name", "command"):
            if not isinstance(getattr(self, name), str) or (name != "command" and not getattr(self, name)):
                raise EvalError(f"EvalConfig.{name}", getattr(self, name), "must be a non-empty string"
                                if name != "command" else "must be a string")

    @property
    def preset(self) -> EvalPreset:
        """The preset the ``None`` fields were filled from (:data:`PRESETS`)."""
        return PRESETS["quick" if self.quick else "full"]

    @property
    def episode_seeds(self) -> tuple[int, ...]:
        """The evaluation episodes' reset seeds: ``eval_seed .. eval_seed + trials - 1`` (not the training seeds)."""
        return tuple(range(self.eval_seed, self.eval_seed + self.trials))

    @property
    def sources(self) -> dict[str, str]:
        """Each task's declared source memory on this config's track."""
        if self.track == "open":
            from vlapro_envs.catalog import get_task

            return {t: get_task(t).source_task for t in self.tasks}
        from vlapro_envs.tracks import get_track

        tr = get_track(self.track)
        return {t: tr.source_of(t) for t in self.tasks}

    @property
    def fitted_gates(self) -> tuple[tuple[str, int], ...]:
        """``(extractor, k)`` of each row whose gate :func:`.evaluation.run_eval` fits (named by :func:`.gating.gate_name`)."""
        from .gating import gate_name

        return tuple(dict.fromkeys((m.extractor, m.k) for m in self.methods
                                   if m.kind == "vlapro" and m.gate == gate_name(m.extractor, m.k)))

    @property
    def perceived_runs(self) -> str:
        """The folder under the root of the runs (and perceived demos) of ``train_on="perceived"``:
        :data:`PERCEIVED_RUNS` for the shipped backbone, ``perceived-<12 hex of the weights' sha256>`` for another
        (:func:`.demo_perceive.perceived_folder`), so two backbones' rows never share or overwrite runs."""
        from .demo_perceive import perceived_folder

        if self.perception is None:
            raise EvalError("EvalConfig.perception", None, "has no perceived runs: set perception ('default' or a folder)")
        return perceived_folder(self.perception, PERCEIVED_RUNS)

    @property
    def observations(self) -> str:
        """What the evaluated policies observe, in words (the report's ``config.observations``)."""
        if self.perception is None:
            return "simulator state (object and goal privileged)"
        seen = f"object and goal perceived from RGB-D frames by backbone {self.perception!r}; hand and gripper proprioception"
        if self.train_on == "perceived":
            return (f"{seen}; object quaternion and second object zeroed (nothing privileged); the policies trained on "
                    "demos perceived by the same backbone (clean and randomized frames)")
        return f"{seen}; object quaternion and second object from the simulator (privileged); policies trained on state"

    @property
    def job_perception(self) -> tuple[tuple[str, str], ...]:
        """The engine job options of what the policies observe: ``perception`` (the backbone) and, for the
        runs trained on perceived demos, ``privileged="zero"``; ``()`` on the simulator's state."""
        if self.perception is None:
            return ()
        return (("perception", self.perception),) + ((("privileged", "zero"),) if self.train_on == "perceived" else ())

    @property
    def job_env_kwargs(self) -> tuple[tuple[str, str], ...]:
        """The engine jobs' env keyword arguments: ``visual=`` when set, else none."""
        return (("visual", self.visual),) if self.visual else ()

    @property
    def needs_ablation(self) -> bool:
        return any(m.param("build") == ABLATION_BUILD for m in self.methods)

    def to_dict(self) -> dict[str, Any]:
        """The measurement settings, as the report's ``config`` (the run settings are the report's own fields)."""
        return {"tasks": list(self.tasks), "methods": [m.name for m in self.methods], "track": self.track,
                "trials": self.trials, "eval_seed": self.eval_seed, "max_steps": self.max_steps,
                "learned_epochs": self.learned_epochs, "bootstrap": self.bootstrap, "gate_trials": self.gate_trials,
                "gate_seed": self.gate_seed, "gate_fit": self.gate_fit.to_dict(), "eval_seeds": list(self.episode_seeds),
                "observations": self.observations, "train_on": self.train_on,
                "visual": self.visual or "clean"}
