"""Uploads runs that trained offline (or partly offline) to an MLflow tracking server.

    python -m recipes.sync runs/<run_id> [runs/<run_id> ...] [--tracking-uri http://127.0.0.1:5000]

A run directory holds everything its run logged (metrics.jsonl, tracking.json: params, tags,
status, the artifacts' paths; torchrl_demo/record/mlflow.py). This sends what the MLflow run lacks, creating
the run if the store has none for it (tagged ``local_run_id``): metrics per (key, step), params,
tags, the artifacts whose current version (size, mtime) was not uploaded to that URI yet, and the
run's status. Running it twice sends nothing the second time. Default URI: the one the run logged
to. Exit status 1 if an artifact's file is gone.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Annotated

import tyro

from torchrl_demo.record import LocalRun, upload


@dataclasses.dataclass
class Args:
    """The command line of ``python -m recipes.sync``."""

    run_dirs: Annotated[tyro.conf.Positional[tuple[str, ...]], tyro.conf.arg(metavar="RUN_DIR", help_behavior_hint="(required)")]
    """run directories, e.g. runs/<run_id>"""
    tracking_uri: Annotated[
        str | None, tyro.conf.arg(metavar="STR", help_behavior_hint="(default: the one the run logged to)")
    ] = None
    """MLflow tracking URI"""
    probe_timeout: float = 10.0
    """seconds an http(s) server may take to answer /health"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``)."""
    args = tyro.cli(Args, args=argv, prog="python -m recipes.sync", description=__doc__)
    if not args.run_dirs:
        print("python -m recipes.sync: error: give at least one RUN_DIR.", file=sys.stderr)
        raise SystemExit(2)
    return args


def main(argv: list[str] | None = None) -> list[dict]:
    args = cli(argv)
    results, missing = [], []
    for run_dir in args.run_dirs:
        try:
            uri = args.tracking_uri or LocalRun.open(run_dir).meta["tracking_uri"]
        except (FileNotFoundError, ValueError) as err:
            raise SystemExit(f"recipes.sync: {err}") from None
        try:
            out = upload(run_dir, uri, probe_timeout_s=args.probe_timeout)
        except Exception as err:  # noqa: BLE001 - the store failed: name it and the run, then stop
            raise SystemExit(f"recipes.sync: {run_dir}: could not upload to {uri} ({type(err).__name__}: {err})") from None
        print(
            f"{run_dir} -> {out['tracking_uri']} run {out['mlflow_run_id']}: sent {out['metric_values']} metric values, "
            f"{out['params']} params, {out['artifacts']} artifacts, {out['tags']} tags"
        )
        for path in out["missing_artifacts"]:
            print(f"  missing artifact file (not uploaded): {path}")
        missing += out["missing_artifacts"]
        results.append(out)
    if missing:
        raise SystemExit(1)
    return results


if __name__ == "__main__":
    main()
