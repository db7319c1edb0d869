"""DDPG + HER with or without demonstrations (Nair et al. 2018) on a Fetch task, tracked in MLflow.

    python -m recipes.train pick-and-place-ours           # the paper's method (collects the demos if missing)
    python -m recipes.train push-her --train.epochs 5     # DDPG+HER; any field can be overridden
    python -m recipes.train push-bc --help                # every option, documented

Presets are TASK-METHOD (recipes/presets.py); the methods differ only by configuration.

Reads top to bottom: build the env, networks, loss, buffers and collector from the config
(recipes/build.py; a resumed run's state from recipes/resume.py), open the MLflow run
(recipes/records.py), then for each epoch: cycles of (collect episodes and write them to the HER
buffer -> learn: gradient steps and one target update), an evaluation, a checkpoint and the epoch's metrics.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
import time
from pathlib import Path

import torch
import tqdm
import tyro

from recipes.build import Components, build, refresh_workers_policy, resolve_precision, shutdown_collector
from recipes.config import Config, ConfigError, flags_without_effect, flatten, given_flags
from recipes.presets import presets
from recipes.records import EpochStats, epoch_metrics, metrics_step, open_run, with_other
from recipes.resume import saved_config, saved_epoch
from torchrl_demo.envs import DEMO_SOURCE_KEY, DEMO_START_KEY, FetchEnv
from torchrl_demo.record import DEFAULT_TRACKING_URI
from torchrl_demo.trainers import (
    evaluate,
    render_episode,
    save_checkpoint,
    save_gif,
    save_policy,
    save_training_state,
    split_episodes,
    update,
    update_normalizers,
)

# the parts of the loop whose seconds are counted (summary["timing"], time/share/*; bench/train_throughput.py)
TIMED = ("simulation", "replay_sampling", "update_math", "target_update", "evaluation")


def main(cfg: Config) -> dict:
    """Trains, logs to MLflow, and returns a summary (final/best success, env steps, run id)."""
    cfg.validate()  # before anything is read or built (build validates again, for direct callers)
    # a resumed run is a new segment of the seed tree: fresh training episodes, never a replay of
    # its first epochs' tasks nor of any evaluation stream
    c = build(cfg, segment=saved_epoch(cfg) if cfg.log.resume else 0)
    try:
        return _train(cfg, c)
    finally:  # on every path (an error, Ctrl-C, SIGTERM through the CLI's handler): no worker outlives the run
        if c.collector is not None:
            shutdown_collector(c.collector)


def _train(cfg: Config, c: Components) -> dict:
    """The training loop of :func:`main` over the built components ``c``."""
    uri = cfg.log.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    saved = c.resumed or {}
    start_epoch, env_steps, updates = saved.get("epoch", 0), saved.get("env_steps", 0), saved.get("updates", 0)
    best = saved.get("best", -1.0)
    tracker = open_run(cfg, c, uri)
    ckpt = tracker.run_dir / "checkpoint.pt"
    video_env = FetchEnv(cfg.env.task, render_mode="rgb_array") if cfg.log.video_every else None
    autocast = {"float32": None, "bfloat16": torch.bfloat16}[resolve_precision(cfg.train.precision, cfg.train.device)]
    timing = dict.fromkeys(TIMED, 0.0)
    # disable=None: tqdm turns itself off where stderr is no terminal
    bar = tqdm.trange(start_epoch, cfg.train.epochs, desc="epoch", disable=None if cfg.log.progress else True)
    batches = iter(c.collector) if c.collector is not None else None
    history: list[dict] = []
    start, steps_at_start, updates_at_start = time.perf_counter(), env_steps, updates
    status = "FAILED"
    try:
        if start_epoch == 0:
            best = _evaluate_start(cfg, c, tracker, ckpt.with_name("best.pt"), timing)
        for epoch in bar:
            t_epoch, stats, terms = time.perf_counter(), EpochStats(), []
            for _ in range(cfg.train.cycles):
                if batches is not None:
                    env_steps += _collect(c, batches, stats, timing)
                terms.append(_learn(cfg, c, autocast, timing, updates))
                updates += cfg.updates_per_cycle()
            ev = _evaluate(cfg, c, timing)
            elapsed = time.perf_counter() - start
            metrics = epoch_metrics(
                ev,
                terms,
                stats,
                timing,
                epoch=epoch,
                env_steps=env_steps,
                updates=updates,
                steps_done=env_steps - steps_at_start,
                updates_done=updates - updates_at_start,
                elapsed=elapsed,
                epoch_seconds=time.perf_counter() - t_epoch,
            )
            if cfg.explore.random_eps_end is not None:  # where the annealing is (the next cycle's probability)
                metrics["train/random_eps"] = c.explore_policy.module[1].random_eps
            if c.curriculum is not None:
                schedule = c.curriculum.stats()
                metrics.update({"train/curriculum_remaining": schedule["remaining"], "train/curriculum_done": schedule["done"]})
            history.append(metrics)
            improved, best = ev["success_rate"] > best, max(best, ev["success_rate"])
            stop = cfg.train.target_success is not None and ev["success_rate"] >= cfg.train.target_success
            last = stop or epoch + 1 == cfg.train.epochs
            extra = _extra(cfg, epoch, env_steps, updates, best)
            _save(cfg, c, tracker, ckpt, extra, metrics, improved=improved, last=last)  # state first, then metrics
            tracker.log_metrics(metrics, step=metrics_step(cfg, env_steps, updates))
            if video_env is not None and ((epoch + 1) % cfg.log.video_every == 0 or last):
                gif = save_gif(
                    render_episode(video_env, c.policy, cfg.env.max_episode_steps),
                    tracker.run_dir / "videos" / f"epoch_{epoch + 1:04d}.gif",
                )
                tracker.log_artifact(gif, "videos")
            bar.set_postfix(success=f"{ev['success_rate']:.2f}", steps=env_steps, sps=f"{metrics['time/steps_per_second']:.0f}")
            if stop:
                break
        loop_seconds = time.perf_counter() - start  # the training loop, without the collector's shutdown
        status = "FINISHED"
    finally:
        c.eval_env.close()
        if video_env is not None:
            video_env.close()
        if status == "FINISHED" and not cfg.log.keep_state:
            shutil.rmtree(tracker.run_dir / "state", ignore_errors=True)
        tracker.end(status)  # the learning curve is MLflow's own chart of eval/success_rate
    return {
        "run_id": tracker.run_id,
        "mlflow_run_id": tracker.mlflow_run_id,  # the same as run_id unless the store was unreachable at the start
        "tracking_uri": uri,
        "tracking_online": tracker.online,
        "final_success": history[-1]["eval/success_rate"],
        "best_success": best,
        "env_steps": env_steps,
        "updates": updates,
        "epochs": len(history),
        "wall_seconds": loop_seconds,
        "timing": {**with_other(timing, loop_seconds), "wall": loop_seconds},
        "history": history,
    }


def _collect(c: Components, batches, stats: EpochStats, timing: dict) -> int:
    """One cycle's whole episodes with the exploring policy (async: collected by the worker during the last
    cycle's updates; this is the wait for the rest), written to the HER buffer; the normalisers then take
    HER-relabelled samples of them. Returns the env steps collected."""
    t = time.perf_counter()
    batch = next(batches)
    timing["simulation"] += time.perf_counter() - t
    if c.curriculum is not None:  # the same outcomes, in the same order, as the env's copy saw
        c.curriculum.record_batch(batch)
    episodes = split_episodes(batch)
    stats.add(episodes)
    # DemoStateReset's marks are not parts of the transitions: neither they nor their ("next", ...) copies are stored
    marks = [k for k in (DEMO_START_KEY, DEMO_SOURCE_KEY) if k in episodes.keys()]
    episodes = episodes.exclude(*marks, *(("next", k) for k in marks))
    c.buffer.extend(episodes)
    update_normalizers(c.loss.actor, c.sampler, episodes)
    c.explore_policy.module[1].step(episodes.shape[0])  # an annealed random-action probability follows the env steps
    return episodes.shape[0]


def _learn(cfg: Config, c: Components, autocast, timing: dict, updates: int) -> dict:
    """train.updates_per_step x the cycle's env steps gradient steps on relabelled batches (+ N_D demo rows),
    with a target update every agent.target_every of the run's gradient steps (``updates`` before this
    cycle); the sync collector's workers then get the new weights (async: the collector sends them itself
    when it hands over the next batch, see recipes.build.make_collector; a learner off the CPU first copies
    them into the workers' CPU policy)."""
    terms = update(
        c.loss,
        c.optim,
        c.learn_from,
        cfg.updates_per_cycle(),
        target_every=cfg.agent.target_every,
        updates_before=updates,
        device=cfg.train.device,
        autocast=autocast,
        timing=timing,
    )
    refresh_workers_policy(c)  # a learner off the CPU: its state into the workers' CPU copy, before they get it
    if c.collector is not None and cfg.train.collector != "async":
        c.collector.update_policy_weights_()
    return terms


def _evaluate(cfg: Config, c: Components, timing: dict) -> dict:
    """The deterministic policy on ``eval.n_test_rollouts`` fresh episodes of the evaluation env."""
    t = time.perf_counter()
    ev = evaluate(c.eval_env, c.policy, cfg.eval.n_test_rollouts, cfg.env.max_episode_steps, reward_fn=c.sampler.reward_fn)
    timing["evaluation"] += time.perf_counter() - t
    return ev


def _evaluate_start(cfg: Config, c: Components, tracker, best_file: Path, timing: dict) -> float:
    """Evaluates the starting policy before any training, logs it at step 0 and saves it as ``best.pt``
    (an epoch replaces it only by beating it): the paper's best-of-run includes the policy a run starts
    from, so BC+HER's best is at least its BC policy. Returns its success rate."""
    ev = _evaluate(cfg, c, timing)
    save_checkpoint(best_file, loss=c.loss, optim=c.optim, extra=_extra(cfg, -1, 0, 0, ev["success_rate"]))
    save_policy(best_file.with_name("best_policy.pt"), c.policy)
    for file in (best_file, best_file.with_name("best_policy.pt")):
        tracker.log_artifact(file, "checkpoints")
    tracker.log_metrics(
        {
            "eval/success_rate": ev["success_rate"],
            "eval/return": ev["return"],
            "eval/episodes": ev["episodes"],
            "train/env_steps": 0,
            "train/updates": 0,
            **({"eval/blocks_at_goal": ev["blocks_at_goal"]} if "blocks_at_goal" in ev else {}),
        },
        step=0,
    )
    return ev["success_rate"]


def _save(cfg: Config, c: Components, tracker, ckpt: Path, extra: dict, metrics: dict, *, improved: bool, last: bool) -> None:
    """The epoch's checkpoint and its one-file policy (``policy.pt``: actor and normalisers,
    ``torchrl_demo.trainers.load_policy``), and ``best.pt`` / ``best_policy.pt`` when it improved, each logged
    as written so a killed run's policy can be browsed; every ``train.state_every`` epochs and at the end the
    resumable state (with the buffer and the epoch's metrics: a resumed run logs each epoch exactly once)."""
    if c.curriculum is not None:
        extra["curriculum"] = c.curriculum.state_dict()
    files = [ckpt, ckpt.with_name("policy.pt")]
    if improved:
        files += [ckpt.with_name("best.pt"), ckpt.with_name("best_policy.pt")]
    for checkpoint, policy in zip(files[::2], files[1::2]):
        save_checkpoint(checkpoint, loss=c.loss, optim=c.optim, extra=extra)
        save_policy(policy, c.policy)
    for file in files:
        tracker.log_artifact(file, "checkpoints")
    if cfg.train.state_every and ((extra["epoch"]) % cfg.train.state_every == 0 or last):
        save_training_state(
            tracker.run_dir,
            loss=c.loss,
            optim=c.optim,
            buffer=c.buffer if cfg.train.collect else None,
            extra={**extra, "metrics": metrics},
        )


def _extra(cfg: Config, epoch: int, env_steps: int, updates: int, best: float) -> dict:
    return {"epoch": epoch + 1, "env_steps": env_steps, "updates": updates, "best": best, "config": flatten(cfg)}


def cli(args: list[str] | None = None) -> Config:
    """The config of a preset and flags (``args``, default ``sys.argv[1:]``), validated: a bad value
    exits with status 2 and a message naming its flag and what it allows, before anything is built."""
    args = list(sys.argv[1:] if args is None else args)
    table = presets()
    try:
        if args and args[0] in table:
            cfg = tyro.extras.overridable_config_cli(table, args=args, description=__doc__, prog=PROG)
            cfg.log.preset = args[0]
        elif "--log.resume" in args and not any(a in ("-h", "--help") for a in args):
            # `--log.resume RUN_ID [flags]` alone: the saved run's options, with these flags on top
            cfg = tyro.cli(Config, default=saved_config(args), args=args, description=__doc__, prog=PROG)
        else:
            cfg = tyro.extras.overridable_config_cli(table, args=args, description=__doc__, prog=PROG)
        cfg.validate()
        unused = flags_without_effect(cfg, given_flags(args))
        if unused:
            raise ConfigError("flags without effect", problems=unused)
    except ConfigError as err:
        exit_with(err)
    return cfg


PROG = "python -m recipes.train"


def exit_with(err: ConfigError) -> None:
    """The CLI's answer to a bad input: one ``recipes.train: error: ...`` line per bad value on stderr,
    exit status 2."""
    for problem in err.problems:
        print(f"recipes.train: error: {problem}", file=sys.stderr)
    raise SystemExit(2) from None


def _exit_on_sigterm() -> None:
    """SIGTERM raises SystemExit in the main thread, so the ``finally`` blocks shut the collector's
    workers down and end the MLflow run as on Ctrl-C (Python's default would end the process at once,
    leaving its worker processes behind)."""
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))


if __name__ == "__main__":
    cfg = cli()
    _exit_on_sigterm()
    try:
        summary = main(cfg)
    except ConfigError as err:  # an input checked before any worker or MLflow run exists
        exit_with(err)
    uri = summary["tracking_uri"]
    print(
        f"run {summary['run_id']}: final eval/success_rate={summary['final_success']:.3f} "
        f"(best {summary['best_success']:.3f}) after {summary['env_steps']} env steps, "
        f"{summary['updates']} updates, {summary['wall_seconds']:.0f} s"
    )
    store = uri[len("sqlite:///") :] if uri.startswith("sqlite:///") else None
    if store is not None:
        mlflow_bin = os.path.join(os.path.dirname(sys.executable), "mlflow")
        print(f"Browse it: {mlflow_bin} ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000")
