import os

import pytest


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
