"""Every option of the recipe has an observable effect (a registry derived from the config); the
recipe's command line and presets; the recipe learns FetchReach."""

import contextlib
import dataclasses
import io
import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import mlflow
import pytest
import torch
from torchrl.envs import ParallelEnv

import recipes.train as train
from recipes.build import build
from recipes.config import Config, flatten
from recipes.presets import presets, reach_ci
from recipes.train import cli, main

pytestmark = pytest.mark.mujoco


def custom_config(tmp_path) -> Config:
    """A small FetchReach run with many fields set to a non-default value (where one is valid); the
    scenarios below change the others. Every random stream comes from ``train.seed`` (7)."""
    cfg = Config()
    cfg.env = dataclasses.replace(cfg.env, task="FetchReach-v4", num_envs=3, parallel=False, max_episode_steps=50)
    cfg.her = dataclasses.replace(cfg.her, strategy="episode", k=3.0)
    cfg.agent = dataclasses.replace(
        cfg.agent,
        hidden=(32, 16),
        gamma=0.9,
        polyak=0.8,
        target_every=2,  # 3 updates per cycle: target updates cross the cycles
        actor_lr=3e-4,
        critic_lr=2e-4,
        weight_decay=1e-5,
        action_l2=0.5,
        clip_target=False,
        norm_eps=0.02,
        norm_clip=4.0,
    )
    # annealed over the run's 2 epochs x 2 cycles x 300 env steps: 0.03 after the first epoch, 0.01 after the second
    cfg.explore = dataclasses.replace(
        cfg.explore, noise="uniform", noise_scale=0.15, random_eps=0.05, random_eps_end=0.01, anneal_steps=1200
    )
    cfg.train = dataclasses.replace(
        cfg.train,
        epochs=2,
        cycles=2,
        episodes_per_env=2,
        updates_per_step=0.01,  # 3 updates per cycle of 3 x 2 x 50 env steps
        batch_size=64,
        buffer_size=5000,
        target_success=None,
        seed=7,
        threads=1,
        state_every=2,
    )
    cfg.eval = dataclasses.replace(cfg.eval, n_test_rollouts=3, num_envs=2)
    cfg.log = dataclasses.replace(
        cfg.log,
        tracking_uri=f"sqlite:///{tmp_path}/mlflow.db",
        experiment="plumbing",
        run_name="plumbing-run",
        method="her-test",
        group="plumbing-sweep",
        out_dir=str(tmp_path / "ckpt"),
        progress=False,
        preset="reach-her",
        keep_state=False,
    )
    return cfg


def _gl_available() -> bool:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import gymnasium as gym, gymnasium_robotics; gym.register_envs(gymnasium_robotics); "
            "e = gym.make('FetchReach-v4', render_mode='rgb_array'); e.reset(); e.render()",
        ],
        env=env,
        capture_output=True,
    )
    return probe.returncode == 0


def _with(cfg: Config, **sections) -> Config:
    """``cfg`` with fields replaced, e.g. ``_with(cfg, train={"epochs": 1})``."""
    return dataclasses.replace(
        cfg, **{name: dataclasses.replace(getattr(cfg, name), **fields) for name, fields in sections.items()}
    )


# ---------------------------------------------------------------------------------------------
# Scenarios: runs (or builds) whose config sets some fields to non-default values; each field's
# effect check below reads the scenario that sets it.


@dataclass
class Result:
    cfg: Config
    c: train.Components | None = None
    """``build(cfg)``."""
    summary: dict | None = None
    """``main(cfg)``."""
    stderr: str = ""
    """What ``main(cfg)`` wrote to stderr (the progress bar)."""
    saved_epochs: list[int] = field(default_factory=list)
    """The epochs after which ``main`` wrote its resumable state."""
    threads: int | None = None
    """torch's thread count right after ``build``."""
    error: Exception | None = None
    """What ``build(cfg)`` raised."""
    extra: dict = field(default_factory=dict)

    @property
    def run(self):
        return mlflow.MlflowClient(self.cfg.log.tracking_uri).get_run(self.summary["run_id"])

    @property
    def run_dir(self) -> Path:
        return Path(self.cfg.log.out_dir) / self.summary["run_id"]

    @property
    def last(self) -> dict:
        return self.summary["history"][-1]


def run_main(cfg: Config) -> Result:
    """``main(cfg)``, recording its stderr, the epochs of its saved states and the target-update schedule
    of every update call (``extra["updates"]``: ``(num_updates, target_every, updates_before)``)."""
    saved, updates = [], []
    real_save, real_update = train.save_training_state, train.update

    def recording(*args, **kwargs):
        saved.append(kwargs["extra"]["epoch"])
        return real_save(*args, **kwargs)

    def recording_update(loss, optim, buffer, num_updates, **kwargs):
        updates.append((num_updates, kwargs.get("target_every"), kwargs.get("updates_before")))
        return real_update(loss, optim, buffer, num_updates, **kwargs)

    err = _Terminal()  # the progress bar draws only on a terminal
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stderr(err):
        mp.setattr(train, "save_training_state", recording)
        mp.setattr(train, "update", recording_update)
        summary = main(cfg)
    return Result(cfg, summary=summary, stderr=err.getvalue(), saved_epochs=saved, extra={"updates": updates})


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _shutdown(c) -> None:
    if c is not None and c.collector is not None:
        c.collector.shutdown()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One directory (and MLflow store) for the module's scenarios: the store is made once."""
    return tmp_path_factory.mktemp("recipe")


@pytest.fixture(scope="module")
def built(store):
    threads = torch.get_num_threads()
    cfg = custom_config(store)
    c = build(cfg)
    yield Result(cfg, c=c, threads=torch.get_num_threads())
    _shutdown(c)
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def ran(store):
    return run_main(custom_config(store))


@pytest.fixture(scope="module")
def demo_set(store):
    from demos.collect import collect
    from demos.scripted import DEFAULT_QUALITY
    from torchrl_demo.data.demos import save_demo_set

    demos, _, _ = collect("FetchReach-v4", 2, quality=DEFAULT_QUALITY["FetchReach-v4"], seed=0, progress=False)
    save_demo_set(store / "demo_set", demos, task="FetchReach-v4", generator={"name": "test"}, seed=0)
    return store / "demo_set"


@pytest.fixture(scope="module")
def demo(store, demo_set):
    cfg = _with(
        custom_config(store),
        demo={"path": str(demo_set), "batch_size": 16},
        agent={"lambda_rl": 0.01, "lambda_bc": 0.5, "q_filter": False},
        train={"target_success": 0.0},  # stops after the first of its 2 epochs
    )
    c = build(cfg)
    _shutdown(c)
    r = run_main(cfg)
    r.c = c
    return r


def _base_flags(store) -> list[str]:
    return [
        "--log.tracking-uri",
        f"sqlite:///{store}/mlflow.db",
        "--log.out-dir",
        str(store / "runs"),
        "--log.no-progress",
        "--eval.n-test-rollouts",
        "2",
        "--eval.num-envs",
        "2",
        "--train.threads",
        "1",
    ]


@pytest.fixture(scope="module")
def offline(store):
    """The bc preset, offline, with its default demo set made on first use (in ``store``)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(store)  # default_demo_path is relative: demos/data/reach_100
        cfg = cli(
            ["reach-bc", *_base_flags(store), "--train.epochs", "2", "--train.cycles", "2", "--train.updates-per-step", "0.05"]
        )
        c = build(cfg)  # collects the missing default demo set
        r = run_main(cfg)
    r.c = c
    r.extra["demo_dir"] = store / cfg.demo.path
    return r


@pytest.fixture(scope="module")
def bc_her(store, offline):
    best = offline.run_dir / "best.pt"
    cfg = cli(["reach-bc-her", *_base_flags(store), "--agent.init-actor", str(best), "--env.num-envs", "1"])
    c = build(cfg)
    _shutdown(c)
    r = Result(cfg, c=c)
    r.extra["best"] = best
    return r


@pytest.fixture(scope="module")
def resumed(store):
    """A 1-epoch run, then resumed (with the default progress bar) for a second epoch."""
    cfg = _with(
        custom_config(store),
        env={"num_envs": 1},
        train={"epochs": 1, "cycles": 1, "episodes_per_env": 1, "state_every": 1, "updates_per_step": 0.1},
        log={"keep_state": True},
    )
    first = run_main(cfg)
    r = run_main(_with(cfg, train={"epochs": 2}, log={"resume": first.summary["run_id"], "progress": True}))
    r.extra["first"] = first
    return r


@pytest.fixture(scope="module")
def parallel(store):
    cfg = _with(custom_config(store), env={"parallel": True, "num_envs": 2})
    c = build(cfg)
    yield Result(cfg, c=c)
    _shutdown(c)


@pytest.fixture(scope="module")
def video(store):
    if not _gl_available():
        pytest.skip("no headless OpenGL for the evaluation video")
    cfg = _with(
        custom_config(store),
        env={"num_envs": 1},
        train={"cycles": 1, "episodes_per_env": 1, "updates_per_step": 0.1},
        log={"video_every": 2},
    )  # epochs 1 and 2 of 2: a video after the 2nd only
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
        return run_main(cfg)


@pytest.fixture(scope="module")
def fast(store):
    """The fast loop: episodes collected by a worker process (async), bfloat16 matrix products."""
    cfg = _with(custom_config(store), train={"collector": "async", "precision": "bfloat16"})
    c = build(cfg)
    r = run_main(cfg)
    r.c = c
    yield r
    _shutdown(c)


@pytest.fixture(scope="module")
def bf16(store):
    """custom_config with bfloat16 matrix products only (same collector as ``ran``)."""
    return run_main(_with(custom_config(store), train={"precision": "bfloat16"}))


@pytest.fixture(scope="module")
def gpu(store):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    cfg = _with(custom_config(store), train={"device": "cuda"})
    c = build(cfg)
    r = run_main(cfg)
    r.c = c
    yield r
    _shutdown(c)


@pytest.fixture(scope="module")
def ray_cluster(store):
    """A ray build against a cluster address, stopped where TorchRL's RayCollector would connect: what the
    recipe hands it (no Ray is started; tests/recipes/test_ray.py runs the real thing)."""
    import torchrl_demo.collectors.ray as rc

    seen = {}

    class Stop(Exception):
        pass

    def recorder(*args, **kwargs):
        seen.update(kwargs, create_env_fn=args[0] if args else kwargs.get("create_env_fn"))
        raise Stop

    cfg = _with(custom_config(store), train={"collector": "ray"}, ray={"workers": 3, "address": "10.1.2.3:6379"})
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rc, "RayCollector", recorder)
        with pytest.raises(Stop):
            build(cfg)
    r = Result(cfg)
    r.extra.update(seen)
    return r


@pytest.fixture(scope="module")
def stacking(store):
    """A 2-block stacking build: the step reward, the attention actor, resets to demonstration states."""
    from tests.recipes.test_stacking import random_stack2_demos

    random_stack2_demos(store / "stack2_demos", 2)
    cfg = _with(
        custom_config(store),
        env={"task": "FetchStack2-v0", "reward": "step", "num_envs": 2},
        agent={"actor": "attention", "clip_target": True, "attention_query_hidden": (16,), "attention_hidden": (24, 8)},
        demo={"path": str(store / "stack2_demos"), "reset_prob": 0.5},
        train={"episodes_per_env": 1, "updates_per_step": 0.03},
    )
    c = build(cfg)
    yield Result(cfg, c=c)
    _shutdown(c)


@pytest.fixture(scope="module")
def critic(store):
    """custom_config with the critic options against over-estimation, and the dependencies' notices kept."""
    import logging

    cfg = _with(
        custom_config(store),
        agent={
            "critics": 2,
            "critic_layer_norm": True,
            "q_filter_margin": 0.1,
            "q_filter_return": True,
            "critic_weight_decay": 2e-5,
        },
        log={"verbose": True},
    )
    with pytest.MonkeyPatch.context() as mp:
        for name in ("TORCHRL_DEMO_VERBOSE", "RL_LOGGING_LEVEL", "MLFLOW_LOGGING_LEVEL"):
            mp.setenv(name, os.environ.get(name, ""))  # restored after the build
        levels = {n: logging.getLogger(n).level for n in ("torchrl", "mlflow")}
        c = build(cfg)
        r = Result(cfg, c=c)
        r.extra.update(env=dict(os.environ), levels={n: logging.getLogger(n).level for n in levels})
        for n, level in levels.items():
            logging.getLogger(n).setLevel(level)
    yield r
    _shutdown(c)


@pytest.fixture(scope="module")
def curriculum(store):
    """The stacking build with a reverse curriculum over its first demonstration."""
    from tests.recipes.test_stacking import random_stack2_demos

    random_stack2_demos(store / "stack2_demos_c", 2)
    cfg = _with(
        custom_config(store),
        env={"task": "FetchStack2-v0", "num_envs": 2},
        demo={
            "path": str(store / "stack2_demos_c"),
            "reset_prob": 0.5,
            "curriculum": "reverse",
            "curriculum_demos": 1,
            "curriculum_step": 7,
            "curriculum_window": 2,
            "curriculum_threshold": 0.5,
        },
        train={"episodes_per_env": 1, "updates_per_step": 0.03},
    )
    c = build(cfg)
    yield Result(cfg, c=c)
    _shutdown(c)


def _check_curriculum(r: Result, get) -> bool:
    schedule = r.c.env.transform.curriculum
    return (
        schedule == r.c.curriculum
        and schedule.num_demos == r.cfg.demo.curriculum_demos == 1
        and schedule.step_size == r.cfg.demo.curriculum_step
        and schedule.window == r.cfg.demo.curriculum_window
        and schedule.threshold == r.cfg.demo.curriculum_threshold
        and schedule.start.tolist() == [50 - 7]
        and get("stacking").c.env.transform.curriculum is None
        and get("stacking").c.curriculum is None
    )


@pytest.fixture(scope="module")
def wrong_length(store):
    cfg = _with(custom_config(store), env={"max_episode_steps": 40}, train={"updates_per_step": 0.025})
    with pytest.raises(ValueError) as err:
        build(cfg)
    return Result(cfg, error=err.value)


# ---------------------------------------------------------------------------------------------
# The effect of every config field: (scenario, check(result, get)) with ``get(name)`` giving
# another scenario's result. test_every_field_has_an_effect_check asserts this covers
# flatten(Config()); test_field_has_its_effect asserts that the scenario sets the field to a
# non-default value and that the check holds. A new config field without a check fails.


def _linear_widths(net) -> list[int]:
    return [m.out_features for m in net if isinstance(m, torch.nn.Linear)]


def _first_goals(cfg: Config) -> torch.Tensor:
    c = build(cfg)
    goals = c.env.reset()["desired_goal"]
    _shutdown(c)
    return goals


def _check_seed(r: Result, get) -> bool:
    # the same seed gives the same first goals; the default seed other ones
    goals, again = _first_goals(r.cfg), _first_goals(r.cfg)
    other = _first_goals(_with(r.cfg, train={"seed": Config().train.seed}))
    return torch.equal(goals, again) and not torch.equal(goals, other)


def _check_demo_path(r: Result, get) -> bool:
    run = r.run
    artifacts = [a.path for a in mlflow.MlflowClient(r.cfg.log.tracking_uri).list_artifacts(run.info.run_id, "demos")]
    return (
        len(r.c.demos) == 100  # 2 episodes of 50 steps
        and int(r.c.loss.actor.obs_norm.count) == 100  # the demos fed the normaliser
        and run.data.tags["demo_set"] == r.cfg.demo.path
        and run.data.tags["demo_episodes"] == "2"
        and artifacts == ["demos/metadata.json"]
    )


def _check_state_every(r: Result, get) -> bool:
    # every k epochs and at the last one; the default, 1, writes one after every epoch
    k, epochs = r.cfg.train.state_every, r.cfg.train.epochs
    expected = [e for e in range(1, epochs + 1) if e % k == 0 or e == epochs]
    return r.saved_epochs == expected and expected != list(range(1, epochs + 1))


def _check_resume(r: Result, get) -> bool:
    first = r.extra["first"]
    steps = [
        m.step
        for m in mlflow.MlflowClient(r.cfg.log.tracking_uri).get_metric_history(first.summary["run_id"], "eval/success_rate")
    ]
    per_epoch = first.summary["env_steps"]
    return (
        r.summary["run_id"] == first.summary["run_id"]
        and r.summary["epochs"] == 1
        and r.summary["history"][0]["train/epoch"] == 2
        and r.summary["env_steps"] == 2 * per_epoch
        and r.summary["updates"] == 2 * first.summary["updates"]
        # target updates keep counting the run's gradient steps
        and r.extra["updates"] == [(first.summary["updates"], r.cfg.agent.target_every, first.summary["updates"])]
        and steps == [0, per_epoch, 2 * per_epoch]
        # the annealed exploration continues from the env steps done before (fresh, it would be back at 1 epoch's)
        and r.last["train/random_eps"] == pytest.approx(0.05 - 0.04 * 2 * per_epoch / 1200)
    )


def _check_video(r: Result, get) -> bool:
    gifs = sorted(p.name for p in (r.run_dir / "videos").glob("*.gif"))
    artifacts = [a.path for a in mlflow.MlflowClient(r.cfg.log.tracking_uri).list_artifacts(r.summary["run_id"], "videos")]
    no_videos = not (get("ran").run_dir / "videos").exists()  # the default, 0: none
    return gifs == ["epoch_0002.gif"] and artifacts == ["videos/epoch_0002.gif"] and no_videos


def _check_init_actor(r: Result, get) -> bool:
    saved = torch.load(r.extra["best"], weights_only=True)["loss"]
    actor = r.c.loss.actor.state_dict()
    same = all(torch.equal(p, saved[f"actor.{name}"]) for name, p in actor.items())
    targets = all(torch.equal(p, tp) for p, tp in zip(r.c.loss.actor.net.parameters(), r.c.loss.target_actor.net.parameters()))
    return same and targets and r.cfg.agent.init_actor == str(r.extra["best"])


_BAR = re.compile(r"epoch: +\d+%")

EFFECTS: dict[str, tuple[str, Callable[[Result, Callable[[str], Result]], bool]]] = {
    "env.task": ("built", lambda r, get: r.c.env.task == r.c.eval_env.task == r.cfg.env.task),
    # the step variant of the stacking task, its reward range (-1, N-1) setting the target clip
    "env.reward": (
        "stacking",
        lambda r, get: (
            r.c.env.task == r.c.eval_env.task == "FetchStack2Step-v0"
            and r.c.sampler.reward_fn.reward_range == (-1.0, 1.0)
            and r.c.loss.target_range == pytest.approx((-1 / (1 - r.cfg.agent.gamma), 1 / (1 - r.cfg.agent.gamma)))
        ),
    ),
    "env.num_envs": ("built", lambda r, get: r.c.env.batch_size == torch.Size([r.cfg.env.num_envs])),
    "env.parallel": (
        "parallel",
        lambda r, get: isinstance(r.c.env, ParallelEnv) and r.c.env.batch_size == torch.Size([r.cfg.env.num_envs]),
    ),
    "env.max_episode_steps": ("wrong_length", lambda r, get: "--env.max-episode-steps 50" in str(r.error)),
    "her.strategy": ("built", lambda r, get: r.c.sampler.strategy == r.cfg.her.strategy),
    "her.k": ("built", lambda r, get: r.c.sampler.k == r.cfg.her.k),
    "agent.hidden": (
        "built",
        lambda r, get: (
            _linear_widths(r.c.loss.actor.net) == [*r.cfg.agent.hidden, 4]
            and _linear_widths(r.c.loss.critic.net) == [*r.cfg.agent.hidden, 1]
        ),
    ),
    "agent.gamma": ("built", lambda r, get: r.c.loss.gamma == r.cfg.agent.gamma),
    "agent.polyak": ("built", lambda r, get: r.c.loss.polyak == r.cfg.agent.polyak),
    # every cycle's update counts its target updates from the run's gradient steps so far (torchrl_demo.trainers.update)
    "agent.target_every": (
        "ran",
        lambda r, get: (
            r.extra["updates"] == [(3, r.cfg.agent.target_every, 3 * i) for i in range(4)] and r.cfg.agent.target_every != 40
        ),
    ),
    "agent.actor_lr": ("built", lambda r, get: r.c.optim.actor.param_groups[0]["lr"] == r.cfg.agent.actor_lr),
    "agent.critic_lr": ("built", lambda r, get: r.c.optim.critic.param_groups[0]["lr"] == r.cfg.agent.critic_lr),
    "agent.weight_decay": (
        "built",
        lambda r, get: all(
            o.param_groups[0]["weight_decay"] == r.cfg.agent.weight_decay for o in (r.c.optim.actor, r.c.optim.critic)
        ),
    ),
    # the critic's own, beside the actor's agent.weight_decay
    "agent.critic_weight_decay": (
        "critic",
        lambda r, get: (
            r.c.optim.critic.param_groups[0]["weight_decay"]
            == r.cfg.agent.critic_weight_decay
            != r.c.optim.actor.param_groups[0]["weight_decay"]
        ),
    ),
    "agent.critics": (
        "critic",
        lambda r, get: (
            type(r.c.loss.critic.net).__name__ == "QEnsemble"
            and len(r.c.loss.critic.net.nets) == r.cfg.agent.critics
            and len(r.c.loss.target_critic.net.nets) == r.cfg.agent.critics
        ),
    ),
    "agent.critic_layer_norm": (
        "critic",
        lambda r, get: (
            all(any(isinstance(m, torch.nn.LayerNorm) for m in net) for net in r.c.loss.critic.net.nets)
            and not any(isinstance(m, torch.nn.LayerNorm) for m in r.c.loss.actor.net.modules())
        ),
    ),
    "agent.q_filter_margin": ("critic", lambda r, get: r.c.loss.q_filter_margin == r.cfg.agent.q_filter_margin),
    # the filter reads the rows' returns, which the HER sampler computes with the loss's discount
    "agent.q_filter_return": (
        "critic",
        lambda r, get: (
            r.c.loss.q_filter_return and r.c.sampler.return_gamma == r.cfg.agent.gamma and not get("built").c.loss.q_filter_return
        ),
    ),
    "agent.action_l2": ("built", lambda r, get: r.c.loss.action_l2 == r.cfg.agent.action_l2),
    # on (the default) the clip follows the task reward's range: [-1/(1-gamma), 0] on Fetch
    "agent.clip_target": (
        "built",
        lambda r, get: (
            r.c.loss.target_range is None
            and not r.cfg.agent.clip_target
            and get("bc_her").c.loss.target_range == pytest.approx((-1 / (1 - 0.98), 0.0))
        ),
    ),
    "agent.norm_eps": ("built", lambda r, get: r.c.loss.actor.obs_norm.eps == r.cfg.agent.norm_eps),
    "agent.norm_clip": ("built", lambda r, get: r.c.loss.actor.goal_norm.clip == r.cfg.agent.norm_clip),
    "agent.lambda_rl": ("demo", lambda r, get: r.c.loss.lambda_rl == r.cfg.agent.lambda_rl),
    "agent.lambda_bc": ("demo", lambda r, get: r.c.loss.lambda_bc == r.cfg.agent.lambda_bc and "loss/bc" in r.last),
    # without the filter every demo row is cloned
    "agent.q_filter": ("demo", lambda r, get: r.c.loss.q_filter == r.cfg.agent.q_filter and r.last["train/bc_accept"] == 1.0),
    "agent.bc_reduction": ("offline", lambda r, get: r.c.loss.bc_reduction == r.cfg.agent.bc_reduction),
    "agent.init_actor": ("bc_her", _check_init_actor),
    "agent.actor": (
        "stacking",
        lambda r, get: (
            type(r.c.loss.actor.net).__name__ == "BlockAttentionNet"
            and r.c.loss.actor.net.n_blocks == 2
            and type(r.c.loss.target_actor.net).__name__ == "BlockAttentionNet"
        ),
    ),
    "agent.attention_query_hidden": (
        "stacking",
        lambda r, get: (
            _linear_widths(r.c.loss.actor.net.query) == [*r.cfg.agent.attention_query_hidden, 1]
            and _linear_widths(r.c.loss.target_actor.net.query) == [*r.cfg.agent.attention_query_hidden, 1]
        ),
    ),
    "agent.attention_hidden": (
        "stacking",
        lambda r, get: (
            _linear_widths(r.c.loss.actor.net.policy) == [*r.cfg.agent.attention_hidden, 4]
            # the critic stays an mlp of agent.hidden
            and _linear_widths(r.c.loss.critic.net) == [*r.cfg.agent.hidden, 1]
        ),
    ),
    "explore.noise": ("built", lambda r, get: r.c.explore_policy.module[1].noise == r.cfg.explore.noise),
    "explore.noise_scale": ("built", lambda r, get: r.c.explore_policy.module[1].noise_scale == r.cfg.explore.noise_scale),
    "explore.random_eps": ("built", lambda r, get: r.c.explore_policy.module[1].random_eps == r.cfg.explore.random_eps),
    "explore.random_eps_end": ("ran", lambda r, get: r.last["train/random_eps"] == pytest.approx(r.cfg.explore.random_eps_end)),
    "explore.anneal_steps": (
        "ran",
        lambda r, get: [h["train/random_eps"] for h in r.summary["history"]] == pytest.approx([0.03, 0.01]),
    ),
    "demo.path": ("demo", _check_demo_path),
    # on the training env only: evaluation episodes start from the env's own resets
    "demo.reset_prob": (
        "stacking",
        lambda r, get: (
            type(r.c.env.transform).__name__ == "DemoStateReset"
            and r.c.env.transform.p == r.cfg.demo.reset_prob
            and type(r.c.eval_env).__name__ == "FetchEnv"
        ),
    ),
    "demo.curriculum": ("curriculum", _check_curriculum),
    "demo.curriculum_demos": ("curriculum", _check_curriculum),
    "demo.curriculum_step": ("curriculum", _check_curriculum),
    "demo.curriculum_window": ("curriculum", _check_curriculum),
    "demo.curriculum_threshold": ("curriculum", _check_curriculum),
    "demo.batch_size": ("demo", lambda r, get: r.c.demos._batch_size == r.last["train/demo_rows"] == r.cfg.demo.batch_size),
    "demo.collect_missing": (
        "offline",
        lambda r, get: json.loads((r.extra["demo_dir"] / "metadata.json").read_text())["num_episodes"] == 100,
    ),
    "train.epochs": (
        "ran",
        lambda r, get: [h["train/epoch"] for h in r.summary["history"]] == [1, 2] == list(range(1, r.cfg.train.epochs + 1)),
    ),
    "train.cycles": (
        "ran",
        lambda r, get: (
            r.summary["env_steps"]
            == r.cfg.train.epochs
            * r.cfg.train.cycles
            * (r.cfg.env.num_envs * r.cfg.train.episodes_per_env * r.cfg.env.max_episode_steps)
        ),
    ),
    "train.episodes_per_env": (
        "built",
        lambda r, get: (
            r.c.collector.requested_frames_per_batch == r.cfg.env.num_envs * r.cfg.train.episodes_per_env * 50
            and r.c.collector.total_frames == r.c.collector.requested_frames_per_batch * r.cfg.train.cycles * r.cfg.train.epochs
        ),
    ),
    # updates = ratio x env steps (here 3 per cycle, 12 in all)
    "train.updates_per_step": (
        "ran",
        lambda r, get: r.summary["updates"] == round(r.cfg.train.updates_per_step * r.summary["env_steps"]) == 12,
    ),
    "train.batch_size": ("built", lambda r, get: r.c.buffer._batch_size == r.cfg.train.batch_size),
    "train.buffer_size": ("built", lambda r, get: r.c.buffer.storage.max_size == r.cfg.train.buffer_size),
    "train.target_success": ("demo", lambda r, get: r.summary["epochs"] == 1 < r.cfg.train.epochs),
    # offline: no env steps, no collector, metrics against the update count
    "train.collect": (
        "offline",
        lambda r, get: (
            r.c.collector is None
            and r.summary["env_steps"] == 0
            and [
                m.step
                for m in mlflow.MlflowClient(r.cfg.log.tracking_uri).get_metric_history(r.summary["run_id"], "eval/success_rate")
            ]
            == [0, 10, 20]
            and "train/success_rate" not in r.last
            and "loss/value" not in r.last
        ),
    ),
    "train.seed": ("built", _check_seed),
    # a worker process collects, and the run is the one its config describes
    "train.collector": (
        "fast",
        lambda r, get: (
            type(r.c.collector).__name__ == "MultiAsyncCollector"
            and r.summary["env_steps"] == get("ran").summary["env_steps"]
            and r.summary["updates"] == get("ran").summary["updates"]
        ),
    ),
    "train.device": (
        "gpu",
        lambda r, get: (
            all(p.device.type == "cuda" for p in r.c.loss.parameters())
            and r.c.buffer.storage.device == torch.device("cpu")
            and r.summary["env_steps"] > 0
        ),
    ),
    # same run as ``ran`` but for the matrix products' precision: close, not equal
    "train.precision": (
        "bf16",
        lambda r, get: (
            r.last["loss/value"] != get("ran").last["loss/value"]
            and r.last["train/q_value"] == pytest.approx(get("ran").last["train/q_value"], rel=0.2, abs=0.05)
        ),
    ),
    "ray.workers": (
        "ray_cluster",
        lambda r, get: (
            len(r.extra["create_env_fn"]) == 3
            and r.extra["frames_per_batch"] == 3 * r.cfg.env.num_envs * r.cfg.train.episodes_per_env * 50
        ),
    ),
    "ray.address": ("ray_cluster", lambda r, get: r.extra["ray_init_config"]["address"] == "10.1.2.3:6379"),
    "train.threads": ("built", lambda r, get: r.threads == r.cfg.train.threads),
    "train.state_every": ("ran", _check_state_every),
    "eval.n_test_rollouts": ("ran", lambda r, get: r.last["eval/episodes"] == r.cfg.eval.n_test_rollouts),
    "eval.num_envs": ("built", lambda r, get: r.c.eval_env.batch_size == torch.Size([r.cfg.eval.num_envs])),
    # the run is found in that store
    "log.tracking_uri": (
        "ran",
        lambda r, get: r.summary["tracking_uri"] == r.cfg.log.tracking_uri and r.run.info.run_id == r.summary["run_id"],
    ),
    "log.experiment": (
        "ran",
        lambda r, get: (
            mlflow.MlflowClient(r.cfg.log.tracking_uri).get_experiment(r.run.info.experiment_id).name == r.cfg.log.experiment
        ),
    ),
    "log.run_name": ("ran", lambda r, get: r.run.info.run_name == r.cfg.log.run_name),
    "log.method": ("ran", lambda r, get: r.run.data.tags["method"] == r.cfg.log.method),
    # the preset tag, and the variant the report groups by: the preset and the flags that differ from it
    "log.preset": (
        "ran",
        lambda r, get: (
            r.run.data.tags["preset"] == r.cfg.log.preset
            and r.run.data.tags["variant"].startswith("reach-her --agent.action-l2 0.5 ")
        ),
    ),
    "log.verbose": (
        "critic",
        lambda r, get: r.extra["env"]["RL_LOGGING_LEVEL"] == "INFO" and r.extra["levels"] == {"torchrl": 20, "mlflow": 20},
    ),
    "log.group": ("ran", lambda r, get: r.run.data.tags["group"] == r.cfg.log.group),
    "log.out_dir": ("ran", lambda r, get: (Path(r.cfg.log.out_dir) / r.summary["run_id"] / "checkpoint.pt").exists()),
    # no bar; the default draws one (the resumed scenario keeps it)
    "log.progress": (
        "ran",
        lambda r, get: (
            not _BAR.search(r.stderr) and get("resumed").cfg.log.progress and _BAR.search(get("resumed").stderr) is not None
        ),
    ),
    "log.video_every": ("video", _check_video),
    # a finished run without its state; the default keeps it for a later --log.resume
    "log.keep_state": (
        "ran",
        lambda r, get: (
            not (r.run_dir / "state").exists()
            and (r.run_dir / "best.pt").exists()
            and (get("resumed").run_dir / "state").exists()
        ),
    ),
    "log.resume": ("resumed", _check_resume),
}


def test_every_field_has_an_effect_check():
    assert sorted(EFFECTS) == sorted(flatten(Config()))


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_field_has_its_effect(name, request):
    scenario, check = EFFECTS[name]
    r = request.getfixturevalue(scenario)
    default = flatten(Config())[name]
    assert flatten(r.cfg)[name] != default, f"scenario {scenario!r} leaves {name} at its default {default!r}"
    assert check(r, request.getfixturevalue), f"{name}={flatten(r.cfg)[name]!r} in scenario {scenario!r}"


def test_a_run_logs_its_config_metrics_and_artifacts(ran):
    run, run_id = ran.run, ran.summary["run_id"]
    assert run.data.tags["task"] == "FetchReach-v4" and run.data.tags["seed"] == "7"
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", run.data.tags["git_commit"])
    assert run.data.params == {k: str(v) for k, v in flatten(ran.cfg).items()}
    for key in (
        "eval/success_rate",
        "train/success_rate",
        "loss/actor",
        "loss/value",
        "train/q_value",
        "train/env_steps",
        "train/updates",
        "time/steps_per_second",
    ):
        assert key in run.data.metrics, key
    client = mlflow.MlflowClient(ran.cfg.log.tracking_uri)
    artifacts = [a.path for a in client.list_artifacts(run_id, "checkpoints")]
    assert "checkpoints/checkpoint.pt" in artifacts and "checkpoints/best.pt" in artifacts
    assert client.list_artifacts(run_id, "plots") == []  # the curve is MLflow's own chart
    # the starting policy's evaluation and every epoch, also locally
    assert len((ran.run_dir / "metrics.jsonl").read_text().splitlines()) == 1 + ran.cfg.train.epochs


def test_updates_per_cycle_follow_the_env_steps(store):
    """The update-to-data ratio is the option: twice the envs (or episodes per env) collect twice the
    env steps per cycle and make twice the updates; the default is baselines' 40 per 100 env steps."""
    base = _with(
        custom_config(store),
        env={"num_envs": 1},
        train={"epochs": 1, "cycles": 1, "episodes_per_env": 1, "updates_per_step": Config().train.updates_per_step},
        eval={"n_test_rollouts": 1, "num_envs": 1},
    )
    runs = [main(_with(base, env={"num_envs": n})) for n in (1, 2)]
    assert [s["env_steps"] for s in runs] == [50, 100] and [s["updates"] for s in runs] == [20, 40]
    assert _with(base, env={"num_envs": 2}).updates_per_cycle() == 40 == 2 * base.updates_per_cycle()
    assert _with(base, train={"episodes_per_env": 3}).updates_per_cycle() == 60


def test_target_clipping_follows_the_task_reward_range(store, monkeypatch):
    # a reward in {0, 1} (stacking's success reward) clips to [0, 1/(1-gamma)], not Fetch's [-1/(1-gamma), 0]
    from torchrl_demo.envs import SparseGoalReward

    class Success(SparseGoalReward):
        reward_range = (0.0, 1.0)

    import recipes.build

    monkeypatch.setattr(recipes.build, "fetch_reward_fn", lambda task: Success())
    c = build(_with(custom_config(store), agent={"clip_target": True}))
    _shutdown(c)
    assert c.loss.target_range == pytest.approx((0.0, 1 / (1 - 0.9))) and isinstance(c.sampler.reward_fn, Success)


def test_method_presets_differ_only_where_the_paper_says():
    from recipes.presets import METHODS

    ours = flatten(cli(["pick-and-place-ours"]))
    assert ours["demo.path"] == "demos/data/pick_and_place_100" and ours["demo.collect_missing"]
    # lambda_bc None: the loss weighs BC by 1/N_D of each batch, which follows --demo.batch-size
    assert (ours["agent.lambda_rl"], ours["agent.lambda_bc"], ours["agent.q_filter"]) == (1e-3, None, True)
    # the paper's Training Details: uniform +-10 % noise, random actions with p = 0.1; its L2 5e-3 only in
    # ours-paper (measured to stop learning at the ours presets' budget: docs/results.md)
    assert (ours["explore.noise"], ours["explore.noise_scale"], ours["explore.random_eps"]) == ("uniform", 0.1, 0.1)
    assert ours["agent.weight_decay"] == 0.0 and flatten(cli(["pick-and-place-ours-paper"]))["agent.weight_decay"] == 5e-3
    her = flatten(cli(["pick-and-place-her"]))
    expected = {
        "no-bc": {"agent.lambda_rl": 1.0, "agent.lambda_bc": 0.0, "log.method": "no_bc"},
        "no-qfilter": {"agent.q_filter": False, "log.method": "no_qfilter"},
        "no-her": {"her.k": 0.0, "log.method": "no_her"},
        "ours-resets": {"demo.reset_prob": 0.5, "log.method": "ours_resets"},
        "ours-reverse": {
            "demo.reset_prob": 0.5,
            "demo.curriculum": "reverse",
            "demo.curriculum_demos": 20,
            "log.method": "ours_reverse",
        },
        "ours-twin": {"agent.critics": 2, "log.method": "ours_twin"},
        "ours-resets-twin": {"demo.reset_prob": 0.5, "agent.critics": 2, "log.method": "ours_resets_twin"},
        "ours-baselines": {
            "explore.noise": "gaussian",
            "explore.noise_scale": 0.2,
            "explore.random_eps": 0.3,
            "log.method": "ours_baselines",
        },
        "bc": {
            "her.k": 0.0,
            "agent.lambda_rl": 0.0,
            "agent.lambda_bc": 1.0,
            "agent.q_filter": False,
            "agent.bc_reduction": "mean",
            "train.collect": False,
            "train.epochs": 20,
            "train.cycles": 10,
            "log.method": "bc",
        },
    }
    for name, changes in expected.items():
        cfg = flatten(cli([f"pick-and-place-{name}"]))
        assert cfg["log.preset"] == f"pick-and-place-{name}"  # the CLI records which preset it started from
        assert {k: v for k, v in cfg.items() if ours[k] != v and k != "log.preset"} == changes, name
    # bc-her needs a checkpoint that exists (any file: only build() reads it)
    bc_her = flatten(cli(["pick-and-place-bc-her", "--agent.init-actor", __file__]))
    assert {k: v for k, v in bc_her.items() if her[k] != v and k != "log.preset"} == {
        "log.method": "bc_her",
        "agent.init_actor": __file__,
    }
    paper = flatten(cli(["pick-and-place-ours-paper"]))
    assert paper["train.batch_size"] == 1024 and paper["agent.hidden"] == ours["agent.hidden"]
    assert paper["agent.lambda_bc"] is None
    assert set(METHODS) == {
        "her",
        "ours",
        "bc",
        "bc-her",
        "no-bc",
        "no-qfilter",
        "no-her",
        "paper",
        "ours-paper",
        "ours-resets",
        "ours-baselines",
        "ours-reverse",
        "ours-twin",
        "ours-resets-twin",
    }
    # ours-baselines explores as her does
    base = flatten(cli(["pick-and-place-ours-baselines"]))
    assert all(base[f"explore.{k}"] == her[f"explore.{k}"] for k in ("noise", "noise_scale", "random_eps"))
    # each description gives the paper's name of the method
    assert all("paper" in d or "ablation" in d for name, (d, _) in presets().items() if name != "reach-ci")


def test_the_recipe_flushes_subnormals(store):
    """L2 5e-3 drives unused weights into the subnormal range, where CPU matrix products are ~30x slower
    (docs/performance.md): the recipe's process computes with them flushed to zero."""
    torch.set_flush_denormal(False)
    try:
        assert (torch.tensor([1e-39]) * 0.5).item() != 0.0
        c = build(custom_config(store))
        _shutdown(c)
        assert (torch.tensor([1e-39]) * 0.5).item() == 0.0
    finally:
        torch.set_flush_denormal(False)


def test_precision_auto_follows_the_hardware(monkeypatch):
    from recipes.build import resolve_precision

    assert cli(["push-her"]).train.precision == "auto" and cli(["push-ours-paper"]).train.precision == "auto"
    monkeypatch.setattr(torch._C._cpu, "_get_cpu_capability", lambda: {"amx_bf16": True, "avx512_f": True})
    assert resolve_precision("auto", "cpu") == "bfloat16"
    monkeypatch.setattr(torch._C._cpu, "_get_cpu_capability", lambda: {"amx_bf16": False, "avx512_f": True})
    assert resolve_precision("auto", "cpu") == "float32"  # bfloat16 without AMX is ~3.5x slower here
    assert resolve_precision("bfloat16", "cpu") == "bfloat16" and resolve_precision("float32", "cpu") == "float32"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_precision("auto", "cuda") == "float32"


def test_init_actor_must_match_the_actor(store, offline):
    best = offline.run_dir / "best.pt"
    wrong = cli(["reach-bc-her", *_base_flags(store), "--agent.init-actor", str(best), "--agent.hidden", "8", "8"])
    with pytest.raises(ValueError, match=r"best.pt does not match this actor"):
        build(wrong)


def test_cli_presets_and_overrides():
    cfg = cli(["push-paper", "--train.batch-size", "512", "--her.k", "2"])
    assert cfg.env.task == "FetchPush-v4" and cfg.agent.weight_decay == 5e-3
    assert cfg.train.batch_size == 512 and cfg.her.k == 2.0 and cfg.explore.noise == "uniform"
    assert set(presets()) >= {
        "reach-her",
        "push-her",
        "slide-paper",
        "pick-and-place-paper",
        "pick-and-place-ours",
        "push-bc",
        "slide-no-her",
    }


def test_help_documents_every_option():
    out = subprocess.run(
        [sys.executable, "-m", "recipes.train", "push-her", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for name in flatten(Config()):
        flag = "--" + name.replace("_", "-")
        assert flag in out, flag


@pytest.mark.slow
def test_ddpg_her_learns_fetch_reach(tmp_path):
    cfg = reach_ci()
    cfg.log = dataclasses.replace(cfg.log, tracking_uri=f"sqlite:///{tmp_path}/mlflow.db", out_dir=str(tmp_path), progress=False)
    summary = main(cfg)
    assert summary["best_success"] >= 0.9, summary["history"][-1]


def test_evaluate_success_rate_is_exact():
    # 9 of 10 successes must reach a 0.9 target (a float32 mean gives 0.89999998)
    from tensordict import TensorDict

    from torchrl_demo.trainers import evaluate, final_step_success

    class Fixed:
        batch_size = torch.Size([10])

        def rollout(self, steps, policy, break_when_any_done):
            success = torch.zeros(10, steps)
            success[:9, -1] = 1
            return TensorDict({"next": {"is_success": success, "reward": torch.zeros(10, steps, 1)}}, [10, steps])

    assert evaluate(Fixed(), None, 10, 5)["success_rate"] >= 0.9
    assert "blocks_at_goal" not in evaluate(Fixed(), None, 10, 5)  # not a stacking reward
    flat = Fixed().rollout(5, None, False).reshape(-1)
    done = torch.zeros(50, 1, dtype=torch.bool)
    done[4::5] = True
    flat.set(("next", "done"), done)
    assert final_step_success(flat) == 0.9


def test_evaluate_counts_the_blocks_at_their_goals_at_the_final_step():
    # Stack2 copies ending with 0, 1 and 2 blocks within 5 cm of their goals (mean 1.0); copy 0 had both
    # blocks at their goals one step before the end, which must not count
    from tensordict import TensorDict

    from torchrl_demo.envs.rewards import StackReward
    from torchrl_demo.trainers import evaluate

    class Ending:
        batch_size = torch.Size([3])

        def rollout(self, steps, policy, break_when_any_done):
            desired = torch.zeros(3, steps, 6)
            achieved = torch.ones(3, steps, 6)  # every block 1.7 m from its goal
            achieved[0, -2] = 0.0
            achieved[1, -1, :3] = 0.01  # block A 1.7 cm from its goal, B far
            achieved[2, -1] = 0.02
            success = torch.zeros(3, steps)
            success[2, -1] = 1
            return TensorDict(
                {
                    "next": {
                        "is_success": success,
                        "reward": torch.zeros(3, steps, 1),
                        "achieved_goal": achieved,
                        "desired_goal": desired,
                    }
                },
                [3, steps],
            )

    out = evaluate(Ending(), None, 3, 4, reward_fn=StackReward(2))
    assert out["blocks_at_goal"] == 1.0 and out["success_rate"] == 1 / 3
    assert evaluate(Ending(), None, 2, 4, reward_fn=StackReward(2))["blocks_at_goal"] == 0.5  # first 2 episodes


def test_the_starting_policy_is_evaluated_at_step_0_and_is_best_until_beaten(ran):
    client = mlflow.MlflowClient(ran.cfg.log.tracking_uri)
    history = sorted(client.get_metric_history(ran.summary["run_id"], "eval/success_rate"), key=lambda m: m.step)
    assert history[0].step == 0 and len(history) == ran.cfg.train.epochs + 1
    best = torch.load(ran.run_dir / "best.pt", weights_only=True)["extra"]
    values = [m.value for m in history]
    # best.pt: the first evaluation that no later one beat, the starting policy included
    assert best["epoch"] == values.index(max(values)) and best["best"] == max(values)


def test_a_run_fills_mlflow_context_tags_and_records_its_config_and_checkpoints(ran):
    client = mlflow.MlflowClient(ran.cfg.log.tracking_uri)
    tags = ran.run.data.tags
    assert tags["mlflow.source.name"] == "python -m recipes.train" and tags["mlflow.user"]
    assert tags["mlflow.source.git.commit"] == tags["git_commit"].removesuffix("+dirty")
    assert tags["current/train.epochs"] == str(ran.cfg.train.epochs)
    config = [a.path for a in client.list_artifacts(ran.summary["run_id"], "config")]
    assert config == ["config/config.json"]
    assert json.loads((ran.run_dir / "config.json").read_text())["agent.gamma"] == ran.cfg.agent.gamma
    checkpoints = sorted(a.path for a in client.list_artifacts(ran.summary["run_id"], "checkpoints"))
    assert checkpoints == [
        "checkpoints/best.pt",
        "checkpoints/best_policy.pt",
        "checkpoints/checkpoint.pt",
        "checkpoints/policy.pt",
    ]


def test_the_demo_set_is_recorded_with_a_content_hash(demo, tmp_path):
    import shutil

    from recipes.records import demo_set_digest

    tags = demo.run.data.tags
    assert tags["demo_sha256"] == demo_set_digest(demo.cfg.demo.path) and tags["demo_task"] == "FetchReach-v4"
    (dataset,) = [d.dataset for d in demo.run.inputs.dataset_inputs]  # MLflow's Datasets column
    assert dataset.digest == tags["demo_sha256"][:36] and dataset.source == demo.cfg.demo.path
    assert json.loads(dataset.profile) == {
        "task": "FetchReach-v4",
        "episodes": 2,
        "success_rate": float(tags["demo_success_rate"]),
    }
    copy = tmp_path / "copy"
    shutil.copytree(demo.cfg.demo.path, copy)
    assert demo_set_digest(copy) == tags["demo_sha256"]  # the contents, not the path
    (copy / "episodes" / "action.memmap").write_bytes(b"\0" * (copy / "episodes" / "action.memmap").stat().st_size)
    assert demo_set_digest(copy) != tags["demo_sha256"]


def test_the_run_writes_policies_that_load_in_one_line(ran):
    """policy.pt beside checkpoint.pt (and best_policy.pt beside best.pt): the actor with its normalisers,
    acting as the checkpoint's actor does."""
    from tensordict import TensorDict

    from torchrl_demo.trainers import load_policy

    obs = torch.randn(6, 10, generator=torch.Generator().manual_seed(0))  # FetchReach: 10 observation entries
    goal = torch.randn(6, 3, generator=torch.Generator().manual_seed(1))
    for policy_file, checkpoint in (("policy.pt", "checkpoint.pt"), ("best_policy.pt", "best.pt")):
        a = load_policy(ran.run_dir / policy_file)(TensorDict(observation=obs, desired_goal=goal, batch_size=[6]))
        b = load_policy(ran.run_dir / checkpoint)(TensorDict(observation=obs, desired_goal=goal, batch_size=[6]))
        assert torch.equal(a["action"], b["action"])
    assert load_policy(ran.run_dir / "policy.pt").module.obs_norm.count > 0  # the statistics came along
