"""Typed configuration of the DDPG+HER recipe (every field is a CLI flag; see ``--help``)."""

from __future__ import annotations

import contextlib
import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch

from torchrl_demo.envs.fetch import FETCH_TASKS, max_episode_steps
from torchrl_demo.envs.stack_layout import STACK_TASKS, parse_stack_task, stack_task_id
from torchrl_demo.modules.attention import ATTENTION_HIDDEN, ATTENTION_QUERY_HIDDEN

TASK_IDS = (*FETCH_TASKS, *STACK_TASKS)


# the presets' short task names (recipes/presets.py: TASK-METHOD)
TASKS = {
    "reach": "FetchReach-v4",
    "push": "FetchPush-v4",
    "slide": "FetchSlide-v4",
    "pick-and-place": "FetchPickAndPlace-v4",
}


def default_demo_path(task: str) -> str:
    """Where ``demo.collect_missing`` puts a task's default demo set (100 scripted episodes, seed 0):
    ``demos/data/push_100``, ``demos/data/stack3_100`` (one per block count: the sparse and step
    stacking tasks share a world, and HER recomputes every reward)."""
    if task in STACK_TASKS:
        n, _ = parse_stack_task(task)
        return f"demos/data/stack{n}_100"
    short = next(k for k, v in TASKS.items() if v == task)
    return f"demos/data/{short.replace('-', '_')}_100"


@dataclass
class EnvConfig:
    task: Literal[TASK_IDS] = "FetchPush-v4"
    """Task id: a gymnasium-robotics Fetch task, or block stacking FetchStack{N}-v0 / FetchStack{N}Step-v0
    (defined in the top-level envs package)."""
    reward: Literal["sparse", "step"] = "sparse"
    """Stacking tasks: the sparse reward min_i 1[block i at its goal] (FetchStack{N}-v0) or the step reward
    -1 + sum_i 1[...] (FetchStack{N}Step-v0); setting it selects that id. Fetch tasks: sparse only."""
    num_envs: int = 2
    """Training envs stepped together; episodes per cycle = num_envs * episodes_per_env (baselines' rollout_batch_size=2)."""
    parallel: bool = False
    """Step the training envs in worker processes (ParallelEnv) instead of as one batched FetchEnv in this process."""
    max_episode_steps: int = 50
    """Episode length T; must equal the task's time limit (50 on Fetch, 50 * (N - 1) for stacking N blocks),
    checked at start."""

    def __post_init__(self):
        # the reward kind and the stacking id name the same thing: keep them in agreement
        if self.task in STACK_TASKS:
            n, kind = parse_stack_task(self.task)
            if self.reward == "step" and kind == "sparse":
                self.task = stack_task_id(n, "step")
            elif kind == "step":
                self.reward = "step"


@dataclass
class HERConfig:
    strategy: Literal["future", "final", "episode"] = "future"
    """Hindsight goal strategy."""
    k: float = 4.0
    """Relabelled-to-original ratio; relabel probability 1 - 1/(1+k). 0 disables HER."""


@dataclass
class AgentConfig:
    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of actor and critic (ReLU)."""
    gamma: float = 0.98
    """Discount factor."""
    polyak: float = 0.95
    """Target update: target <- polyak * target + (1 - polyak) * online, every agent.target_every gradient steps."""
    target_every: int | None = 40
    """Gradient steps per target update, counted over the run (40: baselines' one per cycle on Fetch, 2 episodes
    of 50 steps at 0.4 updates per step); None: one per cycle, after its updates, whatever its length."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    weight_decay: float = 0.0
    """L2 weight regularisation (Adam weight_decay) on both networks (the paper: 5e-3)."""
    critic_weight_decay: float | None = None
    """L2 weight regularisation of the critic alone; None: agent.weight_decay (docs/differences.md)."""
    critics: int = 1
    """Q-networks in the critic: 1 (the paper's DDPG) or 2 for clipped double Q (TD3): targets, the actor's
    Q(s, pi(s)) and both sides of the Q-filter use the minimum of the networks."""
    critic_layer_norm: bool = False
    """LayerNorm in the critic's hidden layers (Linear-LayerNorm-ReLU, as RLPD's and RFCL's critics)."""
    q_filter_margin: float = 0.0
    """Clone a demo action where Q(s, a) + margin > Q(s, pi(s)); 0: the paper's strict Q-filter."""
    q_filter_return: bool = False
    """The Q-filter's value of a demo action is max(Q(s, a), the demonstration's own discounted return from s
    under the row's goal): clone where the actor is rated below what the demonstration achieved (docs/differences.md)."""
    action_l2: float = 1.0
    """Weight of the actor's action penalty mean ((pi - centre) / half-range)^2 (baselines' (pi / max_u)^2)."""
    clip_target: bool = True
    """Clip critic targets to the values the task's reward allows, [r_min/(1-gamma), r_max/(1-gamma)] from
    its reward_range ([-1/(1-gamma), 0] for Fetch's sparse reward in {-1, 0})."""
    norm_eps: float = 0.01
    """Lower bound on the normaliser std."""
    norm_clip: float = 5.0
    """Normalised inputs are clipped to +-norm_clip."""
    lambda_rl: float = 1.0
    """Weight of the RL part of the actor loss (the paper: 1e-3 with demonstrations)."""
    lambda_bc: float | None = 0.0
    """Weight of the behaviour-cloning term on demo rows; None: the paper's 1/N_D, which follows
    demo.batch_size (1 with bc_reduction=mean: a per-row mean already); 0: no BC loss."""
    q_filter: bool = True
    """Clone a demo action only where the critic rates it above the actor's (the Q-filter)."""
    bc_reduction: Literal["sum", "mean"] = "sum"
    """BC term: lambda_bc * sum over accepted demo rows (the paper), or lambda_bc * their mean."""
    init_actor: str | None = None
    """Checkpoint whose actor (weights and normalisers) starts this run, e.g. a bc run's
    runs/<run_id>/best.pt (the paper's "BC+HER"); None: random initialisation."""
    actor: Literal["mlp", "attention"] | None = None
    """Actor network: mlp (agent.hidden) or the paper's attention over (block, goal) slots, for stacking
    tasks (agent.attention_query_hidden, agent.attention_hidden; torchrl_demo.modules.attention); None:
    attention for stacking with 4 or more blocks (the paper), mlp otherwise. The critic is always an mlp."""
    attention_query_hidden: tuple[int, ...] = ATTENTION_QUERY_HIDDEN
    """Hidden widths of the attention actor's query network (the paper's "3 layer network with 128 hidden units")."""
    attention_hidden: tuple[int, ...] = ATTENTION_HIDDEN
    """Hidden widths of the attention actor's network after the attention (the paper's "5 layer network with 256")."""


@dataclass
class ExploreConfig:
    noise: Literal["gaussian", "uniform"] = "gaussian"
    """Action noise: gaussian (baselines) or uniform (the paper)."""
    noise_scale: float = 0.2
    """Noise std (gaussian) or half-width (uniform), as a fraction of the action range's half-width."""
    random_eps: float = 0.3
    """Probability of a uniformly random action at each step (at the start, with explore.random_eps_end)."""
    random_eps_end: float | None = None
    """Anneal the random-action probability linearly from explore.random_eps to this over explore.anneal_steps
    env steps, then keep it (None: constant, the paper). For long tasks, where one random action drops a
    carried block (docs/differences.md)."""
    anneal_steps: int = 0
    """Env steps of the explore.random_eps_end annealing."""


@dataclass
class DemoConfig:
    path: str | None = None
    """Demo set directory (format: demos/README.md; make one with `python -m demos.collect`); None: no demos."""
    batch_size: int = 128
    """Demo rows added to every batch (N_D), relabelled by their own HER sampler."""
    reset_prob: float = 0.0
    """Probability that a training episode starts from a demonstration state, with the demonstration's final
    achieved goal (DemoStateReset; the paper's "Ours, Resets"); needs a demo set with simulator states.
    Never in evaluation. 0: every episode starts from the env's own reset."""
    curriculum: Literal["uniform", "reverse"] = "uniform"
    """Which demonstration state a reset to one starts from: uniform over the demonstration's states (the
    paper), or reverse: each demonstration's start moves back from its end as the episodes started there
    succeed (torchrl_demo.envs.ReverseCurriculum, after RFCL; docs/differences.md). Needs demo.reset_prob > 0."""
    curriculum_demos: int | None = None
    """Resets to demonstration states use the demo set's first curriculum_demos episodes only (None: all);
    BC and the demo buffer always use the whole set."""
    curriculum_step: int | None = None
    """Reverse curriculum: demonstration steps a start moves back by; None: a tenth of env.max_episode_steps."""
    curriculum_window: int = 3
    """Reverse curriculum: the latest episodes from a start that decide whether it moves back."""
    curriculum_threshold: float = 0.6
    """Reverse curriculum: the share of successes in that window that moves the start back (in (0, 1])."""
    collect_missing: bool = False
    """If `path` is the task's default demo set (default_demo_path, e.g.
    demos/data/push_100) and does not exist, make it first: 100 episodes of the default scripted
    demonstrator, seed 0 (python -m demos.collect --task TASK --episodes 100 --out PATH). Any other
    missing `path` is an error."""


@dataclass
class TrainConfig:
    epochs: int = 50
    """Number of epochs (each: `cycles` cycles, then an evaluation)."""
    cycles: int = 50
    """Cycles per epoch (each: collect episodes, `Config.updates_per_cycle()` updates, one target update)."""
    episodes_per_env: int = 1
    """Episodes collected by each training env per cycle."""
    updates_per_step: float = 0.4
    """Update-to-data ratio: gradient steps per collected env step (baselines: 40 updates per cycle of
    2 episodes x 50 steps). A cycle makes updates_per_step x env.num_envs x train.episodes_per_env x
    env.max_episode_steps updates (must be a whole number), so more envs or episodes keep the ratio;
    an offline cycle (train.collect=False) makes as many as an online cycle would."""
    batch_size: int = 256
    """Transitions per gradient step."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions."""
    target_success: float | None = None
    """Stop after the first epoch whose eval/success_rate reaches this value (None: run all epochs)."""
    collect: bool = True
    """Interact with the env. False: learn offline from the demo set only (the bc method): no env
    steps, and metrics are logged against the update count instead of env steps."""
    seed: int = 0
    """Seed of torch and of the envs."""
    threads: int | None = None
    """torch intra-op threads (None: torch's default, one per core)."""
    collector: Literal["sync", "async", "ray"] = "sync"
    """How episodes are collected: sync (TorchRL's Collector in this process: collect, then learn, in turn),
    async (TorchRL's MultiAsyncCollector with one worker process that collects the next cycle's episodes while
    this process learns from the last ones, on the two cores; the episodes of cycle c+1 are collected with the
    policy of the start of cycle c, one cycle behind sync), or ray (TorchRL's RayCollector over ray.workers
    workers, docs/ray.md). Same episodes per cycle and updates per env step in each; docs/performance.md."""
    device: str = "cpu"
    """Device of the networks, optimisers and sampled batches (e.g. cuda); the replay storage and the envs
    stay on the CPU."""
    precision: Literal["auto", "float32", "bfloat16"] = "float32"
    """Matrix products of the updates' forward passes (critic targets included): float32, or bfloat16 under
    torch.autocast (weights, optimiser states, losses and the stored targets stay float32; a learning check
    against float32 in docs/performance.md), or auto: bfloat16 where the hardware has bfloat16 matrix units
    (a CPU with AMX-BF16, a GPU that supports it), else float32. Measured: AMX runs them ~5x faster than
    float32, a CPU without it (AVX-512 only) ~3.5x slower. The run logs what auto chose (tag precision)."""
    state_every: int = 1
    """Epochs between resumable states (replay buffer + checkpoint) in out_dir/<run_id>/state; 0: never.
    With 1, a resumed run's metrics have no gaps and no duplicates."""


@dataclass
class RayConfig:
    workers: int = 2
    """Ray workers collecting episodes (train.collector=ray), each with env.num_envs envs."""
    address: str | None = None
    """Ray cluster to collect on: auto, HOST:6379 or ray://HOST:10001; None: a local head on this machine only
    (one node, no dashboard; docs/ray.md)."""


@dataclass
class EvalConfig:
    n_test_rollouts: int = 10
    """Deterministic evaluation episodes per epoch."""
    num_envs: int = 10
    """Evaluation envs stepped together."""


@dataclass
class LogConfig:
    tracking_uri: str | None = None
    """MLflow tracking URI; default: $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db in the working directory."""
    experiment: str | None = None
    """MLflow experiment name; default: the task id."""
    run_name: str | None = None
    """MLflow run name; default: '<method>-<task>-s<seed>'."""
    method: str = "her"
    """Method tag logged with the run; every preset sets its own (docs/guide.md)."""
    preset: str | None = None
    """The preset the options started from (set by the command line; tag preset, "custom" if None)."""
    group: str | None = None
    """Group tag shared by the runs of one sweep (e.g. the seeds of a comparison); `report --group` selects it."""
    out_dir: str = "runs"
    """Local directory for checkpoints (one sub-directory per run)."""
    progress: bool = True
    """Show a tqdm progress bar (only where the output is a terminal)."""
    verbose: bool = False
    """Keep the dependencies' notices on the terminal: torchrl's and MLflow's INFO lines, gymnasium-robotics'
    import notice (recipes/__init__.py)."""
    video_every: int = 0
    """Epochs between evaluation videos (GIF of one deterministic episode, logged to MLflow); 0: none.
    Needs headless OpenGL: MUJOCO_GL=egl or osmesa."""
    keep_state: bool = True
    """Keep a finished run's resumable state (out_dir/<run_id>/state: its buffers' filled rows and the
    checkpoint) so that --log.resume can continue it to more epochs; --log.no-keep-state deletes it when the
    run finishes (checkpoint.pt and best.pt stay)."""
    resume: str | None = None
    """Run id to resume from out_dir/<run_id>/state, logging to the same MLflow run; the other
    options must match the saved run's (train.epochs may grow)."""


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    her: HERConfig = field(default_factory=HERConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    explore: ExploreConfig = field(default_factory=ExploreConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    ray: RayConfig = field(default_factory=RayConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def env_steps_per_cycle(self) -> int:
        """Env steps a cycle collects: env.num_envs x train.episodes_per_env x env.max_episode_steps (x ray.workers
        with train.collector=ray: each worker collects that many)."""
        workers = self.ray.workers if self.train.collector == "ray" else 1
        return workers * self.env.num_envs * self.train.episodes_per_env * self.env.max_episode_steps

    def updates_per_cycle(self) -> int:
        """Gradient steps per cycle: train.updates_per_step x :meth:`env_steps_per_cycle` (whole, see validate)."""
        return round(self.train.updates_per_step * self.env_steps_per_cycle())

    def validate(self) -> None:
        """Raises :class:`ConfigError` listing every bad value with its flag and what it allows: the
        field's type and choices, its range (:data:`RANGES`), the rules between fields, and the paths
        that must exist. ``recipes.train.cli`` and ``recipes.train.main`` call it before building anything."""
        problems = config_problems(self)
        if problems:
            raise ConfigError("invalid options:\n  " + "\n  ".join(problems), problems=problems)


# Options that may differ between a run and its resumption.
RESUMABLE_CHANGES = (
    "train.epochs",
    "train.target_success",
    "train.state_every",
    "log.progress",
    "log.resume",
    "log.video_every",
    "log.verbose",
    "log.preset",
    "log.keep_state",
    # where and how it runs, not what it learns: a run may continue on another machine
    "train.collector",
    "train.device",
    "ray.workers",
    "ray.address",
)


def flatten(cfg, prefix: str = "") -> dict[str, object]:
    """``{"env.task": ..., "agent.hidden": ...}`` for every leaf field (MLflow params)."""
    out: dict[str, object] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = value
    return out


def unflatten(flat: dict[str, object]) -> Config:
    """The :class:`Config` of a :func:`flatten` dict (e.g. a saved run's); options it lacks keep their
    defaults, keys it does not know are an error."""
    cfg = Config()
    for key, value in flat.items():
        section, _, name = key.partition(".")
        part = getattr(cfg, section, None)
        if part is None or name not in {f.name for f in dataclasses.fields(part)}:
            raise ConfigError(f"unknown option {key!r} in a saved config")
        if isinstance(value, list):
            value = tuple(value)
        setattr(part, name, value)
    return cfg


class ConfigError(ValueError):
    """A config value or an input that is not allowed; the message names each bad flag and what it
    allows, ``problems`` holds one line per bad value."""

    def __init__(self, message: str, problems: list[str] | None = None):
        super().__init__(message)
        self.problems = problems or [message]


@contextlib.contextmanager
def input_error(key: str, value):
    """Re-raises what reading the input of flag ``key`` raised (a missing, unreadable or mismatched
    file, a refused option) as a :class:`ConfigError` that names the flag and its value."""
    try:
        yield
    except ConfigError:
        raise
    except (ValueError, OSError, KeyError) as err:  # not TypeError: a bug must stay a traceback
        message = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
        message = "; ".join(line.strip() for line in message.splitlines() if line.strip())  # one line
        raise ConfigError(f"{flag(key)} {value}: {message}") from None


@dataclass(frozen=True)
class Range:
    """Allowed values of a number: ``low <= x <= high`` (strict at an ``open`` end; None: unbounded)."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False

    def __contains__(self, x: float) -> bool:
        if self.low is not None and (x <= self.low if self.open_low else x < self.low):
            return False
        return self.high is None or (x < self.high if self.open_high else x <= self.high)

    def __str__(self) -> str:
        if self.low is not None and self.high is not None:
            return f"in {'(' if self.open_low else '['}{self.low:g}, {self.high:g}{')' if self.open_high else ']'}"
        if self.low is not None:
            return f"{'>' if self.open_low else '>='} {self.low:g}"
        return f"{'<' if self.open_high else '<='} {self.high:g}"


_COUNT, _COUNT0, _POSITIVE, _PROB = Range(1), Range(0), Range(0, open_low=True), Range(0, 1)

# The range of every number in the config (None, where a field allows it, is always accepted).
# tests/recipes/test_config.py checks that every int/float field has one.
RANGES: dict[str, Range] = {
    "env.num_envs": _COUNT,
    "env.max_episode_steps": _COUNT,
    "her.k": _COUNT0,  # 0: no relabelling
    "agent.hidden": _COUNT,  # each width; () is a linear network
    "agent.attention_query_hidden": _COUNT,
    "agent.attention_hidden": _COUNT,
    "agent.gamma": Range(0, 1, open_low=True, open_high=True),
    "agent.polyak": _PROB,
    "agent.target_every": _COUNT,
    "agent.actor_lr": _POSITIVE,
    "agent.critic_lr": _POSITIVE,
    "agent.weight_decay": _COUNT0,
    "agent.critic_weight_decay": _COUNT0,
    "agent.critics": Range(1, 2),
    "agent.q_filter_margin": _COUNT0,
    "agent.action_l2": _COUNT0,
    "agent.norm_eps": _POSITIVE,
    "agent.norm_clip": _POSITIVE,
    "agent.lambda_rl": _COUNT0,
    "agent.lambda_bc": _COUNT0,  # 0: no BC loss
    "explore.noise_scale": _COUNT0,
    "explore.random_eps": _PROB,
    "explore.random_eps_end": _PROB,
    "explore.anneal_steps": _COUNT0,
    "demo.batch_size": _COUNT,
    "demo.reset_prob": _PROB,
    "demo.curriculum_demos": _COUNT,
    "demo.curriculum_step": _COUNT,
    "demo.curriculum_window": _COUNT,
    "demo.curriculum_threshold": Range(0, 1, open_low=True),
    "train.epochs": _COUNT,
    "train.cycles": _COUNT,
    "train.episodes_per_env": _COUNT,
    "train.updates_per_step": _POSITIVE,  # and a whole number of updates per cycle (config_problems)
    "train.batch_size": _COUNT,
    "train.buffer_size": _COUNT,  # and at least one cycle's env steps (config_problems)
    "train.target_success": _PROB,
    "train.seed": _COUNT0,
    "train.threads": _COUNT,
    "train.state_every": _COUNT0,  # 0: never
    "ray.workers": _COUNT,
    "eval.n_test_rollouts": _COUNT,
    "eval.num_envs": _COUNT,
    "log.video_every": _COUNT0,  # 0: no videos
}


def flag(key: str) -> str:
    """The command-line flag of a flat field name: ``train.updates_per_step`` -> ``--train.updates-per-step``."""
    return "--" + key.replace("_", "-")


def _type_problem(value, annotation) -> str | None:
    """What is wrong with ``value`` for a field annotated ``annotation`` (None: nothing)."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Literal:
        return None if value in args else "must be one of " + ", ".join(map(str, args))
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (annotation,) = [a for a in args if a is not type(None)]
        return _type_problem(value, annotation)
    if origin is tuple:
        if not isinstance(value, tuple):
            return "must be a sequence of integers"
        return next(filter(None, (_type_problem(v, args[0]) for v in value)), None)
    checks = {
        bool: (lambda v: isinstance(v, bool), "must be true or false"),
        int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "must be an integer"),
        float: (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "must be a number"),
        str: (lambda v: isinstance(v, str), "must be a string"),
    }
    if annotation not in checks:
        raise TypeError(f"config_problems: no check for fields of type {annotation!r}; add one.")
    ok, why = checks[annotation]
    return None if ok(value) else why


def actor_kind(task: str, actor: str | None) -> str:
    """The actor network of a run: ``agent.actor``, or by default (None) the paper's choice, the
    attention network for stacking 4 or more blocks and an MLP otherwise."""
    if actor is not None:
        return actor
    return "attention" if task in STACK_TASKS and parse_stack_task(task)[0] >= 4 else "mlp"


# Options of the critic: a run without one (plain BC, agent.lambda_rl 0 without the Q-filter) never reads them.
_CRITIC_OPTIONS = ("agent.critics", "agent.critic_layer_norm", "agent.critic_lr", "agent.critic_weight_decay")


def flags_without_effect(cfg: Config, given) -> list[str]:
    """One line per flag in ``given`` (``"agent.hidden"``, ... as passed on the command line) that cannot
    change the run ``cfg`` describes: a run would silently ignore it."""
    agent, given = cfg.agent, set(given)
    kind = actor_kind(cfg.env.task, agent.actor)
    uses_critic = agent.lambda_rl > 0 or (agent.lambda_bc != 0 and agent.q_filter)
    problems = []
    if "agent.hidden" in given and kind == "attention" and not uses_critic:
        problems.append(
            f"{flag('agent.hidden')}: sizes the MLPs, and this run has an attention actor "
            f"({flag('agent.attention_query_hidden')}, {flag('agent.attention_hidden')}) and no critic"
        )
    for key in ("agent.attention_query_hidden", "agent.attention_hidden"):
        if key in given and kind != "attention":
            problems.append(f"{flag(key)}: sizes the attention actor; this run's actor is an mlp ({flag('agent.hidden')})")
    for key in _CRITIC_OPTIONS:
        if key in given and not uses_critic:
            problems.append(f"{flag(key)}: an option of the critic; this run trains none (plain BC)")
    return problems


def given_flags(args: list[str]) -> list[str]:
    """The options named in command-line ``args``: ``--agent.hidden 64`` and ``--agent.hidden=64`` give
    ``agent.hidden``; ``--agent.no-q-filter`` gives ``agent.q_filter``."""
    out = []
    for a in args:
        if a.startswith("--") and "." in a:
            section, _, name = a[2:].split("=", 1)[0].partition(".")
            name = name.removeprefix("no-").replace("-", "_")
            out.append(f"{section}.{name}")
    return out


def config_problems(cfg: Config) -> list[str]:
    """One line per bad value of ``cfg``, naming its flag and what it allows (see :meth:`Config.validate`)."""
    problems, bad = [], set()
    for section in dataclasses.fields(cfg):
        part = getattr(cfg, section.name)
        hints = typing.get_type_hints(type(part))
        for f in dataclasses.fields(part):
            key, value = f"{section.name}.{f.name}", getattr(part, f.name)
            why = _type_problem(value, hints[f.name])
            allowed = RANGES.get(key)
            if why is None and allowed is not None and value is not None:
                if any(v not in allowed for v in (value if isinstance(value, tuple) else (value,))):
                    why = f"must be {allowed}" + (" (each width)" if isinstance(value, tuple) else "")
            if why is not None:
                problems.append(f"{flag(key)} {value!r}: {why}")
                bad.add(key)

    def valid(*keys: str) -> bool:  # the rules below read only fields that passed the checks above
        return not bad.intersection(keys)

    env, train, demo, agent = cfg.env, cfg.train, cfg.demo, cfg.agent
    if valid("env.task", "env.max_episode_steps") and env.max_episode_steps != max_episode_steps(env.task):
        limit = max_episode_steps(env.task)
        problems.append(
            f"{flag('env.max_episode_steps')} {env.max_episode_steps}: {env.task} is truncated after {limit} "
            f"steps; set {flag('env.max_episode_steps')} {limit}"
        )
    per_cycle = ("env.num_envs", "train.episodes_per_env", "env.max_episode_steps", "train.collector", "ray.workers")
    steps = cfg.env_steps_per_cycle() if valid(*per_cycle) else None
    updates = train.updates_per_step * steps if steps is not None and valid("train.updates_per_step") else None
    # within 1e-3 of a whole number: a value typed with 6 digits (0.333333 x 150 = 49.99995) is that number
    if updates is not None and (abs(updates - round(updates)) > 1e-3 or round(updates) < 1):
        near = max(1, round(updates))
        problems.append(
            f"{flag('train.updates_per_step')} {train.updates_per_step!r}: gives {updates:g} updates per cycle of "
            f"{steps} env steps ({flag('env.num_envs')} {env.num_envs} x {flag('train.episodes_per_env')} "
            f"{train.episodes_per_env} x {flag('env.max_episode_steps')} {env.max_episode_steps}); it must give a "
            f"whole number >= 1, e.g. {near / steps:g} for {near}"
        )
    if steps is not None and valid("train.collect", "train.buffer_size") and train.collect and train.buffer_size < steps:
        problems.append(
            f"{flag('train.buffer_size')} {train.buffer_size}: must hold at least one cycle's episodes (>= {steps} transitions)"
        )
    bc = agent.lambda_bc is None or agent.lambda_bc > 0  # None: 1/N_D
    if valid("demo.path", "agent.lambda_bc", "train.collect") and demo.path is None and (bc or not train.collect):
        why = f"agent.lambda_bc={agent.lambda_bc}" if bc else "train.collect=False (offline BC)"
        problems.append(f"{flag('demo.path')}: {why} needs demonstrations: set --demo.path")
    if valid("demo.path", "demo.collect_missing", "env.task") and demo.path is not None and not Path(demo.path).exists():
        default = default_demo_path(env.task)
        if not (demo.collect_missing and Path(demo.path).resolve() == Path(default).resolve()):
            hint = (
                f"; {flag('demo.collect_missing')} makes only the task's default set, {default}" if demo.collect_missing else ""
            )
            problems.append(
                f"{flag('demo.path')} {demo.path}: does not exist; make it with `python -m demos.collect --task "
                f"{env.task} --episodes 100 --out {demo.path}`{hint}"
            )
    if valid("env.task", "env.reward") and env.task in FETCH_TASKS and env.reward != "sparse":
        problems.append(f"{flag('env.reward')} {env.reward}: {env.task} has only the sparse reward (step: stacking tasks)")
    if valid("env.task", "agent.actor") and agent.actor == "attention" and env.task not in STACK_TASKS:
        problems.append(f"{flag('agent.actor')} attention: attends over the blocks of a stacking task, {env.task} has none")
    if (
        valid("demo.reset_prob", "demo.path", "train.collect")
        and demo.reset_prob > 0
        and (demo.path is None or not train.collect)
    ):
        why = "set --demo.path" if demo.path is None else "it acts on training episodes (train.collect=False has none)"
        problems.append(f"{flag('demo.reset_prob')} {demo.reset_prob}: resets to demonstration states need demos; {why}")
    explore = cfg.explore
    if valid("agent.q_filter_return", "agent.q_filter") and agent.q_filter_return and not agent.q_filter:
        problems.append(f"{flag('agent.q_filter_return')}: changes the Q-filter; it needs {flag('agent.q_filter')}")
    annealed = explore.random_eps_end is not None
    if valid("explore.random_eps_end", "explore.anneal_steps") and annealed and explore.anneal_steps == 0:
        problems.append(
            f"{flag('explore.random_eps_end')} {explore.random_eps_end}: anneals over {flag('explore.anneal_steps')} env steps; "
            "set it >= 1"
        )
    if valid("demo.curriculum", "demo.reset_prob") and demo.curriculum == "reverse" and demo.reset_prob == 0:
        problems.append(
            f"{flag('demo.curriculum')} reverse: orders resets to demonstration states; set "
            f"{flag('demo.reset_prob')} > 0 (the share of training episodes that start from one)"
        )
    if (
        valid("demo.curriculum", "train.collector", "env.parallel")
        and demo.curriculum == "reverse"
        and (train.collector == "ray" or env.parallel)
    ):
        what = f"{flag('train.collector')} ray" if train.collector == "ray" else f"{flag('env.parallel')}"
        problems.append(
            f"{flag('demo.curriculum')} reverse: with {what} every worker would run a schedule of its own, which the "
            f"run cannot save; use {flag('train.collector')} sync or async without {flag('env.parallel')}"
        )
    if valid("log.method", "agent.init_actor") and cfg.log.method == "bc_her" and agent.init_actor is None:
        problems.append(
            f"{flag('agent.init_actor')}: method bc_her starts from a BC policy: pass --agent.init-actor runs/<bc_run_id>/best.pt"
        )
    # her and bc_her train on their own episodes only: a demo set would be replayed without BC (that is
    # no-bc), and the run would still be reported as her / bc_her
    if valid("log.method", "demo.path") and cfg.log.method in ("her", "bc_her") and demo.path is not None:
        problems.append(
            f"{flag('demo.path')} {demo.path}: method {cfg.log.method} uses no demonstrations in training (its demo "
            f"rows would be replayed without BC, the no-bc ablation, under the name {cfg.log.method}); drop "
            f"{flag('demo.path')}, use a no-bc preset, or name the variant with {flag('log.method')}"
        )
    if valid("agent.init_actor") and agent.init_actor is not None and not Path(agent.init_actor).is_file():
        problems.append(f"{flag('agent.init_actor')} {agent.init_actor}: no checkpoint at {agent.init_actor}")
    if (
        valid("log.resume", "log.out_dir")
        and cfg.log.resume is not None
        and not (Path(cfg.log.out_dir) / cfg.log.resume).is_dir()
    ):
        problems.append(
            f"{flag('log.resume')} {cfg.log.resume}: no run directory {Path(cfg.log.out_dir) / cfg.log.resume} "
            f"(runs are in {flag('log.out_dir')} {cfg.log.out_dir})"
        )
    if valid("train.device"):
        try:
            device = torch.device(cfg.train.device)
        except RuntimeError:
            problems.append(f"{flag('train.device')} {cfg.train.device!r}: not a torch device (cpu, cuda, cuda:1, ...)")
        else:
            if device.type == "cuda" and not torch.cuda.is_available():
                problems.append(f"{flag('train.device')} {cfg.train.device}: no CUDA device is available here")
    return problems
