"""DDPG + HER with or without demonstrations (Nair et al. 2018) on a Fetch task, tracked in MLflow.

    python -m recipes.train pick-and-place-ours           # the paper's method (collects the demos if missing)
    python -m recipes.train push-her --train.epochs 5     # DDPG+HER; any field can be overridden
    python -m recipes.train push-bc --help                # every option, documented

Presets are TASK-METHOD (recipes/presets.py); the methods differ only by configuration.

Reads top to bottom: build the env, networks, loss, buffer and collector from the config
(recipes/build.py), then for each epoch: cycles of (collect episodes -> write them to the HER buffer -> update the
normalisers -> gradient steps -> target update), an evaluation, a checkpoint and MLflow metrics.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import torch
import tqdm
import tyro

from recipes.build import (  # noqa: F401  (re-exported: the recipe's building blocks, used by tests and tools)
    ADDED_OPTIONS,
    Components,
    _check_resumable,
    _saved_epoch,
    actor_kind,
    build,
    flush_denormals,
    has_fast_bfloat16,
    input_error,
    make_collector,
    make_networks,
    resolve_precision,
    shutdown_collector,
)
from recipes.config import RESUMABLE_CHANGES, Config, ConfigError, LogConfig, flatten, unflatten
from recipes.presets import presets
from recipes.records import _user, demo_set_digest, variant
from torchrl_demo.envs import DEMO_SOURCE_KEY, DEMO_START_KEY, FetchEnv
from torchrl_demo.record import DEFAULT_TRACKING_URI, MLflowLogger, git_commit
from torchrl_demo.trainers import (  # noqa: F401  (read_checkpoint re-exported)
    evaluate,
    final_step_success,
    find_training_state,
    read_checkpoint,
    render_episode,
    save_checkpoint,
    save_gif,
    save_training_state,
    split_episodes,
    update,
    update_normalizers,
)


def _evaluate_start(cfg: Config, c: Components, tracker: MLflowLogger, best_file: Path, timing: dict) -> float:
    """Evaluates the starting policy before any training, logs it at step 0 and saves it as ``best.pt``
    (an epoch replaces it only by beating it): the paper's best-of-run includes the policy a run starts
    from, so BC+HER's best is at least its BC policy. Returns its success rate."""
    t = time.perf_counter()
    ev = evaluate(c.eval_env, c.policy, cfg.eval.n_test_rollouts, cfg.env.max_episode_steps, reward_fn=c.sampler.reward_fn)
    timing["evaluation"] += time.perf_counter() - t
    save_checkpoint(best_file, loss=c.loss, optim=c.optim, extra=_extra(cfg, -1, 0, 0, ev["success_rate"]))
    tracker.log_artifact(best_file, "checkpoints")
    tracker.log_metrics({"eval/success_rate": ev["success_rate"], "eval/return": ev["return"],
                         "eval/episodes": ev["episodes"], "train/env_steps": 0, "train/updates": 0,
                         **({"eval/blocks_at_goal": ev["blocks_at_goal"]} if "blocks_at_goal" in ev else {})}, step=0)
    return ev["success_rate"]


def episode_outcomes(episodes) -> list[tuple[bool, bool]]:
    """``[(started from a demo state, succeeded at its last step), ...]`` per episode of flat ``episodes``
    (whole consecutive episodes, as :func:`split_episodes` gives them, with DemoStateReset's marks)."""
    done = episodes.get(("next", "done")).reshape(-1)
    ends = done.nonzero().reshape(-1)
    starts = torch.cat([ends.new_zeros(1), ends[:-1] + 1])
    from_demo = episodes.get(DEMO_START_KEY).reshape(-1)[starts]
    success = episodes.get(("next", "is_success")).reshape(-1)[ends]
    return list(zip(from_demo.tolist(), success.bool().tolist()))


def _step(cfg: Config, env_steps: int, updates: int) -> int:
    """The MLflow step of an epoch's metrics: env steps, or updates for offline (bc) runs."""
    return env_steps if cfg.train.collect else updates


def _with_other(timing: dict[str, float], wall: float) -> dict[str, float]:
    """``timing`` and ``"other"``: the wall time of the loop in none of its parts (writing to the buffer,
    normaliser updates, checkpoints, logging, Python)."""
    return {**timing, "other": wall - sum(timing.values())}


def _extra(cfg: Config, epoch: int, env_steps: int, updates: int, best: float) -> dict:
    return {"epoch": epoch + 1, "env_steps": env_steps, "updates": updates, "best": best, "config": flatten(cfg)}


def main(cfg: Config) -> dict:
    """Trains, logs to MLflow, and returns a summary (final/best success, env steps, run id)."""
    cfg.validate()  # before anything is read or built (build validates again, for direct callers)
    # a resumed run is a new segment of the seed tree: fresh training episodes, never a replay of
    # its first epochs' tasks nor of any evaluation stream
    segment = _saved_epoch(cfg) if cfg.log.resume else 0
    c = build(cfg, segment=segment)
    try:
        return _train(cfg, c)
    finally:  # on every path (an error, Ctrl-C, SIGTERM through the CLI's handler): no worker outlives the run
        if c.collector is not None:
            shutdown_collector(c.collector)


def _train(cfg: Config, c: Components) -> dict:
    """The training loop of :func:`main` over the built components ``c``."""
    uri = cfg.log.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    T = cfg.env.max_episode_steps
    n_updates = cfg.updates_per_cycle()  # train.updates_per_step x the env steps of a cycle
    history: list[dict] = []
    env_steps = updates = start_epoch = 0
    best = -1.0
    pending_metrics = None
    if c.resumed is not None:  # build() loaded it (and checked its options)
        extra = c.resumed
        start_epoch, env_steps, updates, best = extra["epoch"], extra["env_steps"], extra["updates"], extra["best"]
        pending_metrics = extra.get("metrics")
    tracker = MLflowLogger(  # a TorchRL Logger: the run directory first, then MLflow (torchrl_demo/record/mlflow.py)
        cfg.log.experiment or cfg.env.task,
        uri,
        log_dir=cfg.log.out_dir,
        # repeats of one preset and seed get names of their own: the start time tells them apart
        run_name=cfg.log.run_name or f"{cfg.log.preset or cfg.log.method}-s{cfg.train.seed}-{time.strftime('%m%d-%H%M%S')}",
        run_id=cfg.log.resume,
        sync_command="python -m recipes.sync {run_dir}",  # named in its warnings when offline
    )
    precision = resolve_precision(cfg.train.precision, cfg.train.device)  # what "auto" means on this machine
    commit = git_commit()
    # the options a resumption may change, as they are now: params are immutable in MLflow, tags are
    # not, so a search on current/train.epochs finds a run resumed to more epochs
    tracker.set_tags({f"current/{k}": v for k, v in flatten(cfg).items() if k in RESUMABLE_CHANGES and k != "log.resume"})
    if not cfg.log.resume:
        tags = {"method": cfg.log.method, "preset": cfg.log.preset or "custom", "variant": variant(cfg),
                "task": cfg.env.task,
                "seed": cfg.train.seed, "git_commit": commit, "precision": precision,
                # MLflow's own context tags: the UI's Source, Version and User columns
                "mlflow.source.name": "python -m recipes.train", "mlflow.source.type": "LOCAL",
                "mlflow.source.git.commit": commit.removesuffix("+dirty"), "mlflow.user": _user()}
        if cfg.log.group:
            tags["group"] = cfg.log.group
        if c.demo_metadata is not None:
            tags.update(demo_set=cfg.demo.path, demo_success_rate=c.demo_metadata["success_rate"],
                        demo_episodes=c.demo_metadata["num_episodes"], demo_task=c.demo_metadata["task"],
                        demo_sha256=demo_set_digest(cfg.demo.path))
        tracker.set_tags(tags)
        tracker.log_hparams(flatten(cfg))
        if c.demo_metadata is not None:
            tracker.log_artifact(Path(cfg.demo.path) / "metadata.json", "demos")
            tracker.log_dataset(Path(cfg.demo.path).name, digest=tags["demo_sha256"], source=str(cfg.demo.path),
                                profile={"task": c.demo_metadata["task"], "episodes": c.demo_metadata["num_episodes"],
                                         "success_rate": c.demo_metadata["success_rate"]})
        config_file = tracker.run_dir / "config.json"
        config_file.write_text(json.dumps(flatten(cfg), indent=1, default=str) + "\n")
        tracker.log_artifact(config_file, "config")
    else:
        # params are set once per run: the options a resumption may change are tags resume/<n>/<option>
        saved, given = extra["config"], flatten(cfg)
        changed = {
            k: (saved.get(k), given.get(k))
            for k in RESUMABLE_CHANGES
            if k != "log.resume" and saved.get(k) != given.get(k)
        }
        tracker.log_resume(changed, epoch=start_epoch)
        if pending_metrics is not None:
            # killed after saving its state but before logging that epoch: log it now (the tracker logs
            # each (key, step) once, so a row that did reach it is not duplicated)
            tracker.log_metrics(pending_metrics, step=_step(cfg, env_steps, updates))
    run_dir = tracker.run_dir
    ckpt = run_dir / "checkpoint.pt"
    video_env = FetchEnv(cfg.env.task, render_mode="rgb_array") if cfg.log.video_every else None
    start = time.perf_counter()
    steps_at_start, updates_at_start = env_steps, updates
    # seconds of the training loop per part (summary["timing"], time/share/* metrics; bench/train_throughput.py)
    timing = dict.fromkeys(("simulation", "replay_sampling", "update_math", "target_update", "evaluation"), 0.0)
    autocast = {"float32": None, "bfloat16": torch.bfloat16}[precision]
    # disable=None: tqdm turns itself off where stderr is no terminal
    bar = tqdm.trange(start_epoch, cfg.train.epochs, desc="epoch", disable=None if cfg.log.progress else True)
    batches = iter(c.collector) if c.collector is not None else None
    # offline (bc): the demo buffer is the only data, with its own rows as the whole batch
    learn_from, agent_rows, demo_rows = (
        (c.buffer, cfg.train.batch_size, c.demos) if batches is not None else (c.demos, cfg.demo.batch_size, None)
    )
    status = "FAILED"
    try:
        if start_epoch == 0:
            best = _evaluate_start(cfg, c, tracker, ckpt.with_name("best.pt"), timing)
        for epoch in bar:
            t_epoch = time.perf_counter()
            train_success, terms = [], []
            demo_starts = episode_starts = 0  # DemoStateReset marks its episodes' first steps (any collector)
            success_by_start = {True: [], False: []}  # final-step success of episodes from a demo state / the rest
            for _ in range(cfg.train.cycles):
                if batches is not None:
                    # collect: num_envs * episodes_per_env whole episodes with the exploring policy (async: the
                    # worker collected them during the last cycle's updates; this is the wait for the rest)
                    t_sim = time.perf_counter()
                    batch = next(batches)
                    timing["simulation"] += time.perf_counter() - t_sim
                    if c.curriculum is not None:  # the same outcomes, in the same order, as the env's copy saw
                        c.curriculum.record_batch(batch)
                    episodes = split_episodes(batch)
                    env_steps += episodes.shape[0]
                    train_success.append(final_step_success(episodes))
                    if DEMO_START_KEY in episodes.keys():
                        demo_starts += int(episodes.get(DEMO_START_KEY).sum())
                        episode_starts += int(episodes.get(("next", "done")).sum())
                        for from_demo, ok in episode_outcomes(episodes):
                            success_by_start[from_demo].append(ok)
                        # marks, not parts of the transitions: neither they nor their ("next", ...) copies are stored
                        marks = [k for k in (DEMO_START_KEY, DEMO_SOURCE_KEY) if k in episodes.keys()]
                        episodes = episodes.exclude(*marks, *(("next", k) for k in marks))
                    # write, then refresh the normalisers from HER-relabelled samples of the new episodes
                    c.buffer.extend(episodes)
                    update_normalizers(c.loss.actor, c.sampler, episodes)
                # learn: n gradient steps on relabelled batches (+ N_D demo rows), then one target update
                terms.append(
                    update(
                        c.loss, c.optim, learn_from, n_updates, demo_buffer=demo_rows,
                        batch_size=agent_rows, demo_batch_size=cfg.demo.batch_size,
                        device=cfg.train.device, autocast=autocast, timing=timing,
                    )
                )
                updates += n_updates
                if c.collector is not None and cfg.train.collector != "async":
                    # (async: the collector sends them itself when it hands over the next batch, see make_collector)
                    c.collector.update_policy_weights_()
            t_eval = time.perf_counter()
            ev = evaluate(c.eval_env, c.policy, cfg.eval.n_test_rollouts, T, reward_fn=c.sampler.reward_fn)
            timing["evaluation"] += time.perf_counter() - t_eval
            elapsed = time.perf_counter() - start
            metrics = {
                "eval/success_rate": ev["success_rate"],
                "eval/return": ev["return"],
                "eval/episodes": ev["episodes"],
                **({"eval/blocks_at_goal": ev["blocks_at_goal"]} if "blocks_at_goal" in ev else {}),
                "train/env_steps": env_steps,
                "train/updates": updates,
                "train/epoch": epoch + 1,
                "time/steps_per_second": (env_steps - steps_at_start) / elapsed,
                "time/updates_per_second": (updates - updates_at_start) / elapsed,
                "time/epoch_seconds": time.perf_counter() - t_epoch,
                "time/elapsed_seconds": elapsed,
                **{f"time/share/{k}": v / elapsed for k, v in _with_other(timing, elapsed).items()},
            }
            for key in terms[0]:
                mean = sum(t[key] for t in terms) / len(terms)
                name = f"loss/{key[5:]}" if key.startswith("loss_") else f"train/{key}"
                metrics[name] = mean
            if train_success:
                metrics["train/success_rate"] = sum(train_success) / len(train_success)
            if episode_starts:
                metrics["train/demo_reset_fraction"] = demo_starts / episode_starts
                for from_demo, name in ((True, "demo_start"), (False, "env_start")):
                    if success_by_start[from_demo]:
                        outcomes = success_by_start[from_demo]
                        metrics[f"train/success_rate_{name}"] = sum(outcomes) / len(outcomes)
            if c.curriculum is not None:
                stats = c.curriculum.stats()
                metrics["train/curriculum_remaining"] = stats["remaining"]
                metrics["train/curriculum_done"] = stats["done"]
            history.append(metrics)
            improved = ev["success_rate"] > best
            best = max(best, ev["success_rate"])
            extra = _extra(cfg, epoch, env_steps, updates, best)
            if c.curriculum is not None:
                extra["curriculum"] = c.curriculum.state_dict()
            save_checkpoint(ckpt, loss=c.loss, optim=c.optim, extra=extra)
            tracker.log_artifact(ckpt, "checkpoints")  # as written: a killed run's policy can be browsed
            if improved:
                save_checkpoint(ckpt.with_name("best.pt"), loss=c.loss, optim=c.optim, extra=extra)
                tracker.log_artifact(ckpt.with_name("best.pt"), "checkpoints")
            stop = cfg.train.target_success is not None and ev["success_rate"] >= cfg.train.target_success
            last = stop or epoch + 1 == cfg.train.epochs
            # state first, then metrics: a resumed run logs each epoch exactly once
            if cfg.train.state_every and ((epoch + 1) % cfg.train.state_every == 0 or last):
                save_training_state(
                    run_dir, loss=c.loss, optim=c.optim, buffer=c.buffer if cfg.train.collect else None,
                    extra={**extra, "metrics": metrics},
                )
            tracker.log_metrics(metrics, step=_step(cfg, env_steps, updates))
            if video_env is not None and ((epoch + 1) % cfg.log.video_every == 0 or last):
                gif = run_dir / "videos" / f"epoch_{epoch + 1:04d}.gif"
                save_gif(render_episode(video_env, c.policy, T), gif)
                tracker.log_artifact(gif, "videos")
            bar.set_postfix(
                success=f"{ev['success_rate']:.2f}", steps=env_steps, sps=f"{metrics['time/steps_per_second']:.0f}"
            )
            if stop:
                break
        loop_seconds = time.perf_counter() - start  # the training loop, without the collector's shutdown below
        status = "FINISHED"
    finally:
        c.eval_env.close()
        if video_env is not None:
            video_env.close()
        if status == "FINISHED" and not cfg.log.keep_state:
            import shutil

            shutil.rmtree(run_dir / "state", ignore_errors=True)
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
        "timing": {**_with_other(timing, loop_seconds), "wall": loop_seconds},
        "history": history,
    }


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
    except ConfigError as err:
        exit_with(err)
    return cfg


PROG = "python -m recipes.train"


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
        return unflatten(read_checkpoint(state / "checkpoint.pt")["extra"]["config"])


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
    import signal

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
    store = uri[len("sqlite:///"):] if uri.startswith("sqlite:///") else None
    if store is not None:
        mlflow_bin = os.path.join(os.path.dirname(sys.executable), "mlflow")
        print(f"Browse it: {mlflow_bin} ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000")
