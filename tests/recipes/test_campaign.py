"""recipes.campaign: named sets of trainings as Ray Tune trials, listed with their budgets, stopped and
continued without running a finished trial again or counting a run twice."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest

from recipes.campaign import main, trials_of

ROOT = Path(__file__).resolve().parents[2]


def test_dry_run_lists_every_trial_with_its_budget(capsys):
    assert main(["fetch", "--seeds", "0", "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    # 3 tasks x (HER, Ours, No BC, No Q-Filter, No HER, BC, BC+HER)
    assert lines[-1].startswith("campaign fetch: 21 trials, ~") and len(lines) == 22
    push = next(line for line in lines if line.startswith("push-ours-s0:"))
    assert "300,000 env steps" in push and "--train.epochs 60 --train.seed 0" in push
    bc_her = next(line for line in lines if line.startswith("slide-bc-her-s0:"))
    assert "(after slide-bc-s0)" in bc_her and "1,000,000 env steps" in bc_her

    assert main(["stack-table", "--seeds", "3", "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1].startswith("campaign stack-table: 30 trials")  # 6 cells x 5 methods
    # the fewest epochs of each preset's size that reach 1,000,000 env steps: Stack6 epochs are 25,000 steps
    stack6 = next(line for line in lines if line.startswith("stack6-step-ours-s3:"))
    assert "1,000,000 env steps" in stack6 and "stack6-ours --env.reward step --train.epochs 40 --train.seed 3" in stack6


def test_every_campaign_names_distinct_trials():
    for name in ("stack-table", "fetch", "ablations", "smoke"):
        names = [t.name for t in trials_of(name)]
        assert len(names) == len(set(names)), name
        for trial in trials_of(name):  # a BC+HER trial's BC trial is in the same campaign
            assert trial.init_from is None or trial.init_from in names


def test_bad_flags_exit_with_one_line(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["smoke", "--seeds", "-1"])
    assert stop.value.code == 2
    assert "--seeds -1: give one or more seeds >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["nonsense"])
    assert stop.value.code == 2


def _campaign(tmp_path: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "recipes.campaign",
        "smoke",
        "--cpus",
        "1",  # one trial at a time: the second is unfinished when the first is done
        "--out-dir",
        str(tmp_path / "runs"),
        "--tracking-uri",
        f"sqlite:///{tmp_path}/mlflow.db",
        "--no-report",
    ]


def _finish(command: list[str], timeout: float) -> tuple[int, str]:
    """``(exit status, output)`` of ``command``; past ``timeout`` its process group is killed and the test fails."""
    proc = subprocess.Popen(
        command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    try:
        out = proc.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"{' '.join(command)} did not end within {timeout} s:\n{proc.communicate()[0]}")
    return proc.returncode, out


@pytest.mark.mujoco
def test_smoke_campaign_stopped_and_rerun_finishes_the_rest_once(tmp_path):
    markers = tmp_path / "runs" / "campaigns" / "smoke"
    first = subprocess.Popen(
        _campaign(tmp_path), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    deadline = time.monotonic() + 300
    while not list(markers.glob("*.done")) and first.poll() is None:
        assert time.monotonic() < deadline, "no trial finished within 300 s"
        time.sleep(0.2)
    os.killpg(first.pid, signal.SIGINT)  # Ctrl-C in the campaign's terminal
    out = first.communicate(timeout=180)[0]
    assert "campaign smoke: 1/2 trials finished" in out, out
    time.sleep(3)
    left = subprocess.run(["pgrep", "-f", str(tmp_path / "runs")], capture_output=True, text=True).stdout.split()
    assert left == [], f"processes left behind: {left}"

    code, again = _finish(_campaign(tmp_path), 300)
    assert code == 0, again
    assert "campaign smoke: 1 of 2 trials finished before; running 1" in again
    assert "campaign smoke: 2/2 trials finished" in again
    assert sorted(p.name for p in markers.glob("*.done")) == ["reach-her-s0.done", "reach-her-s1.done"]

    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    experiments = [e.experiment_id for e in client.search_experiments()]
    runs = [r for r in client.search_runs(experiments) if r.data.tags.get("group") == "smoke"]
    # one run per trial (a trial stopped before its first saved state is removed and started over), each
    # finished and re-evaluated once
    assert sorted(r.info.run_name for r in runs) == ["reach-her-s0", "reach-her-s1"]
    for run in runs:
        assert run.info.status == "FINISHED"
        assert len(client.get_metric_history(run.info.run_id, "reeval/final/success_rate")) == 1

    # everything finished: a third call runs nothing
    code, third = _finish(_campaign(tmp_path), 120)
    assert code == 0 and "2 of 2 trials finished before; running 0" in third
