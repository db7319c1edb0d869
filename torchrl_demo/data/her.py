"""Hindsight Experience Replay as a TorchRL :class:`~torchrl.data.replay_buffers.Sampler`.

Semantics follow the HER paper and openai/baselines (``her/her_sampler.py``), the code path of
Nair et al. (2018):

* storage rows are flat transitions ``(s_t, a_t, next=s_{t+1})`` as TorchRL writes them; each
  episode occupies consecutive storage slots (modulo capacity) and ends with ``("next", "done")``;
* strategy ``"future"``: with probability ``1 - 1/(1+k)`` a sampled transition ``t`` gets the goal
  ``g' = ag(s_{t'})`` with ``t'`` uniform in ``{t+1, ..., T}``, the states *after* the action, up to
  and including the final state. In storage terms ``ag(s_{t'})`` is ``("next", "achieved_goal")``
  of a row ``j`` uniform in ``{t, ..., T-1}`` of the same episode;
* ``"final"``: ``g' = ag(s_T)``; ``"episode"``: ``g' = ag(s_{t'})`` with ``t'`` uniform in
  ``{1, ..., T}``;
* the reward is recomputed for every sampled row: ``r_t = reward_fn(ag(s_{t+1}), g)``.

Unlike ``torchrl.data.HERReplayBuffer`` (0.15.0) it keeps the episode layout incrementally (cost
per write is proportional to the write, cost per sample does not depend on the buffer size), it
works when the storage is full and keeps being written, for writes of any size, and relabels
before any replay-buffer transform runs.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["HERSampler", "episode_bounds", "her_goal_offsets", "HER_STRATEGIES"]

HER_STRATEGIES = ("future", "final", "episode")


def episode_bounds(done: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row distances to the last and first row of the row's episode.

    Args:
        done: bool tensor ``[n]`` (or ``[n, 1]``) of ``("next", "done")`` flags of ``n`` consecutive
            rows; the last row must be ``True`` (complete episodes only).

    Returns:
        ``(to_end, from_start)``, int64 tensors ``[n]``: for row ``i`` of an episode covering rows
        ``a..b``, ``to_end[i] = b - i`` and ``from_start[i] = i - a``.
    """
    done = done.reshape(-1).bool()
    n = done.numel()
    pos = torch.arange(n)
    ends = done.nonzero().squeeze(-1)
    which = torch.searchsorted(ends, pos)  # first end >= pos
    to_end = ends[which] - pos
    prev_end = torch.where(which > 0, ends[(which - 1).clamp_min(0)], torch.full_like(which, -1))
    from_start = pos - prev_end - 1
    return to_end, from_start


def her_goal_offsets(
    to_end: torch.Tensor,
    from_start: torch.Tensor | None,
    *,
    strategy: str,
    relabel_prob: float,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Draws which rows are relabelled and the row offset of their new goal.

    The new goal of row ``i`` is ``("next", "achieved_goal")`` of row ``i + offset[i]``: for
    ``"future"``, ``offset`` is uniform in ``{0, ..., to_end}``, i.e. ``ag(s_{t+1}) .. ag(s_T)``
    (baselines: ``t + 1 + floor(U * (T - t))`` on its ``ag`` array of length ``T + 1``).

    Returns:
        ``(relabel, offset)``: bool ``[B]`` and int64 ``[B]``.
    """
    b = to_end.shape[0]
    relabel = torch.rand(b, generator=generator) < relabel_prob
    u = torch.rand(b, generator=generator)
    if strategy == "future":
        offset = (u * (to_end + 1).to(u.dtype)).long().minimum(to_end)
    elif strategy == "final":
        offset = to_end.clone()
    elif strategy == "episode":
        if from_start is None:
            raise ValueError("her_goal_offsets: the 'episode' strategy needs from_start.")
        span = from_start + to_end + 1
        offset = (u * span.to(u.dtype)).long().minimum(span - 1) - from_start
    else:
        raise ValueError(f"Unknown HER strategy {strategy!r}; expected one of {HER_STRATEGIES}.")
    return relabel, offset


class HERSampler(Sampler):
    """Uniform transition sampler with hindsight goal relabelling.

    Use it as the ``sampler`` of any TorchRL replay buffer over a tensor storage
    (:class:`~torchrl.data.LazyTensorStorage`, :class:`~torchrl.data.LazyMemmapStorage`) with the
    default round-robin writer::

        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(1_000_000),
            sampler=HERSampler(SparseGoalReward(0.05), strategy="future", k=4),
            batch_size=256,
        )
        rb.extend(episodes.reshape(-1))  # [n_envs, T] -> flat, whole episodes
        batch = rb.sample()  # desired goals, ("next", "reward") relabelled

    Contract on writes: every ``extend`` holds whole episodes laid out one after the other (as
    ``td[n_envs, T].reshape(-1)`` or ``Collector(..., trajs_per_batch=k)`` produce), so that its last
    row has ``("next", "done") == True``. A write that does not end an episode raises at the next
    ``sample`` (the episode layout is read lazily, once per written row).

    Relabelling happens when the batch is read from storage, before the buffer's transforms: the
    sampled ``desired_goal`` and ``("next", "desired_goal")`` are replaced for the relabelled rows,
    ``("next", "reward")`` is recomputed for every row, and a bool ``"her_relabelled"`` entry marks
    relabelled rows. ``("next", "is_success")``, if stored, keeps the original goal's value.

    Args:
        reward_fn: ``reward_fn(achieved_goal, desired_goal) -> reward[...]``, vectorised, e.g.
            :class:`~torchrl_demo.envs.SparseGoalReward`.

    Keyword Args:
        strategy: ``"future"`` (default), ``"final"`` or ``"episode"``.
        k: ratio of relabelled to original goals; relabel probability is ``1 - 1/(1+k)``
            (``k=4`` -> 0.8). ``k=0`` disables relabelling (plain uniform replay).
        achieved_goal_key, desired_goal_key: goal entries (also read / written under ``"next"``).
        reward_key, done_key: where the reward is written and episode ends are read.
        relabelled_key: where the relabel mask is written (``None`` to skip it).
    """

    def __init__(
        self,
        reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        *,
        strategy: str = "future",
        k: float = 4,
        achieved_goal_key: NestedKey = "achieved_goal",
        desired_goal_key: NestedKey = "desired_goal",
        reward_key: NestedKey = ("next", "reward"),
        done_key: NestedKey = ("next", "done"),
        relabelled_key: NestedKey | None = "her_relabelled",
    ):
        if strategy not in HER_STRATEGIES:
            raise ValueError(f"HERSampler: unknown strategy {strategy!r}; expected one of {HER_STRATEGIES}.")
        if not k >= 0:
            raise ValueError(f"HERSampler: k must be >= 0 (relabel probability 1 - 1/(1+k)), got {k!r}.")
        if not callable(reward_fn):
            raise TypeError(f"HERSampler: reward_fn must be callable, got {type(reward_fn).__name__}.")
        self.reward_fn = reward_fn
        self.strategy = strategy
        self.k = float(k)
        self.relabel_prob = 1.0 - 1.0 / (1.0 + self.k)
        self.achieved_goal_key = achieved_goal_key
        self.desired_goal_key = desired_goal_key
        self.next_achieved_goal_key = _next(achieved_goal_key)
        self.next_desired_goal_key = _next(desired_goal_key)
        self.reward_key = reward_key
        self.done_key = done_key
        self.relabelled_key = relabelled_key
        self._local = threading.local()
        self._empty()

    # ------------------------------------------------------------------ bookkeeping of writes
    def _empty(self):
        self._to_end: torch.Tensor | None = None  # [capacity] int64, rows to the episode's end
        self._from_start: torch.Tensor | None = None  # [capacity] int64, rows from its start
        self._pending: list[torch.Tensor] = []  # written indices not yet read, in write order

    def add(self, index: int) -> None:
        self._pending.append(torch.as_tensor([index], dtype=torch.long).reshape(-1))

    def extend(self, index: torch.Tensor) -> None:
        index = torch.as_tensor(index)
        if index.ndim != 1:
            raise ValueError(
                "HERSampler only supports 1-dimensional storages of flat transitions; got write "
                f"indices of shape {tuple(index.shape)}. Flatten episodes before writing: "
                "rb.extend(td.reshape(-1))."
            )
        self._pending.append(index.long().clone())

    def _update_layout(self, storage: Storage) -> None:
        if not self._pending:
            return
        capacity = storage.max_size
        if self._to_end is None or self._to_end.numel() != capacity:
            self._to_end = torch.zeros(capacity, dtype=torch.long)
            self._from_start = torch.zeros(capacity, dtype=torch.long)
        pending, self._pending = self._pending, []
        # Round-robin writes: the last `capacity` written rows are exactly the storage content, so
        # rows written before them were overwritten. Drop them (a chunk keeps its surviving tail,
        # which still ends its episode).
        excess = sum(p.numel() for p in pending) - capacity
        while excess > 0:
            head = pending[0]
            if head.numel() <= excess:
                excess -= head.numel()
                pending.pop(0)
            else:
                pending[0] = head[excess:]
                excess = 0
        for idx in pending:
            n = idx.numel()
            if n == 0:
                continue
            if n > 1 and not bool(((idx[1:] - idx[:-1]) % capacity == 1).all()):
                raise ValueError(
                    "HERSampler: a write went to non-consecutive storage indices "
                    f"({idx[:8].tolist()}...). It needs the default round-robin writer, which keeps "
                    "each episode in consecutive slots."
                )
            first = int(idx[0])
            contiguous = first + n <= capacity and int(idx[-1]) == first + n - 1
            rows = slice(first, first + n) if contiguous else idx  # a slice reads and writes faster
            done = _read(storage, self.done_key, rows).reshape(n, -1).any(-1)
            if not bool(done[-1]):
                raise ValueError(
                    f"HERSampler: the write of {n} transitions at storage indices "
                    f"{int(idx[0])}..{int(idx[-1])} does not end an episode ({self.done_key!r} is "
                    "False on its last row). Write whole episodes only, e.g. "
                    "rb.extend(td[n_envs, T].reshape(-1)) with T a multiple of the episode length, "
                    "or Collector(..., trajs_per_batch=k)."
                )
            # An old episode whose first rows were just overwritten keeps its tail: its future
            # goals are intact, and its start moves to the first surviving row.
            after = (idx[-1] + 1) % capacity
            if int(self._from_start[after]) > 0 and n < capacity:
                tail = int(self._to_end[after]) + 1
                self._from_start[(after + torch.arange(tail)) % capacity] = torch.arange(tail)
            to_end, from_start = episode_bounds(done)
            self._to_end[rows] = to_end
            self._from_start[rows] = from_start

    # ------------------------------------------------------------------ sampling
    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        self._update_layout(storage)
        n = len(storage)
        if n == 0:
            raise RuntimeError("HERSampler: cannot sample from an empty storage.")
        if getattr(self._local, "pending", None) is not None:
            self._local.pending = None
            raise RuntimeError(
                "HERSampler: the previous batch was not relabelled: the replay buffer that sampled "
                "it did not call Sampler._set_sample_names after reading the storage (TorchRL's "
                "ReplayBufferEnsemble does not). Sample each HER buffer with its own "
                "(TensorDict)ReplayBuffer and concatenate the batches."
            )
        index = torch.randint(n, (batch_size,), generator=self._rng)
        relabel, goal_index = self._goal_rows(index, self._to_end, self._from_start, storage.max_size)
        self._local.pending = (relabel, _read(storage, self.next_achieved_goal_key, goal_index))
        return index, {}

    def _goal_rows(self, index, to_end, from_start, capacity):
        """Relabel mask and, for every row, the row whose next achieved goal is its new goal
        (itself where not relabelled: one gather for the whole batch, no boolean indexing)."""
        relabel, offset = her_goal_offsets(
            to_end[index],
            from_start[index] if self.strategy == "episode" else None,
            strategy=self.strategy,
            relabel_prob=self.relabel_prob,
            generator=self._rng,
        )
        goal_index = torch.where(relabel, (index + offset) % capacity, index)
        return relabel, goal_index

    def _set_sample_names(self, data):
        # Called by ReplayBuffer._sample right after storage.get(index) and before transforms.
        pending = getattr(self._local, "pending", None)
        if pending is None:
            return data
        self._local.pending = None
        return self.relabel(data, *pending)

    def relabel(self, data: TensorDictBase, relabel: torch.Tensor, goals: torch.Tensor) -> TensorDictBase:
        """Sets the goal of rows where ``relabel`` is True to ``goals`` (``[B, goal_dim]``, one per
        row; unused where ``relabel`` is False) and recomputes every row's reward."""
        original = data.get(self.desired_goal_key)
        goal = torch.where(relabel.unsqueeze(-1), goals.to(original.dtype), original)
        data.set(self.desired_goal_key, goal)
        if data.get(self.next_desired_goal_key, None) is not None:
            data.set(self.next_desired_goal_key, goal)
        reward = self.reward_fn(data.get(self.next_achieved_goal_key), goal)
        old = data.get(self.reward_key, None)
        if old is not None:
            reward = reward.reshape(old.shape).to(old.dtype)
        else:
            reward = reward.unsqueeze(-1)
        data.set(self.reward_key, reward)
        if self.relabelled_key is not None:
            data.set(self.relabelled_key, relabel)
        return data

    def sample_episodes(self, episodes: TensorDictBase, batch_size: int) -> TensorDictBase:
        """Draws ``batch_size`` relabelled transitions from in-memory flat episodes (not a buffer).

        The same relabelling as :meth:`sample`, applied to ``episodes`` (shape ``[n]``, whole
        episodes): baselines updates its normaliser from such a sample of each new batch.
        """
        if episodes.ndim != 1:
            raise ValueError(f"sample_episodes expects flat episodes [n], got batch size {tuple(episodes.batch_size)}.")
        done = episodes.get(self.done_key).reshape(episodes.shape[0], -1).any(-1)
        if not bool(done[-1]):
            raise ValueError(f"sample_episodes: the last row does not end an episode ({self.done_key!r} is False).")
        to_end, from_start = episode_bounds(done)
        index = torch.randint(episodes.shape[0], (batch_size,), generator=self._rng)
        relabel, goal_index = self._goal_rows(index, to_end, from_start, episodes.shape[0])
        goals = episodes.get(self.next_achieved_goal_key)[goal_index]
        return self.relabel(episodes[index], relabel, goals)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "strategy": self.strategy,
            "k": self.k,
            "to_end": self._to_end,
            "from_start": self._from_start,
            "pending": [p.clone() for p in self._pending],
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict["strategy"] != self.strategy or float(state_dict["k"]) != self.k:
            raise ValueError(
                f"HERSampler.load_state_dict: state was saved with strategy={state_dict['strategy']!r}, "
                f"k={state_dict['k']}, this sampler has strategy={self.strategy!r}, k={self.k}."
            )
        self._to_end = None if state_dict["to_end"] is None else state_dict["to_end"].clone()
        self._from_start = None if state_dict["from_start"] is None else state_dict["from_start"].clone()
        self._pending = [torch.as_tensor(p).long() for p in state_dict["pending"]]

    def dumps(self, path):
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = self.state_dict()
        tensors = {
            "to_end": state["to_end"],
            "from_start": state["from_start"],
            "pending": torch.cat(state["pending"]) if state["pending"] else torch.zeros(0, dtype=torch.long),
        }
        torch.save(tensors, path / "her_sampler.pt")
        meta = {"strategy": self.strategy, "k": self.k, "pending_sizes": [int(p.numel()) for p in state["pending"]]}
        (path / "her_sampler.json").write_text(json.dumps(meta))

    def loads(self, path):
        path = Path(path)
        meta_file, tensor_file = path / "her_sampler.json", path / "her_sampler.pt"
        for f in (meta_file, tensor_file):
            if not f.exists():
                raise FileNotFoundError(f"HERSampler.loads: {f} is missing; was it written by HERSampler.dumps?")
        meta = json.loads(meta_file.read_text())
        tensors = torch.load(tensor_file, weights_only=True)
        pending = list(torch.split(tensors["pending"], meta["pending_sizes"])) if meta["pending_sizes"] else []
        self.load_state_dict(
            {"strategy": meta["strategy"], "k": meta["k"], "to_end": tensors["to_end"],
             "from_start": tensors["from_start"], "pending": pending}
        )

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_local", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._local = threading.local()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(strategy={self.strategy!r}, k={self.k}, reward_fn={self.reward_fn!r})"


def _next(key: NestedKey) -> tuple:
    return ("next",) + ((key,) if isinstance(key, str) else tuple(key))


def _read(storage: Storage, key: NestedKey, index: torch.Tensor | slice) -> torch.Tensor:
    """Reads one entry at ``index`` without materialising the other entries of the rows."""
    inner = getattr(storage, "_storage", None)
    if isinstance(inner, TensorDictBase):
        return inner.get(key)[index]
    raise TypeError(
        f"HERSampler needs a tensor storage (LazyTensorStorage, LazyMemmapStorage), got "
        f"{type(storage).__name__}."
    )
