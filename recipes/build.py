"""Building a training run's objects from its config (``recipes.train`` runs them).

:func:`build` checks every input a run reads (the episode length, the demo set, ``--agent.init-actor``,
the state of ``--log.resume``, a Ray address) before it builds anything that starts a process, builds
the envs, networks, loss, optimisers and buffers, loads the demo statistics, an init actor and a resumed
state, and builds the collector last, so its workers start from what was loaded. A bad input raises
:class:`~recipes.config.ConfigError` naming its flag.
"""

from __future__ import annotations

import copy
import functools
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector, MultiAsyncCollector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.weight_update import SharedMemWeightSyncScheme

import envs  # noqa: F401  (registers the stacking tasks FetchStack{N}[Step]-v0)
from demos.collect import main as collect_demos
from recipes.config import Config, actor_kind, input_error
from recipes.resume import read_resume_state
from torchrl_demo.collectors import check_ray_address, make_ray_collector, worker_env_fns, worker_explore_seeds
from torchrl_demo.data import DemoMixReplayBuffer, HERSampler, PackedTensorStorage
from torchrl_demo.data.demos import check_demo_set_fits, load_demo_set, make_demo_buffer
from torchrl_demo.envs import (
    STACK_TASKS,
    DemoStateReset,
    ReverseCurriculum,
    fetch_reward_fn,
    make_fetch_env,
    parse_stack_task,
)
from torchrl_demo.envs.fetch import _stack_spec
from torchrl_demo.envs.stack_layout import same_world
from torchrl_demo.modules import GoalExploration, make_actor_critic
from torchrl_demo.modules.attention import ATTENTION_HIDDEN, ATTENTION_QUERY_HIDDEN
from torchrl_demo.objectives import GoalDDPGLoss, value_bounds
from torchrl_demo.trainers import (
    DDPGOptimizers,
    SeedTree,
    load_actor,
    load_training_state,
    read_checkpoint,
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
    """The agent's HER buffer (what the collector's batches are written to, saved with a resumable state)."""
    collector: Collector | None
    learn_from: DemoMixReplayBuffer | TensorDictReplayBuffer
    """What the updates sample: the agent buffer mixed with the demo rows, or the demo buffer alone offline (bc)."""
    demos: TensorDictReplayBuffer | None = None
    demo_metadata: dict | None = None
    curriculum: ReverseCurriculum | None = None
    """The learner's copy of the reverse curriculum (demo.curriculum=reverse), following the collected
    batches: saved with the run, and what a resumed run's collector starts from."""
    resumed: dict | None = None
    """The saved ``extra`` of the run ``--log.resume`` continues (epoch, env steps, best, config...)."""
    workers_policy: TensorDictSequential | None = None
    """A learner off the CPU with the async or Ray collector: the CPU copy of ``explore_policy`` whose
    weights the collector's workers get (:func:`refresh_workers_policy`); None: they get ``explore_policy``'s."""


def make_networks(
    env: EnvBase,
    *,
    hidden,
    norm_eps: float,
    norm_clip: float,
    task: str,
    actor: str | None = None,
    critics: int = 1,
    critic_layer_norm: bool = False,
    attention_query_hidden=ATTENTION_QUERY_HIDDEN,
    attention_hidden=ATTENTION_HIDDEN,
):
    """``(policy, actor, critic)`` sized from ``env``'s specs (observation, goal, action bounds), with the
    actor network :func:`actor_kind` gives for ``task``."""
    obs_spec, action_spec = env.observation_spec_unbatched, env.action_spec_unbatched
    kind = actor_kind(task, actor)
    return make_actor_critic(
        obs_spec["observation"].shape[-1],
        obs_spec["desired_goal"].shape[-1],
        action_spec.space.low,
        action_spec.space.high,
        hidden=hidden,
        norm_eps=norm_eps,
        norm_clip=norm_clip,
        actor=kind,
        n_blocks=parse_stack_task(task)[0] if kind == "attention" else None,
        critics=critics,
        critic_layer_norm=critic_layer_norm,
        attention_query_hidden=attention_query_hidden,
        attention_hidden=attention_hidden,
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
    # validate() allows a missing demo.path only for the task's default set with demo.collect_missing
    if cfg.demo.path is not None and cfg.demo.collect_missing and not Path(cfg.demo.path).exists():
        _collect_default_demos(cfg.env.task, cfg.demo.path)
    saved = read_resume_state(cfg)
    demo_set = None
    if cfg.demo.path is not None:
        with input_error("demo.path", cfg.demo.path):
            demo_set = load_demo_set(cfg.demo.path, task=_demo_task(cfg))  # every file of the set, before anything exists
    if cfg.agent.init_actor is not None:
        with input_error("agent.init_actor", cfg.agent.init_actor):
            read_checkpoint(cfg.agent.init_actor)
    if cfg.train.collector == "ray" and cfg.ray.address is not None:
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
                cfg.demo.path,
                p=cfg.demo.reset_prob,
                task=_demo_task(cfg),
                seed=seeds.int_seed("demo_reset", segment),
                num_episodes=cfg.demo.curriculum_demos,
                curriculum=curriculum_settings(cfg),
            )
        if demo_reset.curriculum is not None:
            curriculum = copy.deepcopy(demo_reset.curriculum)
            if saved is not None:
                with input_error("log.resume", cfg.log.resume):
                    curriculum.load_state_dict(saved["curriculum"])
                demo_reset.curriculum.load_state_dict(saved["curriculum"])
    env = make_fetch_env(
        cfg.env.task,
        num_envs=cfg.env.num_envs,
        parallel=cfg.env.parallel,
        seed=seeds.env_seeds("train_env", cfg.env.num_envs, segment),
        demo_reset=demo_reset,
    )
    eval_env = make_fetch_env(
        cfg.env.task, num_envs=cfg.eval.num_envs, seed=seeds.env_seeds("eval_env", cfg.eval.num_envs, segment)
    )
    policy, actor, critic = make_networks(
        env,
        hidden=cfg.agent.hidden,
        norm_eps=cfg.agent.norm_eps,
        norm_clip=cfg.agent.norm_clip,
        task=cfg.env.task,
        actor=cfg.agent.actor,
        critics=cfg.agent.critics,
        critic_layer_norm=cfg.agent.critic_layer_norm,
        attention_query_hidden=cfg.agent.attention_query_hidden,
        attention_hidden=cfg.agent.attention_hidden,
    )
    policy.to(cfg.train.device)  # the actor and critic share the normalisers; the critic is moved with the loss
    action_spec = env.action_spec_unbatched
    exploration = GoalExploration(
        action_spec.space.low,
        action_spec.space.high,
        noise=cfg.explore.noise,
        noise_scale=cfg.explore.noise_scale,
        random_eps=cfg.explore.random_eps,
        random_eps_end=cfg.explore.random_eps_end,
        annealing_num_steps=cfg.explore.anneal_steps,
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
        q_filter_return=cfg.agent.q_filter_return,
        bc_reduction=cfg.agent.bc_reduction,
    ).to(cfg.train.device)
    optim = DDPGOptimizers.adam(
        loss,
        actor_lr=cfg.agent.actor_lr,
        critic_lr=cfg.agent.critic_lr,
        weight_decay=cfg.agent.weight_decay,
        critic_weight_decay=cfg.agent.critic_weight_decay,
    )
    # --agent.q-filter-return: the demo rows carry their returns, and the agent rows too (one batch layout)
    return_gamma = cfg.agent.gamma if cfg.agent.q_filter_return else None
    sampler = HERSampler(reward_fn, strategy=cfg.her.strategy, k=cfg.her.k, return_gamma=return_gamma)
    buffer = TensorDictReplayBuffer(
        storage=PackedTensorStorage(cfg.train.buffer_size),
        sampler=sampler,
        batch_size=cfg.train.batch_size,
        generator=seeds.generator("replay", segment),
    )
    demos = demo_metadata = None
    if demo_set is not None:
        episodes, demo_metadata = demo_set
        with input_error("demo.path", cfg.demo.path):
            check_demo_set_fits(cfg.demo.path, demo_metadata, env)
        demos = make_demo_buffer(
            episodes,
            sampler.reward_fn,
            batch_size=cfg.demo.batch_size,
            strategy=cfg.her.strategy,
            k=cfg.her.k,
            return_gamma=return_gamma,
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
    if resumed is not None:  # an annealed exploration continues where the run was, before any worker gets it
        exploration.step(resumed.get("env_steps", 0))
    # every batch: train.batch_size agent rows, then demo.batch_size HER-relabelled demo rows flagged is_demo;
    # offline (bc): the demo buffer is the only data, with its own rows as the whole batch
    learn_from = (
        DemoMixReplayBuffer(
            buffer, demos, batch_size=cfg.train.batch_size, demo_batch_size=cfg.demo.batch_size if demos is not None else 0
        )
        if cfg.train.collect
        else demos
    )
    collector = workers_policy = None
    if cfg.train.collect:  # last: its workers start with everything above loaded
        workers_policy = make_workers_policy(cfg, explore_policy)
        collector = make_collector(cfg, env, workers_policy or explore_policy, seeds, segment, demo_reset)
    return Components(
        env,
        eval_env,
        policy,
        explore_policy,
        loss,
        optim,
        sampler,
        buffer,
        collector,
        learn_from,
        demos,
        demo_metadata,
        curriculum,
        resumed,
        workers_policy,
    )


def keep_dependency_notices() -> None:
    """``--log.verbose``: torchrl's and MLflow's INFO lines in this process and the workers it starts
    (recipes/__init__.py turns them off for a normal run)."""
    os.environ.update(TORCHRL_DEMO_VERBOSE="1", RL_LOGGING_LEVEL="INFO", MLFLOW_LOGGING_LEVEL="INFO")
    for name in ("torchrl", "mlflow"):
        logging.getLogger(name).setLevel(logging.INFO)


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


def make_workers_policy(cfg: Config, explore_policy: TensorDictSequential) -> TensorDictSequential | None:
    """The policy the async and Ray collectors' workers take their weights from. Their copies run next to
    their envs, on the CPU: with a learner on the CPU they read the learner's own exploring policy (None
    here); with one elsewhere (``--train.device cuda``) a CPU copy of it, which :func:`refresh_workers_policy`
    brings up to date before every handover (one device-to-host copy of the weights per cycle)."""
    if cfg.train.collector == "sync" or not learner_off_cpu(cfg.train.device):
        return None
    return copy.deepcopy(explore_policy).to("cpu")


def learner_off_cpu(device: str) -> bool:
    """Whether the learner's networks are on another device than the collectors' workers (the CPU)."""
    return torch.device(device).type != "cpu"


def refresh_workers_policy(c: Components) -> None:
    """Copies the learner's exploring policy (parameters and buffers: the networks, the normalisers'
    statistics, the annealed random-action probability) into the workers' CPU copy, if the run has one."""
    if c.workers_policy is not None:
        with torch.no_grad():
            TensorDict.from_module(c.workers_policy).update_(TensorDict.from_module(c.explore_policy))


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
    - ``ray``: :func:`torchrl_demo.collectors.make_ray_collector` over ``cfg.ray.workers`` workers, each on its
      own seed streams (docs/ray.md).
    """
    frames = cfg.env_steps_per_cycle()
    total = frames * cfg.train.cycles * cfg.train.epochs
    kind = cfg.train.collector
    # sync: the policy runs where the learner's networks are (train.device), the envs and the batches on the CPU
    device = torch.device(cfg.train.device)
    if kind == "sync":
        return Collector(
            env,
            policy,
            frames_per_batch=frames,
            total_frames=total,
            auto_register_policy_transforms=False,
            policy_device=device,
            env_device="cpu",
            storing_device="cpu",
        )
    task = _stack_spec(cfg.env.task) if cfg.env.task in STACK_TASKS else cfg.env.task  # workers get the EnvSpec
    if kind == "async":
        make_env = functools.partial(
            _worker_env,
            task,
            num_envs=cfg.env.num_envs,
            parallel=cfg.env.parallel,
            seed=seeds.env_seeds("train_env", cfg.env.num_envs, segment),
            demo_reset=demo_reset,
        )
        return MultiAsyncCollector(
            [make_env],
            policy,
            frames_per_batch=frames,
            total_frames=total,
            update_at_each_batch=True,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            auto_register_policy_transforms=False,
            num_threads=1,
        )
    workers = cfg.ray.workers
    return make_ray_collector(
        worker_env_fns(
            task,
            seeds=seeds,
            num_workers=workers,
            num_envs=cfg.env.num_envs,
            segment=segment,
            demo_reset=demo_reset,
            parallel=cfg.env.parallel,
        ),
        policy,
        frames_per_batch=frames,
        total_frames=total,
        num_workers=workers,
        episode_frames=frames // workers,
        address=cfg.ray.address,
        explore_seeds=worker_explore_seeds(seeds, workers, segment),
    )


def shutdown_collector(collector) -> None:
    """Stops the collector's workers and its weight-sync schemes. TorchRL 0.15's ``shutdown`` leaves the
    schemes to their ``__del__``, which puts a message on a queue: after an exception the traceback keeps
    them alive until the interpreter exits, and that put then waits forever for a thread it cannot start
    (seen: a run that raised after its workers started never exited)."""
    collector.shutdown()
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        scheme.shutdown()


def _collect_default_demos(task: str, path: str) -> None:
    print(f"{path} does not exist: collecting the default demo set (100 scripted {task} episodes, seed 0)")
    collect_demos(["--task", task, "--episodes", "100", "--seed", "0", "--out", path])


def _demo_task(cfg: Config) -> str:
    """The task a demo set must have been recorded on: the run's, or for stacking the other reward
    kind with the same blocks (same world; HER recomputes every reward), whichever the set names."""
    try:
        recorded = json.loads((Path(cfg.demo.path) / "metadata.json").read_text()).get("task")
    except (OSError, ValueError):
        return cfg.env.task  # load_demo_set reports what is wrong with the set
    return recorded if isinstance(recorded, str) and same_world(recorded, cfg.env.task) else cfg.env.task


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
