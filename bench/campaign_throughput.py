"""Aggregate env steps/s of trainings run side by side, as a campaign runs them, against one alone.

One after the other in this run, for the same preset and env steps per run:

* ``campaign``: the command of a ``recipes.campaign`` trial (``--train.threads 1 --train.collector sync``: one
  process on one core) — once alone, then ``--runs`` at once (seeds 0, 1, ...);
* ``async``: the preset's own loop (``--train.threads 1``, the default async collector: a learner process and
  a collector worker process) — once alone, then ``--runs`` at once, as runs started by hand.

Each run is a ``python -m recipes.train`` subprocess with a temporary MLflow store and run directory; its rate
is read from its final line ("... after N env steps, M updates, S s": the training loop's wall time, whole
seconds). The aggregate rate of a side-by-side set is the sum of its runs' rates; the ratio is that over the
rate of the same command alone. Run it on an otherwise idle machine with as many cores as ``--runs``.

    .venv/bin/python bench/campaign_throughput.py                        # push-her, 2 epochs, 2 runs
    .venv/bin/python bench/campaign_throughput.py --preset push-her --epochs 4 --runs 2
"""

from __future__ import annotations

import dataclasses
import platform
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]
FINAL = re.compile(r"after (\d+) env steps, (\d+) updates, (\d+) s")
LOOPS = {"campaign": ["--train.collector", "sync"], "async": ["--train.collector", "async"]}


@dataclasses.dataclass
class Args:
    preset: str = "push-her"
    """the recipe preset every run trains"""
    epochs: int = 2
    """epochs per run (push-her: 5,000 env steps each)"""
    runs: int = 2
    """runs side by side (one per core)"""


def _start(args: Args, loop: str, seed: int, tmp: Path) -> subprocess.Popen:
    out = tmp / f"{loop}-{seed}"
    command = [sys.executable, "-m", "recipes.train", args.preset, "--train.epochs", str(args.epochs), "--train.seed", str(seed)]
    command += [*LOOPS[loop], "--train.threads", "1", "--log.no-progress", "--log.out-dir", str(out)]
    command += ["--log.tracking-uri", f"sqlite:///{out}.db"]
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _rates(procs: list[subprocess.Popen]) -> list[float]:
    rates = []
    for proc in procs:
        out = proc.communicate()[0]
        found = FINAL.search(out)
        if proc.returncode != 0 or found is None:
            raise SystemExit(f"bench/campaign_throughput.py: a run failed (exit status {proc.returncode}):\n{out[-2000:]}")
        rates.append(int(found.group(1)) / max(int(found.group(3)), 1))
    return rates


def _cpuinfo() -> list[str]:
    try:
        return Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:  # not Linux
        return []


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(Args, args=argv)
    if args.epochs < 1 or args.runs < 2:
        raise SystemExit("bench/campaign_throughput.py: --epochs must be >= 1 and --runs >= 2")
    cpu = next((line.split(":", 1)[1].strip() for line in _cpuinfo() if line.startswith("model name")), platform.machine())
    print(f"{cpu}; {args.preset}, {args.epochs} epochs per run, {args.runs} runs side by side")
    with tempfile.TemporaryDirectory() as tmp:
        for loop in LOOPS:
            alone = _rates([_start(args, loop, 0, Path(tmp) / "alone")])[0]
            together = _rates([_start(args, loop, seed, Path(tmp) / "together") for seed in range(args.runs)])
            total = sum(together)
            each = " + ".join(f"{r:.0f}" for r in together)
            print(f"{loop:8s}: alone {alone:.0f} env steps/s; {args.runs} at once {each} = {total:.0f} ({total / alone:.2f}x)")


if __name__ == "__main__":
    main()
