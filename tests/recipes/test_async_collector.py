"""The fast loop's collector (recipes.build.make_collector, train.collector=async): a worker process
collects batch c + 1 while the learner learns from batch c.

What must hold: every batch is collected with ONE version of the weights, the learner's when it took
the previous batch (the optimiser's in-place steps and the normaliser updates in between never reach
the worker mid-batch), and a seeded run is reproducible.
"""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

import recipes.build as build_module
from recipes.build import build, make_collector
from recipes.config import Config
from recipes.train import main
from torchrl_demo.trainers import SeedTree

pytestmark = pytest.mark.mujoco


def _cfg(tmp_path, **train) -> Config:
    cfg = Config()
    cfg.env = dataclasses.replace(cfg.env, task="FetchReach-v4", num_envs=2)
    cfg.agent = dataclasses.replace(cfg.agent, hidden=(32, 32))
    cfg.train = dataclasses.replace(
        cfg.train,
        epochs=2,
        cycles=2,
        updates_per_step=0.02,
        batch_size=32,
        buffer_size=2000,
        threads=1,
        collector="async",
        **train,
    )
    cfg.eval = dataclasses.replace(cfg.eval, n_test_rollouts=2, num_envs=2)
    cfg.log = dataclasses.replace(
        cfg.log, tracking_uri=f"sqlite:///{tmp_path}/mlflow.db", out_dir=str(tmp_path / "runs"), progress=False
    )
    return cfg


def test_each_batch_is_collected_with_the_weights_of_the_previous_handover(tmp_path):
    cfg = _cfg(tmp_path)
    c = build(cfg)
    c.collector.shutdown()
    actor = c.loss.actor
    # the deterministic policy (no exploration noise), so that actions are a function of the weights
    collector = make_collector(cfg, c.env, c.policy, SeedTree(cfg.train.seed), 0)
    snapshots = [copy.deepcopy(c.policy)]  # the weights sent at the start: batch 0
    matched = []
    try:
        for i, batch in enumerate(collector):
            obs = batch.select("observation", "desired_goal").clone()
            with torch.no_grad():
                by_version = [(s(obs.clone())["action"] - batch["action"]).abs().amax().item() for s in snapshots]
            matched.append([j for j, err in enumerate(by_version) if err < 1e-5])
            snapshots.append(copy.deepcopy(c.policy))  # what the learner has now: sent for batch i + 1
            with torch.no_grad():  # a "cycle" of learning, in place, while the worker collects batch i + 1
                actor.obs_norm.update(batch["observation"].reshape(-1, batch["observation"].shape[-1]) * (i + 2))
                for p in actor.net.parameters():
                    p.add_(0.05 * torch.randn_like(p))
    finally:
        collector.shutdown()
        c.eval_env.close()
    # batch 0 and 1: the initial weights (nothing had changed at the first handover); then exactly version i
    assert matched[0] == [0] and matched[1] == [0, 1]
    assert len(matched) == cfg.train.epochs * cfg.train.cycles == 4
    assert matched[2:] == [[2], [3]], matched


def test_async_run_is_reproducible(tmp_path):
    a = main(_cfg(tmp_path / "a", precision="bfloat16"))
    b = main(_cfg(tmp_path / "b", precision="bfloat16"))
    keys = ["eval/success_rate", "eval/return", "train/success_rate", "loss/value", "loss/actor", "train/q_value"]
    assert [[h[k] for k in keys] for h in a["history"]] == [[h[k] for k in keys] for h in b["history"]]
    wa = torch.load(tmp_path / "a" / "runs" / a["run_id"] / "checkpoint.pt", weights_only=True)["loss"]
    wb = torch.load(tmp_path / "b" / "runs" / b["run_id"] / "checkpoint.pt", weights_only=True)["loss"]
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert a["env_steps"] == 2 * 2 * 2 * 50 and a["updates"] == 2 * 2 * 2


def test_runs_saved_before_the_loop_options_resume_as_they_ran():
    """A run saved before the fast loop has no train.collector / precision / device in its config: it ran the
    synchronous float32 loop on the CPU, so resuming it with those values is accepted, bfloat16 is not."""
    from recipes.config import flatten
    from recipes.resume import ADDED_OPTIONS
    from recipes.resume import check_resumable as _check_resumable

    given = {**flatten(Config()), "agent.target_every": None}  # as the run ran (the other loop options: below)
    given.update({k: ADDED_OPTIONS[k] for k in ("agent.attention_query_hidden", "agent.attention_hidden")})
    old = {k: v for k, v in given.items() if k not in ADDED_OPTIONS}
    _check_resumable(old, given)  # sync, float32, cpu: as it ran
    _check_resumable(old, {**given, "train.collector": "async"})  # how it is collected may change
    with pytest.raises(ValueError, match="train.precision: saved 'float32', given 'bfloat16'"):
        _check_resumable(old, {**given, "train.precision": "bfloat16"})


def test_a_learner_off_the_cpu_feeds_the_worker_through_a_refreshed_cpu_copy(tmp_path, monkeypatch):
    """With --train.device cuda the worker's weights come from a CPU copy of the exploring policy that the
    learner refreshes after each cycle's updates. Forced here on the CPU, the run must be exactly the one in
    which the worker reads the learner's own policy: a copy refreshed late, partly (the normalisers are
    buffers) or never would collect other batches and learn other weights."""
    direct = main(_cfg(tmp_path / "a", precision="float32"))
    copies, make_workers_policy = [], build_module.make_workers_policy

    def recording(cfg, explore_policy):
        copies.append(make_workers_policy(cfg, explore_policy))
        return copies[-1]

    monkeypatch.setattr(build_module, "learner_off_cpu", lambda device: True)
    monkeypatch.setattr(build_module, "make_workers_policy", recording)
    via_copy = main(_cfg(tmp_path / "b", precision="float32"))
    assert len(copies) == 1 and copies[0] is not None
    assert all(t.device.type == "cpu" for t in (*copies[0].parameters(), *copies[0].buffers()))
    keys = ["eval/success_rate", "train/success_rate", "loss/value", "loss/actor", "train/q_value"]
    assert [[h[k] for k in keys] for h in direct["history"]] == [[h[k] for k in keys] for h in via_copy["history"]]
    wa = torch.load(tmp_path / "a" / "runs" / direct["run_id"] / "checkpoint.pt", weights_only=True)["loss"]
    wb = torch.load(tmp_path / "b" / "runs" / via_copy["run_id"] / "checkpoint.pt", weights_only=True)["loss"]
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
