"""Evaluation of a policy: deterministic episodes with their success rate, and the frames of one
episode written as a GIF."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_demo.envs.demo_reset import RestorableEnv

__all__ = ["evaluate", "evaluate_from_states", "on_env_device", "render_episode", "save_gif"]


@torch.no_grad()
def evaluate(env: EnvBase, policy, num_episodes: int, max_steps: int, reward_fn=None) -> dict[str, float | int | list[float]]:
    """Deterministic episodes on ``env`` (batched: ``env.batch_size`` copies per round).

    Success is ``is_success`` at the final step, as baselines' ``test/success_rate``;
    ``outcomes`` lists it per episode (copy-major within each round), for paired comparisons.
    With a stacking ``reward_fn`` (one with ``within``, :class:`~torchrl_demo.envs.rewards.StackReward`)
    the result also has ``blocks_at_goal``: the mean number of blocks at their goals at the final
    step, the partial progress that a success rate of 0 hides (e.g. Stack4 early in training).

    Args:
        env: the evaluation env (never one with :class:`~torchrl_demo.envs.DemoStateReset`).
        policy: the deterministic policy (a ``TensorDictModule`` writing ``action``; moved to the env's
            device by :func:`on_env_device`).
        num_episodes: episodes to run (rounds of ``env.batch_size`` copies, the last one cut).
        max_steps: steps per episode.
        reward_fn: the task's reward function; one with ``within`` adds ``blocks_at_goal``.

    Returns:
        ``{"success_rate", "return" (mean undiscounted return), "episodes", "outcomes"}`` (and
        ``"blocks_at_goal"``).

    Examples:
        >>> from torchrl_demo.testing import PointGoalDemonstrator, PointGoalEnv
        >>> from torchrl_demo.trainers import evaluate
        >>> evaluate(PointGoalEnv(num_envs=2), PointGoalDemonstrator(0.2), num_episodes=4, max_steps=10)["success_rate"]
        1.0
    """
    policy = on_env_device(policy, env)
    n_par = int(env.batch_size.numel()) if env.batch_size else 1
    rounds = -(-num_episodes // n_par)
    within = getattr(reward_fn, "within", None)
    success, returns, placed = [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(rounds):
            td = env.rollout(max_steps, policy, break_when_any_done=False)
            # float64: 9 successes of 10 must compare equal to 0.9 (float32 gives 0.89999998)
            success.append(td.get(("next", "is_success"))[..., -1].reshape(-1).double())
            returns.append(td.get(("next", "reward")).reshape(*td.shape, -1).sum((-1, -2)).reshape(-1).double())
            if within is not None:
                final = td.get("next")[..., -1]
                placed.append(within(final.get("achieved_goal"), final.get("desired_goal")).sum(-1).reshape(-1).double())
    success_t = torch.cat(success)[:num_episodes]
    out = {
        "success_rate": float(success_t.mean()),
        "return": float(torch.cat(returns)[:num_episodes].mean()),
        "episodes": int(success_t.numel()),
        "outcomes": success_t.tolist(),
    }
    if within is not None:
        out["blocks_at_goal"] = float(torch.cat(placed)[:num_episodes].mean())
    return out


@torch.no_grad()
def evaluate_from_states(env: EnvBase, policy, states, goals, steps: int) -> torch.Tensor:
    """Whether ``policy`` succeeds from each of the given recorded states: one deterministic episode of
    ``steps`` steps per state, success being ``is_success`` at its last step (as :func:`evaluate`).

    The env is a batched :class:`~torchrl_demo.envs.RestorableEnv` (batch size ``[n]``): each round resets
    the ``n`` copies and restores them to the next ``n`` states (the last round repeats its last state to
    fill the copies and drops those outcomes). Used to ask how often a policy finishes a task from where
    a demonstration was (``python -m recipes.evaluate --demo-states``).

    Args:
        env: the env, of the task the states were recorded on.
        policy: the deterministic policy (moved to the env's device by :func:`on_env_device`).
        states: ``[K, state_size]`` float64 simulator states (a demo set's ``sim_state`` rows).
        goals: ``[K, goal_dim]``, the desired goal of each episode.
        steps: steps per episode (>= 1).

    Returns:
        A bool tensor ``[K]``.

    Examples:
        >>> import torch
        >>> from torchrl_demo.testing import PointGoalDemonstrator, PointGoalEnv
        >>> from torchrl_demo.trainers import evaluate_from_states
        >>> goals = torch.zeros(3, 2)
        >>> states = torch.tensor([[0.0, 0.05], [0.5, 0.0], [0.9, 0.9]], dtype=torch.float64)
        >>> evaluate_from_states(PointGoalEnv(num_envs=2), PointGoalDemonstrator(0.2), states, goals, steps=1).tolist()
        [True, False, False]
    """
    if not isinstance(env, RestorableEnv) or not env.batch_size:
        raise TypeError(f"evaluate_from_states: needs a batched RestorableEnv (e.g. FetchEnv), got {type(env).__name__}.")
    if steps < 1:
        raise ValueError(f"evaluate_from_states: steps must be >= 1, got {steps!r}.")
    if len(states) != len(goals):
        raise ValueError(f"evaluate_from_states: {len(states)} states but {len(goals)} goals.")
    policy = on_env_device(policy, env)
    n = int(env.batch_size.numel())
    outcomes = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for start in range(0, len(states), n):
            rows = list(range(start, min(start + n, len(states))))
            filled = rows + [rows[-1]] * (n - len(rows))
            td = env.reset()
            env.restore_copies(range(n), [states[i] for i in filled], [goals[i] for i in filled])
            td.update(env.current_observation())
            out = env.rollout(steps, policy, auto_reset=False, tensordict=td, break_when_any_done=False)
            outcomes.append(out.get(("next", "is_success"))[..., -1].reshape(-1)[: len(rows)].bool())
    return torch.cat(outcomes) if outcomes else torch.zeros(0, dtype=torch.bool)


def on_env_device(policy, env: EnvBase):
    """``policy`` as a callable that gets ``env``'s outputs on its own device and gives its outputs back on
    ``env``'s (TorchRL's ``rollout`` moves nothing: a learner's policy on a GPU meets CPU env outputs);
    ``policy`` itself where both are on one device.

    Args:
        policy: a module (its first parameter or buffer says where it is) or any callable.
        env: the env it acts in.

    Returns:
        ``policy``, or a function wrapping it.
    """
    tensors = [*policy.parameters(), *policy.buffers()] if isinstance(policy, torch.nn.Module) else []
    device = tensors[0].device if tensors else None
    env_device = getattr(env, "device", None) or torch.device("cpu")
    if device is None or device == env_device:
        return policy
    out_keys = list(getattr(policy, "out_keys", ["action"]))

    def act(td):
        out = policy(td.to(device, non_blocking=True))
        return td.update(out.select(*out_keys).to(env_device))

    return act


@torch.no_grad()
def render_episode(env, policy, max_steps: int) -> list:
    """RGB frames of one deterministic episode of the first copy of a :class:`FetchEnv` built with
    ``render_mode="rgb_array"`` (``max_steps + 1`` frames).

    Args:
        env: a :class:`~torchrl_demo.envs.FetchEnv` with ``render_mode="rgb_array"``.
        policy: the deterministic policy.
        max_steps: steps of the episode.

    Returns:
        A list of ``max_steps + 1`` RGB arrays.
    """
    policy = on_env_device(policy, env)
    td = env.reset()
    frames = [env.gym_envs[0].render()]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(max_steps):
            td = env.step(policy(td))
            frames.append(env.gym_envs[0].render())
            td = step_mdp(td)
    return frames


def save_gif(frames: list, path: str | Path, fps: int = 25) -> Path:
    """Writes ``frames`` as a GIF.

    Args:
        frames: RGB arrays (:func:`render_episode`).
        path: the file to write (its folder is created).
        fps: frames per second.

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=1000 / fps)  # imageio's pillow GIF writer takes milliseconds
    return path
