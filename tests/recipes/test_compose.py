"""recipes/compose.py: the method in stock TorchRL pieces (a collector writing whole episodes into the HER
buffer, the demo-mix buffer, TorchRL's DDPGLoss with the Q-filtered BC term, SoftUpdate, a TorchRL logger)
runs end to end on the MuJoCo-free PointGoalEnv."""

import csv

from recipes.compose import Args, main


def test_compose_runs_and_the_normalisers_see_every_collector_write(tmp_path):
    out = main(Args(frames=600, log_dir=str(tmp_path)))
    # the collector wrote exactly the frames, as whole episodes, to the agent buffer
    assert out["agent_rows"] == 600
    # NormalizerUpdate drew one relabelled sample per written transition on each write, after the
    # 16 demonstrations of 10 steps the script feeds in first: nothing re-read, nothing missed
    assert out["normalised_rows"] == 160 + 600
    assert 0.0 <= out["success"] <= 1.0
    scalars = tmp_path / "compose" / "scalars"
    accept = list(csv.reader((scalars / "train" / "bc_accept.csv").open()))
    assert len(accept) == 600 // 20  # one row per collected batch of 2 episodes of 10 steps
    assert all(0.0 <= float(row[1]) <= 1.0 for row in accept)
    assert list(csv.reader((scalars / "eval" / "success_rate.csv").open())) == [["600", str(out["success"])]]
