"""Updates per second of the recipe's update step (torchrl_demo.trainers.update: GoalDDPGLoss, 3x256
actor and critic, Adam, HER replay + demo rows) at the batch sizes that matter, on the CPU and, when
one is present, on a GPU. Runs in about 2-4 minutes.

    python bench/update_speed.py                      # CPU (float32, bfloat16; 1 thread and all), GPU if any
    python bench/update_speed.py --updates 40 --repeats 3 --devices cpu cuda

Batches: 256 agent rows + 128 demo rows (the presets), 1024 + 128 (the paper), 4096 agent rows. The
replay storage is on the CPU in every case (sampling is fastest there and the envs write there);
with a GPU the sampled batches are moved to it, as ``--train.device cuda`` does. Each entry times
``--repeats`` blocks of ``--updates`` updates (one cycle: one draw per buffer, targets, steps, one
target update) after one warm-up block, and prints the median updates/s and the ratio to the float32
CPU entry with all threads of the same batch size, side by side in one run.
"""

from __future__ import annotations

import dataclasses
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tensordict import TensorDict  # noqa: E402
from torchrl.data import TensorDictReplayBuffer  # noqa: E402

from bench.her_sampling import ACT, GOAL, OBS, T  # noqa: E402  (FetchPush/PickAndPlace-shaped data)
from bench.her_sampling import episodes as her_episodes  # noqa: E402
from torchrl_demo.data import DemoMixReplayBuffer, HERSampler, PackedTensorStorage  # noqa: E402
from torchrl_demo.data.demos import make_demo_buffer  # noqa: E402
from torchrl_demo.envs import SparseGoalReward  # noqa: E402
from torchrl_demo.modules import make_actor_critic  # noqa: E402
from torchrl_demo.objectives import GoalDDPGLoss  # noqa: E402
from torchrl_demo.trainers import DDPGOptimizers, update  # noqa: E402

BATCHES = ((256, 128), (1024, 128), (4096, 0))


def episodes(n: int, seed: int) -> TensorDict:
    """bench/her_sampling.py's synthetic episodes, with the ``("next", "is_success")`` a demo set has."""
    td = her_episodes(n, torch.Generator().manual_seed(seed))
    td.set(("next", "is_success"), td.get(("next", "reward")) + 1)
    return td


def setup(device: str, agent_rows: int, demo_rows: int, buffer_episodes: int):
    torch.manual_seed(0)
    reward_fn = SparseGoalReward(0.05)
    buffer = TensorDictReplayBuffer(
        storage=PackedTensorStorage(buffer_episodes * T), sampler=HERSampler(reward_fn), batch_size=agent_rows
    )
    buffer.extend(episodes(buffer_episodes, 1))
    demos = make_demo_buffer(episodes(100, 2), reward_fn, batch_size=max(demo_rows, 1)) if demo_rows else None
    _, actor, critic = make_actor_critic(OBS, GOAL, -torch.ones(ACT), torch.ones(ACT), hidden=(256, 256, 256))
    loss = GoalDDPGLoss(
        actor, critic, target_range=(-50.0, 0.0), lambda_rl=1e-3 if demos else 1.0, lambda_bc=None if demos else 0.0
    ).to(device)
    optim = DDPGOptimizers.adam(loss, actor_lr=1e-3, critic_lr=1e-3)
    return loss, optim, buffer, demos


def measure(device, threads, dtype, agent_rows, demo_rows, updates, repeats, buffer_episodes) -> float:
    torch.set_num_threads(threads)
    loss, optim, buffer, demos = setup(device, agent_rows, demo_rows, buffer_episodes)
    mix = DemoMixReplayBuffer(buffer, demos, batch_size=agent_rows, demo_batch_size=demo_rows)
    kwargs = dict(device=device, autocast=dtype)
    rates = []
    for r in range(repeats + 1):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        update(loss, optim, mix, updates, **kwargs)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        if r:  # the first block warms up
            rates.append(updates / (time.perf_counter() - t))
    return statistics.median(rates)


PROG = "python bench/update_speed.py"


@dataclasses.dataclass
class Args:
    """The command line of ``bench/update_speed.py``."""

    updates: int = 40
    """updates per timed block (one cycle)"""
    repeats: int = 3
    """timed blocks per entry (median)"""
    buffer_episodes: int = 2000
    """episodes of 50 steps in the agent buffer"""
    devices: list[str] = dataclasses.field(default_factory=lambda: ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    """devices to time"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``), checked: a bad value exits with status 2."""
    args = tyro.cli(Args, args=argv, prog=PROG, description=__doc__)
    problem = None
    if any(d.startswith("cuda") for d in args.devices) and not torch.cuda.is_available():
        problem = "--devices cuda: no CUDA device here"
    elif not args.devices:
        problem = "--devices: give at least one device"
    for name in ("updates", "repeats", "buffer_episodes"):
        if problem is None and getattr(args, name) < 1:
            problem = f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1"
    if problem is not None:
        print(f"{PROG}: error: {problem}", file=sys.stderr)
        raise SystemExit(2)
    return args


def main(argv: list[str] | None = None) -> int:
    args = cli(argv)
    cores = torch.get_num_threads()
    print(
        f"machine: {platform.processor() or platform.machine()}, {cores} torch threads available, torch {torch.__version__}"
        + (f", GPU {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ", no GPU")
    )
    entries = []
    for device in args.devices:
        for dtype in (None, torch.bfloat16):
            for threads in (1, cores) if device == "cpu" and cores > 1 else (cores,):
                entries.append((device, threads, dtype))
    print(f"{'batch':>12} {'device':>6} {'threads':>7} {'precision':>9} {'updates/s':>10} {'vs cpu f32 all':>14}")
    for agent_rows, demo_rows in BATCHES:
        rates = {
            e: measure(e[0], e[1], e[2], agent_rows, demo_rows, args.updates, args.repeats, args.buffer_episodes) for e in entries
        }
        base = rates[("cpu", cores, None)] if ("cpu", cores, None) in rates else None
        for (device, threads, dtype), rate in rates.items():
            name = "bfloat16" if dtype is not None else "float32"
            ratio = f"{rate / base:.2f}x" if base else "-"
            print(f"{agent_rows:>7}+{demo_rows:<4} {device:>6} {threads:>7} {name:>9} {rate:>10.1f} {ratio:>14}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
