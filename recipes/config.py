"""Typed configuration of the DDPG+HER recipe (every field is a CLI flag; see ``--help``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal


@dataclass
class EnvConfig:
    task: Literal["FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4"] = "FetchPush-v4"
    """gymnasium-robotics Fetch task id."""
    num_envs: int = 2
    """Training envs stepped together; episodes per cycle = num_envs * episodes_per_env (baselines' rollout_batch_size=2)."""
    parallel: bool = False
    """Step the training envs in worker processes (ParallelEnv) instead of in this process (SerialEnv)."""
    max_episode_steps: int = 50
    """Episode length T; must equal the task's time limit (50 on Fetch), checked at start."""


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
    """Target update: target <- polyak * target + (1 - polyak) * online, once per cycle."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    weight_decay: float = 0.0
    """L2 weight regularisation (Adam weight_decay) on both networks (the paper: 5e-3)."""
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


@dataclass
class ExploreConfig:
    noise: Literal["gaussian", "uniform"] = "gaussian"
    """Action noise: gaussian (baselines) or uniform (the paper)."""
    noise_scale: float = 0.2
    """Noise std (gaussian) or half-width (uniform), as a fraction of the action range's half-width."""
    random_eps: float = 0.3
    """Probability of a uniformly random action at each step."""


@dataclass
class DemoConfig:
    path: str | None = None
    """Demo set directory (format: demos/README.md; make one with `python -m demos.collect`); None: no demos."""
    batch_size: int = 128
    """Demo rows added to every batch (N_D), relabelled by their own HER sampler."""
    collect_missing: bool = False
    """If `path` does not exist, make it first: 100 episodes of the default scripted demonstrator, seed 0
    (python -m demos.collect --task TASK --episodes 100 --out PATH)."""


@dataclass
class TrainConfig:
    epochs: int = 50
    """Number of epochs (each: `cycles` cycles, then an evaluation)."""
    cycles: int = 50
    """Cycles per epoch (each: collect episodes, `updates_per_cycle` updates, one target update)."""
    episodes_per_env: int = 1
    """Episodes collected by each training env per cycle."""
    updates_per_cycle: int = 40
    """Gradient steps per cycle (baselines' n_batches)."""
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
    state_every: int = 1
    """Epochs between resumable states (replay buffer + checkpoint) in out_dir/<run_id>/state; 0: never.
    With 1, a resumed run's metrics have no gaps and no duplicates."""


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
    """Method tag logged with the run: her, ours, bc, bc_her, no_bc, no_qfilter, no_her (docs/guide.md)."""
    group: str | None = None
    """Group tag shared by the runs of one sweep (e.g. the seeds of a comparison); `report --group` selects it."""
    out_dir: str = "runs"
    """Local directory for checkpoints (one sub-directory per run)."""
    progress: bool = True
    """Show a tqdm progress bar."""
    video_every: int = 0
    """Epochs between evaluation videos (GIF of one deterministic episode, logged to MLflow); 0: none.
    Needs headless OpenGL: MUJOCO_GL=egl or osmesa."""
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
    log: LogConfig = field(default_factory=LogConfig)


# Options that may differ between a run and its resumption.
RESUMABLE_CHANGES = (
    "train.epochs", "train.target_success", "train.state_every", "log.progress", "log.resume", "log.video_every",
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
