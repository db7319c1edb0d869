"""The stacking presets of the paper's table, resets to demonstration states in training only, and
the attention actor through training, checkpoints and re-evaluation."""

import dataclasses

import pytest
import torch

from recipes.build import actor_kind, build
from recipes.evaluate import evaluate_checkpoint
from recipes.presets import presets
from recipes.train import cli, main
from tests.envs.test_demo_reset import RandomActor
from torchrl_demo.envs import DemoStateReset, FetchEnv, split_stack_observation

pytestmark = pytest.mark.mujoco
METHODS = ("her", "ours", "ours-resets", "bc", "bc-her", "no-bc", "no-qfilter")


def test_stacking_presets():
    table = presets()
    for n in range(2, 7):
        for method in METHODS:
            cfg = table[f"stack{n}-{method}"][1]
            assert cfg.env.task == f"FetchStack{n}-v0" and cfg.env.max_episode_steps == 50 * (n - 1)
            assert actor_kind(cfg.env.task, cfg.agent.actor) == ("attention" if n >= 4 else "mlp")
        assert table[f"stack{n}-ours-resets"][1].demo.reset_prob == 0.5
        assert table[f"stack{n}-ours"][1].demo.reset_prob == 0.0
        assert table[f"stack{n}-ours"][1].demo.path == f"demos/data/stack{n}_100"
    step = cli(["stack4-ours", "--env.reward", "step"])
    assert step.env.task == "FetchStack4Step-v0" and step.demo.path == "demos/data/stack4_100"
    with pytest.raises(SystemExit):
        cli(["push-her", "--env.reward", "step"])  # Fetch tasks have the sparse reward only


def small(cfg, tmp_path):
    return dataclasses.replace(
        cfg,
        env=dataclasses.replace(cfg.env, num_envs=1),
        agent=dataclasses.replace(cfg.agent, hidden=(16,)),
        train=dataclasses.replace(
            cfg.train, epochs=1, cycles=1, updates_per_step=0.02, batch_size=16, buffer_size=1000, threads=1
        ),
        demo=dataclasses.replace(cfg.demo, batch_size=8),
        eval=dataclasses.replace(cfg.eval, n_test_rollouts=1, num_envs=1),
        log=dataclasses.replace(
            cfg.log, tracking_uri=f"sqlite:///{tmp_path}/mlflow.db", out_dir=str(tmp_path / "runs"), progress=False
        ),
    )


def random_stack2_demos(path, n):
    """``n`` random-actor FetchStack2-v0 episodes saved as a demo set at ``path``; returns them."""
    import gymnasium as gym

    from demos.collect import record_episode
    from torchrl_demo.data.demos import save_demo_set

    env = gym.make("FetchStack2-v0")
    demos = torch.stack([record_episode(env, RandomActor(i), seed=i)[0] for i in range(n)])
    env.close()
    save_demo_set(path, demos, task="FetchStack2-v0", generator={"name": "random"}, seed=0)
    return demos


def test_resets_to_demo_states_in_training_never_in_evaluation(tmp_path):
    demos = random_stack2_demos(tmp_path / "d", 3)
    cfg = cli(
        [
            "stack2-ours-resets",
            "--demo.path",
            str(tmp_path / "d"),
            "--demo.reset-prob",
            "1.0",
            "--eval.num-envs",
            "4",
            "--log.out-dir",
            str(tmp_path / "runs"),
        ]
    )
    c = build(cfg)
    try:
        assert isinstance(c.env.transform, DemoStateReset) and isinstance(c.eval_env, FetchEnv)
        fresh = FetchEnv("FetchStack2-v0")
        home = fresh.reset()["observation"][:3]  # the gripper's start: the same in every own reset
        recorded = torch.cat([demos["observation"], demos["next", "observation"][:, -1:]], 1).flatten(0, 1)
        for _ in range(5):
            train = c.env.reset()["observation"]
            dist = (train[:, None] - recorded[None]).abs().amax(-1).amin(-1)
            assert (dist < 1e-2).all()  # every training episode starts at a recorded demo state
            ev = c.eval_env.reset()["observation"]
            grip, blocks = split_stack_observation(ev, 2)
            assert torch.allclose(grip[:, :3], home.expand(4, 3), atol=1e-6)  # the env's own start
            # blocks at rest as the env's reset places them (velocities relative to the settling gripper: ~2e-5)
            assert blocks[..., 6:12].abs().max() < 1e-4
        # demo starts run the usual 50 steps
        rollout = c.env.rollout(60, break_when_any_done=False)
        assert rollout["next", "done"][:, 49].all() and not rollout["next", "done"][:, :49].any()
    finally:
        c.collector.shutdown()


@pytest.mark.parametrize("collector", ["sync", "async"])
def test_the_demo_reset_fraction_is_counted_wherever_the_env_runs(tmp_path, collector):
    """train/demo_reset_fraction comes from the episodes' own marks, so it is there (and exact) when the
    training env lives in the async collector's worker process too, where this process's transform
    counts nothing."""
    import json

    random_stack2_demos(tmp_path / "d", 2)
    cfg = small(
        cli(
            ["stack2-ours-resets", "--demo.path", str(tmp_path / "d"), "--demo.reset-prob", "1.0", "--train.collector", collector]
        ),
        tmp_path,
    )
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, num_envs=2), train=dataclasses.replace(cfg.train, epochs=2))
    summary = main(cfg)
    rows = [json.loads(line) for line in (tmp_path / "runs" / summary["run_id"] / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["step"] > 0]  # the epochs (step 0: the starting policy's evaluation)
    assert [r["train/demo_reset_fraction"] for r in rows] == [1.0, 1.0]  # every training episode started at a demo state


def test_attention_actor_trains_checkpoints_and_reevaluates(tmp_path):
    cfg = small(cli(["stack4-her"]), tmp_path)
    summary = main(cfg)
    ckpt = tmp_path / "runs" / summary["run_id"] / "checkpoint.pt"
    saved = torch.load(ckpt, weights_only=True)["loss"]
    assert any(k.startswith("actor.net.query.") for k in saved)  # the attention actor was trained and saved
    out = evaluate_checkpoint(ckpt, 2, num_envs=1)  # rebuilt from the checkpoint's config
    assert out["task"] == "FetchStack4-v0" and out["episodes"] == 2


def test_a_reverse_curriculum_run_logs_its_schedule_and_a_resume_continues_it(tmp_path):
    """stack2-ours-reverse with the async collector: the schedule runs in the worker, the learner's copy
    is logged and saved, and a resumed run's worker and learner both start from the saved schedule."""
    import json

    from torchrl_demo.trainers import read_checkpoint

    random_stack2_demos(tmp_path / "d", 2)
    flags = [
        "stack2-ours-reverse",
        "--demo.path",
        str(tmp_path / "d"),
        "--demo.reset-prob",
        "1.0",
        "--demo.curriculum-step",
        "20",
        "--demo.curriculum-window",
        "1",
        "--demo.curriculum-threshold",
        "1.0",
        "--train.collector",
        "async",
    ]
    cfg = small(cli(flags), tmp_path)
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, num_envs=2))
    first = main(cfg)
    run_dir = tmp_path / "runs" / first["run_id"]
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    last = rows[-1]
    assert 0.0 <= last["train/curriculum_remaining"] <= 1.0 and last["train/curriculum_done"] == 0.0
    assert "train/success_rate_demo_start" in last and "train/success_rate_env_start" not in last  # p = 1
    saved = read_checkpoint(run_dir / "state" / "checkpoint.pt")["extra"]["curriculum"]
    resumed = dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, epochs=2), log=dataclasses.replace(cfg.log, resume=first["run_id"])
    )
    c = build(resumed, segment=1)
    try:
        for schedule in (c.curriculum, c.env.transform.curriculum):
            state = schedule.state_dict()
            assert all(torch.equal(state[k], saved[k]) for k in saved)
    finally:
        c.collector.shutdown()
    second = main(resumed)
    assert second["epochs"] == 1 and second["run_id"] == first["run_id"]
