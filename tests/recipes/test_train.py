"""Every option of the recipe reaches the object it configures; the recipe learns FetchReach."""

import dataclasses
import json
import re
import subprocess
import sys

import mlflow
import pytest
import torch
from torchrl.envs import ParallelEnv

from recipes.config import Config, flatten
from recipes.presets import presets, reach_ci
from recipes.train import build, cli, main

pytestmark = pytest.mark.mujoco


def custom_config(tmp_path) -> Config:
    """Every field set to a non-default value (where a non-default value is valid)."""
    cfg = Config()
    cfg.env = dataclasses.replace(cfg.env, task="FetchReach-v4", num_envs=3, parallel=False, max_episode_steps=50)
    cfg.her = dataclasses.replace(cfg.her, strategy="episode", k=3.0)
    cfg.agent = dataclasses.replace(
        cfg.agent,
        hidden=(32, 16),
        gamma=0.9,
        polyak=0.8,
        actor_lr=3e-4,
        critic_lr=2e-4,
        weight_decay=1e-5,
        action_l2=0.5,
        clip_target=False,
        norm_eps=0.02,
        norm_clip=4.0,
    )
    cfg.explore = dataclasses.replace(cfg.explore, noise="uniform", noise_scale=0.15, random_eps=0.05)
    cfg.train = dataclasses.replace(
        cfg.train,
        epochs=2,
        cycles=2,
        episodes_per_env=2,
        updates_per_cycle=3,
        batch_size=64,
        buffer_size=5000,
        target_success=None,
        seed=7,
        threads=1,
    )
    cfg.eval = dataclasses.replace(cfg.eval, n_test_rollouts=3, num_envs=2)
    cfg.log = dataclasses.replace(
        cfg.log,
        tracking_uri=f"sqlite:///{tmp_path}/mlflow.db",
        experiment="plumbing",
        run_name="plumbing-run",
        method="her-test",
        group="plumbing-sweep",
        out_dir=str(tmp_path / "ckpt"),
        progress=False,
    )
    return cfg


# Checked in test_build_plumbing (objects) or test_main_plumbing (loop and logging).
BUILD_CHECKED = {
    "env.task", "env.num_envs", "env.max_episode_steps", "her.strategy", "her.k", "agent.hidden",
    "agent.gamma", "agent.polyak", "agent.actor_lr", "agent.critic_lr", "agent.weight_decay",
    "agent.action_l2", "agent.clip_target", "agent.norm_eps", "agent.norm_clip", "explore.noise",
    "explore.noise_scale", "explore.random_eps", "train.episodes_per_env", "train.batch_size",
    "train.buffer_size", "train.seed", "train.threads", "eval.num_envs", "train.epochs", "train.cycles",
}
MAIN_CHECKED = {
    "train.updates_per_cycle", "train.target_success", "eval.n_test_rollouts", "log.tracking_uri",
    "log.experiment", "log.run_name", "log.method", "log.out_dir", "log.progress", "env.parallel",
    "train.state_every", "log.resume", "log.video_every", "log.group",
}


DEMO_CHECKED = {"agent.lambda_rl", "agent.lambda_bc", "agent.q_filter", "demo.path", "demo.batch_size"}
# Checked in test_method_plumbing.
METHOD_CHECKED = {"agent.bc_reduction", "agent.init_actor", "demo.collect_missing", "train.collect"}


def test_every_config_field_is_checked():
    assert set(flatten(Config())) == BUILD_CHECKED | MAIN_CHECKED | DEMO_CHECKED | METHOD_CHECKED


def test_demo_plumbing(tmp_path):
    from demos.collect import collect
    from demos.scripted import DEFAULT_QUALITY
    from torchrl_demo.data.demos import save_demo_set

    demos, _, _ = collect("FetchReach-v4", 2, quality=DEFAULT_QUALITY["FetchReach-v4"], seed=0, progress=False)
    save_demo_set(tmp_path / "demos", demos, task="FetchReach-v4", generator={"name": "test"}, seed=0)
    cfg = custom_config(tmp_path)
    cfg.train = dataclasses.replace(cfg.train, epochs=1)
    cfg.demo = dataclasses.replace(cfg.demo, path=str(tmp_path / "demos"), batch_size=16)
    cfg.agent = dataclasses.replace(cfg.agent, lambda_rl=0.01, lambda_bc=0.5, q_filter=False)
    c = build(cfg)
    assert (c.loss.lambda_rl, c.loss.lambda_bc, c.loss.q_filter) == (0.01, 0.5, False)
    assert len(c.demos) == 100 and c.demos._batch_size == 16
    assert int(c.loss.actor.obs_norm.count) == 100  # the demos fed the normaliser
    c.collector.shutdown()
    summary = main(cfg)
    history = summary["history"][-1]
    assert history["train/demo_rows"] == 16 and "loss/bc" in history and history["train/bc_accept"] == 1.0
    assert "train/bc_error" in history
    mlflow.set_tracking_uri(cfg.log.tracking_uri)
    run = mlflow.get_run(summary["run_id"])
    assert run.data.tags["demo_set"] == str(tmp_path / "demos") and run.data.tags["demo_episodes"] == "2"
    assert [a.path for a in mlflow.MlflowClient().list_artifacts(summary["run_id"], "demos")] == ["demos/metadata.json"]
    no_demos = dataclasses.replace(cfg, demo=dataclasses.replace(cfg.demo, path=None))
    with pytest.raises(ValueError, match="needs demonstrations: set --demo.path"):
        build(no_demos)
    ours = cli(["push-ours"])
    assert ours.demo.path == "demos/data/push_100" and ours.agent.lambda_bc is None and ours.log.method == "ours"


def test_method_presets_differ_only_where_the_paper_says():
    from recipes.presets import METHODS

    ours = flatten(cli(["pick-and-place-ours"]))
    assert ours["demo.path"] == "demos/data/pick_and_place_100" and ours["demo.collect_missing"]
    # lambda_bc None: the loss weighs BC by 1/N_D of each batch, which follows --demo.batch-size
    assert (ours["agent.lambda_rl"], ours["agent.lambda_bc"], ours["agent.q_filter"]) == (1e-3, None, True)
    her = flatten(cli(["pick-and-place-her"]))
    expected = {
        "no-bc": {"agent.lambda_rl": 1.0, "agent.lambda_bc": 0.0, "log.method": "no_bc"},
        "no-qfilter": {"agent.q_filter": False, "log.method": "no_qfilter"},
        "no-her": {"her.k": 0.0, "log.method": "no_her"},
        "bc": {"her.k": 0.0, "agent.lambda_rl": 0.0, "agent.lambda_bc": 1.0, "agent.q_filter": False,
               "agent.bc_reduction": "mean", "train.collect": False, "train.epochs": 20, "train.cycles": 10,
               "log.method": "bc"},
    }
    for name, changes in expected.items():
        cfg = flatten(cli([f"pick-and-place-{name}"]))
        assert {k: v for k, v in cfg.items() if ours[k] != v} == changes, name
    bc_her = flatten(cli(["pick-and-place-bc-her"]))
    assert {k: v for k, v in bc_her.items() if her[k] != v} == {"log.method": "bc_her"}
    paper = flatten(cli(["pick-and-place-ours-paper"]))
    assert paper["train.batch_size"] == 1024 and paper["agent.hidden"] == (256,) * 4 and paper["agent.lambda_bc"] is None
    assert set(METHODS) == {"her", "ours", "bc", "bc-her", "no-bc", "no-qfilter", "no-her", "paper", "ours-paper"}
    # each description gives the paper's name of the method
    assert all("paper" in d or "ablation" in d for name, (d, _) in presets().items() if name != "reach-ci")


def test_method_plumbing(tmp_path):
    """bc learns offline (no env steps, metrics against updates); bc-her starts from its actor;
    collect_missing makes the default demo set; bc_reduction reaches the loss."""
    demo_dir = tmp_path / "reach_100"
    base = ["--log.tracking-uri", f"sqlite:///{tmp_path}/mlflow.db", "--log.out-dir", str(tmp_path / "runs"),
            "--log.no-progress", "--eval.n-test-rollouts", "2", "--eval.num-envs", "2", "--train.threads", "1",
            "--demo.path", str(demo_dir)]
    bc = cli(["reach-bc", *base, "--train.epochs", "2", "--train.cycles", "2", "--train.updates-per-cycle", "5",
              "--demo.collect-missing"])
    c = build(bc)  # collects the missing default demo set
    assert c.collector is None and not c.loss.uses_critic and c.loss.bc_reduction == "mean"
    assert json.loads((demo_dir / "metadata.json").read_text())["num_episodes"] == 100
    summary = main(bc)
    assert summary["env_steps"] == 0 and summary["updates"] == 20
    client = mlflow.MlflowClient(bc.log.tracking_uri)
    assert [m.step for m in client.get_metric_history(summary["run_id"], "eval/success_rate")] == [10, 20]
    assert "train/success_rate" not in summary["history"][-1] and "loss/value" not in summary["history"][-1]
    best = tmp_path / "runs" / summary["run_id"] / "best.pt"
    from recipes.evaluate import main as evaluate_main

    out = evaluate_main([str(best), "--episodes", "4", "--num-envs", "2", "--log-to-run",
                         "--tracking-uri", bc.log.tracking_uri])
    assert out["episodes"] == 4 and out["task"] == "FetchReach-v4" and 0.0 <= out["success_rate"] <= 1.0
    logged = client.get_metric_history(summary["run_id"], "reeval_best/success_rate")
    assert [m.value for m in logged] == [out["success_rate"]] and logged[0].step == out["epoch"]
    with pytest.raises(FileNotFoundError, match="evaluate: no checkpoint at"):
        evaluate_main([str(tmp_path / "nope.pt")])

    with pytest.raises(ValueError, match="pass --agent.init-actor"):
        build(cli(["reach-bc-her", *base]))
    bc_her = cli(["reach-bc-her", *base, "--agent.init-actor", str(best), "--env.num-envs", "1"])
    c = build(bc_her)
    saved = torch.load(best, weights_only=True)["loss"]
    for name, p in c.loss.actor.state_dict().items():
        assert torch.equal(p, saved[f"actor.{name}"]), name
    for p, tp in zip(c.loss.actor.net.parameters(), c.loss.target_actor.net.parameters()):
        assert torch.equal(p, tp)
    c.collector.shutdown()
    wrong = cli(["reach-bc-her", *base, "--agent.init-actor", str(best), "--agent.hidden", "8", "8"])
    with pytest.raises(ValueError, match=r"best.pt does not match this actor"):
        build(wrong)
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        build(cli(["reach-bc-her", *base, "--agent.init-actor", str(tmp_path / "missing.pt")]))
    with pytest.raises(ValueError, match="needs demonstrations: set --demo.path"):
        build(dataclasses.replace(bc, demo=dataclasses.replace(bc.demo, path=None)))


def test_build_plumbing(tmp_path):
    cfg = custom_config(tmp_path)
    c = build(cfg)
    assert torch.get_num_threads() == 1
    assert c.env.task == "FetchReach-v4" and c.env.batch_size == torch.Size([3])
    assert c.eval_env.batch_size == torch.Size([2])
    assert c.sampler.strategy == "episode" and c.sampler.k == 3.0
    widths = [m.out_features for m in c.loss.actor.net if isinstance(m, torch.nn.Linear)]
    assert widths == [32, 16, 4]
    assert [m.out_features for m in c.loss.critic.net if isinstance(m, torch.nn.Linear)] == [32, 16, 1]
    assert c.loss.gamma == 0.9 and c.loss.polyak == 0.8 and c.loss.action_l2 == 0.5 and c.loss.target_range is None
    assert c.loss.actor.obs_norm.eps == 0.02 and c.loss.actor.goal_norm.clip == 4.0
    assert c.optim.actor.param_groups[0]["lr"] == 3e-4 and c.optim.critic.param_groups[0]["lr"] == 2e-4
    assert c.optim.actor.param_groups[0]["weight_decay"] == 1e-5
    assert c.optim.critic.param_groups[0]["weight_decay"] == 1e-5
    exploration = c.explore_policy.module[1]
    assert (exploration.noise, exploration.noise_scale, exploration.random_eps) == ("uniform", 0.15, 0.05)
    assert c.buffer._batch_size == 64 and c.buffer.storage.max_size == 5000
    assert c.collector.requested_frames_per_batch == 3 * 2 * 50
    assert c.collector.total_frames == 3 * 2 * 50 * 2 * 2
    # seed reaches the envs: same seed, same first goals
    again = build(cfg)
    assert torch.equal(c.env.reset()["desired_goal"], again.env.reset()["desired_goal"])
    for obj in (c, again):
        obj.collector.shutdown()
    with pytest.raises(ValueError, match="max-episode-steps 50"):
        build(dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, max_episode_steps=40)))


def test_main_plumbing(tmp_path):
    cfg = custom_config(tmp_path)
    summary = main(cfg)
    assert summary["epochs"] == 2 and summary["env_steps"] == 2 * 2 * 3 * 2 * 50
    assert summary["updates"] == 2 * 2 * 3
    assert summary["history"][-1]["eval/episodes"] == 3
    mlflow.set_tracking_uri(cfg.log.tracking_uri)
    run = mlflow.get_run(summary["run_id"])
    assert run.info.run_name == "plumbing-run"
    assert mlflow.get_experiment(run.info.experiment_id).name == "plumbing"
    assert run.data.tags["method"] == "her-test" and run.data.tags["task"] == "FetchReach-v4"
    assert run.data.tags["group"] == "plumbing-sweep"
    assert run.data.tags["seed"] == "7" and re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", run.data.tags["git_commit"])
    assert run.data.params == {k: str(v) for k, v in flatten(cfg).items()}
    for key in ("eval/success_rate", "train/success_rate", "loss/actor", "loss/value", "train/q_value",
                "train/env_steps", "train/updates", "time/steps_per_second"):
        assert key in run.data.metrics, key
    assert (tmp_path / "ckpt" / summary["run_id"] / "checkpoint.pt").exists()
    artifacts = [a.path for a in mlflow.MlflowClient().list_artifacts(summary["run_id"], "checkpoints")]
    assert "checkpoints/checkpoint.pt" in artifacts and "checkpoints/best.pt" in artifacts
    assert [a.path for a in mlflow.MlflowClient().list_artifacts(summary["run_id"], "plots")] == ["plots/learning_curve.png"]
    local = (tmp_path / "ckpt" / summary["run_id"] / "metrics.jsonl").read_text().splitlines()
    assert len(local) == 2  # every epoch's metrics are also kept locally
    # target_success stops after the first epoch that reaches it
    stop = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, target_success=0.0))
    assert main(stop)["epochs"] == 1
    # parallel=True builds a ParallelEnv
    par = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, parallel=True, num_envs=2))
    c = build(par)
    try:
        assert isinstance(c.env, ParallelEnv) and c.env.batch_size == torch.Size([2])
    finally:
        c.collector.shutdown()


def test_cli_presets_and_overrides():
    cfg = cli(["push-paper", "--train.batch-size", "512", "--her.k", "2"])
    assert cfg.env.task == "FetchPush-v4" and cfg.agent.hidden == (256, 256, 256, 256)
    assert cfg.train.batch_size == 512 and cfg.her.k == 2.0 and cfg.explore.noise == "uniform"
    assert set(presets()) >= {"reach-her", "push-her", "slide-paper", "pick-and-place-paper", "pick-and-place-ours", "push-bc", "slide-no-her"}


def test_help_documents_every_option():
    out = subprocess.run(
        [sys.executable, "-m", "recipes.train", "push-her", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for name in flatten(Config()):
        flag = "--" + name.replace("_", "-")
        assert flag in out, flag


@pytest.mark.slow
def test_ddpg_her_learns_fetch_reach(tmp_path):
    cfg = reach_ci()
    cfg.log = dataclasses.replace(
        cfg.log, tracking_uri=f"sqlite:///{tmp_path}/mlflow.db", out_dir=str(tmp_path), progress=False
    )
    summary = main(cfg)
    assert summary["best_success"] >= 0.9, summary["history"][-1]


def test_resume_continues_the_same_run(tmp_path):
    cfg = custom_config(tmp_path)
    cfg.train = dataclasses.replace(cfg.train, epochs=2, state_every=1)
    first = main(cfg)
    buffered = first["env_steps"]
    resumed_cfg = dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, epochs=3), log=dataclasses.replace(cfg.log, resume=first["run_id"])
    )
    second = main(resumed_cfg)
    assert second["run_id"] == first["run_id"]
    assert second["epochs"] == 1 and second["history"][0]["train/epoch"] == 3
    assert second["env_steps"] == buffered * 3 // 2 and second["updates"] == first["updates"] * 3 // 2
    mlflow.set_tracking_uri(cfg.log.tracking_uri)
    history = mlflow.MlflowClient().get_metric_history(first["run_id"], "eval/success_rate")
    assert [m.step for m in history] == [buffered // 2, buffered, buffered * 3 // 2]
    # a resumed run refuses other options, and a finished one asks for more epochs
    with pytest.raises(ValueError, match="agent.gamma: saved 0.9, given 0.5"):
        main(dataclasses.replace(resumed_cfg, agent=dataclasses.replace(cfg.agent, gamma=0.5)))
    with pytest.raises(ValueError, match="larger than 3"):
        main(resumed_cfg)


def test_resume_restores_buffer_and_networks(tmp_path):
    from torchrl_demo.trainers import load_training_state

    cfg = custom_config(tmp_path)
    cfg.train = dataclasses.replace(cfg.train, epochs=1, state_every=1)
    summary = main(cfg)
    c = build(cfg)
    extra = load_training_state(tmp_path / "ckpt" / summary["run_id"], loss=c.loss, optim=c.optim, buffer=c.buffer)
    assert extra["epoch"] == 1 and len(c.buffer) == summary["env_steps"]
    assert int(c.loss.actor.obs_norm.count) == summary["env_steps"]
    assert c.buffer.sample()["her_relabelled"].any()
    c.collector.shutdown()
    with pytest.raises(FileNotFoundError, match="no resumable state"):
        load_training_state(tmp_path / "nowhere", loss=c.loss, optim=c.optim, buffer=c.buffer)


def test_evaluate_success_rate_is_exact():
    # 9 of 10 successes must reach a 0.9 target (a float32 mean gives 0.89999998)
    from tensordict import TensorDict

    from torchrl_demo.trainers import evaluate, final_step_success

    class Fixed:
        batch_size = torch.Size([10])

        def rollout(self, steps, policy, break_when_any_done):
            success = torch.zeros(10, steps)
            success[:9, -1] = 1
            return TensorDict({"next": {"is_success": success, "reward": torch.zeros(10, steps, 1)}}, [10, steps])

    assert evaluate(Fixed(), None, 10, 5)["success_rate"] >= 0.9
    flat = Fixed().rollout(5, None, False).reshape(-1)
    done = torch.zeros(50, 1, dtype=torch.bool)
    done[4::5] = True
    flat.set(("next", "done"), done)
    assert final_step_success(flat) == 0.9


def test_kill_and_resume_loses_nothing(tmp_path):
    """SIGKILL a run in a subprocess after a saved state, resume it, check counters and history."""
    import os
    import signal
    import time as t

    cfg = custom_config(tmp_path)
    args = [
        sys.executable, "-m", "recipes.train", "reach-her", "--env.num-envs", "3", "--train.epochs", "30",
        "--train.cycles", "3", "--train.episodes-per-env", "2", "--train.updates-per-cycle", "3",
        "--train.batch-size", "64", "--train.buffer-size", "5000", "--train.seed", "7", "--eval.n-test-rollouts", "3",
        "--eval.num-envs", "2", "--log.tracking-uri", cfg.log.tracking_uri, "--log.out-dir", cfg.log.out_dir,
        "--log.no-progress",
    ]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = t.time() + 300
        state = None
        while t.time() < deadline and state is None:
            found = list((tmp_path / "ckpt").glob("*/state/checkpoint.pt"))
            state = found[0] if found else None
            t.sleep(0.2)
        assert state is not None, "no state was saved"
        t.sleep(1.0)  # let it get into the next epoch, then kill it mid-epoch
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    run_id = state.parents[1].name
    per_epoch = 3 * 3 * 2 * 50
    state_dir = state.parents[1]
    saved = next(p / "checkpoint.pt" for p in (state_dir / "state", state_dir / "state.old") if (p / "checkpoint.pt").exists())
    saved_epoch = torch.load(saved, weights_only=True)["extra"]["epoch"]
    total = saved_epoch + 2
    resumed = cli(args[3:] + ["--log.resume", run_id, "--train.epochs", str(total)])
    summary = main(resumed)
    assert summary["run_id"] == run_id and summary["env_steps"] == total * per_epoch
    mlflow.set_tracking_uri(cfg.log.tracking_uri)
    steps = sorted(m.step for m in mlflow.MlflowClient().get_metric_history(run_id, "train/epoch"))
    assert steps == [per_epoch * (i + 1) for i in range(total)], steps  # no gaps, no duplicates
    c = build(resumed)
    from torchrl_demo.trainers import load_training_state

    load_training_state(tmp_path / "ckpt" / run_id, loss=c.loss, optim=c.optim, buffer=c.buffer)
    assert len(c.buffer) == min(total * per_epoch, 5000)  # the buffer survived the kill and kept growing
    c.collector.shutdown()


def _gl_available() -> bool:
    import os

    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    probe = subprocess.run(
        [sys.executable, "-c", "import gymnasium as gym, gymnasium_robotics; gym.register_envs(gymnasium_robotics); "
         "e = gym.make('FetchReach-v4', render_mode='rgb_array'); e.reset(); e.render()"],
        env=env, capture_output=True,
    )
    return probe.returncode == 0
