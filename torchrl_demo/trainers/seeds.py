"""One run seed, many independent random streams: a seed tree over ``numpy.random.SeedSequence``.

A training run draws randomness for several *roles*: the training envs' tasks, the evaluation
envs' tasks, exploration noise, replay sampling (agent and demo buffers), network
initialisation. Deriving them as ``seed + i`` (or ``seed + 100_000`` for evaluation) makes
neighbouring seeds share streams (seed 0's second training env is seed 1's first) and lets a
resumed segment (``seed + 1000 * epoch``) land on another role's stream. Here every stream is a
child of ``SeedSequence(seed)`` with the spawn key ``(role, segment, copy)``:

* different run seeds share no stream (different entropy);
* different roles of one run share no stream (different first spawn-key word);
* each *segment* of a run (``segment = 0`` for a fresh run, the epoch it resumes at for a
  ``--log.resume``) has its own streams, so a resumed run never replays its first epochs' tasks,
  and never meets its evaluation streams.

Streams are turned into 63-bit integers for ``gymnasium`` (``env.reset(seed=...)``) and into
``torch.Generator`` objects for torch. :data:`EVAL_TASKS` and :data:`SELECTION_TASKS` are two
fixed trees that belong to no run: the report's re-evaluation of every method on the same tasks
(a paired comparison), and a disjoint set for choosing among configurations (a BC sweep) so the
choice is not made on the reported episodes.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["ROLES", "SeedTree", "EVAL_TASKS", "SELECTION_TASKS"]

# The order is part of the format: a role's index is the first spawn-key word. Append only.
ROLES = ("train_env", "eval_env", "explore", "replay", "demo_replay", "init", "demos", "demo_reset")


class SeedTree:
    """The random streams of one run (or one fixed task set).

    Args:
        seed: the run seed (``--train.seed``), any non-negative int.

    Keyword Args:
        salt: extra entropy words, for trees that must not coincide with any run's tree (the
            fixed evaluation sets use it).

    Examples:
        >>> from torchrl_demo.trainers import SeedTree
        >>> seeds = SeedTree(0)
        >>> a, b = seeds.env_seeds("train_env", 2)
        >>> a != b, a == SeedTree(0).env_seeds("train_env", 1)[0], a != SeedTree(1).env_seeds("train_env", 1)[0]
        (True, True, True)
    """

    def __init__(self, seed: int, *, salt: tuple[int, ...] = ()):
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"SeedTree: seed must be a non-negative int, got {seed!r}.")
        self.seed = int(seed)
        self.salt = tuple(int(s) for s in salt)
        self._entropy = (self.seed, *self.salt) if self.salt else self.seed

    def sequence(self, role: str, segment: int = 0, copy: int = 0) -> np.random.SeedSequence:
        """The ``SeedSequence`` of one stream."""
        if role not in ROLES:
            raise ValueError(f"SeedTree: unknown role {role!r}; expected one of {ROLES}.")
        if segment < 0 or copy < 0:
            raise ValueError(f"SeedTree: segment and copy must be >= 0, got {segment}, {copy}.")
        return np.random.SeedSequence(self._entropy, spawn_key=(ROLES.index(role), int(segment), int(copy)))

    def int_seed(self, role: str, segment: int = 0, copy: int = 0) -> int:
        """A 63-bit integer seed of one stream (for ``env.reset(seed=...)`` / ``torch.manual_seed``)."""
        return int(self.sequence(role, segment, copy).generate_state(1, np.uint64)[0] >> np.uint64(1))

    def env_seeds(self, role: str, num_envs: int, segment: int = 0) -> list[int]:
        """One seed per env copy: copy ``i`` gets the stream ``(role, segment, i)``."""
        if num_envs < 1:
            raise ValueError(f"SeedTree.env_seeds: num_envs must be >= 1, got {num_envs}.")
        return [self.int_seed(role, segment, i) for i in range(num_envs)]

    def generator(self, role: str, segment: int = 0, device: str | torch.device = "cpu") -> torch.Generator:
        """A ``torch.Generator`` on ``device`` seeded with the stream ``(role, segment, 0)``."""
        return torch.Generator(device=device).manual_seed(self.int_seed(role, segment))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(seed={self.seed}" + (f", salt={self.salt})" if self.salt else ")")


# Fixed task sets shared by every run (the salt keeps them apart from every run's own tree).
EVAL_TASKS = SeedTree(0, salt=(0x7E57_7A5C,))
SELECTION_TASKS = SeedTree(0, salt=(0x5E1E_C7ED,))
