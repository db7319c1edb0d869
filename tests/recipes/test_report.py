"""The report reads MLflow and writes the paper-style table and figures."""

import re

import mlflow
import pytest

from recipes.report import main as report_main
from recipes.report import median_curve, steps_to


def log_run(method, task, seed, values, group="g", offline=False):
    with mlflow.start_run(run_name=f"{method}-{seed}"):
        mlflow.set_tags({"method": method, "task": task, "seed": seed, "group": group})
        mlflow.log_param("train.collect", not offline)
        for i, v in enumerate(values):
            mlflow.log_metric("eval/success_rate", v, step=(i + 1) * 1000)


def test_report_table_and_figures(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment("FetchPush-v4")
    log_run("ours", "FetchPush-v4", 0, [0.2, 0.9, 1.0])
    log_run("ours", "FetchPush-v4", 1, [0.1, 0.5, 0.95])
    log_run("ours", "FetchPush-v4", 2, [0.0, 0.3, 0.8])
    log_run("her", "FetchPush-v4", 0, [0.0, 0.1, 0.2])
    log_run("her", "FetchPush-v4", 1, [0.0, 0.0, 0.9], group="other")
    # a BC sweep of three configs on seed 0 (offline): the best policy counts
    log_run("bc", "FetchPush-v4", 0, [0.3, 0.4], offline=True)
    log_run("bc", "FetchPush-v4", 0, [0.6, 0.5], offline=True)
    log_run("bc", "FetchPush-v4", 0, [0.2, 0.1], offline=True)
    files = report_main(["--tracking-uri", uri, "--out", str(tmp_path / "report"), "--group", "g"])
    text = (tmp_path / "report" / "report.md").read_text()
    # ours: best per seed 1.0, 0.95, 0.8 -> median 0.95; 2 of 3 seeds reached 0.9
    assert "| ours | 0.95 (3 seeds; 2/3 reached) |" in text
    assert "| her | 0.20 (1 seeds; 0/1 reached) |" in text  # the 'other' group is left out
    assert "| bc | 0.60 (1 seeds, best of 3 configs; offline, 0 env steps) |" in text
    # one row per counted run (seed 0 first reached 0.9 at 2,000; seed 2 never), one bc row (the sweep's best)
    assert re.search(r"\| ours \| FetchPush-v4 \| 0 \| ours-0 \| `\w+` \| 3,000 \| 2,000 \| 1.00 \| 1.00 \|", text)
    assert re.search(r"\| ours \| FetchPush-v4 \| 2 \| ours-2 \| `\w+` \| 3,000 \| - \| 0.80 \| 0.80 \|", text)
    assert text.count("| bc | FetchPush-v4 |") == 1
    assert (tmp_path / "report" / "FetchPush-v4.png").stat().st_size > 1000
    reports = mlflow.search_runs(experiment_names=["reports"])
    assert len(reports) == 1
    assert sorted(a.path for a in mlflow.MlflowClient().list_artifacts(reports.run_id[0], "report")) == [
        "report/FetchPush-v4.png", "report/report.md"]
    assert len(files) == 2


def test_curve_helpers():
    assert steps_to([0.1, 0.9, 0.5], [10, 20, 30]) == 20 and steps_to([0.1], [10]) is None
    runs = [{"steps": [1, 2], "values": [0.0, 1.0]}, {"steps": [1, 2], "values": [0.5, 0.5]}, {"steps": [1], "values": [1.0]}]
    assert median_curve(runs) == ([1, 2], [0.5, 0.75])


def test_empty_store_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no finished runs"):
        report_main(["--tracking-uri", f"sqlite:///{tmp_path}/empty.db", "--out", str(tmp_path / "r")])
