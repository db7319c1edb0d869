"""Task ids and the observation layout of the N-block stacking tasks (``FetchStack{N}-v0``).

The environments themselves are defined in the top-level ``envs`` package (``import envs``
registers them with gymnasium); the library only knows their ids and their layout, so that
actors, demonstrators and HER can work with them without importing ``envs``.

Observation (float64 in the env, float32 through :class:`~torchrl_demo.envs.FetchEnv`), for
``N`` blocks named ``A, B, ...`` (:data:`STACK_BLOCK_NAMES`), ``10 + 15 * N`` entries::

    [0:3]    grip_pos        gripper (``robot0:grip`` site) position, metres
    [3:6]    grip_velp       gripper linear velocity * dt (dt = 0.04 s, 20 substeps)
    [6:8]    gripper_state   the two finger joint positions
    [8:10]   gripper_vel     the two finger joint velocities * dt
    then for block k = 0 .. N-1 (A first), at offset 10 + 15 * k:
    [+0:+3]   pos            block centre position
    [+3:+6]   rot            block orientation, XYZ Euler angles (gymnasium-robotics' mat2euler)
    [+6:+9]   velp           block linear velocity * dt, minus grip_velp (relative to the gripper)
    [+9:+12]  velr           block angular velocity * dt
    [+12:+15] rel_pos        pos - grip_pos

These are the quantities gymnasium-robotics' Fetch ``_get_obs`` computes for its one object,
regrouped so that the gripper comes first and each block is one contiguous slot:
:func:`split_stack_observation` gives ``(gripper [..., 10], blocks [..., N, 15])``.
``achieved_goal`` is the concatenated block positions ``[x_A, x_B, ...]`` (``3 * N``) and
``desired_goal`` the concatenated goals ``[g_A, g_B, ...]`` (``3 * N``, a tower on block A's
start: ``g_A = x_A(0)``, ``g_{k+1} = g_k + (0, 0, 0.05)``); :func:`split_stack_goal` gives
``[..., N, 3]``.
"""

from __future__ import annotations

__all__ = [
    "MAX_STACK_BLOCKS",
    "STACK_BLOCK_NAMES",
    "STACK_REWARD_TYPES",
    "STACK_TASKS",
    "STACK_GRIPPER_DIM",
    "STACK_BLOCK_DIM",
    "GRIP_POS",
    "GRIP_VELP",
    "GRIPPER_STATE",
    "GRIPPER_VEL",
    "BLOCK_POS",
    "BLOCK_ROT",
    "BLOCK_VELP",
    "BLOCK_VELR",
    "BLOCK_REL_POS",
    "stack_task_id",
    "parse_stack_task",
    "stack_obs_dim",
    "stack_block_offset",
    "stack_n_blocks",
    "split_stack_observation",
    "split_stack_goal",
    "same_world",
]

MAX_STACK_BLOCKS = 6
STACK_BLOCK_NAMES = "ABCDEF"
#: ``"sparse"``: ``min_i 1[||x_i - g_i|| < 5 cm]`` in {0, 1}; ``"step"``: ``-1 + sum_i 1[...]``.
STACK_REWARD_TYPES = ("sparse", "step")

STACK_GRIPPER_DIM = 10
STACK_BLOCK_DIM = 15
# Slices into the gripper part (the first STACK_GRIPPER_DIM entries).
GRIP_POS = slice(0, 3)
GRIP_VELP = slice(3, 6)
GRIPPER_STATE = slice(6, 8)
GRIPPER_VEL = slice(8, 10)
# Slices into one block's slot (STACK_BLOCK_DIM entries).
BLOCK_POS = slice(0, 3)
BLOCK_ROT = slice(3, 6)
BLOCK_VELP = slice(6, 9)
BLOCK_VELR = slice(9, 12)
BLOCK_REL_POS = slice(12, 15)


def _check_n_blocks(n_blocks, where: str) -> int:
    if isinstance(n_blocks, bool) or not isinstance(n_blocks, int) or not 1 <= n_blocks <= MAX_STACK_BLOCKS:
        raise ValueError(f"{where}: n_blocks must be an int in 1..{MAX_STACK_BLOCKS}, got {n_blocks!r}.")
    return n_blocks


def stack_task_id(n_blocks: int, reward_type: str = "sparse") -> str:
    """``FetchStack{N}-v0`` (sparse reward) or ``FetchStack{N}Step-v0`` (step reward).

    Args:
        n_blocks: ``N``, 1..6.
        reward_type: ``"sparse"`` or ``"step"`` (:data:`STACK_REWARD_TYPES`).

    Returns:
        The gymnasium id, e.g. ``stack_task_id(3, "step") == "FetchStack3Step-v0"``.
    """
    _check_n_blocks(n_blocks, "stack_task_id")
    if reward_type not in STACK_REWARD_TYPES:
        raise ValueError(f"stack_task_id: reward_type must be one of {STACK_REWARD_TYPES}, got {reward_type!r}.")
    return f"FetchStack{n_blocks}{'Step' if reward_type == 'step' else ''}-v0"


#: Every stacking id, N = 1..6, sparse then step.
STACK_TASKS = tuple(stack_task_id(n, kind) for n in range(1, MAX_STACK_BLOCKS + 1) for kind in STACK_REWARD_TYPES)
_PARSED = {stack_task_id(n, kind): (n, kind) for n in range(1, MAX_STACK_BLOCKS + 1) for kind in STACK_REWARD_TYPES}


def parse_stack_task(task: str) -> tuple[int, str]:
    """``(n_blocks, reward_type)`` of a stacking id; ``ValueError`` for anything else.

    Args:
        task: a stacking id (:data:`STACK_TASKS`).

    Returns:
        ``(n_blocks, reward_type)``, e.g. ``(3, "step")`` for ``"FetchStack3Step-v0"``.
    """
    try:
        return _PARSED[task]
    except (KeyError, TypeError):
        raise ValueError(f"Unknown stacking task {task!r}; expected one of {STACK_TASKS}.") from None


def same_world(task_a: str, task_b: str) -> bool:
    """Whether two task ids simulate the same world: equal ids, or stacking ids with the same block
    count (``FetchStack4-v0`` and ``FetchStack4Step-v0`` differ only in the reward, which HER
    recomputes for every sampled row): their demonstrations and simulator states are interchangeable.

    Args:
        task_a, task_b: task ids.

    Returns:
        True or False.
    """
    if task_a == task_b:
        return True
    if task_a in _PARSED and task_b in _PARSED:
        return _PARSED[task_a][0] == _PARSED[task_b][0]
    return False


def stack_obs_dim(n_blocks: int) -> int:
    """Observation length for ``n_blocks`` blocks: ``10 + 15 * n_blocks``.

    Args:
        n_blocks: ``N``, 1..6.

    Returns:
        The number of observation entries.
    """
    return STACK_GRIPPER_DIM + STACK_BLOCK_DIM * _check_n_blocks(n_blocks, "stack_obs_dim")


def stack_block_offset(k: int, n_blocks: int) -> int:
    """Index in the observation where block ``k``'s slot (0 = A) starts.

    Args:
        k: the block, ``0 .. n_blocks - 1`` (0 = A).
        n_blocks: ``N``, 1..6.

    Returns:
        ``10 + 15 * k``.
    """
    if not 0 <= k < _check_n_blocks(n_blocks, "stack_block_offset"):
        raise ValueError(f"stack_block_offset: block index must be in 0..{n_blocks - 1}, got {k!r}.")
    return STACK_GRIPPER_DIM + STACK_BLOCK_DIM * k


def stack_n_blocks(obs_dim: int) -> int:
    """The block count whose observation has ``obs_dim`` entries; ``ValueError`` if there is none.

    Args:
        obs_dim: the observation's length.

    Returns:
        ``N`` with ``10 + 15 N == obs_dim``.
    """
    n, rest = divmod(int(obs_dim) - STACK_GRIPPER_DIM, STACK_BLOCK_DIM)
    if rest or not 1 <= n <= MAX_STACK_BLOCKS:
        valid = [stack_obs_dim(k) for k in range(1, MAX_STACK_BLOCKS + 1)]
        raise ValueError(f"An observation of {obs_dim} entries is not a stacking observation; expected one of {valid}.")
    return n


def split_stack_observation(obs, n_blocks: int):
    """Splits ``obs [..., 10 + 15 N]`` (torch tensor or numpy array) into its gripper part
    ``[..., 10]`` and its block slots ``[..., N, 15]`` (views where the input allows).

    Args:
        obs: the observation, ``[..., 10 + 15 N]``.
        n_blocks: ``N``.

    Returns:
        ``(gripper [..., 10], blocks [..., N, 15])``.
    """
    expected = stack_obs_dim(n_blocks)
    if obs.shape[-1] != expected:
        raise ValueError(
            f"split_stack_observation: a {n_blocks}-block observation has {expected} entries, got last dim "
            f"{obs.shape[-1]} (shape {tuple(obs.shape)})."
        )
    batch = tuple(obs.shape[:-1])
    return obs[..., :STACK_GRIPPER_DIM], obs[..., STACK_GRIPPER_DIM:].reshape(*batch, n_blocks, STACK_BLOCK_DIM)


def split_stack_goal(goal, n_blocks: int):
    """``achieved_goal`` / ``desired_goal`` ``[..., 3 N]`` as ``[..., N, 3]`` (block A first).

    Args:
        goal: ``[..., 3 N]`` (torch tensor or numpy array).
        n_blocks: ``N``.

    Returns:
        ``goal`` reshaped to ``[..., N, 3]``.
    """
    _check_n_blocks(n_blocks, "split_stack_goal")
    if goal.shape[-1] != 3 * n_blocks:
        raise ValueError(
            f"split_stack_goal: a {n_blocks}-block goal has {3 * n_blocks} entries, got last dim {goal.shape[-1]} "
            f"(shape {tuple(goal.shape)})."
        )
    return goal.reshape(*tuple(goal.shape[:-1]), n_blocks, 3)
