"""The training, evaluation, report and campaign commands of torchrl-demo (``python -m recipes.train ...``).

A normal run's terminal shows the run's own lines only: the import-time notice of gymnasium-robotics
about its Adroit envs (unrelated to Fetch), torchrl's INFO lines (storage sizes, transforms) and
MLflow's INFO lines (table creation) are turned off here, before those packages are imported, in this
process and, through the environment, in the collectors' worker processes. ``--log.verbose`` (or
``TORCHRL_DEMO_VERBOSE=1``) keeps them, and ``RL_LOGGING_LEVEL`` / ``MLFLOW_LOGGING_LEVEL`` set by the
user win.

``recipes``, ``envs`` and ``demos`` are not installed (pyproject.toml): they run from the checkout, whose
root this puts on ``PYTHONPATH`` for the processes a run starts (spawned env and collector workers, a local
Ray cluster's workers), so that the stacking tasks' gym entry point ``envs.stack:FetchStackEnv`` imports
there whatever their working directory. On a Ray cluster of several machines, the checkout must be at the
same path on each (docs/ray.md).
"""

import os as _os
import sys as _sys
from pathlib import Path as _Path

_ROOT = str(_Path(__file__).resolve().parents[1])
if _ROOT not in _os.environ.get("PYTHONPATH", "").split(_os.pathsep):
    _os.environ["PYTHONPATH"] = _os.pathsep.join(filter(None, [_ROOT, _os.environ.get("PYTHONPATH")]))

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
