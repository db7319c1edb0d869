"""Batches of agent and demonstration rows from two replay buffers (Nair et al. 2018: N + N_D)."""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from torchrl_demo.data.demos import IS_DEMO_KEY

__all__ = ["DemoMixReplayBuffer"]


class DemoMixReplayBuffer:
    """An agent replay buffer and a fixed demonstration buffer behind one ``extend`` / ``sample``.

    The shape of TorchRL's :class:`~torchrl.data.OfflineToOnlineReplayBuffer` (new experience goes
    to the online side, every batch has an exact split), for the paper's batches: each one is
    ``batch_size`` agent rows, then ``demo_batch_size`` demo rows, with the bool mask ``is_demo``
    (:data:`~torchrl_demo.data.IS_DEMO_KEY`) that the BC term of
    :class:`~torchrl_demo.objectives.GoalDDPGLoss` reads. Each side relabels with its own sampler
    (a :class:`~torchrl_demo.data.HERSampler`): TorchRL's class builds its online buffer with the
    default sampler, so it cannot hold a HER buffer, and it has no demo mask.

    Args:
        agent: the buffer that :meth:`extend` writes (e.g. a ``TensorDictReplayBuffer`` over a
            :class:`~torchrl_demo.data.PackedTensorStorage` with a ``HERSampler``); a collector may
            write it directly (``Collector(replay_buffer=mix.agent, ...)``).
        demos: the demonstration buffer (:func:`~torchrl_demo.data.make_demo_buffer`); None: agent
            rows only (``is_demo`` all False).

    Keyword Args:
        batch_size: agent rows per batch (default: the agent buffer's own batch size).
        demo_batch_size: demo rows per batch (N_D; 0 with ``demos=None``).
        keys: the entries a batch keeps (e.g. ``loss.in_keys``); both sides must have them, and a
            missing one is a ``KeyError``. None: the entries both sides have (but the sampler's
            ``index``): entries only one side carries, such as a collector's ``("collector", ...)``
            bookkeeping on the agent rows, have no value for the other side's rows and are left out,
            so a buffer that a collector writes needs no ``keys``.

    Examples:
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> from torchrl_demo.data import DemoMixReplayBuffer, HERSampler, PackedTensorStorage, make_demo_buffer
        >>> from torchrl_demo.testing import PointGoalEnv, collect_point_demos
        >>> env = PointGoalEnv(num_envs=4)
        >>> agent = TensorDictReplayBuffer(storage=PackedTensorStorage(1000), sampler=HERSampler(env.reward_fn))
        >>> demos = make_demo_buffer(collect_point_demos(env, seed=0), env.reward_fn, batch_size=16)
        >>> mix = DemoMixReplayBuffer(agent, demos, batch_size=32, demo_batch_size=16)
        >>> _ = mix.extend(env.rollout(10, break_when_any_done=False).reshape(-1))  # whole episodes, to the agent side
        >>> mix.sample().shape              # one batch: 32 agent rows, then 16 demo rows
        torch.Size([48])
        >>> mix.sample(40).shape            # 40 batches in one call per buffer (one per cycle)
        torch.Size([40, 48])
    """

    def __init__(
        self,
        agent: ReplayBuffer,
        demos: ReplayBuffer | None = None,
        *,
        batch_size: int | None = None,
        demo_batch_size: int = 0,
        keys: list | None = None,
    ):
        batch_size = agent.batch_size if batch_size is None else batch_size
        if not (isinstance(batch_size, int) and batch_size >= 1):
            raise ValueError(f"DemoMixReplayBuffer: batch_size must be an int >= 1 (or the agent buffer's), got {batch_size!r}.")
        if not (isinstance(demo_batch_size, int) and demo_batch_size >= 0):
            raise ValueError(f"DemoMixReplayBuffer: demo_batch_size must be an int >= 0, got {demo_batch_size!r}.")
        if demos is None and demo_batch_size:
            raise ValueError(f"DemoMixReplayBuffer: demo_batch_size={demo_batch_size} needs a demos buffer.")
        self.agent, self.demos = agent, demos
        self.batch_size, self.demo_batch_size = batch_size, demo_batch_size
        self.keys = None if keys is None else list(dict.fromkeys([*keys, IS_DEMO_KEY]))

    def extend(self, data: TensorDictBase) -> torch.Tensor:
        """Writes ``data`` (whole episodes) to the agent buffer; returns their indices there."""
        return self.agent.extend(data)

    def __len__(self) -> int:
        """Rows in the agent buffer (the demonstrations are fixed)."""
        return len(self.agent)

    @property
    def rows(self) -> int:
        """Rows per batch: ``batch_size + demo_batch_size``."""
        return self.batch_size + self.demo_batch_size

    def sample(self, num_batches: int | None = None, *, keys: list | None = None) -> TensorDictBase:
        """One batch ``[rows]`` (``num_batches`` None) or ``num_batches`` batches ``[num_batches, rows]``
        drawn with one ``sample`` call per buffer: in each, ``batch_size`` agent rows then
        ``demo_batch_size`` demo rows. ``keys``: the entries to keep, for this call (None: the
        constructor's ``keys``)."""
        n = 1 if num_batches is None else num_batches
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"DemoMixReplayBuffer.sample: num_batches must be an int >= 1, got {num_batches!r}.")
        with warnings.catch_warnings():
            # TorchRL warns whenever sample(n) differs from the buffer's batch_size: here it may, on purpose
            warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
            agent = self.agent.sample(n * self.batch_size)
            demo = self.demos.sample(n * self.demo_batch_size) if self.demo_batch_size else None
        agent.set(IS_DEMO_KEY, torch.zeros(agent.shape[0], dtype=torch.bool, device=agent.device))
        keys = self.keys if keys is None else list(dict.fromkeys([*keys, IS_DEMO_KEY]))
        if keys is None:
            keys = [k for k in agent.keys(include_nested=True, leaves_only=True) if k != "index"]
            if demo is not None:
                shared = set(demo.keys(include_nested=True, leaves_only=True))
                keys = [k for k in keys if k in shared]
        parts = [("agent", agent)] + ([("demo", demo)] if demo is not None else [])
        for name, part in parts:
            present = set(part.keys(include_nested=True, leaves_only=True))
            missing = [k for k in keys if k not in present]
            if missing:
                raise KeyError(f"DemoMixReplayBuffer.sample: the {name} rows lack the entries {missing}.")
        agent = agent.select(*keys).reshape(n, self.batch_size)
        if demo is not None:
            agent = torch.cat([agent, demo.select(*keys).reshape(n, self.demo_batch_size)], dim=1)
        return agent.reshape(-1) if num_batches is None else agent

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(agent_rows={len(self.agent)}, batch_size={self.batch_size}, "
            f"demo_rows={0 if self.demos is None else len(self.demos)}, demo_batch_size={self.demo_batch_size})"
        )
