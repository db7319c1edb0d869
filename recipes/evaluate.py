"""Re-evaluates saved policies of the recipe on a fixed set of fresh tasks (unbiased success rates).

    python -m recipes.evaluate runs/<run_id>/checkpoint.pt runs/<other>/best.pt --episodes 200
    python -m recipes.evaluate --run <run_id> [--run <run_id> ...] --log-to-run   # final and best of runs
    python -m recipes.evaluate --run <run_id> --tasks select                      # the selection set

The per-epoch evaluations of a run are few episodes each, and a run's "best" epoch is the
maximum of noisy numbers; this re-measures a saved policy on tasks none of them used.
``--tasks eval`` (default) is one fixed set of tasks shared by every method and seed
(``torchrl_demo.trainers.EVAL_TASKS``: a paired comparison, as long as ``--num-envs`` is the same);
``--tasks select`` is a second, disjoint set (``SELECTION_TASKS``) for choosing among configurations
(a BC sweep), so that a choice is never made on the reported episodes. The task, network sizes and
episode length are read from the checkpoint's config. ``--parallel`` steps the copies in worker
processes. This command only reads checkpoints (written atomically by the recipe), so it can run in a
separate process while the run is still training.

``--demo-states`` asks the critic about the demonstrations the way the Q-filter does, where it matters:
from the run's demo set (its config's ``demo.path``), the demonstrations that succeeded; from their
states at ``--demo-fractions`` of the episode (default 0, 1/4, 1/2, 3/4), the policy plays out the rest of
the episode (``evaluate_from_states``), and the critic compares ``Q(s, a_demo)`` with ``Q(s, pi(s))`` there
(the minimum over twin critics, as the filter). A fair critic rates the demonstrated action higher
(gap > 0, the filter accepts it) on the states where the demonstration went on to succeed and the policy
does not. It prints one line per fraction and, with ``--log-to-run``, logs
``reeval/<name>/demo_states/{policy_success,gap_policy_fails,accept_policy_fails,gap_policy_succeeds}``
over all the fractions.

With ``--log-to-run``, each result is logged to the checkpoint's MLflow run (the run id is the
checkpoint's directory name) as ``reeval/<final|best>/success_rate``, ``.../episodes`` (stacking tasks also
``.../blocks_at_goal``, the mean number of blocks at their goals at the final step) (``reselect/...``
for the selection set), at the checkpoint's env step (its update count for offline runs):
``recipes.report`` reads them.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path
from typing import Annotated, Literal

import torch
import tyro

from recipes.build import flush_denormals, make_networks
from recipes.resume import ADDED_OPTIONS
from recipes.stats import wilson_interval
from torchrl_demo.data import load_demo_set
from torchrl_demo.envs import fetch_reward_fn, make_fetch_env
from torchrl_demo.objectives import GoalDDPGLoss
from torchrl_demo.record import DEFAULT_TRACKING_URI, mlflow_client, mlflow_run_id
from torchrl_demo.trainers import EVAL_TASKS, SELECTION_TASKS, evaluate, evaluate_from_states, read_checkpoint

TASK_SETS = {"eval": EVAL_TASKS, "select": SELECTION_TASKS}
PREFIXES = {"eval": "reeval", "select": "reselect"}
# checkpoint file stem -> the name its results are logged under
NAMES = {"checkpoint": "final", "best": "best"}


def _load(path: Path, num_envs: int, parallel: bool, seeds) -> tuple:
    """``(config, extra, env, policy, loss)`` of the checkpoint at ``path``, its env built with ``seeds``."""
    if not path.exists():
        raise FileNotFoundError(f"evaluate: no checkpoint at {path}.")
    state = read_checkpoint(path)
    extra = state["extra"]
    config = extra.get("config")
    if not isinstance(config, dict) or "env.task" not in config:
        raise ValueError(f"evaluate: {path} has no recipe config in 'extra' (was it written by recipes.train?).")
    task = config["env.task"]
    env = make_fetch_env(task, num_envs=num_envs, parallel=parallel, seed=seeds(num_envs))
    try:
        policy, actor, critic = make_networks(
            env,
            hidden=tuple(config["agent.hidden"]),
            norm_eps=config["agent.norm_eps"],
            norm_clip=config["agent.norm_clip"],
            task=task,
            actor=config.get("agent.actor"),
            critics=config.get("agent.critics", 1),
            critic_layer_norm=config.get("agent.critic_layer_norm", False),
            # a checkpoint saved before the attention sizes were options has the sizes of the time
            attention_query_hidden=tuple(
                config.get("agent.attention_query_hidden", ADDED_OPTIONS["agent.attention_query_hidden"])
            ),
            attention_hidden=tuple(config.get("agent.attention_hidden", ADDED_OPTIONS["agent.attention_hidden"])),
        )
        loss = GoalDDPGLoss(actor, critic)
        try:
            loss.load_state_dict(state["loss"])
        except RuntimeError as err:
            raise ValueError(f"evaluate: {path} does not match the networks its config describes: {err}") from None
    except BaseException:
        env.close()
        raise
    return config, extra, env, policy, loss


def _describe(config: dict, extra: dict) -> dict:
    return {
        "task": config["env.task"],
        "epoch": extra.get("epoch"),
        "env_steps": extra.get("env_steps"),
        "updates": extra.get("updates"),
        "offline": config.get("train.collect") is False,
    }


def evaluate_checkpoint(
    path: str | Path, episodes: int, *, tasks: str = "eval", num_envs: int = 10, parallel: bool = False
) -> dict:
    """``{"success_rate", "return", "episodes", "interval", "tasks", "task", "epoch", "env_steps",
    "updates"}`` of the policy in ``path`` on the fixed task set ``tasks`` (``"eval"`` or ``"select"``)."""
    if tasks not in TASK_SETS:
        raise ValueError(f"evaluate: tasks must be one of {sorted(TASK_SETS)}, got {tasks!r}.")
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"evaluate: episodes and num_envs must be >= 1, got {episodes}, {num_envs}.")
    config, extra, env, policy, _ = _load(Path(path), num_envs, parallel, lambda n: TASK_SETS[tasks].env_seeds("eval_env", n))
    try:
        task = config["env.task"]
        result = evaluate(env, policy, episodes, config["env.max_episode_steps"], reward_fn=fetch_reward_fn(task))
    finally:
        env.close()
    successes = round(result["success_rate"] * result["episodes"])
    return {**result, "interval": wilson_interval(successes, result["episodes"]), "tasks": tasks, **_describe(config, extra)}


def demo_state_check(path: str | Path, fractions: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75), *, num_envs: int = 10) -> dict:
    """The critic and the policy on the states of the run's successful demonstrations (``--demo-states``).

    Returns ``{"rows": [{"fraction", "step", "starts", "policy_success", "gap", "gap_policy_fails",
    "accept_policy_fails", "gap_policy_succeeds"}, ...], "all": {...the same over every fraction},
    "tasks": "demo_states", ...}``; a ``gap_*`` / ``accept_*`` entry is None where no start falls in its group.
    """
    if not fractions or any(not 0.0 <= f < 1.0 for f in fractions):
        raise ValueError(f"evaluate --demo-fractions: each must be in [0, 1), got {list(fractions)}.")
    path = Path(path)
    config, extra, env, policy, loss = _load(path, num_envs, False, lambda n: EVAL_TASKS.env_seeds("eval_env", n))
    try:
        demo_path = config.get("demo.path")
        if not demo_path:
            raise ValueError(f"evaluate --demo-states: {path}'s run has no demo set (its config's demo.path is None).")
        episodes, metadata = load_demo_set(demo_path, task=config["env.task"])
        if not metadata["has_sim_state"]:
            raise ValueError(f"evaluate --demo-states: {Path(demo_path) / 'metadata.json'}: the set has no simulator states.")
        episodes = episodes[episodes.get(("next", "is_success"))[:, -1].reshape(-1) > 0.5]
        if episodes.shape[0] == 0:
            raise ValueError(f"evaluate --demo-states: no demonstration in {demo_path} succeeded.")
        T = config["env.max_episode_steps"]
        margin = float(config.get("agent.q_filter_margin", 0.0))
        rows, gaps, wins = [], [], []
        for fraction in fractions:
            t = min(int(fraction * episodes.shape[1]), episodes.shape[1] - 1)
            at = episodes[:, t]
            with torch.no_grad():
                obs, goal = at.get("observation").float(), at.get("desired_goal").float()
                q_demo = loss.critic(obs, goal, at.get("action").float()).amin(-1)
                q_pi = loss.critic(obs, goal, loss.actor(obs, goal)).amin(-1)
            gap = q_demo - q_pi
            won = evaluate_from_states(env, policy, at.get("sim_state"), at.get("desired_goal"), T - t)
            rows.append({"fraction": fraction, "step": t, **_gap_summary(gap, won, margin)})
            gaps.append(gap)
            wins.append(won)
    finally:
        env.close()
    every = {"fraction": None, "step": None, **_gap_summary(torch.cat(gaps), torch.cat(wins), margin)}
    return {"rows": rows, "all": every, "tasks": "demo_states", "demo_path": demo_path, **_describe(config, extra)}


def _gap_summary(gap: torch.Tensor, won: torch.Tensor, margin: float) -> dict:
    def mean(x):
        return float(x.float().mean()) if x.numel() else None

    return {
        "starts": int(gap.numel()),
        "policy_success": mean(won),
        "gap": mean(gap),
        "gap_policy_fails": mean(gap[~won]),
        "accept_policy_fails": mean(gap[~won] > margin),
        "gap_policy_succeeds": mean(gap[won]),
    }


def log_result(client, run_id: str, name: str, result: dict) -> None:
    """Logs ``result`` to ``run_id`` under ``<reeval|reselect>/<name>/`` at the checkpoint's step."""
    step = (result["updates"] if result["offline"] else result["env_steps"]) or 0
    if result["tasks"] == "demo_states":  # demo_state_check's result
        for key in ("policy_success", "gap_policy_fails", "accept_policy_fails", "gap_policy_succeeds"):
            if result["all"][key] is not None:
                client.log_metric(run_id, f"reeval/{name}/demo_states/{key}", result["all"][key], step=int(step))
        return
    prefix = f"{PREFIXES[result['tasks']]}/{name}"
    for key in ("success_rate", "episodes", "blocks_at_goal"):
        if key in result:  # blocks_at_goal: stacking tasks only
            client.log_metric(run_id, f"{prefix}/{key}", float(result[key]), step=int(step))


def _run_id(run_dir: Path, tracking_uri: str) -> str:
    """The MLflow run of a run directory on ``tracking_uri``: the one its tracker recorded (a run that
    started offline has a local id until its first upload), else the directory's name."""
    try:
        run_id = mlflow_run_id(run_dir, tracking_uri)
    except FileNotFoundError:  # no tracking.json: a directory named after its MLflow run
        return run_dir.name
    if run_id is None:
        raise ValueError(
            f"evaluate --log-to-run: {run_dir} was never uploaded to {tracking_uri}; run "
            f"`python -m recipes.sync {run_dir} --tracking-uri {tracking_uri}` first."
        )
    return run_id


def checkpoints_of(run_ids: list[str], out_dir: str | Path) -> list[Path]:
    """The final and best checkpoints of each run in ``out_dir`` (an error naming what is missing)."""
    paths = []
    for run_id in run_ids:
        run_dir = Path(out_dir) / run_id
        found = [run_dir / f"{stem}.pt" for stem in NAMES if (run_dir / f"{stem}.pt").exists()]
        if not found:
            raise FileNotFoundError(f"evaluate --run {run_id}: no checkpoint.pt or best.pt in {run_dir} (--out-dir?).")
        paths += found
    return paths


TRACKING_URI_HINT = f"$MLFLOW_TRACKING_URI, else {DEFAULT_TRACKING_URI}"


@dataclasses.dataclass
class Args:
    """The command line of ``python -m recipes.evaluate``."""

    checkpoints: Annotated[
        tyro.conf.Positional[tuple[str, ...]], tyro.conf.arg(metavar="CHECKPOINT", help_behavior_hint="(these and/or --run)")
    ] = ()
    """checkpoint files (runs/<run_id>/checkpoint.pt or best.pt)"""
    run: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """a run id: its checkpoint.pt and best.pt"""
    out_dir: str = "runs"
    """where the runs' directories are (the recipe's --log.out-dir)"""
    episodes: int = 200
    """episodes per checkpoint"""
    tasks: Literal[tuple(sorted(TASK_SETS))] = "eval"
    """eval: the fixed tasks the report uses; select: a disjoint set for choosing configurations"""
    num_envs: int = 10
    """copies stepped together (the task set depends on it)"""
    parallel: bool = False
    """step the copies in worker processes"""
    log_to_run: bool = False
    """log each result to its checkpoint's MLflow run"""
    demo_states: bool = False
    """also compare the critic's Q(s, a_demo) with Q(s, pi(s)) on the states of the run's successful
    demonstrations, against whether the policy succeeds from there"""
    demo_fractions: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75)
    """--demo-states: the points of each demonstration (fractions of its length, in [0, 1)) to start from"""
    tracking_uri: Annotated[str | None, tyro.conf.arg(metavar="STR", help_behavior_hint=f"(default: {TRACKING_URI_HINT})")] = None
    """MLflow tracking URI (--log-to-run)"""


def cli(argv: list[str] | None = None) -> Args:
    """The parsed command line (``argv``, default ``sys.argv[1:]``), checked: a bad value exits with status 2."""
    args = tyro.cli(
        Args, args=argv, prog="python -m recipes.evaluate", description=__doc__, config=(tyro.conf.FlagCreatePairsOff,)
    )
    if not args.checkpoints and not args.run:
        print("python -m recipes.evaluate: error: give checkpoint files or --run RUN_ID", file=sys.stderr)
        raise SystemExit(2)
    uri = args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI)
    return dataclasses.replace(args, tracking_uri=uri)


def main(argv: list[str] | None = None) -> list[dict]:
    args = cli(argv)
    flush_denormals()  # a policy with subnormal weights runs several times slower otherwise
    paths = [Path(p) for p in args.checkpoints] + checkpoints_of(list(args.run), args.out_dir)
    client = None
    if args.log_to_run:
        client = mlflow_client(args.tracking_uri)
    results = []
    for path in paths:
        out = evaluate_checkpoint(path, args.episodes, tasks=args.tasks, num_envs=args.num_envs, parallel=args.parallel)
        lo, hi = out["interval"]
        print(
            f"{path}: {out['task']} success rate {out['success_rate']:.3f} [{lo:.3f}, {hi:.3f}] over {out['episodes']} "
            f"episodes of the {args.tasks} tasks (epoch {out['epoch']}, {out['env_steps']} env steps)"
            + (f", {out['blocks_at_goal']:.2f} blocks at their goals at the end" if "blocks_at_goal" in out else "")
        )
        if client is not None:
            stem = path.resolve().stem
            log_result(client, _run_id(path.resolve().parent, args.tracking_uri), NAMES.get(stem, stem), out)
        results.append({**out, "path": str(path)})
        if args.demo_states:
            check = demo_state_check(path, args.demo_fractions, num_envs=args.num_envs)
            for row in check["rows"] + [check["all"]]:
                where = "all" if row["fraction"] is None else f"from step {row['step']}"
                print(f"{path}: demo states {where}: {_format(row)}")
            if client is not None:
                stem = path.resolve().stem
                log_result(client, _run_id(path.resolve().parent, args.tracking_uri), NAMES.get(stem, stem), check)
            results.append({**check, "path": str(path)})
    return results


def _format(row: dict) -> str:
    def num(x, fmt="+.3f"):
        return "n/a" if x is None else format(x, fmt)

    return (
        f"{row['starts']} starts, policy succeeds {num(row['policy_success'], '.3f')}; Q(demo) - Q(pi) {num(row['gap'])}, "
        f"where the policy fails {num(row['gap_policy_fails'])} (filter accepts {num(row['accept_policy_fails'], '.2f')}), "
        f"where it succeeds {num(row['gap_policy_succeeds'])}"
    )


if __name__ == "__main__":
    main()
