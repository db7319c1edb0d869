"""Presets per task: baselines' single-worker defaults and the paper's hyperparameters."""

from __future__ import annotations

import dataclasses

from recipes.config import AgentConfig, Config, DemoConfig, EnvConfig, ExploreConfig, TrainConfig

TASKS = {
    "reach": "FetchReach-v4",
    "push": "FetchPush-v4",
    "slide": "FetchSlide-v4",
    "pick-and-place": "FetchPickAndPlace-v4",
}


def baselines(task: str) -> Config:
    """openai/baselines ``her`` defaults with one MPI worker: 3x256, batch 256, 2 episodes and
    40 updates per cycle, 50 cycles per epoch, gaussian noise 0.2, random actions 0.3."""
    return Config(env=EnvConfig(task=task, num_envs=2))


def paper(task: str) -> Config:
    """Nair et al. (2018), Training Details: 4x256, batch N=1024, uniform +-10% noise, random
    actions with p=0.1, L2 regularisation 5e-3, Adam 1e-3, gamma 0.98."""
    return Config(
        env=EnvConfig(task=task, num_envs=2),
        agent=AgentConfig(hidden=(256, 256, 256, 256), weight_decay=5e-3),
        explore=ExploreConfig(noise="uniform", noise_scale=0.1, random_eps=0.1),
        train=TrainConfig(batch_size=1024),
    )


def ours(task: str, demo_path: str) -> Config:
    """The paper's method ("Ours"): its hyperparameters, N_D=128 demo rows per batch relabelled by
    HER, actor loss 1e-3 * RL + (1/N_D) * Q-filtered BC."""
    cfg = paper(task)
    cfg.demo = DemoConfig(path=demo_path, batch_size=128)
    cfg.agent = dataclasses.replace(cfg.agent, lambda_rl=1e-3, lambda_bc=1.0 / 128, q_filter=True)
    cfg.log = dataclasses.replace(cfg.log, method="ours")
    return cfg


def reach_ci() -> Config:
    """A few-minute FetchReach run that must reach 90% success (used by the CI learning test)."""
    cfg = baselines("FetchReach-v4")
    cfg.train = dataclasses.replace(cfg.train, epochs=10, cycles=10, target_success=0.9)
    return cfg


def presets() -> dict[str, tuple[str, Config]]:
    out: dict[str, tuple[str, Config]] = {}
    for short, task in TASKS.items():
        out[f"{short}-baselines"] = (f"{task}, " + baselines.__doc__.split(":")[0].strip(), baselines(task))
        out[f"{short}-paper"] = (f"{task}, Nair et al. (2018) hyperparameters", paper(task))
        demo_path = f"demos/data/{short.replace('-', '_')}_100"
        out[f"{short}-ours"] = (
            f"{task}, the paper's method with the demo set in {demo_path} (make it with python -m demos.collect)",
            ours(task, demo_path),
        )
    out["reach-ci"] = ("FetchReach-v4, short run that stops at 90% eval success", reach_ci())
    return out
