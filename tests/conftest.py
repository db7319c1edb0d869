import os
from pathlib import Path

import pytest

# The library's own tests of these folders turn warnings into errors, as TorchRL's own suites do, but for
# dependency notices: their deprecation warnings, TorchRL's about losses whose target networks a test updates
# by hand, Minari's about the metadata (author, code link) a test dataset leaves out.
STRICT = tuple(Path(__file__).parent / name for name in ("data", "objectives"))
STRICT_FILTERS = (
    "error",
    "ignore::DeprecationWarning",
    "ignore:No target network updater has been associated:UserWarning",
    "ignore::UserWarning:minari.*",
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if any(folder in Path(str(item.fspath)).parents for folder in STRICT):
            for rule in STRICT_FILTERS:  # the last mark wins
                item.add_marker(pytest.mark.filterwarnings(rule))


@pytest.fixture(autouse=True)
def isolate_mlflow_fluent_state():
    """Tests that use MLflow's fluent API (``mlflow.set_tracking_uri``/``set_experiment``, which also set
    ``MLFLOW_TRACKING_URI``/``MLFLOW_EXPERIMENT_ID`` in the environment) leave no store or experiment
    behind for the next test: an experiment id of one test's store does not exist in another's."""
    import mlflow
    import mlflow.tracking.fluent as fluent

    saved_env = {k: v for k, v in os.environ.items() if k.startswith("MLFLOW_")}
    saved_uri, saved_experiment = mlflow.get_tracking_uri(), fluent._active_experiment_id
    yield
    while mlflow.active_run() is not None:
        mlflow.end_run()
    for key in [k for k in os.environ if k.startswith("MLFLOW_")]:
        del os.environ[key]
    os.environ.update(saved_env)
    mlflow.set_tracking_uri(saved_uri)
    if "MLFLOW_TRACKING_URI" not in saved_env:  # set_tracking_uri sets it again
        os.environ.pop("MLFLOW_TRACKING_URI", None)
    fluent._active_experiment_id = saved_experiment
