"""Recording runs: an MLflow logger (a TorchRL ``Logger``) that keeps every run complete in its directory."""

from torchrl_demo.record.mlflow import (
    DEFAULT_TRACKING_URI,
    LocalRun,
    MLflowLogger,
    git_commit,
    mlflow_client,
    mlflow_run_id,
    upload,
)

__all__ = ["DEFAULT_TRACKING_URI", "LocalRun", "MLflowLogger", "git_commit", "mlflow_client", "mlflow_run_id", "upload"]
