"""torchrl-falcon: TD-FALCON (Tan & Xiao) as a TorchRL citizen."""

from torchrl_falcon.exploration import EpsilonConfig, epsilon_greedy, masked_argmax
from torchrl_falcon.fusion_art import CapacityError, FusionART, LearnResult, Prediction
from torchrl_falcon.td_falcon import TDFalcon, TDFalconConfig, TDUpdate

__all__ = [
    "CapacityError",
    "EpsilonConfig",
    "FusionART",
    "LearnResult",
    "Prediction",
    "TDFalcon",
    "TDFalconConfig",
    "TDUpdate",
    "epsilon_greedy",
    "masked_argmax",
]
__version__ = "0.1.0"
