"""Collection on Ray (one machine or many) through TorchRL's own ``RayCollector``.

:func:`make_ray_collector` returns a configured :class:`torchrl.collectors.distributed.RayCollector`:
``num_workers`` Ray actors, each running a TorchRL ``Collector`` over its own batched Fetch env,
feeding a learner that stays in this process (it writes the HER buffer, updates, and sends the
weights back with ``update_policy_weights_()``). No RPC of our own: batches come back through
Ray's object store, weights go out through TorchRL's ``RayWeightSyncScheme`` (a gloo process group
between this process, rank 0, and the actors).

The collector is built in **sync** mode: each batch asks every worker for ``frames_per_batch /
num_workers`` env steps and waits for all of them, so every batch has exactly ``frames_per_batch`` env
steps (the configured updates per env step hold exactly) and holds whole episodes when
``frames_per_batch`` is a multiple of ``num_workers x episode_frames`` (required here; Fetch episodes
have a fixed length and never terminate early). The next batch is requested only when the learner asks
for it, after its update and ``update_policy_weights_()``: every step of batch ``k+1`` is taken with the
weights after update ``k``, **no policy lag**, as with the in-process collector. The price: the learner
and the workers take turns (the workers run in parallel with each other, not with the learner). Why not
async mode: docs/ray.md, "Sync and async mode".

Streams: every worker must draw its own tasks and its own exploration noise. The caller gives
one env constructor per worker (:func:`worker_env_fns`: worker ``w`` gets the copies
``w*n .. w*n+n-1`` of ``SeedTree.env_seeds("train_env", ...)``), and one exploration seed per
worker (:func:`worker_explore_seeds`): the policy is pickled to the workers, so a
``torch.Generator`` inside it would otherwise reach every worker in the same state and draw the
same noise on every one of them.

Weights: ``update_policy_weights_()`` sends ``TensorDict.from_module(policy)``, parameters **and
buffers**, so the actor's :class:`~torchrl_demo.modules.RunningNormalizer` statistics travel with
its weights (tests/collectors/test_ray.py checks the workers' actions against the learner's actor).
"""

from __future__ import annotations

import functools
import os
import re
import socket
from collections.abc import Callable, Sequence

import torch
from torch import nn
from torchrl.collectors.distributed import RayCollector
from torchrl.envs import EnvBase

from torchrl_demo.envs import make_fetch_env
from torchrl_demo.trainers import SeedTree

__all__ = ["check_ray_address", "make_ray_collector", "ray_init_config", "worker_env_fns", "worker_explore_seeds"]

_ADDRESS = re.compile(r"^(auto|ray://[^\s:/]+:\d+|[^\s:/]+:\d+)$")


def ray_init_config(address: str | None, *, num_cpus: int, log_to_driver: bool = False) -> dict:
    """The ``ray.init`` keyword arguments for ``address``.

    Args:
        address: ``None``: a new head on this machine only (``address="local"``: never an existing
            cluster found through ``RAY_ADDRESS``), ``num_cpus`` CPU slots, no dashboard (and
            :func:`make_ray_collector` turns usage reports off); its peers talk over this machine's own
            address, not only the loopback interface (docs/ray.md, "One machine"). Otherwise ``"auto"``
            (the cluster this machine belongs to, started with ``ray start``), ``"HOST:PORT"`` (its
            head's GCS, usually port 6379) or ``"ray://HOST:PORT"`` (Ray Client, usually port 10001).

    Keyword Args:
        num_cpus: CPU slots of a local head (>= 1; not used with an address).
        log_to_driver: False: the workers' stdout/stderr stay in Ray's session logs
            (``/tmp/ray/session_latest/logs``); Ray prefixes each forwarded line with the actor's repr,
            which for a TorchRL collector spans some 30 lines. Errors still reach the learner as exceptions.

    Returns:
        A dict of ``ray.init`` keyword arguments. Raises ``ValueError`` for a malformed address.

    Examples:
        >>> from torchrl_demo.collectors import ray_init_config
        >>> ray_init_config(None, num_cpus=3)["address"]
        'local'
        >>> ray_init_config("auto", num_cpus=1)
        {'address': 'auto', 'log_to_driver': False}
    """
    if address is None:
        if num_cpus < 1:
            raise ValueError(f"ray_init_config: num_cpus must be >= 1, got {num_cpus}.")
        return dict(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=log_to_driver)
    if not isinstance(address, str) or not _ADDRESS.match(address):
        raise ValueError(
            f"Ray address {address!r}: expected 'auto', 'HOST:PORT' (the head's GCS, e.g. 10.0.0.1:6379) or "
            "'ray://HOST:PORT' (Ray Client, e.g. ray://10.0.0.1:10001); leave it unset for a local head."
        )
    return dict(address=address, log_to_driver=log_to_driver)


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Raises ValueError unless ``address`` is well formed and, for ``HOST:PORT`` and
    ``ray://HOST:PORT``, something accepts a TCP connection there within ``timeout`` seconds (checked
    before any worker is started, so a wrong address is one line, not a hang in ``ray.init``).

    Args:
        address: ``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"`` (:func:`ray_init_config`).
        timeout: seconds to wait for the TCP connection.
    """
    ray_init_config(address, num_cpus=1)  # the form
    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise ValueError(
            f"no Ray head answers at {host}:{port} ({err.strerror or err}); start one with "
            "`ray start --head` or pass the address it printed"
        ) from None


def worker_env_fns(
    task: str, *, seeds: SeedTree, num_workers: int, num_envs: int, segment: int = 0, demo_reset=None, **env_kwargs
) -> list[Callable[[], EnvBase]]:
    """One picklable env constructor per worker: ``make_fetch_env(task, num_envs=num_envs, ...)``
    whose copies are seeded with the streams ``("train_env", segment, w * num_envs + i)``.

    The copy ranges of the workers are disjoint, so no two envs of the run share a stream; with one
    worker they are the in-process collector's (copies ``0 .. num_envs - 1``).

    Args:
        task: the Fetch or stacking task (:func:`~torchrl_demo.envs.make_fetch_env`).

    Keyword Args:
        seeds: the run's :class:`~torchrl_demo.trainers.SeedTree`.
        num_workers: constructors to return (>= 1).
        num_envs: env copies per worker (>= 1).
        segment: the run segment of the streams (0 for a fresh run).
        demo_reset: a :class:`~torchrl_demo.envs.DemoStateReset`; worker ``w`` gets
            ``demo_reset.for_worker(w)``, its own stream of reset choices.
        **env_kwargs: go to ``make_fetch_env`` as they are.

    Returns:
        ``num_workers`` ``functools.partial`` objects, each building one worker's env.
    """
    if num_workers < 1 or num_envs < 1:
        raise ValueError(f"worker_env_fns: num_workers and num_envs must be >= 1, got {num_workers}, {num_envs}.")
    streams = seeds.env_seeds("train_env", num_workers * num_envs, segment)
    return [
        functools.partial(
            make_fetch_env,
            task,
            num_envs=num_envs,
            seed=streams[w * num_envs : (w + 1) * num_envs],
            demo_reset=None if demo_reset is None else demo_reset.for_worker(w),
            **env_kwargs,
        )
        for w in range(num_workers)
    ]


def worker_explore_seeds(seeds: SeedTree, num_workers: int, segment: int = 0) -> list[int]:
    """One exploration seed per worker: the streams ``("explore", segment, w)`` (worker 0 gets the
    in-process run's stream, ``SeedTree.generator("explore", segment)``).

    Args:
        seeds: the run's :class:`~torchrl_demo.trainers.SeedTree`.
        num_workers: seeds to return.
        segment: the run segment of the streams.

    Returns:
        ``num_workers`` ints, for :func:`make_ray_collector`'s ``explore_seeds``.

    Examples:
        >>> from torchrl_demo.collectors import worker_explore_seeds
        >>> from torchrl_demo.trainers import SeedTree
        >>> len(set(worker_explore_seeds(SeedTree(0), 3)))
        3
    """
    return [seeds.int_seed("explore", segment, w) for w in range(num_workers)]


def _generator_paths(policy: nn.Module) -> list[str]:
    """Dotted paths (from the policy) of the submodules that draw from a ``torch.Generator`` attribute."""
    return [name for name, m in policy.named_modules() if isinstance(getattr(m, "generator", None), torch.Generator)]


def _in_worker(make_env: Callable[[], EnvBase], torch_threads: int) -> EnvBase:
    """Runs in the Ray actor, before its collector exists: its torch thread count, subnormals flushed (as a
    learner on the CPU does), then its env."""
    torch.set_num_threads(torch_threads)
    torch.set_flush_denormal(True)
    return make_env()


def make_ray_collector(
    create_env_fn: Sequence[Callable[[], EnvBase]],
    policy: nn.Module,
    *,
    frames_per_batch: int,
    total_frames: int,
    num_workers: int,
    episode_frames: int,
    address: str | None = None,
    num_cpus_per_worker: int = 1,
    torch_threads: int = 1,
    explore_seeds: Sequence[int] | None = None,
    log_to_driver: bool = False,
) -> RayCollector:
    """A sync :class:`~torchrl.collectors.distributed.RayCollector` yielding batches of whole episodes.

    Args:
        create_env_fn: one picklable env constructor per worker, each with its own seeds
            (:func:`worker_env_fns`).
        policy: the (exploring) policy, on the CPU; its parameters and buffers are what
            ``update_policy_weights_()`` sends.

    Keyword Args:
        frames_per_batch: env steps per batch, over all workers; a multiple of
            ``num_workers * episode_frames``.
        total_frames: env steps after which the iterator stops, > 0 (``RayCollector`` yields nothing
            for ``-1``: docs/ray.md, "Sync and async mode").
        num_workers: Ray actors, one per ``create_env_fn``.
        episode_frames: env steps of one round of whole episodes of one worker's env: its batch
            size times the episode length (``n_envs * 50`` on Fetch).
        address: ``None`` starts a local head (``num_workers * num_cpus_per_worker + 1`` CPU
            slots: the workers' and one for the learner's process, which Ray does not schedule);
            else ``"auto"``, ``"HOST:6379"`` or ``"ray://HOST:10001"`` of a running cluster. A
            process already connected to Ray keeps that runtime, whatever ``address`` says.
        num_cpus_per_worker: CPU slots each actor reserves (Ray places actors by them).
        torch_threads: ``torch.set_num_threads`` in each actor.
        explore_seeds: one seed per worker for the policy's ``torch.Generator`` (its exploration,
            :func:`worker_explore_seeds`); required when the policy holds one and there are
            several workers, which would all draw the same noise from the pickled copy.
        log_to_driver: forward the workers' output to this process (:func:`ray_init_config`).

    Returns:
        The ``RayCollector``, its weights sent once already (so the one-time weight-sync setup is paid
        before the first batch). A local head started here is shut down by the collector's
        ``shutdown()``; a runtime this process was already connected to is left running.
    """
    import ray  # noqa: PLC0415 (optional extra)

    create_env_fn = list(create_env_fn)
    if num_workers < 1:
        raise ValueError(f"make_ray_collector: num_workers must be >= 1, got {num_workers}.")
    if len(create_env_fn) != num_workers:
        raise ValueError(
            f"make_ray_collector: got {len(create_env_fn)} env constructors for num_workers={num_workers}; give one "
            "per worker, each with its own seeds (worker_env_fns)."
        )
    if episode_frames < 1 or frames_per_batch < 1 or frames_per_batch % (num_workers * episode_frames):
        raise ValueError(
            f"make_ray_collector: frames_per_batch={frames_per_batch} must be a positive multiple of num_workers x "
            f"episode_frames = {num_workers} x {episode_frames}, so that every worker returns whole episodes."
        )
    if total_frames < 1:
        raise ValueError(f"make_ray_collector: total_frames must be >= 1, got {total_frames}.")
    if num_cpus_per_worker < 1 or torch_threads < 1:
        raise ValueError(
            f"make_ray_collector: num_cpus_per_worker and torch_threads must be >= 1, got {num_cpus_per_worker}, {torch_threads}."
        )
    devices = sorted({str(t.device) for t in (*policy.parameters(), *policy.buffers())} - {"cpu"})
    if devices:
        raise ValueError(
            f"make_ray_collector: the policy has tensors on {devices}; the workers run it on the CPU next to their envs "
            "(and hold no GPU). Give a CPU copy of the learner's policy, and before each update_policy_weights_() "
            "copy the learner's state into it (cpu_policy.load_state_dict(learner_policy.state_dict()))."
        )
    paths = _generator_paths(policy)
    if explore_seeds is not None:
        explore_seeds = [int(s) for s in explore_seeds]
        if len(explore_seeds) != num_workers:
            raise ValueError(f"make_ray_collector: got {len(explore_seeds)} explore_seeds for num_workers={num_workers}.")
        if len(paths) != 1:
            raise ValueError(
                f"make_ray_collector: explore_seeds seed the policy's one torch.Generator; it holds {len(paths)} "
                f"({', '.join(paths) or 'none'})."
            )
    elif paths and num_workers > 1:
        raise ValueError(
            f"make_ray_collector: the policy draws from a torch.Generator ({', '.join(paths)}) that would reach all "
            f"{num_workers} workers in one state (the same noise on every worker); pass explore_seeds "
            "(worker_explore_seeds)."
        )
    init = ray_init_config(address, num_cpus=num_workers * num_cpus_per_worker + 1, log_to_driver=log_to_driver)
    if address is None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # a local head reports nothing anywhere
    collector = RayCollector(
        [functools.partial(_in_worker, fn, torch_threads) for fn in create_env_fn],
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        sync=True,  # whole episodes, exact frames per batch, no policy lag (module docstring)
        ray_init_config=init,  # used only if this process is not connected to Ray yet
        remote_configs={"num_cpus": num_cpus_per_worker},
        # the learner owns the policy; the workers must not add env transforms to it
        collector_kwargs={"auto_register_policy_transforms": False},
    )
    try:
        if explore_seeds is not None:
            # each actor's copy of each generator gets the worker's own stream (the collector keeps the policy
            # object as given: the paths are the same there)
            ray.get(
                [
                    worker.cascade_execute.remote(f"policy.{paths[0]}.generator.manual_seed", seed)
                    for worker, seed in zip(collector.remote_collectors, explore_seeds)
                ]
            )
        collector.update_policy_weights_()
    except BaseException:
        collector.shutdown()
        raise
    return collector
