"""Presets: one per (task, method). The methods differ only by configuration (docs/guide.md).

Paper names (Nair et al. 2018, Fig. 3 and 5): ``her`` = "HER", ``ours`` = "Ours", ``bc`` =
"BC", ``bc-her`` = "BC+HER", ``no-bc`` = "No BC" (demo buffer only), ``no-qfilter`` = "No Q-Filter",
``no-her`` = "No HER", ``ours-resets`` = "Ours, Resets" (stacking). ``ours`` and its ablations use the
paper's exploration (not its L2, measured to stop learning: PAPER_WEIGHT_DECAY); ``ours-baselines`` is
Ours with baselines' exploration (the ``ours`` of the earlier scripted-demo results). The ``-paper`` presets use the
paper's network and batch sizes, and its L2.

Stacking presets ``stack{N}-{method}`` (N = 2..6, the paper's Table 1) run ``FetchStack{N}-v0``
(``--env.reward step``: ``FetchStack{N}Step-v0``) with episodes of ``50 * (N - 1)`` steps and the same
sizes as the Fetch presets (3x256, batch 256 + 128 demo rows, not the paper's 1024 + 128: an update
at batch 1152 costs 3-5x one at 384 on the project's 2-core CPUs, docs/differences.md); for N >= 4 the
actor is the paper's attention network (``--agent.actor``) and the critic its "larger network"
(:data:`LARGER_NETWORK`).
"""

from __future__ import annotations

import dataclasses

from recipes.config import TASKS, AgentConfig, Config, EnvConfig, ExploreConfig, LogConfig, TrainConfig, default_demo_path
from torchrl_demo.envs.fetch import max_episode_steps
from torchrl_demo.envs.stack_layout import STACK_TASKS, parse_stack_task, stack_task_id

# the stacking tasks of the paper's table (Stack1 starts solved: g_A is block A's start)
STACK_SIZES = range(2, 7)


def _with(cfg: Config, **sections) -> Config:
    """A copy of ``cfg`` with fields replaced, e.g. ``_with(cfg, agent={"lambda_bc": 0.0})``."""
    return dataclasses.replace(
        cfg, **{name: dataclasses.replace(getattr(cfg, name), **fields) for name, fields in sections.items()}
    )


def her(task: str) -> Config:
    """DDPG+HER, openai/baselines ``her`` defaults with one MPI worker: 3x256, batch 256, 2 episodes and
    40 updates per cycle, 50 cycles per epoch, gaussian noise 0.2, random actions 0.3; the fast loop
    (docs/performance.md): episodes collected in a worker process during the updates, bfloat16 matrix
    products where the hardware has bfloat16 units (``--train.precision auto``; ``--train.collector sync
    --train.precision float32`` is the synchronous float32 loop)."""
    return Config(
        env=EnvConfig(task=task, num_envs=2, max_episode_steps=max_episode_steps(task)),
        agent=AgentConfig(hidden=LARGER_NETWORK) if task in STACK_TASKS and parse_stack_task(task)[0] >= 4 else AgentConfig(),
        train=TrainConfig(collector="async", precision="auto"),
    )


# "For stacking 4 blocks or more, we use an attention mechanism for the actor and a larger network": the
# critic (and an mlp actor, --agent.actor mlp) of N >= 4 blocks has 4 x 256 hidden layers, one more than the
# "4 layer networks with 256 hidden units" of the other tasks: the paper names no other size, and this is
# the size of its attention actor's network after the attention ("a 5 layer network with 256 hidden units").
LARGER_NETWORK = (256, 256, 256, 256)


# Nair et al. (2018), Training Details: "we sample random actions uniformly within the action space with
# probability 0.1 at every step, and the noise process N is uniform over +-10% of the maximum value of
# each action dimension"; "L2 regularization with the coefficient 5e-3" (Adam weight_decay on both
# networks: the gradient of tf's l2_regularizer(5e-3), docs/differences.md item 5). The ``ours`` presets
# leave the L2 out: measured on FetchPickAndPlace-v4 (docs/results.md, person-like demonstrations), with it the actor cannot
# fit the demonstrations (BC error 0.23-0.30 after 35,000 env steps against 0.07-0.09 without) and two
# seeds ended at 0.18 and 0.28 after 60,000 env steps, where the same runs without it learn.
PAPER_EXPLORATION = {"noise": "uniform", "noise_scale": 0.1, "random_eps": 0.1}
PAPER_WEIGHT_DECAY = 5e-3


def ours(task: str, base: Config | None = None) -> Config:
    """The paper's method: DDPG+HER, N_D=128 HER-relabelled demo rows in every batch (actor and critic
    updates), actor loss 1e-3 * RL + (1/N_D) * Q-filtered BC, the paper's exploration (uniform +-10 % noise,
    random actions with p = 0.1); not its L2 5e-3 (measured to stop learning, see PAPER_WEIGHT_DECAY;
    ``--agent.weight-decay 5e-3`` puts it back; ``ours-paper`` has it). Network and batch sizes
    are baselines' single-worker ones (3x256 hidden, i.e. the paper's "4 layer networks" read as 4 weight
    layers, as the authors' baselines fork; N = 256): N = 1024 halves the loop's speed here (``ours-paper``:
    N = 1024; docs/differences.md item 6). The demo set is made if missing."""
    cfg = base or her(task)
    return _with(
        cfg,
        demo={"path": default_demo_path(task), "batch_size": 128, "collect_missing": True},
        # lambda_bc None: 1/N_D, following demo.batch_size
        agent={"lambda_rl": 1e-3, "lambda_bc": None, "q_filter": True},
        explore=PAPER_EXPLORATION,
        log={"method": "ours"},
    )


def ours_baselines(task: str) -> Config:
    """Ours with openai/baselines' ``her`` exploration (Gaussian 0.2, random actions with p = 0.3), the
    defaults the paper's authors' baselines fork kept: the earlier ``ours`` preset (every earlier
    Ours result in docs/results.md ran with it)."""
    return _with(
        ours(task), explore={"noise": "gaussian", "noise_scale": 0.2, "random_eps": 0.3}, log={"method": "ours_baselines"}
    )


def no_bc(task: str) -> Config:
    """Ablation "No BC": the demo rows are replayed (critic and actor) but there is no BC loss."""
    return _with(ours(task), agent={"lambda_rl": 1.0, "lambda_bc": 0.0}, log={"method": "no_bc"})


def no_qfilter(task: str) -> Config:
    """Ablation "No Q-Filter": every demo row is cloned."""
    return _with(ours(task), agent={"q_filter": False}, log={"method": "no_qfilter"})


def no_her(task: str) -> Config:
    """Ablation "No HER": ours without hindsight relabelling (neither agent nor demo rows)."""
    return _with(ours(task), her={"k": 0.0}, log={"method": "no_her"})


def ours_resets(task: str) -> Config:
    """ "Ours, Resets": ours, and half of the training episodes start from a demonstration state with the
    demonstration's final achieved goal (the paper resets "some"; --demo.reset-prob); never in evaluation."""
    return _with(ours(task), demo={"reset_prob": 0.5}, log={"method": "ours_resets"})


def ours_reverse(task: str) -> Config:
    """ "Ours, Resets" with a reverse curriculum (an extension of the paper, after RFCL): half of the training
    episodes start from a demonstration state, each of the set's first 20 demonstrations at a start step that
    begins a tenth of the episode before its end and moves back by a tenth when 2 of the last 3 episodes from
    it succeeded (--demo.curriculum-*); the other half, and every evaluation, from the env's own reset."""
    return _with(ours_resets(task), demo={"curriculum": "reverse", "curriculum_demos": 20}, log={"method": "ours_reverse"})


def ours_twin(task: str) -> Config:
    """Ours with clipped double Q (an extension of the paper, as TD3): two critics, their minimum in the TD
    target, in the actor's Q(s, pi(s)) and on both sides of the Q-filter (--agent.critics 2; docs/results.md
    has what it changes)."""
    return _with(ours(task), agent={"critics": 2}, log={"method": "ours_twin"})


def ours_resets_twin(task: str) -> Config:
    """ "Ours, Resets" with clipped double Q (:func:`ours_twin`)."""
    return _with(ours_resets(task), agent={"critics": 2}, log={"method": "ours_resets_twin"})


def bc(task: str) -> Config:
    """ "BC": supervised regression of the demo actions (mean squared error, original goals), offline:
    no env steps; 20 epochs of 10 cycles of 40 updates on batches of 128 demo rows, evaluated per epoch."""
    return _with(
        ours(task),
        her={"k": 0.0},
        agent={"lambda_rl": 0.0, "lambda_bc": 1.0, "q_filter": False, "bc_reduction": "mean"},
        train={"collect": False, "epochs": 20, "cycles": 10},
        log={"method": "bc"},
    )


def bc_her(task: str) -> Config:
    """ "BC+HER": DDPG+HER whose actor starts from a bc run's policy; pass --agent.init-actor
    runs/<bc_run_id>/best.pt."""
    return _with(her(task), log={"method": "bc_her"})


def paper(task: str) -> Config:
    """DDPG+HER with Nair et al. (2018)'s Training Details: batch N=1024, uniform +-10% noise, random actions
    with p=0.1, L2 regularisation 5e-3, Adam 1e-3, gamma 0.98; its "4 layer networks with 256 hidden units"
    are 3x256 hidden and the output, as in every preset (N-layer networks are N weight layers)."""
    return Config(
        env=EnvConfig(task=task, num_envs=2, max_episode_steps=max_episode_steps(task)),
        agent=AgentConfig(weight_decay=PAPER_WEIGHT_DECAY),
        explore=ExploreConfig(**PAPER_EXPLORATION),
        train=TrainConfig(batch_size=1024, collector="async", precision="auto"),
        log=LogConfig(method="paper"),
    )


METHODS = {
    "her": her,
    "ours": ours,
    "bc": bc,
    "bc-her": bc_her,
    "no-bc": no_bc,
    "no-qfilter": no_qfilter,
    "no-her": no_her,
    "paper": paper,
    "ours-paper": lambda task: _with(ours(task, paper(task)), log={"method": "ours_paper"}),
    "ours-resets": ours_resets,
    "ours-reverse": ours_reverse,
    "ours-twin": ours_twin,
    "ours-resets-twin": ours_resets_twin,
    "ours-baselines": ours_baselines,
}
_DOCS = {
    "her": "DDPG+HER, openai/baselines' single-worker settings (paper: HER)",
    "ours": "the paper's method, Ours: + 128 demo rows per batch and the Q-filtered BC loss",
    "bc": "behaviour cloning on the demos only, offline (paper: BC)",
    "bc-her": "DDPG+HER from a BC actor, --agent.init-actor runs/<bc_run>/best.pt (paper: BC+HER)",
    "no-bc": "ablation No BC: demo rows replayed, no BC loss",
    "no-qfilter": "ablation No Q-Filter: BC on every demo row",
    "no-her": "ablation No HER: ours without hindsight relabelling",
    "paper": "DDPG+HER with the paper's hyperparameters (batch 1024, L2 5e-3)",
    "ours-paper": "the paper's method with its hyperparameters (batch 1024 + 128 demo rows, L2 5e-3)",
    "ours-resets": "the paper's Ours, Resets: ours + half of the training episodes start from a demo state",
    "ours-reverse": "ours-resets whose demo starts follow a reverse curriculum (an extension of the paper)",
    "ours-twin": "ours with clipped double Q, two critics as TD3 (an extension of the paper)",
    "ours-resets-twin": "ours-resets with clipped double Q (an extension of the paper)",
    "ours-baselines": "the paper's method with baselines' exploration (Gaussian 0.2, p=0.3)",
}
# The paper's stacking comparison (Table 1, Fig. 6-7).
STACK_METHODS = (
    "her",
    "ours",
    "ours-resets",
    "bc",
    "bc-her",
    "no-bc",
    "no-qfilter",
    "no-her",
    "ours-reverse",
    "ours-twin",
    "ours-resets-twin",
)


def reach_ci() -> Config:
    """A few-minute FetchReach run that must reach 90% success (used by the CI learning test)."""
    cfg = her("FetchReach-v4")
    cfg.train = dataclasses.replace(cfg.train, epochs=10, cycles=10, target_success=0.9)
    return cfg


def presets() -> dict[str, tuple[str, Config]]:
    out: dict[str, tuple[str, Config]] = {}
    for short, task in TASKS.items():
        for name, make in METHODS.items():
            out[f"{short}-{name}"] = (f"{task}: {_DOCS[name]}", make(task))
    for n in STACK_SIZES:
        task = stack_task_id(n)
        for name in STACK_METHODS:
            out[f"stack{n}-{name}"] = (
                f"{task} (--env.reward step: {stack_task_id(n, 'step')}): {_DOCS[name]}",
                METHODS[name](task),
            )
    out["reach-ci"] = ("FetchReach-v4, short run that stops at 90% eval success", reach_ci())
    return out
