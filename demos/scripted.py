"""Scripted demonstrators for the Fetch tasks, written against the observation layout.

They read only what the policy sees (``observation``, ``desired_goal``), with these offsets of
gymnasium-robotics' Fetch observation (25 dims; Reach has 10):

    grip_pos 0:3 | object_pos 3:6 | object_rel_pos 6:9 | gripper_state 9:11 | object_rot 11:14
    object_velp 14:17 | object_velr 17:20 | grip_velp 20:23 | gripper_vel 23:25

The stacking tasks (``FetchStack{N}[Step]-v0``, defined in ``envs``) have their own layout
(:mod:`torchrl_demo.envs.stack_layout`: the gripper's 10 entries, then 15 per block), read with
its split helpers by :class:`StackDemonstrator`.

Actions are ``(dx, dy, dz, gripper)`` in ``[-1, 1]``: a position step of up to 5 cm and the
finger command (``+1`` opens, ``-1`` closes).

Quality is controlled by :class:`Quality`: Gaussian action noise, "hesitation" (steps where the
demonstrator holds still), and an imperfect grasp (the fingers open again with some probability
per step while carrying). The defaults are deliberately imperfect, like the paper's VR demos.
:class:`StackQuality` adds the stacking demonstrator's situation-dependent errors (grasp offset,
release height, aim), documented on :class:`StackDemonstrator`.

A second style, ``"person"`` (:class:`PersonDemonstrator`, for Push, Slide and PickAndPlace;
``make_demonstrator(..., style="person")``), has errors that are functions of the situation (where
the object and the goal are) instead of per-step coin flips, so that behaviour cloning inherits
them instead of averaging them away; :class:`PersonQuality`'s one knob ``quality`` (0..1) scales
them. Measured success and failure breakdowns: demos/README.md, "Person-like demonstrations".
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from torchrl_demo.envs.stack_layout import (
    BLOCK_POS,
    BLOCK_ROT,
    GRIP_POS,
    STACK_TASKS,
    parse_stack_task,
    split_stack_goal,
    split_stack_observation,
    stack_obs_dim,
)

__all__ = [
    "Quality",
    "StackQuality",
    "ScriptedDemonstrator",
    "StackDemonstrator",
    "DEMONSTRATORS",
    "DEFAULT_QUALITY",
    "make_demonstrator",
    "PersonQuality",
    "PersonDemonstrator",
    "PersonPushDemonstrator",
    "PersonPickAndPlaceDemonstrator",
    "PersonSlideDemonstrator",
    "PERSON_DEMONSTRATORS",
    "DEFAULT_PERSON_QUALITY",
    "STYLES",
]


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



@dataclass
class StackQuality(Quality):
    """Quality of :class:`StackDemonstrator`: the common knobs plus three whose errors depend on
    the situation (the block's pose, the tower's height) instead of being independent per-step
    noise, which behaviour cloning averages away."""

    grasp_error: float = 0.010
    """Std (m) of where the fingers close relative to the block's centre, for a block aligned with
    the fingers at the gripper's start; scaled by ``1 + 2 * misalignment + reach / 0.1 m``
    (misalignment: the block's yaw away from the fingers, 0 to 1 at 45 degrees; reach: its
    horizontal distance from the gripper's start), halved for each earlier grasp of the same
    block in the episode. Drawn once per grasp; upward, not into the table; at most 3.5 cm per
    axis."""
    release_height: float = 0.004
    """Height (m) per tower level at which the block is let go: block ``k`` (B = 1) is released
    when its centre is ``release_height * k`` above its goal."""
    place_error: float = 0.0015
    """Std (m) of the horizontal aim error per tower level: block ``k`` is aimed at the block
    below plus ``N(0, (place_error * k)^2)`` per axis, drawn once per placement."""

    _bounds = (*Quality._bounds, ("grasp_error", 0.0, np.inf, True), ("release_height", 0.0, np.inf, True),
               ("place_error", 0.0, np.inf, True))  # fmt: skip


class StackDemonstrator(ScriptedDemonstrator):
    """Stacks blocks B, C, ... in order on block A, one pick-and-place each, reading only the
    observation and the goal (layout in :mod:`torchrl_demo.envs.stack_layout`).

    The next block is the first one (A included) farther than ``at_goal`` from its goal; for it:
    open and go above it (rising first if the gripper is low, and staying above the tower while
    next to it), descend to the grasp point, close, lift clear of the table, carry above the
    tower at a height that clears it (not nearer than 12 cm to the tower until that height is
    reached), lower until the block is its release height above its target, open, retreat
    upward; then choose again. The target of block ``k`` is the *observed* block
    below it (where the tower really is; its goal only if that block is not at its goal), at
    goal ``k``'s height. The carried block is watched: if it leaves the fingers (it slipped,
    was dropped, or the grasp missed), the demonstrator goes back to it and grasps it again.
    When every block is at its goal it holds still above the tower with open fingers; so it does,
    giving up, when a block it needs has fallen off the table.

    Imperfections (``StackQuality``), like a person's and depending on the situation:

    - grasp offset: the fingers close around a point off the block's centre (at most 3.5 cm per
      axis), more so for rotated blocks and far reaches, and too high rather than too low; large
      offsets grasp an edge, a corner or air, and the block slips, tilts or stays behind (then a
      regrasp, with half the error each time: a person who missed is more careful; a miss costs
      about 20 steps, which the 50 steps per block rarely leave);
    - release height grows with the tower: high blocks are let go from higher up, fall onto the
      tower and sometimes knock it over;
    - aim error grows with the tower: the higher the block, the farther off the tower's axis
      it is set down (overhanging blocks tip);
    - ``drop``: the fingers open by mistake while carrying (probability per step);
    - ``hesitation`` and ``action_noise`` as for the other demonstrators.

    Args:
        quality: :class:`StackQuality` (a plain :class:`Quality` keeps its values and gets
            :class:`StackQuality`'s defaults for the stacking fields).
        seed: seed of its random stream (one stream for all the episodes it plays).

    Keyword Args:
        n_blocks: the block count of the task; observations and goals of another count are a
            ``ValueError``.
    """

    at_goal = 0.03  # m: a block this close to its goal counts as placed (the env's threshold is 5 cm)
    hover = 0.06  # m above a block's centre before descending onto it
    clearance = 0.065  # m above the top of the tower (block centre to gripper) when passing it
    max_grasp_offset = 0.035  # m per axis: nobody grasps next to the block

    def __init__(self, quality: Quality | None = None, seed: int = 0, *, n_blocks: int):
        self.n_blocks = n_blocks
        self.obs_dim = stack_obs_dim(n_blocks)
        if quality is not None and not isinstance(quality, StackQuality):
            quality = StackQuality(**quality.to_dict())
        super().__init__(quality or StackQuality(), seed)

    def reset(self) -> None:
        super().reset()
        self.phase = "choose"
        self.block = 0
        self.home = None  # the gripper's position at the episode's first step
        self.grasp_offset = np.zeros(3)
        self.aim = np.zeros(2)
        self.tries = np.zeros(self.n_blocks, dtype=int)  # grasps started per block this episode
        self.timer = 0
        self.hold = None

    def _split(self, obs: np.ndarray, goal: np.ndarray):
        if obs.shape != (self.obs_dim,):
            raise ValueError(
                f"StackDemonstrator({self.n_blocks} blocks): observation must have shape ({self.obs_dim},), got "
                f"{obs.shape}."
            )
        if goal.shape != (3 * self.n_blocks,):
            raise ValueError(
                f"StackDemonstrator({self.n_blocks} blocks): desired_goal must have shape ({3 * self.n_blocks},), "
                f"got {goal.shape}."
            )
        gripper, blocks = split_stack_observation(obs, self.n_blocks)
        return gripper[GRIP_POS], blocks[:, BLOCK_POS], blocks[:, BLOCK_ROT], split_stack_goal(goal, self.n_blocks)

    def _target_xy(self, k: int, pos: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Where block ``k`` goes: on the observed block below if that one is placed."""
        if k > 0 and np.linalg.norm(pos[k - 1] - goals[k - 1]) < self.at_goal:
            return pos[k - 1][:2] + self.aim
        return goals[k][:2] + self.aim

    def _start_grasp(self, k: int, grip: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> None:
        q = self.quality
        yaw = float(rot[k][2])
        misalignment = abs((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4) / (np.pi / 4)  # 0 aligned .. 1 at 45 deg
        reach = float(np.linalg.norm(pos[k][:2] - self.home[:2]))
        # after a failed grasp of this block, the next try is more careful (half the error)
        std = q.grasp_error * (1.0 + 2.0 * misalignment + reach / 0.1) * 0.5 ** self.tries[k]
        self.tries[k] += 1
        offset = self.rng.normal(0.0, std, size=3)
        offset[2] = abs(offset[2])  # too high rather than into the table
        self.grasp_offset = np.clip(offset, -self.max_grasp_offset, self.max_grasp_offset)
        self.aim = self.rng.normal(0.0, q.place_error * k, size=2)

    def plan(self, obs, goal):
        grip, pos, rot, goals = self._split(obs, goal)
        if self.home is None:
            self.home = grip.copy()
        k, top = self.block, goals[:, 2]
        tower_xy = goals[0][:2]
        open_, close = 1.0, -1.0
        near_tower = np.linalg.norm(grip[:2] - tower_xy) < 0.08
        held = np.linalg.norm(pos[k] - grip) < 0.04

        if self.phase == "choose":
            todo = [i for i in range(self.n_blocks) if np.linalg.norm(pos[i] - goals[i]) > self.at_goal]
            # a block 5 cm below block A's goal (the table's resting height) fell off the table:
            # out of reach, the person gives up
            lost = any(pos[i][2] < goals[0][2] - 0.05 for i in todo)
            if not todo or lost:  # done (or given up): hold still where the gripper is, fingers open
                if self.hold is None:
                    self.hold = grip.copy()
                return np.concatenate([self._move(self.hold, grip), [open_]])
            self.hold = None
            self.block = k = todo[0]
            self._start_grasp(k, grip, pos, rot)
            self.phase, self.timer = "approach", 0

        if self.phase == "approach":  # above the block, fingers open
            target = pos[k] + np.array([0.0, 0.0, self.hover])
            far = np.linalg.norm(grip[:2] - target[:2]) > 0.015
            if far and grip[2] < target[2] - 0.02:
                target = np.array([*grip[:2], target[2]])  # low: rise first
            elif far and near_tower:
                target[2] = max(target[2], pos[:, 2].max() + self.clearance)
            if np.linalg.norm(grip[:2] - target[:2]) < 0.02 and abs(grip[2] - target[2]) < 0.025:
                self.phase, self.timer = "descend", 0
            return np.concatenate([self._move(target, grip), [open_]])

        if self.phase == "descend":
            target = pos[k] + self.grasp_offset
            self.timer += 1
            err = grip - target
            if (abs(err[2]) < 0.01 and np.linalg.norm(err[:2]) < 0.015) or self.timer > 6:
                self.phase, self.timer = "close", 0
            return np.concatenate([self._move(target, grip), [open_]])

        if self.phase == "close":
            self.timer += 1
            if self.timer >= 3:
                self.phase, self.timer, self.dropped = "lift", 0, False
            return np.concatenate([self._move(pos[k] + self.grasp_offset, grip), [close]])

        if self.phase == "release":  # open, keep still, then retreat
            self.timer += 1
            if self.timer >= 2:
                self.phase = "retreat"
            return np.array([0.0, 0.0, 0.0, open_])
        if self.phase == "retreat":
            target = np.array([*grip[:2], top[k] + self.clearance])
            if grip[2] > top[k] + 0.05:  # the fingertips are above the block's top
                self.phase = "choose"
            return np.concatenate([self._move(target, grip), [open_]])
        # carrying: lift, carry, lower. The block left the fingers: grasp it again.
        if not held:
            self.phase = "choose"
            return np.concatenate([[0.0, 0.0, 0.0], [open_]])
        q = self.quality
        if self.dropped or (q.drop > 0 and self.rng.random() < q.drop):
            self.dropped = True  # the fingers open by mistake; the block falls and is picked again
        gripper = open_ if self.dropped else close
        # the block is servoed, not the gripper: the grasp offset is corrected by looking at the block
        place = np.array([*self._target_xy(k, pos, goals), top[k]])
        carry_z = top[k] + 0.05
        if self.phase == "lift":  # up to the carry height, only approaching the tower to 12 cm
            to_place = place[:2] - pos[k][:2]
            dist = float(np.linalg.norm(to_place))
            xy = pos[k][:2] + to_place * (max(0.0, dist - 0.12) / dist if dist > 1e-6 else 0.0)
            if self.timer < 2:  # the first steps straight up, off the table
                xy = pos[k][:2]
            self.timer += 1
            target = np.array([*xy, carry_z])
            if pos[k][2] > carry_z - 0.03:
                self.phase = "carry"
        if self.phase == "carry":
            target = np.array([*place[:2], carry_z])
            if np.linalg.norm(pos[k][:2] - place[:2]) < 0.015:
                self.phase, self.timer = "lower", 0
        if self.phase == "lower":
            target = place + np.array([0.0, 0.0, q.release_height * k])
            self.timer += 1
            err = pos[k] - target
            if (abs(err[2]) < 0.008 and np.linalg.norm(err[:2]) < 0.01) or self.timer > 8:
                self.phase, self.timer = "release", 0
                return np.array([0.0, 0.0, 0.0, open_])
        return np.concatenate([self._move(grip + (target - pos[k]), grip), [gripper]])


# task -> factory(quality, seed): a class, or StackDemonstrator bound to the task's block count
DEMONSTRATORS = {
    cls.task: cls for cls in (ReachDemonstrator, PushDemonstrator, PickAndPlaceDemonstrator, SlideDemonstrator)
}
DEMONSTRATORS.update(
    {task: functools.partial(StackDemonstrator, n_blocks=parse_stack_task(task)[0]) for task in STACK_TASKS}
)


# Default quality per task: imperfect like the paper's VR demos. Success of 100 demos (--seed
# 0), measured with demos/collect.py: Reach 1.00, Push ~0.73, PickAndPlace ~0.87, Slide ~0.04
# (exact figures per release in demos/README.md).
DEFAULT_QUALITY = {
    "FetchReach-v4": Quality(action_noise=0.1, hesitation=0.05),
    "FetchPush-v4": Quality(action_noise=0.05, hesitation=0.02),
    "FetchPickAndPlace-v4": Quality(action_noise=0.1, hesitation=0.05, drop=0.012),
    "FetchSlide-v4": Quality(action_noise=0.1, hesitation=0.05),
}
# One person for every block count (the task gets harder, not the demonstrator worse); success
# per N in demos/README.md.
DEFAULT_QUALITY.update({task: StackQuality(action_noise=0.1, hesitation=0.05, drop=0.005) for task in STACK_TASKS})


# --- Person-like demonstrators -----------------------------------------------------------------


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
STYLES = ("scripted", "person")


def make_demonstrator(
    task: str, quality: Quality | None = None, seed: int = 0, style: str = "scripted"
) -> ScriptedDemonstrator:
    """The demonstrator of ``task`` in ``style``: ``"scripted"`` (``quality`` defaults to
    ``DEFAULT_QUALITY[task]``) or ``"person"`` (Push, Slide, PickAndPlace; ``quality`` a
    :class:`PersonQuality`, default ``DEFAULT_PERSON_QUALITY``)."""
    if style == "person":
        if task not in PERSON_DEMONSTRATORS:
            raise ValueError(f"No person-like demonstrator for {task!r}; available: {sorted(PERSON_DEMONSTRATORS)}.")
        return PERSON_DEMONSTRATORS[task](quality or DEFAULT_PERSON_QUALITY, seed)
    if style != "scripted":
        raise ValueError(f"Unknown demonstrator style {style!r}; expected one of {STYLES}.")
    if task not in DEMONSTRATORS:
        raise ValueError(f"No scripted demonstrator for {task!r}; available: {sorted(DEMONSTRATORS)}.")
    return DEMONSTRATORS[task](quality or DEFAULT_QUALITY[task], seed)
