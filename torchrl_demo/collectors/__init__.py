"""Collectors configured for whole episodes: TorchRL's ``RayCollector`` over one or many machines (Ray is optional)."""

from torchrl_demo.collectors.ray import (
    check_ray_address,
    make_ray_collector,
    ray_init_config,
    worker_env_fns,
    worker_explore_seeds,
)

__all__ = ["check_ray_address", "make_ray_collector", "ray_init_config", "worker_env_fns", "worker_explore_seeds"]
