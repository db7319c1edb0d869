"""What every scripted demonstrator shares: :class:`Quality` (its imperfection knobs) and
:class:`ScriptedDemonstrator` (``act(observation, desired_goal) -> action``, with its own RNG).

Actions are ``(dx, dy, dz, gripper)`` in ``[-1, 1]``: a position step of up to 5 cm and the
finger command (``+1`` opens, ``-1`` closes). Quality adds Gaussian action noise, "hesitation"
(steps where the demonstrator holds still) and an imperfect grasp (the fingers open again with
some probability per step while carrying).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Quality", "ScriptedDemonstrator"]


@dataclass
class Quality:
    """How imperfect a scripted demonstrator is."""

    action_noise: float = 0.1
    """Std of Gaussian noise added to every action component (actions are clipped to [-1, 1])."""
    hesitation: float = 0.05
    """Probability per step of a zero position action (the demonstrator pauses)."""
    drop: float = 0.0
    """Probability per step, while carrying an object, of opening the fingers (imperfect grasp)."""
    gain: float = 10.0
    """Proportional gain from position error (m) to action."""

    # (field, lowest, highest, lowest allowed itself): checked at construction
    _bounds = (("action_noise", 0.0, np.inf, True), ("hesitation", 0.0, 1.0, True), ("drop", 0.0, 1.0, True),
               ("gain", 0.0, np.inf, False))  # fmt: skip

    def __post_init__(self):
        for name, low, high, closed in self._bounds:
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and np.isfinite(value) and (value >= low if closed else value > low)
            if not (ok and value <= high):
                bound = f"{'>=' if closed else '>'} {low}" + (f" and <= {high}" if np.isfinite(high) else "")
                raise ValueError(f"{type(self).__name__}: {name} must be a finite number {bound}, got {value!r}.")

    def to_dict(self) -> dict:
        return asdict(self)


class ScriptedDemonstrator:
    """Base class: ``act(observation, desired_goal) -> action`` for one env, with its own RNG."""

    task: str = ""

    def __init__(self, quality: Quality | None = None, seed: int = 0):
        self.quality = quality or Quality()
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Called at the start of each episode."""
        self.phase = 0
        self.dropped = False

    behind = 0.05  # m behind the object's centre along the push direction

    def _push_line(self, obj: np.ndarray, goal: np.ndarray):
        """Distance object -> goal (xy), unit push direction, and the point behind the object."""
        to_goal = goal[:2] - obj[:2]
        dist = float(np.linalg.norm(to_goal))
        direction = to_goal / dist if dist > 1e-6 else np.zeros(2)
        return dist, direction, np.array([*(obj[:2] - self.behind * direction), obj[2]])

    def _move(self, target: np.ndarray, grip: np.ndarray) -> np.ndarray:
        return np.clip(self.quality.gain * (target - grip), -1.0, 1.0)

    def plan(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        action = np.asarray(self.plan(np.asarray(obs, dtype=np.float64), np.asarray(goal, dtype=np.float64)), dtype=np.float64)
        q = self.quality
        if q.hesitation > 0 and self.rng.random() < q.hesitation:
            action[:3] = 0.0
        if q.action_noise > 0:
            action = action + self.rng.normal(0.0, q.action_noise, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
