"""A run killed at any point resumes with nothing lost: each recovery path is reached on purpose
by a run that SIGKILLs itself at a chosen point (no sleeps), then ``--log.resume`` continues it
and the metrics have no gap and no duplicate."""

import json
import signal
import subprocess
import sys

import mlflow
import pytest

from recipes.build import build
from recipes.config import flatten
from recipes.train import cli, main
from torchrl_demo.trainers import find_training_state, load_training_state, read_checkpoint

pytestmark = pytest.mark.mujoco

# Runs recipes.train's command line in this process and SIGKILLs it at a chosen point (argv: POINT
# EPOCH FLAGS...); the hooks wrap the functions the recipe calls, the recipe itself is unchanged.
#   after_state EPOCH:     right after the state of EPOCH is written, before its metrics are logged
#   mid_epoch EPOCH:       after the first cycle's updates of EPOCH (the state on disk is EPOCH - 1's)
#   between_renames EPOCH: inside save_training_state of EPOCH, between state -> state.old and
#                          state.tmp -> state (no state/ at all on disk)
KILLER = r"""
import os, pathlib, signal, sys
import recipes.train as train
from torchrl_demo.record import MLflowLogger

point, epoch = sys.argv[1], int(sys.argv[2])
kill = lambda: os.kill(os.getpid(), signal.SIGKILL)
if point == "after_state":
    save = train.save_training_state
    def hook(*args, **kwargs):
        out = save(*args, **kwargs)
        if kwargs["extra"]["epoch"] == epoch:
            kill()
        return out
    train.save_training_state = hook
elif point == "mid_epoch":
    log, update, logged = MLflowLogger.log_metrics, train.update, []
    def log_hook(self, metrics, step):
        log(self, metrics, step)
        if "train/epoch" in metrics:  # not the starting policy's evaluation at step 0
            logged.append(metrics["train/epoch"])
    def update_hook(*args, **kwargs):
        out = update(*args, **kwargs)
        if logged and logged[-1] == epoch - 1:
            kill()
        return out
    MLflowLogger.log_metrics, train.update = log_hook, update_hook
elif point == "between_renames":
    rename, saves = pathlib.Path.rename, []
    def hook(self, target):
        if self.name == "state.tmp" and pathlib.Path(target).name == "state":
            saves.append(1)
            if len(saves) == epoch:  # state_every=1: the n-th save is epoch n's
                kill()
        return rename(self, target)
    pathlib.Path.rename = hook
else:
    raise SystemExit(f"unknown kill point {point}")
train.main(train.cli(sys.argv[3:]))
raise SystemExit("the kill point was never reached")
"""

PER_EPOCH = 50  # env steps: 1 env x 1 episode x 50 steps, 1 cycle per epoch


def _flags(store) -> list[str]:
    return [
        "reach-her",
        "--env.num-envs",
        "1",
        "--train.cycles",
        "1",
        "--train.episodes-per-env",
        "1",
        "--train.updates-per-step",
        "0.1",
        "--train.batch-size",
        "32",
        "--train.buffer-size",
        "5000",
        "--train.seed",
        "7",
        "--train.threads",
        "1",
        "--train.state-every",
        "1",
        "--agent.hidden",
        "32",
        "32",
        "--eval.n-test-rollouts",
        "1",
        "--eval.num-envs",
        "1",
        "--log.tracking-uri",
        f"sqlite:///{store}/mlflow.db",
        "--log.out-dir",
        str(store / "runs"),
        "--log.no-progress",
    ]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One MLflow store for the module (made once: creating one takes seconds)."""
    path = tmp_path_factory.mktemp("resume")
    mlflow.MlflowClient(f"sqlite:///{path}/mlflow.db").search_experiments()
    return path


def _killed_run(store, point: str, epoch: int):
    """Starts a 4-epoch run that kills itself at ``point`` of ``epoch``; returns its run directory."""
    before = set((store / "runs").glob("*")) if (store / "runs").exists() else set()
    proc = subprocess.run(
        [sys.executable, "-c", KILLER, point, str(epoch), *_flags(store), "--train.epochs", "4"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    (run_dir,) = set((store / "runs").glob("*")) - before
    return run_dir


def _logged_epochs(store, run_id) -> list[tuple[int, float]]:
    history = mlflow.MlflowClient(f"sqlite:///{store}/mlflow.db").get_metric_history(run_id, "train/epoch")
    return sorted((m.step, m.value) for m in history)


def _local_epochs(run_dir) -> list[int]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["step"] == 0 and "train/epoch" not in rows[0]  # the starting policy's evaluation, no epoch
    return [r["train/epoch"] for r in rows[1:]]


# point, epoch, (epochs whose metrics were logged before the kill, the state restored, the first epoch the
# resumed run trains)
PATHS = {
    "state written, metrics not": ("after_state", 2, ([1], "state", 3)),
    "state of an earlier epoch only": ("mid_epoch", 3, ([1, 2], "state", 3)),
    "between the two renames": ("between_renames", 3, ([1, 2], "state.old", 3)),
}


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted(PATHS))
def test_killed_run_resumes_with_no_gap_and_no_duplicate(store, path):
    point, epoch, (logged, restored, first_trained) = PATHS[path]
    run_dir = _killed_run(store, point, epoch)
    run_id = run_dir.name
    # what the kill left: the metrics logged so far, and the state a resume restores
    assert [e for _, e in _logged_epochs(store, run_id)] == logged == _local_epochs(run_dir)
    state = find_training_state(run_dir, with_buffer=True)
    assert state.name == restored
    saved = read_checkpoint(state / "checkpoint.pt")["extra"]
    assert saved["epoch"] == first_trained - 1 and saved["env_steps"] == (first_trained - 1) * PER_EPOCH
    if point == "between_renames":
        assert sorted(p.name for p in run_dir.glob("state*")) == ["state.old", "state.tmp"]
        assert read_checkpoint(run_dir / "state.tmp" / "checkpoint.pt")["extra"]["epoch"] == epoch

    summary = main(cli([*_flags(store), "--train.epochs", "4", "--log.resume", run_id]))
    assert summary["run_id"] == run_id
    assert [h["train/epoch"] for h in summary["history"]] == list(range(first_trained, 5))
    assert summary["env_steps"] == 4 * PER_EPOCH and summary["updates"] == 4 * PER_EPOCH // 10
    # every epoch logged exactly once, at its env step, in MLflow and in the local copy
    assert _logged_epochs(store, run_id) == [(PER_EPOCH * e, float(e)) for e in range(1, 5)]
    assert _local_epochs(run_dir) == [1, 2, 3, 4]
    if point == "after_state":  # the epoch whose metrics the kill lost is logged from the state, as measured
        client = mlflow.MlflowClient(f"sqlite:///{store}/mlflow.db")
        success = {m.step: m.value for m in client.get_metric_history(run_id, "eval/success_rate")}
        assert success[epoch * PER_EPOCH] == saved["metrics"]["eval/success_rate"]
    assert mlflow.MlflowClient(f"sqlite:///{store}/mlflow.db").get_run(run_id).info.status == "FINISHED"
    assert sorted(p.name for p in run_dir.glob("state*")) == ["state"]  # no leftovers of the interrupted save


def test_resume_restores_buffer_and_networks_and_refuses_other_options(store):
    flags = [*_flags(store), "--train.epochs", "1"]
    first = main(cli(flags))
    run_dir = store / "runs" / first["run_id"]
    c = build(cli(flags))
    try:
        extra = load_training_state(run_dir, loss=c.loss, optim=c.optim, buffer=c.buffer)
        assert extra["epoch"] == 1 and len(c.buffer) == first["env_steps"] == PER_EPOCH
        assert int(c.loss.actor.obs_norm.count) == first["env_steps"]
        assert c.buffer.sample()["her_relabelled"].any()  # the buffer's own seeded generator
    finally:
        c.collector.shutdown()
    with pytest.raises(FileNotFoundError, match="no resumable state"):
        load_training_state(store / "nowhere", loss=c.loss, optim=c.optim, buffer=c.buffer)
    resume = ["--log.resume", first["run_id"]]
    # a resumed run refuses other options, and a finished one asks for more epochs
    with pytest.raises(ValueError, match="agent.gamma: saved 0.98, given 0.5"):
        main(cli([*flags, "--train.epochs", "2", "--agent.gamma", "0.5", *resume]))
    with pytest.raises(ValueError, match="larger than 1"):
        main(cli([*flags, *resume]))
    # --log.resume alone: the options the run saved, with --train.epochs on top
    alone = cli(
        [
            *resume,
            "--log.out-dir",
            str(store / "runs"),
            "--log.tracking-uri",
            f"sqlite:///{store}/mlflow.db",
            "--train.epochs",
            "2",
        ]
    )
    assert flatten(alone) == flatten(cli([*flags, "--train.epochs", "2", *resume]))
    assert main(alone)["epochs"] == 1
