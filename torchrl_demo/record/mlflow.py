"""An MLflow logger that never stops the run it logs: a TorchRL ``Logger``, local first.

Everything a run logs is written to its run directory first, then sent to MLflow:

    RUN_DIR/metrics.jsonl   one row per log_metrics call: {"step", "timestamp" (ms), key: value, ...}
    RUN_DIR/tracking.json   experiment, run name, status, times, params, tags, the artifacts logged
                            (paths inside RUN_DIR are relative) and the MLflow run id per tracking URI

:class:`MLflowLogger` talks to MLflow only through its own ``MlflowClient(tracking_uri)`` and run id,
never through MLflow's fluent API (``mlflow.start_run``, ``mlflow.log_metric``...): a run the user
already has active in the same process, and the process-wide tracking URI, are left alone. It
sets no environment variables.

When the store fails (unreachable at the start, or going away mid-run), the logger warns once,
goes offline and keeps writing the run directory; it tries again after ``retry_after_s``, doubling
the wait after each failed try up to ``max_retry_after_s``. Calls in between cost nothing. On
reconnecting (and at the end of the run, and in :func:`upload` of a run directory) it uploads
what the MLflow run lacks: the same code path every time, idempotent per metric ``(key, step)``,
per param and per artifact version (size and mtime, recorded per tracking URI), so a crash
between the local and the MLflow write, a reconnect or a repeated sync never duplicates a metric
row. A run that could not reach the store at its start has a local run id (the directory name);
its MLflow run is created on the first successful upload, tagged ``local_run_id``.

Timeouts. MLflow reads its HTTP retry policy only from process-wide environment variables
(``MLFLOW_HTTP_REQUEST_MAX_RETRIES`` / ``_TIMEOUT``, defaults 7 retries with exponential back-off
and 120 s): setting them here would change every other MLflow client in the process. Instead,
before talking to an ``http(s)`` store, the logger asks the server's ``/health`` endpoint with
its own ``probe_timeout_s`` (one request, no retries): a server that is down or hangs costs that
long once, then the back-off applies. A server that answers the probe and then fails the request
itself still costs MLflow's retry policy once (set those variables in your shell for a flaky
server); other stores (``sqlite:///...``) are local and fail fast.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import time
import urllib.request
import uuid
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # Windows: no flock
    fcntl = None

from torchrl.record.loggers import Logger
from torchrl.record.loggers.common import _make_metrics_safe

from torchrl_demo.trainers import save_gif

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"

__all__ = ["DEFAULT_TRACKING_URI", "LocalRun", "MLflowLogger", "git_commit", "mlflow_client", "mlflow_run_id", "upload"]

_BATCH = 200  # metrics per MLflow log_batch request (MLflow's limit is 1000)


def git_commit(path: str | Path | None = None) -> str:
    """The commit of the git checkout holding ``path`` (default: the one this package is imported from),
    ``+dirty`` with local changes to tracked files; ``"unknown"`` outside a checkout.

    Args:
        path: a directory inside the checkout; None: this package's.

    Returns:
        The commit's full hash (with ``+dirty``), or ``"unknown"``.
    """
    root = Path(path) if path is not None else Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def _now_ms() -> int:
    return int(time.time() * 1000)


class LocalRun:
    """The run directory: the source of truth of everything a run logged (see the module docstring).

    Build it with :meth:`create` (a new run directory) or :meth:`open` (an existing one).

    Args:
        run_dir: the run directory.
        meta: the contents of its ``tracking.json``.

    Examples:
        >>> import tempfile
        >>> from torchrl_demo.record import LocalRun
        >>> run = LocalRun.create(tempfile.mkdtemp(), run_id="r1", experiment="demo", run_name=None, tracking_uri="sqlite:///mlflow.db")
        >>> run.append_metrics(0, {"eval/success_rate": 0.5}, timestamp=0)
        >>> LocalRun.open(run.dir).rows
        [{'step': 0, 'timestamp': 0, 'eval/success_rate': 0.5}]
    """

    META = "tracking.json"
    METRICS = "metrics.jsonl"

    def __init__(self, run_dir: str | Path, meta: dict):
        self.dir = Path(run_dir)
        self.meta = meta
        self.metrics_path = self.dir / self.METRICS
        self.rows = self._read_rows()
        # (key, step) -> value of every metric in metrics.jsonl: a second write of a pair is a no-op
        self.index: dict[tuple[str, int], float] = {}
        for row in self.rows:
            for key, value in row.items():
                if key not in ("step", "timestamp"):
                    self.index.setdefault((key, row["step"]), value)

    @classmethod
    def create(cls, run_dir: str | Path, *, run_id: str, experiment: str, run_name: str | None, tracking_uri: str) -> LocalRun:
        meta = {
            "run_id": run_id,
            "experiment": experiment,
            "run_name": run_name,
            "tracking_uri": tracking_uri,
            "status": "RUNNING",
            "start_time": _now_ms(),
            "end_time": None,
            "params": {},
            "tags": {},
            "artifacts": [],
            "mlflow_runs": {},
        }
        run = cls(run_dir, meta)
        run.dir.mkdir(parents=True, exist_ok=True)
        run.save()
        return run

    @classmethod
    def open(cls, run_dir: str | Path) -> LocalRun:
        """An existing run directory; ``FileNotFoundError`` naming it if it has no ``tracking.json``."""
        run_dir = Path(run_dir)
        path = run_dir / cls.META
        if not path.is_file():
            raise FileNotFoundError(
                f"{run_dir} is not a tracked run directory: no {cls.META} in it (written by torchrl_demo.record.MLflowLogger)."
            )
        try:
            meta = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not valid JSON ({err}).") from None
        return cls(run_dir, meta)

    def _read_rows(self) -> list[dict]:
        if not self.metrics_path.exists():
            return []
        rows = []
        for n, line in enumerate(self.metrics_path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                # a process killed mid-write leaves a partial last line: that row was never complete
                warnings.warn(f"{self.metrics_path}:{n} is not a complete JSON row; it is ignored.", RuntimeWarning, stacklevel=3)
        return rows

    def save(self) -> None:
        """Rewrites ``tracking.json`` atomically (a kill leaves the old or the new file, never half of one)."""
        tmp = self.dir / (self.META + ".tmp")
        tmp.write_text(json.dumps(self.meta, indent=1, sort_keys=True))
        os.replace(tmp, self.dir / self.META)

    def append_metrics(self, step: int, values: dict[str, float], timestamp: int) -> None:
        row = {"step": step, "timestamp": timestamp, **values}
        with self.metrics_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        self.rows.append(row)
        for key, value in values.items():
            self.index[(key, step)] = value

    def add_artifact(self, path: str | Path, artifact_path: str | None) -> dict:
        """Records ``path`` (relative when inside the run directory) under ``artifact_path``; the same
        destination file logged again replaces the older entry (as it does in MLflow). Returns the entry."""
        path = Path(path).resolve()
        try:
            stored = str(path.relative_to(self.dir.resolve()))
        except ValueError:
            stored = str(path)
        entry = {"path": stored, "artifact_path": artifact_path, "uploaded": {}}
        dest = (artifact_path, path.name)
        self.meta["artifacts"] = [a for a in self.meta["artifacts"] if (a["artifact_path"], Path(a["path"]).name) != dest] + [
            entry
        ]
        self.save()
        return entry

    def artifact_file(self, entry: dict) -> Path:
        path = Path(entry["path"])
        return path if path.is_absolute() else self.dir / path

    @staticmethod
    def version(path: Path) -> list[int]:
        """What identifies the file's content for uploads: its size and modification time (ns)."""
        st = path.stat()
        return [st.st_size, st.st_mtime_ns]

    def mark_uploaded(self, entry: dict, uri: str, version: list[int]) -> None:
        entry.setdefault("uploaded", {})[uri] = version
        self.save()


def _metric_value(key: str, value: Any) -> float:
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float)):
        return float(value)
    raise TypeError(f"metric {key!r}: expected a number (or a one-element tensor), got {type(value).__name__} {value!r}.")


def _flatten_params(cfg: Any, prefix: str = "") -> dict[str, Any]:
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        cfg = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    if not isinstance(cfg, Mapping):
        raise TypeError(f"log_hparams: expected a mapping or a dataclass instance, got {type(cfg).__name__}.")
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        if isinstance(value, Mapping) or (dataclasses.is_dataclass(value) and not isinstance(value, type)):
            out.update(_flatten_params(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


class _Remote:
    """One MLflow run on one tracking URI, found or created for a :class:`LocalRun`, and what it holds."""

    def __init__(self, client, run_id: str, *, fresh: bool):
        self.client = client
        self.run_id = run_id
        self.fresh = fresh
        # what the MLflow run holds, asked once per connection (a fresh run holds nothing: nothing is asked)
        self.steps: dict[str, set[int]] | None = {} if fresh else None  # metric key -> steps
        self.params: dict[str, str] | None = {} if fresh else None

    # -- what the run already has (asked once per connection)
    def _load(self) -> None:
        if self.steps is not None:
            return
        run = self.client.get_run(self.run_id)
        self.params = dict(run.data.params)
        self.steps = {key: {m.step for m in self.client.get_metric_history(self.run_id, key)} for key in run.data.metrics}

    # -- uploads, each idempotent
    def push_metrics(self, rows: Sequence[dict]) -> int:
        """Logs every ``(key, step)`` of ``rows`` the MLflow run lacks; returns how many values it sent."""
        from mlflow.entities import Metric  # noqa: PLC0415 (heavy; needed only to upload)

        self._load()
        pending, sent = [], 0
        for row in rows:
            for key, value in row.items():
                if key in ("step", "timestamp") or row["step"] in self.steps.get(key, ()):
                    continue
                pending.append(Metric(key, float(value), int(row.get("timestamp") or _now_ms()), row["step"]))
        for i in range(0, len(pending), _BATCH):
            chunk = pending[i : i + _BATCH]
            self.client.log_batch(self.run_id, metrics=chunk, synchronous=True)
            for m in chunk:
                self.steps.setdefault(m.key, set()).add(m.step)
            sent += len(chunk)
        return sent

    def push_params(self, params: Mapping[str, str]) -> int:
        from mlflow.entities import Param  # noqa: PLC0415 (heavy; needed only to upload)

        self._load()
        missing = [Param(k, v) for k, v in params.items() if k not in self.params]
        for i in range(0, len(missing), 100):
            self.client.log_batch(self.run_id, params=missing[i : i + 100], synchronous=True)
            self.params.update({p.key: p.value for p in missing[i : i + 100]})
        return len(missing)

    def push_tags(self, tags: Mapping[str, str]) -> int:
        from mlflow.entities import RunTag  # noqa: PLC0415 (heavy; needed only to upload)

        items = [RunTag(k, v) for k, v in tags.items()]
        for i in range(0, len(items), 100):
            self.client.log_batch(self.run_id, tags=items[i : i + 100], synchronous=True)
        return len(items)

    def push_artifact(self, local: LocalRun, entry: dict, uri: str) -> bool:
        """Uploads the file of ``entry`` unless this version of it (size, mtime) was uploaded to ``uri``
        already (an upload replaces the file of that name); True if uploaded."""
        path = local.artifact_file(entry)
        version = LocalRun.version(path)
        if entry.get("uploaded", {}).get(uri) == version:
            return False
        self.client.log_artifact(self.run_id, str(path), entry["artifact_path"])
        local.mark_uploaded(entry, uri, version)
        return True

    def push_datasets(self, local: LocalRun, uri: str) -> int:
        """Logs each recorded input dataset (``MLflowLogger.log_dataset``) the MLflow run on ``uri`` lacks as an
        MLflow input (the run page's Datasets); returns how many it sent."""
        from mlflow.entities import Dataset, DatasetInput, InputTag  # noqa: PLC0415 (heavy; needed only to upload)

        pending = [d for d in local.meta.get("datasets", []) if uri not in d.get("uploaded", [])]
        if pending:
            inputs = [
                DatasetInput(
                    Dataset(
                        name=d["name"],
                        digest=d["digest"],
                        source_type="local",
                        source=d["source"],
                        profile=json.dumps(d["profile"]),
                    ),
                    tags=[InputTag("mlflow.data.context", d["context"])],
                )
                for d in pending
            ]
            self.client.log_inputs(self.run_id, datasets=inputs)
            for d in pending:
                d.setdefault("uploaded", []).append(uri)
            local.save()
        return len(pending)

    def push_status(self, status: str, end_time: int | None) -> None:
        if status == "RUNNING":
            if not self.fresh:  # a created run is running already
                self.client.update_run(self.run_id, status="RUNNING")
        else:
            self.client.set_terminated(self.run_id, status=status, end_time=end_time)


def _connect(client, local: LocalRun, uri: str) -> _Remote:
    """The MLflow run of ``local`` on ``uri``: the one recorded, else the one tagged with its local run id
    (a crash may have come between creating it and recording it), else a new one. Records its id."""
    run_id = local.meta["mlflow_runs"].get(uri)
    if run_id is not None:
        return _Remote(client, run_id, fresh=False)  # its first upload raises if the run is not there
    experiment = client.get_experiment_by_name(local.meta["experiment"])
    if experiment is None:
        try:
            exp_id = client.create_experiment(local.meta["experiment"])
        except Exception:  # created by another process since the lookup
            experiment = client.get_experiment_by_name(local.meta["experiment"])
            if experiment is None:
                raise
            exp_id = experiment.experiment_id
    else:
        exp_id = experiment.experiment_id
    found = client.search_runs([exp_id], filter_string=f"tags.local_run_id = '{local.meta['run_id']}'", max_results=1)
    if found:
        remote = _Remote(client, found[0].info.run_id, fresh=False)
    else:
        run = client.create_run(
            exp_id,
            start_time=local.meta["start_time"],
            run_name=local.meta["run_name"],
            tags={"local_run_id": local.meta["run_id"]},
        )
        remote = _Remote(client, run.info.run_id, fresh=True)
    local.meta["mlflow_runs"][uri] = remote.run_id
    local.save()
    return remote


def _push_all(remote: _Remote, local: LocalRun, uri: str) -> dict[str, Any]:
    """Uploads whatever the MLflow run lacks of ``local``; the counts of what was sent, and the artifacts
    whose files are gone."""
    out = {
        "params": remote.push_params({k: str(v) for k, v in local.meta["params"].items()}),
        "tags": remote.push_tags({"local_run_id": local.meta["run_id"], **local.meta["tags"]}),
        "metric_values": remote.push_metrics(local.rows),
        "datasets": remote.push_datasets(local, uri),
        "artifacts": 0,
        "missing_artifacts": [],
    }
    for entry in local.meta["artifacts"]:
        path = local.artifact_file(entry)
        if not path.is_file():
            out["missing_artifacts"].append(str(path))
        elif remote.push_artifact(local, entry, uri):
            out["artifacts"] += 1
    remote.push_status(local.meta["status"], local.meta["end_time"])
    return out


def mlflow_client(uri: str):
    """``mlflow.MlflowClient(tracking_uri=uri)``, safe for processes that open a new SQLite store at once.

    MLflow creates a SQLite store's tables when a client first opens it; two processes doing that at the
    same moment both try, and all but one fail ("table ... already exists"). For ``sqlite:///PATH`` the
    client is created while holding an exclusive ``flock`` on ``PATH`` itself (created empty if missing,
    which SQLite reads as an empty database); SQLite's own locks are of another kind and unaffected.
    Other stores, and platforms without ``fcntl``, get the plain client.

    Args:
        uri: an MLflow tracking URI.

    Returns:
        The ``mlflow.MlflowClient``.
    """
    import mlflow  # noqa: PLC0415 (heavy; needed only to upload)

    path = uri[len("sqlite:///") :].split("?")[0] if uri.startswith("sqlite:///") else None
    if path is None or fcntl is None or path in ("", ":memory:"):
        return mlflow.MlflowClient(tracking_uri=uri)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "ab") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            return mlflow.MlflowClient(tracking_uri=uri)  # creates the tables (and migrates) if needed
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _probe(uri: str, timeout: float) -> None:
    """Raises unless an ``http(s)`` tracking server answers ``/health`` within ``timeout`` seconds
    (one request, no retries). Other stores are not probed."""
    if not uri.startswith(("http://", "https://")):
        return
    with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout) as response:
        if response.status != 200:
            raise ConnectionError(f"{uri}/health answered HTTP {response.status}")


def upload(run_dir: str | Path, tracking_uri: str | None = None, *, probe_timeout_s: float = 10.0) -> dict[str, Any]:
    """Uploads what the MLflow run of ``run_dir`` lacks to ``tracking_uri`` (default: the URI the run
    logged to), creating the MLflow run there if it has none. Raises if the store cannot be reached.

    Args:
        run_dir: a run directory written by :class:`MLflowLogger`.
        tracking_uri: the MLflow store; None: the one the run logged to.

    Keyword Args:
        probe_timeout_s: how long an ``http(s)`` server may take to answer ``/health``.

    Returns:
        ``{"run_id" (local), "mlflow_run_id", "tracking_uri", "params", "tags", "metric_values",
        "artifacts", "missing_artifacts"}``, the counts being what was sent now (0 when already complete).
    """
    local = LocalRun.open(run_dir)
    uri = tracking_uri or local.meta["tracking_uri"]
    _probe(uri, probe_timeout_s)
    remote = _connect(mlflow_client(uri), local, uri)
    out = _push_all(remote, local, uri)
    return {"run_id": local.meta["run_id"], "mlflow_run_id": remote.run_id, "tracking_uri": uri, **out}


def mlflow_run_id(run_dir: str | Path, tracking_uri: str) -> str | None:
    """The MLflow run id of ``run_dir`` on ``tracking_uri`` (None if it was never uploaded there). Equal to
    the directory name for a run that reached its store at the start.

    Args:
        run_dir: a run directory written by :class:`MLflowLogger`.
        tracking_uri: the MLflow store.

    Returns:
        The run id, or None.
    """
    return LocalRun.open(run_dir).meta["mlflow_runs"].get(tracking_uri)


class MLflowLogger(Logger):
    """A TorchRL :class:`~torchrl.record.loggers.Logger` writing ``log_dir/<run_id>/`` and an MLflow run.

    Args:
        exp_name: MLflow experiment (created if missing).
        tracking_uri: MLflow tracking URI (``sqlite:///mlflow.db``, ``http://host:5000``...).

    Keyword Args:
        log_dir: parent of the run directories.
        run_name: MLflow run name of a new run.
        run_id: continue this run (its directory ``log_dir/run_id`` and, once reachable, its MLflow run);
            None: a new run, named by its MLflow run id (or by a local id if the store is unreachable).
        probe_timeout_s: how long an ``http(s)`` server may take to answer ``/health`` before each upload.
        retry_after_s, max_retry_after_s: wait after the first failure, doubled after each failed retry.
        sync_command: the command that uploads a run directory later, named in the warnings of an offline
            run, with ``{run_dir}`` where the directory goes (e.g. ``"mytool sync {run_dir}"``); None: they
            name :func:`upload`.

    ``self.experiment`` is the ``mlflow.MlflowClient``; ``online`` says whether the last upload worked.
    Metrics: :meth:`log_metrics` (one row per call and step; a ``(key, step)`` already logged is not
    logged again), :meth:`log_scalar`; a ``step`` of None means the key's last step + 1 (0 at first).

    Examples:
        >>> import tempfile
        >>> from torchrl_demo.record import MLflowLogger
        >>> d = tempfile.mkdtemp()
        >>> logger = MLflowLogger("demo", f"sqlite:///{d}/mlflow.db", log_dir=d)
        >>> logger.log_scalar("eval/success_rate", 0.5, step=0)
        >>> logger.local_history()[0]["eval/success_rate"], logger.online
        (0.5, True)
        >>> logger.end()
    """

    def __init__(
        self,
        exp_name: str,
        tracking_uri: str,
        *,
        log_dir: str | Path = "runs",
        run_name: str | None = None,
        run_id: str | None = None,
        probe_timeout_s: float = 2.0,
        retry_after_s: float = 30.0,
        max_retry_after_s: float = 600.0,
        sync_command: str | None = None,
    ) -> None:
        if probe_timeout_s <= 0 or retry_after_s < 0 or max_retry_after_s < retry_after_s:
            raise ValueError(
                f"MLflowLogger: need probe_timeout_s > 0 and 0 <= retry_after_s <= max_retry_after_s, got "
                f"{probe_timeout_s}, {retry_after_s}, {max_retry_after_s}."
            )
        self.tracking_uri = tracking_uri
        self.run_name = run_name
        self.probe_timeout_s = probe_timeout_s
        self.retry_after_s = retry_after_s
        self.max_retry_after_s = max_retry_after_s
        self.sync_command = sync_command
        self._resume_id = run_id
        self._remote: _Remote | None = None
        self._wait = retry_after_s
        self._retry_at = 0.0
        self._warned = False
        self._ended = False
        super().__init__(exp_name=exp_name, log_dir=str(log_dir))

    # -- torchrl Logger plumbing
    def _create_experiment(self):
        """Opens (or creates) the run directory and, if the store is reachable, the MLflow run."""
        client = None
        try:
            client = mlflow_client(self.tracking_uri)
        except Exception as err:  # noqa: BLE001 - an unusable store: go on offline
            self._failed(err, "opening the store")
        self._mlflow = client
        log_dir = Path(self.log_dir)
        if self._resume_id is not None:
            run_dir = log_dir / self._resume_id
            if (run_dir / LocalRun.META).is_file():
                self.local = LocalRun.open(run_dir)
            else:  # a run directory without tracking.json: one named by its MLflow run id
                self.local = LocalRun.create(
                    run_dir,
                    run_id=self._resume_id,
                    experiment=self.exp_name,
                    run_name=self.run_name,
                    tracking_uri=self.tracking_uri,
                )
                self.local.meta["mlflow_runs"][self.tracking_uri] = self._resume_id
            self.local.meta.update(status="RUNNING", end_time=None)
            self.local.save()
            self._try_connect("resuming the run")
        else:
            run_id = None
            if client is not None:
                try:
                    _probe(self.tracking_uri, self.probe_timeout_s)
                    experiment = client.get_experiment_by_name(self.exp_name)
                    exp_id = experiment.experiment_id if experiment is not None else client.create_experiment(self.exp_name)
                    run_id = client.create_run(exp_id, run_name=self.run_name).info.run_id
                except Exception as err:  # noqa: BLE001
                    self._failed(err, "starting the run")
            local_id = run_id or uuid.uuid4().hex
            self.local = LocalRun.create(
                log_dir / local_id,
                run_id=local_id,
                experiment=self.exp_name,
                run_name=self.run_name,
                tracking_uri=self.tracking_uri,
            )
            if run_id is not None:
                self.local.meta["mlflow_runs"][self.tracking_uri] = run_id
                self._remote = _Remote(client, run_id, fresh=True)
            self.local.save()
        return self._mlflow

    @property
    def run_id(self) -> str:
        """The local run id: the run directory's name, and what ``run_id`` takes to continue the run."""
        return self.local.meta["run_id"]

    @property
    def run_dir(self) -> Path:
        return self.local.dir

    @property
    def mlflow_run_id(self) -> str | None:
        """The run's MLflow run id on ``tracking_uri`` (None until it could be created there)."""
        return self.local.meta["mlflow_runs"].get(self.tracking_uri)

    @property
    def online(self) -> bool:
        return self._remote is not None

    def _checkpoint_state(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "mlflow_run_id": self.mlflow_run_id}

    def __repr__(self) -> str:
        return (
            f"MLflowLogger(exp_name={self.exp_name!r}, tracking_uri={self.tracking_uri!r}, run_dir={str(self.run_dir)!r}, "
            f"online={self.online})"
        )

    # -- online / offline
    def _sync_hint(self, run_dir) -> str:
        """How to upload ``run_dir`` later: ``sync_command`` for it, else the call of :func:`upload`."""
        if self.sync_command is not None:
            return self.sync_command.format(run_dir=run_dir)
        return f"torchrl_demo.record.upload({str(run_dir)!r})"

    def _failed(self, err: Exception, what: str) -> None:
        self._remote = None
        self._retry_at = time.monotonic() + self._wait
        wait, self._wait = self._wait, min(self._wait * 2, self.max_retry_after_s)
        if not self._warned:
            self._warned = True
            # before the run directory exists (the store failed while opening): name where it will be
            where = getattr(getattr(self, "local", None), "dir", None) or f"{Path(self.log_dir)}/<run id>"
            warnings.warn(
                f"MLflow tracking at {self.tracking_uri} failed while {what} ({type(err).__name__}: {err}); the run "
                f"goes on offline and everything is kept in {where} (metrics.jsonl, tracking.json); the logger tries "
                f"again in {wait:g} s and uploads what is missing, or upload it with: {self._sync_hint(where)}",
                RuntimeWarning,
                stacklevel=4,
            )

    def _try_connect(self, what: str) -> bool:
        """Finds or creates the MLflow run and uploads what it lacks; False (offline) on any failure."""
        if self._mlflow is None:
            try:
                self._mlflow = self.experiment = mlflow_client(self.tracking_uri)
            except Exception as err:  # noqa: BLE001
                self._failed(err, what)
                return False
        try:
            _probe(self.tracking_uri, self.probe_timeout_s)
            remote = _connect(self._mlflow, self.local, self.tracking_uri)
            _push_all(remote, self.local, self.tracking_uri)
        except Exception as err:  # noqa: BLE001
            self._failed(err, what)
            return False
        self._remote, self._wait, self._warned = remote, self.retry_after_s, False
        return True

    def _upload(self, what: str, send) -> None:
        """``send(remote)`` if online; when offline and the back-off has passed, reconnect instead (which
        uploads everything the run directory has, this call's data included)."""
        if self._remote is None:
            if time.monotonic() >= self._retry_at:
                self._try_connect(what)
            return
        try:
            _probe(self.tracking_uri, self.probe_timeout_s)
            send(self._remote)
        except Exception as err:  # noqa: BLE001
            self._failed(err, what)

    # -- logging: the run directory first, then MLflow
    def log_metrics(self, metrics, step: int | None = None, *, keys_sep: str = "/") -> dict[str, Any]:
        """Appends one row to ``metrics.jsonl`` and logs it to MLflow. A ``(key, step)`` that the run already
        has is skipped (a warning if its value differs: MLflow keeps the first)."""
        safe = _make_metrics_safe(metrics, keys_sep=keys_sep)
        values = {k: _metric_value(k, v) for k, v in safe.items()}
        by_step: dict[int, dict[str, float]] = {}
        for key, value in values.items():
            at = self._next_step(key) if step is None else int(step)
            old = self.local.index.get((key, at))
            if old is None:
                by_step.setdefault(at, {})[key] = value
            elif not (old == value or (math.isnan(old) and math.isnan(value))):
                warnings.warn(
                    f"metric {key!r} at step {at} is already logged ({old}); the new value {value} is not "
                    "logged (a step holds one value per key).",
                    RuntimeWarning,
                    stacklevel=2,
                )
        ts = _now_ms()
        rows = []
        for at, row in by_step.items():
            self.local.append_metrics(at, row, ts)
            rows.append({"step": at, "timestamp": ts, **row})
        if rows:
            self._upload("logging metrics", lambda r: r.push_metrics(rows))
        return safe

    def _next_step(self, key: str) -> int:
        steps = [s for (k, s) in self.local.index if k == key]
        return max(steps) + 1 if steps else 0

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.log_metrics({name: value}, step=step)

    def log_hparams(self, cfg) -> None:
        """Params from a (nested) mapping or a dataclass, keys joined with ``.``; values as strings.
        A param is set once: a different value for a logged key raises ``ValueError`` (as MLflow does)."""
        params = {k: str(v) for k, v in _flatten_params(cfg).items()}
        held = self.local.meta["params"]
        clash = {k: (held[k], v) for k, v in params.items() if k in held and held[k] != v}
        if clash:
            lines = ", ".join(f"{k}: logged {a!r}, given {b!r}" for k, (a, b) in sorted(clash.items()))
            raise ValueError(f"log_hparams: params are set once per run ({lines}); log changes as tags.")
        held.update(params)
        self.local.save()
        self._upload("logging params", lambda r: r.push_params(params))

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Run tags (values as strings; a tag set again takes the new value)."""
        tags = {k: str(v) for k, v in tags.items()}
        self.local.meta["tags"].update(tags)
        self.local.save()
        self._upload("setting tags", lambda r: r.push_tags(tags))

    def log_resume(self, changes: Mapping[str, tuple[Any, Any]], *, epoch: int) -> int:
        """Records the n-th resumption of this run as tags: ``resume/n/epoch`` (where it went on) and
        ``resume/n/<option>`` = ``"<old> -> <new>"`` for each option that changed, ``resume/count`` = n.
        Returns n."""
        n = int(self.local.meta["tags"].get("resume/count", 0)) + 1
        tags = {"resume/count": n, f"resume/{n}/epoch": epoch}
        tags.update({f"resume/{n}/{key}": f"{old} -> {new}" for key, (old, new) in sorted(changes.items())})
        self.set_tags(tags)
        return n

    def log_dataset(self, name: str, *, digest: str, source: str, profile: Mapping[str, Any], context: str = "training") -> None:
        """Records an input dataset of the run (e.g. a demo set: its path, content digest and a profile of
        task, episodes, success rate), shown in MLflow's Datasets column; kept in ``tracking.json`` and
        uploaded with the rest when the store is reachable."""
        entry = {
            "name": str(name),
            "digest": str(digest)[:36],
            "source": str(source),
            "profile": dict(profile),
            "context": context,
        }
        self.local.meta.setdefault("datasets", []).append(entry)
        self.local.save()
        self._upload("logging a dataset", lambda r: r.push_datasets(self.local, self.tracking_uri))

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Logs the file ``path`` under ``artifact_path`` (recorded in ``tracking.json`` for a later upload)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"log_artifact: no file at {path}.")
        entry = self.local.add_artifact(path, artifact_path)
        self._upload("logging an artifact", lambda r: r.push_artifact(self.local, entry, self.tracking_uri))

    def log_video(self, name: str, video, step: int | None = None, fps: int = 25, **kwargs) -> None:
        """Saves ``video`` (uint8, ``[T, C, H, W]``, or ``[N, T, C, H, W]`` whose last item is kept, as
        TorchRL's loggers take it) as ``videos/<name>[_step_<step>].gif`` in the run directory and logs it."""
        if kwargs:
            raise TypeError(f"log_video: unexpected options {sorted(kwargs)} (takes step and fps).")
        if video.ndim == 5:
            video = video[-1]
        if video.ndim != 4 or video.shape[1] not in (1, 3):
            raise ValueError(f"log_video: expected a [T, C, H, W] video with 1 or 3 channels, got shape {tuple(video.shape)}.")
        frames = [frame.permute(1, 2, 0).cpu().numpy() for frame in video]
        file = f"{name}_step_{step:04d}.gif" if step is not None else f"{name}.gif"
        gif = save_gif(frames, self.run_dir / "videos" / file, fps=fps)
        self.log_artifact(gif, "videos")

    def log_histogram(self, name: str, data: Sequence, **kwargs):
        raise NotImplementedError("MLflowLogger.log_histogram: MLflow has no histograms; log summary scalars, or an artifact.")

    def local_history(self) -> list[dict]:
        """Every metrics row of this run (all processes of a resumed run), in order."""
        return list(self.local.rows)

    def logged_steps(self, key: str) -> list[int]:
        """Steps at which ``key`` was logged (the run directory holds every one, uploaded or not)."""
        return sorted(s for (k, s) in self.local.index if k == key)

    # -- the end
    def end(self, status: str = "FINISHED") -> None:
        """Marks the run ended; if offline, one last upload attempt (back-off or not). If that fails too,
        a warning names how to upload the rest later (``sync_command``)."""
        if status not in ("FINISHED", "FAILED", "KILLED"):
            raise ValueError(f"end: status must be FINISHED, FAILED or KILLED, got {status!r}.")
        self.local.meta.update(status=status, end_time=_now_ms())
        self.local.save()
        self._ended = True
        if self._remote is not None:
            self._upload("ending the run", lambda r: r.push_status(status, self.local.meta["end_time"]))
        else:
            self._retry_at = 0.0
            self._upload("ending the run", None)
        if self._remote is None:
            warnings.warn(
                f"MLflow tracking at {self.tracking_uri} is unreachable at the end of the run; its data is complete in "
                f"{self.run_dir}. Upload it later with: {self._sync_hint(self.run_dir)}",
                RuntimeWarning,
                stacklevel=2,
            )

    def shutdown(self, timeout: float | None = None) -> None:
        """torchrl's end of a logger: ends the run as FINISHED (if :meth:`end` was not called)."""
        if not self._ended:
            self.end("FINISHED")
        self._service_shutdown = True
