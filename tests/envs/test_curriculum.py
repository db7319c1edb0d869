"""The reverse curriculum over demonstration states: the schedule's rule, its outcomes read from
collector batches, and the transform in a collector (in this process and in a worker process)."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_demo.envs import DEMO_SOURCE_KEY, ReverseCurriculum, curriculum_outcomes


def test_start_begins_one_step_size_before_the_end_and_moves_only_when_the_threshold_is_met():
    c = ReverseCurriculum([21, 11], step_size=5, window=3, threshold=0.6)
    assert c.start.tolist() == [15, 5]
    c.record(0, 15, True)
    c.record(0, 15, False)
    assert c.start[0] == 15  # two outcomes: the window of 3 is not full
    c.record(0, 15, False)
    assert c.start[0] == 15  # 1/3 < 0.6
    c.record(0, 15, True)
    assert c.start[0] == 15  # the last three: F, F, T = 1/3
    c.record(0, 15, True)
    assert c.start[0] == 10  # F, T, T = 2/3 >= 0.6: one step size back, window emptied
    c.record(0, 10, True)
    c.record(0, 10, True)
    assert c.start[0] == 10  # a fresh window
    c.record(0, 10, True)
    assert c.start[0] == 5 and c.start[1] == 5  # the other demonstration never moved


def test_start_never_goes_below_zero_and_a_demonstration_is_done_after_meeting_it_at_zero():
    c = ReverseCurriculum(8, num_demos=1, step_size=5, window=1, threshold=1.0)
    assert c.start.tolist() == [2]
    c.record(0, 2, True)
    assert c.start.tolist() == [0] and not c.done[0]
    c.record(0, 0, False)
    assert not c.done[0]
    c.record(0, 0, True)
    assert c.done[0] and c.choose(np.random.default_rng(0), 3) is None
    assert c.stats() == {"remaining": 0.0, "done": 1.0}


def test_outcomes_of_a_start_the_schedule_left_are_ignored():
    c = ReverseCurriculum(21, num_demos=1, step_size=5, window=1, threshold=1.0)
    c.record(0, 15, True)
    c.record(0, 15, True)  # an episode that began at 15 before the move: ignored
    assert c.start.tolist() == [10] and c._count.tolist() == [0]


def test_choose_draws_only_demonstrations_not_done_at_their_start():
    c = ReverseCurriculum(11, num_demos=3, step_size=4, window=1, threshold=1.0)
    c.record(1, 6, True)  # demo 1 -> 2
    c.done[0] = True
    demos, steps = c.choose(np.random.default_rng(0), 200)
    assert set(demos.tolist()) == {1, 2}
    assert all(s == c.start[d] for d, s in zip(demos, steps))


def test_state_dict_round_trip_and_refusal_of_other_settings():
    c = ReverseCurriculum(21, num_demos=2, step_size=5, window=2, threshold=0.5)
    for d, s, ok in [(0, 15, True), (0, 15, True), (1, 15, False)]:
        c.record(d, s, ok)
    other = ReverseCurriculum(21, num_demos=2, step_size=5, window=2, threshold=0.5)
    other.load_state_dict(c.state_dict())
    assert other == c
    for d, s, ok in [(0, 10, True), (0, 10, True), (1, 15, True)]:  # and they continue alike
        c.record(d, s, ok)
        other.record(d, s, ok)
    assert other == c and c.start.tolist() == [5, 10]  # demo 1: F, T = 0.5 >= 0.5
    with pytest.raises(ValueError, match="other demonstrations or settings"):
        ReverseCurriculum(21, num_demos=2, step_size=4, window=2, threshold=0.5).load_state_dict(c.state_dict())


def test_outcomes_are_read_in_the_order_the_env_finished_the_episodes():
    # two copies, 6 steps: copy 0 runs episodes of 2 steps (3 of them), copy 1 one of 3 steps then one of 3
    done = torch.zeros(2, 6, dtype=torch.bool)
    done[0, [1, 3, 5]] = True
    done[1, [2, 5]] = True
    source = torch.full((2, 6, 2), -1)
    source[0, 0] = torch.tensor([4, 7])
    source[0, 4] = torch.tensor([5, 8])  # copy 0's third episode; its second started from the env's reset
    source[1, 0] = torch.tensor([6, 9])
    source[1, 3] = torch.tensor([7, 1])
    success = torch.zeros(2, 6, dtype=torch.bool)
    success[0, 5] = success[1, 2] = True
    batch = TensorDict({DEMO_SOURCE_KEY: source, "next": {"done": done[..., None], "is_success": success[..., None]}}, [2, 6])
    assert curriculum_outcomes(batch) == [(4, 7, False), (6, 9, True), (5, 8, True), (7, 1, False)]
    assert curriculum_outcomes(batch.exclude(DEMO_SOURCE_KEY)) == []


# --- in a collector -------------------------------------------------------------------------------

TASK = "FetchReach-v4"


class Still(nn.Module):
    """A policy that does not move: from a demo state the episode succeeds iff the gripper already is
    within 5 cm of the demonstration's final position, so the schedule's moves are deterministic."""

    def forward(self, observation):
        return torch.zeros(*observation.shape[:-1], 4)


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    pytest.importorskip("gymnasium_robotics")
    from demos.scripted import DEFAULT_QUALITY, make_demonstrator
    from tests.envs.test_demo_reset import demo_set

    path = tmp_path_factory.mktemp("demos") / "reach"
    demo_set(path, TASK, make_demonstrator(TASK, DEFAULT_QUALITY[TASK], seed=0), episodes=4)
    return path


def reverse_reset(path, **kw):
    from torchrl_demo.envs import DemoStateReset

    return DemoStateReset.from_demo_set(path, p=1.0, seed=3, curriculum={"step_size": 10, "window": 1, "threshold": 1.0}, **kw)


@pytest.mark.mujoco
def test_in_a_collector_the_learner_copy_follows_the_transform_and_evaluation_never_gets_it(reach_demos):
    from torchrl.collectors import Collector

    from torchrl_demo.envs import make_fetch_env

    transform = reverse_reset(reach_demos)
    env = make_fetch_env(TASK, num_envs=2, seed=[1, 2], demo_reset=transform)
    policy = TensorDictModule(Still(), in_keys=["observation"], out_keys=["action"])
    mirror = ReverseCurriculum(51, num_demos=4, step_size=10, window=1, threshold=1.0)
    collector = Collector(env, policy, frames_per_batch=100, total_frames=1000, auto_register_policy_transforms=False)
    starts = []
    for batch in collector:
        assert batch[DEMO_SOURCE_KEY][:, 0, 0].ge(0).all()  # p = 1: every episode from a demo state
        mirror.record_batch(batch)
        assert mirror == transform.curriculum
        starts.append(mirror.start.copy())
    collector.shutdown()
    assert (starts[-1] < 40).all()  # every demonstration moved back at least once
    assert all((a >= b).all() for a, b in zip(starts, starts[1:]))  # and never forward
    # an env built without the transform (evaluation) has no curriculum marks
    plain = make_fetch_env(TASK, num_envs=2, seed=[1, 2])
    assert DEMO_SOURCE_KEY not in plain.reset().keys()


@pytest.mark.mujoco
def test_in_a_worker_process_the_schedule_moves_as_the_learner_copy_says(reach_demos):
    import functools

    from torchrl.collectors import MultiAsyncCollector

    from torchrl_demo.envs import make_fetch_env

    transform = reverse_reset(reach_demos)
    make_env = functools.partial(make_fetch_env, TASK, num_envs=2, seed=[1, 2], demo_reset=transform)
    policy = TensorDictModule(Still(), in_keys=["observation"], out_keys=["action"])
    collector = MultiAsyncCollector([make_env], policy, frames_per_batch=100, total_frames=800)
    mirror = ReverseCurriculum(51, num_demos=4, step_size=10, window=1, threshold=1.0)
    moved = 0
    for batch in collector:
        # one episode per copy per batch, started with the schedule after every earlier episode: the
        # worker's copy of the schedule is the learner's
        for demo, step in batch[DEMO_SOURCE_KEY][:, 0].tolist():
            assert step == mirror.start[demo]
        before = mirror.start.copy()
        mirror.record_batch(batch)
        moved += int((mirror.start != before).sum())
    collector.shutdown()
    assert moved >= 4
