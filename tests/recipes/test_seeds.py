"""Runs with different seeds share no env stream; training never meets an evaluation stream,
also in a segment resumed at a late epoch (the streams come from recipes.build.build)."""

import dataclasses

import pytest
import torch

from recipes.build import build
from recipes.presets import her

pytestmark = pytest.mark.mujoco


def tasks(env, n: int) -> set[tuple]:
    """The first ``n`` tasks (object position, goal) an env's copies are reset to."""
    out: list[tuple] = []
    while len(out) < n:
        td = env.reset()
        obj = td["observation"][..., 3:6].reshape(-1, 3)
        goal = td["desired_goal"].reshape(-1, 3)
        out += [tuple(torch.cat([o, g]).tolist()) for o, g in zip(obj, goal)]
    return set(out[:n])


def config(seed: int, tmp_path):
    cfg = her("FetchPush-v4")
    cfg.train = dataclasses.replace(cfg.train, seed=seed, buffer_size=1000, threads=1)
    cfg.log = dataclasses.replace(cfg.log, out_dir=str(tmp_path), progress=False)
    return cfg


def streams(cfg, segment=0, n=1000):
    c = build(cfg, segment=segment)
    try:
        return tasks(c.env, n), tasks(c.eval_env, n)
    finally:
        c.collector.shutdown()
        c.eval_env.close()


def test_seeds_and_resumed_segments_share_no_task(tmp_path):
    train0, eval0 = streams(config(0, tmp_path))
    train1, eval1 = streams(config(1, tmp_path))
    assert len(train0) == len(eval0) == len(train1) == len(eval1) == 1000  # no repeats inside a stream
    # seed + i made seed 0's second training env seed 1's first, and eval seeds 100000+i shared 9 of 10 envs
    assert not train0 & train1 and not eval0 & eval1
    assert not (train0 | train1) & (eval0 | eval1)
    # resumed at epoch 100 (the old scheme reseeded with seed + 1000 * epoch = the eval seed 100000)
    train100, eval100 = streams(config(0, tmp_path), segment=100)
    assert not train100 & (eval0 | eval100) and not train100 & train0
