"""TorchRL environments for the gymnasium-robotics Fetch tasks.

:class:`FetchEnv` steps one or several gymnasium Fetch envs in-process and returns one
TensorDict per step: a batched ``EnvBase`` pays TorchRL's per-step bookkeeping once per batch, where
``SerialEnv(n, GymEnv(...))`` pays it per sub-env, more than the simulation itself
(docs/performance.md, "The batched in-process FetchEnv"). For multi-process stepping, wrap
unbatched copies in ``ParallelEnv`` (``make_fetch_env(..., parallel=True)``) or give them to a
multi-worker collector.

Besides gymnasium-robotics' tasks (:data:`FETCH_TASKS`) it runs the block-stacking tasks
(:data:`~torchrl_demo.envs.stack_layout.STACK_TASKS`, ``FetchStack{N}-v0`` /
``FetchStack{N}Step-v0``). Those are defined in the top-level ``envs`` package, which this
library never imports: the user's ``import envs`` registers them with gymnasium, and worker
processes get the registered ``gymnasium.EnvSpec`` (picklable; its entry point is the string
``"envs.stack:FetchStackEnv"``), so that ``gym.make(spec)`` imports the definition there.
"""

from __future__ import annotations

import functools
import numbers
from collections.abc import Sequence
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv

from torchrl_demo.envs.rewards import SparseGoalReward, StackReward
from torchrl_demo.envs.stack_layout import STACK_TASKS, parse_stack_task, same_world

if TYPE_CHECKING:
    from gymnasium.envs.registration import EnvSpec

__all__ = ["FETCH_TASKS", "FetchEnv", "make_fetch_env", "fetch_reward_fn", "max_episode_steps", "register_fetch_envs"]

FETCH_TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4")
_OBS_KEYS = ("observation", "achieved_goal", "desired_goal")


def max_episode_steps(task: str) -> int:
    """The time limit of ``task``, the one rule the stacking tasks' registration, the presets and the
    recipe's check read: 50 on Fetch (gymnasium-robotics' registration), ``50 * (N - 1)`` for stacking
    N > 1 blocks (one pick-and-place per 50 steps), 50 for N = 1.

    Args:
        task: one of :data:`FETCH_TASKS` or :data:`STACK_TASKS`.

    Returns:
        Steps per episode.

    Examples:
        >>> from torchrl_demo.envs import max_episode_steps
        >>> max_episode_steps("FetchPush-v4"), max_episode_steps("FetchStack6-v0")
        (50, 250)
    """
    if task in STACK_TASKS:
        return 50 * max(parse_stack_task(task)[0] - 1, 1)
    if task in FETCH_TASKS:
        return 50
    raise ValueError(f"max_episode_steps: unknown task {task!r}; expected one of {FETCH_TASKS + STACK_TASKS}.")


def register_fetch_envs() -> None:
    """Registers gymnasium-robotics' ids; every process that builds a Fetch env must call it.

    It also installs :func:`~torchrl_demo.envs.mujoco_compat.apply_mujoco_compat` (a no-op on
    mujoco < 3.12). Takes no arguments and returns None; calling it again does no harm.
    """
    import gymnasium_robotics  # noqa: PLC0415 (torchrl_demo imports without MuJoCo)

    from torchrl_demo.envs.mujoco_compat import apply_mujoco_compat  # noqa: PLC0415 (imports mujoco)

    apply_mujoco_compat()  # gymnasium-robotics 1.4.2's Fetch envs on mujoco >= 3.12 (a no-op below)
    gym.register_envs(gymnasium_robotics)


def _check_task(task) -> str:
    """The id of ``task`` (an id, or a ``gymnasium.EnvSpec`` of one); ``ValueError`` if unknown."""
    task_id = getattr(task, "id", task)
    if task_id not in FETCH_TASKS and task_id not in STACK_TASKS:
        raise ValueError(
            f"Unknown Fetch task {task_id!r}; expected one of {FETCH_TASKS} or a stacking task {STACK_TASKS} "
            "(registered by `import envs`)."
        )
    return task_id


def _stack_spec(task: str):
    """The registered ``EnvSpec`` of a stacking task; a clear error where ``envs`` was not imported."""
    if task not in gym.registry:
        raise RuntimeError(
            f"{task} is not registered with gymnasium in this process: `import envs` first (the stacking tasks "
            "are defined in the top-level envs package, which torchrl_demo does not import)."
        )
    return gym.registry[task]


class FetchEnv(EnvBase):
    """A gymnasium-robotics Fetch task as a TorchRL env, optionally batched in-process.

    Args:
        task: one of :data:`FETCH_TASKS` or :data:`STACK_TASKS` (after ``import envs``), or the
            ``gymnasium.EnvSpec`` of one (how worker processes get a stacking task).

    Keyword Args:
        num_envs: ``None`` for one unbatched env (batch size ``[]``), or ``n`` copies stepped in
            this process (batch size ``[n]``).
        device: device of the returned tensors.
        render_mode: gymnasium render mode of the copies (``"rgb_array"`` for videos; needs
            ``MUJOCO_GL=egl`` or ``osmesa`` without a display).
        seeds: one seed per copy, used at its next reset (:meth:`seed_copies`); None: unseeded.

    Entries (float32; also under ``"next"``): ``observation``, ``achieved_goal``,
    ``desired_goal``, ``is_success`` (``info["is_success"]``); ``reward`` ``[..., 1]``;
    ``done``/``terminated``/``truncated`` ``[..., 1]``. Episodes are truncated by gymnasium's
    ``TimeLimit`` (50 steps; ``50 * (N - 1)`` for ``FetchStack{N}``, N > 1) and never
    terminated. ``set_seed(s)`` seeds copy ``i`` with ``s + i`` at its next reset; :meth:`seed_copies` gives each
    copy a seed of its own (independent streams, e.g. from :class:`~torchrl_demo.trainers.SeedTree`), as does
    ``seeds=[...]`` at construction. ``gym_envs`` gives the underlying gymnasium envs (``.unwrapped`` for
    ``compute_reward`` and the MuJoCo model/data).

    Examples:
        >>> from torchrl_demo.envs import FetchEnv  # needs MuJoCo and gymnasium-robotics
        >>> env = FetchEnv("FetchPush-v4", num_envs=2, seeds=[0, 1])
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([2, 3, 25])
        >>> env.close()
    """

    def __init__(
        self,
        task: str | EnvSpec,
        *,
        num_envs: int | None = None,
        device: str | torch.device = "cpu",
        render_mode: str | None = None,
        seeds: Sequence[int] | None = None,
    ):
        task_id = _check_task(task)
        if num_envs is not None and num_envs < 1:
            raise ValueError(f"FetchEnv: num_envs must be None or >= 1, got {num_envs}.")
        register_fetch_envs()
        if task_id in STACK_TASKS and isinstance(task, str):
            task = _stack_spec(task)
        self.task = task_id
        self._batched = num_envs is not None
        n = num_envs or 1
        super().__init__(device=device, batch_size=torch.Size([n]) if self._batched else torch.Size([]))
        self.gym_envs = [gym.make(task, render_mode=render_mode) for _ in range(n)]
        self.max_episode_steps = self.gym_envs[0].spec.max_episode_steps
        self._seeds: list[int | None] = [None] * n
        if seeds is not None:
            self.seed_copies(seeds)
        space = self.gym_envs[0].observation_space
        self._dims = {key: int(space[key].shape[0]) for key in _OBS_KEYS}
        self._last = {key: np.zeros((n, d), dtype=np.float32) for key, d in self._dims.items()}
        self._last_success = np.zeros(n, dtype=np.float32)
        self._make_specs()

    def _make_specs(self) -> None:
        bs, dev = self.batch_size, self.device
        obs = {key: Unbounded(shape=(*bs, d), dtype=torch.float32, device=dev) for key, d in self._dims.items()}
        obs["is_success"] = Unbounded(shape=bs, dtype=torch.float32, device=dev)
        self.observation_spec = Composite(obs, shape=bs, device=dev)
        act = self.gym_envs[0].action_space
        self.action_spec = Bounded(
            low=torch.as_tensor(act.low, dtype=torch.float32).expand(*bs, -1),
            high=torch.as_tensor(act.high, dtype=torch.float32).expand(*bs, -1),
            shape=(*bs, act.shape[0]),
            dtype=torch.float32,
            device=dev,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=dev)
        flag = lambda: Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=bs, device=dev)

    def _store(self, i: int, obs: dict, success: float) -> None:
        for key in _OBS_KEYS:
            self._last[key][i] = obs[key]
        self._last_success[i] = success

    def _out(self, extra: dict) -> TensorDictBase:
        data = {key: torch.from_numpy(self._last[key].copy()) for key in _OBS_KEYS}
        data["is_success"] = torch.from_numpy(self._last_success.copy())
        data.update(extra)
        if not self._batched:
            data = {key: value[0] for key, value in data.items()}
        return TensorDict(data, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = len(self.gym_envs)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        which = range(n) if mask is None else mask.reshape(n, -1).any(-1).nonzero().reshape(-1).tolist()
        for i in which:
            obs, info = self.gym_envs[i].reset(seed=self._seeds[i])
            self._seeds[i] = None
            self._store(i, obs, float(info.get("is_success", 0.0)))
        false = torch.zeros(n, 1, dtype=torch.bool)
        return self._out({"done": false, "terminated": false.clone(), "truncated": false.clone()})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = len(self.gym_envs)
        action = tensordict.get("action").detach().to("cpu", torch.float64).reshape(n, -1).numpy()
        reward = np.empty((n, 1), dtype=np.float32)
        terminated = np.empty((n, 1), dtype=bool)
        truncated = np.empty((n, 1), dtype=bool)
        for i, env in enumerate(self.gym_envs):
            obs, r, term, trunc, info = env.step(action[i])
            self._store(i, obs, float(info["is_success"]))
            reward[i], terminated[i], truncated[i] = r, term, trunc
        term_t, trunc_t = torch.from_numpy(terminated), torch.from_numpy(truncated)
        return self._out(
            {"reward": torch.from_numpy(reward), "terminated": term_t, "truncated": trunc_t, "done": term_t | trunc_t}
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        self.seed_copies([seed + i for i in range(len(self.gym_envs))])

    def seed_copies(self, seeds: Sequence[int]) -> None:
        """Copy ``i`` is reset with ``seeds[i]`` at its next reset (and its action space seeded)."""
        seeds = [int(s) for s in seeds]
        if len(seeds) != len(self.gym_envs):
            raise ValueError(f"FetchEnv.seed_copies: got {len(seeds)} seeds for {len(self.gym_envs)} copies.")
        if any(s < 0 for s in seeds):
            raise ValueError(f"FetchEnv.seed_copies: seeds must be >= 0, got {seeds}.")
        self._seeds = list(seeds)
        for env, seed in zip(self.gym_envs, seeds):
            env.action_space.seed(seed)

    def restore_copies(self, copies: Sequence[int], states: Sequence[np.ndarray], goals: Sequence[np.ndarray]) -> None:
        """Puts copy ``copies[j]`` into the recorded simulator state ``states[j]`` with the goal
        ``goals[j]`` (:func:`~torchrl_demo.envs.sim_state.set_sim_state`: exact state, then
        ``mj_forward``), as the start of its current episode: call it right after the copy's reset,
        so that its time limit counts the usual number of steps from there. The next output reads
        the restored observation (:class:`~torchrl_demo.envs.DemoStateReset` writes it into the
        reset's output)."""
        from torchrl_demo.envs.sim_state import set_sim_state  # noqa: PLC0415 (imports mujoco)

        for i, state, goal in zip(copies, states, goals, strict=True):
            env = self.gym_envs[i]
            obs = set_sim_state(env, state, goal)
            success = float(env.unwrapped._is_success(obs["achieved_goal"], obs["desired_goal"]))
            self._store(i, obs, success)

    def current_observation(self) -> TensorDictBase:
        """The entries every copy would report now (observation, goals, ``is_success``)."""
        return self._out({})

    def check_restorable(self, task: str, state_size: int, goal_dim: int) -> None:
        """Raises ``ValueError`` unless simulator states of ``state_size`` entries and goals of ``goal_dim``
        entries recorded on ``task`` fit this env (the same world: a stacking task's sparse and step ids
        share one; the same model's state size)."""
        from torchrl_demo.envs.sim_state import sim_state_size  # noqa: PLC0415 (imports mujoco)

        if not same_world(self.task, task):
            raise ValueError(f"DemoStateReset: the demonstrations are of {task!r}, the env runs {self.task!r}.")
        size = sim_state_size(self.gym_envs[0])
        if state_size != size:
            raise ValueError(
                f"DemoStateReset: the recorded states have {state_size} entries, this {self.task} model's "
                f"have {size} (recorded with another model or MuJoCo version?)."
            )
        env_goal_dim = self.gym_envs[0].observation_space["desired_goal"].shape[-1]
        if goal_dim != env_goal_dim:
            raise ValueError(f"DemoStateReset: the demonstrations' goals have {goal_dim} entries, the env's {env_goal_dim}.")

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.gym_envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)


def make_fetch_env(
    task: str,
    *,
    num_envs: int = 1,
    parallel: bool = False,
    seed: int | Sequence[int] | None = None,
    device: str = "cpu",
    demo_reset=None,
) -> EnvBase:
    """Builds a batched TorchRL env (batch size ``[num_envs]``) for a Fetch task.

    Args:
        task: one of :data:`FETCH_TASKS` or :data:`STACK_TASKS` (after ``import envs``).

    Keyword Args:
        num_envs: number of copies.
        parallel: step each copy in its own worker process (``ParallelEnv`` of unbatched
            :class:`FetchEnv`); otherwise one in-process :class:`FetchEnv` steps them in turn.
        seed: an int: each copy gets its own stream of the seed tree ``SeedTree(seed)``
            (:class:`~torchrl_demo.trainers.SeedTree`, role ``train_env``: no two seeds or copies
            share a stream, unlike the ``seed + i`` chain of ``EnvBase.set_seed``); a sequence of
            ``num_envs`` ints: copy ``i`` is seeded with ``seed[i]``.
        device: device of the env outputs.
        demo_reset: a :class:`~torchrl_demo.envs.DemoStateReset` (resets to demonstration states,
            for training envs only): on the in-process env, or a copy with its own random stream
            (:meth:`~torchrl_demo.envs.DemoStateReset.for_worker`) on each worker's env.

    Returns:
        A :class:`FetchEnv` with batch size ``[num_envs]`` (in a ``TransformedEnv`` with ``demo_reset``), or
        a ``ParallelEnv`` of ``num_envs`` unbatched ones with ``parallel=True``.
    """
    _check_task(task)
    if num_envs < 1:
        raise ValueError(f"make_fetch_env: num_envs must be >= 1, got {num_envs}.")
    seeds = None
    if isinstance(seed, numbers.Integral) and not isinstance(seed, bool):
        seed = int(seed)  # numpy integers too
    elif seed is not None and not isinstance(seed, (list, tuple)) and not hasattr(seed, "__len__"):
        raise TypeError(f"make_fetch_env: seed must be an int or a sequence of num_envs ints, got {type(seed).__name__}.")
    if isinstance(seed, int):
        from torchrl_demo.trainers.seeds import SeedTree  # noqa: PLC0415 (import cycle: trainers imports envs)

        seeds = SeedTree(seed).env_seeds("train_env", num_envs)
    elif seed is not None:
        seeds = [int(s) for s in seed]
        if len(seeds) != num_envs:
            raise ValueError(f"make_fetch_env: got {len(seeds)} seeds for num_envs={num_envs}.")
    if parallel:
        # stacking: the workers get the EnvSpec, whose entry point imports envs.stack there
        spec = _stack_spec(task) if task in STACK_TASKS else task
        make = functools.partial(_worker_env if demo_reset is not None else FetchEnv, spec, device=device)
        kwargs = [{} for _ in range(num_envs)]
        for i, kw in enumerate(kwargs):
            if seeds is not None:
                kw["seeds"] = [seeds[i]]  # one seed per worker's env
            if demo_reset is not None:
                kw["demo_reset"] = demo_reset.for_worker(i)
        env: EnvBase = ParallelEnv(num_envs, make, create_env_kwargs=kwargs, mp_start_method="spawn")
    else:
        env = FetchEnv(task, num_envs=num_envs, device=device, seeds=seeds)
        if demo_reset is not None:
            env = TransformedEnv(env, demo_reset)
    return env


def _worker_env(task, *, device="cpu", seeds=None, demo_reset=None) -> EnvBase:
    """One worker's env of ``make_fetch_env(..., parallel=True, demo_reset=...)`` (picklable)."""
    return TransformedEnv(FetchEnv(task, device=device, seeds=seeds), demo_reset)


def fetch_reward_fn(task: str) -> SparseGoalReward | StackReward:
    """The goal reward of a task, equal to its env's ``compute_reward``: :class:`SparseGoalReward`
    for gymnasium-robotics' tasks (threshold from the env: 5 cm), :class:`StackReward` (block
    count, threshold and sparse/step kind from the env) for the stacking tasks.

    Args:
        task: an id of :data:`FETCH_TASKS` or :data:`STACK_TASKS`, or the ``gymnasium.EnvSpec`` of one.

    Returns:
        The reward function (it builds the env once to read its settings). Raises ``ValueError`` for a
        Fetch env with a dense reward.
    """
    task = _check_task(task)  # the id, also for an EnvSpec
    register_fetch_envs()
    if task in STACK_TASKS:
        env = gym.make(_stack_spec(task))
        try:
            u = env.unwrapped
            return StackReward(int(u.n_blocks), float(u.distance_threshold), kind=u.reward_type)
        finally:
            env.close()
    env = gym.make(task)
    try:
        if getattr(env.unwrapped, "reward_type", "sparse") != "sparse":
            raise ValueError(f"{task} uses a dense reward; SparseGoalReward reproduces sparse rewards only.")
        return SparseGoalReward(float(env.unwrapped.distance_threshold))
    finally:
        env.close()
