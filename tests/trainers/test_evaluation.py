"""evaluate_from_states plays one episode from each recorded state, in rounds of the env's copies."""

import pytest
import torch

from torchrl_demo.testing import PointGoalDemonstrator, PointGoalEnv
from torchrl_demo.trainers import evaluate_from_states


def test_each_start_gets_its_own_episode_of_the_given_length():
    # the demonstrator moves 0.2 per axis and step, success is within 0.1 of the goal: from a point d away
    # along one axis it succeeds after k steps exactly when d - 0.2 k < 0.1
    distances = torch.tensor([0.05, 0.25, 0.45, 0.65, 0.85], dtype=torch.float64)
    states = torch.stack([distances, torch.zeros(5, dtype=torch.float64)], -1)
    goals = torch.zeros(5, 2)
    env = PointGoalEnv(num_envs=2, max_steps=10)  # 3 rounds, the last one filled by repeating its state
    for k in (1, 2, 3):
        won = evaluate_from_states(env, PointGoalDemonstrator(0.2), states, goals, steps=k)
        assert won.tolist() == (distances - 0.2 * k < 0.1).tolist()
    # the goal is each start's own: the same states with the goal moved onto the far ones
    far = torch.tensor([[0.85, 0.0]]).expand(5, 2)
    assert evaluate_from_states(env, PointGoalDemonstrator(0.2), states, far, steps=1).tolist() == [
        False,
        False,
        False,
        True,
        True,
    ]


def test_needs_a_positive_length_and_a_goal_per_state():
    states, goals = torch.zeros(1, 2, dtype=torch.float64), torch.zeros(1, 2)
    with pytest.raises(ValueError, match="1 states but 2 goals"):
        evaluate_from_states(PointGoalEnv(num_envs=2), PointGoalDemonstrator(0.2), states, torch.zeros(2, 2), steps=1)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        evaluate_from_states(PointGoalEnv(num_envs=2), PointGoalDemonstrator(0.2), states, goals, steps=0)
