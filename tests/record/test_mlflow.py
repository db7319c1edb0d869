"""The MLflow logger: a TorchRL Logger that keeps every run complete in its directory and in MLflow.

Server tests run a real `mlflow server` behind a gate that can cut or hang its connections
(tests/record/mlflow_server.py).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys
import warnings
from pathlib import Path

import mlflow
import pytest
import torch
from torchrl.record.loggers import Logger

import torchrl_demo.record.mlflow as mlflow_module
from tests.record import mlflow_server as server
from tests.record.mlflow_server import history, tracker_warnings
from torchrl_demo.record import LocalRun, MLflowLogger, mlflow_run_id, upload

_empty_store, sqlite_store, mlflow_server, gate, _in_tmp_path = server.FIXTURES


# -- without a server -----------------------------------------------------------------------------


def test_tracker_is_a_torchrl_logger(tmp_path, sqlite_store):
    uri = sqlite_store()
    t = MLflowLogger("exp", uri, log_dir=tmp_path / "runs", run_name="r")
    assert isinstance(t, Logger) and t.online and t.run_id == t.mlflow_run_id
    assert isinstance(t.experiment, mlflow.MlflowClient)
    t.with_prefix("eval").log_scalar("success_rate", 0.5, step=100)  # torchrl's PrefixLogger
    t.log_scalar("loss", 2.0)  # no step: the key's next step
    t.log_scalar("loss", 1.0)
    t.log_metrics({"train/q": torch.tensor(-1.5)}, step=100)
    t.log_video("episode", torch.randint(0, 255, (4, 3, 8, 8), dtype=torch.uint8), step=7)
    t.log_hparams({"agent": {"gamma": 0.98}, "seed": 3})
    with pytest.raises(NotImplementedError, match="MLflow has no histograms"):
        t.log_histogram("h", [1, 2])
    with pytest.raises(TypeError, match="metric 'bad': expected a number"):
        t.log_metrics({"bad": "x"}, step=1)
    assert t.state_dict()["local"] == {"run_id": t.run_id, "mlflow_run_id": t.run_id}
    t.shutdown()
    client = mlflow.MlflowClient(uri)
    run = client.get_run(t.run_id)
    assert run.info.status == "FINISHED" and run.info.run_name == "r"
    assert run.data.params == {"agent.gamma": "0.98", "seed": "3"}
    assert history(uri, t.run_id, "eval/success_rate") == [(100, 0.5)]
    assert history(uri, t.run_id, "loss") == [(0, 2.0), (1, 1.0)]
    assert history(uri, t.run_id, "train/q") == [(100, -1.5)]
    assert [a.path for a in client.list_artifacts(t.run_id, "videos")] == ["videos/episode_step_0007.gif"]
    # the run directory holds the same
    local = LocalRun.open(t.run_dir)
    assert local.meta["status"] == "FINISHED" and local.meta["params"] == run.data.params
    assert [(r["step"], r.get("loss")) for r in local.rows if "loss" in r] == [(0, 2.0), (1, 1.0)]


def test_tracker_leaves_the_users_mlflow_state_and_environment_alone(tmp_path, monkeypatch, sqlite_store):
    """No fluent API, no process-wide tracking URI, no environment variables: a user's active run
    in another store stays active and untouched."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)  # restored after the test
    env_before = dict(os.environ)
    # executing the module (a fresh copy, not replacing the imported one) sets nothing: it used to
    # set MLFLOW_HTTP_REQUEST_* when imported
    spec = importlib.util.spec_from_file_location("mlflow_copy", mlflow_module.__file__)
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    assert dict(os.environ) == env_before
    user_uri, tracker_uri = sqlite_store("user"), sqlite_store("tracker")
    previous_uri = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(user_uri)  # (sets MLFLOW_TRACKING_URI itself)
    try:
        with mlflow.start_run() as user_run:
            mlflow.log_metric("user/metric", 1.0, step=1)
            env_before = dict(os.environ)
            t = MLflowLogger("exp", tracker_uri, log_dir=tmp_path / "runs")
            t.log_hparams({"x": 1})
            t.log_metrics({"eval/success_rate": 0.25}, step=5)
            t.set_tags({"method": "ours"})
            t.end()
            assert dict(os.environ) == env_before
            assert mlflow.active_run().info.run_id == user_run.info.run_id
            assert mlflow.get_tracking_uri() == user_uri
            mlflow.log_metric("user/metric", 2.0, step=2)  # the user's run still takes metrics
        user = mlflow.MlflowClient(user_uri).get_run(user_run.info.run_id)
        assert set(user.data.metrics) == {"user/metric"} and user.data.params == {} and "method" not in user.data.tags
        assert user.info.status == "FINISHED"
        assert len(mlflow.MlflowClient(user_uri).search_runs([user.info.experiment_id])) == 1
        ours = mlflow.MlflowClient(tracker_uri).get_run(t.run_id)
        assert ours.info.status == "FINISHED" and ours.data.metrics == {"eval/success_rate": 0.25}
        assert ours.data.tags["method"] == "ours" and ours.data.params == {"x": "1"}
    finally:
        mlflow.set_tracking_uri(previous_uri)


OPEN_AT_ONCE = """
import sys, time, warnings
from pathlib import Path
from torchrl_demo.record import MLflowLogger
go, uri, log_dir = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
print("ready", flush=True)
while not go.exists():
    time.sleep(0.001)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    t = MLflowLogger("exp", uri, log_dir=log_dir)
    online = t.online
    t.log_metrics({"x": 1.0}, step=0)
    t.shutdown()
print("online" if online else "offline", [str(w.message)[:300] for w in caught if "MLflow" in str(w.message)], flush=True)
"""


def test_processes_that_open_a_new_sqlite_store_at_once_all_get_online(tmp_path):
    """MLflow creates a new SQLite store's tables on first use; several runs starting together (two
    trainings side by side on a new store) must not race there: every one logs to the store."""
    uri, go, n = f"sqlite:///{tmp_path / 'new' / 'mlflow.db'}", tmp_path / "go", 4
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", OPEN_AT_ONCE, str(go), uri, str(tmp_path / "runs")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=Path(__file__).resolve().parents[2],
        )
        for _ in range(n)
    ]
    try:
        for p in procs:  # every process has imported everything: they open the store at the same moment
            assert p.stdout.readline().strip() == "ready", p.communicate()[1][-2000:]
        go.touch()
        results = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, (out, err) in zip(procs, results):
        assert p.returncode == 0, err[-2000:]
        assert out.strip() == "online []", out + err[-2000:]
    client = mlflow.MlflowClient(uri)
    assert len(client.search_runs([client.get_experiment_by_name("exp").experiment_id])) == n


def test_crash_between_local_and_mlflow_write_does_not_duplicate_a_row(tmp_path, monkeypatch, sqlite_store):
    uri = sqlite_store()
    t = MLflowLogger("exp", uri, log_dir=tmp_path / "runs")
    t.log_metrics({"eval/success_rate": 0.1, "train/epoch": 1}, step=100)

    def killed(self, rows):
        raise KeyboardInterrupt  # the process dies after the local write, before MLflow has the row

    monkeypatch.setattr(mlflow_module._Remote, "push_metrics", killed)
    with pytest.raises(KeyboardInterrupt):
        t.log_metrics({"eval/success_rate": 0.2, "train/epoch": 2}, step=200)
    monkeypatch.undo()
    assert history(uri, t.run_id, "train/epoch") == [(100, 1.0)]
    assert len((t.run_dir / "metrics.jsonl").read_text().splitlines()) == 2
    # the resumed run catches up from its directory, and re-logging the pending epoch is a no-op
    again = MLflowLogger("exp", uri, log_dir=tmp_path / "runs", run_id=t.run_id)
    assert again.online and again.run_id == t.run_id
    assert history(uri, t.run_id, "train/epoch") == [(100, 1.0), (200, 2.0)]
    again.log_metrics({"eval/success_rate": 0.2, "train/epoch": 2}, step=200)
    with pytest.warns(RuntimeWarning, match=r"'eval/success_rate' at step 200 is already logged \(0.2\)"):
        again.log_metrics({"eval/success_rate": 0.9}, step=200)
    again.log_metrics({"eval/success_rate": 0.3, "train/epoch": 3}, step=300)
    again.end()
    assert history(uri, t.run_id, "eval/success_rate") == [(100, 0.1), (200, 0.2), (300, 0.3)]
    assert len((t.run_dir / "metrics.jsonl").read_text().splitlines()) == 3
    assert upload(t.run_dir)["metric_values"] == 0  # nothing left to send
    assert history(uri, t.run_id, "train/epoch") == [(100, 1.0), (200, 2.0), (300, 3.0)]


def test_an_artifact_is_uploaded_again_when_it_changes(tmp_path, sqlite_store):
    """A checkpoint keeps its size from epoch to epoch: a new version is uploaded all the same."""
    uri = sqlite_store()
    t = MLflowLogger("exp", uri, log_dir=tmp_path / "runs")
    ckpt = t.run_dir / "checkpoint.pt"
    ckpt.write_bytes(b"epoch 1")
    t.log_artifact(ckpt, "checkpoints")
    ckpt.write_bytes(b"epoch 2")
    t.log_artifact(ckpt, "checkpoints")
    t.end()
    client = mlflow.MlflowClient(uri)

    def uploaded() -> bytes:
        return Path(client.download_artifacts(t.run_id, "checkpoints/checkpoint.pt", str(tmp_path / "dl"))).read_bytes()

    assert uploaded() == b"epoch 2"
    assert upload(t.run_dir)["artifacts"] == 0  # this version is there
    ckpt.write_bytes(b"epoch 3")
    os.utime(ckpt, ns=(ckpt.stat().st_atime_ns, ckpt.stat().st_mtime_ns + 1_000_000))
    assert upload(t.run_dir)["artifacts"] == 1 and uploaded() == b"epoch 3"


# -- with a real mlflow server ----------------------------------------------------------------------


def test_server_down_at_start_then_back(gate, tmp_path):
    gate.down()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t = MLflowLogger("offline-start", gate.uri, log_dir=tmp_path / "runs", run_name="late", retry_after_s=0.0)
        t.log_hparams({"train.epochs": 3})
        t.set_tags({"method": "her"})
        t.log_metrics({"eval/success_rate": 0.0}, step=1)
        (t.run_dir / "checkpoint.pt").write_bytes(b"weights")
        t.log_artifact(t.run_dir / "checkpoint.pt", "checkpoints")
        assert not t.online and t.mlflow_run_id is None
        gate.up()
        t.log_metrics({"eval/success_rate": 0.5}, step=2)  # the retry is due: reconnects and catches up
        assert t.online
        t.end()
    messages = tracker_warnings(caught)
    assert len(messages) == 1 and f"{gate.uri} failed while starting the run" in messages[0], messages
    assert "torchrl_demo.record.upload(" in messages[0]  # no sync_command given: the warning names upload()
    client = mlflow.MlflowClient(gate.uri)
    run = client.get_run(t.mlflow_run_id)
    assert t.mlflow_run_id != t.run_id and run.data.tags["local_run_id"] == t.run_id
    assert run.info.run_name == "late" and run.info.status == "FINISHED" and run.data.tags["method"] == "her"
    assert run.data.params == {"train.epochs": "3"}
    assert history(gate.uri, t.mlflow_run_id, "eval/success_rate") == [(1, 0.0), (2, 0.5)]
    assert [(a.path, a.file_size) for a in client.list_artifacts(t.mlflow_run_id, "checkpoints")] == [
        ("checkpoints/checkpoint.pt", 7)
    ]
    assert mlflow_run_id(t.run_dir, gate.uri) == t.mlflow_run_id


def test_server_down_mid_run_and_back(gate, tmp_path):
    t = MLflowLogger("mid-run", gate.uri, log_dir=tmp_path / "runs", retry_after_s=0.0)
    assert t.online
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t.log_metrics({"train/epoch": 1}, step=10)
        gate.down()
        t.log_metrics({"train/epoch": 2}, step=20)  # fails: offline, one warning
        assert not t.online
        t.log_metrics({"train/epoch": 3}, step=30)  # retried at once (retry_after_s=0): still down, no new warning
        gate.up()
        t.log_metrics({"train/epoch": 4}, step=40)  # back: uploads 20, 30 and 40
        assert t.online
        t.end()
    messages = tracker_warnings(caught)
    assert len(messages) == 1 and "failed while logging metrics" in messages[0], messages
    assert history(gate.uri, t.run_id, "train/epoch") == [(10, 1.0), (20, 2.0), (30, 3.0), (40, 4.0)]
    assert mlflow.MlflowClient(gate.uri).get_run(t.run_id).info.status == "FINISHED"
