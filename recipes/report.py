"""Paper-style report from MLflow: re-evaluated final policies with intervals, smoothed curves.

    python -m recipes.report [--tracking-uri sqlite:///mlflow.db] [--out docs/report] [--group NAME]
                             [--evaluate-missing [--out-dir runs] [--episodes 200]]

Reads every finished run that has ``method`` and ``task`` tags, and writes to ``--out``:

- ``report.md``: per task, one row per method with
  * **final**: the median over seeds of each run's *final* policy re-evaluated on the fixed
    evaluation tasks (``recipes.evaluate``: ``reeval/final/success_rate``, the same tasks for every
    method and seed), and its 95 % interval (two-level bootstrap over seeds and episodes,
    ``recipes.stats``) — the headline;
  * **best.pt**: the same for the checkpoint of each run's best epoch, labelled separately (the
    choice of that epoch used the run's noisy per-epoch evaluations);
  * **steps to 0.5 / 0.8 / 0.9**: median over seeds of the first env step where the *smoothed*
    per-epoch evaluation curve (pooled over at least ``--smooth-episodes`` episodes, the same evidence
    for every method) reaches the threshold, with how many seeds did; the step is the end of the
    pooling window, so the earliest reportable step depends on the evaluation size: compare methods
    with equal per-epoch evaluation sizes (the table says when they differ);
  * **best epoch (noisy)**: the median of each run's best per-epoch evaluation, kept for
    reference, not the headline.
  ``--evaluate-missing`` re-evaluates the final/best checkpoints of runs that have no
  ``reeval/...`` metrics yet (local ``--out-dir/<run_id>/`` or the run's MLflow artifacts) and logs
  them, so a report never silently falls back to noisy numbers: a run without a re-evaluation
  shows ``n/a``.
- ``<task>.png``: success vs env steps per method, the median over seeds bold (runs that ended
  early carry their last value, so they are not dropped) and each seed drawn lightly, with an
  ``x`` where a run was resumed (``--log.resume``).
- the runs table's **epochs** column: the epochs the run logged (``train/epoch``) and where it was
  resumed (``resume/<n>/epoch`` tags), e.g. ``1-20, resumed at 12: no gap``; a missing or doubled
  epoch is named (``missing 13``), so a resumed curve is shown to be whole, not assumed.

Offline runs (``train.collect=False``, the ``bc`` method) use no env steps. Of a sweep, the
configuration kept per seed is chosen on the *selection* tasks (``reselect/final/success_rate``,
disjoint from the reported evaluation tasks; ``recipes.evaluate --tasks select``), and its final
policy is reported on the evaluation tasks; it is drawn as a dashed level.

The files are also logged as artifacts of a run named ``report`` in the experiment ``reports``.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Annotated

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mlflow  # noqa: E402
import tyro  # noqa: E402

from recipes.evaluate import evaluate_checkpoint, log_result  # noqa: E402
from recipes.stats import bootstrap_median_interval  # noqa: E402
from torchrl_demo.record import DEFAULT_TRACKING_URI, mlflow_client  # noqa: E402

KEY = "eval/success_rate"
THRESHOLDS = (0.5, 0.8, 0.9)


def _at(client, run_id: str, key: str, step: int) -> float | None:
    """The latest value of ``key`` logged at ``step`` (None if there is none)."""
    history = [m for m in client.get_metric_history(run_id, key) if m.step == step]
    return max(history, key=lambda m: m.timestamp).value if history else None


def _reevals(client, run_id: str, final_step: int, best_step: int) -> dict:
    """``{"final": (rate, episodes), "best": ..., "select_final": ...}`` of the re-evaluations of the
    run's *current* checkpoints: ``recipes.evaluate`` logs at the checkpoint's step, so a re-evaluation
    made mid-training or before a resume (another step) does not count, and ``--evaluate-missing``
    redoes it. ``final_step``: the run's last evaluation; ``best_step``: its first best one (best.pt)."""
    out = {}
    for prefix, name, label, step in (
        ("reeval", "final", "final", final_step),
        ("reeval", "best", "best", best_step),
        ("reselect", "final", "select_final", final_step),
    ):
        rate = _at(client, run_id, f"{prefix}/{name}/success_rate", step)
        episodes = _at(client, run_id, f"{prefix}/{name}/episodes", step)
        if rate is not None and episodes:
            out[label] = (rate, int(episodes))
    # stacking tasks: blocks at their goals at the final step (the progress a success rate of 0 hides)
    blocks = _at(client, run_id, "reeval/final/blocks_at_goal", final_step)
    if blocks is not None:
        out["final_blocks"] = blocks
    return out


def collect_runs(client: mlflow.MlflowClient, group: str | None = None) -> dict[tuple[str, str], list[dict]]:
    """``{(method, task): [run, ...]}`` of finished runs (offline sweeps reduced to one run per seed)."""
    out: dict[tuple[str, str], list[dict]] = defaultdict(list)
    experiments = [e.experiment_id for e in client.search_experiments() if e.name != "reports"]
    if not experiments:
        return out
    for run in client.search_runs(experiments, filter_string="attributes.status = 'FINISHED'", max_results=10_000):
        tags = run.data.tags
        if "method" not in tags or "task" not in tags or (group is not None and tags.get("group") != group):
            continue
        history = sorted(client.get_metric_history(run.info.run_id, KEY), key=lambda m: m.step)
        if not history:
            continue
        sizes = {m.step: m.value for m in client.get_metric_history(run.info.run_id, "eval/episodes")}
        values = [m.value for m in history]
        best_step = history[values.index(max(values))].step  # best.pt: saved when an epoch beat every earlier one
        epochs = {m.step: int(m.value) for m in client.get_metric_history(run.info.run_id, "train/epoch")}
        resumed = sorted(int(v) for k, v in tags.items() if k.startswith("resume/") and k.endswith("/epoch"))
        first_after_resume = {e + 1 for e in resumed}
        # what the run ran (its preset and the flags that change the method, recipes.train.variant), not a
        # tag a user must remember to set; runs from before the variant tag fall back to the method tag
        out[(tags.get("variant") or tags["method"], tags["task"])].append(
            {
                "run_id": run.info.run_id,
                "seed": tags.get("seed", "?"),
                "name": run.info.run_name,
                "offline": run.data.params.get("train.collect") == "False",
                "wall_s": ((run.info.end_time or run.info.start_time) - run.info.start_time) / 1000,
                "steps": [m.step for m in history],
                "values": [m.value for m in history],
                "eval_episodes": [int(sizes.get(m.step, 0)) for m in history],
                "epochs": [epochs[m.step] for m in history if m.step in epochs] or None,
                "resumed_at": resumed,
                "resumed_steps": [m.step for m in history if epochs.get(m.step) in first_after_resume],
                "reeval": _reevals(client, run.info.run_id, history[-1].step, best_step),
            }
        )
    return {key: _choose_offline_per_seed(rs) for key, rs in out.items()}


def uncounted_runs(client: mlflow.MlflowClient, group: str | None = None) -> list[dict]:
    """The runs :func:`collect_runs` leaves out, with the reason: not finished (still running, killed
    or crashed: MLflow's status), or finished without an evaluation."""
    experiments = [e.experiment_id for e in client.search_experiments() if e.name != "reports"]
    out = []
    for run in client.search_runs(experiments, max_results=10_000) if experiments else []:
        tags = run.data.tags
        if "method" not in tags or "task" not in tags or (group is not None and tags.get("group") != group):
            continue
        status = run.info.status
        if status != "FINISHED":
            why = {
                "RUNNING": "not finished (running, or killed before it ended)",
                "FAILED": "failed (crashed)",
                "KILLED": "killed",
            }.get(status, f"status {status}")
        elif not client.get_metric_history(run.info.run_id, KEY):
            why = f"finished without an {KEY}"
        else:
            continue
        out.append(
            {
                "run_id": run.info.run_id,
                "name": run.info.run_name,
                "task": tags["task"],
                "method": tags.get("variant") or tags["method"],
                "why": why,
            }
        )
    return out


def continuity(epochs: list[int] | None, resumed_at: list[int]) -> str:
    """The runs table's epochs cell: the logged epochs, where the run was resumed, and whether the
    curve is whole (each epoch 1..last exactly once) or which epochs are missing or doubled."""
    if not epochs:
        return "n/a"
    where = f", resumed at {', '.join(map(str, resumed_at))}" if resumed_at else ""
    last = max(epochs)
    missing = sorted(set(range(1, last + 1)) - set(epochs))
    doubled = sorted({e for e in epochs if epochs.count(e) > 1})
    problems = ([f"missing {', '.join(map(str, missing))}"] if missing else []) + (
        [f"doubled {', '.join(map(str, doubled))}"] if doubled else []
    )
    return f"1-{last}{where}: {'; '.join(problems) if problems else 'no gap'}"


def _choose_offline_per_seed(runs: list[dict]) -> list[dict]:
    """Online runs as they are; of each seed's offline sweep, the run whose final policy is best on
    the selection tasks (never on the reported ones), with the sweep size. A sweep with a run that
    has no selection-set result cannot be chosen honestly: it is kept whole, marked unchosen."""
    online = [r for r in runs if not r["offline"]]
    by_seed: dict[str, list[dict]] = defaultdict(list)
    for r in runs:
        if r["offline"]:
            by_seed[r["seed"]].append(r)
    chosen = []
    for seed, sweep in by_seed.items():
        if len(sweep) == 1:
            chosen.append({**sweep[0], "sweep": 1})
        elif all("select_final" in r["reeval"] for r in sweep):
            best = max(sweep, key=lambda r: r["reeval"]["select_final"][0])
            chosen.append({**best, "sweep": len(sweep)})
        else:
            chosen += [{**r, "sweep": len(sweep), "unchosen": True} for r in sweep]
    return online + chosen


def smoothed(values: list[float], episodes: list[int], min_episodes: int) -> list[float | None]:
    """Per evaluation, the success pooled over the latest evaluations holding >= ``min_episodes``
    episodes (None until there are that many): equal evaluation sizes for every method."""
    out: list[float | None] = []
    for i in range(len(values)):
        total = succ = 0.0
        for v, n in zip(reversed(values[: i + 1]), reversed(episodes[: i + 1])):
            n = n or 1
            total, succ = total + n, succ + v * n
            if total >= min_episodes:
                break
        out.append(succ / total if total >= min_episodes else None)
    return out


def steps_to(values: list[float | None], steps: list[int], threshold: float = 0.9) -> int | None:
    """The first step whose value reaches ``threshold`` (None if none does)."""
    # 1e-6: runs logged before success rates were float64 have 9/10 as 0.89999998
    return next((s for s, v in zip(steps, values) if v is not None and v >= threshold - 1e-6), None)


def median_curve(runs: list[dict]) -> tuple[list[int], list[float]]:
    """Median over runs at every step any run evaluated; a run counts from its first evaluation on,
    and one that ended early carries its last value (it is not dropped from later medians)."""
    steps = sorted({s for r in runs for s in r["steps"]})
    med = []
    for s in steps:
        current = []
        for r in runs:
            seen = [v for rs, v in zip(r["steps"], r["values"]) if rs <= s]
            if seen:
                current.append(seen[-1])
        med.append(statistics.median(current))
    return steps, med


def _headline(rs: list[dict], which: str) -> str:
    have = [r["reeval"][which] for r in rs if which in r["reeval"]]
    if not have:
        return "n/a"
    rates, episodes = [h[0] for h in have], [h[1] for h in have]
    lo, hi = bootstrap_median_interval(rates, episodes)
    missing = f", {len(rs) - len(have)} of {len(rs)} not re-evaluated" if len(have) < len(rs) else ""
    return f"**{statistics.median(rates):.2f}** [{lo:.2f}, {hi:.2f}] ({min(episodes)}+ ep{missing})"


def _steps_cell(rs: list[dict], min_episodes: int) -> str:
    if all(sum(r["eval_episodes"]) < min_episodes for r in rs):
        return f"n/a (fewer than {min_episodes} episodes)"  # the smoothing window never fills
    cells = []
    for t in THRESHOLDS:
        reach = [steps_to(smoothed(r["values"], r["eval_episodes"], min_episodes), r["steps"], t) for r in rs]
        got = [s for s in reach if s is not None]
        cells.append(f"{statistics.median(got):,.0f}" if len(got) == len(rs) else f"{len(got)}/{len(rs)}")
    return " / ".join(cells)


def write_report(
    runs: dict[tuple[str, str], list[dict]], out: Path, *, smooth_episodes: int = 50, uncounted: list[dict] | None = None
) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    methods = sorted({m for m, _ in runs})
    tasks = sorted({t for _, t in runs})
    lines = [
        "# Results from MLflow",
        "",
        "Per task and method: **final** = median over seeds of the final policy re-evaluated on the fixed "
        "evaluation tasks (`recipes.evaluate`, the same tasks for every method), with a 95 % two-level "
        "bootstrap interval; **best.pt** = the same for each run's best-epoch checkpoint (that epoch was "
        "picked on noisy evaluations); **steps to 0.5 / 0.8 / 0.9** = median over seeds of the first env "
        f"step where the per-epoch evaluation, pooled over >= {smooth_episodes} episodes, reaches it "
        "(`k/n`: only k of n seeds did); **best epoch** = median of the best noisy per-epoch evaluation "
        "(not a headline). Offline methods (bc): the sweep's configuration per seed is chosen on the "
        "disjoint selection tasks.",
    ]
    for task in tasks:
        # stacking: a column of the final policies' blocks at their goals, where recipes.evaluate logged them
        with_blocks = any("final_blocks" in r["reeval"] for m in methods for r in runs.get((m, task), []))
        lines += [
            "",
            f"## {task}",
            "",
            "| method | seeds | env steps | final (re-evaluated) | best.pt (re-evaluated) | steps to 0.5 / 0.8 / 0.9 "
            "| best epoch (noisy) |" + (" blocks at goal, final (median) |" if with_blocks else ""),
            "|---|---|---|---|---|---|---|" + ("---|" if with_blocks else ""),
        ]
        sizes = {m: sorted({n for r in runs.get((m, task), []) for n in r["eval_episodes"]}) for m in methods}
        for method in methods:
            rs = runs.get((method, task), [])
            if not rs:
                continue
            noisy = statistics.median(max(r["values"]) for r in rs)
            if all(r["offline"] for r in rs):
                sweep = max(r.get("sweep", 1) for r in rs)
                unchosen = any(r.get("unchosen") for r in rs)
                note = " (sweep not chosen: no selection-set results)" if unchosen else ""
                steps = f"offline, 0 env steps; best of {sweep} configs{note}"
            else:
                steps = _steps_cell(rs, smooth_episodes)
            # the budget each method had (a table mixing budgets says so here)
            budget = "0" if all(r["offline"] for r in rs) else f"{statistics.median(r['steps'][-1] for r in rs):,.0f}"
            blocks = ""
            if with_blocks:
                have = [r["reeval"]["final_blocks"] for r in rs if "final_blocks" in r["reeval"]]
                blocks = f" {statistics.median(have):.2f} ({len(have)} of {len(rs)} runs) |" if have else " n/a |"
            lines.append(
                f"| {method} | {len(rs)} | {budget} | {_headline(rs, 'final')} | {_headline(rs, 'best')} | {steps} "
                f"| {noisy:.2f} |{blocks}"
            )
        varied = {m: s for m, s in sizes.items() if s}
        if len({tuple(s) for s in varied.values()}) > 1:
            lines += [
                "",
                "Per-epoch evaluation sizes differ between methods ("
                + ", ".join(f"{m}: {'/'.join(map(str, s))}" for m, s in varied.items())
                + " episodes); the smoothing pools the same number of episodes for all.",
            ]
    lines += [
        "",
        "## Runs",
        "",
        "Steps: env steps, or updates for offline runs; wall: MLflow start to end (including any pause before a resume).",
        "",
        "| method | task | seed | run name | run id | steps | final (re-eval) | best.pt (re-eval) | best epoch | last epoch "
        "| epochs | wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(r, which):
        return f"{r['reeval'][which][0]:.3f} ({r['reeval'][which][1]} ep)" if which in r["reeval"] else "n/a"

    for (method, task), rs in sorted(runs.items()):
        for r in sorted(rs, key=lambda r: str(r["seed"])):
            lines.append(
                f"| {method} | {task} | {r['seed']} | {r.get('name', '')} | `{r['run_id']}` | {r['steps'][-1]:,} | "
                f"{cell(r, 'final')} | {cell(r, 'best')} | {max(r['values']):.2f} | {r['values'][-1]:.2f} | "
                f"{continuity(r.get('epochs'), r.get('resumed_at', []))} | {r.get('wall_s', 0):.0f} |"
            )
    if uncounted:
        lines += ["", "## Runs not counted", "", "| method | task | run name | run id | why |", "|---|---|---|---|---|"]
        lines += [
            f"| {r['method']} | {r['task']} | {r['name']} | `{r['run_id']}` | {r['why']} |"
            for r in sorted(uncounted, key=lambda r: (r["task"], r["method"], r["name"] or ""))
        ]
    files = [out / "report.md"]
    for task in tasks:
        fig, ax = plt.subplots(figsize=(6, 4))
        for i, method in enumerate(methods):
            rs = runs.get((method, task), [])
            if not rs:
                continue
            color = f"C{i}"
            if all(r["offline"] for r in rs):
                finals = [r["reeval"]["final"][0] for r in rs if "final" in r["reeval"]]
                if finals:
                    ax.axhline(statistics.median(finals), color=color, ls="--", lw=1.5, label=f"{method} (offline, re-evaluated)")
                continue
            for r in rs:
                ax.plot(r["steps"], r["values"], color=color, alpha=0.25, lw=0.8)
                at = [i for i, step in enumerate(r["steps"]) if step in r.get("resumed_steps", [])]
                if at:  # the first epoch after each resume
                    ax.plot([r["steps"][i] for i in at], [r["values"][i] for i in at], "x", color=color, ms=5)
            steps, med = median_curve(rs)
            ax.plot(steps, med, color=color, lw=2, label=f"{method} (median of {len(rs)})")
        ax.axhline(0.9, color="grey", lw=0.5)
        ax.set(xlabel="env steps", ylabel="eval success rate (per epoch)", ylim=(-0.02, 1.02), title=task)
        ax.legend(fontsize=7)
        fig.tight_layout()
        png = out / f"{task}.png"
        fig.savefig(png, dpi=120)
        plt.close(fig)
        files.append(png)
        lines += ["", f"![{task}]({png.name})"]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return files


def evaluate_missing(client, runs: dict, *, out_dir: str | Path, episodes: int, tracking_uri: str) -> int:
    """Re-evaluates (and logs) the final/best checkpoints of runs without re-evaluations, and, for
    offline sweeps, their final policies on the selection tasks. Returns how many were evaluated."""
    done = 0
    for rs in runs.values():
        for r in rs:
            wanted = [("checkpoint", "final", "eval"), ("best", "best", "eval")]
            if r["offline"]:
                wanted.append(("checkpoint", "final", "select"))
            for stem, name, tasks in wanted:
                label = name if tasks == "eval" else f"select_{name}"
                if label in r["reeval"]:
                    continue
                path = _checkpoint_file(client, r["run_id"], stem, out_dir)
                if path is None:
                    continue
                result = evaluate_checkpoint(path, episodes, tasks=tasks)
                log_result(client, r["run_id"], name, result)
                r["reeval"][label] = (result["success_rate"], result["episodes"])
                done += 1
    return done


def _checkpoint_file(client, run_id: str, stem: str, out_dir: str | Path) -> Path | None:
    local = Path(out_dir) / run_id / f"{stem}.pt"
    if local.exists():
        return local
    try:
        return Path(client.download_artifacts(run_id, f"checkpoints/{stem}.pt", tempfile.mkdtemp()))
    except Exception:  # noqa: BLE001 - no such artifact: the run shows n/a
        return None


TRACKING_URI_HINT = f"$MLFLOW_TRACKING_URI, else {DEFAULT_TRACKING_URI}"


@dataclasses.dataclass
class Args:
    """The command line of ``python -m recipes.report``."""

    tracking_uri: Annotated[str | None, tyro.conf.arg(metavar="STR", help_behavior_hint=f"(default: {TRACKING_URI_HINT})")] = None
    """MLflow tracking URI"""
    out: str = "docs/report"
    """directory of report.md and the figures"""
    group: Annotated[str | None, tyro.conf.arg(metavar="STR", help_behavior_hint="(default: every run)")] = None
    """only runs tagged with this group (--log.group)"""
    evaluate_missing: bool = False
    """re-evaluate (and log) the checkpoints of runs that have no re-evaluation yet"""
    out_dir: str = "runs"
    """the runs' local directories (for --evaluate-missing)"""
    episodes: int = 200
    """episodes per re-evaluation (--evaluate-missing)"""
    smooth_episodes: int = 50
    """steps-to-threshold: pool per-epoch evaluations over at least this many episodes"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``)."""
    args = tyro.cli(Args, args=argv, prog="python -m recipes.report", description=__doc__, config=(tyro.conf.FlagCreatePairsOff,))
    uri = args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI)
    return dataclasses.replace(args, tracking_uri=uri)


def main(argv: list[str] | None = None) -> list[Path]:
    args = cli(argv)
    client = mlflow_client(args.tracking_uri)
    runs = collect_runs(client, args.group)
    if not runs:
        raise SystemExit(f"report: no finished runs with method/task tags in {args.tracking_uri}")
    if args.evaluate_missing:
        n = evaluate_missing(client, runs, out_dir=args.out_dir, episodes=args.episodes, tracking_uri=args.tracking_uri)
        print(f"re-evaluated {n} checkpoints")
        runs = collect_runs(client, args.group)  # offline choices may change with the new selection results
    files = write_report(runs, Path(args.out), smooth_episodes=args.smooth_episodes, uncounted=uncounted_runs(client, args.group))
    exp = client.get_experiment_by_name("reports")
    exp_id = exp.experiment_id if exp is not None else client.create_experiment("reports")
    report_run = client.create_run(exp_id, run_name="report")
    for f in files:
        client.log_artifact(report_run.info.run_id, str(f), artifact_path="report")
    client.set_terminated(report_run.info.run_id)
    print(f"wrote {', '.join(str(f) for f in files)}")
    return files


if __name__ == "__main__":
    main()
