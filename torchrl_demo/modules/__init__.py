"""Networks (MLP and the attention actor for stacking), the in-network normaliser and exploration."""

from torchrl_demo.modules.attention import BlockAttentionNet
from torchrl_demo.modules.exploration import NOISE_TYPES, GoalExploration
from torchrl_demo.modules.mlp import mlp
from torchrl_demo.modules.networks import GoalActor, GoalCritic, QEnsemble, make_actor_critic
from torchrl_demo.modules.normalizer import RunningNormalizer

__all__ = [
    "BlockAttentionNet",
    "GoalActor",
    "GoalCritic",
    "GoalExploration",
    "QEnsemble",
    "NOISE_TYPES",
    "RunningNormalizer",
    "make_actor_critic",
    "mlp",
]
