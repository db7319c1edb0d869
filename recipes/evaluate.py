"""Evaluates a checkpoint of the recipe on fresh episodes (an unbiased success rate).

    python -m recipes.evaluate runs/<run_id>/best.pt --episodes 200 [--seed 0] [--log-to-run]

The per-epoch evaluations of a run are few episodes each, and a run's "best" epoch is the
maximum of noisy numbers; this re-measures a saved policy on episodes none of them used (env
seed 10_000_000 + seed). The task and network sizes are read from the checkpoint's config.
With ``--log-to-run``, the result is logged to the checkpoint's MLflow run (the run id is the
checkpoint's directory name) as ``reeval_<file stem>/success_rate`` and ``.../episodes``, e.g.
``reeval_best/success_rate``, at the checkpoint's epoch.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from recipes.tracking import DEFAULT_TRACKING_URI
from recipes.train import make_networks
from torchrl_demo.envs import make_fetch_env
from torchrl_demo.objectives import GoalDDPGLoss
from torchrl_demo.trainers import evaluate, read_checkpoint

EVAL_SEED_OFFSET = 10_000_000


def evaluate_checkpoint(path: str | Path, episodes: int, *, seed: int = 0, num_envs: int = 10) -> dict:
    """``{"success_rate", "return", "episodes", "task", "epoch", "env_steps"}`` of the policy in ``path``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"evaluate: no checkpoint at {path}.")
    state = read_checkpoint(path)
    extra = state["extra"]
    config = extra.get("config")
    if not isinstance(config, dict) or "env.task" not in config:
        raise ValueError(f"evaluate: {path} has no recipe config in 'extra' (was it written by recipes.train?).")
    task = config["env.task"]
    env = make_fetch_env(task, num_envs=num_envs, seed=EVAL_SEED_OFFSET + seed)
    try:
        policy, actor, critic = make_networks(
            env, hidden=tuple(config["agent.hidden"]), norm_eps=config["agent.norm_eps"],
            norm_clip=config["agent.norm_clip"],
        )
        try:
            GoalDDPGLoss(actor, critic).load_state_dict(state["loss"])
        except RuntimeError as err:
            raise ValueError(f"evaluate: {path} does not match the networks its config describes: {err}") from None
        result = evaluate(env, policy, episodes, config["env.max_episode_steps"])
    finally:
        env.close()
    return {**result, "task": task, "epoch": extra.get("epoch"), "env_steps": extra.get("env_steps")}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=10)
    parser.add_argument("--log-to-run", action="store_true", help="log the result to the checkpoint's MLflow run")
    parser.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI", DEFAULT_TRACKING_URI))
    args = parser.parse_args(argv)
    out = evaluate_checkpoint(args.checkpoint, args.episodes, seed=args.seed, num_envs=args.num_envs)
    print(
        f"{args.checkpoint}: {out['task']} success rate {out['success_rate']:.3f} over {out['episodes']} episodes "
        f"(epoch {out['epoch']}, {out['env_steps']} env steps)"
    )
    if args.log_to_run:
        import mlflow

        path = Path(args.checkpoint).resolve()
        client = mlflow.MlflowClient(tracking_uri=args.tracking_uri)
        for key in ("success_rate", "episodes"):
            client.log_metric(path.parent.name, f"reeval_{path.stem}/{key}", out[key], step=out["epoch"] or 0)
    return out


if __name__ == "__main__":
    main()
