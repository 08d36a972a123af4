"""V2X-WAM: f_scene, f_plan, f_world and f_ref wired as eq:wam_factorization.

    Z               = f_scene(X_t)
    P^(0), A-hat, Q = f_plan(G(Z), v_t)
    O, V, W         = f_world(F^w, F^h, z_bar, G(P^(0)), G(A-hat))
    P-hat           = f_ref(P^(0), Q, G(W))

G is the gradient-routing operator (eq:gradient_routing): identity forward, gradient scaled by
``alpha_scene_plan`` on Z entering the planner, ``alpha_action_world`` on the plan entering the
world model and ``alpha_world_action`` on the world tokens entering the refiner. The world
model reads the spatial scene features F^w, F^h (built inside f_scene from the same
cooperative encoding as Z) and the pooled latent z_bar.

Ablation switches (``ModelConfig``): ``use_infra`` False builds no infrastructure branch at all
(the output does not depend on the infrastructure inputs, ``message_bytes`` is 0);
``coupling`` False gives P-hat = P^(0) and no action conditioning (world.py and refine.py read
it); ``action_conditioning`` and ``flow_transport`` are handled in world.py; ``reliability``,
``temporal`` and ``dense_fusion`` in the scene modules.
"""
from __future__ import annotations

from typing import Iterator

import torch
import torch.nn as nn

from ..config import ModelConfig
from ..contract import validate_batch  # the batch contract; importable from here as before
from .comm import V2XChannel, config_message_nbytes
from .encoder import AgentEncoder
from .fusion import (
    HighResFeature,
    MapEncoder,
    SceneFusion,
    SpatialReliability,
    WorldFeature,
    effective_message,
    normalize_pair_geometry,
    pair_kappa,
)
from .latent import ConditionTokens, SceneResampler, SceneTokenizer
from .planner import MultimodalPlanner, action_sequence
from .refine import Refiner, route_gradient
from .world import WorldModel


# --------------------------------------------------------------------------- f_scene
class SceneEncoder(nn.Module):
    """f_scene of eq:wam_factorization: reliability-aware cooperative scene encoding (Sec. 3.2).

    Returns the scene latents Z and the spatial features the world model reads (F^w, F^h),
    with the reliability maps and the transmitted message.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.agents = AgentEncoder(cfg)
        self.map_encoder = MapEncoder(cfg)
        if cfg.use_infra:
            self.channel = V2XChannel(cfg)
            if cfg.reliability:
                self.spatial_reliability = SpatialReliability(cfg.bev_channels)
        self.fusion = SceneFusion(cfg.bev_channels, cfg.use_infra)
        self.world_feature = WorldFeature(cfg)
        self.high_res = HighResFeature(cfg)
        self.tokenizer = SceneTokenizer(cfg)
        self.conditions = ConditionTokens(cfg)
        self.resampler = SceneResampler(cfg)

    def world_feature_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters used only by the world branch: F^w (f_geo, eta_w), the F^h fusion and its stem."""
        for module in (self.world_feature, self.high_res, self.agents.bev.hr_stem):
            yield from module.parameters()

    def communicate(self, enc: dict, batch: dict) -> dict:
        """Message, quantization, decoding and reliability: C~ = R * C^d (eq:effective_message)."""
        b, (h, w) = enc["E"].shape[0], self.cfg.feat_size
        if not self.cfg.use_infra:
            zeros = enc["E"].new_zeros(b, 1, h, w)
            return dict(C_eff=None, reliability=zeros, reliability_total=zeros, kappa=zeros[:, 0, 0, 0],
                        message_q=None, message_scales=None)
        msg = self.channel(enc["I"])  # C^i -> q, scales -> C^d
        valid, c_dec = batch["infra_valid"], msg["C_d"]
        if self.cfg.reliability:
            r_spa, kappa = self.spatial_reliability(enc["G_e"], c_dec), pair_kappa(batch["pair_geometry"])
        else:  # "w/o Reliability": R = 1, neither kappa nor R_spa
            r_spa, kappa = c_dec.new_ones(b, 1, h, w), c_dec.new_ones(b)
        c_eff, r = effective_message(c_dec, r_spa, kappa, valid, self.cfg.reliability)
        return dict(C_eff=c_eff, reliability=r_spa, reliability_total=r, kappa=kappa,
                    message_q=msg["q"], message_scales=msg["scales"])

    def geometry_condition(self, batch: dict) -> torch.Tensor:
        """Normalized g_t for the condition token; zero ego-only or where no message arrived."""
        b = batch["ego_state"].shape[0]
        if not self.cfg.use_infra:
            return batch["ego_state"].new_zeros(b, 6)
        g = normalize_pair_geometry(batch["pair_geometry"], self.cfg.grid, self.cfg.tau_c)  # (B, 6)
        return g * batch["infra_valid"].to(g.dtype)[:, None]

    def forward(self, batch: dict, mute_world_message: bool = False) -> dict:
        """Encode the cooperative scene.

        Args:
            batch: collated batch (docs/DESIGN.md section 4).
            mute_world_message: zero C~ where it enters F^w and F^h (Z and F^c keep it).
        Returns:
            dict: Z (B, N_z, d); F_c (B, Cb, h, w); F_w (B, Cw, h, w); F_h (B, Chr, X, Y);
            reliability (B, 1, h, w) R_spa; reliability_total (B, 1, h, w) R; kappa (B,);
            message_q (B, C_m, H_m, W_m) int8 or None; message_scales (B, C_m) or None;
            message_bytes int. Ego only: reliability, reliability_total and kappa are zeros
            and the message entries None; without reliability R_spa = R = kappa = 1.
        """
        inf = (batch["bev_inf"], batch["img_inf"]) if self.cfg.use_infra else ()
        enc = self.agents(batch["bev_ego"], batch["img_ego"], *inf)
        out = self.communicate(enc, batch)
        c_eff = out.pop("C_eff")  # (B, Cb, h, w) or None
        f_c = self.fusion(enc["E"], self.map_encoder(batch["drivable"]), c_eff)  # eq:scene_fusion
        c_world = torch.zeros_like(c_eff) if (mute_world_message and c_eff is not None) else c_eff
        f_w = self.world_feature(enc["G_e"], f_c, c_world)  # eq:world_feature
        f_h = self.high_res(enc["hr_e"], f_w, c_world)  # (B, Chr, X, Y)
        cond = self.conditions(batch["ego_hist"], batch["ego_state"], self.geometry_condition(batch),
                               batch["command"].long())  # (B, 3, d)
        tokens = torch.cat([self.tokenizer(f_c), cond], dim=1)  # T (B, N_s + 3, d)
        out.update(Z=self.resampler(tokens), F_c=f_c, F_w=f_w, F_h=f_h,
                   message_bytes=config_message_nbytes(self.cfg))
        return out


# --------------------------------------------------------------------------- V2X-WAM
class V2XWAM(nn.Module):
    """The V2X-WAM model (eq:wam_factorization): scene -> plan -> world -> refinement."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig.paper()
        self.scene = SceneEncoder(cfg)
        self.planner = MultimodalPlanner(cfg)
        self.world = WorldModel(cfg)
        self.refiner = Refiner(cfg)

    def world_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters specific to future-world modelling (their own optimizer group, Sec. 4.1.2).

        The world model plus the scene modules only the world branch uses (F^w, F^h and the
        high-resolution BEV stem).
        """
        yield from self.world.parameters()
        yield from self.scene.world_feature_parameters()

    def validate_batch(self, batch: dict) -> None:
        """Check the model inputs of ``batch`` for this model's config and weight dtype.

        Raises ValueError naming the key (:func:`v2xwam_lite.contract.validate_batch`).
        """
        validate_batch(batch, self.cfg, dtype=next(self.parameters()).dtype)

    def forward(self, batch: dict, mute_world_message: bool = False) -> dict:
        """Run V2X-WAM on a collated batch; returns the output dict of docs/DESIGN.md section 4.3.

        Args:
            batch: dict of tensors (docs/DESIGN.md section 4), checked by :meth:`validate_batch`.
            mute_world_message: keep the planner's input from the full cooperative scene but
                zero the decoded roadside message where it enters the world branch (Sec. 4.5.2).
        """
        self.validate_batch(batch)
        c = self.cfg
        scene = self.scene(batch, mute_world_message)
        Z = scene.pop("Z")  # (B, N_z, d)
        plan = self.planner(route_gradient(Z, c.alpha_scene_plan), batch["ego_state"][:, :2])
        world = self.world(scene["F_w"], scene["F_h"], Z.mean(dim=1),
                           route_gradient(plan["traj_prelim"], c.alpha_action_world),
                           route_gradient(plan["actions_prelim"], c.alpha_action_world))
        if c.coupling:
            ref = self.refiner(plan["traj_prelim"], plan["q_selected"],
                               route_gradient(world["world_tokens"], c.alpha_world_action))
        else:  # "w/o World-Action Coupling": P-hat = P^(0) exactly
            ref = dict(traj=plan["traj_prelim"], traj_delta=torch.zeros_like(plan["traj_prelim"]),
                       actions=plan["actions_prelim"])
        for key in ("F_c", "F_w", "F_h"):
            scene.pop(key)
        plan.pop("queries")
        plan.pop("q_selected")
        return {**plan, **world, **ref, **scene}


def world_under_plan(model, scene: dict, traj: torch.Tensor) -> dict:
    """f_world for a chosen plan: F^w, F^h, z_bar = mean_n z_n, the plan and its actions (eq:action_sequence).

    ``V2XWAM.forward`` feeds the world model the same way with the planner's own P^(0).

    Args:
        model: a V2XWAM. scene: ``model.scene(batch)`` (keys Z, F_w, F_h). traj: (B, T, 2) metres.
    Returns:
        the world model's output dict (occ, flow, motion_conf, world_tokens, ...).
    """
    return model.world(scene["F_w"], scene["F_h"], scene["Z"].mean(dim=1), traj, action_sequence(traj))
