"""Presets per task: baselines' single-worker defaults and the paper's hyperparameters."""

from __future__ import annotations

import dataclasses

from recipes.config import AgentConfig, Config, EnvConfig, ExploreConfig, TrainConfig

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
    out["reach-ci"] = ("FetchReach-v4, short run that stops at 90% eval success", reach_ci())
    return out
