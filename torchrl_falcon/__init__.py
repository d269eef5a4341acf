"""torchrl-falcon: TD-FALCON (Tan & Xiao) as a TorchRL citizen.

The public API (everything a TorchRL loop needs)::

    from torchrl_falcon import FalconPolicy, FalconLoss, FalconCollector, FalconInputs
    from torchrl_falcon import TDFalcon, TDFalconConfig, FusionART, falcon_preset, FalconCycle
    from torchrl_falcon.envs import MinefieldEnv

The TorchRL-facing names (policy, loss, collector, transforms, presets) are imported on
first access (PEP 562), so ``import torchrl_falcon`` loads only the core networks and no
module imports the package root back (no import cycles).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from torchrl_falcon.exploration import EpsilonConfig, epsilon_greedy, masked_argmax
from torchrl_falcon.fusion_art import CapacityError, FusionART, LearnResult, Prediction
from torchrl_falcon.td_falcon import TDFalcon, TDFalconConfig, TDUpdate

if TYPE_CHECKING:
    from torchrl_falcon.collector import FalconCollector
    from torchrl_falcon.cycle import FalconCycle
    from torchrl_falcon.objectives import FalconLoss, FalconStepper
    from torchrl_falcon.policy import FalconPolicy
    from torchrl_falcon.presets import PRESETS, falcon_preset
    from torchrl_falcon.transforms import FalconInputs

# name -> module that defines it (imported on first access)
_LAZY = {
    "FalconPolicy": "torchrl_falcon.policy",
    "FalconLoss": "torchrl_falcon.objectives",
    "FalconStepper": "torchrl_falcon.objectives",
    "FalconCollector": "torchrl_falcon.collector",
    "FalconCycle": "torchrl_falcon.cycle",
    "FalconInputs": "torchrl_falcon.transforms",
    "falcon_preset": "torchrl_falcon.presets",
    "PRESETS": "torchrl_falcon.presets",
}

__all__ = [
    "PRESETS",
    "CapacityError",
    "EpsilonConfig",
    "FalconCollector",
    "FalconCycle",
    "FalconInputs",
    "FalconLoss",
    "FalconPolicy",
    "FalconStepper",
    "FusionART",
    "LearnResult",
    "Prediction",
    "TDFalcon",
    "TDFalconConfig",
    "TDUpdate",
    "epsilon_greedy",
    "falcon_preset",
    "masked_argmax",
]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'torchrl_falcon' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
