"""The recipe on Ray: ``--train.collector ray`` trains on a local head with 2 workers (the collector
itself is tested in tests/collectors/test_ray.py, whose episode references this test uses)."""

from __future__ import annotations

import collections

import pytest
import ray

from tests.collectors import test_ray as collectors
from tests.collectors.test_ray import TASK, T, _expected_identities, _identities
from torchrl_demo.collectors import worker_env_fns
from torchrl_demo.trainers import SeedTree

pytestmark = pytest.mark.mujoco

ray_down = collectors.ray_down  # the fixture: Ray is down after the test


def test_recipe_trains_on_two_ray_workers(tmp_path, ray_down):
    """``--train.collector ray --ray.workers 2``: 2 epochs x 2 cycles, each cycle 1 episode of each worker's env;
    the saved buffer holds every one of those episodes once, and each fed the normalisers once."""
    from pathlib import Path

    from recipes.build import build
    from recipes.train import cli, main
    from torchrl_demo.trainers import load_training_state

    flags = [
        "push-her",
        "--env.num-envs",
        "1",
        "--train.epochs",
        "2",
        "--train.cycles",
        "2",
        "--train.episodes-per-env",
        "1",
        "--train.updates-per-step",
        "0.04",
        "--train.batch-size",
        "32",
        "--train.buffer-size",
        "5000",
        "--train.seed",
        "7",
        "--train.threads",
        "1",
        "--train.state-every",
        "2",
        "--agent.hidden",
        "16",
        "16",
        "--eval.n-test-rollouts",
        "1",
        "--eval.num-envs",
        "1",
        "--log.tracking-uri",
        f"sqlite:///{tmp_path}/mlflow.db",
        "--log.out-dir",
        str(tmp_path / "runs"),
        "--log.no-progress",
    ]
    cycles = 2 * 2
    summary = main(cli([*flags, "--train.collector", "ray", "--ray.workers", "2"]))
    assert not ray.is_initialized()  # the run's own local head is down after it
    assert summary["env_steps"] == cycles * 2 * T  # 2 workers x 1 env x 1 episode per cycle
    assert summary["updates"] == cycles * 4  # 0.04 updates per env step of a 100-step cycle
    assert [m["train/env_steps"] for m in summary["history"]] == [2 * 2 * T, 4 * 2 * T]
    c = build(cli(flags))  # with the in-process collector: only its buffer and networks are wanted here
    try:
        load_training_state(Path(tmp_path / "runs" / summary["run_id"]), loss=c.loss, optim=c.optim, buffer=c.buffer)
    finally:
        c.collector.shutdown()
        c.eval_env.close()
    assert len(c.buffer) == summary["env_steps"]
    assert int(c.loss.actor.obs_norm.count) == summary["env_steps"]  # each batch fed the normalisers once
    rows = c.buffer[:]
    assert bool(rows[T - 1 :: T]["next", "done"].all())
    expected = [
        _expected_identities(fn.keywords["seed"], cycles)
        for fn in worker_env_fns(TASK, seeds=SeedTree(7), num_workers=2, num_envs=1)
    ]
    assert collections.Counter(_identities(rows[::T])) == collections.Counter(expected[0] + expected[1])
