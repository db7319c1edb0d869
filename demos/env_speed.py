"""Env steps per second of the stacking tasks (and FetchPickAndPlace-v4 as the reference), one
thread, random actions, gymnasium env only (no TorchRL wrapper, no demonstrator):

    python -m demos.env_speed --steps 2000

Steps of every task are interleaved in rounds, so that a machine whose load changes during the
run slows all tasks alike; the ratio to PickAndPlace is the number that carries over to another
machine.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import gymnasium as gym
import torch
import tyro

import envs  # noqa: F401  (registers FetchStack*)
from torchrl_demo.envs.fetch import register_fetch_envs

PROG = "python -m demos.env_speed"


@dataclasses.dataclass
class Args:
    """The command line of ``python -m demos.env_speed``."""

    steps: int = 2000
    """steps per task"""
    rounds: int = 5
    """the steps of each task are split into this many rounds"""
    tasks: tuple[str, ...] = ("FetchPickAndPlace-v4", *(f"FetchStack{n}-v0" for n in range(1, 7)))
    """the gymnasium ids to time"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``), checked: a bad value exits with status 2."""
    args = tyro.cli(Args, args=argv, prog=PROG, description=__doc__)
    if args.steps < args.rounds or args.rounds < 1:
        print(f"{PROG}: error: --steps ({args.steps}) must be >= --rounds ({args.rounds}) >= 1.", file=sys.stderr)
        raise SystemExit(2)
    return args


def main(argv: list[str] | None = None) -> dict[str, float]:
    args = cli(argv)
    torch.set_num_threads(1)
    register_fetch_envs()
    made = {task: gym.make(task) for task in args.tasks}
    seconds = dict.fromkeys(args.tasks, 0.0)
    for task, env in made.items():
        env.reset(seed=0)
        env.action_space.seed(0)
    per_round = args.steps // args.rounds
    for _ in range(args.rounds):
        for task, env in made.items():
            actions = [env.action_space.sample() for _ in range(per_round)]
            start = time.perf_counter()
            for action in actions:
                _, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    env.reset()
            seconds[task] += time.perf_counter() - start
    rates = {task: per_round * args.rounds / s for task, s in seconds.items()}
    ref = rates.get("FetchPickAndPlace-v4")
    for task, rate in rates.items():
        print(f"{task:24s} {rate:7.0f} steps/s" + (f"  ({rate / ref:.2f} x PickAndPlace)" if ref else ""))
    return rates


if __name__ == "__main__":
    main()
