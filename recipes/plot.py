"""Learning curve of MLflow runs as a PNG: eval/success_rate against env steps.

python -m recipes.plot RUN_ID [RUN_ID ...] --out docs/curve.png [--tracking-uri sqlite:///mlflow.db]
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path
from typing import Annotated

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mlflow  # noqa: E402
import tyro  # noqa: E402


def curve(client: mlflow.MlflowClient, run_id: str, key: str) -> tuple[list[int], list[float]]:
    history = sorted(client.get_metric_history(run_id, key), key=lambda m: m.step)
    if not history:
        raise ValueError(f"run {run_id} has no metric {key!r}")
    return [m.step for m in history], [m.value for m in history]


def plot_curves(series: dict[str, tuple[list[int], list[float]]], out: str | Path, title: str, xlabel: str = "env steps") -> Path:
    """Success-rate curves ``{label: (env_steps, values)}`` as a PNG; dotted for ``train/`` series."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (steps, values) in series.items():
        ax.plot(steps, values, ":" if "train/" in label else "-", label=label)
    ax.axhline(0.9, color="grey", lw=0.5)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return Path(out)


@dataclasses.dataclass
class Args:
    """The command line of ``python -m recipes.plot``."""

    run_ids: Annotated[tyro.conf.Positional[tuple[str, ...]], tyro.conf.arg(metavar="RUN_ID", help_behavior_hint="(required)")]
    """MLflow run ids (one or more)"""
    out: str
    """the PNG to write"""
    tracking_uri: Annotated[
        str | None, tyro.conf.arg(metavar="STR", help_behavior_hint="(default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db)")
    ] = None
    """MLflow tracking URI"""
    title: Annotated[str | None, tyro.conf.arg(metavar="STR", help_behavior_hint="(default: the run ids)")] = None
    """the figure's title"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``)."""
    args = tyro.cli(Args, args=argv, prog="python -m recipes.plot", description=__doc__)
    if not args.run_ids:
        print("python -m recipes.plot: error: give at least one RUN_ID.", file=sys.stderr)
        raise SystemExit(2)
    return dataclasses.replace(
        args, tracking_uri=args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db")
    )


def main(argv: list[str] | None = None) -> None:
    args = cli(argv)
    client = mlflow.MlflowClient(tracking_uri=args.tracking_uri)
    series = {}
    for run_id in args.run_ids:
        label = client.get_run(run_id).info.run_name or run_id
        for key in ("eval/success_rate", "train/success_rate"):
            series[f"{label} {key}"] = curve(client, run_id, key)
    plot_curves(series, args.out, args.title or ", ".join(args.run_ids))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
