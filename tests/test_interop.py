"""The suite as the ecosystem uses it: async pixel vector envs under every start method, no env var
changed, human rendering without a display, pickle and deepcopy, is_success for SB3, editable
registration in SubprocVecEnv workers, RecordVideo."""

from __future__ import annotations

import copy
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import warnings

import gymnasium as gym
import numpy as np
import pytest

import vlapro_envs  # noqa: F401
from vlapro_envs.envstate import EnvCopyError, restore, snapshot
from vlapro_envs.rendering import RenderBackendError

CLEAN_ENV = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")}


def _run(code: str, timeout: int = 180) -> subprocess.CompletedProcess:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                         timeout=timeout, env=CLEAN_ENV, cwd=os.path.dirname(__file__))
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def test_async_pixel_vector_envs_under_every_start_method_and_subproc_workers_without_import():
    """The GL context is made in each worker at its first frame, so fork, spawn and forkserver all
    work; the ids are registered by the .pth hook (wheel and editable installs), so neither these
    workers nor SB3's SubprocVecEnv workers (forkserver) need ``import vlapro_envs``."""
    site = [p for p in sys.path if p.endswith("site-packages")]
    if not any(os.path.exists(os.path.join(p, "vlapro_envs_autoregister.pth")) for p in site):
        pytest.skip("the package is not installed (neither wheel nor editable)")
    out = _run("""
        import sys
        import gymnasium as gym, numpy as np
        if __name__ == "__main__":
            for ctx in ("fork", "spawn", "forkserver"):
                envs = gym.make_vec("VLAPro/reach-v0", num_envs=2, vectorization_mode="async",
                                    vector_kwargs={"context": ctx}, obs_mode="pixels", width=32, height=32)
                obs, _ = envs.reset(seed=0)
                for _ in range(2):
                    obs, *_ = envs.step(envs.action_space.sample())
                assert obs.shape == (2, 32, 32, 3) and obs.dtype == np.uint8 and obs.std() > 5, obs.std()
                envs.close()
                print(ctx, "ok")
            from stable_baselines3.common.env_util import make_vec_env
            from stable_baselines3.common.vec_env import SubprocVecEnv
            venv = make_vec_env("VLAPro/reach-v0", n_envs=2, vec_env_cls=SubprocVecEnv)
            obs = venv.reset()
            venv.step(np.stack([venv.action_space.sample() for _ in range(2)]))
            venv.close()
            print("subproc", obs.shape[0], obs.shape[1])
    """)
    assert out.stdout.split() == ["fork", "ok", "spawn", "ok", "forkserver", "ok", "subproc", "2", "39"]


def test_building_and_rendering_change_no_environment_variable():
    out = _run("""
        import os
        before = dict(os.environ)
        import gymnasium as gym, vlapro_envs
        env = gym.make("VLAPro/reach-v0", obs_mode="pixels", width=32, height=32)
        assert env.unwrapped._renderer is not None and not env.unwrapped._renderer.is_open  # lazy
        obs, _ = env.reset(seed=0)
        assert env.unwrapped._renderer.is_open and obs.std() > 5
        env.close()
        print(sorted(set(before.items()) ^ set(os.environ.items())))
    """)
    assert out.stdout.strip() == "[]"


def test_human_rendering_without_a_display_raises_a_typed_error(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RenderBackendError, match="MUJOCO_GL") as err:
        gym.make("VLAPro/reach-v0", render_mode="human")
    assert "rgb_array" in str(err.value) and isinstance(err.value, RuntimeError)


def test_is_success_beside_success():
    env = gym.make("VLAPro/reach-v0")
    _, info = env.reset(seed=0)
    assert info["is_success"] is info["success"] is False
    *_, info = env.step(env.action_space.sample())
    assert info["is_success"] == info["success"]
    env.close()


@pytest.mark.parametrize("obs_mode", ["state", "state+pixels"])
def test_pickle_and_deepcopy_continue_the_episode_exactly(obs_mode):
    env = gym.make("VLAPro/pick-place-v0", obs_mode=obs_mode, width=32, height=32)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(15):
        env.step(rng.uniform(-1, 1, 4))
    twins = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for _ in range(15):
        a = rng.uniform(-1, 1, 4)
        ref = env.step(a)
        for twin in twins:
            got = twin.step(a)
            for x, y in zip(ref[:4], got[:4]):
                if isinstance(x, dict):
                    for k in x:
                        np.testing.assert_array_equal(x[k], y[k])
                else:
                    np.testing.assert_array_equal(x, y)
            assert ref[4] == got[4]
    for e in (env, *twins):
        e.close()


def test_next_reset_after_copy_matches():
    env = gym.make("VLAPro/reach-v0")
    env.reset(seed=3)
    twin = copy.deepcopy(env)
    np.testing.assert_array_equal(env.reset()[0], twin.reset()[0])  # same generator state, same draw


def test_family_env_and_closed_env_pickle():
    env = gym.make("VLAPro/press-unseen-v0")
    env.reset(seed=0)
    clone = pickle.loads(pickle.dumps(env))
    a = np.array([0.1, 0.2, -0.3, 0.0])
    np.testing.assert_array_equal(env.step(a)[0], clone.step(a)[0])
    assert clone.unwrapped.current_task == env.unwrapped.current_task
    env.close()
    closed = pickle.loads(pickle.dumps(env.unwrapped._current))
    with pytest.raises(Exception, match="closed"):
        closed.reset()


def test_a_state_that_does_not_fit_raises_env_copy_error():
    reach = gym.make("VLAPro/reach-v0").unwrapped
    reach.reset(seed=0)
    other = gym.make("VLAPro/drawer-open-v0").unwrapped  # another model: other sizes
    with pytest.raises(EnvCopyError, match="does not fit"):
        restore(other, snapshot(reach))


def test_sb3_eval_callback_and_ppo_log_success():
    """SB3 reads info['is_success']: EvalCallback records eval/success_rate, PPO rollout/success_rate."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make("VLAPro/reach-v0", max_episode_steps=16))
    eval_env = Monitor(gym.make("VLAPro/reach-v0", max_episode_steps=16))
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    logged: dict[str, float] = {}
    logger = configure(None, [])
    record = logger.record

    def spy(key, value, exclude=None):
        logged[key] = value
        record(key, value, exclude)

    logger.record = spy
    model.set_logger(logger)
    callback = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=32, verbose=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.learn(total_timesteps=64, callback=callback)
    assert "eval/success_rate" in logged and 0.0 <= logged["eval/success_rate"] <= 1.0
    assert "rollout/success_rate" in logged


def test_record_video_with_the_video_extra(tmp_path):
    pytest.importorskip("moviepy", reason="the [video] extra (gymnasium[other]) is not installed")
    env = gym.wrappers.RecordVideo(gym.make("VLAPro/reach-v0", render_mode="rgb_array", width=64, height=64,
                                            max_episode_steps=10), str(tmp_path), disable_logger=True)
    env.reset(seed=0)
    for _ in range(10):
        env.step(env.action_space.sample())
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 1000


def _gl_library(backend: str) -> bool:
    import ctypes.util

    return ctypes.util.find_library({"egl": "EGL", "osmesa": "OSMesa"}[backend]) is not None


@pytest.mark.parametrize("backend", ["egl", "osmesa"])
def test_async_pixel_vector_envs_fork_after_the_parent_rendered(backend):
    """The parent renders, then forks AsyncVectorEnv workers: each makes its own display/screen and
    draws the parent's frames bit for bit; the parent still renders. A fork of a fork that rendered
    (EGL: no fresh display left) raises RenderBackendError instead of hanging; OSMesa forks at any depth."""
    if not _gl_library(backend):
        pytest.skip(f"lib{'EGL' if backend == 'egl' else 'OSMesa'} is not installed")
    code = """
        import os, signal
        import gymnasium as gym, numpy as np, vlapro_envs
        from vlapro_envs.rendering import RenderBackendError
        kw = dict(obs_mode="pixels", width=32, height=32)
        env = gym.make("VLAPro/reach-v0", **kw)
        frames = [env.reset(seed=s)[0] for s in (1, 2)]
        envs = gym.make_vec("VLAPro/reach-v0", num_envs=2, vectorization_mode="async",
                            vector_kwargs={"context": "fork"}, **kw)
        obs, _ = envs.reset(seed=1)
        assert (obs == np.stack(frames)).all(), "the workers' frames differ from the parent's"
        envs.step(envs.action_space.sample())
        envs.close()
        assert (env.reset(seed=1)[0] == frames[0]).all(), "the parent no longer renders its frame"
        print("vector ok")
        pid = os.fork()
        if pid == 0:
            signal.alarm(60)
            child = gym.make("VLAPro/reach-v0", **kw)
            assert (child.reset(seed=2)[0] == frames[1]).all()
            grand = os.fork()
            if grand == 0:
                signal.alarm(60)
                try:
                    ok = (gym.make("VLAPro/reach-v0", **kw).reset(seed=1)[0] == frames[0]).all()
                    os._exit(0 if ok else 3)
                except RenderBackendError as exc:
                    os._exit(4 if "spawn" in str(exc) else 5)
            os._exit(os.waitstatus_to_exitcode(os.waitpid(grand, 0)[1]))
        print("grandchild", os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]))
        env.close()
    """
    env = {**CLEAN_ENV, "MUJOCO_GL": backend}
    # its own process group: on a hang the forked workers are killed with it, not left behind
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=os.path.dirname(__file__),
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, _ = proc.communicate()
        pytest.fail(f"fork after render hangs with MUJOCO_GL={backend}; printed {stdout!r}")
    assert proc.returncode == 0, stderr[-3000:]
    expected_grandchild = {"egl": "4", "osmesa": "0"}[backend]
    assert stdout.split() == ["vector", "ok", "grandchild", expected_grandchild], (stdout, stderr[-2000:])


def _succeed_then_drift(success_mode: str) -> tuple[list[dict], dict]:
    """Reach with the expert until success, then drive the hand away until the TimeLimit ends it."""
    from vlapro_envs.experts import make_expert

    env = gym.make("VLAPro/reach-v0", max_episode_steps=120, success_mode=success_mode)
    expert = make_expert("reach")
    obs, info = env.reset(seed=0)
    infos, succeeded = [info], False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while True:
            action = np.array([0.0, 0.0, 1.0, 0.0]) if succeeded else expert(obs)
            obs, _, terminated, truncated, info = env.step(action)
            infos.append(info)
            succeeded = succeeded or info["success"]
            if terminated or truncated:
                break
    copied = copy.deepcopy(env.unwrapped)
    env.close()
    return infos, {"copy_is_success": copied.step(np.zeros(4))[4]["is_success"]}


def test_sb3_success_rate_counts_an_episode_that_succeeded_then_drifted_off():
    """SB3 reads info['is_success'] at the episode's last step (its rollout/success_rate buffer): with
    success_mode='ever' (default) an episode that succeeded at step ~40 and ended off the goal counts;
    with 'final' it does not; info['success'] stays the current step's in both."""
    from collections import deque

    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import safe_mean

    from vlapro_envs.testing import check_annotation

    rates = {}
    for mode in ("ever", "final"):
        infos, extra = _succeed_then_drift(mode)
        assert any(i["success"] for i in infos) and not infos[-1]["success"], "the episode must succeed, then drift off"
        for info in infos:
            check_annotation(info)  # the suite's info contract holds in both modes
        first = next(k for k, i in enumerate(infos) if i["success"])
        flags = [i["is_success"] for i in infos]
        if mode == "ever":
            assert flags == [False] * first + [True] * (len(infos) - first) and extra["copy_is_success"] is True
        else:
            assert flags == [i["success"] for i in infos]
        model = PPO("MlpPolicy", gym.make("VLAPro/reach-v0"), n_steps=16, batch_size=16, device="cpu")
        model.ep_info_buffer, model.ep_success_buffer = deque(maxlen=100), deque(maxlen=100)  # as learn() sets them
        model._update_info_buffer([infos[-1]], np.array([True]))  # what SB3 does at every finished episode
        rates[mode] = safe_mean(model.ep_success_buffer)
    assert rates == {"ever": 1.0, "final": 0.0}
    _, info = gym.make("VLAPro/reach-v0").reset(seed=0)
    assert info["is_success"] is False  # and the flag starts over at every reset
    with pytest.raises(ValueError, match="success_mode"):
        gym.make("VLAPro/reach-v0", success_mode="any")
