"""Every input a user can get wrong ends the real CLI with one line naming it, exit status 2, within
seconds, and with no process left behind, under the presets' default (async) collector."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tests.envs.test_demo_reset import RandomActor, demo_set
from torchrl_demo.data.demos import load_demo_set, save_demo_set
from torchrl_demo.modules import make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss
from torchrl_demo.trainers import DDPGOptimizers, save_checkpoint

pytestmark = pytest.mark.mujoco
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Demo sets and checkpoints, each wrong in one way, and a finished tiny run to resume."""
    d = tmp_path_factory.mktemp("inputs")
    push = d / "push"
    demo_set(push, "FetchPush-v4", RandomActor(0), episodes=2)
    demo_set(d / "reach", "FetchReach-v4", RandomActor(0), episodes=2)
    shutil.copytree(push, d / "truncated")
    data = d / "truncated" / "episodes" / "observation.memmap"
    data.write_bytes(data.read_bytes()[:100])
    shutil.copytree(push, d / "badjson")
    (d / "badjson" / "metadata.json").write_text('{"format": ')
    shutil.copytree(push, d / "nan")
    obs = np.memmap(d / "nan" / "episodes" / "observation.memmap", dtype=np.float32, mode="r+")
    obs[3] = np.nan
    obs.flush()
    episodes, meta = load_demo_set(push)
    sim = ("is_success", "sim_state", "sim_goal", ("next", "sim_state"), ("next", "sim_goal"))
    save_demo_set(d / "nosim", episodes.exclude(*sim), task="FetchPush-v4", generator={"name": "test"}, seed=0)
    (d / "garbage.pt").write_bytes(b"not a checkpoint")
    _, actor, critic = make_actor_critic(10, 3, -torch.ones(4), torch.ones(4), hidden=(8,))
    loss = GoalDDPGLoss(actor, critic, lambda_bc=0.0)
    save_checkpoint(d / "other.pt", loss=loss, optim=DDPGOptimizers.adam(loss, actor_lr=1e-3, critic_lr=1e-3), extra={})
    out = run_cli(
        ["reach-her", "--train.epochs", "1", "--train.cycles", "1", "--eval.n-test-rollouts", "1", "--eval.num-envs", "1"],
        d,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    run_id = next(p.name for p in (d / "runs").iterdir())
    return d, run_id


def run_cli(args, d, timeout=60):
    flags = [
        "--log.out-dir",
        str(d / "runs"),
        "--log.tracking-uri",
        f"sqlite:///{d}/mlflow.db",
        "--log.no-progress",
        "--train.threads",
        "1",
    ]
    start = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "recipes.train", *args, *flags],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
        seconds = time.monotonic() - start
    finally:
        left = _group_alive(proc.pid)
        if left:
            os.killpg(proc.pid, signal.SIGKILL)
    return SimpleNamespace(returncode=proc.returncode, stdout=stdout, stderr=stderr, seconds=seconds, left=left)


def _group_alive(pgid: int, wait: float = 5.0) -> bool:
    """Whether a process of the group ``pgid`` is still there ``wait`` seconds after its leader ended."""
    deadline = time.monotonic() + wait
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return False
        if time.monotonic() > deadline:
            return True
        time.sleep(0.2)


CASES = {
    "other task": (
        ["push-ours", "--demo.path", "{d}/reach"],
        "--demo.path {d}/reach: ",
        "demos of task 'FetchReach-v4', but they are used with 'FetchPush-v4'",
    ),
    "missing set": (["push-ours", "--demo.path", "{d}/nowhere"], "--demo.path {d}/nowhere: ", "does not exist"),
    "truncated": (["push-ours", "--demo.path", "{d}/truncated"], "--demo.path {d}/truncated: ", "observation"),
    "invalid json": (["push-ours", "--demo.path", "{d}/badjson"], "--demo.path {d}/badjson: ", "not valid JSON"),
    "nan": (["push-ours", "--demo.path", "{d}/nan"], "--demo.path {d}/nan: ", "NaN"),
    "no sim states": (["push-ours-resets", "--demo.path", "{d}/nosim"], "--demo.path {d}/nosim: ", "no simulator states"),
    "init actor missing": (
        ["push-bc-her", "--agent.init-actor", "{d}/none.pt"],
        "--agent.init-actor {d}/none.pt",
        "no checkpoint",
    ),
    "init actor unreadable": (
        ["push-bc-her", "--agent.init-actor", "{d}/garbage.pt"],
        "--agent.init-actor {d}/garbage.pt: ",
        "not a readable checkpoint",
    ),
    "init actor of other networks": (
        ["push-bc-her", "--agent.init-actor", "{d}/other.pt"],
        "--agent.init-actor {d}/other.pt: ",
        "does not match this actor",
    ),
    "resume missing run": (["reach-her", "--log.resume", "nope"], "--log.resume nope", "no run directory"),
    "resume changed option": (
        ["reach-her", "--train.epochs", "2", "--agent.gamma", "0.5", "--log.resume", "{run}"],
        "--log.resume {run}: ",
        "agent.gamma: saved 0.98, given 0.5",
    ),
    "episode length": (
        ["push-her", "--env.max-episode-steps", "40", "--train.updates-per-step", "0.025"],
        "--env.max-episode-steps 40: ",
        "truncated after 50 steps",
    ),
    "ray address": (
        ["push-her", "--train.collector", "ray", "--ray.address", "127.0.0.1:9"],
        "--ray.address 127.0.0.1:9: ",
        "no Ray head answers",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_input_is_one_line_exit_2_and_nothing_left_running(inputs, case):
    d, run_id = inputs
    args, names, says = CASES[case]
    args = [a.format(d=d, run=run_id) for a in args]
    out = run_cli(args, d)
    lines = [line for line in out.stderr.strip().splitlines() if line.strip()]
    assert out.returncode == 2, out.stderr
    assert lines[-1].startswith("recipes.train: error: "), out.stderr
    assert names.format(d=d, run=run_id) in lines[-1] and says in lines[-1], lines[-1]
    assert "Traceback" not in out.stderr
    assert out.seconds < 60 and not out.left
    # the dependencies' notices stay off a normal run's terminal (--log.verbose keeps them)
    assert "AdroitHand" not in out.stderr and "[INFO]" not in out.stderr and "INFO mlflow" not in out.stderr


def test_sigterm_during_training_shuts_the_workers_down(inputs):
    d, _ = inputs
    flags = ["--log.out-dir", str(d / "runs"), "--log.tracking-uri", f"sqlite:///{d}/mlflow.db", "--log.no-progress"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "recipes.train", "reach-her", "--train.collector", "async", *flags],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None and not _children(proc.pid):
            time.sleep(0.5)  # the collector's worker process started: training is under way
        if not _children(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
            _, stderr = proc.communicate(timeout=60)
            pytest.fail(f"the async collector never started its worker (exit {proc.returncode}): {stderr[-3000:]}")
        time.sleep(2)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
        assert not _group_alive(proc.pid), "a process of the run outlived it"
    finally:
        if _group_alive(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode != 0


RAISE_AT_START = """
import sys
import recipes.train as train
def fail(*args, **kwargs):
    raise RuntimeError("the starting policy's evaluation failed")
train.evaluate = fail  # raises right after the collector's worker started, before its first batch
train.main(train.cli(sys.argv[1:]))
"""


def test_an_error_just_after_the_workers_started_does_not_hang_the_exit(inputs):
    d, _ = inputs
    flags = ["--log.out-dir", str(d / "runs"), "--log.tracking-uri", f"sqlite:///{d}/mlflow.db", "--log.no-progress"]
    proc = subprocess.Popen(
        [sys.executable, "-c", RAISE_AT_START, "reach-her", *flags],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        stderr = "(no exit within 120 s)"
    finally:
        left = _group_alive(proc.pid)
        if left:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "the starting policy's evaluation failed" in stderr, stderr[-2000:]
    assert proc.returncode not in (0, None) and not left


def _children(pid: int) -> list[str]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return out.stdout.split()
