"""Render one demonstration of a demo set as a small GIF and/or a PNG strip (for docs).

    MUJOCO_GL=egl python -m demos.render demos/data/stack4_100 --png docs/stack4.png --gif docs/stack4.gif

The frames are the recorded simulator states themselves (``sim_state`` of each step, restored
with ``set_sim_state``), so the picture is exactly the recorded episode; only the frames drawn
are rendered. By default the first successful episode of the set is shown (``--episode`` picks
another). Needs a headless OpenGL on a machine without a display: ``MUJOCO_GL=egl`` (or
``osmesa``).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated, NoReturn

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np
import tyro

import envs  # noqa: F401  (registers FetchStack*)
from torchrl_demo.data.demos import load_demo_set
from torchrl_demo.envs.sim_state import set_sim_state

# Closer than Fetch's default camera (distance 2.5), looking at the table where the blocks are.
CAMERA = {"distance": 1.1, "azimuth": 150.0, "elevation": -28.0, "lookat": np.array([1.3, 0.75, 0.52])}


def pick_episode(episodes, episode: int | None) -> int:
    """``episode`` if given (checked), else the first successful episode (else 0)."""
    n = episodes.shape[0]
    if episode is not None:
        if not 0 <= episode < n:
            raise ValueError(f"--episode {episode}: the set has episodes 0..{n - 1}.")
        return episode
    success = (episodes["next", "is_success"][:, -1] > 0).nonzero()
    return int(success[0, 0]) if len(success) else 0


def render_frames(task: str, states: np.ndarray, goals: np.ndarray, *, size: int) -> list[np.ndarray]:
    """``[len(states), size, size, 3]`` uint8 frames of the given recorded states."""
    env = gym.make(task, render_mode="rgb_array", width=size, height=size, default_camera_config=CAMERA)
    env.reset(seed=0)
    frames = []
    for state, goal in zip(states, goals):
        set_sim_state(env, state, goal)
        frames.append(np.asarray(env.render()).copy())
    env.close()
    return frames


PROG = "python -m demos.render"


@dataclasses.dataclass
class Args:
    """The command line of ``python -m demos.render``."""

    demo_set: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="DEMO_SET")]
    """directory of a demo set with simulator states"""
    episode: Annotated[int | None, tyro.conf.arg(metavar="INT", help_behavior_hint="(default: the first successful one)")] = None
    """episode index"""
    gif: Annotated[str | None, tyro.conf.arg(metavar="PATH")] = None
    """write a GIF of the episode here"""
    gif_every: int = 3
    """GIF: every k-th step"""
    gif_size: int = 160
    """GIF: frame width and height in pixels"""
    png: Annotated[str | None, tyro.conf.arg(metavar="PATH")] = None
    """write a PNG strip of the episode here"""
    png_frames: int = 8
    """PNG strip: number of frames, evenly spaced"""
    png_size: int = 200
    """PNG strip: frame width and height in pixels"""


def _refuse(problem: str) -> NoReturn:
    """A bad command line: one line naming the flag on stderr, exit status 2."""
    print(f"{PROG}: error: {problem}", file=sys.stderr)
    raise SystemExit(2)


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``), checked before anything is rendered."""
    args = tyro.cli(Args, args=argv, prog=PROG, description=__doc__)
    if args.gif is None and args.png is None:
        _refuse("nothing to write: give --gif and/or --png.")
    for flag in ("gif_every", "gif_size", "png_frames", "png_size"):
        if getattr(args, flag) < 1:
            _refuse(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}.")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = cli(argv)
    episodes, meta = load_demo_set(args.demo_set)
    if not meta["has_sim_state"]:
        _refuse(f"{args.demo_set}: the set has no simulator states to render.")
    i = pick_episode(episodes, args.episode)
    ep = episodes[i]
    # the T + 1 states of the episode: s_0 .. s_{T-1}, then s_T after the last step
    states = np.concatenate([ep["sim_state"].numpy(), ep["next", "sim_state"][-1:].numpy()])
    goals = np.concatenate([ep["sim_goal"].numpy(), ep["next", "sim_goal"][-1:].numpy()])
    written = {"episode": i, "success": bool(ep["next", "is_success"][-1] > 0)}
    if args.gif:
        steps = list(range(0, len(states), args.gif_every))
        steps += [len(states) - 1] if steps[-1] != len(states) - 1 else []
        frames = render_frames(meta["task"], states[steps], goals[steps], size=args.gif_size)
        Path(args.gif).parent.mkdir(parents=True, exist_ok=True)
        # real time: 40 ms per env step (imageio's pillow GIF writer takes milliseconds)
        imageio.mimsave(args.gif, frames, duration=args.gif_every * 40, loop=0)
        written["gif"] = (args.gif, Path(args.gif).stat().st_size)
    if args.png:
        steps = np.linspace(0, len(states) - 1, args.png_frames).round().astype(int)
        frames = render_frames(meta["task"], states[steps], goals[steps], size=args.png_size)
        Path(args.png).parent.mkdir(parents=True, exist_ok=True)
        imageio.imwrite(args.png, np.concatenate(frames, axis=1))
        written["png"] = (args.png, Path(args.png).stat().st_size)
    print(
        f"{meta['task']}: episode {i} (success {written['success']}): "
        + ", ".join(f"{p} ({s / 1e3:.0f} kB)" for key in ("gif", "png") if key in written for p, s in [written[key]])
    )
    return written


if __name__ == "__main__":
    main()
