"""Demonstration sets on disk, the fixed demonstration replay buffer, and batch mixing.

A demo set is a directory (format documented in ``demos/README.md``)::

    metadata.json   task, versions, counts, success rate, generator and its settings, seed, keys
    episodes/       a TensorDict memory map of batch size [num_episodes, episode_length]

stored without pickle. :func:`load_demo_set` validates everything before returning it.
"""

from __future__ import annotations

import json
import math
import warnings
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_demo.data.her import HERSampler
from torchrl_demo.envs.stack_layout import parse_stack_task, stack_n_blocks, stack_obs_dim

__all__ = [
    "FORMAT",
    "DemoSetError",
    "REQUIRED_KEYS",
    "SIM_STATE_KEYS",
    "save_demo_set",
    "load_demo_set",
    "check_demo_set_fits",
    "make_demo_buffer",
    "IS_DEMO_KEY",
]

FORMAT = "torchrl-demo/demos-v1"
IS_DEMO_KEY = "is_demo"
# key -> dtype; shapes are per step, checked against metadata["keys"] (and an env, if given).
REQUIRED_KEYS: dict[tuple, torch.dtype] = {
    ("observation",): torch.float32,
    ("achieved_goal",): torch.float32,
    ("desired_goal",): torch.float32,
    ("action",): torch.float32,
    ("next", "observation"): torch.float32,
    ("next", "achieved_goal"): torch.float32,
    ("next", "desired_goal"): torch.float32,
    ("next", "reward"): torch.float32,
    ("next", "done"): torch.bool,
    ("next", "terminated"): torch.bool,
    ("next", "truncated"): torch.bool,
    ("next", "is_success"): torch.float32,
}
# Needed to restart episodes from demo states; a set imported from elsewhere may lack them
# (metadata["has_sim_state"] says which).
SIM_STATE_KEYS: dict[tuple, torch.dtype] = {
    ("is_success",): torch.float32,
    ("sim_state",): torch.float64,
    ("sim_goal",): torch.float64,
    ("next", "sim_state"): torch.float64,
    ("next", "sim_goal"): torch.float64,
}


class DemoSetError(ValueError):
    """A demo set on disk is missing, malformed, or does not fit the env it is used with.

    Args:
        *args: as ``ValueError``: the message, which names the file, the entry and what was expected.

    Examples:
        >>> from torchrl_demo.data import DemoSetError, load_demo_set
        >>> try:
        ...     load_demo_set("no_such_demo_set")
        ... except DemoSetError as err:
        ...     print(isinstance(err, ValueError))
        True
    """


def _name(key: tuple) -> str:
    return ".".join(key)


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("gymnasium-robotics", "mujoco", "gymnasium", "torchrl"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def save_demo_set(
    path: str | Path,
    episodes: TensorDictBase,
    *,
    task: str,
    generator: dict[str, Any],
    seed: int | None,
    extra: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Writes ``episodes`` (``[num_episodes, T]`` with :data:`REQUIRED_KEYS`) as a demo set.

    Args:
        path: the demo set's directory (created).
        episodes: ``[num_episodes, T]`` with :data:`REQUIRED_KEYS`, and all or none of
            :data:`SIM_STATE_KEYS` (the states for resets to demonstration states).

    Keyword Args:
        task: the task id the episodes were recorded on (a stacking set's shapes must fit its block count).
        generator: the demonstrator and its settings, stored in the metadata.
        seed: the seed the episodes were collected with (None: unknown).
        extra: more metadata fields.
        overwrite: replace a non-empty ``path``; False (default): refuse with ``FileExistsError``.

    Returns:
        The metadata written to ``metadata.json``.
    """
    path = Path(path)
    if episodes.ndim != 2:
        raise DemoSetError(f"save_demo_set: episodes must be [num_episodes, T], got batch size {tuple(episodes.batch_size)}.")
    if path.exists() and any(path.iterdir()) and not overwrite:
        raise FileExistsError(f"save_demo_set: {path} exists and is not empty; pass overwrite=True to replace it.")
    # all simulator-state entries or none: a partial set would be silently dropped otherwise
    has_sim_state = any(k in _leaf_keys(episodes) for k in SIM_STATE_KEYS)
    keys = _check_entries(episodes, path, expected_shapes=None, with_sim_state=has_sim_state)
    _check_task_layout(task, keys, path)
    n_ep, T = episodes.shape
    success = episodes.get(("next", "is_success"))[:, -1]
    metadata = {
        "format": FORMAT,
        "task": task,
        "num_episodes": int(n_ep),
        "episode_length": int(T),
        "num_transitions": int(n_ep * T),
        "success_rate": float(success.float().mean()),
        "generator": generator,
        "seed": seed,
        "versions": _versions(),
        "has_sim_state": has_sim_state,
        "keys": keys,
        **(extra or {}),
    }
    path.mkdir(parents=True, exist_ok=True)
    episodes.select(*_expected(has_sim_state)).memmap(path / "episodes", num_threads=0)
    (path / "metadata.json").write_text(json.dumps(metadata, indent=2))
    return metadata


def _leaf_keys(td: TensorDictBase) -> set[tuple]:
    return {(k,) if isinstance(k, str) else tuple(k) for k in td.keys(include_nested=True, leaves_only=True)}


def _expected(with_sim_state: bool) -> dict[tuple, torch.dtype]:
    return {**REQUIRED_KEYS, **(SIM_STATE_KEYS if with_sim_state else {})}


def _check_entries(episodes: TensorDictBase, path: Path, expected_shapes: dict | None, with_sim_state: bool) -> dict[str, Any]:
    """Checks keys, dtypes, shapes and finiteness; returns ``{key: {"shape", "dtype"}}``."""
    expected = _expected(with_sim_state)
    present = _leaf_keys(episodes)
    missing = [_name(k) for k in expected if k not in present]
    if missing:
        raise DemoSetError(f"{path}: missing entries {missing}; a demo set needs {[_name(k) for k in expected]}.")
    keys = {}
    for key, dtype in expected.items():
        value = episodes.get(key)
        if value.dtype != dtype:
            raise DemoSetError(f"{path}: entry '{_name(key)}' has dtype {value.dtype}, expected {dtype}.")
        shape = list(value.shape[episodes.ndim :])
        if expected_shapes is not None and shape != expected_shapes.get(_name(key), {}).get("shape"):
            raise DemoSetError(
                f"{path}: entry '{_name(key)}' has per-step shape {shape}, expected "
                f"{expected_shapes.get(_name(key), {}).get('shape')}."
            )
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad = (~torch.isfinite(value)).nonzero()[0].tolist()
            raise DemoSetError(f"{path}: entry '{_name(key)}' has NaN or inf values (first at index {bad}).")
        keys[_name(key)] = {"shape": shape, "dtype": str(dtype).replace("torch.", "")}
    return keys


def _stack_blocks(task: str) -> tuple[int, str] | None:
    try:
        return parse_stack_task(task)
    except ValueError:
        return None


def _stack_mismatch(recorded: str, used: str) -> str:
    """What differs between two stacking tasks, for an error message ('' if not both stacking)."""
    a, b = _stack_blocks(recorded), _stack_blocks(used)
    if a is None or b is None:
        return ""
    if a[0] != b[0]:
        return f" (a {a[0]}-block demo set, the task has {b[0]} blocks)"
    return f" (the same {a[0]} blocks and world, but its recorded rewards are {a[1]} ones)"


def _env_block_mismatch(task: str, obs_shape) -> str:
    """', the env has M blocks' when a stacking set meets a stacking env of another block count."""
    recorded = _stack_blocks(task)
    try:
        n_env = stack_n_blocks(int(obs_shape[-1]))
    except (ValueError, IndexError):
        return ""
    if recorded is None or n_env == recorded[0]:
        return ""
    return f" (a {recorded[0]}-block demo set, the env has {n_env} blocks)"


def _check_task_layout(task: str, keys: dict[str, Any], where: Path) -> None:
    """For a stacking task, the per-step shapes its layout fixes (``10 + 15 N`` observations,
    ``3 N`` goals, 4 actions): a set whose block count does not match its task is refused."""
    parsed = _stack_blocks(task)
    if parsed is None:
        return
    n = parsed[0]
    layout = {"observation": [stack_obs_dim(n)], "achieved_goal": [3 * n], "desired_goal": [3 * n], "action": [4]}
    for key, shape in [*layout.items(), *((f"next.{k}", v) for k, v in layout.items() if k != "action")]:
        entry = keys.get(key) if isinstance(keys, dict) else None  # malformed metadata is reported later
        have = entry.get("shape") if isinstance(entry, dict) else None
        if have is not None and list(have) != shape:
            raise DemoSetError(
                f"{where}: entry '{key}' has per-step shape {list(have)}, but {task} ({n} blocks) has {shape}; "
                "the demo set's block count does not match its task."
            )


def load_demo_set(path: str | Path, *, task: str | None = None, env=None) -> tuple[TensorDict, dict[str, Any]]:
    """Loads and validates a demo set; returns ``(episodes [num_episodes, T], metadata)``.

    Args:
        path: the demo set's directory.

    Keyword Args:
        task: the task the set must be of (None: any).
        env: an env whose observation, goal and action shapes the set must have (None: not checked).

    Returns:
        ``(episodes, metadata)``: the episodes in memory (a ``TensorDict`` ``[num_episodes, T]``) and the
        contents of ``metadata.json``.

    Raises :class:`DemoSetError` naming the file, the entry and what was expected for: a missing
    or unreadable ``metadata.json``, another format, another task than ``task`` (for stacking
    tasks the message says whether the block count or the reward differs), a stacking set whose
    shapes do not fit its block count, missing or truncated data files, counts that disagree with
    the metadata, missing entries, wrong dtypes or shapes (against the metadata and, if ``env`` is
    given, the env's specs), NaN/inf values.
    Library versions that differ from the recording's give a warning.
    """
    path = Path(path)
    meta_file = path / "metadata.json"
    if not meta_file.exists():
        raise DemoSetError(f"{meta_file}: not found; is {path} a demo set (demos/README.md)?")
    try:
        metadata = json.loads(meta_file.read_text())
    except json.JSONDecodeError as err:
        raise DemoSetError(f"{meta_file}: not valid JSON ({err}).") from None
    for field in ("format", "task", "num_episodes", "episode_length", "keys", "versions", "has_sim_state"):
        if field not in metadata:
            raise DemoSetError(f"{meta_file}: missing field '{field}'.")
    if metadata["format"] != FORMAT:
        raise DemoSetError(f"{meta_file}: format {metadata['format']!r}, expected {FORMAT!r}.")
    if task is not None and metadata["task"] != task:
        raise DemoSetError(
            f"{meta_file}: demos of task {metadata['task']!r}, but they are used with {task!r}"
            f"{_stack_mismatch(metadata['task'], task)}."
        )
    _check_task_layout(metadata["task"], metadata["keys"], meta_file)
    for pkg, recorded in metadata["versions"].items():
        installed = _versions().get(pkg)
        if installed is not None and installed != recorded:
            warnings.warn(
                f"{meta_file}: recorded with {pkg} {recorded}, running {installed}; simulator states may not replay exactly.",
                stacklevel=2,
            )
    data_dir = path / "episodes"
    if not data_dir.exists():
        raise DemoSetError(f"{data_dir}: not found (the demo data directory).")
    # tensordict's loader silently zero-extends a truncated file: check sizes before loading
    steps = int(metadata["num_episodes"]) * int(metadata["episode_length"])
    for key, dtype in _expected(bool(metadata["has_sim_state"])).items():
        file = data_dir.joinpath(*key[:-1], key[-1] + ".memmap")
        entry = metadata["keys"].get(_name(key))
        if entry is None:
            raise DemoSetError(f"{meta_file}: 'keys' lacks entry '{_name(key)}'.")
        if not file.exists():
            raise DemoSetError(f"{file}: not found (entry '{_name(key)}').")
        need = steps * math.prod(entry["shape"]) * torch.empty((), dtype=dtype).element_size()
        have = file.stat().st_size
        if have != need:
            raise DemoSetError(
                f"{file}: {have} bytes, entry '{_name(key)}' needs {need} ({metadata['num_episodes']} episodes x "
                f"{metadata['episode_length']} steps x {entry['shape']} {entry['dtype']}); the file is truncated or "
                "does not match metadata.json."
            )
    try:
        episodes = TensorDict.load_memmap(data_dir)
    except Exception as err:  # truncated or corrupted memory maps surface as various errors
        raise DemoSetError(f"{data_dir}: cannot be read ({type(err).__name__}: {err}); the files may be truncated.") from None
    expected = (metadata["num_episodes"], metadata["episode_length"])
    if tuple(episodes.batch_size) != expected:
        raise DemoSetError(f"{data_dir}: holds {tuple(episodes.batch_size)} [episodes, steps], metadata says {expected}.")
    _check_entries(episodes, data_dir, expected_shapes=metadata["keys"], with_sim_state=bool(metadata["has_sim_state"]))
    if env is not None:
        check_demo_set_fits(path, metadata, env)
    return episodes.clone(), metadata  # in memory: the files are never written through


def check_demo_set_fits(path: str | Path, metadata: dict[str, Any], env) -> None:
    """Raises :class:`DemoSetError` unless the per-step shapes of a demo set (its ``metadata``, as
    :func:`load_demo_set` returns it) are the ones ``env`` gives and takes.

    Args:
        path: the demo set's directory (named in the message).
        metadata: its metadata.
        env: a TorchRL env with ``observation``, ``achieved_goal`` and ``desired_goal`` entries.
    """
    data_dir = Path(path) / "episodes"
    spec = env.observation_spec_unbatched if hasattr(env, "observation_spec_unbatched") else env.observation_spec
    act = env.action_spec_unbatched if hasattr(env, "action_spec_unbatched") else env.action_spec
    for key in ("observation", "achieved_goal", "desired_goal"):
        if list(spec[key].shape) != metadata["keys"][key]["shape"]:
            raise DemoSetError(
                f"{data_dir}: entry '{key}' has per-step shape {metadata['keys'][key]['shape']}, the env "
                f"gives {list(spec[key].shape)}{_env_block_mismatch(metadata['task'], spec['observation'].shape)}."
            )
    if list(act.shape) != metadata["keys"]["action"]["shape"]:
        raise DemoSetError(
            f"{data_dir}: entry 'action' has per-step shape {metadata['keys']['action']['shape']}, the env "
            f"takes {list(act.shape)}."
        )


def make_demo_buffer(
    episodes: TensorDictBase,
    reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    *,
    batch_size: int,
    strategy: str = "future",
    k: float = 4,
    return_gamma: float | None = None,
    generator: torch.Generator | None = None,
) -> TensorDictReplayBuffer:
    """A buffer holding exactly the demo transitions, relabelled by a :class:`HERSampler`.

    Rows get ``is_demo = True``. The storage has exactly the demos' size and the buffer is filled
    once; agent data goes to its own buffer, so demos are never overwritten.

    Args:
        episodes: ``[num_episodes, T]`` (as loaded) or flat whole episodes.
        reward_fn: the goal reward HER recomputes, ``reward_fn(achieved_goal, desired_goal)``.

    Keyword Args:
        batch_size: rows per ``sample()``.
        strategy, k, return_gamma: the :class:`HERSampler`'s (``return_gamma``: each row's return, for
            ``GoalDDPGLoss(q_filter_return=True)``).
        generator: the ``torch.Generator`` of its sampling and relabelling (None: torch's global one).

    Returns:
        A ``TensorDictReplayBuffer`` over a ``LazyTensorStorage`` of the demo rows (:data:`REQUIRED_KEYS`
        and ``is_demo``).
    """
    flat = episodes.reshape(-1) if episodes.ndim == 2 else episodes
    flat = flat.select(*REQUIRED_KEYS).clone()  # simulator states are for resets, not for replay
    flat.set(IS_DEMO_KEY, torch.ones(flat.shape[0], dtype=torch.bool))
    sampler = HERSampler(reward_fn, strategy=strategy, k=k, return_gamma=return_gamma)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(flat.shape[0]), sampler=sampler, batch_size=batch_size, generator=generator
    )
    buffer.extend(flat)
    return buffer
