"""MLflow tracking that never stops a training run.

Every metric is also appended to ``<run_dir>/metrics.jsonl``; if the tracking store is
unreachable at the start or goes away mid-run, training goes on, the failure is reported once
(a warning naming the URI and the error), and the local file keeps everything.
"""

from __future__ import annotations

import json
import os
import subprocess
import uuid
import warnings
from pathlib import Path
from typing import Any

import mlflow

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"

# An unreachable server must not stall a run for minutes of HTTP retries (MLflow's defaults).
os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")


def git_commit() -> str:
    """The commit of the checkout the recipes run from (``+dirty`` with local changes)."""
    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


class Tracker:
    """One MLflow run (new, or ``resume_run_id``), with a local copy of every metric."""

    def __init__(self, *, uri: str, experiment: str, run_name: str, out_dir: str | Path, resume_run_id: str | None = None):
        self.uri = uri
        self.online = True
        self._failed = False
        try:
            mlflow.set_tracking_uri(uri)
            mlflow.set_experiment(experiment)
            self.run = mlflow.start_run(run_id=resume_run_id, run_name=None if resume_run_id else run_name)
            self.run_id = self.run.info.run_id
        except Exception as err:  # noqa: BLE001 - any store failure: go on offline
            self.online = False
            self.run_id = resume_run_id or uuid.uuid4().hex
            self._report(err, "starting the run")
        self.run_dir = Path(out_dir) / self.run_id
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._local = self.run_dir / "metrics.jsonl"

    def _report(self, err: Exception, what: str) -> None:
        if not self._failed:
            self._failed = True
            warnings.warn(
                f"MLflow tracking at {self.uri} failed while {what} ({type(err).__name__}: {err}); training goes on "
                f"and metrics are kept in {getattr(self, '_local', 'the run directory')} (metrics.jsonl).",
                RuntimeWarning,
                stacklevel=3,
            )

    def _call(self, what: str, fn, *args, **kwargs) -> None:
        if not self.online:
            return
        try:
            fn(*args, **kwargs)
        except Exception as err:  # noqa: BLE001
            self._report(err, what)

    def log_params(self, params: dict[str, Any]) -> None:
        self._call("logging params", mlflow.log_params, {k: str(v) for k, v in params.items()})

    def set_tags(self, tags: dict[str, Any]) -> None:
        self._call("setting tags", mlflow.set_tags, {k: str(v) for k, v in tags.items()})

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        with self._local.open("a") as f:
            f.write(json.dumps({"step": step, **metrics}) + "\n")
        self._call("logging metrics", mlflow.log_metrics, metrics, step=step)

    def log_artifact(self, path: str | Path, artifact_path: str) -> None:
        self._call("logging an artifact", mlflow.log_artifact, str(path), artifact_path=artifact_path)

    def local_history(self) -> list[dict]:
        """Every metrics row logged for this run (all processes of a resumed run), in order."""
        if not self._local.exists():
            return []
        return [json.loads(line) for line in self._local.read_text().splitlines()]

    def logged_steps(self, key: str) -> list[int]:
        """Steps at which ``key`` was logged (from MLflow if reachable, else the local file)."""
        if self.online:
            try:
                return [m.step for m in mlflow.MlflowClient().get_metric_history(self.run_id, key)]
            except Exception as err:  # noqa: BLE001
                self._report(err, "reading the metric history")
        return [row["step"] for row in self.local_history() if key in row]

    def end(self, status: str = "FINISHED") -> None:
        self._call("ending the run", mlflow.end_run, status=status)
