"""The seed tree: one run seed, independent streams per role, segment and env copy."""

import numpy as np
import pytest
import torch

from torchrl_demo.trainers import EVAL_TASKS, ROLES, SELECTION_TASKS, SeedTree


def streams(tree: SeedTree, segments=range(3), copies=10) -> set[int]:
    return {tree.int_seed(role, s, c) for role in ROLES for s in segments for c in range(copies)}


def test_neighbouring_seeds_share_no_stream():
    # seed + i (the old scheme) made seed 0's second env seed 1's first
    trees = [SeedTree(s) for s in range(5)]
    all_streams = [streams(t) for t in trees]
    assert all(len(s) == len(ROLES) * 3 * 10 for s in all_streams)  # distinct within a run, too
    union = set().union(*all_streams)
    assert len(union) == sum(len(s) for s in all_streams)


def test_fixed_task_sets_belong_to_no_run():
    runs = set().union(*(streams(SeedTree(s)) for s in range(20)))
    for fixed in (EVAL_TASKS, SELECTION_TASKS):
        assert not streams(fixed) & runs
    assert not streams(EVAL_TASKS) & streams(SELECTION_TASKS)


def test_streams_are_reproducible_and_feed_gym_and_torch():
    a, b = SeedTree(3), SeedTree(3)
    assert a.env_seeds("train_env", 4, segment=2) == b.env_seeds("train_env", 4, segment=2)
    assert all(0 <= s < 2**63 for s in a.env_seeds("eval_env", 4))
    g1, g2 = a.generator("explore"), b.generator("explore")
    assert torch.equal(torch.rand(5, generator=g1), torch.rand(5, generator=g2))
    assert not torch.equal(torch.rand(5, generator=a.generator("explore")), torch.rand(5, generator=a.generator("replay")))
    # the same as numpy's own spawn(): the tree is SeedSequence's, not a home-made hash
    child = np.random.SeedSequence(3).spawn(ROLES.index("explore") + 1)[-1].spawn(1)[0].spawn(1)[0]
    assert a.sequence("explore", 0, 0).generate_state(2).tolist() == child.generate_state(2).tolist()


@pytest.mark.parametrize(
    "args, match",
    [((-1,), "non-negative"), ((1.5,), "non-negative"), ((True,), "non-negative")],
)
def test_bad_seed(args, match):
    with pytest.raises(ValueError, match=match):
        SeedTree(*args)


def test_bad_role_segment_copy():
    t = SeedTree(0)
    with pytest.raises(ValueError, match="unknown role 'training'"):
        t.int_seed("training")
    with pytest.raises(ValueError, match="segment and copy must be >= 0"):
        t.int_seed("train_env", -1)
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        t.env_seeds("train_env", 0)
