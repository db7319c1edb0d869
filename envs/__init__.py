"""Environment definitions: N-block stacking on the Fetch robot (see :mod:`envs.stack`).

Importing ``envs`` registers with gymnasium, for N = 1..6:

- ``FetchStack{N}-v0``: sparse reward ``min_k 1[||x_k - g_k|| < 5 cm]`` in {0, 1};
- ``FetchStack{N}Step-v0``: step reward ``-1 + sum_k 1[||x_k - g_k|| < 5 cm]`` in {-1, .., N-1};

both with ``max_episode_steps = 50 * (N - 1)`` (50 for N = 1; ``torchrl_demo.envs.max_episode_steps``).
The entry point is the string ``"envs.stack:FetchStackEnv"``, so ``gym.make(spec)`` in a fresh (spawned) process imports the
definition there; the library (``torchrl_demo``) only knows the ids (``STACK_TASKS``).
"""

import gymnasium as gym

from envs.stack import BlockPlacementError, FetchStackEnv
from torchrl_demo.envs.fetch import max_episode_steps
from torchrl_demo.envs.stack_layout import MAX_STACK_BLOCKS, STACK_REWARD_TYPES, stack_task_id

__all__ = ["BlockPlacementError", "FetchStackEnv", "register_stack_envs"]


def register_stack_envs() -> None:
    """Registers every ``FetchStack*`` id (idempotent: ids already registered are left as they are)."""
    for n in range(1, MAX_STACK_BLOCKS + 1):
        for reward_type in STACK_REWARD_TYPES:
            task = stack_task_id(n, reward_type)
            if task not in gym.registry:
                gym.register(
                    id=task,
                    entry_point="envs.stack:FetchStackEnv",
                    kwargs={"n_blocks": n, "reward_type": reward_type},
                    max_episode_steps=max_episode_steps(task),
                )


register_stack_envs()
