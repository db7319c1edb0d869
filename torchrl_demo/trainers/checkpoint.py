"""Checkpoint I/O: networks and optimisers (``checkpoint.pt`` / ``best.pt``), the actor alone for
warm starts, and the whole training state (checkpoint + replay buffer) to resume a run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torchrl.data import ReplayBuffer

from torchrl_demo.objectives.ddpg import GoalDDPGLoss
from torchrl_demo.trainers.learning import DDPGOptimizers

__all__ = [
    "find_training_state",
    "load_actor",
    "load_checkpoint",
    "load_training_state",
    "read_checkpoint",
    "save_checkpoint",
    "save_training_state",
]


def save_checkpoint(path: str | Path, *, loss: GoalDDPGLoss, optim: DDPGOptimizers, extra: dict[str, Any]) -> Path:
    """Saves networks (with normalisers and targets), optimisers and ``extra`` (epoch, config...)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"loss": loss.state_dict(), "optim": optim.state_dict(), "extra": extra}, tmp)
    tmp.replace(path)  # atomic: a killed run never leaves a half-written checkpoint
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The ``{"loss", "optim", "extra"}`` dict of a checkpoint, loaded with ``weights_only=True``
    (it cannot run code); clear errors for a missing, unreadable or foreign file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}.")
    try:
        # weights_only: a checkpoint holds tensors, numbers, strings and containers only; it cannot run code
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # corrupt, truncated, or holding objects weights_only refuses
        raise ValueError(f"{path} is not a readable checkpoint ({type(err).__name__}: {err}).") from None
    for key in ("loss", "optim", "extra"):
        if not isinstance(state, dict) or key not in state:
            raise ValueError(f"{path} has no {key!r} entry; not a torchrl-demo checkpoint.")
    return state


def load_checkpoint(path: str | Path, *, loss: GoalDDPGLoss, optim: DDPGOptimizers | None = None) -> dict[str, Any]:
    state = read_checkpoint(path)
    try:
        loss.load_state_dict(state["loss"])
        if optim is not None:
            optim.load_state_dict(state["optim"])
    except (RuntimeError, ValueError, KeyError) as err:
        raise ValueError(f"load_checkpoint: {path} does not match these networks/optimisers: {err}") from None
    return state["extra"]


def load_actor(path: str | Path, *, loss: GoalDDPGLoss) -> dict[str, Any]:
    """Initialises the actor (weights, normalisers) and its target from the actor of the
    checkpoint at ``path`` (e.g. a ``bc`` run's ``best.pt``); the critic is left as it is.
    Returns the checkpoint's ``extra``."""
    state = read_checkpoint(path)
    weights = {k[len("actor."):]: v for k, v in state["loss"].items() if k.startswith("actor.")}
    if not weights:
        raise ValueError(f"load_actor: {path} holds no actor weights (no 'actor.*' entries under 'loss').")
    try:
        loss.actor.load_state_dict(weights)
    except RuntimeError as err:
        raise ValueError(f"load_actor: the actor in {path} does not match this actor (hidden sizes, task?): {err}") from None
    loss.target_actor.net.load_state_dict(loss.actor.net.state_dict())
    return state["extra"]


def save_training_state(
    directory: str | Path, *, loss: GoalDDPGLoss, optim: DDPGOptimizers, buffer: ReplayBuffer | None,
    extra: dict[str, Any],
) -> Path:
    """Everything needed to resume: checkpoint (networks, optimisers, ``extra``, torch RNG) and the
    replay buffer (storage, HER layout, writer cursor; None for offline runs, which have none), in
    ``directory/state``.

    Written to ``state.tmp`` first and swapped in by renames, so a run killed at any point leaves
    either the previous or the new state complete (:func:`load_training_state` falls back to
    ``state.old`` if it was killed between the two renames).
    """
    import shutil

    directory = Path(directory)
    tmp, cur, old = directory / "state.tmp", directory / "state", directory / "state.old"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if buffer is not None:
        buffer.dumps(tmp / "buffer")
    save_checkpoint(tmp / "checkpoint.pt", loss=loss, optim=optim, extra={**extra, "torch_rng": torch.get_rng_state()})
    shutil.rmtree(old, ignore_errors=True)
    if cur.exists():
        cur.rename(old)
    tmp.rename(cur)
    shutil.rmtree(old, ignore_errors=True)
    return cur


def find_training_state(directory: str | Path, *, with_buffer: bool = True) -> Path:
    """The state directory :func:`load_training_state` restores from: ``directory/state``, or
    ``state.old`` if the run was killed between the two renames of :func:`save_training_state`.
    Its ``checkpoint.pt`` tells the epoch before anything is built (``read_checkpoint``)."""
    directory = Path(directory)
    for name in ("state", "state.old"):
        state = directory / name
        if (state / "checkpoint.pt").exists() and (not with_buffer or (state / "buffer").exists()):
            return state
    raise FileNotFoundError(
        f"no resumable state in {directory} (expected {directory / 'state'} with "
        "checkpoint.pt and buffer/, written by save_training_state)."
    )


def load_training_state(
    directory: str | Path, *, loss: GoalDDPGLoss, optim: DDPGOptimizers, buffer: ReplayBuffer | None
) -> dict[str, Any]:
    """Restores what :func:`save_training_state` wrote; returns its ``extra``."""
    state = find_training_state(directory, with_buffer=buffer is not None)
    extra = load_checkpoint(state / "checkpoint.pt", loss=loss, optim=optim)
    if buffer is not None:
        buffer.loads(state / "buffer")
    torch.set_rng_state(extra.pop("torch_rng"))
    return extra
