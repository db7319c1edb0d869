"""N-block stacking on gymnasium-robotics' Fetch robot and table (Nair et al. 2018, "Multi-Step").

``FetchStackEnv(n_blocks=N, reward_type="sparse"|"step")`` is gymnasium-robotics' Fetch
PickAndPlace with its one object replaced by ``N`` blocks ``A, B, ...`` (N = 1..6), each a copy
of PickAndPlace's ``object0`` (5 cm cube, mass 2, free joint damping 0.01, condim 3, same
material and contact parameters; only its colour differs), and one goal marker per block (a
translucent sphere site of the block's colour: sites never collide).

Model: built in memory with :class:`mujoco.MjSpec` from gymnasium-robotics' own
``fetch/pick_and_place.xml``. Because the spec is loaded from that file, its ``<include>``s
(``shared.xml``, ``robot.xml``) and its ``meshdir``/``texturedir`` resolve relative to the
installed package, and nothing is written anywhere (no file next to site-packages, no copied
assets). :meth:`FetchStackEnv.model_xml` returns the generated MJCF for inspection.

Episode:
- start: the arm as in Fetch; block ``k`` at ``(x_k, y_k, z_0)`` with identity orientation, where
  ``(x_k, y_k) = gripper_xy + U(-obj_range, obj_range)^2`` (Fetch's object range, 0.15 m) is
  rejection-sampled so that every block is at least ``min_gripper_distance`` (0.1 m, as Fetch)
  from the gripper's xy and at least ``min_block_distance`` (0.1 m; cubes touch only below
  5 cm * sqrt(2) = 7.1 cm) from every other block centre. Sampling is bounded
  (``max_placement_draws``); a layout that cannot be placed raises :class:`BlockPlacementError`,
  already at construction (one trial placement) for impossible settings.
- goals: ``g_A = x_A(0)`` (block A's start), ``g_{k+1} = g_k + (0, 0, block_size)``: a tower on
  block A, so stacking N blocks is N - 1 pick-and-place actions. ``desired_goal`` is
  ``[g_A, g_B, ...]`` (3 N).
- reward (threshold ``distance_threshold`` = 5 cm, ``within_k = ||x_k - g_k|| < 5 cm``):
  ``"sparse"``: ``min_k within_k`` in {0, 1}; ``"step"``: ``-1 + sum_k within_k`` in
  {-1, ..., N - 1}. ``info["is_success"] = all_k within_k`` (1.0 / 0.0, as Fetch; also
  returned by ``reset``).
  ``compute_reward`` is vectorised over any batch shape ``[..., 3 N]`` (HER).
- observation: see :mod:`torchrl_demo.envs.stack_layout` (``10 + 15 N``: gripper, then one
  15-entry slot per block; the same quantities as Fetch's ``_get_obs``). One difference from
  Fetch: each step ends with ``mj_forward``, so the observation is computed from the current
  state (Fetch reads kinematics one substep old, about 1 mm off at full speed); this is what
  makes ``set_sim_state`` restores exact in the middle of an episode.
- time limit (registration): ``50 * (N - 1)`` steps, 50 for N = 1.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
from gymnasium.utils.ezpickle import EzPickle
from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv
from gymnasium_robotics.utils import rotations

from torchrl_demo.envs.stack_layout import (
    MAX_STACK_BLOCKS,
    STACK_BLOCK_NAMES,
    STACK_REWARD_TYPES,
)

__all__ = [
    "BLOCK_COLORS",
    "BlockPlacementError",
    "FetchStackEnv",
    "PICK_AND_PLACE_XML",
    "build_stack_spec",
    "sample_block_xy",
]

PICK_AND_PLACE_XML = os.path.join(
    os.path.dirname(__import__("gymnasium_robotics").__file__), "envs", "assets", "fetch", "pick_and_place.xml"
)
#: RGB of blocks A..F (their goal markers use the same colour, translucent).
BLOCK_COLORS = (
    (0.85, 0.15, 0.15),
    (0.15, 0.7, 0.2),
    (0.15, 0.35, 0.9),
    (0.95, 0.8, 0.1),
    (0.7, 0.2, 0.8),
    (0.1, 0.8, 0.85),
)
_GEOM_FIELDS = (
    "type", "size", "mass", "density", "condim", "material", "friction", "solref", "solimp", "solmix",
    "margin", "gap", "priority", "contype", "conaffinity", "group",
)  # fmt: skip
_JOINT_FIELDS = ("type", "damping", "armature", "frictionloss", "stiffness")
_SITE_FIELDS = ("type", "size", "rgba", "group")
# Blocks rest here while the arm is moved into its start pose (then every reset samples them).
_PARKING = [(1.1, 0.45 + 0.1 * k) for k in range(MAX_STACK_BLOCKS)]


class BlockPlacementError(RuntimeError):
    """The blocks' start positions could not be sampled within the draw budget."""


def _copy_fields(dst, src: dict) -> None:
    for name, value in src.items():
        setattr(dst, name, value)


def build_stack_spec(n_blocks: int) -> mujoco.MjSpec:
    """The MJCF spec of the N-block scene: PickAndPlace with ``object0`` copied to blocks
    ``block_A``.. (body, geom and site named ``block_X``, free joint ``block_X:joint``) and its
    ``target0`` site replaced by world sites ``target_X`` (one goal marker per block)."""
    if isinstance(n_blocks, bool) or not isinstance(n_blocks, int) or not 1 <= n_blocks <= MAX_STACK_BLOCKS:
        raise ValueError(f"build_stack_spec: n_blocks must be an int in 1..{MAX_STACK_BLOCKS}, got {n_blocks!r}.")
    spec = mujoco.MjSpec.from_file(PICK_AND_PLACE_XML)
    obj = spec.body("object0")
    if obj is None or len(obj.geoms) != 1 or len(obj.joints) != 1 or len(obj.sites) != 1:
        raise RuntimeError(f"{PICK_AND_PLACE_XML}: expected body 'object0' with one geom, joint and site.")
    geom = {f: np.copy(v) if isinstance(v := getattr(obj.geoms[0], f), np.ndarray) else v for f in _GEOM_FIELDS}
    joint = {f: np.copy(v) if isinstance(v := getattr(obj.joints[0], f), np.ndarray) else v for f in _JOINT_FIELDS}
    site = {f: np.copy(v) if isinstance(v := getattr(obj.sites[0], f), np.ndarray) else v for f in _SITE_FIELDS}
    target = spec.site("target0")
    marker = {"type": target.type, "size": np.copy(target.size)}
    spec.delete(obj)
    spec.delete(target)
    for k in range(n_blocks):
        name = f"block_{STACK_BLOCK_NAMES[k]}"
        body = spec.worldbody.add_body(name=name, pos=[*_PARKING[k], 0.425])
        _copy_fields(body.add_joint(name=f"{name}:joint"), joint)
        g = body.add_geom(name=name)
        _copy_fields(g, geom)
        g.rgba = [*BLOCK_COLORS[k], 1.0]  # visual only; takes precedence over the material's colour
        _copy_fields(body.add_site(name=name), site)
        spec.worldbody.add_site(
            name=f"target_{STACK_BLOCK_NAMES[k]}", pos=[0.0, 0.0, -1.0], rgba=[*BLOCK_COLORS[k], 0.5], **marker
        )
    return spec


def sample_block_xy(
    rng: np.random.Generator,
    n_blocks: int,
    center: np.ndarray,
    *,
    obj_range: float,
    min_block_distance: float,
    min_gripper_distance: float,
    max_draws: int,
) -> np.ndarray:
    """``[n_blocks, 2]`` block centres ``center + U(-obj_range, obj_range)^2``, each at least
    ``min_gripper_distance`` from ``center`` and ``min_block_distance`` from the others.

    Blocks are placed one after another; a block that finds no free spot in 100 draws restarts
    the whole layout. At most ``max_draws`` uniform pairs are drawn in all, then
    :class:`BlockPlacementError`.
    """
    center = np.asarray(center, dtype=np.float64)[:2]
    draws = 0
    while draws < max_draws:
        placed: list[np.ndarray] = []
        while len(placed) < n_blocks and draws < max_draws:
            for _ in range(min(100, max_draws - draws)):
                draws += 1
                xy = center + rng.uniform(-obj_range, obj_range, size=2)
                if np.linalg.norm(xy - center) < min_gripper_distance:
                    continue
                if all(np.linalg.norm(xy - p) >= min_block_distance for p in placed):
                    placed.append(xy)
                    break
            else:
                break  # no spot for this block: start the layout again
        if len(placed) == n_blocks:
            return np.stack(placed)
    raise BlockPlacementError(
        f"Could not place {n_blocks} blocks with centres >= {min_block_distance} m apart and >= "
        f"{min_gripper_distance} m from the gripper inside +-{obj_range} m in {max_draws} draws; lower "
        "min_block_distance / min_gripper_distance, raise obj_range or use fewer blocks."
    )


class FetchStackEnv(MujocoFetchEnv, EzPickle):
    """Stack ``n_blocks`` blocks into a tower on block A with the Fetch arm (see the module doc).

    Keyword Args:
        n_blocks: 1..6.
        reward_type: ``"sparse"`` (``min_k 1[d_k < threshold]`` in {0, 1}) or ``"step"``
            (``-1 + sum_k 1[d_k < threshold]`` in {-1, ..., N - 1}).
        distance_threshold: per-block success radius (5 cm).
        obj_range: half-width of the square around the gripper's start xy where blocks start.
        min_block_distance: minimum distance between block centres at the start.
        min_gripper_distance: minimum xy distance of a block from the gripper at the start.
        max_placement_draws: draw budget of the start-position sampler.
        **kwargs: ``render_mode``, ``width``, ``height``, ``default_camera_config`` as for Fetch.

    Attributes: ``n_blocks``, ``reward_type``, ``distance_threshold``, ``block_size`` (0.05),
    ``block_names`` (``"AB.."``), ``reward_range`` (the smallest and largest reward).
    """

    def __init__(
        self,
        n_blocks: int = 2,
        reward_type: str = "sparse",
        *,
        distance_threshold: float = 0.05,
        obj_range: float = 0.15,
        min_block_distance: float = 0.1,
        min_gripper_distance: float = 0.1,
        max_placement_draws: int = 10_000,
        **kwargs,
    ):
        if isinstance(n_blocks, bool) or not isinstance(n_blocks, int) or not 1 <= n_blocks <= MAX_STACK_BLOCKS:
            raise ValueError(f"FetchStackEnv: n_blocks must be an int in 1..{MAX_STACK_BLOCKS}, got {n_blocks!r}.")
        if reward_type not in STACK_REWARD_TYPES:
            raise ValueError(f"FetchStackEnv: reward_type must be one of {STACK_REWARD_TYPES}, got {reward_type!r}.")
        for name, value in [("distance_threshold", distance_threshold), ("obj_range", obj_range)]:
            if not value > 0:
                raise ValueError(f"FetchStackEnv: {name} must be > 0, got {value!r}.")
        for name, value in [("min_block_distance", min_block_distance), ("min_gripper_distance", min_gripper_distance)]:
            if not value >= 0:
                raise ValueError(f"FetchStackEnv: {name} must be >= 0, got {value!r}.")
        if not int(max_placement_draws) >= 1:
            raise ValueError(f"FetchStackEnv: max_placement_draws must be >= 1, got {max_placement_draws!r}.")
        self.n_blocks = n_blocks
        self.block_names = STACK_BLOCK_NAMES[:n_blocks]
        self.block_size = 0.05
        self.min_block_distance = float(min_block_distance)
        self.min_gripper_distance = float(min_gripper_distance)
        self.max_placement_draws = int(max_placement_draws)
        self.reward_range = (0.0, 1.0) if reward_type == "sparse" else (-1.0, n_blocks - 1.0)
        initial_qpos = {"robot0:slide0": 0.405, "robot0:slide1": 0.48, "robot0:slide2": 0.0}
        for k, name in enumerate(self.block_names):
            initial_qpos[f"block_{name}:joint"] = [*_PARKING[k], 0.425, 1.0, 0.0, 0.0, 0.0]
        MujocoFetchEnv.__init__(
            self,
            model_path=PICK_AND_PLACE_XML,  # the base model; the blocks are added in _initialize_simulation
            has_object=True,
            block_gripper=False,
            n_substeps=20,
            gripper_extra_height=0.2,
            target_in_the_air=False,
            target_offset=0.0,
            obj_range=obj_range,
            target_range=0.0,
            distance_threshold=float(distance_threshold),
            initial_qpos=initial_qpos,
            reward_type=reward_type,
            **kwargs,
        )
        EzPickle.__init__(
            self,
            n_blocks=n_blocks,
            reward_type=reward_type,
            distance_threshold=distance_threshold,
            obj_range=obj_range,
            min_block_distance=min_block_distance,
            min_gripper_distance=min_gripper_distance,
            max_placement_draws=max_placement_draws,
            **kwargs,
        )
        # impossible settings fail here, not at the first reset
        self._sample_block_xy(np.random.default_rng(0))

    # ---- model -----------------------------------------------------------------------------

    def _initialize_simulation(self):
        self._spec = build_stack_spec(self.n_blocks)
        self.model = self._spec.compile()
        self.data = mujoco.MjData(self.model)
        self._model_names = self._utils.MujocoModelNames(self.model)
        self.model.vis.global_.offwidth = self.width
        self.model.vis.global_.offheight = self.height
        site = lambda name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)  # noqa: E731
        self._block_sites = [site(f"block_{x}") for x in self.block_names]
        self._target_sites = [site(f"target_{x}") for x in self.block_names]
        self._block_joints = [f"block_{x}:joint" for x in self.block_names]
        self._obs_sites = np.array([site("robot0:grip"), *self._block_sites])
        self._jacp = np.zeros((len(self._obs_sites), 3, self.model.nv))
        self._jacr = np.zeros_like(self._jacp)
        # Fetch's gripper_state: the last two joints named robot* (the fingers), as robot_get_obs
        fingers = [n for n in self._model_names.joint_names if n.startswith("robot")][-2:]
        self._finger_qpos = np.array([self.model.joint(n).qposadr[0] for n in fingers])
        self._finger_dofs = np.array([self.model.joint(n).dofadr[0] for n in fingers])
        self._env_setup(initial_qpos=self.initial_qpos)
        self.initial_time = self.data.time
        self.initial_qpos = np.copy(self.data.qpos)
        self.initial_qvel = np.copy(self.data.qvel)

    def model_xml(self) -> str:
        """The generated MJCF of this env's model (as compiled; includes expanded)."""
        return self._spec.to_xml()

    def _env_setup(self, initial_qpos):
        # Fetch's _env_setup, without its object0 lookup: move the arm into its start pose.
        for name, value in initial_qpos.items():
            self._utils.set_joint_qpos(self.model, self.data, name, value)
        self._utils.reset_mocap_welds(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        grip = self._utils.get_site_xpos(self.model, self.data, "robot0:grip")
        gripper_target = np.array([-0.498, 0.005, -0.431 + self.gripper_extra_height]) + grip
        self._utils.set_mocap_pos(self.model, self.data, "robot0:mocap", gripper_target)
        self._utils.set_mocap_quat(self.model, self.data, "robot0:mocap", np.array([1.0, 0.0, 1.0, 0.0]))
        for _ in range(10):
            mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        self.initial_gripper_xpos = self._utils.get_site_xpos(self.model, self.data, "robot0:grip").copy()
        # the resting height of a block on the table (as Fetch's height_offset)
        self.height_offset = float(self.data.site_xpos[self._block_sites[0], 2])

    # ---- episode ---------------------------------------------------------------------------

    def _sample_block_xy(self, rng: np.random.Generator) -> np.ndarray:
        return sample_block_xy(
            rng,
            self.n_blocks,
            self.initial_gripper_xpos[:2],
            obj_range=self.obj_range,
            min_block_distance=self.min_block_distance,
            min_gripper_distance=self.min_gripper_distance,
            max_draws=self.max_placement_draws,
        )

    def _reset_sim(self):
        mujoco.mj_resetData(self.model, self.data)
        self.data.time = self.initial_time
        self.data.qpos[:] = np.copy(self.initial_qpos)
        self.data.qvel[:] = np.copy(self.initial_qvel)
        if self.model.na != 0:
            self.data.act[:] = None
        for joint, xy in zip(self._block_joints, self._sample_block_xy(self.np_random)):
            self._utils.set_joint_qpos(self.model, self.data, joint, [*xy, self.height_offset, 1.0, 0.0, 0.0, 0.0])
        mujoco.mj_forward(self.model, self.data)
        return True

    def reset(self, *, seed=None, options=None):
        """As Fetch's reset, and ``info["is_success"]`` of the start state (Fetch returns ``{}``;
        with one block the start is already a success)."""
        obs, info = super().reset(seed=seed, options=options)
        info["is_success"] = self._is_success(obs["achieved_goal"], self.goal)
        return obs, info

    def _sample_goal(self):
        base = self.data.site_xpos[self._block_sites[0]].copy()  # block A's start
        heights = self.block_size * np.arange(self.n_blocks)
        return (base[None, :] + np.stack([np.zeros_like(heights)] * 2 + [heights], axis=-1)).reshape(-1)

    def _get_obs(self):
        # Fetch's quantities (generate_mujoco_observations), computed for the gripper and all blocks
        # at once: one mj_jacSite per site (Fetch calls it twice) and cached ids instead of name
        # lookups; tests check the numbers against FetchPickAndPlace's own _get_obs.
        m, d = self.model, self.data
        dt = self.n_substeps * m.opt.timestep
        for j, site in enumerate(self._obs_sites):
            mujoco.mj_jacSite(m, d, self._jacp[j], self._jacr[j], site)
        pos = d.site_xpos[self._obs_sites]  # [1 + N, 3] (a copy), gripper first
        velp = (self._jacp @ d.qvel) * dt
        velr = (self._jacr @ d.qvel) * dt
        grip_pos, grip_velp = pos[0], velp[0]
        rot = rotations.mat2euler(d.site_xmat[self._obs_sites[1:]].reshape(-1, 3, 3))
        blocks = np.concatenate([pos[1:], rot, velp[1:] - grip_velp, velr[1:], pos[1:] - grip_pos], axis=-1)
        gripper = [grip_pos, grip_velp, d.qpos[self._finger_qpos], d.qvel[self._finger_dofs] * dt]
        return {
            "observation": np.concatenate(gripper + [blocks.reshape(-1)]),
            "achieved_goal": pos[1:].reshape(-1),
            "desired_goal": self.goal.copy(),
        }

    def _mujoco_step(self, action):
        super()._mujoco_step(action)
        # After mj_step, MuJoCo's derived quantities (site positions, Jacobians) still describe the
        # state before the last substep's integration, and Fetch's _get_obs reads those. One
        # mj_forward makes the observation a function of the simulator state itself, so that a
        # state restored with set_sim_state (which also ends with mj_forward) gives the same
        # observation and, since Fetch's mocap action reads body poses, the same next steps, bit
        # for bit. The dynamics are unchanged: mj_step starts with its own mj_forward.
        mujoco.mj_forward(self.model, self.data)

    # ---- rewards ---------------------------------------------------------------------------

    def _within(self, achieved_goal, desired_goal) -> np.ndarray:
        """``[..., N]``: block k within ``distance_threshold`` of its goal."""
        ag, g = np.asarray(achieved_goal), np.asarray(desired_goal)
        n3 = 3 * self.n_blocks
        if ag.shape != g.shape or ag.shape[-1:] != (n3,):
            raise ValueError(
                f"FetchStack{self.n_blocks}: achieved_goal and desired_goal must both have shape [..., {n3}], got "
                f"{ag.shape} and {g.shape}."
            )
        split = lambda x: x.reshape(*x.shape[:-1], self.n_blocks, 3)  # noqa: E731
        return np.linalg.norm(split(ag) - split(g), axis=-1) < self.distance_threshold

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Float32 reward ``[...]`` for goals ``[..., 3 N]`` (``info`` is not used)."""
        within = self._within(achieved_goal, desired_goal)
        if self.reward_type == "sparse":
            return within.all(axis=-1).astype(np.float32)
        return (within.sum(axis=-1) - 1).astype(np.float32)

    def _is_success(self, achieved_goal, desired_goal):
        return self._within(achieved_goal, desired_goal).all(axis=-1).astype(np.float32)

    # ---- rendering -------------------------------------------------------------------------

    def _render_callback(self):
        # the goal markers are world sites: their model position is the goal itself
        if self.goal.shape != (3 * self.n_blocks,):
            return  # no goal before the first reset
        for site, g in zip(self._target_sites, self.goal.reshape(self.n_blocks, 3)):
            self.model.site_pos[site] = g
        mujoco.mj_forward(self.model, self.data)
