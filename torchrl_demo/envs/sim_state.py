"""Exact MuJoCo simulator state of a gymnasium-robotics Fetch env: record and restore.

The state is MuJoCo's *integration state* (``mjSTATE_INTEGRATION``: time, qpos, qvel, act,
warm-start accelerations, controls, applied forces, equality flags, mocap pose, user data),
read with ``mj_getState`` and written with ``mj_setState``; with it, stepping from a restored
state reproduces the recorded trajectory bit for bit. The goal is not part of the simulator and
is stored next to it.
"""

from __future__ import annotations

import mujoco
import numpy as np

__all__ = ["STATE_SPEC", "sim_state_size", "get_sim_state", "set_sim_state"]

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def _unwrapped(env):
    env = getattr(env, "unwrapped", env)
    if not (hasattr(env, "model") and hasattr(env, "data") and hasattr(env, "goal")):
        raise TypeError(f"Expected a gymnasium-robotics MuJoCo Fetch env, got {type(env).__name__}.")
    return env


def sim_state_size(env) -> int:
    """Length of the state vector of ``env``'s MuJoCo model.

    Args:
        env: a gymnasium-robotics MuJoCo Fetch env (or a wrapper of one).

    Returns:
        ``mj_stateSize`` of the integration state.
    """
    return int(mujoco.mj_stateSize(_unwrapped(env).model, STATE_SPEC))


def get_sim_state(env) -> np.ndarray:
    """The full integration state of ``env`` (float64 vector of :func:`sim_state_size`).

    Args:
        env: a gymnasium-robotics MuJoCo Fetch env (or a wrapper of one).

    Returns:
        A new float64 numpy array.
    """
    u = _unwrapped(env)
    state = np.empty(sim_state_size(u), dtype=np.float64)
    mujoco.mj_getState(u.model, u.data, state, STATE_SPEC)
    return state


def set_sim_state(env, state: np.ndarray, goal: np.ndarray) -> dict:
    """Restores a state recorded by :func:`get_sim_state` and its goal; returns the observation.

    Runs ``mj_forward`` so that derived quantities (site positions read by the observation) match
    the restored state. A state of the wrong length, a goal whose shape is not the env's
    ``desired_goal`` shape, or non-finite entries raise ``ValueError`` before MuJoCo sees them. The env's time limit
    counter is not touched: callers that start an
    episode from this state reset it themselves.

    Args:
        env: a gymnasium-robotics MuJoCo Fetch env (or a wrapper of one).
        state: a vector of :func:`get_sim_state` for this model.
        goal: the desired goal to set, of the env's ``desired_goal`` shape.

    Returns:
        The env's observation dict (``observation``, ``achieved_goal``, ``desired_goal``) of the restored state.
    """
    u = _unwrapped(env)
    state = np.asarray(state, dtype=np.float64)
    expected = sim_state_size(u)
    if state.shape != (expected,):
        raise ValueError(f"set_sim_state: state must have shape ({expected},) for this model, got {state.shape}.")
    goal = np.asarray(goal, dtype=np.float64)
    goal_shape = tuple(u.observation_space["desired_goal"].shape)
    if goal.shape != goal_shape:
        raise ValueError(f"set_sim_state: goal must have shape {goal_shape}, got {goal.shape}.")
    # MuJoCo would accept non-finite values and only warn (or diverge) steps later
    for name, value in (("state", state), ("goal", goal)):
        if not np.isfinite(value).all():
            bad = np.flatnonzero(~np.isfinite(value))
            raise ValueError(f"set_sim_state: {name} has non-finite entries at indices {bad[:10].tolist()}.")
    mujoco.mj_setState(u.model, u.data, state, STATE_SPEC)
    u.goal = goal.copy()
    mujoco.mj_forward(u.model, u.data)
    return u._get_obs()
