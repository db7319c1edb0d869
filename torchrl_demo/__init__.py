"""torchrl-demo: learning from demonstrations for goal-conditioned control, on TorchRL."""

__version__ = "0.1.0"
