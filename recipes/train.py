"""DDPG + HER with or without demonstrations (Nair et al. 2018) on a Fetch task, tracked in MLflow.

    python -m recipes.train pick-and-place-ours           # the paper's method (collects the demos if missing)
    python -m recipes.train push-her --train.epochs 5     # DDPG+HER; any field can be overridden
    python -m recipes.train push-bc --help                # every option, documented

Presets are TASK-METHOD (recipes/presets.py); the methods differ only by configuration.

Reads top to bottom: build the env, networks, loss, buffer and collector from the config, then
for each epoch: cycles of (collect episodes -> write them to the HER buffer -> update the
normalisers -> gradient steps -> target update), an evaluation, a checkpoint and MLflow metrics.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tqdm
import tyro
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase

import envs  # noqa: F401  (registers the stacking tasks FetchStack{N}[Step]-v0)
from recipes.config import RESUMABLE_CHANGES, Config, ConfigError, LogConfig, flag, flatten, unflatten
from recipes.presets import presets
from recipes.tracking import DEFAULT_TRACKING_URI, Tracker, git_commit
from torchrl_demo.data import HERSampler, PackedTensorStorage
from torchrl_demo.data.demos import load_demo_set, make_demo_buffer
from torchrl_demo.envs import (
    DEMO_SOURCE_KEY,
    DEMO_START_KEY,
    STACK_TASKS,
    DemoStateReset,
    FetchEnv,
    ReverseCurriculum,
    fetch_reward_fn,
    make_fetch_env,
    parse_stack_task,
)
from torchrl_demo.envs.fetch import _stack_spec, register_fetch_envs
from torchrl_demo.envs.stack_layout import same_world
from torchrl_demo.modules import GoalExploration, make_actor_critic
from torchrl_demo.objectives import GoalDDPGLoss, value_bounds
from torchrl_demo.trainers import (
    DDPGOptimizers,
    SeedTree,
    evaluate,
    final_step_success,
    find_training_state,
    load_actor,
    load_training_state,
    read_checkpoint,
    render_episode,
    save_checkpoint,
    save_gif,
    save_training_state,
    split_episodes,
    update,
    update_normalizers,
)


@dataclass
class Components:
    env: EnvBase
    eval_env: EnvBase
    policy: TensorDictModule
    explore_policy: TensorDictSequential
    loss: GoalDDPGLoss
    optim: DDPGOptimizers
    sampler: HERSampler
    buffer: TensorDictReplayBuffer
    collector: Collector | None
    demos: TensorDictReplayBuffer | None = None
    demo_metadata: dict | None = None
    curriculum: ReverseCurriculum | None = None
    """The learner's copy of the reverse curriculum (demo.curriculum=reverse), following the collected
    batches: saved with the run, and what a resumed run's collector starts from."""
    resumed: dict | None = None
    """The saved ``extra`` of the run ``--log.resume`` continues (epoch, env steps, best, config...)."""


def actor_kind(task: str, actor: str | None) -> str:
    """The actor network of a run: ``agent.actor``, or by default (None) the paper's choice, the
    attention network for stacking 4 or more blocks and an MLP otherwise."""
    if actor is not None:
        return actor
    return "attention" if task in STACK_TASKS and parse_stack_task(task)[0] >= 4 else "mlp"


def make_networks(env: EnvBase, *, hidden, norm_eps: float, norm_clip: float, task: str, actor: str | None = None,
                  critics: int = 1, critic_layer_norm: bool = False):
    """``(policy, actor, critic)`` sized from ``env``'s specs (observation, goal, action bounds), with the
    actor network :func:`actor_kind` gives for ``task``."""
    obs_spec, action_spec = env.observation_spec_unbatched, env.action_spec_unbatched
    kind = actor_kind(task, actor)
    return make_actor_critic(
        obs_spec["observation"].shape[-1], obs_spec["desired_goal"].shape[-1],
        action_spec.space.low, action_spec.space.high, hidden=hidden, norm_eps=norm_eps, norm_clip=norm_clip,
        actor=kind, n_blocks=parse_stack_task(task)[0] if kind == "attention" else None,
        critics=critics, critic_layer_norm=critic_layer_norm,
    )


def build(cfg: Config, segment: int = 0) -> Components:
    """Every object of the run, configured from ``cfg`` (tests check each field reaches its object).

    Every input read from disk (the demo set, ``--agent.init-actor``, the state of ``--log.resume``)
    and the episode length are checked first, and the collector, whose workers are processes, is
    built last, after the networks, the demo statistics, the init actor and a resumed state are
    loaded: a bad input raises :class:`~recipes.config.ConfigError` naming its flag while no worker
    exists, and the workers' first policy and reset schedule are the loaded ones.

    Every random stream (training and evaluation envs, exploration, replay sampling, network
    initialisation) comes from ``SeedTree(cfg.train.seed)`` for this ``segment``: 0 for a fresh
    run, the epoch a ``--log.resume`` continues from (docs/guide.md, "Seeds").
    """
    cfg.validate()
    if cfg.log.verbose:
        keep_dependency_notices()
    _check_episode_length(cfg)
    # validate() allows a missing demo.path only for the task's default set with demo.collect_missing
    if cfg.demo.path is not None and cfg.demo.collect_missing and not Path(cfg.demo.path).exists():
        _collect_default_demos(cfg.env.task, cfg.demo.path)
    saved = read_resume_state(cfg)
    if cfg.demo.path is not None:
        with input_error("demo.path", cfg.demo.path):
            load_demo_set(cfg.demo.path, task=_demo_task(cfg))  # every file of the set, before anything exists
    if cfg.agent.init_actor is not None:
        with input_error("agent.init_actor", cfg.agent.init_actor):
            read_checkpoint(cfg.agent.init_actor)
    if cfg.train.collector == "ray" and cfg.ray.address is not None:
        from recipes.ray_collection import check_ray_address

        with input_error("ray.address", cfg.ray.address):
            check_ray_address(cfg.ray.address)
    seeds = SeedTree(cfg.train.seed)
    torch.manual_seed(seeds.int_seed("init", segment))
    if cfg.train.threads is not None:
        torch.set_num_threads(cfg.train.threads)
    flush_denormals()
    # "Ours, Resets": training episodes may start from demonstration states; the evaluation env never does
    demo_reset = curriculum = None
    if cfg.demo.reset_prob > 0:
        with input_error("demo.path", cfg.demo.path):
            demo_reset = DemoStateReset.from_demo_set(
                cfg.demo.path, p=cfg.demo.reset_prob, task=_demo_task(cfg), seed=seeds.int_seed("demo_reset", segment),
                num_episodes=cfg.demo.curriculum_demos, curriculum=curriculum_settings(cfg),
            )
        if demo_reset.curriculum is not None:
            curriculum = copy.deepcopy(demo_reset.curriculum)
            if saved is not None:
                with input_error("log.resume", cfg.log.resume):
                    curriculum.load_state_dict(saved["curriculum"])
                demo_reset.curriculum.load_state_dict(saved["curriculum"])
    env = make_fetch_env(
        cfg.env.task, num_envs=cfg.env.num_envs, parallel=cfg.env.parallel,
        seed=seeds.env_seeds("train_env", cfg.env.num_envs, segment), demo_reset=demo_reset,
    )
    eval_env = make_fetch_env(cfg.env.task, num_envs=cfg.eval.num_envs,
                              seed=seeds.env_seeds("eval_env", cfg.eval.num_envs, segment))
    policy, actor, critic = make_networks(
        env, hidden=cfg.agent.hidden, norm_eps=cfg.agent.norm_eps, norm_clip=cfg.agent.norm_clip,
        task=cfg.env.task, actor=cfg.agent.actor, critics=cfg.agent.critics,
        critic_layer_norm=cfg.agent.critic_layer_norm,
    )
    policy.to(cfg.train.device)  # the actor and critic share the normalisers; the critic is moved with the loss
    action_spec = env.action_spec_unbatched
    exploration = GoalExploration(
        action_spec.space.low,
        action_spec.space.high,
        noise=cfg.explore.noise,
        noise_scale=cfg.explore.noise_scale,
        random_eps=cfg.explore.random_eps,
        generator=seeds.generator("explore", segment),
    )
    explore_policy = TensorDictSequential(policy, exploration)
    reward_fn = fetch_reward_fn(cfg.env.task)
    loss = GoalDDPGLoss(
        actor,
        critic,
        gamma=cfg.agent.gamma,
        # the values the reward allows: [r_min / (1 - gamma), r_max / (1 - gamma)]
        target_range=value_bounds(reward_fn.reward_range, cfg.agent.gamma) if cfg.agent.clip_target else None,
        action_l2=cfg.agent.action_l2,
        polyak=cfg.agent.polyak,
        lambda_rl=cfg.agent.lambda_rl,
        lambda_bc=cfg.agent.lambda_bc,
        q_filter=cfg.agent.q_filter,
        q_filter_margin=cfg.agent.q_filter_margin,
        bc_reduction=cfg.agent.bc_reduction,
    ).to(cfg.train.device)
    optim = DDPGOptimizers.adam(
        loss, actor_lr=cfg.agent.actor_lr, critic_lr=cfg.agent.critic_lr, weight_decay=cfg.agent.weight_decay,
        critic_weight_decay=cfg.agent.critic_weight_decay,
    )
    sampler = HERSampler(reward_fn, strategy=cfg.her.strategy, k=cfg.her.k)
    buffer = TensorDictReplayBuffer(
        storage=PackedTensorStorage(cfg.train.buffer_size), sampler=sampler, batch_size=cfg.train.batch_size,
        generator=seeds.generator("replay", segment),
    )
    demos = demo_metadata = None
    if cfg.demo.path is not None:
        with input_error("demo.path", cfg.demo.path):
            episodes, demo_metadata = load_demo_set(cfg.demo.path, task=_demo_task(cfg), env=env)
        demos = make_demo_buffer(
            episodes, sampler.reward_fn, batch_size=cfg.demo.batch_size, strategy=cfg.her.strategy, k=cfg.her.k,
            generator=seeds.generator("demo_replay", segment),
        )
        # demos feed the normaliser too, as in baselines
        update_normalizers(actor, demos.sampler, episodes.reshape(-1))
    if cfg.agent.init_actor is not None:  # after the demos: the loaded normalisers win
        with input_error("agent.init_actor", cfg.agent.init_actor):
            load_actor(cfg.agent.init_actor, loss=loss)
    resumed = None
    if saved is not None:
        with input_error("log.resume", cfg.log.resume):
            resumed = load_training_state(
                Path(cfg.log.out_dir) / cfg.log.resume, loss=loss, optim=optim, buffer=buffer if cfg.train.collect else None
            )
    collector = None
    if cfg.train.collect:  # last: its workers start with everything above loaded
        collector = make_collector(cfg, env, explore_policy, seeds, segment, demo_reset)
    return Components(env, eval_env, policy, explore_policy, loss, optim, sampler, buffer, collector, demos,
                      demo_metadata, curriculum, resumed)


def keep_dependency_notices() -> None:
    """``--log.verbose``: torchrl's and MLflow's INFO lines in this process and the workers it starts
    (recipes/__init__.py turns them off for a normal run)."""
    import logging

    os.environ.update(TORCHRL_DEMO_VERBOSE="1", RL_LOGGING_LEVEL="INFO", MLFLOW_LOGGING_LEVEL="INFO")
    for name in ("torchrl", "mlflow"):
        logging.getLogger(name).setLevel(logging.INFO)


@contextlib.contextmanager
def input_error(key: str, value):
    """Re-raises what reading the input of flag ``key`` raised (a missing, unreadable or mismatched
    file, a refused option) as a :class:`ConfigError` that names the flag and its value."""
    try:
        yield
    except ConfigError:
        raise
    except (ValueError, OSError, KeyError, TypeError) as err:
        message = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
        message = "; ".join(line.strip() for line in message.splitlines() if line.strip())  # one line
        raise ConfigError(f"{flag(key)} {value}: {message}") from None


def read_resume_state(cfg: Config) -> dict | None:
    """The saved ``extra`` of ``--log.resume`` (None without it), checked against ``cfg`` before
    anything is built: the state exists and is readable, the options match (:data:`RESUMABLE_CHANGES`
    may differ) and ``--train.epochs`` leaves epochs to run."""
    if not cfg.log.resume:
        return None
    with input_error("log.resume", cfg.log.resume):
        state = find_training_state(Path(cfg.log.out_dir) / cfg.log.resume, with_buffer=cfg.train.collect)
        extra = read_checkpoint(state / "checkpoint.pt")["extra"]
        _check_resumable(extra["config"], flatten(cfg))
    if extra["epoch"] >= cfg.train.epochs:
        raise ConfigError(
            f"{flag('log.resume')} {cfg.log.resume}: the run already did {extra['epoch']} epochs; pass "
            f"{flag('train.epochs')} larger than {extra['epoch']} to continue it."
        )
    return extra


def curriculum_settings(cfg: Config) -> dict | None:
    """The :class:`~torchrl_demo.envs.ReverseCurriculum` settings of ``demo.curriculum=reverse`` (None:
    uniform starts); the step size defaults to a tenth of the episode length."""
    if cfg.demo.curriculum != "reverse":
        return None
    step = cfg.demo.curriculum_step or max(1, cfg.env.max_episode_steps // 10)
    return {"step_size": step, "window": cfg.demo.curriculum_window, "threshold": cfg.demo.curriculum_threshold}


def flush_denormals() -> None:
    """Treat subnormal floats as zero in this process's CPU math (``torch.set_flush_denormal``). Measured:
    with L2 5e-3 (the paper's, Adam weight_decay) 40-47 % of the critic's hidden weights of a
    ``pick-and-place-ours --agent.weight-decay 5e-3`` run were subnormal after 10,000 env steps, and its updates ran 3.5x slower
    (13.9 -> 3.9 updates/s; docs/performance.md). Values below 1.2e-38 carry nothing a policy needs."""
    torch.set_flush_denormal(True)


def _worker_env(*args, **kwargs) -> EnvBase:
    """``make_fetch_env`` in a collector worker process, which also runs the policy: flush subnormals there."""
    flush_denormals()
    return make_fetch_env(*args, **kwargs)


def make_collector(cfg: Config, env: EnvBase, policy, seeds: SeedTree, segment: int, demo_reset=None):
    """The TorchRL collector of ``cfg.train.collector``, yielding ``cfg.env_steps_per_cycle()`` env steps
    of whole episodes per batch (``[num_envs, T]``, or ``[workers * num_envs, T]`` for ray):

    - ``sync``: :class:`~torchrl.collectors.Collector` stepping ``env`` in this process;
    - ``async``: :class:`~torchrl.collectors.MultiAsyncCollector` with one worker process that builds its
      own copy of ``env`` (same task, seeds and demo-state resets) and collects the next batch while this
      process learns. Weights (and the normalisers' statistics, which are buffers of the policy) reach the
      worker through ``SharedMemWeightSyncScheme(atomic=True)`` with ``update_at_each_batch``: when this
      process takes batch c, the worker is idle; it gets a private copy of the current weights, then is told
      to collect batch c + 1 with them. So every batch is collected with one version of the weights, the one
      the learner had after c - 1 cycles (sync: after c), and a seeded run is reproducible (test). The
      default, non-atomic scheme binds the worker to this process's tensors, and the optimiser's in-place
      steps would reach it mid-episode.
    - ``ray``: :func:`recipes.ray_collection.make_ray_collector` over ``cfg.ray.workers`` workers, each on its
      own seed streams (docs/ray.md).
    """
    frames = cfg.env_steps_per_cycle()
    total = frames * cfg.train.cycles * cfg.train.epochs
    kind = cfg.train.collector
    # sync: the policy runs where the learner's networks are (train.device), the envs and the batches on the CPU
    device = torch.device(cfg.train.device)
    if kind == "sync":
        return Collector(
            env, policy, frames_per_batch=frames, total_frames=total, auto_register_policy_transforms=False,
            policy_device=device, env_device="cpu", storing_device="cpu",
        )
    task = _stack_spec(cfg.env.task) if cfg.env.task in STACK_TASKS else cfg.env.task  # workers get the EnvSpec
    if kind == "async":
        from torchrl.collectors import MultiAsyncCollector
        from torchrl.weight_update import SharedMemWeightSyncScheme

        make_env = functools.partial(
            _worker_env, task, num_envs=cfg.env.num_envs, parallel=cfg.env.parallel,
            seed=seeds.env_seeds("train_env", cfg.env.num_envs, segment), demo_reset=demo_reset,
        )
        return MultiAsyncCollector(
            [make_env], policy, frames_per_batch=frames, total_frames=total, update_at_each_batch=True,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            auto_register_policy_transforms=False, num_threads=1,
        )
    from recipes.ray_collection import make_ray_collector, worker_env_fns, worker_explore_seeds

    workers = cfg.ray.workers
    return make_ray_collector(
        worker_env_fns(task, seeds=seeds, num_workers=workers, num_envs=cfg.env.num_envs, segment=segment,
                       demo_reset=demo_reset, parallel=cfg.env.parallel),
        policy, frames_per_batch=frames, total_frames=total, num_workers=workers,
        episode_frames=frames // workers, address=cfg.ray.address,
        explore_seeds=worker_explore_seeds(seeds, workers, segment),
    )


def _collect_default_demos(task: str, path: str) -> None:
    from demos.collect import main as collect_demos

    print(f"{path} does not exist: collecting the default demo set (100 scripted {task} episodes, seed 0)")
    collect_demos(["--task", task, "--episodes", "100", "--seed", "0", "--out", path])


def _evaluate_start(cfg: Config, c: Components, tracker: Tracker, best_file: Path, timing: dict) -> float:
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


# Options that say where, how long or how visibly a run goes, not what it learns: they do not make a
# variant (seeds are the repeats of one variant).
NOT_THE_METHOD = (*RESUMABLE_CHANGES, "train.seed", "train.threads", "train.precision", "log.tracking_uri",
                  "log.experiment", "log.run_name", "log.method", "log.group", "log.out_dir", "log.preset",
                  "eval.num_envs", "env.parallel", "demo.collect_missing")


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
    changed = [f"{flag(k)} {_flag_value(given[k])}" for k in sorted(given)
               if k not in NOT_THE_METHOD and given[k] != ref.get(k)]
    return " ".join([name, *changed])


def _flag_value(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _user() -> str:
    import getpass

    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no user name in this container
        return "unknown"


def demo_set_digest(path: str | Path) -> str:
    """sha256 over a demo set's files (names and contents, in sorted order): two sets at one path with
    other contents get other digests."""
    import hashlib

    digest = hashlib.sha256()
    root = Path(path)
    for file in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(file.relative_to(root)).encode())
        with file.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()


def _step(cfg: Config, env_steps: int, updates: int) -> int:
    """The MLflow step of an epoch's metrics: env steps, or updates for offline (bc) runs."""
    return env_steps if cfg.train.collect else updates


def _with_other(timing: dict[str, float], wall: float) -> dict[str, float]:
    """``timing`` and ``"other"``: the wall time of the loop in none of its parts (writing to the buffer,
    normaliser updates, checkpoints, logging, Python)."""
    return {**timing, "other": wall - sum(timing.values())}


def _extra(cfg: Config, epoch: int, env_steps: int, updates: int, best: float) -> dict:
    return {"epoch": epoch + 1, "env_steps": env_steps, "updates": updates, "best": best, "config": flatten(cfg)}


def _demo_task(cfg: Config) -> str:
    """The task a demo set must have been recorded on: the run's, or for stacking the other reward
    kind with the same blocks (same world; HER recomputes every reward), whichever the set names."""
    import json

    try:
        recorded = json.loads((Path(cfg.demo.path) / "metadata.json").read_text()).get("task")
    except (OSError, ValueError):
        return cfg.env.task  # load_demo_set reports what is wrong with the set
    return recorded if isinstance(recorded, str) and same_world(recorded, cfg.env.task) else cfg.env.task


def _saved_epoch(cfg: Config) -> int:
    """The epoch the state of ``--log.resume`` was saved at (read and checked before anything is built)."""
    return int(read_resume_state(cfg)["epoch"])


# Options added after runs were saved, with the values those runs ran with: a run saved before an
# option existed is resumed as if it had been given that value.
ADDED_OPTIONS = {"train.collector": "sync", "train.device": "cpu", "train.precision": "float32", "ray.workers": 2,
                 "ray.address": None, "agent.critic_weight_decay": None, "agent.critics": 1,
                 "agent.critic_layer_norm": False, "agent.q_filter_margin": 0.0, "demo.curriculum": "uniform",
                 "demo.curriculum_demos": None, "demo.curriculum_step": None, "demo.curriculum_window": 3,
                 "demo.curriculum_threshold": 0.6, "log.verbose": False, "log.preset": None, "log.keep_state": True}


def _check_resumable(saved: dict, given: dict) -> None:
    saved = {**{k: v for k, v in ADDED_OPTIONS.items() if k in given}, **saved}
    diff = {k: (saved.get(k), given.get(k)) for k in saved.keys() | given.keys() if saved.get(k) != given.get(k)}
    diff = {k: v for k, v in diff.items() if k not in RESUMABLE_CHANGES}
    if diff:
        lines = ", ".join(f"{k}: saved {a!r}, given {b!r}" for k, (a, b) in sorted(diff.items()))
        raise ValueError(f"--log.resume: the options differ from the saved run's ({lines}); pass the same preset and flags.")


def _check_episode_length(cfg: Config) -> None:
    import gymnasium as gym

    register_fetch_envs()
    limit = gym.spec(cfg.env.task).max_episode_steps
    if limit != cfg.env.max_episode_steps:
        raise ConfigError(
            f"{flag('env.max_episode_steps')} {cfg.env.max_episode_steps}: {cfg.env.task} is truncated after "
            f"{limit} steps; set {flag('env.max_episode_steps')} {limit}."
        )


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


def shutdown_collector(collector) -> None:
    """Stops the collector's workers and its weight-sync schemes. TorchRL 0.15's ``shutdown`` leaves the
    schemes to their ``__del__``, which puts a message on a queue: after an exception the traceback keeps
    them alive until the interpreter exits, and that put then waits forever for a thread it cannot start
    (seen: a run that raised after its workers started never exited)."""
    collector.shutdown()
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        scheme.shutdown()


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
    tracker = Tracker(  # a TorchRL Logger: the run directory first, then MLflow (recipes/tracking.py)
        cfg.log.experiment or cfg.env.task,
        uri,
        log_dir=cfg.log.out_dir,
        # repeats of one preset and seed get names of their own: the start time tells them apart
        run_name=cfg.log.run_name or f"{cfg.log.preset or cfg.log.method}-s{cfg.train.seed}-{time.strftime('%m%d-%H%M%S')}",
        run_id=cfg.log.resume,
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


def has_fast_bfloat16(device: str) -> bool:
    """Whether ``device`` has bfloat16 matrix units: AMX-BF16 on a CPU (torch's own CPU capability
    probe), ``torch.cuda.is_bf16_supported()`` on a GPU."""
    if torch.device(device).type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    try:
        return bool(torch._C._cpu._get_cpu_capability().get("amx_bf16"))
    except AttributeError:  # a torch without the probe: float32, which is never the slow choice
        return False


def resolve_precision(precision: str, device: str) -> str:
    """``train.precision`` as the run uses it: ``auto`` is bfloat16 where ``has_fast_bfloat16(device)``, else
    float32 (a CPU without AMX runs bfloat16 matrix products ~3.5x slower than float32: docs/performance.md)."""
    if precision != "auto":
        return precision
    return "bfloat16" if has_fast_bfloat16(device) else "float32"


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
