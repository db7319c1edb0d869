"""Collect a demo set with a scripted demonstrator.

    python -m demos.collect --task FetchPickAndPlace-v4 --episodes 100 --out demos/data/pick_and_place_100
    python -m demos.collect --task FetchPush-v4 --episodes 100 --out demos/data/push_100 --render 3
    python -m demos.collect --task FetchSlide-v4 --episodes 100 --out demos/data/slide_100 --only-success
    python -m demos.collect --task FetchStack3-v0 --episodes 100 --out demos/data/stack3_100
    python -m demos.collect --task FetchPush-v4 --style person --episodes 100 --out demos/data/push_person_100

--style person (Push, Slide, PickAndPlace) plays a person-like demonstrator whose errors depend
on the situation; --quality (0..1) scales them. Deterministic for a given --seed and quality:
attempt i is reset with its own stream of SeedSequence(seed) (episode_seed), so sets of
different seeds share no episode. Prints the success rate (and, for Push, Slide and
PickAndPlace, the failures by cause: failure_cause); --render N writes GIFs of the first N demos
next to the set (needs MUJOCO_GL=egl or osmesa on a machine without a display).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Literal, NoReturn

import gymnasium as gym
import numpy as np
import torch
import tqdm
import tyro
from tensordict import TensorDict

import envs  # noqa: F401  (registers the FetchStack* ids with gymnasium)
from demos.scripted import (
    DEFAULT_PERSON_QUALITY,
    DEFAULT_QUALITY,
    PERSON_DEMONSTRATORS,
    STYLES,
    Quality,
    StackQuality,
    make_demonstrator,
)
from torchrl_demo.data.demos import save_demo_set
from torchrl_demo.envs import FETCH_TASKS, STACK_TASKS
from torchrl_demo.envs.fetch import register_fetch_envs
from torchrl_demo.envs.sim_state import get_sim_state
from torchrl_demo.trainers import SeedTree, save_gif


def episode_seed(seed: int, attempt: int) -> int:
    """The reset seed of attempt ``attempt`` of a demo set with ``--seed seed``: the ``demos``
    stream of :class:`~torchrl_demo.trainers.SeedTree` (``seed + attempt`` made the sets of
    neighbouring seeds share all but one episode)."""
    return SeedTree(seed).int_seed("demos", 0, attempt)


# tasks whose failed episodes failure_cause explains
FAILURE_TASKS = ("FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4")


def _held(observation: np.ndarray) -> np.ndarray:
    """Per step: the object is between the fingers (within 3 cm of the gripper, fingers apart by
    more than 3 cm: closed on nothing they touch)."""
    rel = np.linalg.norm(observation[:, 6:9], axis=-1)
    return (rel < 0.03) & (observation[:, 9] + observation[:, 10] > 0.03)


def failure_cause(task: str, episode: TensorDict) -> str | None:
    """Why a recorded Fetch Push / Slide / PickAndPlace episode (``[T]``) failed, from what
    happened to the object (not from the demonstrator's intent, so that every style is judged
    alike); ``None`` for a success (last-step ``next/is_success``).

    All tasks: ``"fell off the table"`` (the object ended 5 cm below where it started).
    Push and Slide: ``"never moved"`` (it moved less than 2 cm), else by the larger component of
    the final error along the start-to-goal line: ``"off line"`` (sideways), ``"overshoot"``
    (past the goal), ``"short"`` (before it).
    PickAndPlace: ``"never grasped"`` (never between the fingers), ``"dropped"`` (grasped, not
    held at the end), ``"held off the goal"`` (held still at the end, 5 to 10 cm from the
    goal: misplaced), ``"ran out of time"`` (held at the end, moving or farther away).
    """
    if float(episode["next", "is_success"][-1]) > 0:
        return None
    obs = torch.cat([episode["observation"], episode["next", "observation"][-1:]]).numpy().astype(np.float64)
    goal = episode["desired_goal"][0].numpy().astype(np.float64)
    obj = obs[:, 3:6]
    if obj[-1, 2] < obj[0, 2] - 0.05:
        return "fell off the table"
    if task == "FetchPickAndPlace-v4":
        held = _held(obs)
        if not held.any():
            return "never grasped"
        if not held[-1]:
            return "dropped"
        still = np.linalg.norm(obj[-1] - obj[-4]) < 0.01
        return "held off the goal" if still and np.linalg.norm(obj[-1] - goal) < 0.1 else "ran out of time"
    if np.linalg.norm(obj - obj[0], axis=-1).max() < 0.02:
        return "never moved"
    line = goal[:2] - obj[0, :2]
    u = line / max(float(np.linalg.norm(line)), 1e-9)
    err = obj[-1, :2] - goal[:2]
    along, across = float(np.dot(err, u)), float(np.dot(err, [-u[1], u[0]]))
    if abs(across) > abs(along):
        return "off line"
    return "overshoot" if along > 0 else "short"


def grasps(episode: TensorDict) -> int:
    """How many times the object came between the fingers (PickAndPlace; more than 1: regrasped)."""
    obs = torch.cat([episode["observation"], episode["next", "observation"][-1:]]).numpy()
    held = _held(obs)
    return int(held[0]) + int((held[1:] & ~held[:-1]).sum())


def record_episode(env, demonstrator, seed: int, render: bool = False) -> tuple[TensorDict, list]:
    """One episode as ``[T]`` rows with the simulator state (and goal) before and after each step."""
    obs, info = env.reset(seed=seed)
    demonstrator.reset()
    rows, frames = [], []
    T = env.spec.max_episode_steps
    success = float(env.unwrapped._is_success(obs["achieved_goal"], obs["desired_goal"]))
    state, goal = get_sim_state(env), env.unwrapped.goal.copy()
    for _ in range(T):
        if render:
            frames.append(env.render())
        action = demonstrator.act(obs["observation"], obs["desired_goal"])
        nxt, reward, terminated, truncated, info = env.step(action)
        next_state, next_goal = get_sim_state(env), env.unwrapped.goal.copy()
        rows.append(
            (obs, action, state, goal, nxt, reward, terminated, truncated, info["is_success"], success, next_state, next_goal)
        )
        obs, success, state, goal = nxt, info["is_success"], next_state, next_goal
        if terminated or truncated:
            break
    if render:
        frames.append(env.render())

    def stack(i, key=None, dtype=torch.float32):
        return torch.as_tensor(np.stack([r[i][key] if key else r[i] for r in rows]), dtype=dtype)

    n = len(rows)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict(
        {
            "observation": stack(0, "observation"),
            "achieved_goal": stack(0, "achieved_goal"),
            "desired_goal": stack(0, "desired_goal"),
            "action": stack(1),
            "is_success": stack(9),
            "sim_state": stack(2, dtype=torch.float64),
            "sim_goal": stack(3, dtype=torch.float64),
            "next": {
                "observation": stack(4, "observation"),
                "achieved_goal": stack(4, "achieved_goal"),
                "desired_goal": stack(4, "desired_goal"),
                "reward": stack(5).reshape(n, 1),
                "terminated": stack(6, dtype=torch.bool).reshape(n, 1),
                "truncated": stack(7, dtype=torch.bool).reshape(n, 1),
                "done": done,
                "is_success": stack(8),
                "sim_state": stack(10, dtype=torch.float64),
                "sim_goal": stack(11, dtype=torch.float64),
            },
        },
        batch_size=[n],
    )
    return td, frames


def collect(
    task: str,
    episodes: int,
    *,
    quality: Quality,
    seed: int,
    only_success: bool = False,
    render: int = 0,
    progress: bool = True,
    max_attempts: int | None = None,
    style: str = "scripted",
) -> tuple[TensorDict, dict, list]:
    """Returns ``(episodes [n, T], stats, videos)``; with ``only_success``, failed demos are
    discarded until ``episodes`` successful ones are found (at most ``max_attempts`` tries).
    ``style``: the demonstrator's (:func:`demos.scripted.make_demonstrator`)."""
    register_fetch_envs()
    env = gym.make(task, render_mode="rgb_array" if render else None)
    demonstrator = make_demonstrator(task, quality, seed, style=style)
    kept, videos, attempts, successes, failures, regrasped = [], [], 0, 0, {}, 0
    max_attempts = max_attempts or (episodes * 20 if only_success else episodes)
    bar = tqdm.tqdm(total=episodes, desc=f"demos {task}", disable=None if progress else True)  # None: off unless a tty
    while len(kept) < episodes and attempts < max_attempts:
        td, frames = record_episode(env, demonstrator, episode_seed(seed, attempts), render=len(videos) < render)
        attempts += 1
        success = bool(td["next", "is_success"][-1] > 0)
        successes += success
        if task in FAILURE_TASKS:
            cause = failure_cause(task, td)
            if cause is not None:
                failures[cause] = failures.get(cause, 0) + 1
            regrasped += task == "FetchPickAndPlace-v4" and grasps(td) > 1
        if frames:
            videos.append(frames)
        if success or not only_success:
            kept.append(td)
            bar.update(1)
        bar.set_postfix(success=f"{successes / attempts:.2f}")
    bar.close()
    env.close()
    if len(kept) < episodes:
        raise RuntimeError(
            f"collect: only {len(kept)} successful demos of {task} in {attempts} attempts; lower --episodes or raise the quality."
        )
    stats = {"attempts": attempts, "attempt_success_rate": successes / attempts}
    if task in FAILURE_TASKS:  # over all attempts, kept or not
        stats["failures"] = dict(sorted(failures.items(), key=lambda kv: -kv[1]))
    if task == "FetchPickAndPlace-v4":
        stats["regrasped"] = regrasped
    return torch.stack(kept), stats, videos


TASKS = (*FETCH_TASKS, *STACK_TASKS)
PROG = "python -m demos.collect"
# a quality flag: None keeps the task's default (DEFAULT_QUALITY, or DEFAULT_PERSON_QUALITY for --style person)
QualityFlag = Annotated[float | None, tyro.conf.arg(metavar="FLOAT", help_behavior_hint="(default: the task's)")]
PersonQualityFlag = Annotated[
    float | None, tyro.conf.arg(metavar="FLOAT", help_behavior_hint=f"(default: {DEFAULT_PERSON_QUALITY.quality})")
]


@dataclasses.dataclass
class Args:
    """The command line of ``python -m demos.collect``."""

    task: Literal[TASKS]
    """the task to demonstrate"""
    out: str
    """directory of the demo set"""
    episodes: int = 100
    """how many demos the set holds"""
    seed: int = 0
    """seed of the episodes' resets and of the demonstrator's noise"""
    style: Literal[STYLES] = "scripted"
    """demonstrator: scripted (per-step random errors) or person (situation-dependent errors; Push, Slide, PickAndPlace)"""
    quality: PersonQualityFlag = None
    """--style person: 0..1, its imperfections are scaled by 1 - quality"""
    action_noise: QualityFlag = None
    """std of Gaussian action noise"""
    hesitation: QualityFlag = None
    """probability of pausing per step"""
    drop: QualityFlag = None
    """probability per step of opening the fingers while carrying"""
    gain: QualityFlag = None
    """position gain of the controller"""
    grasp_error: QualityFlag = None
    """FetchStack* only: std (m) of the grasp point's offset"""
    release_height: QualityFlag = None
    """FetchStack* only: release height (m) per tower level"""
    place_error: QualityFlag = None
    """FetchStack* only: std (m) of the aim error per tower level"""
    only_success: bool = False
    """keep only successful demos"""
    render: int = 0
    """write GIFs of the first N demos"""
    overwrite: bool = False
    """replace an existing set at --out"""
    no_progress: bool = False
    """no progress bar"""


def _refuse(problem: str) -> NoReturn:
    """A bad command line: one line naming the flag on stderr, exit status 2."""
    print(f"{PROG}: error: {problem}", file=sys.stderr)
    raise SystemExit(2)


def cli(argv: list[str] | None = None) -> tuple[Args, Quality]:
    """The parsed command line (``argv``, default ``sys.argv[1:]``) and the quality its flags give the
    task's demonstrator, checked before anything is collected."""
    args = tyro.cli(Args, args=argv, prog=PROG, description=__doc__, config=(tyro.conf.FlagCreatePairsOff,))
    if args.style == "person":
        if args.task not in PERSON_DEMONSTRATORS:
            _refuse(
                f"--style person: no person-like demonstrator for {args.task}; available: "
                f"{', '.join(sorted(PERSON_DEMONSTRATORS))}."
            )
        if args.quality is not None and not (np.isfinite(args.quality) and 0.0 <= args.quality <= 1.0):
            _refuse(f"--quality must be a number in [0, 1] (1: no imperfections), got {args.quality}.")
        base = DEFAULT_PERSON_QUALITY
    elif args.quality is not None:
        _refuse(
            "--quality: only with --style person (the scripted style's quality flags are --action-noise, "
            "--hesitation, --drop, --gain)."
        )
    else:
        base = DEFAULT_QUALITY[args.task]
    # every quality flag given reaches the task's quality; a stacking flag for another task is an error
    flags = [f.name for f in dataclasses.fields(StackQuality)] + ["quality"]  # common fields, stacking ones, person's
    given = {f: getattr(args, f) for f in flags if getattr(args, f) is not None}
    ignored = sorted(f for f in given if f not in {f.name for f in dataclasses.fields(base)})
    if ignored:
        names = ", ".join("--" + f.replace("_", "-") for f in ignored)
        _refuse(f"{names}: only for the FetchStack* tasks, not {args.task}.")
    try:
        quality = dataclasses.replace(base, **given)
    except ValueError as err:  # a value out of its range (Quality checks them)
        _refuse(str(err))
    return args, quality


def main(argv: list[str] | None = None) -> dict:
    args, quality = cli(argv)
    start = time.perf_counter()
    episodes, stats, videos = collect(
        args.task,
        args.episodes,
        quality=quality,
        seed=args.seed,
        only_success=args.only_success,
        render=args.render,
        progress=not args.no_progress,
        style=args.style,
    )
    seconds = time.perf_counter() - start
    name = type(make_demonstrator(args.task, style=args.style)).__name__
    generator = {
        "name": f"demos.scripted.{name}",
        "style": args.style,
        "quality": quality.to_dict(),
        "only_success": args.only_success,
    }
    meta = save_demo_set(
        args.out,
        episodes,
        task=args.task,
        generator=generator,
        seed=args.seed,
        extra={"collection_seconds": round(seconds, 2), **stats},
        overwrite=args.overwrite,
    )
    out = Path(args.out)
    for i, frames in enumerate(videos):
        save_gif(frames, out / f"demo_{i:03d}.gif")
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(
        f"{args.task}: {meta['num_episodes']} demos, success rate {meta['success_rate']:.2f} "
        f"({stats['attempts']} attempts), {seconds:.1f} s, {size / 1e6:.1f} MB in {out}"
        + (f"; failures: {stats['failures']}" if "failures" in stats else "")
        + (f", {len(videos)} GIFs (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')})" if videos else "")
    )
    return meta


if __name__ == "__main__":
    main()
