"""The tracker: a TorchRL Logger that keeps every run complete in its directory and in MLflow.

Server tests run a real `mlflow server` (sqlite backend). It listens on a unix socket in a
directory of its own, and the tracker reaches it through `Gate`, a TCP relay on 127.0.0.1 whose
port the kernel chose (bound once and held: no bind-then-close race, nothing to retry). The gate
can cut the connection ("down": every connection reset, open ones included, as when the server
process dies) or hang it (connections accepted, never answered), and put it back, so outages
cost no server restart.
"""

from __future__ import annotations

import dataclasses
import http.client
import importlib
import importlib.util
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
import warnings
from pathlib import Path

import mlflow
import pytest
import torch
from torchrl.record.loggers import Logger

import recipes.tracking
from recipes.sync import main as sync_main
from recipes.tracking import LocalRun, Tracker, upload


class Gate:
    """A TCP relay from ``127.0.0.1:<port chosen by the kernel>`` to a unix socket; ``down()``, ``hang()``, ``up()``."""

    def __init__(self, target: str):
        self.target = target
        self.mode = "up"
        self.accepted = 0  # connections accepted so far (what a probe or a request costs the tracker)
        self._open: list[socket.socket] = []
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self.uri = f"http://127.0.0.1:{self.port}"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return
            with self._lock:
                self.accepted += 1
                if self.mode == "hang":  # accepted, never answered
                    self._open.append(conn)
                    continue
                upstream = None
                if self.mode == "up":
                    upstream = socket.socket(socket.AF_UNIX)
                    try:
                        upstream.connect(self.target)
                    except OSError:
                        upstream.close()
                        upstream = None
                if upstream is None:
                    self._reset(conn)
                    continue
                self._open += [conn, upstream]
            for a, b in ((conn, upstream), (upstream, conn)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):  # one side ended: end the other (wakes the opposite pump)
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        src.close()

    @staticmethod
    def _reset(conn: socket.socket) -> None:
        try:  # linger 0: close() sends RST, the client sees "connection reset"
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        except OSError:
            pass
        conn.close()

    def set(self, mode: str) -> None:
        with self._lock:
            self.mode = mode
            if mode != "up":  # the server is gone: end every open connection (the pumps close them)
                for conn in self._open:
                    try:
                        conn.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                self._open.clear()

    def up(self) -> None:
        self.set("up")

    def down(self) -> None:
        self.set("down")

    def hang(self) -> None:
        self.set("hang")

    def close(self) -> None:
        self.set("down")
        self._listener.close()


class _UnixHTTPConnection(http.client.HTTPConnection):
    def __init__(self, path: str, timeout: float):
        super().__init__("localhost", timeout=timeout)
        self._path = path

    def connect(self):
        self.sock = socket.socket(socket.AF_UNIX)
        self.sock.settimeout(self.timeout)
        self.sock.connect(self._path)


@dataclasses.dataclass
class Server:
    gate: Gate
    store_uri: str
    root: Path

    @property
    def uri(self) -> str:
        return self.gate.uri


@pytest.fixture(scope="module")
def _empty_store(tmp_path_factory) -> Path:
    """An sqlite store with MLflow's tables (creating them costs seconds; copying the file does not)."""
    path = tmp_path_factory.mktemp("store") / "mlflow.db"
    mlflow.MlflowClient(f"sqlite:///{path}").search_experiments()
    return path


@pytest.fixture
def sqlite_store(_empty_store, tmp_path):
    """``make(name)``: the URI of a new, empty sqlite store in the test's directory."""

    def make(name: str = "mlflow") -> str:
        path = tmp_path / f"{name}.db"
        shutil.copy(_empty_store, path)
        return f"sqlite:///{path}"

    return make


@pytest.fixture(scope="module")
def mlflow_server(_empty_store):
    """A real `mlflow server` (sqlite store, served artifacts) behind a :class:`Gate`."""
    root = Path(tempfile.mkdtemp(prefix="mlfsrv"))  # short: a unix socket path has at most 107 bytes
    sock = str(root / "mlflow.sock")
    shutil.copy(_empty_store, root / "mlflow.db")
    store_uri = f"sqlite:///{root}/mlflow.db"
    mlflow_bin = os.path.join(os.path.dirname(sys.executable), "mlflow")
    log = (root / "server.log").open("w")
    server = subprocess.Popen(
        # --port is required by the CLI but unused: uvicorn listens on the unix socket instead
        [mlflow_bin, "server", "--backend-store-uri", store_uri, "--artifacts-destination", str(root / "artifacts"),
         "--host", "127.0.0.1", "--port", "5000", "--workers", "1", "--uvicorn-opts", f"--uds {sock}"],
        cwd=root, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,  # its own process group
    )
    gate = None
    try:
        deadline = time.time() + 240
        while True:
            try:
                conn = _UnixHTTPConnection(sock, timeout=5)
                conn.request("GET", "/health")
                if conn.getresponse().status == 200:
                    break
            except OSError:
                pass
            if server.poll() is not None or time.time() > deadline:
                raise RuntimeError(f"mlflow server did not start: {(root / 'server.log').read_text()[-3000:]}")
            time.sleep(0.5)
        gate = Gate(sock)
        yield Server(gate, store_uri, root)
    finally:
        if gate is not None:
            gate.close()
        os.killpg(server.pid, signal.SIGTERM)  # the CLI and the uvicorn process it started
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
        log.close()


@pytest.fixture
def gate(mlflow_server):
    mlflow_server.gate.up()
    yield mlflow_server.gate
    mlflow_server.gate.up()


@pytest.fixture(autouse=True)
def _in_tmp_path(tmp_path, monkeypatch):
    """A sqlite store puts artifacts in ./mlruns: keep them in the test's directory."""
    monkeypatch.chdir(tmp_path)


def _history(uri: str, run_id: str, key: str) -> list[tuple[int, float]]:
    return sorted((m.step, m.value) for m in mlflow.MlflowClient(uri).get_metric_history(run_id, key))


def _tracker_warnings(caught) -> list[str]:
    return [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning) and "MLflow tracking" in str(w.message)]


# -- without a server -----------------------------------------------------------------------------


def test_tracker_is_a_torchrl_logger(tmp_path, sqlite_store):
    uri = sqlite_store()
    t = Tracker("exp", uri, log_dir=tmp_path / "runs", run_name="r")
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
    assert _history(uri, t.run_id, "eval/success_rate") == [(100, 0.5)]
    assert _history(uri, t.run_id, "loss") == [(0, 2.0), (1, 1.0)]
    assert _history(uri, t.run_id, "train/q") == [(100, -1.5)]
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
    spec = importlib.util.spec_from_file_location("tracking_copy", recipes.tracking.__file__)
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
    assert dict(os.environ) == env_before
    user_uri, tracker_uri = sqlite_store("user"), sqlite_store("tracker")
    previous_uri = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(user_uri)  # (sets MLFLOW_TRACKING_URI itself)
    try:
        with mlflow.start_run() as user_run:
            mlflow.log_metric("user/metric", 1.0, step=1)
            env_before = dict(os.environ)
            t = Tracker("exp", tracker_uri, log_dir=tmp_path / "runs")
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


def test_crash_between_local_and_mlflow_write_does_not_duplicate_a_row(tmp_path, monkeypatch, sqlite_store):
    uri = sqlite_store()
    t = Tracker("exp", uri, log_dir=tmp_path / "runs")
    t.log_metrics({"eval/success_rate": 0.1, "train/epoch": 1}, step=100)

    def killed(self, rows):
        raise KeyboardInterrupt  # the process dies after the local write, before MLflow has the row

    monkeypatch.setattr(recipes.tracking._Remote, "push_metrics", killed)
    with pytest.raises(KeyboardInterrupt):
        t.log_metrics({"eval/success_rate": 0.2, "train/epoch": 2}, step=200)
    monkeypatch.undo()
    assert _history(uri, t.run_id, "train/epoch") == [(100, 1.0)]
    assert len((t.run_dir / "metrics.jsonl").read_text().splitlines()) == 2
    # the resumed run catches up from its directory, and re-logging the pending epoch is a no-op
    again = Tracker("exp", uri, log_dir=tmp_path / "runs", run_id=t.run_id)
    assert again.online and again.run_id == t.run_id
    assert _history(uri, t.run_id, "train/epoch") == [(100, 1.0), (200, 2.0)]
    again.log_metrics({"eval/success_rate": 0.2, "train/epoch": 2}, step=200)
    with pytest.warns(RuntimeWarning, match=r"'eval/success_rate' at step 200 is already logged \(0.2\)"):
        again.log_metrics({"eval/success_rate": 0.9}, step=200)
    again.log_metrics({"eval/success_rate": 0.3, "train/epoch": 3}, step=300)
    again.end()
    assert _history(uri, t.run_id, "eval/success_rate") == [(100, 0.1), (200, 0.2), (300, 0.3)]
    assert len((t.run_dir / "metrics.jsonl").read_text().splitlines()) == 3
    assert upload(t.run_dir)["metric_values"] == 0  # nothing left to send
    assert _history(uri, t.run_id, "train/epoch") == [(100, 1.0), (200, 2.0), (300, 3.0)]


def test_an_artifact_is_uploaded_again_when_it_changes(tmp_path, sqlite_store):
    """A checkpoint keeps its size from epoch to epoch: a new version is uploaded all the same."""
    uri = sqlite_store()
    t = Tracker("exp", uri, log_dir=tmp_path / "runs")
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


def test_sync_refuses_a_directory_that_is_not_a_run(tmp_path, capsys):
    with pytest.raises(SystemExit, match=rf"{tmp_path} is not a tracked run directory: no tracking.json"):
        sync_main([str(tmp_path)])


# -- with a real mlflow server ----------------------------------------------------------------------


def test_server_down_at_start_then_back(gate, tmp_path):
    gate.down()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t = Tracker("offline-start", gate.uri, log_dir=tmp_path / "runs", run_name="late", retry_after_s=0.0)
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
    messages = _tracker_warnings(caught)
    assert len(messages) == 1 and f"{gate.uri} failed while starting the run" in messages[0], messages
    assert "python -m recipes.sync" in messages[0]
    client = mlflow.MlflowClient(gate.uri)
    run = client.get_run(t.mlflow_run_id)
    assert t.mlflow_run_id != t.run_id and run.data.tags["local_run_id"] == t.run_id
    assert run.info.run_name == "late" and run.info.status == "FINISHED" and run.data.tags["method"] == "her"
    assert run.data.params == {"train.epochs": "3"}
    assert _history(gate.uri, t.mlflow_run_id, "eval/success_rate") == [(1, 0.0), (2, 0.5)]
    assert [(a.path, a.file_size) for a in client.list_artifacts(t.mlflow_run_id, "checkpoints")] == [
        ("checkpoints/checkpoint.pt", 7)
    ]
    assert recipes.tracking.mlflow_run_id(t.run_dir, gate.uri) == t.mlflow_run_id


def test_server_down_mid_run_and_back(gate, tmp_path):
    t = Tracker("mid-run", gate.uri, log_dir=tmp_path / "runs", retry_after_s=0.0)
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
    messages = _tracker_warnings(caught)
    assert len(messages) == 1 and "failed while logging metrics" in messages[0], messages
    assert _history(gate.uri, t.run_id, "train/epoch") == [(10, 1.0), (20, 2.0), (30, 3.0), (40, 4.0)]
    assert mlflow.MlflowClient(gate.uri).get_run(t.run_id).info.status == "FINISHED"


def test_offline_tracker_backs_off_instead_of_paying_every_timeout_then_sync(gate, tmp_path, capsys, sqlite_store):
    """A server that accepts connections and never answers: the first probe costs probe_timeout_s,
    then nothing is attempted until the back-off ends; the run is uploaded afterwards by recipes.sync."""
    t = Tracker("hung", gate.uri, log_dir=tmp_path / "runs", probe_timeout_s=0.5, retry_after_s=3600.0,
                max_retry_after_s=3600.0)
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
    messages = _tracker_warnings(caught)
    assert len(messages) == 2 and "unreachable at the end of the run" in messages[1], messages
    assert f"python -m recipes.sync {t.run_dir}" in messages[1]
    gate.up()
    out = sync_main([str(t.run_dir)])
    assert out[0]["mlflow_run_id"] == t.run_id and out[0]["metric_values"] == 40 and out[0]["artifacts"] == 1
    assert f"{t.run_dir} -> {gate.uri} run {t.run_id}: sent 40 metric values" in capsys.readouterr().out
    run = mlflow.MlflowClient(gate.uri).get_run(t.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["group"] == "g" and run.data.params == {"agent.gamma": "0.98"}
    assert [s for s, _ in _history(gate.uri, t.run_id, "train/epoch")] == [100 * e for e in range(1, 21)]
    again = sync_main([str(t.run_dir)])  # idempotent
    assert (again[0]["metric_values"], again[0]["artifacts"], again[0]["params"]) == (0, 0, 0)
    assert len(_history(gate.uri, t.run_id, "eval/success_rate")) == 20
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
    assert any(f"{gate.uri} failed while starting the run" in m for m in _tracker_warnings(caught))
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
        "checkpoints/best.pt", "checkpoints/checkpoint.pt"
    ]
    assert [a.path for a in client.list_artifacts(run.info.run_id, "config")] == ["config/config.json"]


@mujoco
def test_tracking_store_failing_mid_run_does_not_stop_training(gate, tmp_path, monkeypatch):
    """The server goes away after the first epoch and is back before the end: one warning, nothing lost."""
    from recipes.train import main

    cfg = _recipe_config(tmp_path, gate.uri, epochs=2)
    real_log, calls = Tracker.log_metrics, []

    def log_metrics(self, metrics, step=None, **kwargs):
        calls.append(step)
        if len(calls) == 3:
            gate.down()  # the second epoch's metrics cannot be sent (the first call: the step-0 evaluation)
        return real_log(self, metrics, step, **kwargs)

    monkeypatch.setattr(Tracker, "log_metrics", log_metrics)
    real_end = Tracker.end

    def end(self, status="FINISHED"):
        gate.up()  # back before the run ends: the end uploads what is missing
        real_end(self, status)

    monkeypatch.setattr(Tracker, "end", end)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = main(cfg)
    assert summary["epochs"] == 2 and summary["tracking_online"]
    messages = _tracker_warnings(caught)
    assert len(messages) == 1 and "failed while logging metrics" in messages[0], messages
    local = (tmp_path / "ckpt" / summary["run_id"] / "metrics.jsonl").read_text().splitlines()
    assert len(local) == 3
    steps = [s for s, _ in _history(gate.uri, summary["run_id"], "train/epoch")]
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
    assert [s for s, _ in _history(gate.uri, first["run_id"], "train/epoch")] == [
        first["env_steps"], second["env_steps"]
    ]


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
        "checkpoints": ["checkpoints/best.pt", "checkpoints/checkpoint.pt"],
        "videos": ["videos/epoch_0001.gif"],
        "config": ["config/config.json"],
    }
