"""Scripted demonstrators for the Fetch tasks (Reach, Push, PickAndPlace, Slide), written against
the observation layout.

They read only what the policy sees (``observation``, ``desired_goal``), with these offsets of
gymnasium-robotics' Fetch observation (25 dims; Reach has 10):

    grip_pos 0:3 | object_pos 3:6 | object_rel_pos 6:9 | gripper_state 9:11 | object_rot 11:14
    object_velp 14:17 | object_velr 17:20 | grip_velp 20:23 | gripper_vel 23:25

Their failures are random per-step events (:class:`~demos.scripted.base.Quality`); the defaults
(:data:`DEFAULT_QUALITY`) are deliberately imperfect, like the paper's VR demos.
"""

from __future__ import annotations

import numpy as np

from demos.scripted.base import Quality, ScriptedDemonstrator

__all__ = [
    "ReachDemonstrator",
    "PushDemonstrator",
    "PickAndPlaceDemonstrator",
    "SlideDemonstrator",
    "DEMONSTRATORS",
    "DEFAULT_QUALITY",
]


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


# task -> demonstrator class
DEMONSTRATORS = {cls.task: cls for cls in (ReachDemonstrator, PushDemonstrator, PickAndPlaceDemonstrator, SlideDemonstrator)}

# Default quality per task: imperfect like the paper's VR demos. Success of 100 demos (--seed
# 0), measured with demos/collect.py: Reach 1.00, Push ~0.73, PickAndPlace ~0.87, Slide ~0.04
# (exact figures per release in demos/README.md).
DEFAULT_QUALITY = {
    "FetchReach-v4": Quality(action_noise=0.1, hesitation=0.05),
    "FetchPush-v4": Quality(action_noise=0.05, hesitation=0.02),
    "FetchPickAndPlace-v4": Quality(action_noise=0.1, hesitation=0.05, drop=0.012),
    "FetchSlide-v4": Quality(action_noise=0.1, hesitation=0.05),
}
