"""HER replay cost, side by side: ours vs torchrl.data.HERReplayBuffer vs SB3 HerReplayBuffer.

"ours" is ``HERSampler`` in a ``TensorDictReplayBuffer`` over ``PackedTensorStorage`` (the
recipe's buffer); "ours on LazyTensorStorage" is the same sampler over TorchRL's default
storage. Each buffer is filled with FetchPush-shaped transitions (observation 25, goals 3,
action 4, episodes of 50 steps, each state's achieved goal the next row's), then timed in two
patterns, one after the other on the same buffer:

* training (the headline): as a training cycle does, 1 write of one episode batch (2 envs x 50
  steps), then 40 x ``sample(1024)``. Reported per cycle: the write, the mean sample (whatever a
  buffer does lazily after a write is paid by the first sample) and the whole cycle;
* every sample after a write: the write, then one ``sample(1024)``, which charges any per-write
  work (torchrl's rescan of the storage) to every sample. Not what training does.

Prints medians over cycles / iterations of this process's CPU time (``time.process_time``: on a
shared machine wall time also counts waiting for a core) and ratios (peer / ours, same size and
pattern).

    python bench/her_sampling.py                 # 1M and 10k buffers (~2-3 minutes)
    python bench/her_sampling.py --sizes 100000  # other sizes
    python bench/her_sampling.py --skip sb3      # without the optional SB3 peer

SB3 (``pip install -e '.[bench]'``) needs a Fetch env for ``compute_reward``; it is filled by
writing its arrays directly (``add`` of 1M steps one by one would take minutes), then written
with ``add`` in the timed loops, as in training.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
import traceback
from typing import Literal

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import torch
import tyro
from tensordict import TensorDict
from torchrl.data import HERReplayBuffer, LazyTensorStorage, TensorDictReplayBuffer

from torchrl_demo.data import HERSampler, PackedTensorStorage
from torchrl_demo.envs import SparseGoalReward

OBS, GOAL, ACT, T, N_ENVS, BATCH, SAMPLES_PER_WRITE = 25, 3, 4, 50, 2, 1024, 40
OURS = "ours"
# CPU time of this process (torch runs 1 thread by default here): on a machine shared with other
# jobs, wall time also counts the time the process waits for a core.
clock = time.process_time


def episodes(n_episodes: int, gen: torch.Generator) -> TensorDict:
    """``n_episodes`` flat episodes of FetchPush-shaped random data: states s_0..s_T per episode,
    so ``("next", x)`` of a row is ``x`` of the next row, as a collector writes them."""
    n = n_episodes * T
    done = torch.zeros(n_episodes, T, 1, dtype=torch.bool)
    done[:, -1] = True

    def states(dim):
        s = torch.rand(n_episodes, T + 1, dim, generator=gen)
        return s[:, :-1].reshape(n, dim), s[:, 1:].reshape(n, dim)

    obs, next_obs = states(OBS)
    ag, next_ag = states(GOAL)
    goal = torch.rand(n_episodes, 1, GOAL, generator=gen).expand(n_episodes, T, GOAL).reshape(n, GOAL)
    return TensorDict(
        {
            "observation": obs,
            "achieved_goal": ag,
            "desired_goal": goal,
            "action": torch.rand(n, ACT, generator=gen),
            "next": {
                "observation": next_obs,
                "achieved_goal": next_ag,
                "desired_goal": goal.clone(),
                "reward": -torch.ones(n, 1),
                "done": done.reshape(n, 1),
                "truncated": done.reshape(n, 1).clone(),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        batch_size=[n],
    )


def fill_td_buffer(rb, size: int, gen, chunk_episodes: int) -> None:
    filled = 0
    while filled < size:
        k = min(chunk_episodes, (size - filled) // T)
        rb.extend(episodes(k, gen))
        filled += k * T


def training_pattern(write, sample, cycles: int) -> dict[str, list[float]]:
    """``cycles`` x (1 write, then SAMPLES_PER_WRITE samples): per-cycle seconds."""
    out = {"extend": [], "sample": [], "cycle": []}
    for _ in range(cycles):
        t0 = clock()
        write()
        t1 = clock()
        for _ in range(SAMPLES_PER_WRITE):
            sample()
        t2 = clock()
        out["extend"].append(t1 - t0)
        out["sample"].append((t2 - t1) / SAMPLES_PER_WRITE)
        out["cycle"].append(t2 - t0)
    return out


def every_sample_pattern(write, sample, iters: int) -> dict[str, list[float]]:
    """``iters`` x (1 write, then 1 sample): seconds of each."""
    out = {"extend": [], "sample": []}
    for _ in range(iters):
        t0 = clock()
        write()
        t1 = clock()
        sample()
        out["extend"].append(t1 - t0)
        out["sample"].append(clock() - t1)
    return out


def cycling(batches):
    i = iter(range(10**9))
    return lambda: batches[next(i) % len(batches)]


def setup_ours(size: int, writes: int, gen, storage_cls=PackedTensorStorage):
    rb = TensorDictReplayBuffer(storage=storage_cls(size), sampler=HERSampler(SparseGoalReward(0.05), k=4), batch_size=BATCH)
    fill_td_buffer(rb, size, gen, chunk_episodes=2000)
    rb.sample()  # reads the layout of the prefill once
    new = cycling([episodes(N_ENVS, gen) for _ in range(8)])
    return lambda: rb.extend(new()), rb.sample, rb


def setup_ours_lazy(size: int, writes: int, gen):
    return setup_ours(size, writes, gen, storage_cls=LazyTensorStorage)


def setup_torchrl(size: int, writes: int, gen):
    reward = SparseGoalReward(0.05)

    def reward_fn(td):
        return reward(td["next", "achieved_goal"], td["desired_goal"]).unsqueeze(-1)

    # As correct as it allows: goals from ("next", "achieved_goal") = ag(s_{t+1}) .. ag(s_T).
    # It crashes when successive extends differ in size, so it is filled with writes of the
    # same size as the timed ones; it crashes once the full storage is written again, so the
    # prefill leaves room for every timed write.
    rows = N_ENVS * T
    if writes + 2 > size // rows:
        raise ValueError(f"torchrl's buffer of {size} rows cannot take {writes} timed writes of {rows} rows before it is full")
    rb = HERReplayBuffer(
        reward_fn=reward_fn,
        her_ratio=0.8,
        strategy="future",
        achieved_goal_key=("next", "achieved_goal"),
        storage=LazyTensorStorage(size),
        batch_size=BATCH,
    )
    fill_td_buffer(rb, size - (writes + 2) * rows, gen, chunk_episodes=N_ENVS)
    rb.sample()
    new = cycling([episodes(N_ENVS, gen) for _ in range(8)])
    return lambda: rb.extend(new()), rb.sample, rb


def torchrl_full_rewrite(size: int, gen) -> str:
    """Fills torchrl's HERReplayBuffer completely, writes once more, samples: what happens."""
    reward = SparseGoalReward(0.05)
    rb = HERReplayBuffer(
        reward_fn=lambda td: reward(td["next", "achieved_goal"], td["desired_goal"]).unsqueeze(-1),
        achieved_goal_key=("next", "achieved_goal"),
        storage=LazyTensorStorage(size),
        batch_size=BATCH,
    )
    fill_td_buffer(rb, size, gen, chunk_episodes=N_ENVS)
    rb.sample()
    try:
        rb.extend(episodes(N_ENVS, gen))
        rb.sample()
    except Exception as err:
        return f"CRASHED: {type(err).__name__}: {err}"
    return "ok"


def setup_sb3(size: int, writes: int, gen):
    from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: PLC0415 (optional extra)
    from stable_baselines3.her import HerReplayBuffer  # noqa: PLC0415 (optional extra)

    gym.register_envs(gymnasium_robotics)
    venv = DummyVecEnv([lambda: gym.make("FetchPush-v4")] * N_ENVS)
    rb = HerReplayBuffer(
        size,
        venv.observation_space,
        venv.action_space,
        env=venv,
        n_envs=N_ENVS,
        n_sampled_goal=4,
        goal_selection_strategy="future",
    )
    rng = np.random.default_rng(0)
    per_env = rb.buffer_size  # SB3 stores [buffer_size // n_envs, n_envs]
    for obs in (rb.observations, rb.next_observations):
        for arr in obs.values():
            arr[:] = rng.random(arr.shape, dtype=np.float32)
    rb.actions[:] = rng.random(rb.actions.shape, dtype=np.float32)
    starts = (np.arange(per_env) // T) * T
    rb.ep_start[:] = starts[:, None]
    rb.ep_length[:] = np.minimum(T, per_env - starts)[:, None]
    rb.dones[:] = ((np.arange(per_env) % T) == T - 1)[:, None]
    rb.full, rb.pos = True, 0
    rb._current_ep_start[:] = 0

    step_obs = {k: rng.random((N_ENVS, *space.shape), dtype=np.float32) for k, space in venv.observation_space.spaces.items()}
    action = rng.random((N_ENVS, ACT), dtype=np.float32)
    reward = -np.ones(N_ENVS, dtype=np.float32)
    infos = [{"is_success": 0.0} for _ in range(N_ENVS)]

    def write():
        for t in range(T):
            done = np.full(N_ENVS, t == T - 1)
            rb.add(step_obs, step_obs, action, reward, done, infos)

    return write, lambda: rb.sample(BATCH), venv


def storage_read(size: int, iters: int, gen) -> list[float]:
    """The storage part of a sample: ``PackedTensorStorage.get`` of 1024 random rows."""
    storage = PackedTensorStorage(size)
    chunk = 100_000 if size >= 100_000 else size
    for start in range(0, size, chunk):
        storage.set(torch.arange(start, start + chunk), episodes(chunk // T, gen))
    times = []
    for _ in range(iters):
        index = torch.randint(size, (BATCH,), generator=gen)
        t0 = clock()
        storage.get(index)
        times.append(clock() - t0)
    return times


def rebuild_sample(rb) -> float:
    """Seconds of the first sample after a write the sampler did not see (a rebuild: one pass)."""
    row = torch.arange(1)
    rb.storage.set(row, rb.storage.get(row), set_cursor=False)
    t0 = clock()
    rb.sample()
    return clock() - t0


def ms(values) -> float:
    return statistics.median(values) * 1e3


@dataclasses.dataclass
class Args:
    """The command line of ``bench/her_sampling.py``."""

    sizes: list[int] = dataclasses.field(default_factory=lambda: [1_000_000, 10_000])
    """buffer sizes (transitions)"""
    cycles: int = 15
    """training cycles (1 write + 40 samples) per buffer"""
    iters: int = 40
    """write-then-sample iterations per buffer"""
    threads: int = 1
    """torch threads"""
    skip: tuple[Literal["torchrl", "sb3"], ...] = ()
    """peers not to time"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``)."""
    return tyro.cli(Args, args=argv, prog="python bench/her_sampling.py", description=__doc__)


def main(argv: list[str] | None = None) -> None:
    args = cli(argv)
    torch.set_num_threads(args.threads)
    print(
        f"sample({BATCH}), writes of {N_ENVS} episodes x {T} steps; torch threads={args.threads}; "
        f"{args.cycles} training cycles then {args.iters} write-then-sample iterations per buffer"
    )
    peers = {
        OURS: setup_ours,
        "ours on LazyTensorStorage": setup_ours_lazy,
        "torchrl.HERReplayBuffer": setup_torchrl,
        "sb3.HerReplayBuffer": setup_sb3,
    }
    train: dict[tuple[str, int], dict[str, float]] = {}
    every: dict[tuple[str, int], dict[str, float]] = {}
    writes = args.cycles + args.iters
    for size in args.sizes:
        for name, setup in peers.items():
            if name.split(".")[0] in args.skip:
                continue
            gen = torch.Generator().manual_seed(0)
            try:
                write, sample, handle = setup(size, writes, gen)
                tr = training_pattern(write, sample, args.cycles)
                ev = every_sample_pattern(write, sample, args.iters)
            except Exception as err:  # report a peer's crash and go on with the others
                print(f"  {name:<26} size={size:>9,}: CRASHED: {type(err).__name__}: {err}".splitlines()[0])
                traceback.print_exc(limit=2)
                continue
            train[(name, size)] = {k: ms(v) for k, v in tr.items()}
            every[(name, size)] = {k: ms(v) for k, v in ev.items()}
            t, e = train[(name, size)], every[(name, size)]
            print(
                f"  {name:<26} size={size:>9,}: training cycle {t['cycle']:8.2f} ms (extend {t['extend']:6.3f}, "
                f"mean sample {t['sample']:6.3f}) | write-then-sample: extend {e['extend']:6.3f}, sample {e['sample']:6.3f} ms"
            )
            if name == OURS:
                print(f"  {'':<26} {'':>15}  first sample after an unseen write (rebuild): {rebuild_sample(handle) * 1e3:.1f} ms")
            if name.startswith("sb3"):
                handle.close()
        get = storage_read(size, args.iters, torch.Generator().manual_seed(0))
        every[("storage.get only", size)] = {"sample": ms(get)}
        print(f"  {'PackedTensorStorage.get':<26} size={size:>9,}: {ms(get):6.3f} ms")
    if "torchrl" not in args.skip:
        small = min(args.sizes)
        rewrite = torchrl_full_rewrite(small, torch.Generator().manual_seed(1))
        print(f"  torchrl.HERReplayBuffer    size={small:>9,}, full and written again: {rewrite}")

    def ratios(title, table, key):
        print(title)
        for (name, size), row in table.items():
            if name not in (OURS, "storage.get only") and (OURS, size) in table:
                print(f"  {name:<26} size={size:>9,}: {row[key] / table[(OURS, size)][key]:6.2f}x")

    ratios("HEADLINE, training pattern: time per cycle (1 write + 40 samples), peer / ours:", train, "cycle")
    ratios("training pattern, extend, peer / ours:", train, "extend")
    ratios("write before every sample (not what training does), sample, peer / ours:", every, "sample")
    ours = sorted(size for (name, size) in train if name == OURS)
    if len(ours) >= 2:
        lo, hi = ours[0], ours[-1]
        print(f"ours, training cycle, size {hi:,} vs {lo:,}: {train[(OURS, hi)]['cycle'] / train[(OURS, lo)]['cycle']:.2f}x")
        if ("storage.get only", hi) in every and ("storage.get only", lo) in every:
            own = {s: train[(OURS, s)]["sample"] - every[("storage.get only", s)]["sample"] for s in (hi, lo)}
            print(
                f"  of a mean sample, PackedTensorStorage.get: {every[('storage.get only', hi)]['sample']:.3f} vs "
                f"{every[('storage.get only', lo)]['sample']:.3f} ms; the rest (HER sampler): {own[hi]:.3f} vs {own[lo]:.3f} ms"
            )


if __name__ == "__main__":
    main()
