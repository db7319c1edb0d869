"""Replay memory per transition, and what storing each state once would cost in sampling speed.

For each task, the layout of a stored transition (entries, shapes, dtypes, nested keys) is taken
from a real collector batch of ``make_fetch_env`` (2 envs, one episode each, random actions,
flattened by ``split_episodes`` as ``recipes/train.py`` writes it). Buffers are then filled with
synthetic episodes of that layout (random values; within an episode ``("next", x)`` of a row is
``x`` of the next row, as a collector writes them), so a 1M buffer fills in seconds.

Storages, each in a ``TensorDictReplayBuffer`` with ``HERSampler`` (future, k=4), written with
``extend`` of whole episodes as the recipe's ``build()`` does:

* ``LazyTensorStorage``: TorchRL's, one tensor per entry;
* ``PackedTensorStorage``: the recipe's, one buffer per dtype;
* ``SharedNextStorage``: a measurement prototype defined here, NOT library code (it measured
  slower, see docs/performance.md, "Memory"): ``PackedTensorStorage`` that keeps ``("next", k)``
  of ``observation``, ``desired_goal`` and ``is_success`` only for rows where it is not ``k`` of
  the next row (episode ends), and rebuilds it at read time.

Memory (``--sizes``, default 1M): per storage, in a fresh subprocess, bytes per stored transition
(the storage's tensors / rows; the ``HERSampler`` layout, 16 bytes per row, shown apart) and the
resident memory (``/proc/self/status``): before the buffer is built (imports), after filling it
and sampling once, and the peak (``ru_maxrss``).

Speed (``--speed``): the training pattern of ``bench/her_sampling.py`` (1 write of 2 episodes,
then 40 x ``sample(256)``) on two full buffers of one task, ``PackedTensorStorage`` and the
prototype, filled with the same rows and sampled with the same seeds (their batches are checked
equal before and after the timing, the timed writes wrap around the full buffer), alternating
which goes first, ``--repeats`` times; medians of process CPU time per cycle and their ratio.

    python bench/replay_memory.py                    # memory, both tasks, 1M (~2 min)
    python bench/replay_memory.py --speed            # + sampling speed at 1M, both tasks (~3 min more)
    python bench/replay_memory.py --sizes 10000 --speed --speed-size 10000 --repeats 2 --cycles 3  # quick check
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch
import tyro
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import RandomPolicy

import envs  # noqa: F401  (registers FetchStack{N}-v0)
from torchrl_demo.data import HERSampler, PackedTensorStorage
from torchrl_demo.envs import SparseGoalReward, make_fetch_env
from torchrl_demo.trainers.learning import split_episodes

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, for bench.her_sampling
from bench.her_sampling import SAMPLES_PER_WRITE, training_pattern  # noqa: E402

TASKS = ("FetchPickAndPlace-v4", "FetchStack6-v0")
SHARE_NEXT = ("observation", "desired_goal", "is_success")
STORAGES = ("LazyTensorStorage", "PackedTensorStorage", "SharedNextStorage")
N_ENVS = 2
DONE_KEYS = ("done", "truncated", "terminated")


# ---------------------------------------------------------------- the prototype (not library code)
class SharedNextStorage(PackedTensorStorage):
    """Measurement prototype: a ``PackedTensorStorage`` that stores ``("next", k)`` only where it is
    not ``k`` of the following storage row.

    Round-robin writes of flat transitions only (what the bench does). A row shares with the next
    row of its write when that is the next storage row (not across the storage's end) and its
    ``("next", k)`` bits equal that row's ``k``; the other rows (episode ends) keep their values
    in a "tail" row appended to their dtype's packed buffer (``max_size`` tail rows reserved; on
    the CPU only the written pages take memory: the ring of tails in use). ``get`` reads
    ``("next", k)`` of row ``i`` from row ``src[i]`` (``i + 1`` or its tail): one ``index_select``
    per dtype, the shared entries being the first columns of their buffer. ``HERSampler`` reads
    ``("next", "achieved_goal")`` and ``("next", "done")`` from the storage's columns, so those are
    not shared. No dumps/loads, no writes at arbitrary indices: a library version needs both.
    """

    def __init__(self, max_size: int, *, share_next):
        super().__init__(max_size)
        self.share_next = tuple((k,) if isinstance(k, str) else tuple(k) for k in share_next)
        self._next_keys = tuple(("next", *k) for k in self.share_next)
        self._src = None  # [max_size] int32: the buffer row holding ("next", k) of each row
        self._tail_owner = None  # [ring] int64: the row whose tail each slot holds, -1: free
        self._cursor = 0

    def _init_standard(self, data) -> None:
        # PackedTensorStorage's layout, with the shared entries first in their dtype's buffer and
        # max_size tail rows after the stored ones
        n = self.max_size
        leaves = dict(data.items(include_nested=True, leaves_only=True))
        first = [k[0] if len(k) == 1 else k for k in self.share_next]
        leaves = [(k, leaves[k]) for k in first] + [(k, v) for k, v in leaves.items() if k not in first]
        widths: dict = defaultdict(int)
        for _, value in leaves:
            widths[value.dtype] += value.numel()
        groups: dict = defaultdict(list)
        for k, nk in zip(self.share_next, self._next_keys):
            value = data.get(k)
            groups[value.dtype].append((nk, tuple(value.shape), value.numel()))
        self._groups = list(groups.items())
        buffers = {d: torch.empty(n + (n if d in groups else 0), w, dtype=d) for d, w in widths.items()}
        offsets: dict = defaultdict(int)
        out = TensorDict({}, batch_size=[n])
        for key, value in leaves:
            start, width = offsets[value.dtype], value.numel()
            column = buffers[value.dtype][:n, start : start + width]
            out.set(key, column.unflatten(1, value.shape) if value.ndim else column.squeeze(1))
            offsets[value.dtype] += width
        self._storage, self._buffers, self.initialized = out, buffers, True
        self._blocks = [buffers[d][:, : sum(m[2] for m in members)] for d, members in self._groups]
        self._src = torch.full((n,), -1, dtype=torch.int32)
        self._tail_owner = torch.empty(0, dtype=torch.long)

    def set(self, cursor, data: TensorDictBase, *, set_cursor: bool = True):
        cap = self.max_size
        idx = torch.as_tensor(cursor).long().reshape(-1) % cap
        rows = data if idx.numel() == data.numel() else data.unsqueeze(0)
        n = idx.numel()
        if n > cap or (n > 1 and not bool(((idx[1:] - idx[:-1]) % cap == 1).all())):
            raise ValueError("SharedNextStorage (bench prototype): round-robin writes of at most max_size rows only")
        link = torch.zeros(n, dtype=torch.bool)
        if n > 1:
            same = idx[1:] == idx[:-1] + 1
            for k, nk in zip(self.share_next, self._next_keys):
                same &= (_bits(rows.get(nk)[:-1]) == _bits(rows.get(k)[1:])).reshape(n - 1, -1).all(-1)
            link[:-1] = same
        if self.initialized:  # free the tails of the rows overwritten
            old = self._src[idx]
            self._tail_owner[(old[old >= cap] - cap).long()] = -1
        super().set(idx, rows.exclude(*self._next_keys), set_cursor=set_cursor)
        self._src[idx] = (idx + 1).to(torch.int32)
        own = (~link).nonzero().squeeze(-1)
        slots = self._alloc(own.numel())
        for (_, members), block in zip(self._groups, self._blocks):
            block[cap + slots] = torch.cat([rows.get(nk)[own].reshape(own.numel(), w) for nk, _, w in members], -1)
        self._tail_owner[slots] = idx[own]
        self._src[idx[own]] = (cap + slots).to(torch.int32)

    def _alloc(self, m: int) -> torch.Tensor:
        """``m`` free slots of the ring of tails (round-robin frees them in the order they were
        taken); the ring doubles where they are taken (new slots: pages touched as it grows)."""
        ring = self._tail_owner.numel()
        if m <= ring:
            cand = (self._cursor + torch.arange(m)) % ring
            if not bool((self._tail_owner[cand] >= 0).any()):
                self._cursor = (self._cursor + m) % ring
                return cand
        grown = min(self.max_size, max(2 * ring, ring + m, 1024))
        if grown < ring + m:
            raise RuntimeError("SharedNextStorage (bench prototype): the ring of tails is full")
        self._tail_owner = torch.cat([self._tail_owner, torch.full((grown - ring,), -1, dtype=torch.long)])
        self._cursor = (ring + m) % grown
        return torch.arange(ring, ring + m)

    def get(self, index):
        out = super().get(index)  # the stored columns
        rows = index if isinstance(index, torch.Tensor) else torch.arange(len(self))[index]
        try:
            src = self._src.index_select(0, rows.reshape(-1))
        except IndexError:  # negative indices count from the end
            src = self._src.index_select(0, rows.reshape(-1) % len(self))
        nxt = out.get("next")
        for (_, members), block in zip(self._groups, self._blocks):
            values = block.index_select(0, src).split([m[2] for m in members], dim=1)
            for (nk, shape, _), value in zip(members, values):
                nxt.set(nk[1:], value.reshape(*rows.shape, *shape))
        return out

    def nbytes(self) -> int:
        """Bytes in use: stored rows, the ring of tails (not the untouched reservation), the index."""
        ring = self._tail_owner.numel()
        rows = {d: self.max_size + (ring if any(d == g for g, _ in self._groups) else 0) for d in self._buffers}
        return sum(rows[d] * b.shape[1] * b.element_size() for d, b in self._buffers.items()) + self._src.numel() * 4 + ring * 8


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The tensor's bits as integers: rows share only where the bits are equal (-0.0 != 0.0)."""
    if t.is_floating_point():
        return t.view({2: torch.int16, 4: torch.int32, 8: torch.int64}[t.element_size()])
    return t


# ---------------------------------------------------------------- layout of a real collector batch
def real_layout(task: str) -> dict:
    """Keys, shapes and dtypes of one flattened collector batch of ``task``, its episode length,
    and how many of its rows a ``SharedNextStorage`` stores once (checks the real data chains)."""
    env = make_fetch_env(task, num_envs=N_ENVS, seed=0)
    T = int(env.max_episode_steps)
    collector = Collector(
        env,
        RandomPolicy(env.full_action_spec),
        frames_per_batch=N_ENVS * T,
        total_frames=N_ENVS * T,
        auto_register_policy_transforms=False,
    )
    batch = split_episodes(next(iter(collector)))
    collector.shutdown()
    storage = SharedNextStorage(batch.shape[0], share_next=SHARE_NEXT)
    storage.set(torch.arange(batch.shape[0]), batch)
    if not (storage.get(torch.arange(batch.shape[0])) == batch).all():
        raise RuntimeError(f"{task}: SharedNextStorage does not give back the real batch written to it")
    shared_rows = int((storage._src == torch.arange(1, batch.shape[0] + 1)).sum())  # ("next", k) read from row i + 1
    entries = {
        json.dumps(list(k) if isinstance(k, tuple) else [k]): [list(v.shape[1:]), str(v.dtype).removeprefix("torch.")]
        for k, v in batch.items(include_nested=True, leaves_only=True)
    }
    return {"task": task, "T": T, "entries": entries, "rows": batch.shape[0], "shared_rows": shared_rows}


def synthetic_episodes(layout: dict, n_episodes: int, first_id: int, gen: torch.Generator) -> TensorDict:
    """``n_episodes`` flat episodes with ``layout``'s entries: random states s_0..s_T chained so
    that ``("next", x)`` of a row is ``x`` of the next row, the goal fixed per episode, done and
    truncated on the last step (Fetch's time limit), trajectory ids per episode."""
    T = layout["T"]
    n = n_episodes * T
    entries = {tuple(json.loads(k)): (tuple(shape), getattr(torch, dtype)) for k, (shape, dtype) in layout["entries"].items()}
    out = TensorDict({}, batch_size=[n])
    last = torch.zeros(n_episodes, T, dtype=torch.bool)
    last[:, -1] = True
    for key, (shape, dtype) in entries.items():
        if key[0] == "next" and key[1:] in entries:
            continue  # written with its root entry
        name = key[-1]
        if name in DONE_KEYS:
            flag = last if name != "terminated" else torch.zeros_like(last)
            out.set(key, torch.zeros(n, *shape, dtype=dtype))
            out.set(("next", *key), flag.reshape(n, *([1] * len(shape))).expand(n, *shape).clone())
        elif key == ("collector", "traj_ids"):
            ids = first_id + torch.arange(n_episodes).repeat_interleave(T)
            out.set(key, ids.to(dtype).reshape(n, *shape))
        elif ("next", *key) in entries:  # a state entry: chain s_0..s_T
            steps = 1 if name == "desired_goal" else T + 1
            s = torch.rand(n_episodes, steps, *shape, generator=gen).to(dtype)
            s = s.expand(n_episodes, T + 1, *shape) if steps == 1 else s
            out.set(key, s[:, :-1].reshape(n, *shape).clone())
            out.set(("next", *key), s[:, 1:].reshape(n, *shape).clone())
        else:  # action, reward
            out.set(key, torch.rand(n, *shape, generator=gen).to(dtype))
    return out


def make_storage(kind: str, size: int):
    if kind == "LazyTensorStorage":
        return LazyTensorStorage(size)
    if kind == "PackedTensorStorage":
        return PackedTensorStorage(size)
    if kind == "SharedNextStorage":
        return SharedNextStorage(size, share_next=SHARE_NEXT)
    raise ValueError(f"unknown storage {kind!r}; expected one of {STORAGES}")


def make_buffer(kind: str, size: int, batch: int, seed: int = 0) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(
        storage=make_storage(kind, size),
        sampler=HERSampler(SparseGoalReward(0.05), k=4),
        batch_size=batch,
        generator=torch.Generator().manual_seed(seed),
    )


def fill(rb, layout: dict, size: int, gen: torch.Generator, chunk_rows: int = 50_000) -> int:
    """Writes whole episodes until ``size`` rows are stored; returns the next episode id."""
    T, filled, eid = layout["T"], 0, 0
    per_chunk = max(1, chunk_rows // T)
    while filled < size:
        k = min(per_chunk, -(-(size - filled) // T))
        rb.extend(synthetic_episodes(layout, k, eid, gen))
        filled, eid = filled + k * T, eid + k
    return eid


def storage_bytes(storage) -> int:
    """Bytes of the distinct tensor memory of a storage (its packed buffers counted once)."""
    if isinstance(storage, SharedNextStorage):
        return storage.nbytes()
    seen, total = set(), 0
    for v in storage._storage.values(include_nested=True, leaves_only=True):
        s = v.untyped_storage()
        if s.data_ptr() not in seen:
            seen.add(s.data_ptr())
            total += s.nbytes()
    return total


def rss_kib(field: str = "VmRSS") -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


# ---------------------------------------------------------------- memory (one storage per subprocess)
def child(layout_file: str, kind: str, size: int) -> None:
    torch.set_num_threads(1)
    layout = json.loads(Path(layout_file).read_text())
    before = rss_kib()
    rb = make_buffer(kind, size, batch=256)
    fill(rb, layout, size, torch.Generator().manual_seed(0))
    rb.sample()  # the sampler's layout of every row is built here
    sampler_bytes = sum(t.numel() * t.element_size() for t in (rb.sampler._index.to_end, rb.sampler._index.from_start))
    print(
        json.dumps(
            {
                "storage_bytes": storage_bytes(rb.storage),
                "sampler_bytes": sampler_bytes,
                "rows": len(rb.storage),
                "rss_before_kib": before,
                "rss_after_kib": rss_kib(),
                "peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,  # KiB on Linux
            }
        )
    )


def memory(layouts: dict, sizes: list[int], tmp: Path) -> None:
    mib = lambda kib: kib / 1024  # noqa: E731
    for task, layout in layouts.items():
        f = tmp / f"layout_{task}.json"
        f.write_text(json.dumps(layout))
        for size in sizes:
            res = {}
            for kind in STORAGES:
                out = subprocess.run(
                    [sys.executable, __file__, CHILD, str(f), kind, str(size)],
                    capture_output=True,
                    text=True,
                    check=False,
                    env={**os.environ, "OMP_NUM_THREADS": "1"},
                )
                if out.returncode != 0:
                    print(f"  {task} {kind} {size}: FAILED\n{out.stderr[-2000:]}")
                    continue
                r = res[kind] = json.loads(out.stdout.strip().splitlines()[-1])
                r["grown"] = r["rss_after_kib"] - r["rss_before_kib"]
                print(
                    f"  {task:<20} {kind:<19} {size:>9,} rows: {r['storage_bytes'] / r['rows']:6.1f} B/transition "
                    f"(+{r['sampler_bytes'] / r['rows']:.0f} HER layout) | resident: {mib(r['rss_before_kib']):5.0f} MiB "
                    f"before, {mib(r['rss_after_kib']):6.0f} after (+{mib(r['grown']):6.0f}), peak {mib(r['peak_kib']):6.0f} MiB",
                    flush=True,
                )
            if "PackedTensorStorage" in res:
                p = res["PackedTensorStorage"]
                for kind, r in res.items():
                    if kind != "PackedTensorStorage":
                        print(
                            f"    {kind} / PackedTensorStorage: bytes per transition "
                            f"{r['storage_bytes'] / p['storage_bytes']:.2f}x, "
                            f"resident growth {r['grown'] / p['grown']:.2f}x"
                        )


# ---------------------------------------------------------------- speed, side by side
def speed(layout: dict, size: int, batch: int, cycles: int, repeats: int) -> None:
    kinds = ("PackedTensorStorage", "SharedNextStorage")
    buffers, writes = {}, {}
    for kind in kinds:
        gen = torch.Generator().manual_seed(0)  # the same rows in both
        rb = make_buffer(kind, size, batch, seed=1)  # the same sampling seed in both
        eid = fill(rb, layout, size, gen)
        new = [synthetic_episodes(layout, N_ENVS, eid + N_ENVS * i, gen) for i in range(8)]
        it = iter(range(10**9))
        writes[kind] = lambda rb=rb, new=new, it=it: rb.extend(new[next(it) % len(new)])
        buffers[kind] = rb

    def check(when):
        a, b = (buffers[k].sample() for k in kinds)
        if not (a == b).all():
            raise RuntimeError(f"{layout['task']}: SharedNextStorage sampled another batch than PackedTensorStorage {when}")

    check("after the fill")
    per_kind = {k: {"cycle": [], "extend": [], "sample": []} for k in kinds}
    ratios = []
    print(
        f"  {layout['task']}, {size:,} rows, {repeats} repeats x {cycles} cycles of (1 write of {N_ENVS} episodes, "
        f"{SAMPLES_PER_WRITE} x sample({batch})), alternating order; process CPU time"
    )
    for r in range(repeats):
        med = {}
        for kind in kinds if r % 2 == 0 else kinds[::-1]:
            t = training_pattern(writes[kind], buffers[kind].sample, cycles)
            for key in per_kind[kind]:
                per_kind[kind][key] += t[key]
            med[kind] = statistics.median(t["cycle"])
        ratios.append(med["SharedNextStorage"] / med["PackedTensorStorage"])
        print(
            f"    repeat {r}: Packed {med['PackedTensorStorage'] * 1e3:7.2f} ms/cycle, Shared "
            f"{med['SharedNextStorage'] * 1e3:7.2f} ms/cycle, Shared / Packed {ratios[-1]:.3f}",
            flush=True,
        )
    check("after the timed writes and samples")
    m = {kind: {key: statistics.median(v) * 1e3 for key, v in per_kind[kind].items()} for kind in kinds}
    for kind in kinds:
        print(
            f"    {kind:<20} median: cycle {m[kind]['cycle']:7.2f} ms, extend {m[kind]['extend']:6.3f} ms, "
            f"sample {m[kind]['sample']:6.3f} ms"
        )
    p, q = m["PackedTensorStorage"], m["SharedNextStorage"]
    print(
        f"    Shared / Packed: cycle {statistics.median(ratios):.3f} (median of repeats; min {min(ratios):.3f}, "
        f"max {max(ratios):.3f}), extend {q['extend'] / p['extend']:.2f}, sample {q['sample'] / p['sample']:.3f}"
    )


PROG = "python bench/replay_memory.py"
CHILD = "--child"  # `CHILD LAYOUT STORAGE SIZE`: the memory table's subprocess (memory()), not a user's command line


@dataclasses.dataclass
class Args:
    """The command line of ``bench/replay_memory.py``."""

    tasks: list[str] = dataclasses.field(default_factory=lambda: list(TASKS))
    """the tasks whose transition layout is measured"""
    sizes: list[int] = dataclasses.field(default_factory=lambda: [1_000_000])
    """buffer sizes of the memory table"""
    speed: bool = False
    """also time the training pattern, Packed vs the prototype"""
    speed_size: int = 1_000_000
    """buffer size of the speed comparison"""
    batch: int = 256
    """rows per sample of the speed comparison"""
    cycles: int = 10
    """training cycles per storage and repeat"""
    repeats: int = 6
    """repeats of the speed comparison (the order of the storages alternates)"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``)."""
    return tyro.cli(Args, args=argv, prog=PROG, description=__doc__, config=(tyro.conf.FlagCreatePairsOff,))


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == [CHILD]:  # kept out of Args: not a flag of the command line users type
        layout_file, kind, size = argv[1:]
        child(layout_file, kind, int(size))
        return
    args = cli(argv)
    t0 = time.perf_counter()
    torch.set_num_threads(1)
    layouts = {}
    for task in args.tasks:
        layout = layouts[task] = real_layout(task)
        print(
            f"{task}: {len(layout['entries'])} entries per transition, episodes of {layout['T']} steps; of a real "
            f"batch of {layout['rows']} rows the prototype stored {layout['shared_rows']} rows' "
            f"{', '.join(SHARE_NEXT)} once (all but the {N_ENVS} episode ends: {layout['rows'] - N_ENVS})"
        )
        for key, (shape, dtype) in layout["entries"].items():
            print(f"    {'.'.join(json.loads(key)):<22} {str(shape):<6} {dtype}")
    print(f"Memory, each storage in a fresh subprocess, 1 torch thread ({os.cpu_count()} CPUs, torch {torch.__version__}):")
    with tempfile.TemporaryDirectory() as tmp:
        memory(layouts, args.sizes, Path(tmp))
    if args.speed:
        print("Speed, training pattern:")
        for task in args.tasks:
            speed(layouts[task], args.speed_size, args.batch, args.cycles, args.repeats)
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
