"""DemoStateReset on the MuJoCo-free PointGoalEnv: TorchRL's transform contract (alone, in a Compose,
in a collector) over the RestorableEnv protocol, fast."""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_demo.data.demos import save_demo_set
from torchrl_demo.envs import DEMO_START_KEY, DemoStateReset, RestorableEnv
from torchrl_demo.testing import PointGoalEnv, collect_point_demos

T, N = 10, 4


def point_demos(num_episodes=6, seed=3):
    return collect_point_demos(PointGoalEnv(num_envs=num_episodes, max_steps=T), seed=seed, with_states=True)


def transform(demos, p, seed=0):
    states = torch.cat([demos.get("sim_state"), demos.get(("next", "sim_state"))[:, -1:]], 1)
    return DemoStateReset(states, demos.get(("next", "achieved_goal"))[:, -1], p=p, task=PointGoalEnv.task, seed=seed)


def is_demo_state(position, demos):
    """Whether ``position`` is one of the recorded states (any demonstration, any of its T + 1 steps)."""
    states = torch.cat([demos.get("achieved_goal"), demos.get(("next", "achieved_goal"))[:, -1:]], 1).reshape(-1, 2)
    return bool((states - position).abs().amax(-1).min() < 1e-6)


def test_point_goal_env_implements_the_protocol():
    assert isinstance(PointGoalEnv(), RestorableEnv)


def test_alone_p1_every_copy_starts_at_a_recorded_state_with_its_demonstration_final_goal():
    demos = point_demos()
    env = TransformedEnv(PointGoalEnv(num_envs=N, max_steps=T), transform(demos, p=1.0))
    check_env_specs(env)  # the spec holds the mark; reset and step outputs match the specs
    td = env.reset()
    assert td.get(DEMO_START_KEY).all()
    finals = demos.get(("next", "achieved_goal"))[:, -1]
    for copy, episode, step in env.transform.last:
        assert torch.allclose(
            td.get("achieved_goal")[copy],
            demos.get("achieved_goal")[episode, step] if step < T else demos.get(("next", "achieved_goal"))[episode, -1],
        )
        assert torch.allclose(td.get("desired_goal")[copy], finals[episode])
        assert torch.allclose(td.get("observation")[copy, :2], td.get("achieved_goal")[copy])
    td = env.rand_step(td)
    assert not td.get(("next", DEMO_START_KEY)).any()  # marks the first step only


def test_p0_changes_nothing():
    plain = PointGoalEnv(num_envs=N, max_steps=T)
    plain.set_seed(5)
    wrapped = TransformedEnv(PointGoalEnv(num_envs=N, max_steps=T), transform(point_demos(), p=0.0))
    wrapped.set_seed(5)
    a, b = plain.reset(), wrapped.reset()
    for key in ("observation", "achieved_goal", "desired_goal"):
        assert torch.equal(a.get(key), b.get(key))
    assert not b.get(DEMO_START_KEY).any()


def test_in_a_compose_with_a_step_counter():
    demos = point_demos()
    env = TransformedEnv(PointGoalEnv(num_envs=N, max_steps=T), Compose(transform(demos, p=1.0), StepCounter()))
    check_env_specs(env)
    td = env.reset()
    assert (td.get("step_count") == 0).all()
    assert all(is_demo_state(td.get("achieved_goal")[i], demos) for i in range(N))
    rollout = env.rollout(T, break_when_any_done=False, auto_reset=False, tensordict=td)
    assert int(rollout.get(("next", "step_count")).max()) == T


def test_in_a_collector_automatic_resets_start_from_demo_states_at_rate_p():
    demos = point_demos()
    env = TransformedEnv(PointGoalEnv(num_envs=N, max_steps=T), transform(demos, p=0.5, seed=1))
    env.set_seed(0)
    collector = Collector(env, policy=None, frames_per_batch=N * T * 10, total_frames=N * T * 20)
    starts = marked = 0
    for batch in collector:
        first = torch.zeros(batch.shape, dtype=torch.bool)
        first[:, 0] = True
        first[:, 1:] = batch.get(("next", "done"))[:, :-1].squeeze(-1)  # the step after an episode's end
        marks = batch.get(DEMO_START_KEY).squeeze(-1)
        assert not (marks & ~first).any()  # only first steps are marked
        for i, t in marks.nonzero().tolist():
            assert is_demo_state(batch.get("achieved_goal")[i, t], demos)
        starts += int(first.sum())
        marked += int(marks.sum())
    collector.shutdown()
    assert starts == N * 20
    assert abs(marked / starts - 0.5) < 0.15  # 80 episodes at p = 0.5, seeded


def test_demo_set_round_trip_and_a_wrong_task_is_refused(tmp_path):
    demos = point_demos()
    save_demo_set(tmp_path / "point", demos, task=PointGoalEnv.task, generator={"name": "test"}, seed=3)
    reset = DemoStateReset.from_demo_set(tmp_path / "point", p=1.0)
    env = TransformedEnv(PointGoalEnv(num_envs=N, max_steps=T), reset)
    assert env.reset().get(DEMO_START_KEY).all()
    other = DemoStateReset(reset.states, reset.final_goals, p=1.0, task="FetchPush-v4")
    with pytest.raises(ValueError, match="the demonstrations are of 'FetchPush-v4', the env runs 'PointGoal'"):
        TransformedEnv(PointGoalEnv(num_envs=N, max_steps=T), other)
    with pytest.raises(ValueError, match="this PointGoalEnv's have 3"):
        TransformedEnv(PointGoalEnv(num_envs=N, max_steps=T, dim=3), transform(demos, p=1.0))
