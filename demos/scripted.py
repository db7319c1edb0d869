"""Scripted demonstrators for the Fetch tasks, written against the observation layout.

They read only what the policy sees (``observation``, ``desired_goal``), with these offsets of
gymnasium-robotics' Fetch observation (25 dims; Reach has 10):

    grip_pos 0:3 | object_pos 3:6 | object_rel_pos 6:9 | gripper_state 9:11 | object_rot 11:14
    object_velp 14:17 | object_velr 17:20 | grip_velp 20:23 | gripper_vel 23:25

Actions are ``(dx, dy, dz, gripper)`` in ``[-1, 1]``: a position step of up to 5 cm and the
finger command (``+1`` opens, ``-1`` closes).

Quality is controlled by :class:`Quality`: Gaussian action noise, "hesitation" (steps where the
demonstrator holds still), and an imperfect grasp (the fingers open again with some probability
per step while carrying). The defaults are deliberately imperfect, like the paper's VR demos.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["Quality", "ScriptedDemonstrator", "DEMONSTRATORS", "DEFAULT_QUALITY", "make_demonstrator"]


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


class ReachDemonstrator(ScriptedDemonstrator):
    task = "FetchReach-v4"

    def plan(self, obs, goal):
        return np.concatenate([self._move(goal, obs[0:3]), [0.0]])


class PushDemonstrator(ScriptedDemonstrator):
    """Goes behind the block (on the far side from the goal), lowers, and pushes it to the goal."""

    task = "FetchPush-v4"
    behind = 0.06

    def plan(self, obs, goal):
        grip, obj = obs[0:3], obs[3:6]
        dist, direction, start = self._push_line(obj, goal)
        if self.phase == 0:  # above the start point (rising first, so as not to drag the block)
            target = start + np.array([0.0, 0.0, 0.08])
            if grip[2] < obj[2] + 0.06 and np.linalg.norm(grip[:2] - target[:2]) > 0.02:
                target = np.array([*grip[:2], obj[2] + 0.08])
            if np.linalg.norm(grip[:2] - start[:2]) < 0.01:
                self.phase = 1
        elif self.phase == 1:  # down to the block's height
            target = start
            if abs(grip[2] - start[2]) < 0.01:
                self.phase = 2
        else:  # push: the gripper goes just behind the block, moved on by the remaining distance
            if dist < 0.015:
                return np.array([0.0, 0.0, 0.0, -1.0])  # there: hold still
            target = np.array([*(obj[:2] - (self.behind - 0.03) * direction + min(dist, 0.03) * direction), obj[2]])
            # not behind the block any more (it went sideways or past the goal): start over
            behind = np.dot(obj[:2] - grip[:2], direction)
            if dist > 0.03 and (behind < 0.0 or np.linalg.norm(obj[:2] - grip[:2]) > 0.1):
                self.phase = 0
        return np.concatenate([self._move(target, grip), [-1.0]])


class PickAndPlaceDemonstrator(ScriptedDemonstrator):
    """Opens, goes above the block, descends, closes, carries it to the goal."""

    task = "FetchPickAndPlace-v4"

    def plan(self, obs, goal):
        grip, obj = obs[0:3], obs[3:6]
        gripper = 1.0
        if self.phase == 0:  # above the block, fingers open
            target = obj + np.array([0.0, 0.0, 0.05])
            if np.linalg.norm(grip - target) < 0.01:
                self.phase = 1
        elif self.phase == 1:  # descend around it
            target = obj
            if np.linalg.norm(grip - obj) < 0.01:
                self.phase, self.closing = 2, 0
        elif self.phase == 2:  # close the fingers
            target, gripper = obj, -1.0
            self.closing += 1
            if self.closing >= 4:
                self.phase = 3
        else:  # carry to the goal
            target, gripper = goal, -1.0
            if self.dropped or (self.quality.drop > 0 and self.rng.random() < self.quality.drop):
                self.dropped, gripper = True, 1.0
            if np.linalg.norm(obj - grip) > 0.05 and not self.dropped:
                self.phase = 0  # the block slipped out: try again
        return np.concatenate([self._move(target, grip), [gripper]])


class SlideDemonstrator(ScriptedDemonstrator):
    """Places the gripper behind the puck and strikes it towards the goal with a speed that
    grows with the distance (a crude, often wrong guess of the friction: demos mostly fail)."""

    task = "FetchSlide-v4"

    def plan(self, obs, goal):
        grip, obj = obs[0:3], obs[3:6]
        dist, direction, start = self._push_line(obj, goal)
        if self.phase == 0:
            target = start + np.array([0.0, 0.0, 0.05])
            if np.linalg.norm(grip[:2] - target[:2]) < 0.01:
                self.phase = 1
        elif self.phase == 1:
            target = start
            if abs(grip[2] - start[2]) < 0.01:
                self.phase, self.strike = 2, 0
        elif self.phase == 2:  # strike: a few steps of full speed along the direction
            self.strike += 1
            steps = int(np.clip(2 + 8 * dist, 2, 6))
            if self.strike > steps:
                self.phase = 3
            return np.array([*direction, 0.0, -1.0])
        else:  # stay back and let the puck slide
            return np.array([0.0, 0.0, 0.0, -1.0])
        return np.concatenate([self._move(target, grip), [-1.0]])


DEMONSTRATORS = {
    cls.task: cls for cls in (ReachDemonstrator, PushDemonstrator, PickAndPlaceDemonstrator, SlideDemonstrator)
}


# Default quality per task: imperfect like the paper's VR demos. Success of 100 demos (--seed
# 0), measured with demos/collect.py: Reach 1.00, Push ~0.73, PickAndPlace ~0.87, Slide ~0.04
# (exact figures per release in demos/README.md).
DEFAULT_QUALITY = {
    "FetchReach-v4": Quality(action_noise=0.1, hesitation=0.05),
    "FetchPush-v4": Quality(action_noise=0.05, hesitation=0.02),
    "FetchPickAndPlace-v4": Quality(action_noise=0.1, hesitation=0.05, drop=0.012),
    "FetchSlide-v4": Quality(action_noise=0.1, hesitation=0.05),
}


def make_demonstrator(task: str, quality: Quality | None = None, seed: int = 0) -> ScriptedDemonstrator:
    """The scripted demonstrator of ``task`` (``quality`` defaults to ``DEFAULT_QUALITY[task]``)."""
    if task not in DEMONSTRATORS:
        raise ValueError(f"No scripted demonstrator for {task!r}; available: {sorted(DEMONSTRATORS)}.")
    return DEMONSTRATORS[task](quality or DEFAULT_QUALITY[task], seed)
