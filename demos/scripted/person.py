"""Person-like demonstrators (``style="person"``) for Push, Slide and PickAndPlace.

Their errors are functions of the situation (where the object and the goal are) instead of
per-step coin flips, so that behaviour cloning inherits them instead of averaging them away;
:class:`PersonQuality`'s one knob ``quality`` (0..1) scales them. Measured success and failure
breakdowns: demos/README.md, "Person-like demonstrations".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from demos.scripted.base import Quality, ScriptedDemonstrator

__all__ = [
    "PersonQuality",
    "PersonDemonstrator",
    "PersonPushDemonstrator",
    "PersonPickAndPlaceDemonstrator",
    "PersonSlideDemonstrator",
    "PERSON_DEMONSTRATORS",
    "DEFAULT_PERSON_QUALITY",
]


@dataclass
class PersonQuality(Quality):
    """Quality of the person-like demonstrators (``--style person``): one knob, ``quality``,
    scales every situation-dependent imperfection by ``severity = 1 - quality`` (1: none of them,
    0: twice the default's). The common fields keep their meaning; ``action_noise`` is a small
    tremor that ``quality`` does not scale, ``hesitation`` and ``drop`` (per-step coin flips,
    which behaviour cloning averages away) are 0 by default."""

    quality: float = 0.5
    """0..1: the imperfections of :class:`PersonDemonstrator` are multiplied by ``1 - quality``."""
    action_noise: float = 0.02
    hesitation: float = 0.0

    _bounds = (*Quality._bounds, ("quality", 0.0, 1.0, True))

    @property
    def severity(self) -> float:
        return 1.0 - self.quality


class PersonDemonstrator(ScriptedDemonstrator):
    """Base of the person-like demonstrators: imperfections that are functions of the situation
    (where the object and the goal are, seen from where the hand starts), not coin flips per
    step, so that a policy cloned from the demos inherits them. What the person sees is the
    observation and the goal; ``home`` is the gripper's position at the episode's first step
    (the same in every episode of a task: the robot's start pose).

    The shared misjudgement: goals far from the hand are seen farther than they are, by
    ``severity * depth_bias * max(0, reach - depth_free)`` along the line of sight (reach: the
    goal's horizontal distance from ``home``), as people overshoot far targets.
    """

    depth_bias = 0.0  # m of overshoot per m of reach beyond depth_free, at severity 1
    depth_free = 0.1  # m: nearer goals are seen where they are

    def __init__(self, quality: Quality | None = None, seed: int = 0):
        if quality is not None and not isinstance(quality, PersonQuality):
            raise TypeError(f"{type(self).__name__}: quality must be a PersonQuality, got {type(quality).__name__}.")
        super().__init__(quality or PersonQuality(), seed)

    @property
    def severity(self) -> float:
        return self.quality.severity

    def reset(self) -> None:
        super().reset()
        self.home = None
        self.timer = 0

    def _sight(self, point: np.ndarray) -> tuple[float, np.ndarray]:
        """Horizontal distance of ``point`` from ``home`` and the unit line of sight to it."""
        d = point[:2] - self.home[:2]
        r = float(np.linalg.norm(d))
        return r, (d / r if r > 1e-6 else np.zeros(2))

    def perceived_goal(self, goal: np.ndarray) -> np.ndarray:
        """Where the person believes the goal is: beyond it along the line of sight, for far goals."""
        r, ray = self._sight(goal)
        out = goal.copy()
        out[:2] += self.severity * self.depth_bias * max(0.0, r - self.depth_free) * ray
        return out

    def _move(self, target: np.ndarray, grip: np.ndarray, speed: float = 1.0) -> np.ndarray:
        """Proportional step towards ``target``, its largest component at most ``speed`` (the
        direction kept: a slow person moves straight, only slower)."""
        step = self.quality.gain * (target - grip)
        peak = float(np.max(np.abs(step)))
        return step * (speed / peak) if peak > speed else step

    def plan(self, obs, goal):
        if self.home is None:
            self.home = obs[0:3].copy()
        return self.person_plan(obs, goal)

    def person_plan(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError


def _passes_near(a: np.ndarray, b: np.ndarray, p: np.ndarray, radius: float) -> bool:
    """Whether the segment ``a -> b`` (horizontal) passes within ``radius`` of ``p``."""
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(a + t * ab - p)) < radius


def _perp(u: np.ndarray) -> np.ndarray:
    """``u`` turned 90 degrees anticlockwise (seen from above)."""
    return np.array([-u[1], u[0]])


class PersonPushDemonstrator(PersonDemonstrator):
    """Push like a person: behind the block, down, push it to where the goal seems to be,
    slowing down on the way; starts over if the block got away from the fingers.

    Imperfections (each times ``severity``):
    - off-centre push: the fingers push ``offcentre * (1 - cos(angle)) / 2`` to the right of
      the block's centre line, angle being the push direction's away from straight ahead (+x):
      pushes sideways or towards oneself are awkward; the block turns and drifts off the line;
    - far goals overshot (:meth:`perceived_goal`);
    - hesitation before pushing towards oneself: ``pause * (1 - cos(angle)) / 2`` steps still
      at the start point;
    - low clearance when passing over the block to get behind it (pushes towards oneself):
      ``clip_low`` less height above it, the fingers may knock it.
    """

    task = "FetchPush-v4"
    behind = 0.06
    depth_bias = 1.0
    depth_free = 0.08
    offcentre = 0.03
    pause = 8
    clip_low = 0.04

    def person_plan(self, obs, goal):
        grip, obj = obs[0:3], obs[3:6]
        s = self.severity
        aim = self.perceived_goal(goal)
        dist, u, start = self._push_line(obj, aim)
        awkward = (1.0 - u[0]) / 2.0  # 0 pushing straight ahead, 1 towards oneself
        side = -_perp(u) * s * self.offcentre * awkward  # to the right of the push direction
        start = start.copy()
        start[:2] += side
        if self.phase == 0:  # above the start point, rising first
            height = 0.07 - s * self.clip_low * awkward
            target = start + np.array([0.0, 0.0, height])
            if grip[2] < obj[2] + height - 0.01 and _passes_near(grip[:2], start[:2], obj[:2], 0.05):
                target = np.array([*grip[:2], obj[2] + height])  # low and the block in the way: up first
            if np.linalg.norm(grip[:2] - start[:2]) < 0.012:
                self.phase = 1
        elif self.phase == 1:  # down to the block's height
            target = start
            if abs(grip[2] - start[2]) < 0.015:
                self.phase, self.timer = 2, 0
        elif self.phase == 2:  # hesitate
            target = start
            self.timer += 1
            if self.timer > round(s * self.pause * awkward):
                self.phase = 3
        elif self.phase == 3:  # push, slowing down near the goal
            if dist < 0.015:
                self.phase = 4
                return np.array([0.0, 0.0, 0.0, -1.0])
            ahead = float(np.clip(0.5 * dist, 0.0, 0.05))
            target = np.array([*(obj[:2] - 0.035 * u + ahead * u + side), obj[2]])
            rel = obj[:2] - grip[:2]
            if np.dot(rel, u) < 0.01 or abs(np.dot(rel, _perp(u))) > 0.035 or np.linalg.norm(rel) > 0.1:
                self.phase = 0  # the block got away from the fingers: start over
        else:  # there: hold still, unless the block is clearly off again
            if dist > 0.04:
                self.phase = 0
            return np.array([0.0, 0.0, 0.0, -1.0])
        return np.concatenate([self._move(target, grip), [-1.0]])


class PersonPickAndPlaceDemonstrator(PersonDemonstrator):
    """Pick and place like a person: open, above the block, down, close, lift and carry the
    block (servoing the block, as one looks at it) to where the goal seems to be, then hold it
    there; a block that is not between the fingers after closing or while carrying is grasped
    again.

    Imperfections (each times ``severity``):
    - grasp offset: the fingers close short of far blocks, ``grasp_bias * max(0, reach -
      grasp_free)`` back along the line of sight, and ``grasp_high * reach`` too high; the
      fingers close across y, so the offset matters for blocks ahead of or behind the hand (an
      edge or air is grasped), less for blocks beside it; each regrasp halves it;
    - far goals overshot (:meth:`perceived_goal`), high goals aimed low by ``height_bias`` of
      their height above the table;
    - slow, careful segments: the descent onto the block and the last ``slow_zone`` m to the
      goal at ``1 - slow`` of the speed, and ``pause`` steps of hesitation per 0.1 m of reach
      before closing the fingers.
    """

    task = "FetchPickAndPlace-v4"
    depth_bias = 0.5
    height_bias = 0.15
    grasp_bias = 0.6
    grasp_free = 0.05
    grasp_high = 0.1
    slow = 0.8
    slow_zone = 0.06
    pause = 3
    max_grasp_offset = 0.035

    def reset(self) -> None:
        super().reset()
        self.tries = 0
        self.table_z = None
        self.offset = np.zeros(3)

    def perceived_goal(self, goal):
        out = super().perceived_goal(goal)
        out[2] -= self.severity * self.height_bias * max(0.0, goal[2] - self.table_z)
        return out

    def grasp_offset(self, obj: np.ndarray) -> np.ndarray:
        """Where the fingers close, relative to the block's centre (a function of its position)."""
        r, ray = self._sight(obj)
        s = self.severity
        off = np.array([*(-s * self.grasp_bias * max(0.0, r - self.grasp_free) * ray), s * self.grasp_high * r])
        return np.clip(off * 0.5**self.tries, -self.max_grasp_offset, self.max_grasp_offset)

    def person_plan(self, obs, goal):
        grip, obj = obs[0:3], obs[3:6]
        width = float(obs[9] + obs[10])
        if self.table_z is None:
            self.table_z = float(obj[2])
        s = self.severity
        open_, close = 1.0, -1.0
        held = np.linalg.norm(obj - grip) < 0.03 and width > 0.03
        if self.phase == 0:  # above the block, fingers open
            self.offset = self.grasp_offset(obj)
            target = obj + self.offset + np.array([0.0, 0.0, 0.05])
            if np.linalg.norm(grip - target) < 0.015:
                self.phase, self.timer = 1, 0
            return np.concatenate([self._move(target, grip), [open_]])
        if self.phase == 1:  # careful descent
            target = obj + self.offset
            self.timer += 1
            if np.linalg.norm(grip - target) < 0.01 or self.timer > 8:
                self.phase, self.timer = 2, 0
            return np.concatenate([self._move(target, grip, 1.0 - s * self.slow), [open_]])
        if self.phase == 2:  # close, hesitating
            self.timer += 1
            r, _ = self._sight(obj)
            if self.timer >= 3 + round(s * self.pause * r / 0.1):
                self.phase = 3
            return np.concatenate([self._move(obj + self.offset, grip), [close]])
        if not held:  # not between the fingers: again, more carefully
            self.tries += 1
            self.phase = 0
            return np.array([0.0, 0.0, 0.0, open_])
        aim = self.perceived_goal(goal)
        to_aim = aim - obj
        target = aim.copy()
        if np.linalg.norm(to_aim[:2]) > 0.03:  # carried clear of the table
            target[2] = max(aim[2], self.table_z + 0.05)
        speed = 1.0 - s * self.slow if np.linalg.norm(to_aim) < self.slow_zone else 1.0
        return np.concatenate([self._move(grip + (target - obj), grip, speed), [close]])


class PersonSlideDemonstrator(PersonDemonstrator):
    """Slide like a person: behind the puck (rising first if the puck is in the way), down,
    one strike towards where the goal seems to be, with a speed chosen from the distance
    (``sqrt(distance / slide_per_speed2)``: the puck slides about ``0.75 m * speed^2``, measured
    here), then stay back.

    Imperfections (each times ``severity``):
    - the strength is misjudged towards a middle distance: the strike is sized for
      ``middle + (1 - compress) * (distance - middle)``, too hard for near goals, too soft for
      far ones (people compress the range of forces they produce);
    - the aim is pulled towards straight ahead (+x) by ``aim_pull`` of the goal's angle from it;
    - far goals seen farther (:meth:`perceived_goal`).
    """

    task = "FetchSlide-v4"
    behind = 0.05
    slide_per_speed2 = 0.75
    middle = 0.45
    compress = 0.8
    aim_pull = 0.4
    depth_bias = 0.2
    depth_free = 0.3

    def person_plan(self, obs, goal):
        grip, obj = obs[0:3], obs[3:6]
        s = self.severity
        if self.phase in (0, 1):
            aim = self.perceived_goal(goal)
            to_aim = aim[:2] - obj[:2]
            angle = np.arctan2(to_aim[1], to_aim[0]) * (1.0 - s * self.aim_pull)
            self.direction = np.array([np.cos(angle), np.sin(angle)])
            dist = float(np.linalg.norm(to_aim))
            judged = self.middle + (1.0 - s * self.compress) * (dist - self.middle)
            self.speed = float(np.clip(np.sqrt(max(judged, 0.0) / self.slide_per_speed2), 0.1, 1.0))
            start = np.array([*(obj[:2] - self.behind * self.direction), obj[2]])
        if self.phase == 0:  # above the start point, rising first if the puck is in the way
            height = 0.05
            target = start + np.array([0.0, 0.0, height])
            if grip[2] < obj[2] + height - 0.01 and _passes_near(grip[:2], start[:2], obj[:2], 0.05):
                target = np.array([*grip[:2], obj[2] + height])
            if np.linalg.norm(grip[:2] - start[:2]) < 0.01:
                self.phase = 1
        elif self.phase == 1:  # down behind the puck
            target = start
            if abs(grip[2] - start[2]) < 0.01:
                self.phase, self.timer = 2, 0
        elif self.phase == 2:  # strike
            self.timer += 1
            if self.timer > 3:
                self.phase = 3
            return np.array([*(self.speed * self.direction), 0.0, -1.0])
        else:  # stay back and let the puck slide
            return np.array([0.0, 0.0, 0.0, -1.0])
        return np.concatenate([self._move(target, grip), [-1.0]])


PERSON_DEMONSTRATORS = {
    cls.task: cls for cls in (PersonPushDemonstrator, PersonPickAndPlaceDemonstrator, PersonSlideDemonstrator)
}
# One quality for every task; each demonstrator's coefficients are tuned so that it gives success
# near the paper's VR demos (--seed 0, 100 demos: Push 0.78, PickAndPlace 0.84, Slide 0.10;
# demos/README.md, "Person-like demonstrations").
DEFAULT_PERSON_QUALITY = PersonQuality()
