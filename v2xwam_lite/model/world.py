"""Sec. 3.4 action-conditioned future world model: occupancy, flow, transport, world tokens.

Pipeline (eq:world_base .. eq:world_token), for T future steps at once:

1. world state ``U = f_ms(F^w) + alpha_z f_z(z_bar)`` at the feature resolution (h, w);
2. per step, FiLM-style modulation of U by the action embedding of the preliminary plan plus a
   learned future-time embedding, giving U_tau;
3. separate multi-scale occupancy and flow cores on U_tau (the T steps batched into the batch
   dimension, (B*T, C, h, w)), each upsampled to the full grid (X, Y) and fused with F^h into
   H^o_tau and H^v_tau (steps 1-3 are :meth:`WorldModel.features`);
4. direct occupancy sigma(L^dir), flow with a bounded occupancy residual, raw flow, motion
   confidence, adaptive dead-zone shrinkage with a straight-through estimator;
5. flow-guided transport of the previous occupancy (the first step starts from a present-occupancy
   head on U), mixed with the direct occupancy by mu_tau;
6. one world token per step from the pooled decoded features.

Structure of the T per-horizon copies (docs/DESIGN.md section 6): the per-horizon cores run at the
feature resolution with ``core_channels`` channels and depthwise-separable convolutions. U_tau is
held factored, as U and its per-step channel affine map (:class:`ModulatedState`); the cores' first
1 x 1 projection reads it through :func:`~v2xwam_lite.model.kernels.modulated_projection`, equal to
the 1 x 1 conv of the dense U_tau. On the full grid only 1 x 1 maps run, with ``decoder_channels``
channels (:func:`~v2xwam_lite.model.kernels.planes_linear`, equal to a 1 x 1 conv); a 1 x 1
projection commutes with bilinear upsampling, so projecting before upsampling equals the 1 x 1
fusion of the concatenation [up(core); F^h].

Flow convention: V_tau(p) in metres (dx, dy) of the current ego frame, stored at the cell p where
the actor is at step tau and pointing from where that point was at tau - 1 (docs/DESIGN.md section 3);
backward warping O_tr(p) = O_{tau-1}(p - V_tau(p)) therefore moves occupancy forward.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig
from ..geometry import BEVGrid
from .kernels import channels_last, modulated_projection, planes_heads, planes_linear, upsample_bilinear

# Initial value of every learned gate logit (eta_z, eta_a, eta_ov, eta^mix_tau): not given in the
# paper; chosen because sigma(0) = 1/2 opens each gate half-way, neither branch favoured at start.
GATE_INIT = 0.0


# --------------------------------------------------------------------------- flow operators
def adaptive_deadzone(motion_conf: torch.Tensor, d0: float, d_max: float) -> torch.Tensor:
    """Radial dead-zone d = d0 + d_max (1 - m) in metres (eq:adaptive_deadzone); any shape."""
    return d0 + d_max * (1.0 - motion_conf)


def flow_shrinkage(flow_raw: torch.Tensor, deadzone: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Radial shrinkage V^s = (1 - d / (||V^r|| + eps))_+ V^r (eq:flow_shrinkage).

    A vector shorter than the dead-zone becomes zero; a longer one keeps its direction and loses
    d metres of length (exactly, up to eps).

    Args:
        flow_raw: (..., 2, X, Y) raw flow V^r, metres (dx, dy) on dim -3.
        deadzone: (..., X, Y) dead-zone d, metres.
        eps: the epsilon of the equation.
    Returns:
        (..., 2, X, Y) shrunk flow, metres.
    """
    if flow_raw.shape[-3] != 2 or deadzone.shape != flow_raw.shape[:-3] + flow_raw.shape[-2:]:
        raise ValueError(f"flow_shrinkage: flow (..., 2, X, Y) {tuple(flow_raw.shape)} and "
                         f"deadzone (..., X, Y) {tuple(deadzone.shape)} do not match")
    norm = torch.hypot(flow_raw[..., 0, :, :], flow_raw[..., 1, :, :])  # (..., X, Y), ||V^r||_2
    gain = torch.clamp(1.0 - deadzone / (norm + eps), min=0.0)  # (..., X, Y)
    return gain.unsqueeze(-3) * flow_raw  # (..., 2, X, Y)


def flow_ste(flow_raw: torch.Tensor, flow_shrunk: torch.Tensor) -> torch.Tensor:
    """Straight-through flow V-hat = V^r + sg(V^s - V^r) (eq:flow_ste).

    The forward value is the shrunk flow V^s; the backward gradient is that of the raw flow V^r.
    So no gradient reaches the dead-zone (hence the motion confidence m) through V-hat: m learns
    only from its own supervision (eq:motion_target), which acts on the motion logits.
    """
    return flow_raw + (flow_shrunk - flow_raw).detach()


def warp_bev(occ: torch.Tensor, flow: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Bilinear backward warping O_tr(p) = O_prev(p - V(p)) (eq:flow_transport).

    Convention: the flow V(p), in metres (dx, dy) of the ego frame, is read at the destination
    cell p and points from the source position p - V(p) to p; so a blob moves by +V. Metric
    offsets are converted to ``grid_sample`` coordinates by ``BEVGrid.sampling_grid``
    (align_corners=False, cell centres); samples that fall outside the grid read zero (free space).

    Args:
        occ: (B, X, Y) or (B, C, X, Y) field to transport (e.g. occupancy probabilities).
        flow: (B, 2, X, Y) metric flow, metres.
        grid: the BEV grid of ``occ``.
    Returns:
        warped field of the shape of ``occ``.
    """
    squeeze = occ.dim() == 3
    src = occ.unsqueeze(1) if squeeze else occ  # (B, C, X, Y)
    if src.dim() != 4 or src.shape[-2:] != grid.shape:
        raise ValueError(f"warp_bev: occ must be (B, X, Y) or (B, C, X, Y) on grid {grid.shape}, "
                         f"got {tuple(occ.shape)}")
    if flow.shape != (src.shape[0], 2) + grid.shape:
        raise ValueError(f"warp_bev: flow must be ({src.shape[0]}, 2, {grid.nx}, {grid.ny}), "
                         f"got {tuple(flow.shape)}")
    # read the previous field at p - V(p)
    sample = grid.sampling_grid(-flow[:, 0], -flow[:, 1], device=flow.device,
                                dtype=flow.dtype)  # (B, X, Y, 2)
    out = F.grid_sample(src, sample, mode="bilinear", padding_mode="zeros",
                        align_corners=False)  # (B, C, X, Y)
    return out[:, 0] if squeeze else out


# --------------------------------------------------------------------------- building blocks
class MultiScaleCore(nn.Module):
    """Multi-scale spatial core: depthwise 3 x 3 convs at full, 1/2, ... resolution, mixed by a 1 x 1.

    ``out = x + GELU(W_p sum_s up_s(DW_s(pool_s(n(x)))))`` with ``depth`` scales, ``n`` a
    GroupNorm (``norm=True``) or the identity. The coarse scales enlarge the receptive field (a
    3 x 3 at 1/2 resolution covers 6 x 6 input cells); the 1 x 1 mixing is shared by the scales,
    which is the same as one per scale since it commutes with the bilinear upsampling.
    """

    def __init__(self, channels: int, depth: int, norm: bool = True):
        super().__init__()
        if depth < 1:
            raise ValueError(f"MultiScaleCore: ms_depth must be >= 1, got {depth}")
        self.norm = nn.GroupNorm(1, channels) if norm else None
        self.dw = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1, groups=channels)
                                for _ in range(depth))
        self.mix = nn.Conv2d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, C, h, w) -> (N, C, h, w)."""
        # GroupNorm runs on the standard layout: its CPU backward crashes (torch 2.13) on a
        # channels-last input that does not require grad
        y = x if self.norm is None else channels_last(self.norm(x.contiguous()))  # (N, C, h, w)
        acc = self.dw[0](y)  # (N, C, h, w)
        for s, dw in enumerate(self.dw[1:], start=1):
            coarse = dw(F.avg_pool2d(y, 2 ** s))  # (N, C, h / 2^s, w / 2^s)
            acc = acc + upsample_bilinear(coarse, x.shape[-2:])
        return x + F.gelu(self.mix(acc))  # (N, C, h, w)


class ModulatedState(NamedTuple):
    """The modulated world state U_tau = U * scale_tau + shift_tau of all T steps, held factored.

    ``U`` (B, C, h, w); ``scale`` and ``shift`` (B, T, C), the per-step channel affine map of
    eq:action_time_modulation. :meth:`dense` is U_tau itself.
    """

    U: torch.Tensor
    scale: torch.Tensor
    shift: torch.Tensor

    def dense(self) -> torch.Tensor:
        """U_tau = U * scale_tau + shift_tau as a tensor (B, T, C, h, w)."""
        return self.U[:, None] * self.scale[..., None, None] + self.shift[..., None, None]


class ModulatedProjection(nn.Module):
    """1 x 1 projection of the modulated state, W U_tau + b, for all T steps at once.

    Equal to ``self.proj(U_tau.flatten(0, 1))`` for the dense U_tau (B, T, C, h, w) of
    :meth:`ModulatedState.dense`; computed from U, scale and shift by
    :func:`~v2xwam_lite.model.kernels.modulated_projection`, which folds the modulation into
    per-step weights ``W diag(scale_tau)`` and biases ``W shift_tau + b``.
    """

    def __init__(self, channels: int, out_channels: int):
        super().__init__()
        self.proj = nn.Conv2d(channels, out_channels, 1)

    def forward(self, U: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """U (B, C, h, w), scale and shift (B, T, C) -> (B*T, C_out, h, w), channels-last."""
        return modulated_projection(U, scale, shift, self.proj.weight, self.proj.bias)


class HorizonCore(nn.Module):
    """Per-horizon occupancy or flow core on U_tau: a 1 x 1 input projection, a multi-scale core."""

    def __init__(self, channels: int, core_channels: int, depth: int):
        super().__init__()
        self.proj = ModulatedProjection(channels, core_channels)
        self.core = MultiScaleCore(core_channels, depth, norm=False)

    def forward(self, U_tau: ModulatedState) -> torch.Tensor:
        """U_tau (factored: U (B, C, h, w), scale and shift (B, T, C)) -> (B*T, C_core, h, w)."""
        return self.core(self.proj(U_tau.U, U_tau.scale, U_tau.shift))


class HighResFusion(nn.Module):
    """Upsample a feature-resolution map to the full grid and fuse it with F^h.

    ``H = GELU(up(W_u x) + W_h F^h)``: the 1 x 1 fusion of the concatenation [up(x); F^h]
    (W_u is applied before the bilinear upsampling, which is exact for a 1 x 1 map). F^h is
    projected once per sample and broadcast over the ``n`` horizons batched in x.

    The result H is in planes (B*n, C_out, X, Y), as the heads' :func:`planes_linear` reads it.
    """

    def __init__(self, channels: int, hr_channels: int, out_channels: int):
        super().__init__()
        self.proj_low = nn.Conv2d(channels, out_channels, 1)
        self.proj_hr = nn.Linear(hr_channels, out_channels, bias=False)

    def forward(self, x: torch.Tensor, F_h: torch.Tensor) -> torch.Tensor:
        """x (B*n, C, h, w), F_h (B, Chr, X, Y) -> H (B*n, C_out, X, Y)."""
        B, n = F_h.shape[0], x.shape[0] // F_h.shape[0]
        # the 1 x 1 conv keeps the core's channels-last layout for its gradient; then planes
        low = self.proj_low(x).contiguous()  # (B*n, C_out, h, w)
        up = upsample_bilinear(low, F_h.shape[-2:])  # (B*n, C_out, X, Y)
        hr = planes_linear(F_h, self.proj_hr.weight)  # (B, C_out, X, Y)
        return F.gelu((up.unflatten(0, (B, n)) + hr[:, None]).flatten(0, 1))  # (B*n, C_out, X, Y)


def _gate(shape=()) -> nn.Parameter:
    """A learned gate logit eta (sigma(eta) is the gate), initialised at GATE_INIT."""
    return nn.Parameter(torch.full(shape, GATE_INIT))


# --------------------------------------------------------------------------- world model
class WorldModel(nn.Module):
    """f_world of eq:wam_factorization: (F^w, F^h, z_bar, P^(0), A-hat) -> O, V, W."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = BEVGrid(cfg.grid)
        C, Chr, d, T = cfg.world_channels, cfg.hr_channels, cfg.d_model, cfg.horizon
        Cc = cfg.core_channels or C        # per-horizon core width
        Cd = cfg.decoder_channels or Chr   # width of H^o, H^v on the full grid
        self.f_ms = MultiScaleCore(C, cfg.ms_depth)
        self.f_z = nn.Linear(d, C)
        self.eta_z = _gate()
        self.f_a = nn.Sequential(nn.Linear(4, d), nn.GELU(), nn.Linear(d, d))
        # e^t_tau, (T, d); small normal init as for transformer position embeddings
        self.time_emb = nn.Parameter(0.02 * torch.randn(T, d))
        self.f_mod = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 2 * C))
        self.eta_a = _gate()
        self.occ_core = HorizonCore(C, Cc, cfg.ms_depth)
        self.flow_core = HorizonCore(C, Cc, cfg.ms_depth)
        self.occ_fuse, self.flow_fuse = HighResFusion(Cc, Chr, Cd), HighResFusion(Cc, Chr, Cd)
        self.present_fuse = HighResFusion(C, Chr, Cd)
        # 1 x 1 heads on the full-grid features, applied by planes_linear
        self.f_dir, self.f_pres = nn.Linear(Cd, 1), nn.Linear(Cd, 1)
        # occupancy and motion heads start at the prior of a sparse grid (as RetinaNet's
        # classification bias), not at sigma(0) = 0.5 where every cell exceeds the 0.30 threshold
        prior = math.log(cfg.occ_prior / (1.0 - cfg.occ_prior))
        self.eta_ov = _gate()
        self.f_v, self.f_m = nn.Linear(Cd, 2), nn.Linear(Cd, 1)
        for head in (self.f_dir, self.f_pres, self.f_m):
            nn.init.constant_(head.bias, prior)
        self.eta_mix = _gate((T,))
        self.f_w = nn.Sequential(nn.Linear(Cd, d), nn.GELU(), nn.Linear(d, d))
        self.register_buffer("s_act", torch.tensor(cfg.s_act, dtype=torch.float32), persistent=False)
        self.register_buffer("s_plan", torch.tensor(cfg.s_plan, dtype=torch.float32), persistent=False)

    @property
    def uses_action(self) -> bool:
        """Whether the modulation sees the action (off for action_conditioning or coupling False)."""
        return self.cfg.action_conditioning and self.cfg.coupling

    # --- eq:world_base .. eq:action_time_modulation
    def world_base(self, F_w: torch.Tensor, z_bar: torch.Tensor) -> torch.Tensor:
        """U = f_ms(F^w) + alpha_z f_z(z_bar), alpha_z = sigma(eta_z), broadcast (eq:world_base).

        F_w (B, C, h, w), z_bar (B, d) -> U (B, C, h, w).
        """
        return self.f_ms(F_w) + torch.sigmoid(self.eta_z) * self.f_z(z_bar)[:, :, None, None]

    def action_embedding(self, traj: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """e^a_tau = f_a([a_tau / s_a; p_tau / s_p]) (eq:action_embedding).

        traj (p, metres) and actions (a, metres per step), each (B, T, 2) -> (B, T, d).
        """
        return self.f_a(torch.cat([actions / self.s_act, traj / self.s_plan], dim=-1))

    def affine_parameters(self, e_a: torch.Tensor | None, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        """[gamma_tau; beta_tau] = f_mod(e^a_tau + e^t_tau) (eq:affine_parameters).

        ``e_a=None`` (action conditioning off) uses e^a = 0, so the modulation sees only the
        future-time embedding and the world model no longer depends on the action.
        Returns gamma, beta, each (B, T, C).
        """
        e = self.time_emb[None].expand(B, -1, -1)  # (B, T, d)
        if e_a is not None:
            e = e + e_a
        return self.f_mod(e).chunk(2, dim=-1)

    def modulation(self, gamma: torch.Tensor, beta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scale 1 + lambda_gamma alpha_a tanh(gamma) and shift alpha_a beta, each (B, T, C)."""
        alpha_a = torch.sigmoid(self.eta_a)
        return 1.0 + self.cfg.lambda_gamma * alpha_a * torch.tanh(gamma), alpha_a * beta

    def modulate(self, U: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor) -> ModulatedState:
        """U_tau = U (1 + lambda_gamma alpha_a tanh(gamma)) + alpha_a beta (eq:action_time_modulation).

        U (B, C, h, w), gamma/beta (B, T, C) -> U_tau for the T steps, held factored as U with its
        scale and shift (B, T, C); ``.dense()`` is the (B, T, C, h, w) tensor. The cores read U_tau
        through their first 1 x 1 projection (:class:`ModulatedProjection`).
        """
        scale, shift = self.modulation(gamma, beta)  # (B, T, C) each
        return ModulatedState(U, scale, shift)

    # --- decoding
    def decode_flow(self, H_o: torch.Tensor, H_v: torch.Tensor) -> dict:
        """Flow head: eq:occupancy_flow_fusion, eq:raw_flow, eq:motion_confidence .. eq:flow_ste.

        H_o, H_v (N, Cd, X, Y) -> flow_raw, flow (N, 2, X, Y) metres;
        motion_logits, motion_conf (N, X, Y).
        """
        # eq:occupancy_flow_fusion: H~_v = H_v + alpha_ov sg(H_o)
        H_v = torch.addcmul(H_v, torch.sigmoid(self.eta_ov), H_o.detach())  # (N, Cd, X, Y)
        v_max = self.cfg.v_max
        f_v, f_m = planes_heads(H_v, self.f_v, self.f_m)  # f_v(H~_v) (N, 2, X, Y), f_m(H~_v) (N, 1, X, Y)
        flow_raw = v_max * torch.tanh(f_v / v_max)  # eq:raw_flow, (N, 2, X, Y)
        motion_logits = f_m.squeeze(1)  # (N, X, Y)
        motion_conf = torch.sigmoid(motion_logits)  # eq:motion_confidence
        dead = adaptive_deadzone(motion_conf, self.cfg.d0, self.cfg.d_max)  # (N, X, Y)
        # V^s enters V-hat only under sg(.), so it is computed without building a graph
        shrunk = flow_shrinkage(flow_raw.detach(), dead.detach(), self.cfg.flow_eps)  # (N, 2, X, Y)
        flow = flow_ste(flow_raw, shrunk)  # (N, 2, X, Y)
        return dict(flow_raw=flow_raw, flow=flow, motion_logits=motion_logits, motion_conf=motion_conf)

    def decode_occupancy(self, H_o: torch.Tensor, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Direct occupancy O^dir = sigma(L^dir), L^dir = f_dir(H^o) (eq:direct_occupancy).

        H_o (B*T, Cd, X, Y) -> (L^dir logits, O^dir probabilities), each (B, T, X, Y).
        """
        L_dir = planes_linear(H_o, self.f_dir.weight, self.f_dir.bias).squeeze(1)  # (B*T, X, Y)
        L_dir = L_dir.unflatten(0, (B, -1))  # (B, T, X, Y)
        return L_dir, torch.sigmoid(L_dir)

    def transport(self, occ_direct: torch.Tensor, occ_present: torch.Tensor, flow: torch.Tensor):
        """Recursive transport and mixing (eq:flow_transport, eq:occupancy_fusion).

        O^tr_tau = W(sg(O_{tau-1}), V_tau) with O_0 the present occupancy, then
        O_tau = mu_tau O^dir_tau + (1 - mu_tau) O^tr_tau, mu_tau = sigma(eta^mix_tau).
        The T steps are sequential (T small grid_sample calls).

        Args:
            occ_direct: (B, T, X, Y); occ_present: (B, X, Y); flow: (B, T, 2, X, Y) metres.
        Returns:
            (occ (B, T, X, Y), occ_transport (B, T, X, Y), mu (T,)).
        """
        mu = torch.sigmoid(self.eta_mix)  # (T,)
        prev, occ, trans = occ_present, [], []
        for mu_t, o_dir, v in zip(mu.unbind(0), occ_direct.unbind(1), flow.unbind(1)):
            o_tr = warp_bev(prev.detach(), v, self.grid)  # (B, X, Y)
            prev = mu_t * o_dir + (1.0 - mu_t) * o_tr  # (B, X, Y)
            occ.append(prev)
            trans.append(o_tr)
        return torch.stack(occ, 1), torch.stack(trans, 1), mu

    def world_tokens(self, H_o: torch.Tensor, H_v: torch.Tensor, B: int) -> torch.Tensor:
        """w_tau = f_w(GAP((H^o + H^v) / 2)) (eq:world_token); (B*T, Cd, X, Y) x2 -> (B, T, d)."""
        # GAP is linear: GAP((H^o + H^v) / 2) = (sum_p H^o + sum_p H^v) / (2 X Y)
        cells = H_o.shape[2] * H_o.shape[3]
        pooled = 0.5 * (H_o.sum(dim=(2, 3)) + H_v.sum(dim=(2, 3))) / cells  # (B*T, Cd)
        return self.f_w(pooled).unflatten(0, (B, -1))  # (B, T, d)

    def features(self, F_w: torch.Tensor, F_h: torch.Tensor, z_bar: torch.Tensor, traj: torch.Tensor,
                 actions: torch.Tensor) -> dict:
        """The world features of a plan: U, its action-time modulation and the decoded H^o, H^v.

        eq:world_base, eq:action_embedding, eq:affine_parameters, eq:action_time_modulation, then the
        per-horizon occupancy and flow cores fused with F^h. Arguments as :meth:`forward`.

        Returns:
            dict: U (B, C, h, w); e_a (B, T, d), None without action conditioning; gamma, beta and
            the modulation's scale, shift (B, T, C); H_o, H_v (B*T, Cd, X, Y), row b T + tau.
        """
        self._check(F_w, F_h, z_bar, traj, actions)
        B = F_w.shape[0]
        F_w, F_h = channels_last(F_w), channels_last(F_h)
        U = self.world_base(F_w, z_bar)  # (B, C, h, w)
        e_a = self.action_embedding(traj, actions) if self.uses_action else None  # (B, T, d)
        gamma, beta = self.affine_parameters(e_a, B)  # (B, T, C) each
        U_tau = self.modulate(U, gamma, beta)  # eq:action_time_modulation, factored
        H_o = self.occ_fuse(self.occ_core(U_tau), F_h)  # (B*T, Cd, X, Y)
        H_v = self.flow_fuse(self.flow_core(U_tau), F_h)  # (B*T, Cd, X, Y)
        return {"U": U, "e_a": e_a, "gamma": gamma, "beta": beta, "scale": U_tau.scale, "shift": U_tau.shift,
                "H_o": H_o, "H_v": H_v}

    def forward(self, F_w: torch.Tensor, F_h: torch.Tensor, z_bar: torch.Tensor,
                traj: torch.Tensor, actions: torch.Tensor) -> dict:
        """Predict future occupancy, flow and world tokens conditioned on the preliminary plan.

        Args:
            F_w: (B, world_channels, h, w) geometry-oriented world feature.
            F_h: (B, hr_channels, X, Y) high-resolution world feature.
            z_bar: (B, d) mean-pooled scene latent.
            traj: (B, T, 2) preliminary trajectory P^(0), metres.
            actions: (B, T, 2) prospective actions A-hat, metres per step.
        Returns:
            dict: occ, occ_direct, occ_transport (B, T, X, Y) probabilities; occ_present (B, X, Y);
            mu_mix (T,); flow, flow_raw (B, T, 2, X, Y) metres; motion_logits, motion_conf
            (B, T, X, Y); world_tokens (B, T, d); and the logits occ_direct_logits (B, T, X, Y),
            occ_present_logits (B, X, Y) for numerically stable losses.
        """
        self._check(F_w, F_h, z_bar, traj, actions)
        B, T = F_w.shape[0], self.cfg.horizon
        F_h = channels_last(F_h)  # one copy, read by features and by the present-occupancy fusion
        f = self.features(F_w, F_h, z_bar, traj, actions)
        H_o, H_v = f["H_o"], f["H_v"]  # (B*T, Cd, X, Y) each
        out = {k: v.unflatten(0, (B, T)) for k, v in self.decode_flow(H_o, H_v).items()}
        L_dir, occ_direct = self.decode_occupancy(H_o, B)  # (B, T, X, Y) each
        H_p = self.present_fuse(f["U"], F_h)  # (B, Cd, X, Y), U before modulation
        L_pres = planes_linear(H_p, self.f_pres.weight, self.f_pres.bias).squeeze(1)  # (B, X, Y)
        occ_present = torch.sigmoid(L_pres)  # (B, X, Y)
        if self.cfg.flow_transport:
            occ, occ_tr, mu = self.transport(occ_direct, occ_present, out["flow"])
        else:  # "w/o Flow Transport": O = O^dir, i.e. mu = 1; the transport output mirrors O^dir
            occ, occ_tr, mu = occ_direct, occ_direct, torch.ones_like(self.eta_mix)
        out.update(occ=occ, occ_direct=occ_direct, occ_transport=occ_tr, occ_present=occ_present,
                   mu_mix=mu, world_tokens=self.world_tokens(H_o, H_v, B),
                   occ_direct_logits=L_dir, occ_present_logits=L_pres)
        return out

    def _check(self, F_w, F_h, z_bar, traj, actions) -> None:
        """Raise ValueError on wrongly shaped world-model inputs."""
        c, B, T = self.cfg, F_w.shape[0], self.cfg.horizon
        if F_w.dim() != 4 or F_w.shape[1] != c.world_channels:
            raise ValueError(f"world model: F_w must be (B, {c.world_channels}, h, w), "
                             f"got {tuple(F_w.shape)}")
        expect = {"F_h": (F_h, (B, c.hr_channels) + self.grid.shape), "z_bar": (z_bar, (B, c.d_model)),
                  "traj": (traj, (B, T, 2)), "actions": (actions, (B, T, 2))}
        for name, (x, shape) in expect.items():
            if tuple(x.shape) != shape:
                raise ValueError(f"world model: {name} must have shape {shape}, got {tuple(x.shape)}")
