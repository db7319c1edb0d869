"""A real `mlflow server` for the MLflow logger's tests, and empty sqlite stores.

The server uses an sqlite backend. It listens on a unix socket in a directory of its own, and the
logger reaches it through `Gate`, a TCP relay on 127.0.0.1 whose port the kernel chose (bound once
and held: no bind-then-close race, nothing to retry). The gate can cut the connection ("down":
every connection reset, open ones included, as when the server process dies) or hang it
(connections accepted, never answered), and put it back, so outages cost no server restart.

A test module takes the fixtures by naming them at its top level::

    from tests.record import mlflow_server as server

    _empty_store, sqlite_store, mlflow_server, gate, _in_tmp_path = server.FIXTURES
"""

from __future__ import annotations

import dataclasses
import http.client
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
from pathlib import Path

import mlflow
import pytest


class Gate:
    """A TCP relay from ``127.0.0.1:<port chosen by the kernel>`` to a unix socket; ``down()``, ``hang()``, ``up()``."""

    def __init__(self, target: str):
        self.target = target
        self.mode = "up"
        self.accepted = 0  # connections accepted so far (what a probe or a request costs the logger)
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
        [
            mlflow_bin,
            "server",
            "--backend-store-uri",
            store_uri,
            "--artifacts-destination",
            str(root / "artifacts"),
            "--host",
            "127.0.0.1",
            "--port",
            "5000",
            "--workers",
            "1",
            "--uvicorn-opts",
            f"--uds {sock}",
        ],
        cwd=root,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group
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


def history(uri: str, run_id: str, key: str) -> list[tuple[int, float]]:
    return sorted((m.step, m.value) for m in mlflow.MlflowClient(uri).get_metric_history(run_id, key))


def tracker_warnings(caught) -> list[str]:
    return [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning) and "MLflow tracking" in str(w.message)]


FIXTURES = (_empty_store, sqlite_store, mlflow_server, gate, _in_tmp_path)
