"""Scripted demonstrators, the collection CLI, and replay from recorded simulator states."""

import numpy as np
import pytest
import torch

from demos.collect import collect
from demos.collect import main as collect_main
from demos.scripted import DEFAULT_QUALITY
from torchrl_demo.data.demos import DemoSetError, load_demo_set
from torchrl_demo.envs import FETCH_TASKS, FetchEnv
from torchrl_demo.envs.sim_state import get_sim_state, set_sim_state

pytestmark = pytest.mark.mujoco

# Success of 100 default-quality demos, --seed 0 (demos/README.md).
DOCUMENTED = {"FetchReach-v4": 1.00, "FetchPush-v4": 0.73, "FetchPickAndPlace-v4": 0.87, "FetchSlide-v4": 0.04}


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(DOCUMENTED))
def test_default_quality_success_rates(task):
    episodes, stats, _ = collect(task, 100, quality=DEFAULT_QUALITY[task], seed=0, progress=False)
    rate = float(episodes["next", "is_success"][:, -1].mean())
    assert rate == pytest.approx(DOCUMENTED[task], abs=0.05), rate


def test_collection_is_deterministic_and_only_success_filters():
    a, _, _ = collect("FetchPush-v4", 3, quality=DEFAULT_QUALITY["FetchPush-v4"], seed=5, progress=False)
    b, _, _ = collect("FetchPush-v4", 3, quality=DEFAULT_QUALITY["FetchPush-v4"], seed=5, progress=False)
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["sim_state"], b["sim_state"])
    ok, stats, _ = collect(
        "FetchSlide-v4", 2, quality=DEFAULT_QUALITY["FetchSlide-v4"], seed=0, only_success=True, progress=False
    )
    assert (ok["next", "is_success"][:, -1] == 1).all() and stats["attempts"] > 2


def test_cli_writes_a_set_that_loads_against_its_env(tmp_path):
    meta = collect_main(["--task", "FetchReach-v4", "--episodes", "3", "--out", str(tmp_path / "reach"), "--no-progress"])
    assert meta["num_episodes"] == 3 and meta["generator"]["quality"] == DEFAULT_QUALITY["FetchReach-v4"].to_dict()
    assert meta["versions"]["mujoco"] and meta["seed"] == 0
    episodes, _ = load_demo_set(tmp_path / "reach", task="FetchReach-v4", env=FetchEnv("FetchReach-v4"))
    assert episodes.shape == (3, 50)
    with pytest.raises(DemoSetError, match=r"entry 'observation' has per-step shape \[10\], the env gives \[25\]"):
        load_demo_set(tmp_path / "reach", env=FetchEnv("FetchPush-v4"))


@pytest.mark.parametrize("task", FETCH_TASKS)
def test_restored_state_reproduces_observation_and_trajectory(task):
    import gymnasium as gym

    episodes, _, _ = collect(task, 1, quality=DEFAULT_QUALITY[task], seed=3, progress=False)
    ep = episodes[0]
    env = gym.make(task)
    env.reset(seed=123)  # a different episode, then jump into the recorded one
    for t in (0, 1, 20, 49):
        obs = set_sim_state(env, ep["sim_state"][t].numpy(), ep["sim_goal"][t].numpy())
        # the goal exactly; the observation within 3e-3: Fetch reads site positions that mj_step
        # computed before its last substep (up to 2.5 mm behind), set_sim_state's mj_forward
        # computes them for the state itself. The simulator state itself is exact.
        np.testing.assert_array_equal(obs["desired_goal"].astype(np.float32), ep["desired_goal"][t].numpy())
        np.testing.assert_allclose(obs["observation"].astype(np.float32), ep["observation"][t].numpy(), atol=3e-3, rtol=0)
        np.testing.assert_allclose(obs["achieved_goal"].astype(np.float32), ep["achieved_goal"][t].numpy(), atol=3e-3, rtol=0)
        assert np.array_equal(get_sim_state(env), ep["sim_state"][t].numpy())
    # replaying the recorded actions from the first state reproduces the whole trajectory exactly
    set_sim_state(env, ep["sim_state"][0].numpy(), ep["sim_goal"][0].numpy())
    for t in range(50):
        obs, reward, *_ = env.step(ep["action"][t].numpy())
        np.testing.assert_array_equal(obs["observation"].astype(np.float32), ep["next", "observation"][t].numpy())
        assert np.float32(reward) == ep["next", "reward"][t, 0]
    with pytest.raises(ValueError, match="state must have shape"):
        set_sim_state(env, np.zeros(3), ep["sim_goal"][0].numpy())


def test_render_writes_gifs(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import gymnasium as gym, gymnasium_robotics; gym.register_envs(gymnasium_robotics); "
            "e = gym.make('FetchReach-v4', render_mode='rgb_array'); e.reset(); assert e.render().shape[-1] == 3",
        ],
        env=env,
        capture_output=True,
    )
    if probe.returncode != 0:
        pytest.skip(f"no headless OpenGL here (MUJOCO_GL={env['MUJOCO_GL']})")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "demos.collect",
            "--task",
            "FetchReach-v4",
            "--episodes",
            "2",
            "--out",
            str(tmp_path / "r"),
            "--render",
            "1",
            "--no-progress",
        ],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "1 GIFs" in out
    import imageio.v2 as imageio

    frames = imageio.mimread(tmp_path / "r" / "demo_000.gif")
    assert len(frames) == 51 and frames[0].ndim == 3


def test_demos_feed_the_normaliser():
    from torchrl_demo.data.demos import make_demo_buffer
    from torchrl_demo.envs import fetch_reward_fn
    from torchrl_demo.modules import make_actor_critic
    from torchrl_demo.trainers import update_normalizers

    demos, _, _ = collect("FetchPush-v4", 2, quality=DEFAULT_QUALITY["FetchPush-v4"], seed=0, progress=False)
    # seeded: the normaliser sees a HER sample (100 rows drawn with replacement) of the 100 demo rows
    buffer = make_demo_buffer(demos, fetch_reward_fn("FetchPush-v4"), batch_size=32, generator=torch.Generator().manual_seed(0))
    _, actor, _ = make_actor_critic(25, 3, -torch.ones(4), torch.ones(4), hidden=(8,))
    update_normalizers(actor, buffer.sampler, demos.reshape(-1))
    assert int(actor.obs_norm.count) == 100 and int(actor.goal_norm.count) == 100
    assert torch.allclose(actor.obs_norm.mean, demos["observation"].reshape(-1, 25).mean(0), atol=0.05)
