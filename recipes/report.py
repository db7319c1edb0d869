"""Paper-style report from MLflow (not from log files).

    python -m recipes.report [--tracking-uri sqlite:///mlflow.db] [--out docs/report] [--group NAME]

Reads every finished run that has ``method`` and ``task`` tags, and writes to ``--out``:

- ``report.md``: a table of the median over seeds of each run's best ``eval/success_rate`` per
  method (rows) and task (columns), with the number of seeds and the median env steps to the
  first evaluation >= 0.9;
- ``<task>.png``: success vs env steps per method, the median over seeds as a line and each seed
  drawn lightly.

Offline runs (``train.collect=False``, the ``bc`` method) use no env steps: per seed, the best
run of a sweep counts (the paper reports its best BC policy), drawn as a dashed level.

The files are also logged as artifacts of a run named ``report`` in the experiment ``reports``.
"""

from __future__ import annotations

import argparse
import os
import statistics
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mlflow  # noqa: E402

from recipes.tracking import DEFAULT_TRACKING_URI  # noqa: E402

KEY = "eval/success_rate"


def collect_runs(client: mlflow.MlflowClient, group: str | None = None) -> dict[tuple[str, str], list[dict]]:
    """``{(method, task): [{"run_id", "seed", "steps", "values"}, ...]}`` of finished runs."""
    out: dict[tuple[str, str], list[dict]] = defaultdict(list)
    experiments = [e.experiment_id for e in client.search_experiments() if e.name != "reports"]
    if not experiments:
        return out
    for run in client.search_runs(experiments, filter_string="attributes.status = 'FINISHED'", max_results=10_000):
        tags = run.data.tags
        if "method" not in tags or "task" not in tags or (group is not None and tags.get("group") != group):
            continue
        history = sorted(client.get_metric_history(run.info.run_id, KEY), key=lambda m: m.step)
        if history:
            out[(tags["method"], tags["task"])].append(
                {"run_id": run.info.run_id, "seed": tags.get("seed", "?"), "name": run.info.run_name,
                 "offline": run.data.params.get("train.collect") == "False",
                 "wall_s": ((run.info.end_time or run.info.start_time) - run.info.start_time) / 1000,
                 "steps": [m.step for m in history], "values": [m.value for m in history]}
            )
    return {key: _best_offline_per_seed(rs) for key, rs in out.items()}


def _best_offline_per_seed(runs: list[dict]) -> list[dict]:
    """Online runs as they are; of offline runs, the best (by best success) per seed, with the sweep size."""
    online = [r for r in runs if not r["offline"]]
    best: dict[str, dict] = {}
    for r in (r for r in runs if r["offline"]):
        n = best.get(r["seed"], {}).get("sweep", 0) + 1
        if r["seed"] not in best or max(r["values"]) > max(best[r["seed"]]["values"]):
            best[r["seed"]] = r
        best[r["seed"]]["sweep"] = n
    return online + list(best.values())


def steps_to(values: list[float], steps: list[int], threshold: float = 0.9) -> int | None:
    # 1e-6: runs logged before success rates were float64 have 9/10 as 0.89999998
    return next((s for s, v in zip(steps, values) if v >= threshold - 1e-6), None)


def median_curve(runs: list[dict]) -> tuple[list[int], list[float]]:
    """Median over the runs that reached each step."""
    by_step: dict[int, list[float]] = defaultdict(list)
    for r in runs:
        for s, v in zip(r["steps"], r["values"]):
            by_step[s].append(v)
    steps = sorted(by_step)
    return steps, [statistics.median(by_step[s]) for s in steps]


def write_report(runs: dict[tuple[str, str], list[dict]], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    methods = sorted({m for m, _ in runs})
    tasks = sorted({t for _, t in runs})
    lines = [
        "# Results from MLflow",
        "",
        f"Median over seeds of the best `{KEY}` of each run (seeds; median env steps to the first evaluation >= 0.9).",
        "",
        "| method | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for method in methods:
        cells = []
        for task in tasks:
            rs = runs.get((method, task), [])
            if not rs:
                cells.append("-")
                continue
            best = statistics.median(max(r["values"]) for r in rs)
            if all(r["offline"] for r in rs):
                sweep = max(r.get("sweep", 1) for r in rs)
                cells.append(f"{best:.2f} ({len(rs)} seeds, best of {sweep} configs; offline, 0 env steps)")
                continue
            reach = [steps_to(r["values"], r["steps"]) for r in rs]
            reached = [s for s in reach if s is not None]
            to90 = f"{statistics.median(reached):,.0f}" if len(reached) == len(rs) else f"{len(reached)}/{len(rs)} reached"
            cells.append(f"{best:.2f} ({len(rs)} seeds; {to90})")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Runs (steps: env steps, or updates for offline runs; wall: MLflow start to end, including any pause "
        "before a resume):",
        "",
        "| method | task | seed | run name | run id | steps | first >= 0.9 | best | final | wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (method, task), rs in sorted(runs.items()):
        for r in sorted(rs, key=lambda r: str(r["seed"])):
            first = steps_to(r["values"], r["steps"])
            lines.append(
                f"| {method} | {task} | {r['seed']} | {r.get('name', '')} | `{r['run_id']}` | {r['steps'][-1]:,} | "
                f"{'-' if first is None else f'{first:,}'} | {max(r['values']):.2f} | {r['values'][-1]:.2f} | "
                f"{r.get('wall_s', 0):.0f} |"
            )
    files = [out / "report.md"]
    for task in tasks:
        fig, ax = plt.subplots(figsize=(6, 4))
        for i, method in enumerate(methods):
            rs = runs.get((method, task), [])
            if not rs:
                continue
            color = f"C{i}"
            if all(r["offline"] for r in rs):
                level = statistics.median(max(r["values"]) for r in rs)
                ax.axhline(level, color=color, ls="--", lw=1.5, label=f"{method} (offline, best policy)")
                continue
            for r in rs:
                ax.plot(r["steps"], r["values"], color=color, alpha=0.25, lw=0.8)
            steps, med = median_curve(rs)
            ax.plot(steps, med, color=color, lw=2, label=f"{method} (median of {len(rs)})")
        ax.axhline(0.9, color="grey", lw=0.5)
        ax.set(xlabel="env steps", ylabel="eval success rate", ylim=(-0.02, 1.02), title=task)
        ax.legend(fontsize=7)
        fig.tight_layout()
        png = out / f"{task}.png"
        fig.savefig(png, dpi=120)
        plt.close(fig)
        files.append(png)
        lines += ["", f"![{task}]({png.name})"]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return files


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI))
    parser.add_argument("--out", default="docs/report")
    parser.add_argument("--group", default=None, help="only runs tagged with this group (--log.group)")
    args = parser.parse_args(argv)
    client = mlflow.MlflowClient(tracking_uri=args.tracking_uri)
    runs = collect_runs(client, args.group)
    if not runs:
        raise SystemExit(f"report: no finished runs with method/task tags in {args.tracking_uri}")
    files = write_report(runs, Path(args.out))
    mlflow.set_tracking_uri(args.tracking_uri)
    mlflow.set_experiment("reports")
    with mlflow.start_run(run_name="report"):
        for f in files:
            mlflow.log_artifact(str(f), artifact_path="report")
    print(f"wrote {', '.join(str(f) for f in files)}")
    return files


if __name__ == "__main__":
    main()
