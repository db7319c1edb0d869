"""The scripted demonstrator of the stacking tasks (``FetchStack{N}[Step]-v0``, defined in ``envs``).

Their observation has its own layout (:mod:`torchrl_demo.envs.stack_layout`: the gripper's 10
entries, then 15 per block), read with its split helpers by :class:`StackDemonstrator`.
:class:`StackQuality` adds the stacking demonstrator's situation-dependent errors (grasp offset,
release height, aim), documented on :class:`StackDemonstrator`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from demos.scripted.base import Quality, ScriptedDemonstrator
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

__all__ = ["StackQuality", "StackDemonstrator", "DEMONSTRATORS", "DEFAULT_QUALITY"]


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
                f"StackDemonstrator({self.n_blocks} blocks): observation must have shape ({self.obs_dim},), got {obs.shape}."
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


# task -> factory(quality, seed): StackDemonstrator bound to the task's block count
DEMONSTRATORS = {task: functools.partial(StackDemonstrator, n_blocks=parse_stack_task(task)[0]) for task in STACK_TASKS}
# One person for every block count (the task gets harder, not the demonstrator worse); success
# per N in demos/README.md.
DEFAULT_QUALITY = {task: StackQuality(action_noise=0.1, hesitation=0.05, drop=0.005) for task in STACK_TASKS}
