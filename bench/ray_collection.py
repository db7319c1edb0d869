"""Collection alone on Ray (learner off): env steps/s with 1 and with 2 local workers, side by side.

Each measurement builds :func:`torchrl_demo.collectors.make_ray_collector` (sync mode, as the
recipe uses it) with ``W`` workers on one local Ray head, each worker a TorchRL ``Collector`` over
its own batched Fetch env (``--envs-per-worker`` copies, 1 torch thread), running the recipe's
exploring policy (MLP actor of ``--hidden`` widths + ``GoalExploration``). It takes one batch to
warm up (actor start, first resets), then times ``--batches`` batches of ``W x envs x episodes x T``
env steps each; after every batch the learner's weights are sent again
(``update_policy_weights_()``, as the recipe does each cycle; ``--no-weight-sync`` leaves it out).
Nothing is learned: the wall time is collection, the transfer of each batch to this process and
the weight sync.

The worker counts are measured in alternating order over ``--rounds`` (1, 2, then 2, 1, ...), so a
drift of the machine's load hits both; the ratio of each round's pair, and of the medians, is
printed. ``--in-process`` adds TorchRL's in-process ``Collector`` on one worker's env (no Ray) as
the peer that tells Ray's own cost per batch.

    python bench/ray_collection.py                                # FetchPickAndPlace-v4, 2 envs/worker, 3 rounds x 20 batches
    python bench/ray_collection.py --rounds 1 --batches 2 --hidden 64   # a quick check that it runs
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import torch  # noqa: E402
import tyro  # noqa: E402
from tensordict.nn import TensorDictSequential  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402

from torchrl_demo.collectors import (  # noqa: E402
    make_ray_collector,
    ray_init_config,
    worker_env_fns,
    worker_explore_seeds,
)
from torchrl_demo.envs import make_fetch_env  # noqa: E402
from torchrl_demo.modules import GoalExploration, make_actor_critic  # noqa: E402
from torchrl_demo.trainers import SeedTree  # noqa: E402

T = 50  # Fetch episodes are 50 steps, never terminated early


def _policy(task: str, hidden: tuple[int, ...], seeds):
    probe = make_fetch_env(task, num_envs=1)
    obs, act = probe.observation_spec_unbatched, probe.action_spec_unbatched
    probe.close()
    policy, _, _ = make_actor_critic(
        obs["observation"].shape[-1], obs["desired_goal"].shape[-1], act.space.low, act.space.high, hidden=hidden
    )
    exploration = GoalExploration(act.space.low, act.space.high, generator=seeds.generator("explore"))
    return TensorDictSequential(policy, exploration)


def measure_ray(args, workers: int) -> dict:
    """Env steps/s of ``workers`` Ray workers over ``args.batches`` batches after one warm-up batch."""
    seeds = SeedTree(args.seed)
    per_worker = args.envs_per_worker * args.episodes * T
    frames = workers * per_worker
    t_build = time.perf_counter()
    collector = make_ray_collector(
        worker_env_fns(args.task, seeds=seeds, num_workers=workers, num_envs=args.envs_per_worker),
        _policy(args.task, tuple(args.hidden), seeds),
        frames_per_batch=frames,
        total_frames=frames * (args.batches + 1),
        num_workers=workers,
        episode_frames=args.envs_per_worker * T,
        explore_seeds=worker_explore_seeds(seeds, workers),
        torch_threads=1,
    )
    try:
        batches = iter(collector)
        next(batches)  # warm-up: the actors' first resets and first transfer
        build_s = time.perf_counter() - t_build
        start = time.perf_counter()
        for _ in range(args.batches):
            batch = next(batches)
            if batch.numel() != frames:
                raise RuntimeError(f"bench: a batch of {batch.numel()} env steps, expected {frames}")
            if not args.no_weight_sync:
                collector.update_policy_weights_()
        wall = time.perf_counter() - start
    finally:
        collector.shutdown()
    return {"steps_per_s": frames * args.batches / wall, "wall_s": wall, "build_s": build_s}


def measure_in_process(args) -> dict:
    """The peer: TorchRL's in-process ``Collector`` on one worker's env, same batches."""
    seeds = SeedTree(args.seed)
    frames = args.envs_per_worker * args.episodes * T
    env = worker_env_fns(args.task, seeds=seeds, num_workers=1, num_envs=args.envs_per_worker)[0]()
    collector = Collector(
        env,
        _policy(args.task, tuple(args.hidden), seeds),
        frames_per_batch=frames,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    try:
        batches = iter(collector)
        next(batches)
        start = time.perf_counter()
        for _ in range(args.batches):
            next(batches)
        wall = time.perf_counter() - start
    finally:
        collector.shutdown()
    return {"steps_per_s": frames * args.batches / wall, "wall_s": wall}


@dataclasses.dataclass
class Args:
    """The command line of ``bench/ray_collection.py``."""

    task: str = "FetchPickAndPlace-v4"
    """Fetch task"""
    envs_per_worker: int = 2
    """env copies stepped in turn by each worker"""
    episodes: int = 5
    """episodes per env copy per batch"""
    batches: int = 20
    """timed batches per measurement"""
    rounds: int = 3
    """rounds of (1 worker, 2 workers) in alternating order"""
    hidden: list[int] = dataclasses.field(default_factory=lambda: [256, 256, 256])
    """actor widths"""
    seed: int = 0
    """seed of the envs and the exploration"""
    no_weight_sync: bool = False
    """do not send the weights after each batch"""
    in_process: bool = False
    """also time the in-process Collector (no Ray)"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``), checked: a bad value exits with status 2."""
    prog = "python bench/ray_collection.py"
    args = tyro.cli(Args, args=argv, prog=prog, description=__doc__, config=(tyro.conf.FlagCreatePairsOff,))
    for name in ("envs_per_worker", "episodes", "batches", "rounds"):
        if getattr(args, name) < 1:
            print(f"{prog}: error: --{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}", file=sys.stderr)
            raise SystemExit(2)
    return args


def main(argv: list[str] | None = None) -> dict:
    args = cli(argv)
    import ray  # noqa: PLC0415 (optional extra)

    torch.set_num_threads(1)
    counts = (1, 2)
    print(
        f"{args.task}: {args.envs_per_worker} envs/worker, {args.episodes} episodes/env/batch, {args.batches} "
        f"timed batches, {args.rounds} rounds, actor {args.hidden}, weight sync {'off' if args.no_weight_sync else 'on'}; "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    ray.init(**ray_init_config(None, num_cpus=max(counts) + 1))  # one head for every measurement
    rates: dict[int, list[float]] = {w: [] for w in counts}
    pairs, in_process = [], []
    try:
        for r in range(args.rounds):
            order = counts if r % 2 == 0 else counts[::-1]
            for w in order:
                out = measure_ray(args, w)
                rates[w].append(out["steps_per_s"])
                print(
                    f"round {r + 1}: {w} worker(s): {out['steps_per_s']:8.0f} env steps/s "
                    f"({out['steps_per_s'] / w:.0f} per worker; {out['wall_s']:.1f} s timed, "
                    f"start + warm-up batch {out['build_s']:.1f} s)",
                    flush=True,
                )
            pairs.append(rates[2][-1] / rates[1][-1])
            if args.in_process:
                out = measure_in_process(args)
                in_process.append(out["steps_per_s"])
                print(f"round {r + 1}: in-process Collector: {out['steps_per_s']:8.0f} env steps/s", flush=True)
    finally:
        ray.shutdown()
    med = {w: statistics.median(v) for w, v in rates.items()}
    print(f"\nmedian env steps/s: 1 worker {med[1]:.0f}, 2 workers {med[2]:.0f} ({med[2] / 2:.0f} per worker)")
    print(
        f"ratio 2 workers / 1 worker: {med[2] / med[1]:.2f}x (per round: {', '.join(f'{p:.2f}' for p in pairs)}; target >= 1.6x)"
    )
    result = {"median": med, "ratio": med[2] / med[1], "pairs": pairs}
    if in_process:
        ip = statistics.median(in_process)
        print(f"in-process Collector (no Ray): {ip:.0f} env steps/s; 1 Ray worker / in-process: {med[1] / ip:.2f}x")
        result["in_process"] = ip
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")
    return result


if __name__ == "__main__":
    main()
