"""recipes.evaluate re-measures checkpoints on fixed task sets (paired across checkpoints), logs to
their runs, and recipes.report --evaluate-missing fills in runs that were never re-evaluated."""

import dataclasses

import mlflow
import pytest
import torch

from recipes.build import build
from recipes.evaluate import demo_state_check, evaluate_checkpoint
from recipes.evaluate import main as evaluate_main
from recipes.presets import her, ours
from recipes.report import main as report_main
from recipes.train import _extra
from torchrl_demo.data.demos import load_demo_set, save_demo_set
from torchrl_demo.trainers import save_checkpoint

pytestmark = pytest.mark.mujoco


def zero_policy_checkpoint(path, cfg, critic_seed: int):
    """A checkpoint whose actor always outputs the zero action (the critic differs with the seed):
    its success depends on the tasks only."""
    c = build(cfg)
    c.collector.shutdown()
    c.eval_env.close()
    with torch.no_grad():
        last = c.loss.actor.net[-1]
        last.weight.zero_(), last.bias.zero_()
        torch.manual_seed(critic_seed)
        for p in c.loss.critic.net.parameters():
            p.normal_()
    save_checkpoint(path, loss=c.loss, optim=c.optim, extra=_extra(cfg, 0, 1234, 40, 0.0))
    return path


def test_fixed_task_sets_are_paired_and_disjoint(tmp_path):
    cfg = her("FetchReach-v4")
    cfg.train = dataclasses.replace(cfg.train, buffer_size=1000, threads=1)
    cfg.log = dataclasses.replace(cfg.log, out_dir=str(tmp_path), progress=False)
    run = tmp_path / "run0"
    a = zero_policy_checkpoint(run / "checkpoint.pt", cfg, 1)
    b = zero_policy_checkpoint(run / "best.pt", cfg, 2)
    ea = evaluate_checkpoint(a, 40, num_envs=4)
    eb = evaluate_checkpoint(b, 40, num_envs=4)
    sel = evaluate_checkpoint(a, 40, num_envs=4, tasks="select")
    # the same policy on the same tasks: the same outcome per episode, whatever else the checkpoint holds
    assert ea["outcomes"] == eb["outcomes"] and len(ea["outcomes"]) == 40
    # goals within 5 cm of the start are rare but do happen: the vectors tell the task sets apart
    assert 0 < sum(ea["outcomes"]) < 40 or 0 < sum(sel["outcomes"]) < 40
    assert ea["outcomes"] != sel["outcomes"]
    lo, hi = ea["interval"]
    assert lo <= ea["success_rate"] <= hi and ea["env_steps"] == 1234

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment("FetchReach-v4")
    with mlflow.start_run(run_name="r") as r:
        mlflow.set_tags({"method": "her", "task": "FetchReach-v4", "seed": 0})
        mlflow.log_metric("eval/success_rate", 0.5, step=1234)
    run_dir = tmp_path / "runs" / r.info.run_id
    run_dir.mkdir(parents=True)
    (run / "checkpoint.pt").rename(run_dir / "checkpoint.pt")
    # a run that was never re-evaluated: the report evaluates its checkpoints and logs them
    report_main(
        [
            "--tracking-uri",
            uri,
            "--out",
            str(tmp_path / "report"),
            "--evaluate-missing",
            "--out-dir",
            str(tmp_path / "runs"),
            "--episodes",
            "20",
        ]
    )
    client = mlflow.MlflowClient(uri)
    logged = client.get_metric_history(r.info.run_id, "reeval/final/success_rate")
    assert len(logged) == 1 and logged[0].step == 1234
    assert [m.value for m in client.get_metric_history(r.info.run_id, "reeval/final/episodes")] == [20]
    assert "| her | 1 | 1,234 | **" in (tmp_path / "report" / "report.md").read_text()  # re-evaluated, not n/a
    # by run id, several at once; logged under reselect/ for the selection tasks
    out = evaluate_main(
        [
            "--run",
            r.info.run_id,
            "--out-dir",
            str(tmp_path / "runs"),
            "--episodes",
            "8",
            "--num-envs",
            "4",
            "--tasks",
            "select",
            "--log-to-run",
            "--tracking-uri",
            uri,
        ]
    )
    assert [o["tasks"] for o in out] == ["select"]
    assert len(client.get_metric_history(r.info.run_id, "reselect/final/success_rate")) == 1
    with pytest.raises(FileNotFoundError, match="no checkpoint.pt or best.pt in"):
        evaluate_main(["--run", "nope", "--out-dir", str(tmp_path / "runs")])
    with pytest.raises(FileNotFoundError, match="evaluate: no checkpoint at"):
        evaluate_main([str(tmp_path / "nope.pt")])


def test_demo_states_replay_the_successful_demonstrations_and_compare_the_critic(tmp_path):
    from demos.collect import collect
    from demos.scripted import DEFAULT_QUALITY

    demos, _, _ = collect("FetchReach-v4", 4, quality=DEFAULT_QUALITY["FetchReach-v4"], seed=0, progress=False)
    save_demo_set(tmp_path / "demos", demos, task="FetchReach-v4", generator={"name": "test"}, seed=0)
    episodes, _ = load_demo_set(tmp_path / "demos")
    succeeded = int((episodes.get(("next", "is_success"))[:, -1] > 0.5).sum())
    assert succeeded >= 1
    cfg = ours("FetchReach-v4")
    cfg.demo = dataclasses.replace(cfg.demo, path=str(tmp_path / "demos"))
    cfg.train = dataclasses.replace(cfg.train, buffer_size=1000, threads=1)
    cfg.log = dataclasses.replace(cfg.log, out_dir=str(tmp_path), progress=False)
    c = build(cfg)
    c.collector.shutdown()
    c.eval_env.close()
    with torch.no_grad():  # an actor that never moves, a critic that rates every action 1.0
        for last in (c.loss.actor.net[-1], c.loss.critic.net[-1]):
            last.weight.zero_(), last.bias.zero_()
        c.loss.critic.net[-1].bias.fill_(1.0)
    path = tmp_path / "run" / "checkpoint.pt"
    save_checkpoint(path, loss=c.loss, optim=c.optim, extra=_extra(cfg, 0, 1234, 40, 0.0))

    out = demo_state_check(path, (0.0, 0.9), num_envs=3)
    start, late = out["rows"]
    # only the successful demonstrations, from their own states: at 90 % of the episode the scripted
    # demonstrator is at its goal, so standing still succeeds there; from the start it does not
    assert start["starts"] == late["starts"] == succeeded and out["all"]["starts"] == 2 * succeeded
    assert late["step"] == 45 and late["policy_success"] == 1.0
    assert start["policy_success"] < 1.0
    # a critic that cannot tell the actions apart: no gap, and the strict filter accepts none of them
    assert start["gap"] == 0.0 and start["accept_policy_fails"] == 0.0 and late["gap_policy_fails"] is None

    no_demos = her("FetchReach-v4")
    no_demos.train = cfg.train
    no_demos.log = cfg.log
    h = build(no_demos)
    h.collector.shutdown()
    h.eval_env.close()
    save_checkpoint(tmp_path / "her" / "checkpoint.pt", loss=h.loss, optim=h.optim, extra=_extra(no_demos, 0, 10, 1, 0.0))
    with pytest.raises(ValueError, match="demo.path"):
        demo_state_check(tmp_path / "her" / "checkpoint.pt")
