"""V2X-WAM model: scene encoding, communication, fusion, planning, world model, refinement.

One module per paper section (docs/DESIGN.md section 2): encoder (3.2.1), comm and fusion (3.2.2),
latent (3.2.3), planner (3.3), world (3.4), refine (3.5.1-2) and wam (the whole model).
"""
from .comm import dequantize_int8, message_nbytes, quantize_int8
from .refine import route_gradient
from .wam import V2XWAM, SceneEncoder, validate_batch
from .world import warp_bev

__all__ = ["quantize_int8", "dequantize_int8", "message_nbytes", "route_gradient", "warp_bev",
           "V2XWAM", "SceneEncoder", "validate_batch"]
