"""The report reads MLflow and writes per-task tables of re-evaluated policies and figures."""

import re

import mlflow
import pytest

from recipes.report import main as report_main
from recipes.report import median_curve, smoothed, steps_to
from recipes.stats import bootstrap_median_interval, wilson_interval


def log_run(method, task, seed, values, *, group="g", offline=False, episodes=10, final=None, best=None, select=None):
    """A finished run with per-epoch evaluations and (optionally) re-evaluations as recipes.evaluate logs them."""
    with mlflow.start_run(run_name=f"{method}-{seed}") as run:
        mlflow.set_tags({"method": method, "task": task, "seed": seed, "group": group})
        mlflow.log_param("train.collect", not offline)
        for i, v in enumerate(values):
            mlflow.log_metric("eval/success_rate", v, step=(i + 1) * 1000)
            mlflow.log_metric("eval/episodes", episodes, step=(i + 1) * 1000)
        # as recipes.evaluate logs them: at the step of the checkpoint (best.pt: the first best epoch)
        best_step = (values.index(max(values)) + 1) * 1000
        for prefix, name, result, step in (
            ("reeval", "final", final, len(values) * 1000),
            ("reeval", "best", best, best_step),
            ("reselect", "final", select, len(values) * 1000),
        ):
            if result is not None:
                mlflow.log_metric(f"{prefix}/{name}/success_rate", result[0], step=step)
                mlflow.log_metric(f"{prefix}/{name}/episodes", result[1], step=step)
    return run.info.run_id


def row(text, method):
    return next(line for line in text.splitlines() if line.startswith(f"| {method} | ") and "`" not in line)


def test_report_tables_are_reevaluated_finals_with_intervals(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment("FetchPush-v4")
    noisy = [0.0, 0.9, 0.0, 0.0, 0.0, 0.9, 0.9, 0.9, 0.9, 0.9]  # one lucky early epoch, then learns
    log_run("ours", "FetchPush-v4", 0, noisy, final=(0.90, 200), best=(0.93, 200))
    log_run("ours", "FetchPush-v4", 1, noisy, final=(0.95, 200), best=(0.95, 200))
    log_run("ours", "FetchPush-v4", 2, [0.0, 1.0, 0.2], final=(0.80, 200), best=(0.30, 200))  # ended early
    log_run("her", "FetchPush-v4", 0, [0.0, 0.1, 0.2])  # never re-evaluated: n/a, not the noisy 0.2
    # re-evaluated after epoch 2, then trained on (resumed): that number is not its final policy's
    stale = log_run("no_bc", "FetchPush-v4", 0, [0.0, 0.1])
    with mlflow.start_run(run_id=stale):
        mlflow.log_metric("reeval/final/success_rate", 0.7, step=2000)
        mlflow.log_metric("reeval/final/episodes", 200, step=2000)
        mlflow.log_metric("eval/success_rate", 0.3, step=3000)
        mlflow.log_metric("eval/episodes", 10, step=3000)
    log_run("her", "FetchPush-v4", 1, [0.0, 0.0, 0.9], group="other", final=(1.0, 200))
    # a BC sweep of three configs on seed 0: chosen on the selection tasks (0.7), reported on the eval tasks
    log_run("bc", "FetchPush-v4", 0, [0.3, 0.9], offline=True, final=(0.90, 200), select=(0.50, 200))
    log_run("bc", "FetchPush-v4", 0, [0.6, 0.5], offline=True, final=(0.40, 200), select=(0.70, 200))
    log_run("bc", "FetchPush-v4", 0, [0.2, 0.1], offline=True, final=(0.80, 200), select=(0.60, 200))
    files = report_main(["--tracking-uri", uri, "--out", str(tmp_path / "report"), "--group", "g"])
    text = (tmp_path / "report" / "report.md").read_text()
    ours = row(text, "ours")
    lo, hi = map(float, re.search(r"\*\*0\.90\*\* \[(\d\.\d+), (\d\.\d+)\] \(200\+ ep\)", ours).groups())
    assert lo < 0.90 < hi and hi - lo < 0.3
    assert "**0.93**" in ours  # best.pt separately
    assert ours.startswith("| ours | 3 | 10,000 |")  # the median budget: 10 evaluations of 1,000 steps
    # smoothed over >= 50 episodes (5 epochs of 10): the lucky 0.9 at 2,000 does not count; seed 2 never gets there
    assert "| 2/3 / 2/3 / 2/3 |" in ours
    assert ours.endswith("| 0.90 |")  # best noisy epoch, median of 0.9, 0.9, 1.0
    assert "| her | 1 | 3,000 | n/a | n/a |" in text  # the 'other' group is left out; no fallback to noisy numbers
    assert "| no_bc | 1 | 3,000 | n/a |" in text  # a stale re-evaluation is not a final
    bc = row(text, "bc")
    assert "**0.40**" in bc and "best of 3 configs" in bc  # the selection-set choice, not the reported max 0.90
    assert text.count("| bc | FetchPush-v4 |") == 1
    assert (tmp_path / "report" / "FetchPush-v4.png").stat().st_size > 1000
    reports = mlflow.search_runs(experiment_names=["reports"])
    assert len(reports) == 1
    assert sorted(a.path for a in mlflow.MlflowClient(uri).list_artifacts(reports.run_id[0], "report")) == [
        "report/FetchPush-v4.png",
        "report/report.md",
    ]
    assert len(files) == 2


def test_runs_table_shows_resumes_and_gaps(tmp_path):
    """A run resumed at epoch 3 that logged every epoch once is whole; one that lost an epoch is not."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment("FetchPush-v4")
    for seed, logged in ((0, [1, 2, 3, 4, 5]), (1, [1, 2, 4, 5])):
        run_id = log_run("ours", "FetchPush-v4", seed, [0.1 * e for e in logged], final=(0.5, 200))
        with mlflow.start_run(run_id=run_id):
            mlflow.set_tags({"resume/count": 1, "resume/1/epoch": 3})  # as MLflowLogger.log_resume writes them
            for i, e in enumerate(logged):
                mlflow.log_metric("train/epoch", e, step=(i + 1) * 1000)
    report_main(["--tracking-uri", uri, "--out", str(tmp_path / "report"), "--group", "g"])
    lines = (tmp_path / "report" / "report.md").read_text().splitlines()
    rows = {line.split(" | ")[2]: line for line in lines if line.startswith("| ours | FetchPush-v4 |")}
    assert "| 1-5, resumed at 3: no gap |" in rows["0"]
    assert "| 1-5, resumed at 3: missing 3 |" in rows["1"]


def test_smoothed_steps_to_threshold():
    noisy = [0.0, 0.9, 0.0, 0.0, 0.0, 0.9, 0.9, 0.9, 0.9, 0.9]
    steps = [(i + 1) * 1000 for i in range(10)]
    assert steps_to(noisy, steps, 0.9) == 2000  # raw: the lucky epoch
    s = smoothed(noisy, [10] * 10, 50)
    assert s[:4] == [None] * 4 and s[4] == pytest.approx(0.18)
    assert steps_to(s, steps, 0.5) == 8000 and steps_to(s, steps, 0.9) == 10000
    # bigger evaluations need fewer epochs for the same pooled size: equal sizes for every method
    assert smoothed(noisy, [50] * 10, 50) == noisy
    assert steps_to([0.1], [10]) is None


def test_median_curve_keeps_runs_that_ended_early():
    runs = [
        {"steps": [1, 2, 3], "values": [0.0, 0.5, 1.0]},
        {"steps": [1, 2, 3], "values": [0.0, 0.5, 0.6]},
        {"steps": [1], "values": [1.0]},
    ]  # stopped at step 1 with 1.0 (target reached)
    # dropping the third run after step 1 would give median(1.0, 0.6) = 0.8 at step 3
    assert median_curve(runs) == ([1, 2, 3], [0.0, 0.5, 1.0])
    late = [{"steps": [2, 3], "values": [0.2, 0.4]}, {"steps": [1, 3], "values": [0.0, 0.8]}]
    assert median_curve(late)[1] == pytest.approx([0.0, 0.1, 0.6])  # a run counts from its first evaluation


def test_intervals():
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        wilson_interval(11, 10)
    few = bootstrap_median_interval([0.8, 0.9, 0.85], [20, 20, 20])
    many = bootstrap_median_interval([0.8, 0.9, 0.85], [2000, 2000, 2000])
    assert few == bootstrap_median_interval([0.8, 0.9, 0.85], [20, 20, 20])  # seeded
    assert few[0] < many[0] <= 0.85 <= many[1] < few[1]  # wider with fewer episodes
    assert many[0] >= 0.8 - 0.03 and many[1] <= 0.9 + 0.03  # with many episodes: the seeds' spread
    # all episodes successful: not a point interval (a binomial redraw around 1.0 would give (1, 1))
    lo, hi = bootstrap_median_interval([1.0, 1.0], [200, 200])
    assert 0.98 < lo < 1.0 and hi > 0.997
    with pytest.raises(ValueError, match="one episode count per rate"):
        bootstrap_median_interval([0.5], [10, 10])


def test_empty_store_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no finished runs"):
        report_main(["--tracking-uri", f"sqlite:///{tmp_path}/empty.db", "--out", str(tmp_path / "r")])


def test_stacking_tasks_get_a_blocks_at_goal_column(tmp_path):
    """Where recipes.evaluate logged reeval/final/blocks_at_goal (stacking), the task's table shows its
    median per method; a run without it is counted as missing, and other tasks keep their columns."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment("stack")
    task = "FetchStack4Step-v0"
    for seed, blocks in ((0, 1.5), (1, 0.5), (2, 2.0)):
        rid = log_run("ours_resets", task, seed, [0.0, 0.0], final=(0.0, 200), best=(0.0, 200))
        with mlflow.start_run(run_id=rid):
            mlflow.log_metric("reeval/final/blocks_at_goal", blocks, step=2000)
    rid = log_run("ours", task, 0, [0.0, 0.0], final=(0.0, 200))
    with mlflow.start_run(run_id=rid):
        mlflow.log_metric("reeval/final/blocks_at_goal", 3.0, step=1000)  # before its last epoch: stale
    log_run("ours", "FetchPush-v4", 0, [0.5, 0.9], final=(0.9, 200))
    report_main(["--tracking-uri", uri, "--out", str(tmp_path / "report"), "--group", "g"])
    text = (tmp_path / "report" / "report.md").read_text()
    assert row(text, "ours_resets").endswith("| 1.50 (3 of 3 runs) |")
    push, stack = text.split("## FetchPush-v4")[1].split(f"## {task}")  # tasks in sorted order
    stack = stack.split("## Runs")[0]
    assert next(ln for ln in stack.splitlines() if ln.startswith("| ours |")).endswith("| n/a |")
    assert "blocks at goal" in stack and "blocks at goal" not in push


def test_runs_group_by_their_variant_and_uncounted_runs_are_listed_with_the_reason(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment("FetchPush-v4")
    plain = log_run("ours", "FetchPush-v4", 0, [0.1, 0.5], final=(0.5, 200))
    twin = log_run("ours", "FetchPush-v4", 1, [0.2, 0.6], final=(0.6, 200))
    with mlflow.start_run(run_id=plain):
        mlflow.set_tag("variant", "push-ours")
    with mlflow.start_run(run_id=twin):  # one method tag, another method: never one cell with push-ours
        mlflow.set_tag("variant", "push-ours --agent.critics 2")
    # a run still running (or killed before it ended) and one that crashed
    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("FetchPush-v4").experiment_id
    running = client.create_run(exp, run_name="killed", tags={"method": "ours", "task": "FetchPush-v4", "group": "g"})
    crashed = client.create_run(exp, run_name="crashed", tags={"method": "ours", "task": "FetchPush-v4", "group": "g"})
    client.set_terminated(crashed.info.run_id, "FAILED")
    report_main(["--tracking-uri", uri, "--out", str(tmp_path / "report"), "--group", "g"])
    text = (tmp_path / "report" / "report.md").read_text()
    assert row(text, "push-ours").split("|")[2].strip() == "1"  # one seed each
    assert row(text, "push-ours --agent.critics 2").split("|")[2].strip() == "1"
    uncounted = text.split("## Runs not counted")[1]
    assert f"`{running.info.run_id}` | not finished" in uncounted and f"`{crashed.info.run_id}` | failed" in uncounted
    # 2 epochs of 10 episodes never fill the 50-episode smoothing window: said, not "0/1"
    assert "n/a (fewer than 50 episodes)" in row(text, "push-ours")
