"""DemoStateReset: resets to demonstration states, exact, at rate p, inside collectors and workers."""

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from demos.collect import record_episode
from demos.scripted import DEFAULT_QUALITY, make_demonstrator
from torchrl_demo.data.demos import save_demo_set
from torchrl_demo.envs import DemoStateReset, FetchEnv, make_fetch_env
from torchrl_demo.envs.sim_state import get_sim_state

pytestmark = pytest.mark.mujoco
TASK = "FetchPickAndPlace-v4"
TOL = 1e-2  # observation after a restore vs the recorded one (see check_restored)


class RandomActor:
    """A 'demonstrator' of random actions (any task), seeded: enough for a demo set with simulator
    states (also used by tests/recipes)."""

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def reset(self):
        pass

    def act(self, obs, goal):
        return self.rng.uniform(-1, 1, 4).astype(np.float32)


def demo_set(path, task, demonstrator, episodes=3):
    import gymnasium as gym

    import envs  # noqa: F401  (registers the stacking tasks)
    from torchrl_demo.envs.fetch import register_fetch_envs

    register_fetch_envs()
    env = gym.make(task)
    eps = torch.stack([record_episode(env, demonstrator, seed=100 + i)[0] for i in range(episodes)])
    env.close()
    save_demo_set(path, eps, task=task, generator={"name": "test"}, seed=0)
    return eps


@pytest.fixture(scope="module")
def pick_demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos") / "pp"
    return path, demo_set(path, TASK, make_demonstrator(TASK, DEFAULT_QUALITY[TASK], seed=0))


def check_restored(env, transform, demos, out):
    """Every demo start of the latest reset is the recorded simulator state exactly, its goal the
    demo's final achieved goal, and its observation the one the env computes for that state."""
    import gymnasium as gym

    from torchrl_demo.envs.sim_state import set_sim_state

    assert transform.last
    T = demos.shape[1]
    fresh = gym.make(env.gym_envs[0].spec)
    fresh.reset(seed=0)
    for copy, ep, t in transform.last:
        # state t < T is the one before step t; t == T the final one
        rec = demos[ep, t] if t < T else demos[ep, T - 1]["next"]
        assert np.array_equal(get_sim_state(env.gym_envs[copy]), rec["sim_state"].numpy())
        row = out[copy] if out.batch_size else out
        final = demos["next", "achieved_goal"][ep, -1]
        assert torch.equal(row["desired_goal"], final)
        expected = set_sim_state(fresh, rec["sim_state"].numpy(), final.double().numpy())
        for key in ("observation", "achieved_goal"):
            assert torch.equal(row[key], torch.as_tensor(expected[key], dtype=torch.float32)), key
        # and close to the recorded one: Fetch reads site positions that mj_step computed before its
        # last substep (sim_state.py), so they lag by one substep of motion (seen: up to 5 mm)
        torch.testing.assert_close(row["observation"], rec["observation"], atol=TOL, rtol=0)
    fresh.close()


def test_restores_recorded_states_with_the_final_goal(pick_demos):
    path, demos = pick_demos
    t = DemoStateReset.from_demo_set(path, p=1.0, seed=0)
    env = TransformedEnv(FetchEnv(TASK, num_envs=3, seeds=[1, 2, 3]), t)
    steps = set()
    for _ in range(100):
        out = env.reset()
        assert len(t.last) == 3
        check_restored(env.base_env, t, demos, out)
        steps |= {step for _, _, step in t.last}
    assert t.resets == t.demo_resets == 300
    assert steps == set(range(51))  # uniform over the 51 states, the final one included (300 draws)


def test_fraction_is_p_and_p0_changes_nothing(pick_demos):
    path, _ = pick_demos
    t = DemoStateReset.from_demo_set(path, p=0.3, seed=1)
    env = TransformedEnv(FetchEnv(TASK, num_envs=4, seeds=[1, 2, 3, 4]), t)
    for _ in range(300):
        env.reset()
    n = t.resets
    assert n == 1200
    sigma = (0.3 * 0.7 / n) ** 0.5
    assert abs(t.demo_resets / n - 0.3) < 4 * sigma, t.demo_resets / n

    def rollout(env):
        env.set_seed(7)
        g = torch.Generator().manual_seed(0)
        policy = lambda td: td.set("action", torch.rand(td.batch_size + (4,), generator=g) * 2 - 1)  # noqa: E731
        return env.rollout(120, policy, break_when_any_done=False)  # crosses two automatic resets

    plain = rollout(FetchEnv(TASK, num_envs=2))
    off = rollout(TransformedEnv(FetchEnv(TASK, num_envs=2), DemoStateReset.from_demo_set(path, p=0.0)))
    for key in ("observation", "desired_goal", ("next", "observation"), ("next", "reward")):
        assert torch.equal(plain[key], off[key]), key


def test_inside_a_collector_with_automatic_resets(pick_demos):
    path, demos = pick_demos
    t = DemoStateReset.from_demo_set(path, p=1.0, seed=2)
    env = TransformedEnv(FetchEnv(TASK, num_envs=2, seeds=[5, 6]), t)
    g = torch.Generator().manual_seed(0)
    policy = lambda td: td.set("action", torch.rand(td.batch_size + (4,), generator=g) * 2 - 1)  # noqa: E731
    collector = Collector(env, policy, frames_per_batch=200, total_frames=400)
    recorded = torch.cat([demos["observation"], demos["next", "observation"][:, -1:]], 1).flatten(0, 1)
    batches = list(collector)
    collector.shutdown()
    for batch in batches:
        assert batch.shape == (2, 100)
        done = batch["next", "done"].squeeze(-1)
        # the episode that starts from a demo state still runs the task's 50 steps
        assert done[:, 49].all() and done[:, 99].all() and done.sum() == 4
        for start in (0, 50):  # every episode's first observation is a recorded demo state
            first = batch["observation"][:, start]
            dist = (first[:, None] - recorded[None]).abs().amax(-1).amin(-1)
            assert (dist < TOL).all(), dist
        # and marked so there: the mark is True at the first step of each episode, False elsewhere
        marks = batch["demo_start"].squeeze(-1)
        assert marks[:, [0, 50]].all() and marks.sum() == 4
    assert t.resets == t.demo_resets >= 6  # the collector's first reset and its automatic ones


def test_marks_only_the_episodes_started_from_demo_states(pick_demos):
    path, _ = pick_demos
    t = DemoStateReset.from_demo_set(path, p=0.5, seed=5)
    env = TransformedEnv(FetchEnv(TASK, num_envs=4, seeds=[1, 2, 3, 4]), t)
    assert env.observation_spec["demo_start"].shape == (4, 1)
    g = torch.Generator().manual_seed(0)
    policy = lambda td: td.set("action", torch.rand(td.batch_size + (4,), generator=g) * 2 - 1)  # noqa: E731
    rollout = env.rollout(500, policy, break_when_any_done=False)  # 10 episodes per copy, 40 starts
    marks = rollout["demo_start"].squeeze(-1)
    assert not marks[:, [s for s in range(500) if s % 50]].any()  # never after a step
    assert marks.sum() == t.demo_resets and 0 < t.demo_resets < t.resets == 40  # each demo start, no other


def test_worker_processes(pick_demos):
    path, demos = pick_demos
    t = DemoStateReset.from_demo_set(path, p=1.0, seed=3)
    env = make_fetch_env(TASK, num_envs=2, parallel=True, seed=[1, 2], demo_reset=t)
    try:
        out = env.reset()
        recorded = torch.cat([demos["observation"], demos["next", "observation"][:, -1:]], 1).flatten(0, 1)
        dist = (out["observation"][:, None] - recorded[None]).abs().amax(-1).amin(-1)
        assert (dist < TOL).all(), dist
        finals = demos["next", "achieved_goal"][:, -1]
        assert all(any(torch.equal(g, f) for f in finals) for g in out["desired_goal"])
        assert out["demo_start"].all()  # marked in the workers, seen here
    finally:
        env.close()


def test_stacking_states_restore_exactly(tmp_path):
    task = "FetchStack2-v0"
    demos = demo_set(tmp_path / "s2", task, RandomActor(0), episodes=2)
    t = DemoStateReset.from_demo_set(tmp_path / "s2", p=1.0, seed=4)
    env = TransformedEnv(FetchEnv(task, num_envs=2, seeds=[1, 2]), t)
    check_restored(env.base_env, t, demos, env.reset())


def test_wrong_task_or_no_states_is_refused(pick_demos, tmp_path):
    path, demos = pick_demos
    with pytest.raises(ValueError, match="demonstrations are of 'FetchPickAndPlace-v4', the env runs 'FetchPush-v4'"):
        TransformedEnv(FetchEnv("FetchPush-v4", num_envs=2), DemoStateReset.from_demo_set(path, p=0.5))
    from torchrl_demo.data.demos import DemoSetError

    with pytest.raises(DemoSetError, match="used with 'FetchPush-v4'"):
        DemoStateReset.from_demo_set(path, p=0.5, task="FetchPush-v4")
    no_state = demos.exclude("sim_state", "sim_goal", "is_success", ("next", "sim_state"), ("next", "sim_goal"))
    save_demo_set(tmp_path / "bare", no_state, task=TASK, generator={"name": "test"}, seed=0)
    with pytest.raises(DemoSetError, match="has no simulator states"):
        DemoStateReset.from_demo_set(tmp_path / "bare", p=0.5)
    with pytest.raises(ValueError, match=r"p must be in \[0, 1\]"):
        DemoStateReset.from_demo_set(path, p=1.5)
