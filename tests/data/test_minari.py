import pytest
import torch

from tests.data.test_demos import demo_episodes, save

minari = pytest.importorskip("minari")


@pytest.mark.mujoco
def test_export_import_round_trip_and_torchrl_reads_it(tmp_path, monkeypatch):
    from torchrl_demo.data.demos import load_demo_set
    from torchrl_demo.data.minari_io import export_minari, import_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    td = demo_episodes(n=3, T=10)
    save(tmp_path / "set", td)
    dataset = export_minari(tmp_path / "set", "fetchpush/scripted-test-v0")
    assert dataset.total_episodes == 3 and dataset.total_steps == 30
    import_minari("fetchpush/scripted-test-v0", tmp_path / "back")
    back, meta = load_demo_set(tmp_path / "back", task="FetchPush-v4")
    original, _ = load_demo_set(tmp_path / "set")
    assert meta["has_sim_state"] and meta["generator"]["dataset_id"] == "fetchpush/scripted-test-v0"
    for key in original.keys(include_nested=True, leaves_only=True):
        assert torch.equal(back[key], original[key]), key

    from torchrl.data.datasets import MinariExperienceReplay

    rb = MinariExperienceReplay(
        "fetchpush/scripted-test-v0", batch_size=8, load_from_local_minari=True, root=str(tmp_path / "torchrl")
    )
    sample = rb.sample()
    assert sample.shape == (8,) and ("observation", "desired_goal") in sample.keys(True)
