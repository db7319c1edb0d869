"""What a training run records: its MLflow run (tags, params, config, demo set, resumptions), its
per-epoch metrics, the variant the report groups it by, the demo set's content digest."""

from __future__ import annotations

import getpass
import hashlib
import json
import time
from pathlib import Path

import torch

from recipes.build import resolve_precision
from recipes.config import RESUMABLE_CHANGES, Config, flag, flatten
from recipes.presets import presets
from torchrl_demo.envs import DEMO_START_KEY
from torchrl_demo.record import MLflowLogger, git_commit
from torchrl_demo.trainers import final_step_success

# Options that say where, how long or how visibly a run goes, not what it learns: they do not make a
# variant (seeds are the repeats of one variant).
NOT_THE_METHOD = (
    *RESUMABLE_CHANGES,
    "train.seed",
    "train.threads",
    "train.precision",
    "log.tracking_uri",
    "log.experiment",
    "log.run_name",
    "log.method",
    "log.group",
    "log.out_dir",
    "log.preset",
    "eval.num_envs",
    "env.parallel",
    "demo.collect_missing",
)


def variant(cfg: Config) -> str:
    """What a run ran, as the report groups it: its preset (or its method tag without one) and each
    option, outside :data:`NOT_THE_METHOD`, that differs from that preset, as a flag, e.g.
    ``push-ours --agent.critics 2``. Runs of one variant differ by seed only."""
    table = presets()
    base = table[cfg.log.preset][1] if cfg.log.preset in table else None
    name = cfg.log.preset if base is not None else cfg.log.method
    if base is None:
        return name
    ref, given = flatten(base), flatten(cfg)
    changed = [f"{flag(k)} {_flag_value(given[k])}" for k in sorted(given) if k not in NOT_THE_METHOD and given[k] != ref.get(k)]
    return " ".join([name, *changed])


def _flag_value(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no user name in this container
        return "unknown"


def demo_set_digest(path: str | Path) -> str:
    """sha256 over a demo set's files (names and contents, in sorted order): two sets at one path with
    other contents get other digests."""
    digest = hashlib.sha256()
    root = Path(path)
    for file in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(file.relative_to(root)).encode())
        with file.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()


def open_run(cfg: Config, c, uri: str) -> MLflowLogger:
    """The run's MLflow logger (the run directory first, then MLflow): for a new run its tags, params,
    config file and demo set; for ``--log.resume`` the options it changed (tags ``resume/<n>/<option>``)
    and the metrics of an epoch saved but not logged before it was killed. ``c``: the built components."""
    tracker = MLflowLogger(
        cfg.log.experiment or cfg.env.task,
        uri,
        log_dir=cfg.log.out_dir,
        # repeats of one preset and seed get names of their own: the start time tells them apart
        run_name=cfg.log.run_name or f"{cfg.log.preset or cfg.log.method}-s{cfg.train.seed}-{time.strftime('%m%d-%H%M%S')}",
        run_id=cfg.log.resume,
        sync_command="python -m recipes.sync {run_dir}",  # named in its warnings when offline
    )
    # the options a resumption may change, as they are now: params are immutable in MLflow, tags are
    # not, so a search on current/train.epochs finds a run resumed to more epochs
    tracker.set_tags({f"current/{k}": v for k, v in flatten(cfg).items() if k in RESUMABLE_CHANGES and k != "log.resume"})
    if cfg.log.resume:
        saved, given = c.resumed["config"], flatten(cfg)
        changed = {
            k: (saved.get(k), given.get(k)) for k in RESUMABLE_CHANGES if k != "log.resume" and saved.get(k) != given.get(k)
        }
        tracker.log_resume(changed, epoch=c.resumed["epoch"])
        if c.resumed.get("metrics") is not None:
            # killed after saving its state but before logging that epoch: log it now (the logger logs
            # each (key, step) once, so a row that did reach it is not duplicated)
            tracker.log_metrics(c.resumed["metrics"], step=metrics_step(cfg, c.resumed["env_steps"], c.resumed["updates"]))
        return tracker
    commit = git_commit()
    tags = {
        "method": cfg.log.method,
        "preset": cfg.log.preset or "custom",
        "variant": variant(cfg),
        "task": cfg.env.task,
        "seed": cfg.train.seed,
        "git_commit": commit,
        "precision": resolve_precision(cfg.train.precision, cfg.train.device),
        # MLflow's own context tags: the UI's Source, Version and User columns
        "mlflow.source.name": "python -m recipes.train",
        "mlflow.source.type": "LOCAL",
        "mlflow.source.git.commit": commit.removesuffix("+dirty"),
        "mlflow.user": _user(),
    }
    if cfg.log.group:
        tags["group"] = cfg.log.group
    meta = c.demo_metadata
    if meta is not None:
        tags.update(
            demo_set=cfg.demo.path,
            demo_success_rate=meta["success_rate"],
            demo_episodes=meta["num_episodes"],
            demo_task=meta["task"],
            demo_sha256=demo_set_digest(cfg.demo.path),
        )
    tracker.set_tags(tags)
    tracker.log_hparams(flatten(cfg))
    if meta is not None:
        tracker.log_artifact(Path(cfg.demo.path) / "metadata.json", "demos")
        tracker.log_dataset(
            Path(cfg.demo.path).name,
            digest=tags["demo_sha256"],
            source=str(cfg.demo.path),
            profile={"task": meta["task"], "episodes": meta["num_episodes"], "success_rate": meta["success_rate"]},
        )
    config_file = tracker.run_dir / "config.json"
    config_file.write_text(json.dumps(flatten(cfg), indent=1, default=str) + "\n")
    tracker.log_artifact(config_file, "config")
    return tracker


def metrics_step(cfg: Config, env_steps: int, updates: int) -> int:
    """The MLflow step of an epoch's metrics: env steps, or updates for offline (bc) runs."""
    return env_steps if cfg.train.collect else updates


class EpochStats:
    """What an epoch's training episodes did: final-step success per cycle, and per start (from a
    demonstration state or the env's own reset: DemoStateReset marks the first steps of its episodes,
    wherever the env ran)."""

    def __init__(self):
        self.success: list[float] = []
        self.by_start: dict[bool, list[bool]] = {True: [], False: []}

    def add(self, episodes) -> None:
        """Counts flat whole ``episodes`` (one cycle's, as :func:`~torchrl_demo.trainers.split_episodes` gives them)."""
        self.success.append(final_step_success(episodes))
        if DEMO_START_KEY in episodes.keys():
            done = episodes.get(("next", "done")).reshape(-1)
            ends = done.nonzero().reshape(-1)
            starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
            from_demo = episodes.get(DEMO_START_KEY).reshape(-1)[starts]
            ok = episodes.get(("next", "is_success")).reshape(-1)[ends].bool()
            for d, s in zip(from_demo.tolist(), ok.tolist()):
                self.by_start[d].append(s)

    def metrics(self) -> dict[str, float]:
        out = {"train/success_rate": sum(self.success) / len(self.success)} if self.success else {}
        starts = len(self.by_start[True]) + len(self.by_start[False])
        if starts:
            out["train/demo_reset_fraction"] = len(self.by_start[True]) / starts
            for from_demo, name in ((True, "demo_start"), (False, "env_start")):
                if self.by_start[from_demo]:
                    out[f"train/success_rate_{name}"] = sum(self.by_start[from_demo]) / len(self.by_start[from_demo])
        return out


def epoch_metrics(
    ev: dict,
    terms: list[dict],
    stats: EpochStats,
    timing: dict[str, float],
    *,
    epoch: int,
    env_steps: int,
    updates: int,
    steps_done: int,
    updates_done: int,
    elapsed: float,
    epoch_seconds: float,
) -> dict:
    """An epoch's metrics: ``eval/`` (the evaluation ``ev``), ``loss/`` and ``train/`` (the mean of each
    term of the cycles' updates ``terms``, the training episodes' ``stats``), ``time/`` (rates over the
    ``steps_done`` env steps and ``updates_done`` updates of this process's ``elapsed`` seconds; the
    share of each part of the loop in ``timing``)."""
    metrics = {
        "eval/success_rate": ev["success_rate"],
        "eval/return": ev["return"],
        "eval/episodes": ev["episodes"],
        **({"eval/blocks_at_goal": ev["blocks_at_goal"]} if "blocks_at_goal" in ev else {}),
        "train/env_steps": env_steps,
        "train/updates": updates,
        "train/epoch": epoch + 1,
        "time/steps_per_second": steps_done / elapsed,
        "time/updates_per_second": updates_done / elapsed,
        "time/epoch_seconds": epoch_seconds,
        "time/elapsed_seconds": elapsed,
        **{f"time/share/{k}": v / elapsed for k, v in with_other(timing, elapsed).items()},
    }
    for key in terms[0]:
        name = f"loss/{key[5:]}" if key.startswith("loss_") else f"train/{key}"
        metrics[name] = sum(t[key] for t in terms) / len(terms)
    return {**metrics, **stats.metrics()}


def with_other(timing: dict[str, float], wall: float) -> dict[str, float]:
    """``timing`` and ``"other"``: the wall time of the loop in none of its parts (writing to the buffer,
    normaliser updates, checkpoints, logging, Python)."""
    return {**timing, "other": wall - sum(timing.values())}
