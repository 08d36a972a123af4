"""v2xwam_lite: an educational, faithful PyTorch reproduction of V2X-WAM."""
from .config import AugmentConfig, GridConfig, LossWeights, ModelConfig, TrainConfig
from .geometry import BEVGrid

__version__ = "0.1.0"
__all__ = ["AugmentConfig", "GridConfig", "LossWeights", "ModelConfig", "TrainConfig", "BEVGrid", "V2XWAM"]


def __getattr__(name):
    # The model imports torch.nn modules; load it on first use so config-only imports stay light.
    if name == "V2XWAM":
        from .model.wam import V2XWAM
        return V2XWAM
    raise AttributeError(name)
