"""End-to-end training throughput, side by side in one run: the recipe vs Stable-Baselines3 vs today's loop.

For each task (FetchPush-v4, FetchPickAndPlace-v4, FetchStack3-v0) and method (``her``, ``ours``), for the
same number of env steps (default 2 epochs, 2,000 env steps per entry), one after the other in this run:

* ``recipe``: the preset ``{task}-{method}`` through ``recipes.train.main(cfg)`` in this process (config from
  ``recipes.train.cli``; a temporary MLflow sqlite store and run directory, no progress bar, ``--train.threads``),
  plus ``--recipe-flags`` (e.g. ``"--train.collector sync"``) to compare loop variants;
* ``sb3``: Stable-Baselines3 DDPG + ``HerReplayBuffer`` with the work matched to that recipe config (the
  settings are derived from it and checked on the built model; docs/performance.md, "Throughput", lists
  every difference): 3x256 ReLU actor and critic, batch 256 (the peer of ``ours``: 256 + 128 = 384 rows,
  the rows an ``ours`` update pushes through the networks), a ``DummyVecEnv`` of 2 envs with
  ``train_freq=(T, "step")`` and ``gradient_steps=`` the recipe's updates per cycle (40 on Fetch), Gaussian
  noise sigma 0.2 of the action half-range, gamma 0.98, tau 0.05, Adam 1e-3, HER future k=4, the same
  torch threads, ``learning_starts=0`` (the recipe learns from its first cycle on), and the same evaluation
  work: 10 deterministic episodes on a ``DummyVecEnv`` of 10 envs after every epoch;
* ``today``: the same preset at ``--baseline-ref`` (default 958243d, the loop before the fast one) in a
  temporary ``git worktree`` (removed afterwards), as a subprocess (``--baseline-python``, default this
  Python; ``PYTHONPATH`` = the worktree, checked to import its own code; the demo set of this checkout),
  its rate read from its final line "... after N env steps, M updates, S s". ``--recipe-flags`` do not
  reach it (``--baseline-flags`` do).

Every entry's wall time is its training loop only (building envs, networks and the tracker is not counted):
the recipe's ``summary["timing"]["wall"]`` (else ``summary["wall_seconds"]``), SB3's ``learn`` calls plus its
evaluations, today's ``S`` (printed in whole seconds: its rate carries that rounding, shown as +-).
Evaluation is counted on both sides (same work per epoch); "no eval" columns subtract it where it is
measured (SB3 always, the recipe once its summary has "timing"). For the recipe the script prints the
share of wall time in simulation, replay sampling, update math, target update, evaluation and the rest
(``summary["timing"]``; n/a until the recipe reports it).

    .venv/bin/python bench/train_throughput.py                       # 3 tasks x 2 methods x 3 entries
    .venv/bin/python bench/train_throughput.py --tasks FetchPickAndPlace-v4 --methods ours --steps 200
    .venv/bin/python bench/train_throughput.py --steps 10000 --repeats 2 --recipe-flags "--train.state-every 0"

Exits non-zero with a message if a setting cannot be matched, a run fails, or a run does not do the
env steps and updates it was given.
"""

from __future__ import annotations

import os
import platform
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import gymnasium as gym
import numpy as np
import torch
import torchrl
import tyro

from torchrl_demo.envs.fetch import register_fetch_envs

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `python bench/train_throughput.py` puts bench/ first, not the checkout
    sys.path.insert(0, str(ROOT))

import recipes.train  # noqa: E402
from demos.collect import main as collect_demos  # noqa: E402
from recipes.build import actor_kind  # noqa: E402
from recipes.presets import default_demo_path  # noqa: E402

TASKS = {"FetchPush-v4": "push", "FetchPickAndPlace-v4": "pick-and-place", "FetchStack3-v0": "stack3"}
METHODS = ("her", "ours")
ENTRIES = ("recipe", "sb3", "today")
TIMING_KEYS = ("simulation", "replay_sampling", "update_math", "target_update", "evaluation", "other")
SUMMARY_LINE = re.compile(r"after (\d+) env steps, (\d+) updates, (\d+) s")
# the targets, as ratios measured in one run
TARGETS = {("FetchPickAndPlace-v4", "ours", "today"): 3.0, ("FetchPush-v4", "her", "sb3"): 2.0}


class BenchError(RuntimeError):
    """A setting that cannot be matched, or an entry that failed or did other work than it was given."""


@dataclass
class Result:
    env_steps: int
    updates: int
    wall: float  # seconds of the training loop
    evaluation: float | None = None  # seconds of it spent evaluating, where measured
    timing: dict | None = None  # the recipe's summary["timing"]
    rounding: float = 0.0  # +- seconds in `wall` (today's loop prints whole seconds)

    @property
    def steps_per_s(self) -> float:
        return self.env_steps / self.wall

    @property
    def updates_per_s(self) -> float:
        return self.updates / self.wall

    @property
    def steps_per_s_no_eval(self) -> float | None:
        return None if self.evaluation is None else self.env_steps / (self.wall - self.evaluation)


@dataclass
class Entry:
    task: str
    method: str
    preset: str
    epochs: int
    cycles: int
    flags: list[str]  # the recipe's flags (without the preset)
    cfg: object = None  # the recipe's Config
    sb3: dict = field(default_factory=dict)  # the matched SB3 settings
    today_flags: list[str] = field(default_factory=list)  # today's loop's flags (without the preset)
    results: dict[str, list[Result]] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------- configs


def recipe_config(preset: str, flags: list[str]):
    """``recipes.train.cli([preset, *flags])``, with a flag it refuses named in a :class:`BenchError`."""
    try:
        return recipes.train.cli([preset, *flags])
    except SystemExit as err:  # tyro / cli print the reason to stderr first
        raise BenchError(f"recipes.train.cli refused `{preset} {shlex.join(flags)}` (exit {err.code}); see above") from None


def schedule(preset: str, args) -> tuple[int, int]:
    """``(epochs, cycles per epoch)`` of an entry: ``--cycles`` as given, else ``--steps`` env steps."""
    if args.cycles is not None:
        return args.epochs, args.cycles
    per_cycle = recipe_config(preset, []).env_steps_per_cycle()
    cycles = args.steps / (args.epochs * per_cycle)
    if cycles < 1 or cycles != int(cycles):
        raise BenchError(
            f"--steps {args.steps} with --epochs {args.epochs}: {preset} collects {per_cycle} env steps per cycle, so "
            f"--steps must be a multiple of {args.epochs * per_cycle} (--epochs x {per_cycle}); or pass --cycles"
        )
    return args.epochs, int(cycles)


def demo_path(task: str) -> Path:
    return ROOT / default_demo_path(task)


def ensure_demos(task: str) -> None:
    """Collects the task's default demo set (what the ``ours`` preset would do) before anything is timed."""
    path = demo_path(task)
    if not path.exists():
        print(f"{path} does not exist: collecting it (100 scripted episodes, seed 0), not timed", flush=True)
        collect_demos(["--task", task, "--episodes", "100", "--seed", "0", "--out", str(path)])


def sb3_settings(cfg, method: str) -> dict:
    """The SB3 DDPG + HER settings that match the recipe config ``cfg``; :class:`BenchError` naming every
    recipe setting SB3 cannot express (a peer with other work would make the ratio meaningless)."""
    problems = []

    def need(ok: bool, why: str) -> None:
        if not ok:
            problems.append(why)

    need(cfg.train.collect, "train.collect=False: SB3 has no offline (demo-only) training")
    actor = actor_kind(cfg.env.task, cfg.agent.actor)
    need(actor == "mlp", f"agent.actor={actor}: SB3's peer has MLP actors only")
    need(
        cfg.agent.actor_lr == cfg.agent.critic_lr,
        f"agent.actor_lr={cfg.agent.actor_lr} != agent.critic_lr={cfg.agent.critic_lr}: SB3 has one learning rate",
    )
    need(cfg.agent.weight_decay == 0, f"agent.weight_decay={cfg.agent.weight_decay}: not set on SB3's Adam here")
    need(cfg.explore.noise == "gaussian", f"explore.noise={cfg.explore.noise}: the peer uses SB3's NormalActionNoise")
    need(float(cfg.her.k).is_integer(), f"her.k={cfg.her.k}: SB3's n_sampled_goal is a whole number")
    need(cfg.her.strategy in ("future", "final", "episode"), f"her.strategy={cfg.her.strategy}")
    if problems:
        raise BenchError(f"{cfg.env.task} {method}: SB3 cannot match the recipe's work: " + "; ".join(problems))
    demo_rows = cfg.demo.batch_size if cfg.demo.path is not None else 0
    return {
        "hidden": tuple(cfg.agent.hidden),
        "batch_size": cfg.train.batch_size + demo_rows,  # ours: agent + demo rows through the networks
        "n_envs": cfg.env.num_envs,
        "train_freq": cfg.train.episodes_per_env * cfg.env.max_episode_steps,  # vec steps per rollout
        "gradient_steps": cfg.updates_per_cycle(),
        "noise_scale": cfg.explore.noise_scale,
        "gamma": cfg.agent.gamma,
        "tau": 1.0 - cfg.agent.polyak,
        "lr": cfg.agent.actor_lr,
        "k": int(cfg.her.k),
        "strategy": cfg.her.strategy,
        "buffer_size": cfg.train.buffer_size,
        "threads": cfg.train.threads,
        "eval_episodes": cfg.eval.n_test_rollouts,
        "eval_envs": cfg.eval.num_envs,
        "seed": cfg.train.seed,
    }


# ---------------------------------------------------------------------------------------------- entries


def expected_work(cfg) -> tuple[int, int]:
    cycles = cfg.train.epochs * cfg.train.cycles
    return cycles * cfg.env_steps_per_cycle(), cycles * cfg.updates_per_cycle()


def check_work(name: str, cfg, env_steps: int, updates: int) -> None:
    want = expected_work(cfg)
    if (env_steps, updates) != want:
        raise BenchError(f"{name}: did {env_steps} env steps and {updates} updates, expected {want[0]} and {want[1]}")


def run_recipe(entry: Entry) -> Result:
    cfg = recipe_config(entry.preset, entry.flags)  # a fresh config: main must not see a used one
    summary = recipes.train.main(cfg)
    torch.set_num_threads(entry.sb3["threads"])  # main set it; keep it for whatever runs next
    check_work(f"recipe {entry.preset}", cfg, summary["env_steps"], summary["updates"])
    timing = summary.get("timing")
    if timing is not None:
        missing = [k for k in (*TIMING_KEYS, "wall") if k not in timing]
        if missing:
            raise BenchError(f"recipe {entry.preset}: summary['timing'] lacks {missing} (has {sorted(timing)})")
    wall = timing["wall"] if timing is not None else summary["wall_seconds"]
    return Result(
        summary["env_steps"], summary["updates"], wall, evaluation=timing["evaluation"] if timing else None, timing=timing
    )


def build_sb3(task: str, s: dict):
    """``(model, eval_env)``: SB3 DDPG + HerReplayBuffer with settings ``s``, each checked on the built model."""
    from stable_baselines3 import DDPG  # noqa: PLC0415 (optional extra)
    from stable_baselines3.common.monitor import Monitor  # noqa: PLC0415 (optional extra)
    from stable_baselines3.common.noise import NormalActionNoise  # noqa: PLC0415 (optional extra)
    from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: PLC0415 (optional extra)
    from stable_baselines3.her import HerReplayBuffer  # noqa: PLC0415 (optional extra)

    register_fetch_envs()  # gymnasium-robotics' Fetch ids; `import envs` (via recipes) registers stacking
    torch.set_num_threads(s["threads"])
    env = DummyVecEnv([lambda: gym.make(task)] * s["n_envs"])
    eval_env = DummyVecEnv([lambda: Monitor(gym.make(task))] * s["eval_envs"])
    eval_env.seed(s["seed"] + 1000)
    space = env.action_space
    sigma = s["noise_scale"] * (space.high - space.low) / 2  # a fraction of the action half-range
    model = DDPG(
        "MultiInputPolicy",
        env,
        learning_rate=s["lr"],
        buffer_size=s["buffer_size"],
        learning_starts=0,
        batch_size=s["batch_size"],
        tau=s["tau"],
        gamma=s["gamma"],
        train_freq=(s["train_freq"], "step"),
        gradient_steps=s["gradient_steps"],
        action_noise=NormalActionNoise(np.zeros(space.shape), sigma),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": s["k"], "goal_selection_strategy": s["strategy"]},
        policy_kwargs={"net_arch": list(s["hidden"]), "activation_fn": torch.nn.ReLU, "n_critics": 1},
        seed=s["seed"],
        device="cpu",
        verbose=0,
    )
    check_sb3(model, s)
    return model, eval_env


def check_sb3(model, s: dict) -> None:
    """:class:`BenchError` if the built SB3 model does not have the settings it was given."""
    from stable_baselines3.her import HerReplayBuffer  # noqa: PLC0415 (optional extra)

    def layers(seq):
        lin = [m.out_features for m in seq if isinstance(m, torch.nn.Linear)]
        acts = {type(m).__name__ for m in seq if not isinstance(m, torch.nn.Linear)}
        return lin, acts

    act_dim = model.action_space.shape[0]
    problems = []
    actor, actor_acts = layers(model.actor.mu)
    if actor != [*s["hidden"], act_dim] or actor_acts != {"ReLU", "Tanh"}:
        problems.append(f"actor layers {actor} {sorted(actor_acts)}, expected {[*s['hidden'], act_dim]} ReLU + Tanh")
    if len(model.critic.q_networks) != 1:
        problems.append(f"{len(model.critic.q_networks)} critics, expected 1")
    critic, critic_acts = layers(model.critic.q_networks[0])
    if critic != [*s["hidden"], 1] or critic_acts != {"ReLU"}:
        problems.append(f"critic layers {critic} {sorted(critic_acts)}, expected {[*s['hidden'], 1]} ReLU")
    got = {
        "batch_size": model.batch_size,
        "gamma": model.gamma,
        "tau": model.tau,
        "gradient_steps": model.gradient_steps,
        "train_freq": (model.train_freq.frequency, model.train_freq.unit.value),
        "n_envs": model.n_envs,
        "lr": (model.actor.optimizer.param_groups[0]["lr"], model.critic.optimizer.param_groups[0]["lr"]),
        "k": getattr(model.replay_buffer, "n_sampled_goal", None),
        "strategy": getattr(getattr(model.replay_buffer, "goal_selection_strategy", None), "name", "").lower(),
        "threads": torch.get_num_threads(),
        "policy_delay": model.policy_delay,
        "target_noise_clip": model.target_noise_clip,
    }
    want = {
        "batch_size": s["batch_size"],
        "gamma": s["gamma"],
        "tau": s["tau"],
        "gradient_steps": s["gradient_steps"],
        "train_freq": (s["train_freq"], "step"),
        "n_envs": s["n_envs"],
        "lr": (s["lr"], s["lr"]),
        "k": s["k"],
        "strategy": s["strategy"],
        "threads": s["threads"],
        "policy_delay": 1,
        "target_noise_clip": 0.0,
    }
    problems += [f"{k}={got[k]!r}, expected {want[k]!r}" for k in want if got[k] != want[k]]
    if not isinstance(model.replay_buffer, HerReplayBuffer):
        problems.append(f"replay buffer {type(model.replay_buffer).__name__}, expected HerReplayBuffer")
    noise = model.action_noise
    sigma = getattr(getattr(noise, "base_noise", noise), "_sigma", None)
    space = model.action_space
    if sigma is None or not (abs(sigma - s["noise_scale"] * (space.high - space.low) / 2) < 1e-9).all():
        problems.append(f"action noise sigma {sigma}, expected {s['noise_scale']} x the action half-range")
    if problems:
        raise BenchError("SB3 did not take the matched settings: " + "; ".join(problems))


def run_sb3(entry: Entry) -> Result:
    """Per epoch: ``learn`` for an epoch of env steps, then ``evaluate_policy`` of the recipe's episodes."""
    from stable_baselines3.common.evaluation import evaluate_policy  # noqa: PLC0415 (optional extra)

    s, cfg = entry.sb3, entry.cfg
    model, eval_env = build_sb3(entry.task, s)
    per_epoch = cfg.train.cycles * cfg.env_steps_per_cycle()
    learn = evaluation = 0.0
    try:
        for _ in range(cfg.train.epochs):
            t0 = time.perf_counter()
            model.learn(per_epoch, reset_num_timesteps=False)
            t1 = time.perf_counter()
            evaluate_policy(model, eval_env, n_eval_episodes=s["eval_episodes"], deterministic=True)
            learn, evaluation = learn + t1 - t0, evaluation + time.perf_counter() - t1
    finally:
        model.env.close()
        eval_env.close()
    check_work(f"sb3 {entry.preset}", cfg, model.num_timesteps, model._n_updates)
    return Result(model.num_timesteps, model._n_updates, learn + evaluation, evaluation=evaluation)


def make_worktree(ref: str, parent: Path, python: str) -> Path:
    """A detached ``git worktree`` of ``ref`` under ``parent``, checked to be what its subprocess imports."""
    commit = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--verify", f"{ref}^{{commit}}"], capture_output=True, text=True
    )
    if commit.returncode != 0:
        raise BenchError(f"--baseline-ref {ref}: not a commit of {ROOT} ({commit.stderr.strip()})")
    path = parent / f"baseline-{ref}"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), commit.stdout.strip()],
        check=True,
        capture_output=True,
        text=True,
    )
    probe = subprocess.run(
        [python, "-c", "import recipes.train, torchrl_demo; print(recipes.train.__file__); print(torchrl_demo.__file__)"],
        cwd=path,
        env=baseline_env(path),
        capture_output=True,
        text=True,
    )
    files = probe.stdout.split()
    if probe.returncode != 0 or len(files) != 2 or not all(Path(f).resolve().is_relative_to(path.resolve()) for f in files):
        raise BenchError(f"the worktree of {ref} at {path} does not import its own code: {probe.stdout}{probe.stderr[-2000:]}")
    return path


def remove_worktree(path: Path) -> None:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], capture_output=True, text=True)
    subprocess.run(["git", "-C", str(ROOT), "worktree", "prune"], capture_output=True, text=True)


def baseline_env(worktree: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(worktree)}


def run_today(entry: Entry, worktree: Path, flags: list[str], log: Path, python: str) -> Result:
    """The preset at the baseline commit, as a user runs it (``python -m recipes.train``), in a subprocess."""
    cmd = [python, "-m", "recipes.train", entry.preset, *flags]
    with open(log, "w") as out:
        proc = subprocess.run(cmd, cwd=worktree, env=baseline_env(worktree), stdout=out, stderr=subprocess.STDOUT)
    text = log.read_text()
    lines = [m for m in SUMMARY_LINE.finditer(text)]
    if proc.returncode != 0 or not lines:
        raise BenchError(
            f"today's loop ({shlex.join(cmd)}) exited {proc.returncode} without its summary line; "
            f"its output ends:\n{text[-3000:]}"
        )
    steps, updates, seconds = (int(g) for g in lines[-1].groups())
    check_work(f"today {entry.preset}", entry.cfg, steps, updates)
    return Result(steps, updates, max(seconds, 0.5), rounding=0.5)


# ---------------------------------------------------------------------------------------------- report


def median(values):
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def fmt(x, spec: str = ".0f") -> str:
    return "n/a" if x is None else format(x, spec)


def report(entries: list[Entry], ref: str, repeats: int) -> None:
    label = {"recipe": "recipe", "sb3": "SB3 DDPG+HER", "today": f"today ({ref})"}
    per = " (median of %d rounds)" % repeats if repeats > 1 else ""
    print(f"\nTHROUGHPUT{per}: env steps/s and updates/s of the training loop (evaluation included; 'no eval' without it)")
    print(
        f"  {'task':<22}{'method':<7}{'entry':<24}{'env steps':>10}{'updates':>9}{'wall s':>9}"
        f"{'steps/s':>9}{'upd/s':>8}{'no eval':>9}   steps/s with S +- 0.5 s (today prints whole seconds)"
    )
    for e in entries:
        for kind, runs in e.results.items():
            name = label[kind] + (f" b={e.sb3['batch_size']}" if kind == "sb3" else "")
            r = runs[0]
            sps = median([x.steps_per_s for x in runs])
            err = ""
            if r.rounding:
                lo, hi = (median([x.env_steps / (x.wall + d * x.rounding) for x in runs]) for d in (1, -1))
                err = f"   {lo:.1f} - {hi:.1f}"
            print(
                f"  {e.task:<22}{e.method:<7}{name:<24}{r.env_steps:>10}{r.updates:>9}"
                f"{median([x.wall for x in runs]):>9.1f}{sps:>9.1f}{median([x.updates_per_s for x in runs]):>8.1f}"
                f"{fmt(median([x.steps_per_s_no_eval for x in runs]), '.1f'):>9}{err}"
            )
    print("\nRATIOS of env steps/s, recipe / peer (per round; median first)")
    for e in entries:
        if "recipe" not in e.results:
            continue
        for peer in ("sb3", "today"):
            if peer not in e.results:
                continue
            per_round = [a.steps_per_s / b.steps_per_s for a, b in zip(e.results["recipe"], e.results[peer])]
            target = TARGETS.get((e.task, e.method, peer))
            goal = "" if target is None else f"   target >= {target:g}x: {'met' if median(per_round) >= target else 'NOT met'}"
            rounds = "" if len(per_round) == 1 else " [" + ", ".join(f"{x:.2f}" for x in per_round) + "]"
            no_eval = [
                a.steps_per_s_no_eval / b.steps_per_s_no_eval
                for a, b in zip(e.results["recipe"], e.results[peer])
                if a.evaluation is not None and b.evaluation is not None
            ]
            no_eval = f"   no eval: {median(no_eval):.2f}x" if len(no_eval) == len(per_round) else ""
            print(f"  {e.task:<22}{e.method:<7}recipe / {label[peer]:<16}{median(per_round):6.2f}x{rounds}{goal}{no_eval}")
    print("\nRECIPE wall-time shares (summary['timing'], summed over rounds)")
    print(f"  {'task':<22}{'method':<7}" + "".join(f"{k:>16}" for k in TIMING_KEYS))
    for e in entries:
        runs = e.results.get("recipe", [])
        timed = [r.timing for r in runs if r.timing is not None]
        if len(timed) == len(runs) and timed:
            wall = sum(t["wall"] for t in timed)
            cells = [f"{100 * sum(t[k] for t in timed) / wall:15.1f}%" for k in TIMING_KEYS]
        else:
            cells = [f"{'n/a':>16}"] * len(TIMING_KEYS)
        print(f"  {e.task:<22}{e.method:<7}" + "".join(cells))
        if timed and e.results.get("sb3"):
            sb3 = e.results["sb3"]
            share = 100 * sum(r.evaluation for r in sb3) / sum(r.wall for r in sb3)
            print(f"  {'':<29}(SB3's evaluation share: {share:.1f}%)")


# ---------------------------------------------------------------------------------------------- main


def machine() -> str:
    """The CPU, its cores, the load and the versions, for the record (docs/performance.md asks for them)."""
    import stable_baselines3  # noqa: PLC0415 (optional extra)

    cpu = platform.processor() or "?"
    try:
        names = [line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return (
        f"machine: {cpu}, {os.cpu_count()} cores, load average {load}; torch {torch.__version__}, "
        f"torchrl {torchrl.__version__}, stable-baselines3 {stable_baselines3.__version__}"
    )


PROG = "python bench/train_throughput.py"
Size = tyro.conf.create_mutex_group(required=False, title="entry size (one of)")
FLAG_STRINGS = ("--recipe-flags", "--baseline-flags")  # their values are command lines: "--train.collector sync"


@dataclass
class Args:
    """The command line of ``bench/train_throughput.py``."""

    tasks: list[Literal["FetchPush-v4", "FetchPickAndPlace-v4", "FetchStack3-v0"]] = field(default_factory=lambda: list(TASKS))
    """tasks to run"""
    methods: list[Literal["her", "ours"]] = field(default_factory=lambda: list(METHODS))
    """methods to run"""
    skip: Annotated[tuple[Literal["sb3", "today"], ...], tyro.conf.arg(help_behavior_hint="(default: none)")] = ()
    """entries not to run"""
    steps: Annotated[int, Size] = 2000
    """env steps per entry (a multiple of --epochs x the env steps of a cycle: 100 on Fetch, 200 on Stack3)"""
    cycles: Annotated[int | None, Size, tyro.conf.arg(metavar="INT")] = None
    """cycles per epoch on every task, instead of --steps"""
    epochs: int = 2
    """epochs per entry (one evaluation each)"""
    threads: int = 1
    """torch threads of every entry (--train.threads)"""
    repeats: int = 1
    """rounds of all entries (the order flips each round)"""
    recipe_flags: str = ""
    """flags appended to every recipe run, one string (e.g. '--train.collector sync')"""
    baseline_ref: str = "958243d"
    """commit of 'today's loop'"""
    baseline_flags: str = ""
    """flags appended to every run of today's loop, one string"""
    baseline_python: Annotated[str, tyro.conf.arg(metavar="STR", help_behavior_hint="(default: this one)")] = sys.executable
    """the Python of today's loop; e.g. a venv with mujoco < 3.12 if this one has 4.x"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``), checked: a bad value exits with status 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    i = 0
    while i < len(argv) - 1:  # `--recipe-flags "--train.collector sync"`: tyro would read the value as a flag
        if argv[i] in FLAG_STRINGS:
            argv[i : i + 2] = [f"{argv[i]}={argv[i + 1]}"]
        i += 1
    args = tyro.cli(Args, args=argv, prog=PROG, description=__doc__, config=(tyro.conf.FlagCreatePairsOff,))
    for name in ("steps", "cycles", "epochs", "threads", "repeats"):
        value = getattr(args, name)
        if value is not None and value < 1:
            print(f"{PROG}: error: --{name} {value}: must be >= 1", file=sys.stderr)
            raise SystemExit(2)
    return args


def main(argv: list[str] | None = None) -> int:
    args = cli(argv)
    print(machine(), flush=True)
    print(
        f"torch threads {args.threads}; {args.epochs} epochs per entry; entries: "
        f"{', '.join(k for k in ENTRIES if k not in args.skip)}; {args.repeats} round(s)",
        flush=True,
    )
    failed: list[str] = []
    with tempfile.TemporaryDirectory(prefix="train_throughput_") as tmp:
        tmp = Path(tmp)
        worktree = None
        try:
            # every config and every SB3 setting first: a mismatch fails before anything runs
            entries = []
            for task in args.tasks:
                for method in args.methods:
                    preset = f"{TASKS[task]}-{method}"
                    epochs, cycles = schedule(preset, args)
                    common = [
                        "--train.epochs",
                        str(epochs),
                        "--train.cycles",
                        str(cycles),
                        "--train.threads",
                        str(args.threads),
                        "--log.no-progress",
                    ]
                    if method == "ours":
                        common += ["--demo.path", str(demo_path(task))]
                    e = Entry(
                        task,
                        method,
                        preset,
                        epochs,
                        cycles,
                        [
                            *common,
                            "--log.tracking-uri",
                            f"sqlite:///{tmp / 'recipe.db'}",
                            "--log.out-dir",
                            str(tmp / "runs"),
                            *shlex.split(args.recipe_flags),
                        ],
                    )
                    e.cfg = recipe_config(preset, e.flags)
                    given = (e.cfg.train.epochs, e.cfg.train.cycles, e.cfg.train.threads)
                    if given != (epochs, cycles, args.threads):
                        raise BenchError(
                            f"--recipe-flags {args.recipe_flags!r} change train.epochs/cycles/threads to {given}: "
                            "set them with --epochs, --steps or --cycles and --threads (every entry runs them)"
                        )
                    e.sb3 = sb3_settings(e.cfg, method)
                    e.today_flags = [
                        *common,
                        "--log.tracking-uri",
                        f"sqlite:///{tmp / 'today.db'}",
                        "--log.out-dir",
                        str(tmp / "today_runs"),
                        *shlex.split(args.baseline_flags),
                    ]
                    entries.append(e)
                    steps, updates = expected_work(e.cfg)
                    print(
                        f"  {preset}: {epochs} epochs x {cycles} cycles = {steps} env steps, {updates} updates; "
                        f"SB3 batch {e.sb3['batch_size']}",
                        flush=True,
                    )
            if "sb3" not in args.skip:  # the built models too (SB3 may refuse or drop a setting)
                for e in entries:
                    model, eval_env = build_sb3(e.task, e.sb3)
                    model.env.close()
                    eval_env.close()
            for task in sorted({e.task for e in entries if e.method == "ours"}):
                ensure_demos(task)
            if "today" not in args.skip:
                worktree = make_worktree(args.baseline_ref, tmp, args.baseline_python)
            kinds = [k for k in ENTRIES if k not in args.skip]
            for round_ in range(args.repeats):
                for e in entries:
                    for kind in kinds if round_ % 2 == 0 else kinds[::-1]:
                        print(f"[round {round_ + 1}] {kind:<6} {e.preset}", flush=True)
                        t0 = time.perf_counter()
                        try:
                            if kind == "recipe":
                                r = run_recipe(e)
                            elif kind == "sb3":
                                r = run_sb3(e)
                            else:
                                r = run_today(
                                    e, worktree, e.today_flags, tmp / f"today_{e.preset}_{round_}.log", args.baseline_python
                                )
                        except Exception as err:
                            print(f"  -> FAILED: {kind} {e.preset}", flush=True)
                            traceback.print_exc()
                            failed.append(f"{kind} {e.preset} (round {round_ + 1}): {type(err).__name__}: {err}")
                            continue
                        e.results.setdefault(kind, []).append(r)
                        print(f"  -> {r.steps_per_s:.1f} env steps/s ({time.perf_counter() - t0:.0f} s with setup)", flush=True)
            # ratios pair runs of the same round: only entries that ran every round are reported
            for e in entries:
                e.results = {k: v for k, v in e.results.items() if len(v) == args.repeats}
            report(entries, args.baseline_ref, args.repeats)
            print(f"\nload average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
        except BenchError as err:
            print(f"train_throughput: error: {err}", file=sys.stderr)
            return 2
        finally:
            if worktree is not None:
                remove_worktree(worktree)
    if failed:
        print("\ntrain_throughput: FAILED entries (not in the tables):\n  " + "\n  ".join(failed), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
