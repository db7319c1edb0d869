"""The recipe's tracking: training goes on when the MLflow store fails, and ``recipes.sync`` uploads
a run directory later (the logger is torchrl_demo.record.MLflowLogger, tested in tests/record/).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import urllib.request
import warnings

import mlflow
import pytest

from recipes.sync import main as sync_main
from tests.record import mlflow_server as server
from tests.record.mlflow_server import history, tracker_warnings
from torchrl_demo.record import MLflowLogger

_empty_store, sqlite_store, mlflow_server, gate, _in_tmp_path = server.FIXTURES

SYNC_COMMAND = "python -m recipes.sync {run_dir}"  # what recipes.train gives its logger


def test_sync_refuses_a_directory_that_is_not_a_run(tmp_path, capsys):
    with pytest.raises(SystemExit, match=rf"{tmp_path} is not a tracked run directory: no tracking.json"):
        sync_main([str(tmp_path)])


def test_offline_tracker_backs_off_instead_of_paying_every_timeout_then_sync(gate, tmp_path, capsys, sqlite_store):
    """A server that accepts connections and never answers: the first probe costs probe_timeout_s,
    then nothing is attempted until the back-off ends; the run is uploaded afterwards by recipes.sync."""
    t = MLflowLogger(
        "hung",
        gate.uri,
        log_dir=tmp_path / "runs",
        probe_timeout_s=0.5,
        retry_after_s=3600.0,
        max_retry_after_s=3600.0,
        sync_command=SYNC_COMMAND,
    )
    t.log_hparams({"agent.gamma": 0.98})
    gate.hang()
    before = gate.accepted
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for epoch in range(1, 21):
            t.log_metrics({"train/epoch": epoch, "eval/success_rate": epoch / 20}, step=epoch * 100)
        t.set_tags({"group": "g"})
        first_costs = time.perf_counter() - start
        assert not t.online and gate.accepted - before == 1  # one probe, then no attempt at all
        assert first_costs < 0.5 + 1.0, first_costs  # the probe's timeout, once
        (t.run_dir / "best.pt").write_bytes(b"best")
        t.log_artifact(t.run_dir / "best.pt", "checkpoints")
        t.end()  # one last try, whatever the back-off: still hung
    assert gate.accepted - before == 2
    messages = tracker_warnings(caught)
    assert len(messages) == 2 and "unreachable at the end of the run" in messages[1], messages
    assert f"python -m recipes.sync {t.run_dir}" in messages[1]
    gate.up()
    out = sync_main([str(t.run_dir)])
    assert out[0]["mlflow_run_id"] == t.run_id and out[0]["metric_values"] == 40 and out[0]["artifacts"] == 1
    assert f"{t.run_dir} -> {gate.uri} run {t.run_id}: sent 40 metric values" in capsys.readouterr().out
    run = mlflow.MlflowClient(gate.uri).get_run(t.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["group"] == "g" and run.data.params == {"agent.gamma": "0.98"}
    assert [s for s, _ in history(gate.uri, t.run_id, "train/epoch")] == [100 * e for e in range(1, 21)]
    again = sync_main([str(t.run_dir)])  # idempotent
    assert (again[0]["metric_values"], again[0]["artifacts"], again[0]["params"]) == (0, 0, 0)
    assert len(history(gate.uri, t.run_id, "eval/success_rate")) == 20
    # sync to another store creates the run there, found again (not duplicated) on the next sync
    other = sqlite_store("other")
    first = sync_main([str(t.run_dir), "--tracking-uri", other])[0]
    assert first["metric_values"] == 40 and first["mlflow_run_id"] != t.run_id
    assert sync_main([str(t.run_dir), "--tracking-uri", other])[0]["mlflow_run_id"] == first["mlflow_run_id"]
    # a missing artifact file is reported, with exit status 1
    (t.run_dir / "best.pt").unlink()
    with pytest.raises(SystemExit) as exc:
        sync_main([str(t.run_dir), "--tracking-uri", sqlite_store("third")])
    assert exc.value.code == 1 and f"missing artifact file (not uploaded): {t.run_dir / 'best.pt'}" in capsys.readouterr().out
    gate.down()
    with pytest.raises(SystemExit, match=rf"recipes.sync: {t.run_dir}: could not upload to {gate.uri}"):
        sync_main([str(t.run_dir), "--probe-timeout", "1"])


# -- the recipe -----------------------------------------------------------------------------------

mujoco = pytest.mark.mujoco


def _recipe_config(tmp_path, uri: str, epochs: int = 1):
    from tests.recipes.test_train import custom_config

    cfg = custom_config(tmp_path)
    cfg.train = dataclasses.replace(cfg.train, epochs=epochs)
    cfg.log = dataclasses.replace(cfg.log, tracking_uri=uri)
    return cfg


@mujoco
def test_unreachable_tracking_server_does_not_stop_training_and_sync_uploads_it(gate, tmp_path):
    from recipes.config import flatten
    from recipes.train import main

    gate.down()
    cfg = _recipe_config(tmp_path, gate.uri)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = main(cfg)
    assert not summary["tracking_online"] and summary["epochs"] == 1 and summary["mlflow_run_id"] is None
    assert any(f"{gate.uri} failed while starting the run" in m for m in tracker_warnings(caught))
    assert any("python -m recipes.sync" in m for m in tracker_warnings(caught))  # the recipe's sync_command
    run_dir = tmp_path / "ckpt" / summary["run_id"]
    assert (run_dir / "metrics.jsonl").exists() and (run_dir / "checkpoint.pt").exists()
    gate.up()
    out = sync_main([str(run_dir)])[0]
    client = mlflow.MlflowClient(gate.uri)
    run = client.get_run(out["mlflow_run_id"])
    assert run.info.status == "FINISHED" and run.data.params == {k: str(v) for k, v in flatten(cfg).items()}
    assert run.data.tags["method"] == "her-test" and run.data.tags["local_run_id"] == summary["run_id"]
    # the starting policy's evaluation (step 0) and the epoch's
    assert [m.step for m in client.get_metric_history(run.info.run_id, "eval/success_rate")] == [0, summary["env_steps"]]
    assert sorted(a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")) == [
        "checkpoints/best.pt",
        "checkpoints/best_policy.pt",
        "checkpoints/checkpoint.pt",
        "checkpoints/policy.pt",
    ]
    assert [a.path for a in client.list_artifacts(run.info.run_id, "config")] == ["config/config.json"]


@mujoco
def test_tracking_store_failing_mid_run_does_not_stop_training(gate, tmp_path, monkeypatch):
    """The server goes away after the first epoch and is back before the end: one warning, nothing lost."""
    from recipes.train import main

    cfg = _recipe_config(tmp_path, gate.uri, epochs=2)
    real_log, calls = MLflowLogger.log_metrics, []

    def log_metrics(self, metrics, step=None, **kwargs):
        calls.append(step)
        if len(calls) == 3:
            gate.down()  # the second epoch's metrics cannot be sent (the first call: the step-0 evaluation)
        return real_log(self, metrics, step, **kwargs)

    monkeypatch.setattr(MLflowLogger, "log_metrics", log_metrics)
    real_end = MLflowLogger.end

    def end(self, status="FINISHED"):
        gate.up()  # back before the run ends: the end uploads what is missing
        real_end(self, status)

    monkeypatch.setattr(MLflowLogger, "end", end)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = main(cfg)
    assert summary["epochs"] == 2 and summary["tracking_online"]
    messages = tracker_warnings(caught)
    assert len(messages) == 1 and "failed while logging metrics" in messages[0], messages
    local = (tmp_path / "ckpt" / summary["run_id"] / "metrics.jsonl").read_text().splitlines()
    assert len(local) == 3
    steps = [s for s, _ in history(gate.uri, summary["run_id"], "train/epoch")]
    assert steps == [summary["env_steps"] // 2, summary["env_steps"]]
    client = mlflow.MlflowClient(gate.uri)
    assert client.get_run(summary["run_id"]).info.status == "FINISHED"
    assert [a.path for a in client.list_artifacts(summary["run_id"], "config")] == ["config/config.json"]


@mujoco
def test_resumed_options_are_tags(gate, tmp_path):
    from recipes.train import main

    cfg = _recipe_config(tmp_path, gate.uri, epochs=1)
    cfg.log = dataclasses.replace(cfg.log, keep_state=True)  # resumed below
    first = main(cfg)
    resumed = dataclasses.replace(
        cfg,
        train=dataclasses.replace(cfg.train, epochs=2, target_success=0.99),
        log=dataclasses.replace(cfg.log, resume=first["run_id"]),
    )
    second = main(resumed)
    assert second["run_id"] == first["run_id"] and second["history"][0]["train/epoch"] == 2
    run = mlflow.MlflowClient(gate.uri).get_run(first["run_id"])
    resume_tags = {k: v for k, v in run.data.tags.items() if k.startswith("resume/")}
    assert resume_tags == {
        "resume/count": "1",
        "resume/1/epoch": "1",
        "resume/1/train.epochs": "1 -> 2",
        "resume/1/train.target_success": "None -> 0.99",
    }
    assert run.data.params["train.epochs"] == "1"  # params keep the first segment's values
    assert [s for s, _ in history(gate.uri, first["run_id"], "train/epoch")] == [first["env_steps"], second["env_steps"]]


@mujoco
def test_mlflow_server_serves_the_run_with_video_and_curve(gate, tmp_path, monkeypatch):
    """A tiny run with a video, logged over HTTP to the server, read back through its REST API."""
    from recipes.train import main
    from tests.recipes.test_train import _gl_available

    if not _gl_available():
        pytest.skip("no headless OpenGL for the evaluation video")
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    cfg = _recipe_config(tmp_path, gate.uri)
    cfg.log = dataclasses.replace(cfg.log, video_every=1)
    summary = main(cfg)
    assert summary["tracking_online"]
    base = f"{gate.uri}/api/2.0/mlflow"

    def get(path):
        with urllib.request.urlopen(f"{base}/{path}", timeout=30) as r:
            return json.loads(r.read())

    run = get(f"runs/get?run_id={summary['run_id']}")["run"]
    params = {p["key"]: p["value"] for p in run["data"]["params"]}
    assert params["agent.gamma"] == "0.9" and params["log.video_every"] == "1"
    metrics = {m["key"] for m in run["data"]["metrics"]}
    assert {"eval/success_rate", "loss/value", "time/steps_per_second"} <= metrics
    listed = {}
    for folder in ("checkpoints", "videos", "config"):
        files = get(f"artifacts/list?run_id={summary['run_id']}&path={folder}").get("files", [])
        listed[folder] = sorted(f["path"] for f in files)
    assert listed == {
        "checkpoints": [
            "checkpoints/best.pt",
            "checkpoints/best_policy.pt",
            "checkpoints/checkpoint.pt",
            "checkpoints/policy.pt",
        ],
        "videos": ["videos/epoch_0001.gif"],
        "config": ["config/config.json"],
    }
