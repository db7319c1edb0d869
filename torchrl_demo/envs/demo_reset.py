"""Resets to demonstration states (Nair et al. 2018, "Resets to demonstration states").

"We first sample a demonstration D = (x_0, u_0, x_1, u_1, ... x_N, u_N) from the set of
demonstrations. We then uniformly sample a state x_i from D. As in HER, we use the final state
achieved in the demonstration as the goal": with probability ``p`` (the paper resets "some
training episodes" and does not say how many) an episode starts from the simulator state of one
of the ``T + 1`` recorded states (before each of the ``T`` steps, and the final one) of a
demonstration drawn uniformly from a demo set, with that demonstration's final achieved goal as
its desired goal; otherwise it starts from the env's own reset.

:class:`DemoStateReset` is a TorchRL :class:`~torchrl.envs.transforms.Transform` on any env that
implements the small :class:`RestorableEnv` protocol (restore given copies to given states and goals,
read the current observation, say whether recorded states fit): the transform chooses, the env
restores. :class:`~torchrl_demo.envs.FetchEnv` implements it for every Fetch and stacking task
(batched in-process; the exact ``mj_setState`` restore of :mod:`torchrl_demo.envs.sim_state`), and so
does the MuJoCo-free :class:`~torchrl_demo.testing.PointGoalEnv` (its state is the point's position). It acts on every reset,
full or partial (a collector's automatic resets of finished copies pass a ``"_reset"`` mask), after
the env's own reset, so the episode's time limit counts the usual number of steps from the demo
state. For worker processes, give each worker its own transform (``make_fetch_env(...,
demo_reset=...)`` does, with one random stream per worker). Never put it on an evaluation env.
Put it first (innermost) in a chain of transforms: it rewrites the reset's observation and goals
after the env's reset, so a transform before it would have seen the pre-restore ones.

It marks the episodes it starts: the entry ``"demo_start"`` (bool, ``[*batch, 1]``, in the
observation spec) is True in a reset's output for each copy started from a demo state and False
otherwise, and False after every step. In a collector's batch it is therefore True exactly at the
first step of the episodes that start from a demo state, wherever the env ran (this process, a
``ParallelEnv``, a collector's worker process or a Ray worker), which is how the recipe counts them
(``train/demo_reset_fraction``); the counts :attr:`resets` and :attr:`demo_resets` are of this
process's copy of the transform only.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_demo.envs.curriculum import DEMO_SOURCE_KEY, ReverseCurriculum

__all__ = ["DEMO_START_KEY", "DemoStateReset", "RestorableEnv"]

_ENTRIES = ("observation", "achieved_goal", "desired_goal", "is_success")
DEMO_START_KEY = "demo_start"  # True at the first step of an episode started from a demo state


@runtime_checkable
class RestorableEnv(Protocol):
    """What :class:`DemoStateReset` needs of the (base) env it is attached to.

    The env's batch is its copies (batch size ``[n]``, or ``[]`` for one copy); a state is a float64
    vector of the env's own kind (a MuJoCo ``mj_getState`` vector for :class:`~torchrl_demo.envs.FetchEnv`),
    as a demo set records it under ``sim_state``. A protocol: nothing to construct; an env satisfies it by
    having the three methods.

    Examples:
        >>> from torchrl_demo.envs import RestorableEnv
        >>> from torchrl_demo.testing import PointGoalEnv
        >>> isinstance(PointGoalEnv(), RestorableEnv)
        True
    """

    def restore_copies(self, copies: Sequence[int], states: Sequence[np.ndarray], goals: Sequence[np.ndarray]) -> None:
        """Puts copy ``copies[j]`` into state ``states[j]`` with desired goal ``goals[j]``, as the start of
        its current episode (called right after the copy's reset: its time limit counts from there)."""

    def current_observation(self) -> TensorDictBase:
        """``observation``, ``achieved_goal``, ``desired_goal`` and ``is_success`` of every copy, now."""

    def check_restorable(self, task: str, state_size: int, goal_dim: int) -> None:
        """Raises ``ValueError`` saying why, unless states of ``state_size`` entries and goals of ``goal_dim``
        entries recorded on ``task`` can be restored into this env."""


class DemoStateReset(Transform):
    """With probability ``p``, a reset copy starts from a demonstration state.

    Args:
        states: float64 ``[num_episodes, S, state_size]``, the recorded simulator states to start
            from (:meth:`from_demo_set`: a demo set's ``sim_state`` before each step and the final
            ``("next", "sim_state")``, ``S = T + 1``).
        final_goals: ``[num_episodes, goal_dim]``, each demonstration's final achieved goal (the
            desired goal of an episode started from one of its states).

    Keyword Args:
        p: probability that a reset copy starts from a demonstration state, in ``[0, 1]``.
        task: the task the demonstrations were recorded on; attaching the transform to an env of
            another task is an error.
        seed: seed of the transform's own random stream (``numpy.random.Generator``: which copies,
            episodes and steps).
        curriculum: a :class:`~torchrl_demo.envs.ReverseCurriculum` over these demonstrations: a
            demo start is at the demonstration's current start step instead of a uniform one, and
            the transform records the outcome of each such episode (``is_success`` at its last
            step) into it. It also writes :data:`~torchrl_demo.envs.curriculum.DEMO_SOURCE_KEY`,
            ``(demonstration, step)`` (int64 ``[*batch, 2]``) at each episode's first step,
            ``(-1, -1)`` elsewhere, so a learner can follow the schedule from collected batches.
            None (default): the paper's uniform choice.

    Attributes:
        resets, demo_resets: counts of copies reset so far, and of those started from a demo state.
        last: ``[(copy, episode, step), ...]`` of the latest reset's demo starts.

    Build it from a demo set directory with :meth:`from_demo_set`.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_demo.envs import DemoStateReset
        >>> from torchrl_demo.testing import PointGoalEnv, collect_point_demos
        >>> demos = collect_point_demos(PointGoalEnv(num_envs=4), seed=0, with_states=True)  # 4 episodes
        >>> reset = DemoStateReset(demos["sim_state"], demos["next", "achieved_goal"][:, -1], p=1.0, task="PointGoal")
        >>> TransformedEnv(PointGoalEnv(num_envs=2), reset).reset()["demo_start"].all()
        tensor(True)
    """

    def __init__(
        self,
        states: torch.Tensor,
        final_goals: torch.Tensor,
        *,
        p: float,
        task: str,
        seed: int = 0,
        curriculum: ReverseCurriculum | None = None,
    ):
        super().__init__(in_keys=[], out_keys=[DEMO_START_KEY] + ([DEMO_SOURCE_KEY] if curriculum is not None else []))
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"DemoStateReset: p must be in [0, 1], got {p!r}.")
        # numpy, not torch: the transform is pickled to worker processes, where torch tensors would
        # travel through shared-memory file descriptors
        states = np.ascontiguousarray(torch.as_tensor(states, dtype=torch.float64).numpy())
        final_goals = np.ascontiguousarray(torch.as_tensor(final_goals, dtype=torch.float64).numpy())
        if states.ndim != 3 or final_goals.ndim != 2 or final_goals.shape[0] != states.shape[0] or states.shape[0] < 1:
            raise ValueError(
                "DemoStateReset: states must be [num_episodes, S, state_size] and final_goals [num_episodes, goal_dim] "
                f"with the same num_episodes >= 1, got {tuple(states.shape)} and {tuple(final_goals.shape)}."
            )
        if not (np.isfinite(states).all() and np.isfinite(final_goals).all()):
            raise ValueError("DemoStateReset: the demonstration states or goals hold NaN or inf values.")
        self.states, self.final_goals = states, final_goals
        if curriculum is not None and (curriculum.num_demos != states.shape[0] or (curriculum.lengths != states.shape[1]).any()):
            raise ValueError(
                f"DemoStateReset: the curriculum is over {curriculum.num_demos} demonstrations of lengths "
                f"{sorted(set(curriculum.lengths.tolist()))}, the states are {states.shape[0]} of {states.shape[1]}."
            )
        self.curriculum = curriculum
        self._source: np.ndarray | None = None  # per copy: (demo, step) its episode started from, or -1
        self.p, self.task, self.seed = float(p), str(task), int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.resets = self.demo_resets = 0
        self.last: list[tuple[int, int, int]] = []

    @classmethod
    def from_demo_set(
        cls,
        path: str | Path,
        *,
        p: float,
        seed: int = 0,
        task: str | None = None,
        num_episodes: int | None = None,
        curriculum: dict | None = None,
    ) -> "DemoStateReset":
        """The transform over the demo set at ``path`` (validated by
        :func:`~torchrl_demo.data.demos.load_demo_set`; it must hold simulator states). ``task``,
        if given, must be the set's task. ``num_episodes``: the set's first episodes only (None:
        all). ``curriculum``: the keyword arguments of a :class:`ReverseCurriculum` over them
        (``step_size``, ``window``, ``threshold``); None: uniform starts."""
        from torchrl_demo.data.demos import DemoSetError, load_demo_set  # noqa: PLC0415 (import cycle: data imports envs)

        episodes, metadata = load_demo_set(path, task=task)
        if not metadata["has_sim_state"]:
            raise DemoSetError(
                f"{Path(path) / 'metadata.json'}: this demo set has no simulator states (has_sim_state is false); "
                "resets to demonstration states need a set recorded by demos.collect."
            )
        if num_episodes is not None:
            if num_episodes < 1:
                raise ValueError(f"DemoStateReset.from_demo_set: num_episodes must be >= 1, got {num_episodes}.")
            episodes = episodes[:num_episodes]
        states = torch.cat([episodes.get("sim_state"), episodes.get(("next", "sim_state"))[:, -1:]], 1)
        schedule = None if curriculum is None else ReverseCurriculum(states.shape[1], num_demos=states.shape[0], **curriculum)
        return cls(
            states, episodes.get(("next", "achieved_goal"))[:, -1], p=p, task=metadata["task"], seed=seed, curriculum=schedule
        )

    def for_worker(self, worker: int) -> "DemoStateReset":
        """A copy with the same demonstrations and its own random stream (one per worker process);
        the curriculum is copied too (each copy then follows the episodes it runs)."""
        seed = int(np.random.SeedSequence(self.seed, spawn_key=(int(worker),)).generate_state(1, np.uint64)[0] >> 1)
        return type(self)(
            self.states, self.final_goals, p=self.p, task=self.task, seed=seed, curriculum=copy.deepcopy(self.curriculum)
        )

    def _restorable_env(self) -> RestorableEnv:
        parent = self.parent
        base = parent.base_env if parent is not None else None
        if not isinstance(base, RestorableEnv):
            raise TypeError(
                f"DemoStateReset restores recorded states into an env with restore_copies, current_observation and "
                f"check_restorable (torchrl_demo.envs.RestorableEnv), got {type(base).__name__}; for worker processes give "
                "each worker's env its own transform (make_fetch_env(..., demo_reset=...))."
            )
        return base

    def set_container(self, container) -> None:
        # attached to an env: refuse a demo set of another task (or model) before any episode
        super().set_container(container)
        parent = self.parent
        if parent is not None and getattr(parent, "base_env", None) is not None:
            self._restorable_env().check_restorable(self.task, self.states.shape[-1], self.final_goals.shape[-1])

    def transform_observation_spec(self, observation_spec):
        observation_spec[DEMO_START_KEY] = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device
        )
        if self.curriculum is not None:
            observation_spec[DEMO_SOURCE_KEY] = Unbounded(
                shape=(*observation_spec.shape, 2), dtype=torch.int64, device=observation_spec.device
            )
        return observation_spec

    def _marks(self, td: TensorDictBase, rows=(), sources=None) -> TensorDictBase:
        mark = torch.zeros((*td.batch_size, 1), dtype=torch.bool, device=td.device)
        if len(rows):
            if td.batch_size:
                mark[torch.as_tensor(rows)] = True
            else:
                mark[:] = True
        td.set(DEMO_START_KEY, mark)
        if self.curriculum is not None:
            source = torch.full((*td.batch_size, 2), -1, dtype=torch.int64, device=td.device)
            if len(rows):
                values = torch.as_tensor(np.asarray(sources), dtype=torch.int64)
                if td.batch_size:
                    source[torch.as_tensor(rows)] = values
                else:
                    source[:] = values[0]
            td.set(DEMO_SOURCE_KEY, source)
        return td

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.curriculum is not None and self._source is not None:
            # the outcome of each episode that ends here and started from a demo state, in copy order
            done = next_tensordict.get("done").reshape(-1).tolist()
            success = next_tensordict.get("is_success").reshape(-1).tolist()
            for i, (d, ok) in enumerate(zip(done, success)):
                if d and self._source[i, 0] >= 0:
                    self.curriculum.record(self._source[i, 0], self._source[i, 1], bool(ok))
                    self._source[i] = -1
        return self._marks(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        env = self._restorable_env()
        n = env.batch_size.numel()
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        reset = list(range(n)) if mask is None else mask.reshape(n, -1).any(-1).nonzero().reshape(-1).tolist()
        self.resets += len(reset)
        self.last = []
        if self._source is None:
            self._source = np.full((n, 2), -1, dtype=np.int64)
        self._source[reset] = -1
        if not reset or self.p == 0.0:
            return self._marks(tensordict_reset)
        chosen = [i for i, u in zip(reset, self.rng.random(len(reset))) if u < self.p]
        if not chosen:
            return self._marks(tensordict_reset)
        k = len(chosen)
        if self.curriculum is None:
            episode = self.rng.integers(self.states.shape[0], size=k)
            step = self.rng.integers(self.states.shape[1], size=k)
        else:
            picked = self.curriculum.choose(self.rng, k)
            if picked is None:  # every demonstration is done: the env's own resets
                return self._marks(tensordict_reset)
            episode, step = picked
            self._source[chosen] = np.stack([episode, step], -1)
        env.restore_copies(chosen, self.states[episode, step], self.final_goals[episode])
        self.demo_resets += k
        self.last = list(zip(chosen, episode.tolist(), step.tolist()))
        sources = np.stack([episode, step], -1)
        now = env.current_observation()
        if not env.batch_size:  # unbatched: one copy
            for key in _ENTRIES:
                tensordict_reset.set(key, now.get(key))
            return self._marks(tensordict_reset, chosen, sources)
        rows = torch.as_tensor(chosen)
        for key in _ENTRIES:
            value = tensordict_reset.get(key).clone()
            value[rows] = now.get(key)[rows]
            tensordict_reset.set(key, value)
        return self._marks(tensordict_reset, chosen, sources)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(p={self.p}, task={self.task!r}, episodes={self.states.shape[0]}, "
            f"steps={self.states.shape[1]}, seed={self.seed}"
            + (f", curriculum={self.curriculum!r})" if self.curriculum is not None else ")")
        )
