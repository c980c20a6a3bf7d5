"""One task of the suite as a Gymnasium env: Meta-World physics, fixed, and annotated.

What it changes on top of stock Meta-World 3.1.1 (each measured there):

* ``reset(seed=s)`` fully determines object and goal positions and the instruction
  (stock ignores the seed and reads the global ``np.random``);
* the observation returned by ``reset`` is computed after ``mj_forward`` (stock returns object
  positions from before the reset for articulated tasks, e.g. drawer, dial);
* ``observation_space`` contains every observation (stock fails ``check_env``);
* an action that is not 4 finite real numbers raises :class:`ActionError` (a ``ValueError``);
  finite values outside ``[-1, 1]`` are clipped, as Meta-World itself does; every constructor
  argument is checked at construction (:func:`check_env_kwargs`, :class:`ConfigError`), and a
  closed env refuses ``reset``/``step`` (:class:`EnvClosedError`);
* MuJoCo's warnings go to the ``vlapro_envs.mujoco`` logger, never to ``MUJOCO_LOG.TXT``;
* no exception at step 500: the registered ``TimeLimit`` truncates (``max_episode_steps``);
* ``info`` carries the ground-truth annotation at reset and every step: ``task``,
  ``instruction``, ``stage``, ``procedural_state`` and ``success``;
* ``info["is_success"]``, which SB3 reads at an episode's last step, says whether the episode has
  succeeded at any step so far (``success_mode="ever"``, Meta-World's success-rate convention), so
  SB3's success rate counts episodes that succeeded and then drifted off; ``success_mode="final"``
  makes it the current step's ``success``.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import math

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy._core.umath import clip as _clip  # the ufunc: np.clip's wrapper costs 2 us a call

from vlapro_envs.errors import ConfigError, VLAProError, check_bool, check_choice, check_int, short_repr

from .annotation import StageTracker
from .catalog import get_task
from .mujoco_log import mujoco_warnings_to_logging
from .predicates import SimView
from .rendering import CAMERAS, DEFAULT_CAMERA, FastRenderer, check_human_rendering
from .visual import VisualRandomizer, resolve_visual

__all__ = [
    "VLAProTaskEnv",
    "OBS_MODES",
    "make_observation_space",
    "STATE_DIM",
    "ActionError",
    "EnvClosedError",
    "check_action",
    "check_env_kwargs",
    "check_seed",
    "SUCCESS_MODES",
    "check_reset_options",
    "PASS_THROUGH_RESET_OPTIONS",
    "FRAME_SIZE_RANGE",
]

OBS_MODES = ("state", "pixels", "state+pixels")
SUCCESS_MODES = ("ever", "final")
"""What ``info["is_success"]`` reports: ``"ever"`` (default), whether the episode has succeeded at any
step so far (SB3's success rate then counts episodes that succeeded at any step, as Meta-World reports
success); ``"final"``, the current step's ``success`` (SB3's rate is then success at the last step)."""
STATE_DIM = 39
_HAND_LOW = np.array([-0.525, 0.348, -0.0525])
_HAND_HIGH = np.array([0.525, 1.025, 0.7])
_POS_BOUND = 3.0
FRAME_SIZE_RANGE = (16, 2048)
"""Allowed ``width`` / ``height`` of frames, in pixels (both ends included)."""
_RENDER_MODES = ("rgb_array", "human")


class ActionError(VLAProError, ValueError):
    """An action that is not 4 finite real numbers ``(dx, dy, dz, grip)``."""


class EnvClosedError(VLAProError, RuntimeError):
    """``reset``/``step``/``render`` on an env after ``close()`` (or ``step`` before the first ``reset``)."""


_ACTION_RULE = "must be 4 finite real numbers (dx, dy, dz, grip); values outside [-1, 1] are clipped"


def _action_error(why: str, action: Any, who: str = "action") -> ActionError:
    return ActionError(f"{who} {why}; got {short_repr(action)}")


def _not_an_array(action: Any, exc: BaseException, rule: str) -> str:
    """Why ``np.asarray(action)`` failed, in words: the real cause first, then the rule."""
    try:
        needs_grad = getattr(action, "requires_grad", False) is True
        device = str(getattr(action, "device", "cpu"))
    except Exception:  # a broken __getattr__ must not hide the real error
        needs_grad, device = False, "cpu"
    if needs_grad:  # the policy ran outside torch.no_grad(): refused, not detached (see check_action)
        fix = ".detach()" + ("" if device == "cpu" else ".cpu()")
        return (f"is a torch tensor that requires grad; pass action{fix} (or run the policy under "
                f"torch.no_grad()); an action {rule}")
    cause = " ".join(str(exc).split())[:160] or type(exc).__name__
    return f"{rule} (it does not convert to a numpy array: {cause})"


def check_action(action: Any, size: int = 4, *, who: str = "action", rule: str = _ACTION_RULE) -> np.ndarray:
    """``action`` as a new float64 array of shape ``(size,)``, clipped to ``[-1, 1]``; else :class:`ActionError`.

    Refused: NaN or infinity anywhere (not only in the first out-of-range entry), other shapes,
    bool, complex, string and object arrays, mappings, ``None``, and objects numpy cannot read,
    with the cause named: a torch tensor that requires grad is refused (not silently detached:
    it means the policy's forward ran outside ``torch.no_grad()`` and builds an autograd graph at
    every step; the message says to pass ``action.detach()``), a CUDA tensor names ``.cpu()``.
    ``size``, ``who`` and ``rule`` let the bimanual family check its 8-number joint action and
    each agent's 4 numbers with the same rule (``who`` names the action in the message).

    Example:
        >>> check_action([2, 0, 0, 0.5]).tolist()
        [1.0, 0.0, 0.0, 0.5]
        >>> check_action([2, float("nan"), 0, 0])
        Traceback (most recent call last):
        ...
        vlapro_envs.env.ActionError: action must be 4 finite real numbers (dx, dy, dz, grip); values outside [-1, 1] are clipped; got array([ 2., nan,  0.,  0.])
    """
    if type(action) is np.ndarray and action.dtype.kind == "f":
        a = action.astype(np.float64)  # a copy: clipping below must not touch the caller's
    else:
        if action is None or isinstance(action, (str, bytes, dict, set, frozenset)) or hasattr(action, "keys"):
            raise _action_error(rule, action, who)
        try:
            raw = np.asarray(action)
        except Exception as exc:  # ragged lists, tensors that need grad or live on a GPU, broken __array__
            raise _action_error(_not_an_array(action, exc, rule), action, who) from None
        if raw.dtype.kind not in "iuf":
            raise _action_error(f"{rule} (dtype {raw.dtype} is refused)", action, who)
        a = raw.astype(np.float64)
    if a.shape != (size,):
        raise _action_error(f"{rule}; shape must be ({size},), not {a.shape}", action, who)
    vals = a.tolist()
    for x in vals:
        if not -1.0 <= x <= 1.0:  # rare path: NaN fails both comparisons
            if not all(map(math.isfinite, vals)):
                raise _action_error(rule, a, who)
            _clip(a, -1.0, 1.0, out=a)
            break
    return a


def check_seed(seed: Any) -> int | None:
    """``seed`` for ``reset``: ``None`` or an int >= 0 (numpy ints too; bools refused)."""
    if seed is None:
        return None
    try:
        return check_int("seed", seed, low=0)
    except ConfigError:
        raise ConfigError("reset(seed=...)", seed, "must be None or an int >= 0 (not a bool)") from None


PASS_THROUGH_RESET_OPTIONS = frozenset({"lerobot_new_rollout"})
"""``reset`` option keys that other frameworks' wrappers pass down, accepted and ignored.

The one rule for reset options: ``task`` is the suite's own key (checked: a wrong value is a
:class:`ConfigError`); a key of this set is accepted and ignored (LeRobot's ``lerobot-eval``
passes ``{"lerobot_new_rollout": True}`` to every ``reset``, for its own
``FreezeAfterEpisodeEnd`` wrapper); every other key is a :class:`ConfigError` naming the allowed
keys, so a misspelt ``{"tsak": ...}`` never silently draws another task.
"""


def check_reset_options(options: Any, where: str) -> dict[str, Any]:
    """``options`` of ``reset`` as a dict holding only the suite's own keys (``task``), by the one rule.

    ``None`` -> ``{}``; a key of :data:`PASS_THROUGH_RESET_OPTIONS` is dropped; a non-dict or
    any other key raises :class:`ConfigError` naming ``where`` (the env id) and the allowed keys.

    Example:
        >>> check_reset_options({"lerobot_new_rollout": True}, "VLAPro/reach-v0")
        {}
        >>> check_reset_options({"tsak": "reach"}, "VLAPro/reach-v0")
        Traceback (most recent call last):
        ...
        vlapro_envs.errors.ConfigError: options has unknown keys ['tsak']; VLAPro/reach-v0 accepts 'task' and the pass-through keys ['lerobot_new_rollout']; got {'tsak': 'reach'}
    """
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ConfigError("options", options, f"must be None or a dict such as {{'task': name}} ({where})")
    unknown = sorted(str(k) for k in options if k != "task" and k not in PASS_THROUGH_RESET_OPTIONS)
    if unknown:
        raise ConfigError(
            "options", options,
            f"has unknown keys {unknown}; {where} accepts 'task' and the pass-through keys "
            f"{sorted(PASS_THROUGH_RESET_OPTIONS)}",
        )
    return {k: v for k, v in options.items() if k == "task"}


def check_env_kwargs(
    *,
    obs_mode: Any = "state",
    render_mode: Any = None,
    camera_name: Any = DEFAULT_CAMERA,
    width: Any = 224,
    height: Any = 224,
    terminate_on_success: Any = False,
    success_mode: Any = "ever",
) -> dict[str, Any]:
    """The constructor arguments of :class:`VLAProTaskEnv`, checked (the one place they are).

    Every argument is checked whatever the mode (a state env refuses ``width=0`` too), before
    anything is allocated; raises :class:`~vlapro_envs.errors.ConfigError` naming the argument,
    what is allowed and the value received.

    Example:
        >>> check_env_kwargs(width=0)
        Traceback (most recent call last):
        ...
        vlapro_envs.errors.ConfigError: width must be an int in [16, 2048]; got 0
    """
    lo, hi = FRAME_SIZE_RANGE
    return {
        "obs_mode": check_choice("obs_mode", obs_mode, OBS_MODES),
        "render_mode": check_choice("render_mode", render_mode, (None, *_RENDER_MODES)),
        "camera_name": check_choice("camera_name", camera_name, CAMERAS),
        "width": check_int("width", width, low=lo, high=hi),
        "height": check_int("height", height, low=lo, high=hi),
        "terminate_on_success": check_bool("terminate_on_success", terminate_on_success),
        "success_mode": check_choice("success_mode", success_mode, SUCCESS_MODES),
    }


def _state_space() -> spaces.Box:
    """Task-independent bounds for the 39-dim Meta-World state (identical for every task)."""
    frame_low = np.concatenate([_HAND_LOW, [0.0], np.full(14, -_POS_BOUND)])
    frame_high = np.concatenate([_HAND_HIGH, [1.0], np.full(14, _POS_BOUND)])
    low = np.concatenate([frame_low, frame_low, np.full(3, -_POS_BOUND)])
    high = np.concatenate([frame_high, frame_high, np.full(3, _POS_BOUND)])
    return spaces.Box(low, high, dtype=np.float64)


def make_observation_space(obs_mode: str, width: int, height: int) -> spaces.Space:
    """The observation space of ``obs_mode`` with ``height x width`` frames (arguments checked first)."""
    kw = check_env_kwargs(obs_mode=obs_mode, width=width, height=height)
    obs_mode, width, height = kw["obs_mode"], kw["width"], kw["height"]
    state = _state_space()
    if obs_mode == "state":
        return state
    pixels = spaces.Box(0, 255, (height, width, 3), dtype=np.uint8)
    if obs_mode == "state":
        return state
    if obs_mode == "pixels":
        return pixels
    return spaces.Dict({"state": state, "pixels": pixels})


class VLAProTaskEnv(gym.Env[Any, np.ndarray]):
    """A Meta-World task with seeding, spaces, and ground-truth procedural states fixed.

    Args:
        task: catalog name, e.g. ``"pick-place"`` (see :func:`vlapro_envs.list_tasks`).
        obs_mode: ``"state"`` (39-dim Box, default), ``"pixels"`` (uint8 image Box) or
            ``"state+pixels"`` (Dict with both).
        render_mode: ``None``, ``"rgb_array"`` (fast upright frames) or ``"human"``.
        camera_name: one of :data:`vlapro_envs.rendering.CAMERAS` (default ``"corner2"``).
        width, height: frame size for pixels and ``rgb_array`` (default 224x224).
        terminate_on_success: end the episode (``terminated=True``) on success. Meta-World's
            convention, the default, never terminates.
        success_mode: what ``info["is_success"]`` (SB3's success rate) reports, one of
            :data:`SUCCESS_MODES`: ``"ever"`` (default), True from the episode's first successful
            step to its end; ``"final"``, the current step's ``success``. ``info["success"]`` is
            always the current step's (what the wrappers and the engine read).
        visual: seeded visual randomisation of every episode (:mod:`vlapro_envs.visual`):
            ``None`` (clean, default), ``"randomized"``, a level (``"low"``, ``"medium"``,
            ``"high"``), or a dict of per-axis overrides such as ``{"level": "high",
            "distractors": 0}``. It edits only what is drawn: states, rewards and annotation stay
            those of the clean env.

    Example:
        >>> import gymnasium as gym, vlapro_envs
        >>> env = gym.make("VLAPro/pick-place-v0")
        >>> obs, info = env.reset(seed=3)
        >>> info["procedural_state"]["action"], info["stage"], obs.shape
        ('pick', 0, (39,))
        >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 80}
    _COPIED = ("_np_random", "_np_random_seed", "_instruction", "_needs_reset", "_last_frame", "_succeeded")
    """Attributes of the episode that pickle and ``copy.deepcopy`` carry (see :mod:`vlapro_envs.envstate`)."""

    def __init__(
        self,
        task: str,
        *,
        obs_mode: str = "state",
        render_mode: str | None = None,
        camera_name: str = DEFAULT_CAMERA,
        width: int = 224,
        height: int = 224,
        terminate_on_success: bool = False,
        success_mode: str = "ever",
        visual: Any = None,
    ) -> None:
        from metaworld.env_dict import ENV_CLS_MAP

        from .variants import VARIANT_ENVS

        self._closed = True  # until construction succeeds: close() and __del__ have nothing to free
        self._renderer: FastRenderer | None = None
        self._rgbd: dict[tuple[int, int], FastRenderer] = {}  # render_rgbd's renderers, by size
        self.task = get_task(task)
        kw = check_env_kwargs(obs_mode=obs_mode, render_mode=render_mode, camera_name=camera_name,
                              width=width, height=height, terminate_on_success=terminate_on_success,
                              success_mode=success_mode)
        obs_mode, render_mode, camera_name = kw["obs_mode"], kw["render_mode"], kw["camera_name"]
        width, height = kw["width"], kw["height"]
        self.observation_space = make_observation_space(obs_mode, width, height)
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        self.terminate_on_success = kw["terminate_on_success"]
        self.success_mode = kw["success_mode"]
        self._succeeded = False  # the episode has succeeded at some step (info["is_success"] in "ever" mode)
        self._ctor: dict[str, Any] = {"task": self.task.name, **kw}  # what pickle rebuilds from
        self._ctor["visual"] = visual_config = resolve_visual(visual)  # ConfigError before anything is built

        mw_kwargs: dict[str, Any] = {"width": int(width), "height": int(height)}
        if render_mode == "human":
            check_human_rendering()  # a clear error before GLFW is touched (it aborts without a display)
            mw_kwargs.update(render_mode="human", camera_name=camera_name)
        mw_cls = ENV_CLS_MAP.get(self.task.metaworld_env) or VARIANT_ENVS[self.task.metaworld_env]
        with mujoco_warnings_to_logging():
            mw = mw_cls(**mw_kwargs)
        mw._partially_observable = False  # goal position in obs[36:39]
        mw.__dict__.pop("sawyer_observation_space", None)
        mw._set_task_called = True
        mw._freeze_rand_vec = False
        mw.seeded_rand_vec = True  # positions come from mw.np_random, which reset() seeds
        mw.max_path_length = np.iinfo(np.int64).max  # truncation is the TimeLimit's job
        self.unwrapped_metaworld = mw
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)

        if obs_mode != "state" or render_mode == "rgb_array":  # no GL yet: made at the first frame, where it renders
            self._renderer = FastRenderer(mw.model, width=width, height=height, camera_name=camera_name)
        # drawing fields only (colours, textures, lights, camera, scene-only distractors): never physics
        self._visual = None if visual_config is None else VisualRandomizer(mw.model, visual_config, camera_name)
        if self._visual is not None and self._renderer is not None:
            self._renderer.decorate = self._visual.decorate
        self._view = SimView(mw)
        self._tracker = StageTracker(
            self.task.procedural_states,
            # cheap tests first: a stage's conjunction stops at the first false one
            [[p.compile() for p in sorted(tests, key=lambda p: p.cost)] for tests in self.task.stage_tests],
        )
        bounds = _state_space()
        self._low, self._high = bounds.low, bounds.high
        self._instruction = self.task.instruction
        self._zero_action = np.zeros(4, dtype=np.float64)
        self._last_frame: np.ndarray | None = None
        self._camera_name = camera_name
        self._closed = False
        self._needs_reset = True

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._check_open("reset")
        seed = check_seed(seed)
        options = check_reset_options(options, self.task.env_id)
        if "task" in options and not (isinstance(options["task"], str) and options["task"] == self.task.name):
            raise ConfigError(
                "options", options,
                f"must be None, {{}} or {{'task': {self.task.name!r}}} ({self.task.env_id} accepts options "
                f"{{'task': {self.task.name!r}}} only, plus the pass-through keys {sorted(PASS_THROUGH_RESET_OPTIONS)})",
            )
        super().reset(seed=seed)
        mw = self.unwrapped_metaworld
        episode_seed = int(self.np_random.integers(2**63 - 1))
        mw.np_random = np.random.default_rng(episode_seed)
        self._instruction = self.task.instructions[int(self.np_random.integers(len(self.task.instructions)))]
        with mujoco_warnings_to_logging():
            mw.reset()
            mujoco.mj_forward(mw.model, mw.data)  # stock returns pre-reset object positions
        mw._prev_obs = mw._get_curr_obs_combined_no_goal()
        state = _clip(mw._get_obs(), self._low, self._high)
        _, mw_info = mw.evaluate_state(state, self._zero_action)
        self._view.update(state, mw_info, reset=True)
        if self._visual is not None:  # its own stream of this episode's seed: consumes nothing of ours
            self._apply_visual(episode_seed)
        self._tracker.reset(self._view)
        self._needs_reset = False
        self._succeeded = False
        return self._observe(state), self._info(mw_info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            self._check_open("step")
            raise EnvClosedError(f"{self.task.env_id}: call reset() before the first step()")
        a = check_action(action)
        with mujoco_warnings_to_logging():
            state, reward, _, _, mw_info = self.unwrapped_metaworld.step(a)
        _clip(state, self._low, self._high, out=state)
        self._view.update(state, mw_info)
        self._tracker.update(self._view)
        info = self._info(mw_info)
        terminated = self.terminate_on_success and info["success"]
        return self._observe(state), float(reward), terminated, False, info

    def render(self) -> np.ndarray | None:
        self._check_open("render")
        if self.render_mode == "rgb_array":
            return self._frame()
        if self.render_mode == "human":
            return self.unwrapped_metaworld.render()
        return None

    def render_rgbd(self, width: int | None = None, height: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The current scene from the observation's camera as ``(rgb uint8 (H, W, 3), depth float32 (H, W))``,
        depth in metres along the camera's axis, with this episode's visual randomisation (``width`` /
        ``height`` default to the env's frame size). A sensor beside the observation: the perception
        backbone (``vlapro_envs.policies.perception``) reads it; it draws no randomness."""
        self._check_open("render_rgbd")
        if self._needs_reset:
            raise EnvClosedError(f"{self.task.env_id}: call reset() before render_rgbd()")
        size = (int(width or self._ctor.get("width", 64)), int(height or self._ctor.get("height", 64)))
        renderer = self._rgbd.get(size)
        if renderer is None:
            renderer = FastRenderer(self.unwrapped_metaworld.model, width=size[0], height=size[1],
                                    camera_name=self._camera_name)
            if self._visual is not None:
                renderer.decorate = self._visual.decorate
            self._rgbd[size] = renderer
        return renderer.render_rgbd(self.unwrapped_metaworld.data)

    @property
    def open_renderers(self) -> int:
        """How many GL contexts this env holds in this process: its frame renderer's and one per
        :meth:`render_rgbd` size used (each costs more memory than the env's simulation; the engine's
        env pools count them)."""
        renderers = ([self._renderer] if self._renderer is not None else []) + list(self._rgbd.values())
        return sum(r.is_open for r in renderers)

    def close(self) -> None:
        """Free the renderer and Meta-World's env; idempotent. The env refuses reset/step afterwards."""
        for renderer in self._rgbd.values():
            renderer.close()
        self._rgbd.clear()
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if not self._closed:
            self._closed = True
            self._needs_reset = True
            self.unwrapped_metaworld.close()

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise EnvClosedError(f"{what}() on a closed env ({self.task.env_id}); make a new one with gym.make")

    # -- pickle and copy.deepcopy: rebuilt from the constructor arguments, then the exact state
    def __reduce__(self) -> tuple[Any, ...]:
        from .envstate import rebuild, snapshot

        state = {"closed": True} if self._closed else snapshot(self)
        return (rebuild, (type(self), dict(self._ctor)), state)

    def __setstate__(self, state: dict[str, Any]) -> None:
        from .envstate import restore

        if state.get("closed"):
            self.close()
        else:
            restore(self, state)

    # -- helpers ---------------------------------------------------------------------------
    def _apply_visual(self, episode_seed: int) -> None:
        assert self._visual is not None
        self._visual.apply(episode_seed, self.unwrapped_metaworld.data, self._view.points)
        for renderer in ([self._renderer] if self._renderer is not None else []) + list(self._rgbd.values()):
            for texid in self._visual.uploads:
                renderer.upload_texture(texid)
        self._visual.uploads.clear()

    @property
    def instruction(self) -> str:
        """The paraphrase drawn for the current episode."""
        return self._instruction

    @property
    def stage(self) -> int:
        return self._tracker.stage

    def _frame(self) -> np.ndarray:
        if self._renderer is None:  # only after close(), which reset/step/render refuse first
            raise EnvClosedError(f"{self.task.env_id}: no renderer (the env was closed)")
        return self._renderer.render(self.unwrapped_metaworld.data)

    def _observe(self, state: np.ndarray) -> Any:
        if self.obs_mode == "state":
            return state
        if self.obs_mode == "pixels":
            return self._frame()
        return {"state": state, "pixels": self._frame()}

    def _info(self, mw_info: dict[str, Any]) -> dict[str, Any]:
        info = {k: float(v) for k, v in mw_info.items() if k != "success"}
        info.update(
            task=self.task.name,
            instruction=self._instruction,
            stage=self._tracker.stage,
            procedural_state=self._tracker.state_dict(),
            success=bool(mw_info.get("success", False)),
        )
        # where SB3's Monitor, EvalCallback and rollout/success_rate look, at the episode's last step
        self._succeeded = self._succeeded or info["success"]
        info["is_success"] = self._succeeded if self.success_mode == "ever" else info["success"]
        return info
