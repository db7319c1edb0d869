"""The scripted stacking demonstrator, stacking demo sets and their validation."""

import dataclasses

import numpy as np
import pytest
import torch

import envs  # noqa: F401  (registers FetchStack*)
from demos.collect import collect
from demos.collect import main as collect_main
from demos.scripted import DEFAULT_QUALITY, StackDemonstrator, StackQuality, make_demonstrator
from torchrl_demo.data.demos import DemoSetError, load_demo_set, save_demo_set
from torchrl_demo.envs import FetchEnv, stack_obs_dim

pytestmark = pytest.mark.mujoco

# Success of the first 20 default-quality demos of --seed 0 (the first 20 of the documented sets in
# demos/README.md). Tolerance 0.15 (3 of 20 episodes): MuJoCo contacts may differ across machines
# and library versions; the demonstrator must stay mostly successful, and imperfect.
FIXED_SEED_SUCCESS = {"FetchStack2-v0": 0.95, "FetchStack3-v0": 0.85}
TOLERANCE = 0.15


@pytest.fixture(scope="module")
def stack2():
    return collect("FetchStack2-v0", 20, quality=DEFAULT_QUALITY["FetchStack2-v0"], seed=0, progress=False)[0]


def _success(episodes) -> float:
    return float(episodes["next", "is_success"][:, -1].mean())


def test_stack2_success_on_fixed_seeds(stack2):
    assert stack2.shape == (20, 50)
    assert _success(stack2) == pytest.approx(FIXED_SEED_SUCCESS["FetchStack2-v0"], abs=TOLERANCE)
    # the recorded rewards are the env's sparse rewards: 1 exactly when every block is at its goal
    assert torch.equal(stack2["next", "reward"][..., 0], stack2["next", "is_success"])


def test_stack3_success_on_fixed_seeds():
    episodes, _, _ = collect("FetchStack3-v0", 20, quality=DEFAULT_QUALITY["FetchStack3-v0"], seed=0, progress=False)
    assert episodes.shape == (20, 100)
    assert _success(episodes) == pytest.approx(FIXED_SEED_SUCCESS["FetchStack3-v0"], abs=TOLERANCE)


def test_collection_is_deterministic_per_seed(stack2):
    again, _, _ = collect("FetchStack2-v0", 2, quality=DEFAULT_QUALITY["FetchStack2-v0"], seed=0, progress=False)
    assert torch.equal(again["action"], stack2["action"][:2])
    assert torch.equal(again["sim_state"], stack2["sim_state"][:2])
    other, _, _ = collect("FetchStack2-v0", 2, quality=DEFAULT_QUALITY["FetchStack2-v0"], seed=1, progress=False)
    assert not torch.equal(other["observation"][:, 0], stack2["observation"][:2, 0])


def test_step_reward_id_records_the_same_demos_with_step_rewards(stack2):
    """FetchStack2Step-v0 is the same world: the same seeds give the same demonstrations; only the
    recorded reward is the step reward -1 + (blocks within 5 cm)."""
    step, _, _ = collect("FetchStack2Step-v0", 2, quality=DEFAULT_QUALITY["FetchStack2Step-v0"], seed=0, progress=False)
    assert torch.equal(step["action"], stack2["action"][:2])
    within = (step["next", "achieved_goal"] - step["next", "desired_goal"]).reshape(2, 50, 2, 3).norm(dim=-1) < 0.05
    assert torch.equal(step["next", "reward"][..., 0], within.sum(-1).float() - 1)
    # block A starts on its goal (0: one block placed), B arrives there (1: both)
    assert step["next", "reward"][:, 0].eq(0).all() and step["next", "reward"][:, -1].eq(1).all()


def test_actions_are_a_function_of_observation_and_goal_only():
    """Replaying plain numpy copies of an episode's observations to a fresh demonstrator of the same
    seed gives the same actions: nothing else (no simulator state) enters its decisions."""
    import gymnasium as gym

    env = gym.make("FetchStack2-v0")
    live = make_demonstrator("FetchStack2-v0", seed=7)
    obs, _ = env.reset(seed=3)
    inputs, actions = [], []
    for _ in range(50):
        plain = (np.array(obs["observation"].tolist()), np.array(obs["desired_goal"].tolist()))
        inputs.append(plain)
        actions.append(live.act(*plain))
        obs, *_ = env.step(actions[-1])
    env.close()
    replay = make_demonstrator("FetchStack2-v0", seed=7)
    for (observation, goal), action in zip(inputs, actions):
        np.testing.assert_array_equal(replay.act(observation, goal), action)


def _hand_built(grip, blocks, goals):
    """A stacking observation from positions only (velocities and rotations zero)."""
    grip = np.asarray(grip, dtype=np.float64)
    parts = [grip, np.zeros(3), np.full(2, 0.05), np.zeros(2)]
    for pos in blocks:
        pos = np.asarray(pos, dtype=np.float64)
        parts += [pos, np.zeros(3), np.zeros(3), np.zeros(3), pos - grip]
    return np.concatenate(parts), np.concatenate([np.asarray(g, dtype=np.float64) for g in goals])


def test_hand_built_observations_without_an_env():
    exact = StackQuality(action_noise=0.0, hesitation=0.0, drop=0.0, grasp_error=0.0, place_error=0.0)
    a, b = np.array([1.30, 0.70, 0.425]), np.array([1.20, 0.90, 0.425])
    goals = [a, a + [0, 0, 0.05]]
    demo = StackDemonstrator(exact, seed=0, n_blocks=2)
    action = demo.act(*_hand_built([1.34, 0.75, 0.53], [a, b], goals))
    # goes for B (A is already at its goal): towards it in x and y, fingers open
    assert demo.block == 1 and action[0] < 0 and action[1] > 0 and action[3] == 1.0
    # the tower is complete: holds still with open fingers
    done = StackDemonstrator(exact, seed=0, n_blocks=2)
    action = done.act(*_hand_built([1.30, 0.70, 0.60], [a, goals[1]], goals))
    np.testing.assert_array_equal(action, [0.0, 0.0, 0.0, 1.0])
    # a 3-block observation for a 2-block demonstrator is refused, naming both sizes
    wrong_size = rf"observation must have shape \({stack_obs_dim(2)},\), got \({stack_obs_dim(3)},\)"
    with pytest.raises(ValueError, match=wrong_size):
        demo.act(*_hand_built([1.34, 0.75, 0.53], [a, b, b + 0.1], goals + [a]))
    with pytest.raises(ValueError, match=r"desired_goal must have shape \(6,\), got \(3,\)"):
        demo.act(_hand_built([1.34, 0.75, 0.53], [a, b], goals)[0], a)


def test_grasp_error_grows_with_yaw_and_reach():
    """The grasp offset is a person's: larger for a block turned away from the fingers or far away."""
    q = StackQuality(grasp_error=0.004)
    a = np.array([1.34, 0.75, 0.425])

    def offsets(block, yaw):
        demo = StackDemonstrator(q, seed=0, n_blocks=2)
        obs, goal = _hand_built([1.34, 0.75, 0.53], [a, block], [a, a + [0, 0, 0.05]])
        obs[10 + 15 + 5] = yaw  # block B's rotation about z
        out = []
        for _ in range(400):
            demo.reset()
            demo.act(obs, goal)
            out.append(demo.grasp_offset[:2])
        return np.std(out)

    near, far = np.array([1.34, 0.85, 0.425]), np.array([1.50, 0.60, 0.425])
    assert offsets(near, np.pi / 4) > 1.8 * offsets(near, 0.0)
    assert offsets(far, 0.0) > 1.4 * offsets(near, 0.0)
    assert offsets(near, np.pi / 2) == pytest.approx(offsets(near, 0.0), rel=0.2)  # a cube: 90 degrees is aligned


def test_cli_only_success_and_block_count_validation(tmp_path):
    out = tmp_path / "stack2"
    # a clumsy demonstrator (large grasp errors) fails some episodes; --only-success keeps the others
    meta = collect_main(
        [
            "--task",
            "FetchStack2-v0",
            "--episodes",
            "2",
            "--out",
            str(out),
            "--only-success",
            "--grasp-error",
            "0.02",
            "--no-progress",
        ]
    )
    assert meta["num_episodes"] == 2 and meta["success_rate"] == 1.0 and meta["attempts"] > 2
    assert meta["generator"]["only_success"] and meta["generator"]["name"] == "demos.scripted.StackDemonstrator"
    clumsy = dataclasses.replace(DEFAULT_QUALITY["FetchStack2-v0"], grasp_error=0.02)
    assert meta["generator"]["quality"] == clumsy.to_dict()
    episodes, _ = load_demo_set(out, task="FetchStack2-v0", env=FetchEnv("FetchStack2-v0"))
    assert episodes.shape == (2, 50) and (episodes["next", "is_success"][:, -1] == 1).all()
    with pytest.raises(DemoSetError, match="a 2-block demo set, the task has 4 blocks"):
        load_demo_set(out, task="FetchStack4-v0")
    with pytest.raises(DemoSetError, match="the same 2 blocks and world, but its recorded rewards are sparse ones"):
        load_demo_set(out, task="FetchStack2Step-v0")
    other_env = r"shape \[40\], the env gives \[55\] \(a 2-block demo set, the env has 3 blocks\)"
    with pytest.raises(DemoSetError, match=other_env):
        load_demo_set(out, env=FetchEnv("FetchStack3-v0"))
    # a set whose shapes are another block count's than its task's is refused when written
    other_task = r"entry 'observation' has per-step shape \[40\], but FetchStack3-v0 \(3 blocks\)"
    with pytest.raises(DemoSetError, match=other_task):
        save_demo_set(tmp_path / "bad", episodes, task="FetchStack3-v0", generator={}, seed=0)


def test_cli_refuses_bad_quality_flags(tmp_path, capsys):
    with pytest.raises(SystemExit):
        collect_main(["--task", "FetchPush-v4", "--out", str(tmp_path / "p"), "--release-height", "0.01"])
    assert "--release-height: only for the FetchStack* tasks" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect_main(["--task", "FetchStack2-v0", "--out", str(tmp_path / "s"), "--grasp-error", "-0.01"])
    assert "grasp_error must be a finite number >= 0.0, got -0.01" in capsys.readouterr().err
    assert not (tmp_path / "p").exists() and not (tmp_path / "s").exists()
