"""HER sampling cost, side by side: ours vs torchrl.data.HERReplayBuffer vs SB3 HerReplayBuffer.

"ours" is ``HERSampler`` in a ``TensorDictReplayBuffer`` over ``PackedTensorStorage`` (the
recipe's buffer); "ours on LazyTensorStorage" shows the same sampler over TorchRL's default
storage. Each buffer is filled with FetchPush-shaped transitions (observation 25, goals 3, action 4,
episodes of 50 steps), then, as in training, one episode batch (2 envs x 50 steps) is written
before each ``sample(1024)``; only ``sample`` is timed (its cost includes whatever the buffer
does lazily after a write). Prints medians and ratios.

    python bench/her_sampling.py                 # 1M and 10k buffers
    python bench/her_sampling.py --sizes 100000  # other sizes
    python bench/her_sampling.py --skip sb3      # without the optional SB3 peer

SB3 (``pip install -e '.[bench]'``) needs a Fetch env for ``compute_reward``; it is filled by
writing its arrays directly (``add`` of 1M steps one by one would take minutes), then written
with ``add`` in the timed loop, as in training.
"""

from __future__ import annotations

import argparse
import statistics
import time
import traceback

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_demo.data import HERSampler, PackedTensorStorage
from torchrl_demo.envs import SparseGoalReward

OBS, GOAL, ACT, T, N_ENVS, BATCH = 25, 3, 4, 50, 2, 1024


def episodes(n_episodes: int, gen: torch.Generator) -> TensorDict:
    """``n_episodes`` flat episodes of FetchPush-shaped random data."""
    n = n_episodes * T
    done = torch.zeros(n_episodes, T, 1, dtype=torch.bool)
    done[:, -1] = True
    rand = lambda *s: torch.rand(*s, generator=gen)  # noqa: E731
    return TensorDict(
        {
            "observation": rand(n, OBS),
            "achieved_goal": rand(n, GOAL),
            "desired_goal": rand(n, GOAL),
            "action": rand(n, ACT),
            "next": {
                "observation": rand(n, OBS),
                "achieved_goal": rand(n, GOAL),
                "desired_goal": rand(n, GOAL),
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


def time_loop(write, sample, iters: int) -> list[float]:
    times = []
    for _ in range(iters):
        write()
        t0 = time.perf_counter()
        sample()
        times.append(time.perf_counter() - t0)
    return times


def bench_ours(size: int, iters: int, gen, storage_cls=PackedTensorStorage) -> list[float]:
    rb = TensorDictReplayBuffer(
        storage=storage_cls(size), sampler=HERSampler(SparseGoalReward(0.05), k=4), batch_size=BATCH
    )
    fill_td_buffer(rb, size, gen, chunk_episodes=2000)
    rb.sample()  # reads the layout of the prefill once
    new = [episodes(N_ENVS, gen) for _ in range(8)]
    i = iter(range(10**9))
    return time_loop(lambda: rb.extend(new[next(i) % 8]), rb.sample, iters)


def bench_ours_lazy_storage(size: int, iters: int, gen) -> list[float]:
    return bench_ours(size, iters, gen, storage_cls=LazyTensorStorage)


def bench_storage_read(size: int, iters: int, gen) -> list[float]:
    """The storage part of a sample: ``PackedTensorStorage.get`` of 1024 random rows."""
    storage = PackedTensorStorage(size)
    chunk = 100_000 if size >= 100_000 else size
    for start in range(0, size, chunk):
        storage.set(torch.arange(start, start + chunk), episodes(chunk // T, gen))
    times = []
    for _ in range(iters):
        index = torch.randint(size, (BATCH,), generator=gen)
        t0 = time.perf_counter()
        storage.get(index)
        times.append(time.perf_counter() - t0)
    return times


def bench_torchrl(size: int, iters: int, gen) -> list[float]:
    from torchrl.data import HERReplayBuffer

    reward = SparseGoalReward(0.05)

    def reward_fn(td):
        return reward(td["next", "achieved_goal"], td["desired_goal"]).unsqueeze(-1)

    # As correct as it allows: goals from ("next", "achieved_goal") = ag(s_{t+1}) .. ag(s_T).
    # It crashes when successive extends differ in size, so it is filled with writes of the
    # same size as the timed ones; it crashes once the full storage is written again, so it is
    # filled to half its size at most and the timed loop stops before it is full.
    iters = min(iters, size // (N_ENVS * T) // 2 - 2)
    rb = HERReplayBuffer(
        reward_fn=reward_fn,
        her_ratio=0.8,
        strategy="future",
        achieved_goal_key=("next", "achieved_goal"),
        storage=LazyTensorStorage(size),
        batch_size=BATCH,
    )
    prefill = size - (iters + 2) * N_ENVS * T
    fill_td_buffer(rb, prefill, gen, chunk_episodes=N_ENVS)
    rb.sample()
    new = [episodes(N_ENVS, gen) for _ in range(8)]
    i = iter(range(10**9))
    return time_loop(lambda: rb.extend(new[next(i) % 8]), rb.sample, iters)


def torchrl_full_rewrite(size: int, gen) -> str:
    """Fills torchrl's HERReplayBuffer completely, writes once more, samples: what happens."""
    from torchrl.data import HERReplayBuffer

    reward = SparseGoalReward(0.05)
    rb = HERReplayBuffer(
        reward_fn=lambda td: reward(td["next", "achieved_goal"], td["desired_goal"]).unsqueeze(-1),
        achieved_goal_key=("next", "achieved_goal"), storage=LazyTensorStorage(size), batch_size=BATCH,
    )
    fill_td_buffer(rb, size, gen, chunk_episodes=N_ENVS)
    rb.sample()
    try:
        rb.extend(episodes(N_ENVS, gen))
        rb.sample()
    except Exception as err:
        return f"CRASHED: {type(err).__name__}: {err}"
    return "ok"


def bench_sb3(size: int, iters: int, gen) -> list[float]:
    import gymnasium as gym
    import gymnasium_robotics
    from stable_baselines3.common.vec_env import DummyVecEnv
    from stable_baselines3.her import HerReplayBuffer

    gym.register_envs(gymnasium_robotics)
    venv = DummyVecEnv([lambda: gym.make("FetchPush-v4")] * N_ENVS)
    rb = HerReplayBuffer(
        size, venv.observation_space, venv.action_space, env=venv, n_envs=N_ENVS,
        n_sampled_goal=4, goal_selection_strategy="future",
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

    out = time_loop(write, lambda: rb.sample(BATCH), iters)
    venv.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000])
    parser.add_argument("--iters", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--skip", nargs="*", default=[], choices=["torchrl", "sb3"])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"sample({BATCH}) after each write of {N_ENVS} episodes x {T} steps; torch threads={args.threads}")
    peers = {
        "ours": bench_ours,
        "storage.get only": bench_storage_read,
        "ours on LazyTensorStorage": bench_ours_lazy_storage,
        "torchrl.HERReplayBuffer": bench_torchrl,
        "sb3.HerReplayBuffer": bench_sb3,
    }
    medians: dict[tuple[str, int], float] = {}
    for size in args.sizes:
        for name, fn in peers.items():
            if (name.startswith("torchrl") and "torchrl" in args.skip) or (name.startswith("sb3") and "sb3" in args.skip):
                continue
            gen = torch.Generator().manual_seed(0)
            try:
                times = fn(size, args.iters, gen)
            except Exception as err:  # report a peer's crash and go on with the others
                print(f"  {name:<24} size={size:>9,}: CRASHED: {type(err).__name__}: {err}".splitlines()[0])
                traceback.print_exc(limit=2)
                continue
            med = statistics.median(times) * 1e3
            medians[(name, size)] = med
            print(f"  {name:<24} size={size:>9,}: median {med:7.3f} ms  (p90 {np.percentile(times, 90) * 1e3:7.3f} ms)")
    if "torchrl" not in args.skip:
        small = min(args.sizes)
        print(f"  torchrl.HERReplayBuffer  size={small:>9,}, full and written again: {torchrl_full_rewrite(small, torch.Generator().manual_seed(1))}")
    print("ratios (peer median / ours median, same size):")
    for (name, size), med in medians.items():
        if name not in ("ours", "storage.get only", "ours on LazyTensorStorage") and ("ours", size) in medians:
            print(f"  {name:<24} size={size:>9,}: {med / medians[('ours', size)]:6.2f}x")
    ours = sorted(size for (name, size) in medians if name == "ours")
    if len(ours) >= 2:
        lo, hi = ours[0], ours[-1]
        print(f"ours, size {hi:,} vs {lo:,}: {medians[('ours', hi)] / medians[('ours', lo)]:.2f}x")
        lazy = "ours on LazyTensorStorage"
        if (lazy, hi) in medians and (lazy, lo) in medians:
            print(f"{lazy}, size {hi:,} vs {lo:,}: {medians[(lazy, hi)] / medians[(lazy, lo)]:.2f}x")
        if ("storage.get only", hi) in medians and ("storage.get only", lo) in medians:
            own_hi = medians[("ours", hi)] - medians[("storage.get only", hi)]
            own_lo = medians[("ours", lo)] - medians[("storage.get only", lo)]
            print(
                f"  of which storage.get: {medians[('storage.get only', hi)]:.3f} vs "
                f"{medians[('storage.get only', lo)]:.3f} ms; the rest (HER sampler): {own_hi:.3f} vs {own_lo:.3f} ms "
                f"({own_hi / own_lo:.2f}x)"
            )


if __name__ == "__main__":
    main()
