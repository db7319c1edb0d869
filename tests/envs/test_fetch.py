import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_demo.envs import FETCH_TASKS, FetchEnv, make_fetch_env

pytestmark = pytest.mark.mujoco
KEYS = ("observation", "achieved_goal", "desired_goal", "is_success")


@pytest.mark.parametrize("task", FETCH_TASKS)
def test_fetch_env_keys_dtypes_and_time_limit(task):
    env = make_fetch_env(task, num_envs=2, seed=1)
    check_env_specs(env)
    td = env.rollout(60, break_when_any_done=False)
    assert td.shape == (2, 60)
    for key in KEYS:
        assert td[key].dtype == torch.float32 and td["next", key].dtype == torch.float32
    # truncated after exactly 50 steps, never terminated; then a fresh episode starts
    trunc = td["next", "truncated"].squeeze(-1)
    assert trunc[:, 49].all() and trunc.sum() == 2
    assert not td["next", "terminated"].any()
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    # ("next", obs) at t is obs at t+1 within an episode
    assert torch.equal(td["next", "observation"][:, :48], td["observation"][:, 1:49])
    env.close()


def test_reward_matches_goals():
    env = make_fetch_env("FetchReach-v4", num_envs=1, seed=0)
    td = env.rollout(50, break_when_any_done=False)
    d = (td["next", "achieved_goal"] - td["next", "desired_goal"]).norm(dim=-1)
    assert torch.equal(td["next", "reward"].squeeze(-1), -(d > 0.05).float())
    assert torch.equal(td["next", "is_success"], (d <= 0.05).float())


def test_seeding_is_reproducible_and_copies_differ():
    a = make_fetch_env("FetchPush-v4", num_envs=2, seed=3).reset()
    b = make_fetch_env("FetchPush-v4", num_envs=2, seed=3).reset()
    c = make_fetch_env("FetchPush-v4", num_envs=2, seed=4).reset()
    assert torch.equal(a["desired_goal"], b["desired_goal"])
    assert not torch.equal(a["desired_goal"], c["desired_goal"])
    assert not torch.equal(a["desired_goal"][0], a["desired_goal"][1])


def test_an_int_seed_gives_every_copy_its_own_stream_of_the_seed_tree():
    # the seed + i chain would make seed 3's second copy seed 4's first
    a = make_fetch_env("FetchPush-v4", num_envs=2, seed=3).reset()
    c = make_fetch_env("FetchPush-v4", num_envs=2, seed=4).reset()
    assert not torch.equal(a["desired_goal"][1], c["desired_goal"][0])
    from torchrl_demo.trainers import SeedTree

    tree = make_fetch_env("FetchPush-v4", num_envs=2, seed=SeedTree(3).env_seeds("train_env", 2)).reset()
    assert torch.equal(a["desired_goal"], tree["desired_goal"])


def test_unbatched_and_parallel():
    single = FetchEnv("FetchReach-v4")
    assert single.batch_size == torch.Size([])
    check_env_specs(single)
    par = make_fetch_env("FetchReach-v4", num_envs=2, parallel=True, seed=0)
    try:
        td = par.rollout(5)
        assert td.shape == (2, 5) and td["observation"].dtype == torch.float32
    finally:
        par.close()


def test_unknown_task_is_an_error():
    with pytest.raises(ValueError, match="FetchPush-v3"):
        make_fetch_env("FetchPush-v3")
