"""Export demo sets to Minari (Farama's offline-RL dataset format) and import them back.

Optional: needs ``pip install -e '.[minari]'``. Minari stores per episode ``T + 1`` observations
(a dict with ``observation``, ``achieved_goal``, ``desired_goal``), ``T`` actions, rewards,
terminations and truncations, and ``T + 1`` infos; we put ``is_success`` and, when the set has
them, the simulator states ``sim_state`` / ``sim_goal`` in the infos, so an exported set comes
back identical. Datasets live under ``$MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``),
where ``torchrl.data.MinariExperienceReplay`` and other Minari users find them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_demo.data.demos import DemoSetError, load_demo_set, save_demo_set
from torchrl_demo.envs.fetch import register_fetch_envs

__all__ = ["export_minari", "import_minari"]

_OBS = ("observation", "achieved_goal", "desired_goal")


def _minari():
    try:
        import minari  # noqa: PLC0415 (optional extra)
        from minari.data_collector.episode_buffer import EpisodeBuffer  # noqa: PLC0415 (optional extra)
    except ImportError as err:
        raise ImportError("Minari export/import needs the optional extra: pip install -e '.[minari]'") from err
    return minari, EpisodeBuffer


def export_minari(demo_dir: str | Path, dataset_id: str, *, author: str = "torchrl-demo", description: str | None = None):
    """Writes the demo set in ``demo_dir`` as the local Minari dataset ``dataset_id``.

    Args:
        demo_dir: a demo set (:func:`~torchrl_demo.data.load_demo_set` validates it).
        dataset_id: the Minari dataset id.

    Keyword Args:
        author: the dataset's author.
        description: its description (None: the task and the set's success rate).

    Returns:
        The ``minari.MinariDataset`` that ``minari.create_dataset_from_buffers`` returns.
    """
    minari, EpisodeBuffer = _minari()
    episodes, meta = load_demo_set(demo_dir)
    buffers = []
    for i in range(episodes.shape[0]):
        ep = episodes[i]
        obs = {k: np.concatenate([ep[k].numpy(), ep["next", k][-1:].numpy()]) for k in _OBS}
        infos: dict[str, Any] = {}
        if meta["has_sim_state"]:
            for key in ("is_success", "sim_state", "sim_goal"):
                infos[key] = np.concatenate([ep[key].numpy(), ep["next", key][-1:].numpy()])
        buffers.append(
            EpisodeBuffer(
                id=i,
                seed=None,
                observations=obs,
                actions=ep["action"].numpy(),
                rewards=ep["next", "reward"][:, 0].numpy(),
                terminations=ep["next", "terminated"][:, 0].numpy(),
                truncations=ep["next", "truncated"][:, 0].numpy(),
                infos=infos or None,
            )
        )
    register_fetch_envs()
    env = gym.make(meta["task"])
    try:
        return minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            env=env,
            algorithm_name=meta.get("generator", {}).get("name", "unknown"),
            author=author,
            description=description or f"torchrl-demo demo set of {meta['task']} (success rate {meta['success_rate']:.2f})",
        )
    finally:
        env.close()


def import_minari(dataset_id: str, out_dir: str | Path, *, task: str | None = None, overwrite: bool = False) -> dict:
    """Converts the local Minari dataset ``dataset_id`` into a demo set in ``out_dir``.

    Every episode must have the same length (the demo set is ``[num_episodes, T]``); ``is_success``
    must be in the infos; simulator states are kept if present.

    Args:
        dataset_id: the local Minari dataset.
        out_dir: the demo set's directory.

    Keyword Args:
        task: the demo set's task; None: the dataset's env id.
        overwrite: replace a non-empty ``out_dir``.

    Returns:
        The metadata written (:func:`~torchrl_demo.data.save_demo_set`).
    """
    minari, _ = _minari()
    dataset = minari.load_dataset(dataset_id)
    task = task or dataset.spec.env_spec.id
    episodes = []
    for ep in dataset.iterate_episodes():
        if not isinstance(ep.observations, dict) or any(k not in ep.observations for k in _OBS):
            raise DemoSetError(f"Minari dataset {dataset_id!r}: observations must be a dict with keys {_OBS}.")
        infos = ep.infos or {}
        if "is_success" not in infos:
            raise DemoSetError(f"Minari dataset {dataset_id!r}, episode {ep.id}: infos lack 'is_success'.")
        T = len(ep.actions)
        f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
        term = torch.as_tensor(np.asarray(ep.terminations), dtype=torch.bool).reshape(T, 1)
        trunc = torch.as_tensor(np.asarray(ep.truncations), dtype=torch.bool).reshape(T, 1)
        done = term | trunc
        done[-1] = True  # the episode ends here, whatever the flags say
        data: dict[str, Any] = {k: f32(ep.observations[k][:-1]) for k in _OBS}
        data["action"] = f32(ep.actions)
        nxt: dict[str, Any] = {k: f32(ep.observations[k][1:]) for k in _OBS}
        nxt.update(
            reward=f32(ep.rewards).reshape(T, 1),
            terminated=term,
            truncated=trunc,
            done=done,
            is_success=f32(infos["is_success"][1:]),
        )
        if all(k in infos for k in ("sim_state", "sim_goal")):
            data["is_success"] = f32(infos["is_success"][:-1])
            for key in ("sim_state", "sim_goal"):
                value = torch.as_tensor(np.asarray(infos[key]), dtype=torch.float64)
                data[key], nxt[key] = value[:-1], value[1:]
        data["next"] = nxt
        episodes.append(TensorDict(data, batch_size=[T]))
    lengths = {e.shape[0] for e in episodes}
    if len(lengths) != 1:
        raise DemoSetError(f"Minari dataset {dataset_id!r}: episodes of lengths {sorted(lengths)}; a demo set needs one length.")
    return save_demo_set(
        out_dir,
        torch.stack(episodes),
        task=task,
        generator={"name": "minari", "dataset_id": dataset_id},
        seed=None,
        overwrite=overwrite,
    )
