"""The steps of the off-policy goal-conditioned loop (update, evaluate, checkpoint), as separate
functions with explicit state, and the seed tree that gives every role of a run its own stream.

- :mod:`~torchrl_demo.trainers.learning`: normaliser updates and the DDPG gradient steps;
- :mod:`~torchrl_demo.trainers.evaluation`: deterministic evaluation episodes and GIFs;
- :mod:`~torchrl_demo.trainers.checkpoint`: checkpoints, saved policies (:func:`save_policy`,
  :func:`load_policy`) and the resumable training state;
- :mod:`~torchrl_demo.trainers.seeds`: :class:`SeedTree`.
"""

from torchrl_demo.trainers.checkpoint import (
    find_training_state,
    load_actor,
    load_checkpoint,
    load_policy,
    load_training_state,
    read_checkpoint,
    save_checkpoint,
    save_policy,
    save_training_state,
)
from torchrl_demo.trainers.evaluation import evaluate, evaluate_from_states, render_episode, save_gif
from torchrl_demo.trainers.learning import (
    DDPGOptimizers,
    final_step_success,
    sample_batches,
    split_episodes,
    update,
    update_normalizers,
)
from torchrl_demo.trainers.seeds import EVAL_TASKS, ROLES, SELECTION_TASKS, SeedTree

__all__ = [
    "EVAL_TASKS",
    "ROLES",
    "SELECTION_TASKS",
    "SeedTree",
    "DDPGOptimizers",
    "evaluate",
    "evaluate_from_states",
    "final_step_success",
    "find_training_state",
    "load_actor",
    "load_checkpoint",
    "load_policy",
    "load_training_state",
    "read_checkpoint",
    "render_episode",
    "save_checkpoint",
    "save_gif",
    "save_policy",
    "save_training_state",
    "sample_batches",
    "split_episodes",
    "update",
    "update_normalizers",
]
