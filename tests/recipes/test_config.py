"""Every config value is checked before anything is built: types, choices, ranges, the rules
between fields and the paths that must exist, each error naming the flag and what it allows."""

import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from recipes.config import RANGES, Config, ConfigError, Range, config_problems, flag, flatten
from recipes.presets import default_demo_path, presets


def _with(cfg: Config, **sections) -> Config:
    return dataclasses.replace(
        cfg, **{name: dataclasses.replace(getattr(cfg, name), **fields) for name, fields in sections.items()}
    )


def _set(key: str, value) -> Config:
    section, name = key.split(".")
    return _with(Config(), **{section: {name: value}})


def _annotations() -> dict[str, object]:
    cfg = Config()
    out = {}
    for section in dataclasses.fields(cfg):
        hints = typing.get_type_hints(type(getattr(cfg, section.name)))
        out.update({f"{section.name}.{k}": v for k, v in hints.items()})
    return out


def _numeric(annotation) -> type | None:
    """int or float where ``annotation`` is one (also inside ``X | None`` and ``tuple[X, ...]``)."""
    if annotation in (int, float):
        return annotation
    if typing.get_origin(annotation) is typing.Literal:
        return None
    return next((t for t in map(_numeric, typing.get_args(annotation)) if t is not None), None)


def test_every_number_has_a_range():
    numbers = {k for k, a in _annotations().items() if _numeric(a) is not None}
    assert set(flatten(Config())) == set(_annotations())
    assert numbers == set(RANGES), "give every int/float field of the config a range in recipes.config.RANGES"


def test_defaults_and_presets_are_valid(tmp_path):
    Config().validate()
    checkpoint = tmp_path / "best.pt"
    checkpoint.touch()
    for name, (_, cfg) in presets().items():
        if cfg.log.method == "bc_her":  # starts from a BC checkpoint, which must exist
            cfg = _with(cfg, agent={"init_actor": str(checkpoint)})
        assert config_problems(cfg) == [], name
        # baselines' update-to-data ratio: 40 updates per cycle of 2 episodes of 50 steps (stacking N blocks:
        # 2 episodes of 50 (N - 1) steps, the same ratio)
        steps = 100 * max(1, int(name[5]) - 1) if name.startswith("stack") else 100
        assert (cfg.updates_per_cycle(), cfg.env_steps_per_cycle()) == (0.4 * steps, steps), name


def _outside(allowed: Range, kind: type) -> list:
    """Values just outside ``allowed`` (of type ``kind``)."""
    step = 1 if kind is int else 1e-3
    out = []
    if allowed.low is not None:
        out.append(kind(allowed.low) if allowed.open_low else kind(allowed.low - step))
    if allowed.high is not None:
        out.append(kind(allowed.high) if allowed.open_high else kind(allowed.high + step))
    return out


@pytest.mark.parametrize("key", sorted(RANGES))
def test_each_range_is_enforced_with_the_flag_and_the_range(key):
    annotation = _annotations()[key]
    kind = _numeric(annotation)
    is_tuple = typing.get_origin(annotation) is tuple
    allowed = RANGES[key]
    for value in _outside(allowed, kind):
        with pytest.raises(ConfigError) as err:
            _set(key, (256, value) if is_tuple else value).validate()
        assert f"{flag(key)} " in str(err.value) and f"must be {allowed}" in str(err.value), str(err.value)
    # the closed ends are allowed (where the other rules let them)
    for end, is_open in ((allowed.low, allowed.open_low), (allowed.high, allowed.open_high)):
        if end is not None and not is_open:
            value = kind(end)
            problems = config_problems(_set(key, (value,) if is_tuple else value))
            assert not any(p.startswith(f"{flag(key)} ") and "must be" in p for p in problems), problems


def test_the_issue_examples():
    cases = [
        ("train", "epochs", -3, "--train.epochs -3: must be >= 1"),
        ("agent", "gamma", 1.0, "--agent.gamma 1.0: must be in (0, 1)"),
        ("agent", "polyak", 1.5, "--agent.polyak 1.5: must be in [0, 1]"),
        ("explore", "random_eps", -0.1, "--explore.random-eps -0.1: must be in [0, 1]"),
        ("agent", "hidden", (256, 0), "--agent.hidden (256, 0): must be >= 1 (each width)"),
        ("demo", "batch_size", 0, "--demo.batch-size 0: must be >= 1"),
        ("train", "target_success", 1.2, "--train.target-success 1.2: must be in [0, 1]"),
        ("train", "threads", 0, "--train.threads 0: must be >= 1"),
        ("eval", "n_test_rollouts", 0, "--eval.n-test-rollouts 0: must be >= 1"),
        # types and choices (configs built in Python; the command line checks these itself)
        ("train", "epochs", 2.5, "--train.epochs 2.5: must be an integer"),
        ("train", "collect", "yes", "--train.collect 'yes': must be true or false"),
        ("env", "task", "FetchFoo-v4", "--env.task 'FetchFoo-v4': must be one of FetchReach-v4, FetchPush-v4"),
        ("agent", "hidden", [256], "--agent.hidden [256]: must be a sequence of integers"),
    ]
    for section, name, value, message in cases:
        with pytest.raises(ConfigError, match="invalid options") as err:
            _with(Config(), **{section: {name: value}}).validate()
        assert message in str(err.value), (message, str(err.value))
    # optional fields accept None
    assert config_problems(_with(Config(), train={"threads": None, "target_success": None})) == []


def test_every_problem_is_reported_at_once():
    problems = config_problems(_with(Config(), train={"epochs": 0, "cycles": -1}, agent={"gamma": 0.0}))
    assert [p.split(" ")[0] for p in problems] == ["--agent.gamma", "--train.epochs", "--train.cycles"]


def test_rules_between_fields(tmp_path):
    def problems(**sections) -> str:
        return "\n".join(config_problems(_with(Config(), **sections)))

    # the update-to-data ratio must give a whole number of updates per cycle
    assert "--train.updates-per-step 0.333: gives 33.3 updates per cycle of 100 env steps" in problems(
        train={"updates_per_step": 0.333}
    )
    assert "--train.updates-per-step 0.001: gives 0.1 updates per cycle" in problems(train={"updates_per_step": 0.001})
    assert problems(train={"updates_per_step": 0.01}, env={"num_envs": 2}) == ""  # 1 per cycle
    assert "--train.buffer-size 99: must hold at least one cycle's episodes (>= 100 transitions)" in problems(
        train={"buffer_size": 99}
    )
    assert problems(train={"buffer_size": 99, "collect": False}, demo={"path": str(tmp_path)}, log={"method": "bc"}) == ""
    assert "needs demonstrations: set --demo.path" in problems(agent={"lambda_bc": 0.5})
    assert "train.collect=False (offline BC) needs demonstrations" in problems(train={"collect": False})
    assert "method bc_her starts from a BC policy: pass --agent.init-actor" in problems(log={"method": "bc_her"})
    # her / bc_her with a demo set would silently be no-bc under their own name
    her_demos = problems(log={"method": "her"}, agent={"lambda_bc": 0.0}, demo={"path": str(tmp_path)})
    assert f"--demo.path {tmp_path}: method her uses no demonstrations in training" in her_demos
    assert problems(log={"method": "her_demos"}, agent={"lambda_bc": 0.0}, demo={"path": str(tmp_path)}) == ""
    assert problems(log={"method": "her"}, agent={"lambda_bc": 0.0}) == ""
    missing = tmp_path / "missing.pt"
    assert f"--agent.init-actor {missing}: no checkpoint at {missing}" in problems(agent={"init_actor": str(missing)})
    out = tmp_path / "runs"
    assert f"--log.resume abc: no run directory {out / 'abc'}" in problems(log={"resume": "abc", "out_dir": str(out)})
    (out / "abc").mkdir(parents=True)
    assert problems(log={"resume": "abc", "out_dir": str(out)}) == ""
    # an annealed exploration needs the env steps to anneal over
    assert "--explore.random-eps-end 0.0: anneals over --explore.anneal-steps env steps; set it >= 1" in problems(
        explore={"random_eps_end": 0.0}
    )
    assert problems(explore={"random_eps_end": 0.0, "anneal_steps": 1000}) == ""


def test_a_missing_demo_set_is_made_only_for_the_default_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # default_demo_path is relative to the working directory
    task = "FetchPush-v4"
    default = default_demo_path(task)
    assert not Path(default).exists()

    def problems(path, collect_missing):
        return "\n".join(
            config_problems(
                _with(
                    Config(), env={"task": task}, log={"method": "no_bc"}, demo={"path": path, "collect_missing": collect_missing}
                )
            )
        )

    # the preset's own default set is made if missing (python -m demos.collect), also spelled differently
    assert problems(default, True) == "" and problems(f"./{default}", True) == ""
    assert problems(str(tmp_path / default), True) == ""
    # any other missing path is an error naming the flag, with or without collect_missing
    other = str(tmp_path / "my_demos")
    assert f"--demo.path {other}: does not exist; make it with `python -m demos.collect --task {task}" in problems(other, False)
    assert f"--demo.collect-missing makes only the task's default set, {default}" in problems(other, True)
    assert f"--demo.path {default}: does not exist" in problems(default, False)
    Path(other).mkdir()
    assert problems(other, False) == ""  # its content is checked when it is loaded (load_demo_set)


@pytest.mark.mujoco
def test_cli_rejects_bad_values_naming_the_flag(capsys, tmp_path):
    from recipes.train import cli

    with pytest.raises(SystemExit) as exit_:
        cli(["reach-her", "--explore.random-eps", "1.5", "--demo.path", str(tmp_path / "nope")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--explore.random-eps 1.5: must be in [0, 1]" in err and f"--demo.path {tmp_path / 'nope'}: does not exist" in err
    assert cli(["reach-her", "--explore.random-eps", "1"]).explore.random_eps == 1.0


@pytest.mark.parametrize(
    ("args", "problem"),
    [
        # a BC run of an attention actor has no mlp at all
        (["stack4-bc", "--agent.hidden", "64", "64"], "--agent.hidden: sizes the MLPs, and this run has an attention actor"),
        (
            ["push-ours", "--agent.attention-hidden", "64"],
            "--agent.attention-hidden: sizes the attention actor; this run's actor is an mlp",
        ),
        (["stack3-ours", "--agent.attention-query-hidden=32"], "--agent.attention-query-hidden: sizes the attention actor"),
        (["push-bc", "--agent.critics", "2"], "--agent.critics: an option of the critic; this run trains none"),
        (["push-bc", "--agent.critic-layer-norm"], "--agent.critic-layer-norm: an option of the critic"),
    ],
)
def test_cli_refuses_flags_that_cannot_affect_the_run(capsys, args, problem):
    from recipes.train import cli

    with pytest.raises(SystemExit) as exit_:
        cli(args)
    assert exit_.value.code == 2 and problem in capsys.readouterr().err


def test_the_same_flags_are_accepted_where_they_act():
    from recipes.train import cli

    assert cli(["stack4-ours", "--agent.hidden", "64", "64"]).agent.hidden == (64, 64)  # the critic's
    assert cli(["stack3-ours", "--agent.actor", "attention", "--agent.attention-hidden", "64"]).agent.attention_hidden == (64,)
    assert cli(["stack4-bc", "--agent.attention-query-hidden", "32"]).agent.attention_query_hidden == (32,)
    assert cli(["push-bc", "--agent.hidden", "64"]).agent.hidden == (64,)  # a BC run's mlp actor
    assert cli(["push-ours", "--agent.critics", "2"]).agent.critics == 2


def test_stacking_with_4_blocks_or_more_has_the_larger_critic():
    from recipes.build import actor_kind
    from recipes.presets import LARGER_NETWORK, presets

    table = presets()
    for n in range(2, 7):
        cfg = table[f"stack{n}-ours"][1]
        assert cfg.agent.hidden == (LARGER_NETWORK if n >= 4 else (256, 256, 256))
        assert actor_kind(cfg.env.task, cfg.agent.actor) == ("attention" if n >= 4 else "mlp")
    assert len(LARGER_NETWORK) == 4 and table["push-ours"][1].agent.hidden == (256, 256, 256)


def test_a_saved_run_lacking_an_option_gets_the_value_it_ran_with():
    from recipes.config import flatten
    from recipes.resume import ADDED_OPTIONS, check_resumable, saved_run_config

    old = {k: v for k, v in flatten(Config()).items() if k not in ("agent.target_every", "agent.attention_hidden")}
    cfg = saved_run_config(old)
    assert cfg.agent.target_every is None and cfg.agent.attention_hidden == (256,) * 5  # not today's 40 and 4 x 256
    assert cfg.agent.attention_query_hidden == Config().agent.attention_query_hidden  # saved: kept
    check_resumable(old, flatten(cfg))  # `--log.resume RUN_ID` alone resumes it as it ran
    with pytest.raises(ValueError, match="agent.target_every: saved None, given 40"):
        check_resumable(old, flatten(Config()))
    assert ADDED_OPTIONS["agent.target_every"] is None


@pytest.mark.mujoco
def test_main_validates_before_building_anything(tmp_path, monkeypatch):
    import recipes.build
    import recipes.train as train

    def no_env(*args, **kwargs):
        raise AssertionError("an env was built")

    monkeypatch.setattr(recipes.build, "make_fetch_env", no_env)
    cfg = _with(
        Config(), train={"epochs": -3}, log={"out_dir": str(tmp_path / "runs"), "tracking_uri": f"sqlite:///{tmp_path}/mlflow.db"}
    )
    with pytest.raises(ConfigError, match="--train.epochs -3: must be >= 1"):
        train.main(cfg)
    with pytest.raises(ConfigError, match="--train.epochs -3: must be >= 1"):
        recipes.build.build(cfg)
    assert list(tmp_path.iterdir()) == []  # no run directory, no tracking store


@pytest.mark.mujoco
def test_the_command_line_says_which_flag_is_wrong(tmp_path):
    """The real command line, in a subprocess: exit status 2, one line per bad flag, no traceback,
    and nothing made (no run directory, no MLflow store, no demo set)."""
    missing = tmp_path / "my_demos"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "recipes.train",
            "reach-ours",
            "--train.epochs",
            "-3",
            "--demo.path",
            str(missing),
            "--log.out-dir",
            str(tmp_path / "runs"),
            "--log.tracking-uri",
            f"sqlite:///{tmp_path}/mlflow.db",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert "--train.epochs -3: must be >= 1" in proc.stderr
    assert f"--demo.path {missing}: does not exist" in proc.stderr and "Traceback" not in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_the_updates_per_step_an_error_suggests_is_accepted():
    import re

    cfg = _with(
        Config(), env={"task": "FetchStack4-v0", "num_envs": 1, "max_episode_steps": 150}, train={"updates_per_step": 0.35}
    )  # 52.5 updates per cycle of 150 env steps
    (problem,) = config_problems(cfg)
    suggested = re.search(r"e\.g\. ([0-9.]+) for (\d+)", problem)
    assert suggested is not None, problem
    fixed = _with(cfg, train={"updates_per_step": float(suggested.group(1))})
    assert config_problems(fixed) == [] and fixed.updates_per_cycle() == int(suggested.group(2))
    assert config_problems(_with(cfg, train={"updates_per_step": 0.333333})) == []  # 49.99995: 50
