"""The bimanual family: catalog as data, the two-arm MjSpec scene, PettingZoo and Gymnasium views,
per-arm annotation, scripted experts on a few seeds, errors, and the lazy PettingZoo import."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import vlapro_envs  # noqa: F401  (registers the ids)
from vlapro_envs.bimanual import (
    AGENTS,
    UnknownBimanualTaskError,
    bimanual_ids,
    get_bimanual_task,
    list_bimanual_tasks,
    make_expert,
    parallel_env,
    resolve_task,
)
from vlapro_envs.bimanual.catalog import arm_view
from vlapro_envs.bimanual.core import BimanualActionError, BimanualCore
from vlapro_envs.errors import VLAProError
from vlapro_envs.schema import SCHEMA

TASKS = [t.name for t in list_bimanual_tasks()]


# -- catalog ----------------------------------------------------------------------------------
def test_catalog_has_seen_and_unseen_tasks_related_to_a_seen_source():
    assert len(TASKS) >= 6
    seen = {t.name for t in list_bimanual_tasks("seen")}
    unseen = list_bimanual_tasks("unseen")
    assert len(seen) >= 3 and len(unseen) >= 3
    for t in unseen:
        assert t.source_task in seen and t.rationale
        src = get_bimanual_task(t.source_task)
        assert {z.action for a in t.arms.values() for z in a.procedural_states} & {
            z.action for a in src.arms.values() for z in a.procedural_states}
    for t in list_bimanual_tasks():
        for side in AGENTS:
            for z in t.arms[side].procedural_states:  # every value is the schema's
                assert z.action in SCHEMA["action"] and z.target_point in SCHEMA["target_point"]


def test_handover_reverse_swaps_the_arms_roles():
    a, b = get_bimanual_task("bimanual-handover"), get_bimanual_task("bimanual-handover-reverse")
    assert [z.action for z in a.arms["left"].procedural_states] == [z.action for z in b.arms["right"].procedural_states]
    assert a.arms["left"].procedural_states[0].target_point == "left"
    assert b.arms["right"].procedural_states[0].target_point == "right"


def test_ids_are_registered_and_resolve():
    ids = bimanual_ids()
    assert "VLAPro/bimanual-handover-v0" in ids and "VLAPro/bimanual-seen-v0" in ids and "VLAPro/bimanual-unseen-v0" in ids
    assert all(i in gym.registry for i in ids)
    assert resolve_task("VLAPro/bimanual-stack-v0").procedural_states == get_bimanual_task("bimanual-stack").arms["right"].procedural_states
    assert resolve_task("pick-place").name == "pick-place"


def test_unknown_task_is_a_typed_error_with_suggestions():
    with pytest.raises(UnknownBimanualTaskError, match="did you mean") as e:
        get_bimanual_task("bimanual-handvoer")
    assert isinstance(e.value, VLAProError) and isinstance(e.value, KeyError)
    with pytest.raises(KeyError):
        resolve_task("no-such-task")


def test_catalog_rejects_a_bad_point(monkeypatch):
    from vlapro_envs.bimanual import catalog
    from vlapro_envs.catalog import CatalogError

    raw = json.loads(json.dumps(catalog._data()))
    raw["tasks"][0]["arms"]["left"]["goal"] = "nowhere"
    with pytest.raises(CatalogError, match="nowhere"):
        catalog._parse(raw["tasks"][0], raw["object_types"])


# -- scene ------------------------------------------------------------------------------------
def test_two_prefixed_arms_driven_by_their_own_mocap():
    core = BimanualCore("bimanual-dual-place")
    m = core.sim.model
    for side in AGENTS:
        assert m.body(f"{side}/hand").id > 0 and m.body(f"{side}/mocap").mocapid[0] >= 0
    core.reset(np.random.default_rng(0))
    left0, right0 = core.observation("left")[0:3], core.observation("right")[0:3]
    assert left0[0] < -0.2 and right0[0] > 0.2  # the arms stand side by side
    act = np.zeros((2, 4))
    act[0, 0] = 1.0  # left arm: +x at full speed, right arm: still
    for _ in range(20):
        core.step(act)
    left1, right1 = core.observation("left")[0:3], core.observation("right")[0:3]
    assert 0.12 < left1[0] - left0[0] < 0.21  # 1 cm per step, as Meta-World's action_scale
    assert np.abs(right1 - right0).max() < 0.005
    act = np.array([[0, 0, 0, 1.0], [0, 0, 0, -1.0]])  # left closes, right stays open
    for _ in range(15):
        core.step(act)
    assert core.observation("left")[3] < 0.6 < core.observation("right")[3]
    assert core.observation("left")[42] == core.observation("right")[3]  # the partner's gripper


def test_seeding_same_seed_same_episode():
    a, b = parallel_env("bimanual-stack"), parallel_env("bimanual-stack")
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    assert all(np.array_equal(oa[k], ob[k]) for k in AGENTS)
    oc, _ = b.reset(seed=6)
    assert not np.array_equal(oa["left"], oc["left"])


# -- PettingZoo -------------------------------------------------------------------------------
def test_parallel_env_contract():
    env = parallel_env("bimanual-lift", max_cycles=3)
    assert env.possible_agents == ["left", "right"]
    assert env.action_space("left") is env.action_space("left")
    assert env.action_space("left") == env.action_space("right") == gym.spaces.Box(-1, 1, (4,), np.float32)
    assert env.observation_space("left") == env.observation_space("right")
    obs, infos = env.reset(seed=0)
    assert infos["left"]["procedural_state"]["target_point"] == "left"
    assert infos["right"]["procedural_state"]["target_point"] == "right"
    for t in range(3):
        obs, rew, term, trunc, infos = env.step({a: np.zeros(4) for a in env.agents})
        assert rew["left"] == rew["right"]
    assert all(trunc.values()) and env.agents == []
    assert env.state().shape == env.state_space.shape
    with pytest.raises(VLAProError, match="reset"):
        env.step({})
    env.reset(seed=0)
    with pytest.raises(VLAProError, match="lack agents"):
        env.step({"left": np.zeros(4)})
    with pytest.raises(BimanualActionError, match="finite"):
        env.step({"left": np.full(4, np.nan), "right": np.zeros(4)})


def test_aec_form_by_pettingzoo_conversion():
    from pettingzoo.utils.conversions import parallel_to_aec_wrapper

    from vlapro_envs.bimanual import env as aec_env

    env = aec_env("bimanual-dual-place", max_cycles=4)
    assert isinstance(env.unwrapped, parallel_to_aec_wrapper) or isinstance(env.env, parallel_to_aec_wrapper)
    env.reset(seed=0)
    steps = 0
    for agent in env.agent_iter():
        obs, rew, term, trunc, info = env.last()
        assert info["procedural_state"]["action"] == "pick"
        env.step(None if term or trunc else env.action_space(agent).sample())
        steps += 1
    assert steps == 2 * 4 + 2


# -- Gymnasium --------------------------------------------------------------------------------
def test_gym_view_reports_both_arms():
    env = gym.make("VLAPro/bimanual-stack-v0")
    obs, info = env.reset(seed=0)
    assert obs.shape == (86,) and env.action_space.shape == (8,)
    assert info["procedural_state"] == info["arms"]["right"]["procedural_state"]  # stack's primary arm
    assert info["arms"]["left"]["procedural_state"]["subtask"] == "pick up the red block"
    with pytest.raises(ValueError, match=r"shape must be \(8,\), not \(4,\)"):
        env.step(np.zeros(4))
    env.close()


# -- experts and per-arm annotation -----------------------------------------------------------
@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_and_stages_follow_each_arm_d_i(task):
    env = gym.make(f"VLAPro/{task}-v0")
    expert = make_expert(task)
    specs = {side: arm_view(task, side) for side in AGENTS}
    for seed in (0, 1):
        expert.reset()
        obs, info = env.reset(seed=seed)
        trace = {side: [0] for side in AGENTS}
        for _ in range(500):
            obs, _, _, _, info = env.step(expert(obs))
            for side in AGENTS:
                arm = info["arms"][side]
                assert arm["procedural_state"] == specs[side].procedural_states[arm["stage"]].to_dict()
                if arm["stage"] != trace[side][-1]:
                    trace[side].append(arm["stage"])
            if info["success"]:
                break
        assert info["success"], f"{task} seed {seed}"
        for side in AGENTS:  # stages visited in order, the last one on success
            assert trace[side] == sorted(trace[side]) and trace[side][-1] == specs[side].num_stages - 1
    env.close()


def test_expert_drives_the_parallel_env_too():
    env, expert = parallel_env("bimanual-dual-place"), make_expert("bimanual-dual-place")
    obs, infos = env.reset(seed=3)
    for _ in range(300):
        obs, rew, term, trunc, infos = env.step(expert(obs))
        if infos["left"]["success"]:
            break
    assert infos["left"]["success"] and infos["right"]["success"]
    assert rew["left"] == rew["right"] == 10.0


# -- the lazy import and the README example ---------------------------------------------------
def test_base_install_works_without_pettingzoo():
    code = (
        "import sys; sys.modules['pettingzoo'] = None\n"
        "import gymnasium as gym, vlapro_envs\n"
        "gym.make('VLAPro/reach-v0').reset(seed=0)\n"
        "gym.make('VLAPro/bimanual-lift-v0').reset(seed=0)\n"
        "from vlapro_envs.bimanual import parallel_env, PettingZooMissingError\n"
        "try:\n    parallel_env('bimanual-lift')\nexcept PettingZooMissingError as e:\n    print('MISSING', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "MISSING" in out.stdout and "pip install 'vlapro-envs[pettingzoo]'" in out.stdout


README_EXAMPLE = """\
from vlapro_envs.bimanual import parallel_env, make_expert
env, expert = parallel_env("bimanual-handover"), make_expert("bimanual-handover")
obs, infos = env.reset(seed=0)
while env.agents and not infos["left"]["success"]:
    obs, rewards, terminations, truncations, infos = env.step(expert(obs))
"""


def test_readme_example_runs_as_written():
    scope: dict = {}
    exec(compile(README_EXAMPLE, "README", "exec"), scope)
    assert len(README_EXAMPLE.strip().splitlines()) == 5
    assert scope["infos"]["left"]["success"] and scope["infos"]["right"]["procedural_state"]["action"] == "place"


@pytest.mark.parametrize("module", ["vlapro_envs.bimanual", "vlapro_envs.bimanual.catalog", "vlapro_envs.bimanual.gym_env",
                                    "vlapro_envs.bimanual.pettingzoo_env", "vlapro_envs.bimanual.experts", "vlapro_envs.bimanual.inputs",
                                    "vlapro_envs.testing.multiagent"])
def test_docstring_examples_run(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def _teleport(core, name, xyz):
    adr = core.sim._obj_qpos[name]
    core.sim.data.qpos[adr:adr + 7] = [*xyz, 1.0, 0.0, 0.0, 0.0]
    core.sim.data.qvel[:] = 0.0


def test_success_is_the_data_conjunction():
    core = BimanualCore("bimanual-dual-place")
    core.reset(np.random.default_rng(0))
    ga, gb = core.sim.points["goal_a"].copy(), core.sim.points["goal_b"].copy()
    _teleport(core, "block_a", ga)
    core.step(np.zeros((2, 4)))
    assert not core.success  # one block on its goal is half the conjunction
    _teleport(core, "block_b", gb)
    core.step(np.zeros((2, 4)))
    assert core.success and core.reward() == 10.0
    assert core.arm_info("left")["stage"] == core.arm_info("right")["stage"] == 1  # success: last stage of D_i

    stack = BimanualCore("bimanual-stack")
    stack.reset(np.random.default_rng(0))
    goal = stack.sim.points["goal_a"].copy()
    _teleport(stack, "block_a", goal)
    _teleport(stack, "block_b", goal + [0.0, 0.0, 0.04])  # on top, both hands far: the "not touching" terms hold
    stack.step(np.zeros((2, 4)))
    assert stack.success
    _teleport(stack, "block_b", goal + [0.06, 0.0, 0.0])  # beside the red block, not on it
    stack.step(np.zeros((2, 4)))
    assert not stack.success


def test_pixel_observations():
    env = gym.make("VLAPro/bimanual-lift-v0", obs_mode="state+pixels", width=64, height=48)
    obs, _ = env.reset(seed=0)
    assert obs["state"].shape == (86,) and obs["pixels"].shape == (48, 64, 3) and obs["pixels"].std() > 5
    assert env.observation_space.contains(obs)
    env.close()


def test_light_visual_meshes_leave_the_physics_bit_identical():
    from vlapro_envs.bimanual.scene import BimanualSim

    task = get_bimanual_task("bimanual-handover")
    light, full = BimanualSim(task), BimanualSim(task, light_meshes=False)

    def drawn(m):
        return sum(int(m.mesh_facenum[m.geom_dataid[g]]) for g in range(m.ngeom)
                   if m.geom_group[g] < 3 and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH)

    assert drawn(light.model) < 0.5 * drawn(full.model)
    assert np.array_equal(light.model.body_mass, full.model.body_mass)
    assert np.array_equal(light.model.body_inertia, full.model.body_inertia)
    for sim in (light, full):
        sim.reset(np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(60):
        act = rng.uniform(-1, 1, (2, 4))
        light.step(act)
        full.step(act)
    assert np.array_equal(light.data.qpos, full.data.qpos)


def test_carry_success_needs_the_bar_level():
    core = BimanualCore("bimanual-carry")
    core.reset(np.random.default_rng(0))
    goal = core.sim.points["goal"].copy()
    adr = core.sim._obj_qpos["bar"]
    for tilt, expected in ((0.0, True), (np.radians(45), False)):
        # the bar's centre on the goal, rotated about y by `tilt` (one end up), at rest
        core.sim.data.qpos[adr:adr + 7] = [*goal, np.cos(tilt / 2), 0.0, np.sin(tilt / 2), 0.0]
        core.sim.data.qvel[:] = 0.0
        mujoco.mj_forward(core.sim.model, core.sim.data)
        core.sim._refresh()
        core._observe(reset=False)
        assert core.success is expected, tilt


@pytest.mark.parametrize("kw, match", [({"width": 0}, "width must be an int"), ({"width": "64"}, "width"),
                                       ({"terminate_on_success": "no"}, "True or False")])
def test_bad_constructor_arguments_get_the_suites_typed_error(kw, match):
    from vlapro_envs.bimanual.gym_env import BimanualGymEnv
    from vlapro_envs.errors import ConfigError

    with pytest.raises(ConfigError, match=match):
        BimanualGymEnv("bimanual-handover", **kw)


# -- success as SB3 reads it, and the first frame (issue 39 item 3) ---------------------------
def test_is_success_in_info_of_both_views():
    env = gym.make("VLAPro/bimanual-dual-place-v0")
    _, info = env.reset(seed=3)
    assert info["is_success"] is False
    par, expert = parallel_env("bimanual-dual-place"), make_expert("bimanual-dual-place")
    obs, infos = par.reset(seed=3)
    assert all(infos[a]["is_success"] is False for a in AGENTS)
    while par.agents and not infos["left"]["success"]:
        obs, _, _, _, infos = par.step(expert(obs))
    assert all(infos[a]["is_success"] is True for a in AGENTS)
    env.close()
    par.close()


def _succeed_then_leave(view, core) -> list:
    """Both blocks put on their goals (success), then one taken back (success left) until the horizon
    (3 steps) ends the episode: the infos of the primary arm (the Gymnasium view's) or of ``left``."""
    goals = {name: core.sim.points[goal].copy() for name, goal in (("block_a", "goal_a"), ("block_b", "goal_b"))}
    start = core.sim.points["block_a"].copy()
    zeros = np.zeros(8) if isinstance(view, gym.Env) else {a: np.zeros(4) for a in AGENTS}
    infos = []
    for place in (goals, {"block_a": start}, {}):
        for name, xyz in place.items():
            _teleport(core, name, xyz)
        out = view.step(zeros)
        infos.append(out[4] if isinstance(view, gym.Env) else out[4]["left"])
        done = (out[2] or out[3]) if isinstance(view, gym.Env) else not view.agents
    assert done and [i["success"] for i in infos] == [True, False, False], [i["success"] for i in infos]
    return infos


@pytest.mark.parametrize("mode, counts", [("ever", True), ("final", False)])
def test_success_mode_decides_whether_an_episode_that_left_success_counts(mode, counts):
    """info["is_success"] at the last step (what SB3's success rate reads), as the single-arm env's success_mode:
    'ever' (the default) counts an episode that succeeded and then left success, 'final' does not; both views."""
    from vlapro_envs.bimanual.gym_env import BimanualGymEnv

    envs = [gym.make("VLAPro/bimanual-dual-place-v0", max_episode_steps=3, success_mode=mode),
            parallel_env("bimanual-dual-place", max_cycles=3, success_mode=mode)]
    for view in envs:
        _, info = view.reset(seed=0)
        assert not (info if isinstance(view, gym.Env) else info["left"])["is_success"]
        core = view.unwrapped.core if isinstance(view, gym.Env) else view.core
        infos = _succeed_then_leave(view, core)
        assert [i["is_success"] for i in infos] == [True, counts, counts]
        _, info = view.reset(seed=0)  # the flag starts over at every reset
        assert (info if isinstance(view, gym.Env) else info["left"])["is_success"] is False
        view.close()
    assert BimanualGymEnv("bimanual-lift").core.success_mode == "ever"  # the single-arm env's default


def test_a_bad_success_mode_is_refused_naming_the_allowed_ones():
    from vlapro_envs.bimanual.gym_env import BimanualGymEnv
    from vlapro_envs.errors import ConfigError

    for make in (BimanualGymEnv, parallel_env, lambda task, **kw: gym.make("VLAPro/bimanual-seen-v0", **kw)):
        with pytest.raises(ConfigError, match="success_mode must be one of 'ever', 'final'; got 'any'"):
            make("bimanual-handover", success_mode="any")


def test_sb3_counts_a_bimanual_success():
    """SB3 takes the success rate from info["is_success"] of each finished episode (Monitor, rollout/success_rate)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make("VLAPro/bimanual-dual-place-v0", terminate_on_success=True))
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=8, device="cpu")
    expert = make_expert("bimanual-dual-place")
    obs, info = env.reset(seed=3)
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(expert(obs))
        done = terminated or truncated
    model._setup_learn(total_timesteps=1)  # what learn() does first: makes the episode buffers
    model._update_info_buffer([info], np.array([done]))  # what collect_rollouts calls at every step
    assert list(model.ep_success_buffer) == [1.0]
    env.close()


def test_check_env_passes_on_pixel_observations():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("VLAPro/bimanual-handover-v0", obs_mode="pixels")  # 224 px, as the report
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_a_frame_is_a_function_of_the_state(task):
    """The goal markers are placed before the frame is drawn: reset(seed=s) gives one first frame
    whatever came before, and a frame after a step shows this step's goals."""
    env = gym.make(f"VLAPro/{task}-v0", obs_mode="pixels", width=48, height=48)
    core = env.unwrapped.core
    first, _ = env.reset(seed=123)
    env.reset(seed=7)
    again, _ = env.reset(seed=123)
    assert np.array_equal(first, again)
    rng = np.random.default_rng(0)
    for _ in range(3):
        frame = env.step(rng.uniform(-1, 1, 8))[0]
        mujoco.mj_forward(core.sim.model, core.sim.data)  # recompute everything, then draw the same state again
        assert np.array_equal(frame, env.unwrapped._frame())
    env.close()


def test_check_bad_agent_actions_catches_lax_and_leaky_envs():
    from vlapro_envs.bimanual.pettingzoo_env import BimanualParallelEnv
    from vlapro_envs.testing import ConformanceError
    from vlapro_envs.testing.multiagent import check_bad_agent_actions

    class Lax(BimanualParallelEnv):  # the old behaviour: extra keys ignored
        def step(self, actions):
            if isinstance(actions, dict):
                actions = {a: actions[a] for a in self.agents if a in actions}
            return super().step(actions)

    class Leaky(BimanualParallelEnv):  # refuses, but only after moving the arms
        def step(self, actions):
            if not isinstance(actions, dict) or set(actions) != set(self.agents) or any(
                    not np.all(np.isfinite(np.asarray(v, dtype=float))) or np.shape(v) != (4,) for v in actions.values()):
                self.core.step(np.ones((2, 4)))
                raise ValueError("bad action")
            return super().step(actions)

    with pytest.raises(ConformanceError, match="an unknown agent key.*got no error"):
        check_bad_agent_actions(lambda: Lax("bimanual-lift"))
    with pytest.raises(AssertionError, match="refused actions"):
        check_bad_agent_actions(lambda: Leaky("bimanual-lift"))
    check_bad_agent_actions(lambda: parallel_env("bimanual-lift"))
