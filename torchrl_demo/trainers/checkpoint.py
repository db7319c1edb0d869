"""Checkpoint I/O: networks and optimisers (``checkpoint.pt`` / ``best.pt``), the actor alone for
warm starts, the whole training state (checkpoint + replay buffer) to resume a run, and a saved
policy (the actor with its normalisers) that loads in one line."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import ReplayBuffer

from torchrl_demo.envs.stack_layout import STACK_BLOCK_DIM, STACK_GRIPPER_DIM
from torchrl_demo.modules.attention import BlockAttentionNet
from torchrl_demo.modules.mlp import mlp
from torchrl_demo.modules.networks import GoalActor, _ActionScale
from torchrl_demo.modules.normalizer import RunningNormalizer
from torchrl_demo.objectives.ddpg import GoalDDPGLoss
from torchrl_demo.trainers.learning import DDPGOptimizers

__all__ = [
    "find_training_state",
    "load_actor",
    "load_checkpoint",
    "load_policy",
    "load_training_state",
    "read_checkpoint",
    "save_checkpoint",
    "save_policy",
    "save_training_state",
]


def save_checkpoint(path: str | Path, *, loss: GoalDDPGLoss, optim: DDPGOptimizers, extra: dict[str, Any]) -> Path:
    """Saves networks (with normalisers and targets), optimisers and ``extra`` (epoch, config...).

    Written to ``path.tmp`` and renamed: a killed run never leaves a half-written checkpoint.

    Args:
        path: the file to write (its folder is created).

    Keyword Args:
        loss: the :class:`~torchrl_demo.objectives.GoalDDPGLoss` (its ``state_dict``: networks, targets,
            normalisers).
        optim: the :class:`~torchrl_demo.trainers.DDPGOptimizers`.
        extra: tensors, numbers, strings and containers of them (``torch.load(weights_only=True)`` reads
            them back).

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"loss": loss.state_dict(), "optim": optim.state_dict(), "extra": extra}, tmp)
    tmp.replace(path)  # atomic: a killed run never leaves a half-written checkpoint
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The ``{"loss", "optim", "extra"}`` dict of a checkpoint, loaded with ``weights_only=True``
    (it cannot run code); clear errors for a missing, unreadable or foreign file.

    Args:
        path: a file of :func:`save_checkpoint`.

    Returns:
        The dict, its tensors on the CPU.
    """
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
    """Loads a checkpoint of :func:`save_checkpoint` into ``loss`` (and ``optim``).

    Args:
        path: the checkpoint.

    Keyword Args:
        loss: the :class:`~torchrl_demo.objectives.GoalDDPGLoss` to load (networks of the same shapes).
        optim: the optimisers to load; None: left as they are.

    Returns:
        The checkpoint's ``extra``. Raises ``ValueError`` when it does not match these networks or optimisers.
    """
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

    Args:
        path: a checkpoint of :func:`save_checkpoint`.

    Keyword Args:
        loss: the :class:`~torchrl_demo.objectives.GoalDDPGLoss` whose actor and target actor to set.

    Returns:
        The checkpoint's ``extra``.
    """
    state = read_checkpoint(path)
    weights = {k[len("actor.") :]: v for k, v in state["loss"].items() if k.startswith("actor.")}
    if not weights:
        raise ValueError(f"load_actor: {path} holds no actor weights (no 'actor.*' entries under 'loss').")
    try:
        loss.actor.load_state_dict(weights)
    except RuntimeError as err:
        raise ValueError(f"load_actor: the actor in {path} does not match this actor (hidden sizes, task?): {err}") from None
    loss.target_actor.net.load_state_dict(loss.actor.net.state_dict())
    return state["extra"]


def save_training_state(
    directory: str | Path,
    *,
    loss: GoalDDPGLoss,
    optim: DDPGOptimizers,
    buffer: ReplayBuffer | None,
    extra: dict[str, Any],
) -> Path:
    """Everything needed to resume: checkpoint (networks, optimisers, ``extra``, torch RNG) and the
    replay buffer (storage, HER layout, writer cursor; None for offline runs, which have none), in
    ``directory/state``.

    Written to ``state.tmp`` first and swapped in by renames, so a run killed at any point leaves
    either the previous or the new state complete (:func:`load_training_state` falls back to
    ``state.old`` if it was killed between the two renames).

    Args:
        directory: the run's directory.

    Keyword Args:
        loss, optim: as :func:`save_checkpoint`.
        buffer: the replay buffer (its ``dumps``); None: none.
        extra: as :func:`save_checkpoint` (the torch RNG state is added).

    Returns:
        The state directory, ``directory/state``.
    """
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
    Its ``checkpoint.pt`` tells the epoch before anything is built (``read_checkpoint``).

    Args:
        directory: the run's directory.

    Keyword Args:
        with_buffer: the state must hold the replay buffer too (``buffer/``).

    Returns:
        The state directory; ``FileNotFoundError`` where there is none.
    """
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
    """Restores what :func:`save_training_state` wrote, and the torch RNG state.

    Args:
        directory: the run's directory.

    Keyword Args:
        loss, optim: loaded as :func:`load_checkpoint` loads them.
        buffer: the replay buffer to ``loads`` into; None: the state's buffer is not read.

    Returns:
        The ``extra`` it was saved with (without the RNG state).
    """
    state = find_training_state(directory, with_buffer=buffer is not None)
    extra = load_checkpoint(state / "checkpoint.pt", loss=loss, optim=optim)
    if buffer is not None:
        buffer.loads(state / "buffer")
    torch.set_rng_state(extra.pop("torch_rng"))
    return extra


# ---------------------------------------------------------------- saved policy
_POLICY_FORMAT = "torchrl_demo.policy"
_POLICY_VERSION = 1
_DEFAULT_IN_KEYS = ["observation", "desired_goal"]
_DEFAULT_OUT_KEYS = ["action"]


def save_policy(
    path: str | Path, actor: GoalActor | TensorDictModule, *, in_keys: list | None = None, out_keys: list | None = None
) -> Path:
    """Writes ``actor`` with its observation / goal normalisers to a small file that
    :func:`load_policy` turns back into a policy: ``actor = load_policy(path)``.

    The file holds the actor's constructor arguments (numbers, strings and lists: the widths of
    its network, the normalisers' sizes, ``eps`` and clips, the action bounds), its ``state_dict``
    on the CPU (weights, normaliser statistics, action scale) and the policy's keys: no code, it
    loads with ``torch.load(weights_only=True)``. Written atomically, as :func:`save_checkpoint`.

    Args:
        path: the file to write (its folder is created), e.g. ``runs/<id>/policy.pt``.
        actor: a :class:`~torchrl_demo.modules.GoalActor` whose ``net`` is an MLP
            (:func:`~torchrl_demo.modules.mlp`) or a :class:`~torchrl_demo.modules.BlockAttentionNet`,
            as :func:`~torchrl_demo.modules.make_actor_critic` builds, or the ``TensorDictModule``
            wrapping one (its first output, the recipe's ``policy``).

    Keyword Args:
        in_keys, out_keys: the keys of the loaded policy; by default those of the ``TensorDictModule``,
            or ``["observation", "desired_goal"] -> ["action"]`` for a bare actor.

    Raises ``TypeError`` for an actor these arguments cannot describe (another module, a subclass,
    another network), at saving time rather than at loading time.

    Returns:
        ``path``.
    """
    module = actor.module if isinstance(actor, TensorDictModule) else actor
    if in_keys is None:
        in_keys = list(actor.in_keys) if isinstance(actor, TensorDictModule) else list(_DEFAULT_IN_KEYS)
    if out_keys is None:
        out_keys = list(actor.out_keys) if isinstance(actor, TensorDictModule) else list(_DEFAULT_OUT_KEYS)
    if type(module) is not GoalActor:
        raise TypeError(
            f"save_policy: expected a GoalActor or a TensorDictModule wrapping one (make_actor_critic's "
            f"policy), got {type(module).__name__}."
        )
    spec = _actor_spec(module)
    weights = {key: value.detach().cpu().clone() for key, value in module.state_dict().items()}
    rebuilt = _build_actor(spec)
    # what load_policy will build must be this actor: the same modules and the same parameter shapes
    if repr(rebuilt.net) != repr(module.net):
        raise TypeError(
            f"save_policy: the actor's network is not one its constructor arguments rebuild (an MLP of Linear-ReLU "
            f"blocks, or BlockAttentionNet):\n{module.net}"
        )
    try:
        rebuilt.load_state_dict(weights)
    except RuntimeError as err:
        raise TypeError(f"save_policy: the actor's weights do not fit the actor its arguments rebuild: {err}") from None
    state = {
        "format": _POLICY_FORMAT,
        "version": _POLICY_VERSION,
        "actor": spec,
        "in_keys": in_keys,
        "out_keys": out_keys,
        "state_dict": weights,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def load_policy(path: str | Path, device: torch.device | str = "cpu") -> TensorDictModule:
    """The policy in ``path`` as a ``TensorDictModule`` (``[observation, desired_goal] -> action``),
    ready to act: on ``device``, in eval mode, its parameters frozen (``requires_grad_(True)`` to
    train it further).

    ``path`` is a file of :func:`save_policy`, or a recipe checkpoint (``checkpoint.pt``,
    ``best.pt``, ``state/checkpoint.pt``): its actor is rebuilt from the shapes of its weights, with
    the normalisers' ``eps`` and clip of its config (``agent.norm_eps``, ``agent.norm_clip``).
    Loaded with ``weights_only=True``: the file cannot run code.

    Args:
        path: a file of :func:`save_policy` or a recipe checkpoint.
        device: where the policy's tensors go.

    Returns:
        The policy, a ``TensorDictModule``.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_demo.modules import make_actor_critic
        >>> from torchrl_demo.testing import PointGoalEnv
        >>> from torchrl_demo.trainers import load_policy, save_policy
        >>> policy, _, _ = make_actor_critic(3, 2, -torch.ones(2), torch.ones(2), hidden=(8,))
        >>> path = save_policy(f"{tempfile.mkdtemp()}/policy.pt", policy)
        >>> load_policy(path)(PointGoalEnv().reset())["action"].shape  # writes "action"
        torch.Size([1, 2])
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"load_policy: no policy file at {path}.")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # corrupt, truncated, or holding objects weights_only refuses
        raise ValueError(f"load_policy: {path} is not a readable policy file ({type(err).__name__}: {err}).") from None
    if isinstance(state, dict) and state.get("format") == _POLICY_FORMAT:
        if state.get("version") != _POLICY_VERSION:
            raise ValueError(
                f"load_policy: {path} is a policy file of version {state.get('version')!r}; this torchrl_demo "
                f"reads version {_POLICY_VERSION}."
            )
        spec, weights = state["actor"], state["state_dict"]
        in_keys, out_keys = state["in_keys"], state["out_keys"]
    elif isinstance(state, dict) and all(key in state for key in ("loss", "optim", "extra")):
        spec, weights = _spec_from_checkpoint(path, state)
        in_keys, out_keys = list(_DEFAULT_IN_KEYS), list(_DEFAULT_OUT_KEYS)
    else:
        raise ValueError(f"load_policy: {path} is neither a policy file written by save_policy nor a torchrl-demo checkpoint.")
    try:
        actor = _build_actor(spec)
        actor.load_state_dict(weights)
    except (RuntimeError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"load_policy: the actor in {path} cannot be rebuilt: {err}") from None
    actor.requires_grad_(False)
    return TensorDictModule(actor, in_keys=in_keys, out_keys=out_keys).to(device).eval()


def _norm_spec(norm: RunningNormalizer) -> dict[str, Any]:
    return {"size": norm.size, "eps": norm.eps, "clip": norm.clip, "clip_input": norm.clip_input}


def _mlp_spec(net: nn.Module) -> dict[str, Any]:
    """The arguments of :func:`mlp` that build ``net`` (checked by the caller against ``net`` itself)."""
    linears = [m for m in net.children() if isinstance(m, nn.Linear)] if type(net) is nn.Sequential else []
    if not linears:
        raise TypeError(f"save_policy: the actor's network is not an MLP of Linear layers:\n{net}")
    return {
        "in_dim": linears[0].in_features,
        "out_dim": linears[-1].out_features,
        "hidden": [m.out_features for m in linears[:-1]],
        "layer_norm": any(isinstance(m, nn.LayerNorm) for m in net.children()),
    }


def _actor_spec(actor: GoalActor) -> dict[str, Any]:
    center, half = actor.scale.center.detach().cpu(), actor.scale.half_range.detach().cpu()
    if type(actor.net) is BlockAttentionNet:
        net = {
            "kind": "attention",
            "n_blocks": actor.net.n_blocks,
            "action_dim": _mlp_spec(actor.net.policy)["out_dim"],
            "query_hidden": _mlp_spec(actor.net.query)["hidden"],
            "hidden": _mlp_spec(actor.net.policy)["hidden"],
        }
    else:
        net = {"kind": "mlp", **_mlp_spec(actor.net)}
    # the bounds only size the action scale; its exact buffers come with the state_dict
    return {
        "net": net,
        "obs_norm": _norm_spec(actor.obs_norm),
        "goal_norm": _norm_spec(actor.goal_norm),
        "action_low": (center - half).tolist(),
        "action_high": (center + half).tolist(),
    }


def _build_actor(spec: dict[str, Any]) -> GoalActor:
    net_spec = dict(spec["net"])
    kind = net_spec.pop("kind")
    if kind == "mlp":
        net = mlp(net_spec["in_dim"], net_spec["out_dim"], net_spec["hidden"], layer_norm=net_spec["layer_norm"])
    elif kind == "attention":
        net = BlockAttentionNet(
            net_spec["n_blocks"], net_spec["action_dim"], query_hidden=net_spec["query_hidden"], hidden=net_spec["hidden"]
        )
    else:
        raise ValueError(f"unknown actor network {kind!r}; expected 'mlp' or 'attention'.")
    scale = _ActionScale(torch.tensor(spec["action_low"]), torch.tensor(spec["action_high"]))
    return GoalActor(net, RunningNormalizer(**spec["obs_norm"]), RunningNormalizer(**spec["goal_norm"]), scale)


def _linear_widths(weights: dict[str, torch.Tensor], prefix: str) -> list[tuple[int, int]]:
    """``(out, in)`` of the Linear layers of the ``nn.Sequential`` whose weights are ``prefix<i>.weight``, in order
    (LayerNorm weights are 1-d)."""
    layers = []
    for key, value in weights.items():
        rest = key[len(prefix) :]
        if key.startswith(prefix) and rest.endswith(".weight") and rest[: -len(".weight")].isdigit() and value.ndim == 2:
            layers.append((int(rest[: -len(".weight")]), tuple(value.shape)))
    return [shape for _, shape in sorted(layers)]


def _spec_from_checkpoint(path: Path, state: dict[str, Any]) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The actor of a recipe checkpoint: its constructor arguments, read from the weights' shapes and the
    run's config, and its weights."""
    weights = {k[len("actor.") :]: v for k, v in state["loss"].items() if k.startswith("actor.")}
    if not weights:
        raise ValueError(f"load_policy: {path} holds no actor weights (no 'actor.*' entries under 'loss').")
    config = state["extra"].get("config") if isinstance(state["extra"], dict) else None
    missing = [key for key in ("agent.norm_eps", "agent.norm_clip") if not isinstance(config, dict) or key not in config]
    if missing:
        raise ValueError(
            f"load_policy: {path} has no {', '.join(missing)} in extra['config'] (the normalisers' eps and clip): "
            "was it written by recipes.train? Save the actor with save_policy instead."
        )
    try:
        obs_dim, goal_dim = weights["obs_norm.sum"].numel(), weights["goal_norm.sum"].numel()
        center, half = weights["scale.center"], weights["scale.half_range"]
    except KeyError as err:
        raise ValueError(f"load_policy: the actor in {path} has no {err.args[0]!r} entry; not a GoalActor.") from None
    norm = lambda size: {"size": size, "eps": float(config["agent.norm_eps"]), "clip": float(config["agent.norm_clip"])}  # noqa: E731
    query, policy = _linear_widths(weights, "net.query."), _linear_widths(weights, "net.policy.")
    if query and policy:
        net = {
            "kind": "attention",
            "n_blocks": (obs_dim - STACK_GRIPPER_DIM) // STACK_BLOCK_DIM,
            "action_dim": policy[-1][0],
            "query_hidden": [out for out, _ in query[:-1]],
            "hidden": [out for out, _ in policy[:-1]],
        }
    else:
        layers = _linear_widths(weights, "net.")
        if not layers:
            raise ValueError(f"load_policy: the actor in {path} has neither an MLP nor an attention network.")
        layer_norm = any(k.startswith("net.") and v.ndim == 1 and k.endswith(".weight") for k, v in weights.items())
        net = {
            "kind": "mlp",
            "in_dim": layers[0][1],
            "out_dim": layers[-1][0],
            "hidden": [out for out, _ in layers[:-1]],
            "layer_norm": layer_norm,
        }
    spec = {
        "net": net,
        "obs_norm": norm(obs_dim),
        "goal_norm": norm(goal_dim),
        "action_low": (center - half).tolist(),
        "action_high": (center + half).tolist(),
    }
    return spec, weights
