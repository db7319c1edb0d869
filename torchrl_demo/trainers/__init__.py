"""The steps of the off-policy goal-conditioned loop, as separate functions with explicit state."""

from torchrl_demo.trainers.seeds import EVAL_TASKS, ROLES, SELECTION_TASKS, SeedTree
from torchrl_demo.trainers.steps import (
    DDPGOptimizers,
    evaluate,
    final_step_success,
    find_training_state,
    load_actor,
    load_checkpoint,
    load_training_state,
    read_checkpoint,
    render_episode,
    sample_batches,
    save_checkpoint,
    save_gif,
    save_training_state,
    split_episodes,
    update,
    update_normalizers,
)

__all__ = [
    "EVAL_TASKS",
    "ROLES",
    "SELECTION_TASKS",
    "SeedTree",
    "DDPGOptimizers",
    "evaluate",
    "final_step_success",
    "find_training_state",
    "load_actor",
    "load_checkpoint",
    "load_training_state",
    "read_checkpoint",
    "render_episode",
    "save_checkpoint",
    "save_gif",
    "save_training_state",
    "sample_batches",
    "split_episodes",
    "update",
    "update_normalizers",
]
