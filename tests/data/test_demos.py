"""Demo sets on disk (round trip, every validation error), the demo buffer and batch mixing."""

import json
import warnings

import pytest
import torch

from tests.data.test_her import GOAL
from tests.data.test_her import episodes as her_episodes
from torchrl_demo.data.demos import DemoSetError, load_demo_set, make_demo_buffer, save_demo_set
from torchrl_demo.envs import SparseGoalReward


def demo_episodes(n=4, T=10, first_id=100):
    """[n, T] episodes with every entry a demo set needs (goals encode episode and time)."""
    flat = her_episodes([T] * n, first_id=first_id)
    flat.set("observation", torch.cat([flat["observation"], torch.zeros(n * T, 1)], -1))
    flat.set(("next", "observation"), torch.cat([flat["next", "observation"], torch.zeros(n * T, 1)], -1))
    states = torch.randn(n, T + 1, 7, dtype=torch.float64)  # s_0 .. s_T of each episode
    flat.set("sim_state", states[:, :-1].reshape(n * T, 7))
    flat.set(("next", "sim_state"), states[:, 1:].reshape(n * T, 7))
    flat.set("sim_goal", flat["desired_goal"].double())
    flat.set(("next", "sim_goal"), flat["desired_goal"].double())
    flat.set("is_success", torch.zeros(n * T))
    flat.set(("next", "is_success"), torch.zeros(n * T))
    return flat.reshape(n, T)


def save(path, td=None, **kw):
    td = demo_episodes() if td is None else td
    return save_demo_set(path, td, task="FetchPush-v4", generator={"name": "test"}, seed=0, **kw)


def test_round_trip_is_identical(tmp_path):
    td = demo_episodes()
    meta = save(tmp_path / "set", td)
    loaded, meta2 = load_demo_set(tmp_path / "set", task="FetchPush-v4")
    assert meta2 == meta
    assert (loaded == td.select(*loaded.keys(True, True))).all()
    assert meta["num_episodes"] == 4 and meta["episode_length"] == 10 and meta["keys"]["observation"]["shape"] == [3]
    assert meta["has_sim_state"]
    # a set without simulator states (e.g. imported) is valid too, and says so
    bare = td.exclude("is_success", "sim_state", "sim_goal", ("next", "sim_state"), ("next", "sim_goal"))
    meta_bare = save(tmp_path / "bare", bare)
    assert not meta_bare["has_sim_state"]
    assert load_demo_set(tmp_path / "bare")[0].shape == (4, 10)
    with pytest.raises(FileExistsError, match="overwrite"):
        save(tmp_path / "set", td)


def test_wrong_task(tmp_path):
    save(tmp_path / "set")
    with pytest.raises(
        DemoSetError, match=r"metadata.json: demos of task 'FetchPush-v4', but they are used with 'FetchSlide-v4'"
    ):
        load_demo_set(tmp_path / "set", task="FetchSlide-v4")


def test_missing_key_and_wrong_dtype_on_save(tmp_path):
    td = demo_episodes()
    with pytest.raises(DemoSetError, match=r"missing entries \['sim_state'\]"):
        save(tmp_path / "a", td.exclude("sim_state"))
    td.set("action", td["action"].double())
    with pytest.raises(DemoSetError, match="entry 'action' has dtype torch.float64, expected torch.float32"):
        save(tmp_path / "b", td)


def test_nan_values(tmp_path):
    td = demo_episodes()
    td["next", "achieved_goal"][2, 3, 1] = float("nan")
    with pytest.raises(DemoSetError, match=r"entry 'next.achieved_goal' has NaN or inf values \(first at index \[2, 3, 1\]\)"):
        save(tmp_path / "set", td)


def test_shapes_counts_and_metadata_checked_on_load(tmp_path):
    save(tmp_path / "set")
    meta_file = tmp_path / "set" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    meta["keys"]["observation"]["shape"] = [1, 3]  # same bytes, other shape
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(DemoSetError, match=r"entry 'observation' has per-step shape \[3\], expected \[1, 3\]"):
        load_demo_set(tmp_path / "set")
    meta["keys"]["observation"]["shape"] = [3]
    meta["num_episodes"] = 5
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(DemoSetError, match=r"observation.memmap: 480 bytes, entry 'observation' needs 600"):
        load_demo_set(tmp_path / "set")
    meta_file.write_text("{not json")
    with pytest.raises(DemoSetError, match="not valid JSON"):
        load_demo_set(tmp_path / "set")
    meta_file.unlink()
    with pytest.raises(DemoSetError, match="metadata.json: not found"):
        load_demo_set(tmp_path / "set")


def test_truncated_file(tmp_path):
    save(tmp_path / "set")
    data = tmp_path / "set" / "episodes" / "observation.memmap"
    data.write_bytes(data.read_bytes()[:17])
    with pytest.raises(DemoSetError, match="observation.memmap: 17 bytes, entry 'observation' needs 480 .* truncated"):
        load_demo_set(tmp_path / "set")


def test_version_drift_warns(tmp_path):
    save(tmp_path / "set")
    meta_file = tmp_path / "set" / "metadata.json"
    meta = json.loads(meta_file.read_text())
    meta["versions"]["mujoco"] = "0.0.1"
    meta_file.write_text(json.dumps(meta))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load_demo_set(tmp_path / "set")
    assert any("recorded with mujoco 0.0.1" in str(w.message) for w in caught)


def test_demo_buffer_relabels_demos_with_her():
    demos = demo_episodes(n=3, T=10)
    buffer = make_demo_buffer(demos, SparseGoalReward(0.05), batch_size=2048)
    assert len(buffer) == 30 and buffer.storage.max_size == 30
    batch = buffer.sample()
    assert batch["is_demo"].all()
    m = batch["her_relabelled"]
    assert 0.75 < m.float().mean() < 0.85
    # relabelled goals are future achieved goals of the same demo (failed demos still give rewards)
    assert torch.equal(batch["desired_goal"][m, 0], batch["observation"][m, 0])
    assert (batch["desired_goal"][m, 1] >= batch["observation"][m, 1] + 1).all()
    assert (batch["desired_goal"][~m] == GOAL).all()
    assert (batch["next", "reward"] == 0).any()
