"""Env steps per second of the stacking tasks (and FetchPickAndPlace-v4 as the reference), one
thread, random actions, gymnasium env only (no TorchRL wrapper, no demonstrator):

    python -m demos.env_speed --steps 2000

Steps of every task are interleaved in rounds, so that a machine whose load changes during the
run slows all tasks alike; the ratio to PickAndPlace is the number that carries over to another
machine.
"""

from __future__ import annotations

import argparse
import time


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="steps per task")
    parser.add_argument("--rounds", type=int, default=5, help="the steps of each task are split into this many rounds")
    default = ["FetchPickAndPlace-v4", *(f"FetchStack{n}-v0" for n in range(1, 7))]
    parser.add_argument("--tasks", nargs="*", default=default)
    args = parser.parse_args(argv)
    if args.steps < args.rounds or args.rounds < 1:
        parser.error(f"--steps ({args.steps}) must be >= --rounds ({args.rounds}) >= 1.")
    import gymnasium as gym
    import torch

    import envs  # noqa: F401  (registers FetchStack*)
    from torchrl_demo.envs.fetch import register_fetch_envs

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
