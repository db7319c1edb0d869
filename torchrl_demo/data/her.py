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

import inspect
import json
import threading
import weakref
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["HERSampler", "episode_bounds", "her_goal_offsets", "HER_STRATEGIES"]

HER_STRATEGIES = ("future", "final", "episode")
REWARD_INPUTS = ("goals", "tensordict")
_MASK_KEY = ("collector", "mask")  # valid steps of Collector(trajs_per_batch=k, traj_format="padded")
_HOW_TO_WRITE = (
    "Write whole episodes one after the other: Collector(env, policy, replay_buffer=rb, "
    'replay_write_mode="trajectory") does, so do the batches of Collector(trajs_per_batch=k, '
    'traj_format="cat"); by hand, rb.extend(td[n_envs, T].reshape(-1)) where every env\'s row ends '
    "an episode."
)


def episode_bounds(done: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row distances to the last and first row of the row's episode.

    Args:
        done: bool tensor ``[n]`` (or ``[n, 1]``) of ``("next", "done")`` flags of ``n`` consecutive
            rows; the last row must be ``True`` (complete episodes only).

    Returns:
        ``(to_end, from_start)``, int64 tensors ``[n]`` on ``done``'s device: for row ``i`` of an
        episode covering rows ``a..b``, ``to_end[i] = b - i`` and ``from_start[i] = i - a``.
    """
    done = done.reshape(-1).bool()
    n = done.numel()
    pos = torch.arange(n, device=done.device)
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

    Args:
        to_end: int64 ``[B]``, rows from each sampled row to the last row of its episode
            (:func:`episode_bounds`).
        from_start: int64 ``[B]``, rows from the first row of its episode to it; needed by
            ``"episode"`` only (None otherwise).

    Keyword Args:
        strategy: ``"future"``, ``"final"`` or ``"episode"`` (:data:`HER_STRATEGIES`).
        relabel_prob: probability that a row is relabelled (``1 - 1/(1+k)``).
        generator: the ``torch.Generator`` of the draws (on its own device; they are moved to
            ``to_end``'s); None: torch's global one.

    Returns:
        ``(relabel, offset)``: bool ``[B]`` and int64 ``[B]``, on ``to_end``'s device.
    """
    b = to_end.shape[0]
    relabel = _uniform(b, generator, to_end.device) < relabel_prob
    u = _uniform(b, generator, to_end.device)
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
    (:class:`~torchrl.data.LazyTensorStorage`, :class:`~torchrl.data.LazyMemmapStorage`,
    :class:`~torchrl_demo.data.PackedTensorStorage`) with the default round-robin writer::

        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(1_000_000),
            sampler=HERSampler(SparseGoalReward(0.05), strategy="future", k=4),
            batch_size=256,
        )
        rb.extend(episodes.reshape(-1))  # [n_envs, T] -> flat, whole episodes
        batch = rb.sample()  # desired goals, ("next", "reward") relabelled

    Contract on writes: every ``extend`` holds whole episodes laid out one after the other, so
    that its last row has ``("next", "done") == True``. TorchRL's
    ``Collector(env, policy, replay_buffer=rb, replay_write_mode="trajectory")`` writes exactly
    that (so does ``trajs_per_batch=k`` with a ``replay_buffer``); its default ``"rollout"`` mode
    stores ``[T]`` slices of each env as multi-step items and is refused with an error naming
    ``replay_write_mode="trajectory"``. Every row of a write is checked when the layout is read
    (lazily, at the next ``sample``): the write must end an episode, and inside an episode
    (``done`` False) ``("collector", "traj_ids")`` (where stored) must not change and
    ``("next", "achieved_goal")`` of a row must equal ``achieved_goal`` of the next row (where
    ``achieved_goal`` is stored). A write breaking this (an episode cut short in the middle of a
    write, padded trajectories) raises ``ValueError`` naming the storage rows, at every
    ``sample`` until those rows are overwritten: relabelling it would draw goals from another
    episode.

    Writes this sampler did not see (``storage.set`` or ``storage[i] = ...``, a second buffer
    over the same storage, writer processes holding their own copy of the buffer, a storage
    filled or ``loads``-ed before or behind the buffer): each storage write bumps the storage's
    mutation counter (TorchRL >= 0.15), which is compared with the writes reported to
    :meth:`extend`/:meth:`add`, as are the storage's length and last written index. On a
    mismatch the layout is rebuilt from the stored rows at the next ``sample`` (done flags, traj
    ids, goals, checked as above; a full storage is read as a ring starting after its newest
    row). That costs one pass over the storage, as TorchRL's own trajectory index does after
    unseen writes; with writer processes it happens once per batch of new data, not per sample.
    Rows changed in place without a storage write (``storage._storage[...]``) are not seen.

    Relabelling happens when the batch is read from storage, before the buffer's transforms: the
    sampled ``desired_goal`` and ``("next", "desired_goal")`` are replaced for the relabelled rows,
    ``("next", "reward")`` is recomputed for every row, and a bool ``"her_relabelled"`` entry marks
    relabelled rows. ``("next", "is_success")``, if stored, keeps the original goal's value.

    The layout, the sampled indices and the random draws live on the storage's device (a CUDA
    storage is relabelled on the GPU); a buffer ``generator`` on another device is used on its
    own device and its draws are moved.

    Args:
        reward_fn: the reward of a (relabelled) transition, vectorised, in one of two forms:
            ``reward_fn(achieved_goal, desired_goal) -> reward[...]``, called with
            ``("next", "achieved_goal")`` and the new goal (e.g.
            :class:`~torchrl_demo.envs.SparseGoalReward`); or TorchRL ``HERReplayBuffer``'s
            ``reward_fn(td) -> reward[..., 1] or [...]``, called with the whole sampled batch
            after its goals were replaced (``td["desired_goal"]`` is the new goal; read
            ``td["next", "achieved_goal"]`` for ``r_t = r(ag(s_{t+1}), g)``). Unlike
            ``HERReplayBuffer``, the rows that keep their goal get their reward recomputed too.

    Keyword Args:
        strategy: ``"future"`` (default), ``"final"`` or ``"episode"``.
        k: ratio of relabelled to original goals; relabel probability is ``1 - 1/(1+k)``
            (``k=4`` -> 0.8). ``k=0`` disables relabelling (plain uniform replay).
        achieved_goal_key, desired_goal_key: goal entries (also read / written under ``"next"``).
        reward_key, done_key: where the reward is written and episode ends are read.
        traj_key: per-row trajectory id, checked against the done flags where stored (``None``
            to ignore it); TorchRL collectors write ``("collector", "traj_ids")``.
        relabelled_key: where the relabel mask is written (``None`` to skip it).
        reward_input: ``"goals"`` or ``"tensordict"``, the form of ``reward_fn``; ``None``
            (default) reads it from the signature (two required positional arguments: goals, one:
            a tensordict) and raises ``TypeError`` where the signature does not tell.
        return_gamma: with a discount, every sampled row also gets its episode's discounted return from
            that row on under the row's (relabelled) goal, ``G_t = sum_{k=t}^{T-1} gamma^(k-t) r_k +
            gamma^(T-t) r_{T-1} / (1 - gamma)`` (the last reward taken to repeat after the episode's end, so
            a goal held at the end is worth 0 from there and one never reached keeps costing), written to
            ``return_key`` (``[B, 1]``). ``GoalDDPGLoss(q_filter_return=True)`` reads it on demo rows.
            Needs a ``reward_fn`` of goals. None (default): no returns.
        return_key: where the return is written.

    Examples:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_demo.data import HERSampler
        >>> from torchrl_demo.testing import PointGoalEnv
        >>> env = PointGoalEnv(num_envs=2)  # episodes of 10 steps
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=HERSampler(env.reward_fn, k=4), batch_size=8)
        >>> _ = rb.extend(env.rollout(10, break_when_any_done=False).reshape(-1))  # 2 whole episodes, flat
        >>> rb.sample()["her_relabelled"].shape
        torch.Size([8])
    """

    def __init__(
        self,
        reward_fn: Callable[..., torch.Tensor],
        *,
        strategy: str = "future",
        k: float = 4,
        achieved_goal_key: NestedKey = "achieved_goal",
        desired_goal_key: NestedKey = "desired_goal",
        reward_key: NestedKey = ("next", "reward"),
        done_key: NestedKey = ("next", "done"),
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        relabelled_key: NestedKey | None = "her_relabelled",
        reward_input: str | None = None,
        return_gamma: float | None = None,
        return_key: NestedKey = "return_to_go",
    ):
        if strategy not in HER_STRATEGIES:
            raise ValueError(f"HERSampler: unknown strategy {strategy!r}; expected one of {HER_STRATEGIES}.")
        if not k >= 0:
            raise ValueError(f"HERSampler: k must be >= 0 (relabel probability 1 - 1/(1+k)), got {k!r}.")
        if not callable(reward_fn):
            raise TypeError(f"HERSampler: reward_fn must be callable, got {type(reward_fn).__name__}.")
        self.reward_fn = reward_fn
        self.reward_input = _reward_input(reward_fn, reward_input)
        if return_gamma is not None and not (0.0 <= return_gamma < 1.0 and self.reward_input == "goals"):
            raise ValueError(
                f"HERSampler: return_gamma must be in [0, 1) with a reward_fn of goals, got {return_gamma!r} and a "
                f"reward_fn of {self.reward_input}."
            )
        self.return_gamma, self.return_key = return_gamma, return_key
        self.strategy = strategy
        self.k = float(k)
        self.relabel_prob = 1.0 - 1.0 / (1.0 + self.k)
        self.achieved_goal_key = achieved_goal_key
        self.desired_goal_key = desired_goal_key
        self.next_achieved_goal_key = _next(achieved_goal_key)
        self.next_desired_goal_key = _next(desired_goal_key)
        self.reward_key = reward_key
        self.done_key = done_key
        self.traj_key = traj_key
        self.relabelled_key = relabelled_key
        self._local = threading.local()
        self._index = _EpisodeIndex(
            done_key=done_key,
            traj_key=traj_key,
            achieved_goal_key=achieved_goal_key,
            next_achieved_goal_key=self.next_achieved_goal_key,
        )

    # ------------------------------------------------------------------ writes (kept by _EpisodeIndex)
    def _empty(self):
        self._index.empty()

    def add(self, index: int) -> None:
        self._index.add(index)

    def extend(self, index: torch.Tensor) -> None:
        self._index.extend(index)

    # ------------------------------------------------------------------ sampling
    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        self._index.update(storage)
        to_end, from_start = self._index.to_end, self._index.from_start
        n = len(storage)
        if n == 0 or to_end is None:
            raise RuntimeError("HERSampler: cannot sample from an empty storage.")
        if getattr(self._local, "pending", None) is not None:
            self._local.pending = None
            raise RuntimeError(
                "HERSampler: the previous batch was not relabelled: the replay buffer that sampled "
                "it did not call Sampler._set_sample_names after reading the storage (TorchRL's "
                "ReplayBufferEnsemble does not). Sample each HER buffer with its own "
                "(TensorDict)ReplayBuffer and concatenate the batches."
            )
        index = _randint(n, batch_size, self._rng, to_end.device)
        relabel, goal_index = self._goal_rows(index, to_end, from_start, storage.max_size)
        future = None
        if self.return_gamma is not None:  # the achieved goals from each row to its episode's end
            left = to_end[index]
            steps = torch.arange(int(left.max()) + 1, device=index.device)
            rows = (index.unsqueeze(-1) + steps) % storage.max_size
            ags = _read(storage, self.next_achieved_goal_key, rows.reshape(-1))
            future = (ags.reshape(*rows.shape, -1), steps <= left.unsqueeze(-1))
        self._local.pending = (relabel, _read(storage, self.next_achieved_goal_key, goal_index), future)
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

    def relabel(self, data: TensorDictBase, relabel: torch.Tensor, goals: torch.Tensor, future=None) -> TensorDictBase:
        """Sets the goal of rows where ``relabel`` is True to ``goals`` (``[B, goal_dim]``, one per
        row; unused where ``relabel`` is False) and recomputes every row's reward; with ``future``
        (``(achieved goals [B, L, goal_dim] from each row to its episode's end, valid mask [B, L])``) also
        its discounted return (``return_gamma``)."""
        original = data.get(self.desired_goal_key)
        relabel = relabel.to(original.device)
        goal = torch.where(relabel.unsqueeze(-1), goals.to(original.device, original.dtype), original)
        data.set(self.desired_goal_key, goal)
        if data.get(self.next_desired_goal_key, None) is not None:
            data.set(self.next_desired_goal_key, goal)
        if self.reward_input == "tensordict":
            reward = self.reward_fn(data)
        else:
            reward = self.reward_fn(data.get(self.next_achieved_goal_key), goal)
        old = data.get(self.reward_key, None)
        if old is not None:
            reward = reward.reshape(old.shape).to(old.dtype)
        else:
            reward = reward.reshape(*data.batch_size, -1)
        data.set(self.reward_key, reward)
        if self.relabelled_key is not None:
            data.set(self.relabelled_key, relabel)
        if future is not None:
            data.set(self.return_key, self._returns(goal, *future).reshape(*data.batch_size, 1).to(reward.dtype))
        return data

    def _returns(self, goal: torch.Tensor, ags: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``G_t`` of each row (see ``return_gamma``) from the achieved goals ahead of it."""
        ags, valid = ags.to(goal.device, goal.dtype), valid.to(goal.device)
        rewards = self.reward_fn(ags, goal.unsqueeze(-2).expand_as(ags)).reshape(valid.shape).double()
        gamma = self.return_gamma
        discounts = gamma ** torch.arange(valid.shape[-1], device=goal.device, dtype=torch.float64)
        length = valid.sum(-1)  # rows from this one to the episode's end, this one included
        last = rewards.gather(-1, (length - 1).unsqueeze(-1)).squeeze(-1)
        return (rewards * discounts * valid).sum(-1) + gamma**length * last / (1 - gamma)

    def sample_episodes(self, episodes: TensorDictBase, batch_size: int) -> TensorDictBase:
        """Draws ``batch_size`` relabelled transitions from in-memory flat episodes (not a buffer).

        The same relabelling as :meth:`sample`, applied to ``episodes`` (shape ``[n]``, whole
        episodes, checked row by row as a write is): baselines updates its normaliser from such a
        sample of each new batch.
        """
        if episodes.ndim != 1:
            raise ValueError(f"sample_episodes expects flat episodes [n], got batch size {tuple(episodes.batch_size)}.")
        n = episodes.shape[0]

        def not_ended():
            return f"sample_episodes: the last row does not end an episode ({self.done_key!r} is False). {_HOW_TO_WRITE}"

        to_end, from_start = self._index.episode_layout(episodes, slice(0, n), n, lambda i: i, not_ended, label="rows")
        index = _randint(n, batch_size, self._rng, to_end.device)
        relabel, goal_index = self._goal_rows(index, to_end, from_start, n)
        goals = episodes.get(self.next_achieved_goal_key)[goal_index]
        return self.relabel(episodes[index], relabel, goals)  # no returns here: they are for the loss's batches

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {"strategy": self.strategy, "k": self.k, **self._index.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict["strategy"] != self.strategy or float(state_dict["k"]) != self.k:
            raise ValueError(
                f"HERSampler.load_state_dict: state was saved with strategy={state_dict['strategy']!r}, "
                f"k={state_dict['k']}, this sampler has strategy={self.strategy!r}, k={self.k}."
            )
        self._index.load_state_dict(state_dict)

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
        meta = {
            "strategy": self.strategy,
            "k": self.k,
            "pending_sizes": [int(p.numel()) for p in state["pending"]],
            "revision": state["revision"],
            "len": state["len"],
        }
        (path / "her_sampler.json").write_text(json.dumps(meta))

    def loads(self, path):
        path = Path(path)
        meta_file, tensor_file = path / "her_sampler.json", path / "her_sampler.pt"
        for f in (meta_file, tensor_file):
            if not f.exists():
                raise FileNotFoundError(f"HERSampler.loads: {f} is missing; was it written by HERSampler.dumps?")
        meta = json.loads(meta_file.read_text())
        tensors = torch.load(tensor_file, weights_only=True, map_location="cpu")  # moved to the storage's device
        pending = list(torch.split(tensors["pending"], meta["pending_sizes"])) if meta["pending_sizes"] else []
        self.load_state_dict(
            {
                "strategy": meta["strategy"],
                "k": meta["k"],
                "to_end": tensors["to_end"],
                "from_start": tensors["from_start"],
                "pending": pending,
                "revision": meta.get("revision"),
                "len": meta.get("len", 0),
            }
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


class _EpisodeIndex:
    """Which rows of a storage hold complete episodes, and where each row's episode ends and starts.

    The write bookkeeping of :class:`HERSampler`: the writes reported by the buffer wait in
    ``pending`` until the next :meth:`update`, which checks their rows (:meth:`episode_layout`) and
    sets ``to_end`` / ``from_start`` for them. A watermark (the storage's mutation count
    ``revision`` and its length ``length`` at the last update, plus the pending writes) reveals
    writes it was not told of; after such writes :meth:`update` rebuilds the layout from the
    stored rows.
    """

    def __init__(
        self, *, done_key: NestedKey, traj_key: NestedKey | None, achieved_goal_key: NestedKey, next_achieved_goal_key: NestedKey
    ):
        self.done_key = done_key
        self.traj_key = traj_key
        self.achieved_goal_key = achieved_goal_key
        self.next_achieved_goal_key = next_achieved_goal_key
        self.empty()
        self.revision = 0  # a new sampler expects a new storage: only the writes it is told of

    def empty(self) -> None:
        self.to_end: torch.Tensor | None = None  # [capacity] int64, rows to the episode's end
        self.from_start: torch.Tensor | None = None  # [capacity] int64, rows from its start
        self.pending: list = []  # write indices (tensors, or ints from add) not yet read, in order
        # Write watermark: the layout matches the storage as it was at mutation count `revision`
        # with length `length`, plus the pending writes. None: unknown, rebuild at the next update.
        self.revision: int | None = None
        self.length = 0
        self.storage_ref = None

    def add(self, index: int) -> None:
        self.pending.append(index)

    def extend(self, index: torch.Tensor) -> None:
        if not isinstance(index, torch.Tensor):
            index = torch.as_tensor(index)
        if index.ndim != 1:
            raise ValueError(
                "HERSampler only supports 1-dimensional storages of flat transitions; got write "
                f"indices of shape {tuple(index.shape)}. Flatten episodes before writing: "
                "rb.extend(td.reshape(-1))."
            )
        self.pending.append(index.long().clone())

    def unseen_writes(self, storage: Storage) -> bool:
        """Whether the storage changed in ways the reported writes do not account for."""
        if self.revision is None:
            return True
        if self.storage_ref is not None and self.storage_ref() is not storage:
            return True
        revision = getattr(storage, "_mutation_revision", None)  # one bump per storage write
        if revision is not None and int(revision) != self.revision + len(self.pending):
            return True
        written = sum(_numel(p) for p in self.pending)
        if len(storage) != min(storage.max_size, self.length + written):
            return True
        last = next((p for p in reversed(self.pending) if _numel(p)), None)
        cursor = getattr(storage, "_last_cursor_index", None)  # last row of the last storage write
        if last is not None and cursor is not None and int(cursor) != _last(last):
            return True
        return False

    def update(self, storage: Storage) -> None:
        """Brings the layout up to date with ``storage``: the pending writes, or a rebuild after unseen writes."""
        unseen = self.unseen_writes(storage)
        if not unseen and not self.pending:
            return
        try:
            if unseen:
                self.rebuild(storage)
            else:
                self._apply_pending(storage)
        except Exception:
            # the stored rows are not a valid layout: check them again at the next sample
            self.revision, self.pending = None, []
            raise
        self.pending = []
        revision = getattr(storage, "_mutation_revision", None)
        self.revision = 0 if revision is None else int(revision)
        self.length = len(storage)
        self.storage_ref = weakref.ref(storage)

    def _layout_on(self, capacity: int, device: torch.device) -> None:
        if self.to_end is None or self.to_end.numel() != capacity:
            self.to_end = torch.zeros(capacity, dtype=torch.long, device=device)
            self.from_start = torch.zeros(capacity, dtype=torch.long, device=device)
        elif self.to_end.device != device:  # e.g. a state loaded on the CPU for a CUDA storage
            self.to_end, self.from_start = self.to_end.to(device), self.from_start.to(device)

    def _apply_pending(self, storage: Storage) -> None:
        inner = _flat_rows(storage)
        capacity = storage.max_size
        device = inner.get(self.done_key).device
        self._layout_on(capacity, device)
        pending = [_as_index(p, device) for p in self.pending]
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
            first, last = int(idx[0]), int(idx[-1])
            contiguous = first + n <= capacity and last == first + n - 1
            rows = slice(first, first + n) if contiguous else idx  # a slice reads and writes faster

            def not_ended(n=n, first=first, last=last):
                return (
                    f"HERSampler: the write of {n} transitions at storage indices {first}..{last} "
                    f"does not end an episode ({self.done_key!r} is False on its last row). "
                    f"{_HOW_TO_WRITE} Collector(..., replay_buffer=rb) in its default "
                    '"rollout" write mode cuts episodes wherever frames_per_batch ends: pass '
                    'replay_write_mode="trajectory".'
                )

            to_end, from_start = self.episode_layout(inner, rows, n, lambda i, idx=idx: int(idx[i]), not_ended)
            # An old episode whose first rows were just overwritten keeps its tail: its future
            # goals are intact, and its start moves to the first surviving row.
            after = (last + 1) % capacity
            if int(self.from_start[after]) > 0 and n < capacity:
                tail = int(self.to_end[after]) + 1
                surviving = (after + torch.arange(tail, device=device)) % capacity
                self.from_start[surviving] = torch.arange(tail, device=device)
            self.to_end[rows] = to_end
            self.from_start[rows] = from_start

    def rebuild(self, storage: Storage) -> None:
        """The layout of every stored row, read from the storage (after writes not seen)."""
        n, capacity = len(storage), storage.max_size
        if n == 0:
            self.to_end = self.from_start = None
            return
        inner = _flat_rows(storage)
        device = inner.get(self.done_key).device
        self.to_end = self.from_start = None
        self._layout_on(capacity, device)
        if n < capacity:  # round-robin fills rows 0..n-1 in order before wrapping
            rows, newest = slice(0, n), n - 1
            at = lambda i: i  # noqa: E731
        else:  # full: a ring, oldest row right after the newest one
            newest = getattr(storage, "_last_cursor_index", None)
            if newest is None:  # unknown (e.g. after loads): any episode end will do as the seam
                done = _read(inner, self.done_key, slice(0, capacity)).reshape(capacity, -1).any(-1)
                ends = done.nonzero()
                if ends.numel() == 0:
                    raise ValueError(
                        f"HERSampler: no stored row ends an episode ({self.done_key!r} is False on all "
                        f"{capacity} rows). {_HOW_TO_WRITE}"
                    )
                newest = int(ends[-1])
            newest = int(newest)
            rows = (newest + 1 + torch.arange(capacity, device=device)) % capacity
            at = lambda i: (newest + 1 + i) % capacity  # noqa: E731

        def not_ended():
            return (
                f"HERSampler: storage row {newest} (the newest stored row) does not end an episode "
                f"({self.done_key!r} is False): rows written to the storage without this sampler's "
                f"extend must hold whole episodes too. {_HOW_TO_WRITE}"
            )

        to_end, from_start = self.episode_layout(inner, rows, n, at, not_ended)
        self.to_end[rows] = to_end
        self.from_start[rows] = from_start

    def episode_layout(
        self, source: TensorDictBase, rows, n: int, at: Callable[[int], int], not_ended, label: str = "storage rows"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Checks ``n`` rows, consecutive in write order, and returns their episode bounds.

        The last row must end an episode; inside an episode (``done`` False on row ``i``) the trajectory
        id must not change and ``ag(s_{t+1})`` of row ``i`` must be ``ag(s_t)`` of row ``i + 1``.
        ``at(i)`` is the storage index of the ``i``-th row, for messages.
        """
        done = _read(source, self.done_key, rows).reshape(n, -1).any(-1)
        if not bool(done[-1]):
            raise ValueError(not_ended())
        if n > 1:
            inside = ~done[:-1]  # row i and row i + 1 belong to one episode
            traj = _read_optional(source, self.traj_key, rows)
            if traj is not None:
                traj = traj.reshape(n, -1)
                bad = inside & (traj[1:] != traj[:-1]).any(-1)
                if bool(bad.any()):
                    i = int(bad.nonzero()[0])
                    raise ValueError(
                        f"HERSampler: {self.traj_key!r} changes from {traj[i].tolist()[0]} to "
                        f"{traj[i + 1].tolist()[0]} between {label} {at(i)} and {at(i + 1)} without a done "
                        f"flag: an episode was cut short inside the write.{self._padding_hint(source, rows)} "
                        f"{_HOW_TO_WRITE}"
                    )
            ag = _read_optional(source, self.achieved_goal_key, rows)
            if ag is not None:
                ag_next = _read(source, self.next_achieved_goal_key, rows)
                bad = inside & (ag_next[:-1] != ag[1:]).reshape(n - 1, -1).any(-1)
                if bool(bad.any()):
                    i = int(bad.nonzero()[0])
                    raise ValueError(
                        f"HERSampler: the episode changes between {label} {at(i)} and {at(i + 1)} without a "
                        f"done flag ({self.next_achieved_goal_key!r} of row {at(i)} is not "
                        f"{self.achieved_goal_key!r} of row {at(i + 1)}): an episode cut short inside a write "
                        f"(variable-length episodes of a batched env, flattened) or padding would give its "
                        f"rows goals from another episode.{self._padding_hint(source, rows)} {_HOW_TO_WRITE}"
                    )
        return episode_bounds(done)

    @staticmethod
    def _padding_hint(source: TensorDictBase, rows) -> str:
        mask = _read_optional(source, _MASK_KEY, rows)
        if mask is None or bool(mask.all()):
            return ""
        return (
            f" The rows hold padding ({_MASK_KEY!r} is False): Collector(trajs_per_batch=k) pads "
            'trajectories by default (traj_format="padded"); write batch[batch["collector", "mask"]] or '
            'use traj_format="cat".'
        )

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "to_end": self.to_end,
            "from_start": self.from_start,
            "pending": [_as_index(p, None).clone() for p in self.pending],
            "revision": self.revision,
            "len": self.length,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.to_end = None if state_dict["to_end"] is None else state_dict["to_end"].clone()
        self.from_start = None if state_dict["from_start"] is None else state_dict["from_start"].clone()
        self.pending = [torch.as_tensor(p).long() for p in state_dict["pending"]]
        # States saved before the watermark existed have none: the layout is rebuilt from storage.
        self.revision = state_dict.get("revision")
        self.length = int(state_dict.get("len", 0))
        self.storage_ref = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["storage_ref"] = None  # a weak reference does not pickle; the copy checks its storage again
        return state


def _reward_input(reward_fn: Callable, given: str | None) -> str:
    """``"goals"`` for ``reward_fn(achieved_goal, desired_goal)``, ``"tensordict"`` for ``reward_fn(td)``."""
    if given is not None:
        if given not in REWARD_INPUTS:
            raise ValueError(f"HERSampler: reward_input must be one of {REWARD_INPUTS} (or None), got {given!r}.")
        return given
    try:
        params = list(inspect.signature(reward_fn).parameters.values())
    except (TypeError, ValueError):  # some builtins and C callables have no signature
        params = None
    if params is not None and not any(p.kind is p.VAR_POSITIONAL for p in params):
        required = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty]
        if len(required) == 2:
            return "goals"
        if len(required) == 1:
            return "tensordict"
    raise TypeError(
        f"HERSampler: cannot tell from the signature of {reward_fn!r} whether it is "
        "reward_fn(achieved_goal, desired_goal) or reward_fn(td); pass reward_input='goals' or "
        "reward_input='tensordict'."
    )


def _next(key: NestedKey) -> tuple:
    return ("next",) + ((key,) if isinstance(key, str) else tuple(key))


def _numel(index) -> int:
    return index.numel() if isinstance(index, torch.Tensor) else 1


def _last(index) -> int:
    return int(index[-1]) if isinstance(index, torch.Tensor) else int(index)


def _as_index(index, device) -> torch.Tensor:
    """A pending write's indices as a 1-d int64 tensor on ``device`` (None: where they are)."""
    if isinstance(index, torch.Tensor):
        return index.to(device) if device is not None else index
    return torch.full((1,), int(index), dtype=torch.long, device=device)


def _uniform(n: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    if generator is None:
        return torch.rand(n, device=device)
    return torch.rand(n, generator=generator, device=generator.device).to(device)


def _randint(high: int, n: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    if generator is None:
        return torch.randint(high, (n,), device=device)
    return torch.randint(high, (n,), generator=generator, device=generator.device).to(device)


def _flat_rows(storage: Storage) -> TensorDictBase:
    """The storage's TensorDict of rows, which must be flat transitions."""
    inner = getattr(storage, "_storage", None)
    if not isinstance(inner, TensorDictBase):
        raise TypeError(
            f"HERSampler needs a tensor storage (LazyTensorStorage, LazyMemmapStorage), got {type(storage).__name__}."
        )
    if inner.batch_dims != 1:
        raise ValueError(
            f"HERSampler: the storage holds multi-step items (storage batch size {list(inner.batch_size)}, "
            f"each item a [{', '.join(map(str, inner.batch_size[1:]))}] slice), as "
            "torchrl.collectors.Collector(env, policy, replay_buffer=rb) writes a batched env's rollout "
            'in its default "rollout" write mode; episodes then run across items. HER relabels flat '
            'transitions: pass replay_write_mode="trajectory" to the collector (complete episodes as '
            "flat rows), or write whole episodes flattened yourself, rb.extend(td.reshape(-1)), to a "
            "1-dimensional storage."
        )
    return inner


def _read(source, key: NestedKey, index: torch.Tensor | slice) -> torch.Tensor:
    """Reads one entry at ``index`` of a storage (or of its TensorDict) without materialising the
    other entries of the rows."""
    inner = source if isinstance(source, TensorDictBase) else getattr(source, "_storage", None)
    if isinstance(inner, TensorDictBase):
        return inner.get(key)[index]
    raise TypeError(f"HERSampler needs a tensor storage (LazyTensorStorage, LazyMemmapStorage), got {type(source).__name__}.")


def _read_optional(source: TensorDictBase, key: NestedKey | None, index) -> torch.Tensor | None:
    if key is None:
        return None
    column = source.get(key, None)
    return None if column is None else column[index]
