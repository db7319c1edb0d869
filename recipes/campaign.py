"""Runs a named set of trainings as one experiment: each training a Ray Tune trial, resumable as a whole.

    python -m recipes.campaign smoke                          # two tiny trials on a local Ray head
    python -m recipes.campaign fetch --seeds 0 1 2 --dry-run  # the trials, their budgets, the core-hours
    python -m recipes.campaign stack-table --ray.address auto --tracking-uri sqlite:///shared/mlflow.db --out-dir shared/runs

Campaigns (``--dry-run`` lists every trial):

- ``stack-table``: the paper's Table 1 — Stack2, Stack3, Stack4 sparse; Stack4, Stack5, Stack6 step — x BC,
  HER, BC+HER, Ours, Ours Resets, at about 1,000,000 env steps per online run (docs/results.md, "Larger budgets").
- ``fetch``: Push, Slide, PickAndPlace with the person-like demo sets x HER, Ours, No BC, No Q-Filter, No HER,
  BC, BC+HER (Push 300,000, Slide 1,000,000, PickAndPlace 200,000 env steps).
- ``ablations``: PickAndPlace (person set) and Stack3 sparse x Ours, Ours Resets, No BC, No Q-Filter, No HER.
- ``smoke``: two one-epoch ``reach-her`` trials (seconds each): checks a cluster end to end.

Each trial is one ``python -m recipes.train`` process (its own seed tree, ``--train.seed``; one torch thread,
the in-process ``sync`` collector so that it uses exactly its one CPU; ``--train.device cuda`` gives each
trial a GPU share of ``--gpus-per-trial``), then ``python -m recipes.evaluate --log-to-run`` of its final and
best policies on the 200 evaluation episodes. Every run logs to the MLflow store ``--tracking-uri`` with
``--log.group CAMPAIGN`` and the trial's name as its run name; ``python -m recipes.report --group CAMPAIGN``
makes the tables (the campaign runs it at the end unless ``--no-report``). A BC+HER trial starts from its
seed's BC trial's ``best.pt``: it runs after the BC trials, in a second wave.

Rerunning the same command continues: a finished trial (its marker ``OUT_DIR/campaigns/CAMPAIGN/TRIAL.done``)
is not run again; an unfinished one whose run exists in ``--out-dir`` continues from its saved state
(``--log.resume``), losing at most the epoch in progress; a trial that fails is reported by name with its
log (``OUT_DIR/campaigns/CAMPAIGN/TRIAL.log``) and the others finish. On a cluster the checkout, the demo
sets, ``--out-dir`` and the store must be on storage every node sees at the same path (docs/ray.md).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal

import tyro

from recipes.config import config_problems, default_demo_path, flag
from recipes.presets import presets
from torchrl_demo.record import DEFAULT_TRACKING_URI, mlflow_client, mlflow_run_id
from torchrl_demo.trainers import find_training_state, read_checkpoint

ROOT = Path(__file__).resolve().parents[1]  # the checkout: trials run there (python -m recipes.train)

# env steps per second of one run on one core (2-core AMD EPYC, docs/results.md): for --dry-run's estimate
RATES = {"FetchReach": 150.0, "FetchPush": 90.0, "FetchSlide": 90.0, "FetchPickAndPlace": 90.0}
STACK_RATES = {2: 90.0, 3: 60.0, 4: 45.0, 5: 35.0, 6: 28.0}
OFFLINE_HOURS = 0.05  # a BC run: 174 s measured on Stack2 (docs/results.md)


@dataclasses.dataclass(frozen=True)
class Trial:
    """One training of a campaign: ``python -m recipes.train PRESET FLAGS --train.seed SEED``."""

    name: str
    preset: str
    seed: int
    flags: tuple[str, ...] = ()
    steps: int | None = None
    """the online budget in env steps: --train.epochs is the fewest epochs of the preset's size that reach it
    (None: the flags say; offline runs)"""
    init_from: str | None = None
    """the name of the campaign's trial whose best.pt is this one's --agent.init-actor (BC+HER)"""

    def command(self) -> list[str]:
        epochs = []
        if self.steps is not None:
            per_epoch = _parse([self.preset, *self.flags], self.name)
            per_epoch = per_epoch.env_steps_per_cycle() * per_epoch.train.cycles
            epochs = ["--train.epochs", str(-(-self.steps // per_epoch))]
        return [self.preset, *self.flags, *epochs, "--train.seed", str(self.seed)]


def _parse(args: list[str], name: str):
    return tyro.extras.overridable_config_cli(presets(), args=args, prog=f"recipes.campaign: trial {name}")


def _fetch_trials(seeds) -> list[Trial]:
    trials = []
    for task, steps in (("push", 300_000), ("slide", 1_000_000), ("pick-and-place", 200_000)):
        demo = ("--demo.path", f"demos/data/{task.replace('-', '_')}_person_100")
        for seed in seeds:
            trials.append(Trial(f"{task}-her-s{seed}", f"{task}-her", seed, steps=steps))
            for method in ("ours", "no-bc", "no-qfilter", "no-her"):
                trials.append(Trial(f"{task}-{method}-s{seed}", f"{task}-{method}", seed, demo, steps=steps))
            trials.append(Trial(f"{task}-bc-s{seed}", f"{task}-bc", seed, (*demo, "--agent.actor-lr", "1e-3")))
            bc_her = Trial(f"{task}-bc-her-s{seed}", f"{task}-bc-her", seed, steps=steps, init_from=f"{task}-bc-s{seed}")
            trials.append(bc_her)
    return trials


# the paper's Table 1 cells: blocks and reward; every online run ~1,000,000 env steps
STACK_CELLS = ((2, "sparse"), (3, "sparse"), (4, "sparse"), (4, "step"), (5, "step"), (6, "step"))


def _stack_trials(seeds) -> list[Trial]:
    trials = []
    for n, reward in STACK_CELLS:
        cell = f"stack{n}" + ("-step" if reward == "step" else "")
        env = ("--env.reward", reward)
        for seed in seeds:
            for method in ("her", "ours", "ours-resets"):
                trials.append(Trial(f"{cell}-{method}-s{seed}", f"stack{n}-{method}", seed, env, steps=1_000_000))
            trials.append(Trial(f"{cell}-bc-s{seed}", f"stack{n}-bc", seed, (*env, "--agent.actor-lr", "1e-3")))
            bc_her = Trial(
                f"{cell}-bc-her-s{seed}", f"stack{n}-bc-her", seed, env, steps=1_000_000, init_from=f"{cell}-bc-s{seed}"
            )
            trials.append(bc_her)
    return trials


def _ablation_trials(seeds) -> list[Trial]:
    trials = []
    for prefix, flags, steps in (
        ("pick-and-place", ("--demo.path", "demos/data/pick_and_place_person_100"), 200_000),
        ("stack3", (), 1_000_000),
    ):
        for seed in seeds:
            for method in ("ours", "ours-resets", "no-bc", "no-qfilter", "no-her"):
                trials.append(Trial(f"{prefix}-{method}-s{seed}", f"{prefix}-{method}", seed, flags, steps=steps))
    return trials


def _smoke_trials(seeds) -> list[Trial]:
    tiny = ("--train.epochs", "1", "--train.cycles", "2", "--train.episodes-per-env", "1", "--eval.n-test-rollouts", "2")
    return [Trial(f"reach-her-s{seed}", "reach-her", seed, tiny) for seed in seeds]


# name -> (the trials of the given seeds, the default seeds)
CAMPAIGNS: dict[str, tuple[Callable[..., list[Trial]], tuple[int, ...]]] = {
    "stack-table": (_stack_trials, (0, 1)),
    "fetch": (_fetch_trials, (0, 1, 2)),
    "ablations": (_ablation_trials, (0, 1, 2)),
    "smoke": (_smoke_trials, (0, 1)),
}

# demo sets a campaign makes before its trials start if they are missing (demos/README.md); a task's default
# scripted set is made by the same rule as --demo.collect-missing
PERSON_SETS = {
    f"demos/data/{short}_person_100": task
    for short, task in (("push", "FetchPush-v4"), ("slide", "FetchSlide-v4"), ("pick_and_place", "FetchPickAndPlace-v4"))
}


@dataclasses.dataclass
class Args:
    """The command line of ``python -m recipes.campaign``."""

    campaign: Annotated[tyro.conf.Positional[Literal[tuple(CAMPAIGNS)]], tyro.conf.arg(metavar="CAMPAIGN")]
    """which set of trainings"""
    seeds: tuple[int, ...] | None = None
    """training seeds (default: the campaign's own; stack-table 0 1, smoke 0 1, the others 0 1 2)"""
    dry_run: bool = False
    """print the trials, their budgets and an estimate of core-hours; run nothing"""
    tracking_uri: Annotated[
        str | None,
        tyro.conf.arg(metavar="STR", help_behavior_hint=f"(default: $MLFLOW_TRACKING_URI, else {DEFAULT_TRACKING_URI})"),
    ] = None
    """the MLflow store every trial logs to"""
    out_dir: str = "runs"
    """the runs' directories (the recipe's --log.out-dir) and the campaign's markers and logs"""
    ray_address: Annotated[str | None, tyro.conf.arg(name="ray.address", metavar="ADDR")] = None
    """an existing Ray cluster (e.g. auto, or HOST:6379); None: a local head on this machine's CPUs"""
    cpus: int | None = None
    """the local head's CPUs (None: all of this machine's); trials run at once = CPUs / cpus-per-trial"""
    cpus_per_trial: int = 1
    """CPUs reserved per trial (the recipe runs one torch thread and the in-process collector)"""
    gpus_per_trial: float = 0.0
    """GPU share per trial; > 0 also passes --train.device cuda"""
    episodes: int | None = None
    """episodes of each trial's re-evaluation (default: the 200 evaluation episodes; smoke: 20)"""
    report: bool = True
    """run recipes.report for the campaign's group at the end"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line, checked: a bad value exits with status 2."""
    args = tyro.cli(
        Args, args=argv, prog="python -m recipes.campaign", description=__doc__, config=(tyro.conf.FlagCreatePairsOff,)
    )
    problems = []
    if args.seeds is not None and (not args.seeds or any(s < 0 for s in args.seeds)):
        problems.append(f"--seeds {' '.join(map(str, args.seeds))}: give one or more seeds >= 0")
    if args.episodes is not None and args.episodes < 1:
        problems.append(f"--episodes {args.episodes}: must be >= 1")
    if args.cpus is not None and args.cpus < 1:
        problems.append(f"--cpus {args.cpus}: must be >= 1")
    if args.cpus_per_trial < 1:
        problems.append(f"--cpus-per-trial {args.cpus_per_trial}: must be >= 1")
    if args.gpus_per_trial < 0:
        problems.append(f"--gpus-per-trial {args.gpus_per_trial}: must be >= 0")
    if args.cpus is not None and args.ray_address is not None:
        problems.append("--cpus: only for the local head (without --ray.address)")
    if problems:
        print(f"python -m recipes.campaign: error: {problems[0]}", file=sys.stderr)
        raise SystemExit(2)
    uri = args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI)
    return dataclasses.replace(args, tracking_uri=uri)


def trials_of(campaign: str, seeds: tuple[int, ...] | None = None) -> list[Trial]:
    """The trials of ``campaign`` for ``seeds`` (None: the campaign's default seeds)."""
    make, default = CAMPAIGNS[campaign]
    return make(default if seeds is None else seeds)


def _config(trial: Trial):
    """The trial's recipe config, checked as ``recipes.train`` checks it (before any trial starts); a
    BC+HER trial's ``--agent.init-actor`` is the BC trial's ``best.pt``, which does not exist yet."""
    cfg = _parse(trial.command(), trial.name)
    later = []  # made before the trial starts: its BC trial's best.pt, a demo set the campaign makes
    if trial.init_from is not None:
        later.append(flag("agent.init_actor"))
    if cfg.demo.path is not None and _makeable(cfg.demo.path, cfg.env.task):
        later.append(f"{flag('demo.path')} {cfg.demo.path}: does not exist")
    problems = [p for p in config_problems(cfg) if not any(p.startswith(x) for x in later)]
    if problems:
        print(f"recipes.campaign: error: trial {trial.name}: {problems[0]}", file=sys.stderr)
        raise SystemExit(2)
    return cfg


def budget(trial: Trial) -> tuple[int, float]:
    """``(env steps, estimated core-hours)`` of ``trial`` (RATES: one run per core)."""
    cfg = _config(trial)
    if not cfg.train.collect:
        return 0, OFFLINE_HOURS
    steps = cfg.env_steps_per_cycle() * cfg.train.cycles * cfg.train.epochs
    task = cfg.env.task
    if task.startswith("FetchStack"):
        rate = STACK_RATES[int(task[len("FetchStack")])]
    else:
        rate = RATES[task.split("-")[0]]
    return steps, steps / rate / 3600


class Layout:
    """Where a campaign keeps its markers and logs, and how a trial's run is found."""

    def __init__(self, campaign: str, out_dir: str | Path):
        self.campaign, self.out_dir = campaign, Path(out_dir)
        self.dir = self.out_dir / "campaigns" / campaign

    def done(self, trial: Trial) -> Path:
        return self.dir / f"{trial.name}.done"

    def log(self, trial: Trial) -> Path:
        return self.dir / f"{trial.name}.log"

    def run_of(self, trial: Trial) -> str | None:
        """The id of the trial's run in ``out_dir`` (its config's group and run name), or None."""
        if not self.out_dir.is_dir():
            return None
        for config in sorted(self.out_dir.glob("*/config.json")):
            try:
                saved = json.loads(config.read_text())
            except (OSError, ValueError):
                continue
            if saved.get("log.group") == self.campaign and saved.get("log.run_name") == trial.name:
                return config.parent.name
        return None


def run_trial(trial: Trial, layout: Layout, tracking_uri: str, device: str = "cpu", episodes: int = 200) -> dict:
    """Trains ``trial`` (or continues its saved run), re-evaluates it, and writes its marker; an error
    names the trial and its log."""
    layout.dir.mkdir(parents=True, exist_ok=True)
    python = [sys.executable, "-m"]
    common = ["--log.out-dir", str(layout.out_dir), "--log.tracking-uri", tracking_uri, "--log.no-progress"]
    run_id = layout.run_of(trial)
    plan = "train" if run_id is None else _plan(layout.out_dir / run_id, tracking_uri)
    if plan == "resume":
        train = ["recipes.train", "--log.resume", run_id, *common]
    elif plan == "train":
        flags = list(trial.command())
        if trial.init_from is not None:
            bc = json.loads(layout.done(Trial(trial.init_from, "", 0)).read_text())
            flags += ["--agent.init-actor", str(layout.out_dir / bc["run_id"] / "best.pt")]
        train = ["recipes.train", *flags, *common, "--train.threads", "1", "--train.collector", "sync"]
        train += ["--train.device", device, "--log.group", layout.campaign, "--log.run-name", trial.name]
    with open(layout.log(trial), "a") as log:
        if plan != "evaluate":
            log.write(f"$ python -m {' '.join(train)}\n")
            log.flush()
            if _run(python + train, log) != 0:
                raise RuntimeError(f"trial {trial.name}: its training failed (log: {layout.log(trial)})")
        run_id = layout.run_of(trial)
        if run_id is None:
            raise RuntimeError(f"trial {trial.name}: its run is not in {layout.out_dir} (log: {layout.log(trial)})")
        evaluate = ["recipes.evaluate", "--run", run_id, "--out-dir", str(layout.out_dir), "--log-to-run"]
        evaluate += ["--tracking-uri", tracking_uri, "--episodes", str(episodes)]
        log.write(f"$ python -m {' '.join(evaluate)}\n")
        log.flush()
        if _run(python + evaluate, log) != 0:
            raise RuntimeError(f"trial {trial.name}: its re-evaluation failed (log: {layout.log(trial)})")
    result = {"trial": trial.name, "run_id": run_id}
    tmp = layout.done(trial).with_suffix(".tmp")
    tmp.write_text(json.dumps(result))
    tmp.replace(layout.done(trial))  # atomic: a trial is finished or it is not
    return result


def _plan(run_dir: Path, tracking_uri: str) -> str:
    """What an unfinished trial's existing run needs: ``resume`` (it has a saved state short of its
    epochs), ``evaluate`` (its training ended, its re-evaluation did not), or ``train`` (it was stopped
    before its first state was saved: the run is removed, from the store too, and the trial starts over)."""
    try:
        state = find_training_state(run_dir)
        epoch = read_checkpoint(state / "checkpoint.pt")["extra"]["epoch"]
        epochs = json.loads((run_dir / "config.json").read_text())["train.epochs"]
    except (FileNotFoundError, KeyError, ValueError):
        try:
            mlflow_id = mlflow_run_id(run_dir, tracking_uri)
        except FileNotFoundError:  # never opened its tracker
            mlflow_id = None
        if mlflow_id is not None:
            mlflow_client(tracking_uri).delete_run(mlflow_id)
        shutil.rmtree(run_dir)
        return "train"
    return "evaluate" if epoch >= epochs else "resume"


# starts a command (python's argv) that gets SIGTERM when the process that started it (a Ray worker) dies: set
# in the new process before exec, as subprocess's preexec_fn may deadlock in a process with threads (a Ray worker)
_DIE_WITH_PARENT = (
    "import ctypes, os, signal, sys; ctypes.CDLL('libc.so.6').prctl(1, signal.SIGTERM); "  # PR_SET_PDEATHSIG
    "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
)


def _run(command: list[str], log) -> int:
    """Runs ``command`` (``python -m ...``) in the checkout, its output into ``log``; on Linux it ends (SIGTERM:
    the recipe stops cleanly and continues with --log.resume) when the Ray worker that started it dies, so
    that a stopped campaign leaves no training behind."""
    if sys.platform.startswith("linux"):
        command = [command[0], "-c", _DIE_WITH_PARENT, *command[1:]]
    return subprocess.run(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode


def _prepare_demos(trials: list[Trial]) -> None:
    """Makes the demo sets the trials need and that are missing, before any trial starts (two trials
    must not make one set at the same time)."""
    from demos.collect import main as collect_demos  # noqa: PLC0415 (imports the envs)

    needed = set()
    for trial in trials:
        cfg = _config(trial)
        if cfg.demo.path is not None:
            needed.add((cfg.demo.path, cfg.env.task))
    for path, task in sorted(needed):
        if (ROOT / path).exists():
            continue
        if not _makeable(path, task):
            raise SystemExit(f"recipes.campaign: demo set {path} is missing and is not one the campaign can make")
        print(f"recipes.campaign: making the demo set {path}")
        style = ["--style", "person"] if path in PERSON_SETS else []
        collect_demos(
            ["--task", PERSON_SETS.get(path, task), *style, "--episodes", "100", "--seed", "0", "--out", str(ROOT / path)]
        )


def _makeable(path: str, task: str) -> bool:
    """Whether the campaign makes the demo set ``path`` when it is missing: a person-like set of
    demos/README.md or the task's default scripted set."""
    return path in PERSON_SETS or path == default_demo_path(task)


def _run_wave(trials: list[Trial], args: Args, layout: Layout) -> dict[str, str]:
    """Runs ``trials`` as Ray Tune trials; returns ``{name: error}`` of those that failed."""
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")  # no CSV/JSON/TensorBoard files per trial
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # verbose=0 is quiet only with the older output
    from ray import tune  # noqa: PLC0415 (optional extra: only a run needs Ray)

    logging.getLogger("ray.tune").setLevel(logging.ERROR)  # e.g. "failed to fetch metrics": the trials log to MLflow

    by_name = {t.name: t for t in trials}
    device = "cuda" if args.gpus_per_trial > 0 else "cpu"
    uri, out_dir, campaign = args.tracking_uri, str(layout.out_dir.resolve()), args.campaign
    episodes = args.episodes or (20 if campaign == "smoke" else 200)

    def trainable(config: dict) -> None:
        result = run_trial(by_name[config["trial"]], Layout(campaign, out_dir), uri, device, episodes)
        tune.report({"finished": 1, "run_id": result["run_id"]})

    resources = {"cpu": args.cpus_per_trial, "gpu": args.gpus_per_trial}
    tuner = tune.Tuner(
        tune.with_resources(trainable, resources),
        param_space={"trial": tune.grid_search(list(by_name))},
        run_config=tune.RunConfig(
            name=f"{campaign}-{os.getpid()}",
            storage_path=str((layout.dir / "tune").resolve()),
            failure_config=tune.FailureConfig(max_failures=0),
            verbose=0,
        ),
    )
    grid = tuner.fit()
    failed = {}
    for result in grid:
        if result.error is not None:
            failed[result.config["trial"]] = str(result.error).strip().splitlines()[-1]
    return failed


def _absolute_store(uri: str) -> str:
    """``sqlite:///relative.db`` made absolute against the current directory; other URIs unchanged."""
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        return prefix + str(Path(uri[len(prefix) :]).resolve())
    return uri


def main(argv: list[str] | None = None) -> int:
    args = cli(argv)
    trials = trials_of(args.campaign, args.seeds)
    # relative paths are the caller's: the trials run in the checkout, so they get absolute ones
    layout = Layout(args.campaign, Path(args.out_dir).resolve())
    args = dataclasses.replace(args, tracking_uri=_absolute_store(args.tracking_uri))
    if args.dry_run:
        total = 0.0
        for trial in trials:
            steps, hours = budget(trial)
            total += hours
            after = f" (after {trial.init_from})" if trial.init_from else ""
            state = " [finished]" if layout.done(trial).exists() else ""
            command = " ".join(trial.command())
            print(f"{trial.name}: {steps:,} env steps, ~{hours:.2f} core-hours{after}{state}: python -m recipes.train {command}")
        print(f"campaign {args.campaign}: {len(trials)} trials, ~{total:.1f} core-hours at one run per core")
        return 0
    for trial in trials:  # every trial's flags checked before anything runs
        _config(trial)
    todo = [t for t in trials if not layout.done(t).exists()]
    print(f"campaign {args.campaign}: {len(trials) - len(todo)} of {len(trials)} trials finished before; running {len(todo)}")
    failed: dict[str, str] = {}
    if todo:
        _prepare_demos(todo)
        import ray  # noqa: PLC0415 (optional extra)

        # the trials' processes import recipes and the envs from this checkout (on a cluster: the same path on every node)
        runtime_env = {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}}
        if args.ray_address is not None:
            ray.init(address=args.ray_address, log_to_driver=False, runtime_env=runtime_env, logging_level=logging.WARNING)
        else:
            ray.init(
                num_cpus=args.cpus,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env=runtime_env,
                logging_level=logging.WARNING,
            )
        try:
            first = [t for t in todo if t.init_from is None]
            then = [t for t in todo if t.init_from is not None]
            if first:
                failed.update(_run_wave(first, args, layout))
            runnable = [t for t in then if layout.done(Trial(t.init_from, "", 0)).exists()]
            for t in then:
                if t not in runnable:
                    failed[t.name] = f"not started: the trial it starts from, {t.init_from}, did not finish"
            if runnable:
                failed.update(_run_wave(runnable, args, layout))
        finally:
            ray.shutdown()
    finished = sum(layout.done(t).exists() for t in trials)
    for name, why in sorted(failed.items()):
        print(f"campaign {args.campaign}: trial {name} failed: {why}")
    print(f"campaign {args.campaign}: {finished}/{len(trials)} trials finished")
    if args.report and finished and not failed:
        from recipes.report import main as report_main  # noqa: PLC0415 (imports matplotlib)

        report_main(["--tracking-uri", args.tracking_uri, "--group", args.campaign, "--out", str(layout.dir / "report")])
    return 0 if finished == len(trials) else 1


if __name__ == "__main__":
    raise SystemExit(main())
