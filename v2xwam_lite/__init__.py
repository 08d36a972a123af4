"""v2xwam_lite: an educational, faithful PyTorch reproduction of V2X-WAM."""
from .config import AugmentConfig, GridConfig, LossWeights, ModelConfig, TrainConfig
from .geometry import BEVGrid
from .model.wam import V2XWAM

__version__ = "0.1.0"
__all__ = ["AugmentConfig", "GridConfig", "LossWeights", "ModelConfig", "TrainConfig", "BEVGrid", "V2XWAM"]
