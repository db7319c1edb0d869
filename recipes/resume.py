"""Continuing a saved run (``--log.resume RUN_ID``): its state found, read and checked against the
options given, before anything is built."""

from __future__ import annotations

from pathlib import Path

from recipes.config import RESUMABLE_CHANGES, Config, ConfigError, LogConfig, flag, flatten, input_error, unflatten
from torchrl_demo.trainers import find_training_state, read_checkpoint

# Options added after runs were saved, with the values those runs ran with: a run saved before an
# option existed is resumed as if it had been given that value.
ADDED_OPTIONS = {
    "train.collector": "sync",
    "train.device": "cpu",
    "train.precision": "float32",
    "ray.workers": 2,
    "ray.address": None,
    "agent.critic_weight_decay": None,
    "agent.critics": 1,
    "agent.critic_layer_norm": False,
    "agent.q_filter_margin": 0.0,
    "agent.q_filter_return": False,
    "agent.target_every": None,
    "agent.attention_query_hidden": (128, 128, 128),
    "agent.attention_hidden": (256, 256, 256, 256, 256),
    "explore.random_eps_end": None,
    "explore.anneal_steps": 0,
    "demo.curriculum": "uniform",
    "demo.curriculum_demos": None,
    "demo.curriculum_step": None,
    "demo.curriculum_window": 3,
    "demo.curriculum_threshold": 0.6,
    "log.verbose": False,
    "log.preset": None,
    "log.keep_state": True,
}


def read_resume_state(cfg: Config) -> dict | None:
    """The saved ``extra`` of ``--log.resume`` (None without it), checked against ``cfg`` before
    anything is built: the state exists and is readable, the options match (:data:`RESUMABLE_CHANGES`
    may differ) and ``--train.epochs`` leaves epochs to run."""
    if not cfg.log.resume:
        return None
    with input_error("log.resume", cfg.log.resume):
        state = find_training_state(Path(cfg.log.out_dir) / cfg.log.resume, with_buffer=cfg.train.collect)
        extra = read_checkpoint(state / "checkpoint.pt")["extra"]
        check_resumable(extra["config"], flatten(cfg))
    if extra["epoch"] >= cfg.train.epochs:
        raise ConfigError(
            f"{flag('log.resume')} {cfg.log.resume}: the run already did {extra['epoch']} epochs; pass "
            f"{flag('train.epochs')} larger than {extra['epoch']} to continue it."
        )
    return extra


def saved_epoch(cfg: Config) -> int:
    """The epoch the state of ``--log.resume`` was saved at (read and checked before anything is built)."""
    return int(read_resume_state(cfg)["epoch"])


def check_resumable(saved: dict, given: dict) -> None:
    saved = {**{k: v for k, v in ADDED_OPTIONS.items() if k in given}, **saved}
    diff = {k: (saved.get(k), given.get(k)) for k in saved.keys() | given.keys() if saved.get(k) != given.get(k)}
    diff = {k: v for k, v in diff.items() if k not in RESUMABLE_CHANGES}
    if diff:
        lines = ", ".join(f"{k}: saved {a!r}, given {b!r}" for k, (a, b) in sorted(diff.items()))
        raise ValueError(f"--log.resume: the options differ from the saved run's ({lines}); pass the same preset and flags.")


def saved_config(args: list[str]) -> Config:
    """The config a run saved with its resumable state, for ``--log.resume RUN_ID`` given without a
    preset (``--log.out-dir`` read from ``args`` too)."""

    def value(name: str, default: str | None = None) -> str | None:
        for i, a in enumerate(args):
            if a == name and i + 1 < len(args):
                return args[i + 1]
            if a.startswith(name + "="):
                return a.split("=", 1)[1]
        return default

    run_id, out_dir = value("--log.resume"), value("--log.out-dir", LogConfig.out_dir)
    with input_error("log.resume", run_id):
        state = find_training_state(Path(out_dir) / run_id, with_buffer=False)
        return saved_run_config(read_checkpoint(state / "checkpoint.pt")["extra"]["config"])


def saved_run_config(saved: dict) -> Config:
    """The :class:`Config` a saved run's flat config describes; an option it lacks has the value the run ran
    with (:data:`ADDED_OPTIONS`), not today's default."""
    return unflatten({**ADDED_OPTIONS, **saved})
