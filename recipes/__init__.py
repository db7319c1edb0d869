"""The training, evaluation, report and campaign commands of torchrl-demo (``python -m recipes.train ...``).

A normal run's terminal shows the run's own lines only: the import-time notice of gymnasium-robotics
about its Adroit envs (unrelated to Fetch), torchrl's INFO lines (storage sizes, transforms) and
MLflow's INFO lines (table creation) are turned off here, before those packages are imported, in this
process and, through the environment, in the collectors' worker processes. ``--log.verbose`` (or
``TORCHRL_DEMO_VERBOSE=1``) keeps them, and ``RL_LOGGING_LEVEL`` / ``MLFLOW_LOGGING_LEVEL`` set by the
user win.
"""

import os as _os
import sys as _sys

if "--log.verbose" not in _sys.argv and not _os.environ.get("TORCHRL_DEMO_VERBOSE"):
    _os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    _os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")
    try:
        from farama_notifications import notifications as _notifications

        _notifications.pop("gymnasium_robotics", None)
    except ImportError:  # pragma: no cover - gymnasium-robotics without its notice package
        pass
else:
    _os.environ["TORCHRL_DEMO_VERBOSE"] = "1"  # the workers keep the lines too
