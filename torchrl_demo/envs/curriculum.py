"""A reverse curriculum over demonstration states (after RFCL: Tao et al., ICLR 2024).

The paper's resets (:class:`~torchrl_demo.envs.DemoStateReset` without a curriculum) start an
episode from a state drawn uniformly from a demonstration. A reverse curriculum orders those
starts: every demonstration ``i`` of ``S_i`` recorded states has a start step ``t_i``, first near
its end (``S_i - 1 - step_size``: the goal, the demonstration's final achieved goal, is a few steps
away). Episodes started from demonstration ``i`` start at ``t_i``; when ``threshold`` of the last
``window`` of them succeeded, ``t_i`` moves back by ``step_size`` (never below 0) and its window is
emptied; once the threshold is met at step 0 the demonstration is *done* and gets no more
curriculum starts. The next start of a demonstration is always chosen with every outcome recorded so far.

The schedule is plain state (start steps, windows, done flags): :meth:`ReverseCurriculum.state_dict`
saves it, and two copies that :meth:`~ReverseCurriculum.record` the same outcomes in the same
order are equal. That is how the recipe follows a schedule that runs in a collector's worker
process: the transform's copy learns from the episodes it runs, and the learner's copy learns the
same outcomes from the collected batches (:func:`curriculum_outcomes`), saves them with the run and
hands them to the worker of a resumed run.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["DEMO_SOURCE_KEY", "ReverseCurriculum", "curriculum_outcomes"]

# (demonstration, step) an episode started from, at its first step; (-1, -1) for every other row
DEMO_SOURCE_KEY = "demo_source"


class ReverseCurriculum:
    """Per-demonstration start steps that move back as the episodes started there succeed.

    Args:
        lengths: recorded states per demonstration (``S_i``: ``T + 1`` for a demo set of episodes of
            ``T`` steps); an int gives every demonstration that many.
        num_demos: number of demonstrations (with an int ``lengths``).

    Keyword Args:
        step_size: how far a start moves back, in demonstration steps (>= 1).
        window: outcomes per start that decide a move (>= 1).
        threshold: the fraction of successes in the window that moves the start, in ``(0, 1]``.

    Examples:
        >>> from torchrl_demo.envs import ReverseCurriculum
        >>> c = ReverseCurriculum(11, num_demos=2, step_size=5, window=2, threshold=1.0)
        >>> c.start.tolist()
        [5, 5]
        >>> c.record(0, 5, True); c.record(0, 5, True); c.start.tolist()
        [0, 5]
    """

    def __init__(self, lengths, num_demos: int | None = None, *, step_size: int = 10, window: int = 3, threshold: float = 0.6):
        if isinstance(lengths, (int, np.integer)):
            if num_demos is None or num_demos < 1:
                raise ValueError(f"ReverseCurriculum: with an int lengths, give num_demos >= 1, got {num_demos!r}.")
            lengths = [int(lengths)] * num_demos
        self.lengths = np.asarray(lengths, dtype=np.int64)
        if self.lengths.ndim != 1 or self.lengths.size < 1 or (self.lengths < 1).any():
            raise ValueError(f"ReverseCurriculum: lengths must be >= 1 per demonstration, got {lengths!r}.")
        if int(step_size) < 1 or int(window) < 1 or not 0.0 < float(threshold) <= 1.0:
            raise ValueError(
                "ReverseCurriculum: step_size and window must be >= 1 and threshold in (0, 1], got "
                f"{step_size!r}, {window!r}, {threshold!r}."
            )
        self.step_size, self.window, self.threshold = int(step_size), int(window), float(threshold)
        self.start = np.maximum(self.lengths - 1 - self.step_size, 0)
        self.done = np.zeros(self.lengths.size, dtype=bool)
        self._outcomes = np.zeros((self.lengths.size, self.window), dtype=bool)
        self._count = np.zeros(self.lengths.size, dtype=np.int64)

    @property
    def num_demos(self) -> int:
        return int(self.lengths.size)

    def choose(self, rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(demos, steps)`` for ``k`` episodes, drawn uniformly among the demonstrations not done,
        each at its start step; None when every demonstration is done."""
        active = np.flatnonzero(~self.done)
        if active.size == 0:
            return None
        demos = active[rng.integers(active.size, size=k)]
        return demos, self.start[demos].copy()

    def record(self, demo: int, step: int, success: bool) -> None:
        """The outcome of an episode started from ``(demo, step)``. Outcomes of a start the
        schedule has moved from since (an episode that began before the move) are ignored."""
        demo, step = int(demo), int(step)
        if self.done[demo] or step != self.start[demo]:
            return
        self._outcomes[demo, self._count[demo] % self.window] = bool(success)
        self._count[demo] += 1
        if self._count[demo] < self.window or self._outcomes[demo].mean() < self.threshold - 1e-9:
            return
        if self.start[demo] == 0:
            self.done[demo] = True
        else:
            self.start[demo] = max(0, self.start[demo] - self.step_size)
        self._outcomes[demo] = False
        self._count[demo] = 0

    def record_batch(self, batch: TensorDictBase) -> int:
        """Records the outcomes of a collector batch in the order its env saw them
        (:func:`curriculum_outcomes`); returns how many episodes started from a demonstration."""
        outcomes = curriculum_outcomes(batch)
        for demo, step, success in outcomes:
            self.record(demo, step, success)
        return len(outcomes)

    def stats(self) -> dict[str, float]:
        """``remaining``: mean ``t_i / (S_i - 1)`` over the demonstrations (0 for done ones), the share
        of each demonstration still in front of its episodes' starts; ``done``: demonstrations done."""
        frac = np.where(self.done, 0.0, self.start / np.maximum(self.lengths - 1, 1))
        return {"remaining": float(frac.mean()), "done": float(self.done.sum())}

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "lengths": torch.from_numpy(self.lengths.copy()),
            "start": torch.from_numpy(self.start.copy()),
            "done": torch.from_numpy(self.done.copy()),
            "outcomes": torch.from_numpy(self._outcomes.copy()),
            "count": torch.from_numpy(self._count.copy()),
            "params": torch.tensor([self.step_size, self.window, self.threshold], dtype=torch.float64),
        }

    def load_state_dict(self, state: dict) -> None:
        params = [float(x) for x in state["params"]]
        if not np.array_equal(state["lengths"].numpy(), self.lengths) or params != [self.step_size, self.window, self.threshold]:
            raise ValueError(
                "ReverseCurriculum.load_state_dict: the saved schedule is of other demonstrations or settings "
                f"(lengths, step_size, window, threshold {params}); expected {self.num_demos} demonstrations and "
                f"{[self.step_size, self.window, self.threshold]}."
            )
        self.start = state["start"].numpy().copy()
        self.done = state["done"].numpy().copy()
        self._outcomes = state["outcomes"].numpy().copy()
        self._count = state["count"].numpy().copy()

    def __eq__(self, other) -> bool:
        if not isinstance(other, ReverseCurriculum):
            return NotImplemented
        a, b = self.state_dict(), other.state_dict()
        return all(torch.equal(a[k], b[k]) for k in a)

    def __repr__(self) -> str:
        s = self.stats()
        return (
            f"ReverseCurriculum(demos={self.num_demos}, step_size={self.step_size}, window={self.window}, "
            f"threshold={self.threshold}, remaining={s['remaining']:.2f}, done={int(s['done'])})"
        )


def curriculum_outcomes(
    batch: TensorDictBase, done_key=("next", "done"), success_key=("next", "is_success")
) -> list[tuple[int, int, bool]]:
    """``[(demo, step, success), ...]`` of the episodes of a collector batch ``[num_envs, L]`` that
    started from a demonstration state (their first step holds :data:`DEMO_SOURCE_KEY`), ordered
    as the env finished them: by the time step of their last step, then by copy; success is
    ``is_success`` at that last step. Episodes that began before the batch are not in it.

    Args:
        batch: a collector batch ``[num_envs, L]`` (or ``[L]``) of an env with a
            :class:`~torchrl_demo.envs.DemoStateReset` that has a curriculum (it writes
            :data:`DEMO_SOURCE_KEY`).
        done_key, success_key: where episode ends and their success are read.

    Returns:
        The list of ``(demo, step, success)``; empty when the batch has no :data:`DEMO_SOURCE_KEY`.
    """
    if DEMO_SOURCE_KEY not in batch.keys():
        return []
    if batch.ndim == 1:
        batch = batch.unsqueeze(0)
    n, length = batch.shape[0], batch.shape[1]
    source = batch.get(DEMO_SOURCE_KEY).reshape(n, length, 2)
    done = batch.get(done_key).reshape(n, length)
    success = batch.get(success_key).reshape(n, length)
    out = []
    first = [0] * n  # where each copy's current episode began in this batch
    for t in range(length):
        for i in range(n):
            if not bool(done[i, t]):
                continue
            demo, step = (int(x) for x in source[i, first[i]])
            if demo >= 0:
                out.append((demo, step, bool(success[i, t])))
            first[i] = t + 1
    return out
