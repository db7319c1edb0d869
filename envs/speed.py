"""Env steps per second of the stacking tasks, next to FetchPickAndPlace-v4 measured in the same run.

    python -m envs.speed [--steps 1000] [--rounds 3] [--torchrl]

One process, one thread, uniform random actions, resets at the time limit (counted in the time).
The tasks are measured in interleaved rounds and the median round is printed, with the ratio to
PickAndPlace, so that a loaded machine still gives comparable numbers. ``--torchrl`` also times
``make_fetch_env(task, num_envs=1)`` (the TensorDict bookkeeping included).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import torch
import tyro

import envs  # noqa: F401  (registers FetchStack*)
from torchrl_demo.envs import make_fetch_env
from torchrl_demo.envs.stack_layout import MAX_STACK_BLOCKS, stack_task_id


def _gym_steps_per_s(env, steps: int, rng: np.random.Generator) -> float:
    env.reset(seed=int(rng.integers(1 << 31)))
    actions = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def _torchrl_steps_per_s(env, steps: int) -> float:
    env.rollout(2, break_when_any_done=False)  # warm up
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return steps / (time.perf_counter() - start)


@dataclasses.dataclass
class Args:
    """The command line of ``python -m envs.speed``."""

    steps: int = 1000
    """steps per task and round"""
    rounds: int = 3
    """interleaved rounds (the median round is printed)"""
    torchrl: bool = False
    """also time make_fetch_env(task, num_envs=1)"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``)."""
    args = tyro.cli(Args, args=argv, prog="python -m envs.speed", description=__doc__, config=(tyro.conf.FlagCreatePairsOff,))
    if args.steps < 1 or args.rounds < 1:
        print(
            f"python -m envs.speed: error: --steps and --rounds must be >= 1, got {args.steps}, {args.rounds}.", file=sys.stderr
        )
        raise SystemExit(2)
    return args


def main(argv: list[str] | None = None) -> None:
    args = cli(argv)
    torch.set_num_threads(1)
    gym.register_envs(gymnasium_robotics)
    tasks = ["FetchPickAndPlace-v4"] + [stack_task_id(n) for n in range(1, MAX_STACK_BLOCKS + 1)]
    gym_envs = {t: gym.make(t) for t in tasks}
    rl_envs = {}
    if args.torchrl:
        rl_envs = {t: make_fetch_env(t, num_envs=1, seed=0) for t in tasks}
    rng = np.random.default_rng(0)
    raw = {t: [] for t in tasks}
    rl = {t: [] for t in tasks}
    for _ in range(args.rounds):
        for t in tasks:
            raw[t].append(_gym_steps_per_s(gym_envs[t], args.steps, rng))
            if args.torchrl:
                rl[t].append(_torchrl_steps_per_s(rl_envs[t], args.steps))
    ref = float(np.median(raw[tasks[0]]))
    header = f"{'task':22s} {'gym steps/s':>12s} {'vs PickAndPlace':>16s}"
    print(header + (f" {'make_fetch_env':>15s}" if args.torchrl else ""))
    for t in tasks:
        med = float(np.median(raw[t]))
        line = f"{t:22s} {med:12.0f} {med / ref:16.2f}"
        if args.torchrl:
            line += f" {float(np.median(rl[t])):15.0f}"
        print(line)


if __name__ == "__main__":
    main()
