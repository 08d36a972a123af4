"""Configuration dataclasses: grid, model presets, loss weights, training, augmentation.

Every value the paper gives is quoted with its section; every constant the paper leaves
open carries a comment "not given in the paper; chosen because ...".
Configs are frozen; derive variants with :func:`dataclasses.replace` or ``.replace()``.
The occupancy decision threshold every metric, study and figure uses is :data:`OCC_THRESHOLD`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

OCC_THRESHOLD = 0.30  # occupancy decision threshold, Sec. 4.1.2


class _Replace:
    def replace(self, **kw):
        """Copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _from_dict(cls, d: dict):
    """Rebuild a (possibly nested) config dataclass from ``to_dict`` output."""
    kw = {}
    names = {f.name: f for f in fields(cls)}
    unknown = set(d) - set(names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    for k, v in d.items():
        sub = {"grid": GridConfig}.get(k)
        if sub is not None and isinstance(v, dict):
            v = _from_dict(sub, v)
        elif isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    return cls(**kw)


# --------------------------------------------------------------------------- grid
@dataclass(frozen=True)
class GridConfig(_Replace):
    """The BEV grid (Sec. 4.1.1): x forward in [-50, 100] m, y in [-50, 50] m, z in [-4, 4] m."""

    x_min: float = -50.0
    x_max: float = 100.0
    y_min: float = -50.0
    y_max: float = 50.0
    z_min: float = -4.0
    z_max: float = 4.0
    nx: int = 128
    ny: int = 128
    # not given in the paper; chosen because 20 returns saturate a 1 m^2 cell of a nearby
    # car side for our simulated sensors, so density keeps contrast up to that count.
    density_ref: float = 20.0

    @staticmethod
    def from_dict(d: dict) -> "GridConfig":
        return _from_dict(GridConfig, d)


# --------------------------------------------------------------------------- model
@dataclass(frozen=True)
class ModelConfig(_Replace):
    """V2X-WAM architecture. ``paper()`` is Sec. 4.1.2; ``lite()`` for CPU; ``tiny()`` for tests."""

    grid: GridConfig = field(default_factory=GridConfig)
    history: int = 4            # H, Sec. 4.1.1
    horizon: int = 10           # T, Sec. 4.1.1
    step_dt: float = 0.5        # seconds between steps (stride 5 at 10 Hz), Sec. 4.1.1
    img_size: int = 224         # camera images resized to 224 x 224, Sec. 4.1.1
    bev_in: int = 3             # occupancy, max height, density, Sec. 4.1.1

    # widths
    d_model: int = 256          # d, Sec. 4.1.2
    heads: int = 8              # Sec. 4.1.2
    n_latents: int = 96         # N_z, Sec. 4.1.2
    modes: int = 6              # K, Sec. 4.1.2
    world_channels: int = 128   # spatial world representation, Sec. 4.1.2
    bev_channels: int = 128     # not given in the paper; chosen equal to the
                                # world channels so F^w keeps the encoder width
    img_channels: int = 64      # not given in the paper; width of our small from-scratch image CNN
    hr_channels: int = 32       # not given in the paper; F^h width at 128 x
                                # 128, where cost is quadratic in resolution
    resampler_layers: int = 2   # L_r; not given in the paper; two
                                # cross-attention passes over the scene tokens
    planner_layers: int = 2     # not given in the paper; stacked cross-attention blocks of the planner
    token_patch: int = 4        # not given in the paper; conv tokenizer stride
                                # on the 64 x 64 F^c (16 x 16 = 256 tokens)
    corr_radius: int = 3        # not given in the paper; Omega = (2r+1)^2
                                # displacements = +-3.5 m x +-2.3 m at 64 x 64
    ms_depth: int = 2           # not given in the paper; scales of each multi-scale core (full, 1/2, ...)
    core_channels: int = 0      # per-horizon occupancy/flow core width (0: world_channels); not
                                # given in the paper; chosen because its T copies dominate CPU cost
    decoder_channels: int = 0   # width of H^o, H^v on the full grid (0: hr_channels); not given in the
                                # paper; chosen because T maps at 128 x 128 per branch dominate CPU cost

    # message (Sec. 3.2.2 and 4.1.2)
    msg_channels: int = 12      # C_m
    msg_height: int = 64        # H_m
    msg_width: int = 64         # W_m
    q_max: int = 127            # 2^7 - 1
    comm_hz: float = 2.0        # communication frequency, Sec. 4.1.3

    # reliability
    tau_c: float = 0.5          # not given in the paper; seconds: kappa =
                                # 0.82 at 0.1 s, 0.37 at 0.5 s, 0.14 at 1 s

    # planner (Sec. 3.3)
    lambda_z: float = 1.0       # not given in the paper; pooled latent enters the query at unit weight
    lambda_rho: float = 0.5     # not given in the paper; progress factor in
                                # [0.5, 1.5] covers braking to accelerating
    s_res: tuple = (20.0, 20.0)  # metres; not given in the paper; at 5 s a
                                 # turn departs the CV prior by up to ~20 m
    gamma_p: float = 1.5        # not given in the paper; > 1 as the paper requires
    s_plan: tuple = (100.0, 50.0)  # s_p, metres; not given in the paper;
                                   # the grid's forward and lateral extent
    s_act: tuple = (8.0, 4.0)   # s_a, metres per 0.5 s step; not given in
                                # the paper; ~16 m/s forward, 8 m/s lateral

    # world model (Sec. 3.4)
    lambda_gamma: float = 0.5   # not given in the paper; multiplicative modulation bounded to [0.5, 1.5]
    v_max: float = 8.0          # metres per step; not given in the paper; 16 m/s at 0.5 s, above urban speeds
    d0: float = 0.05            # metres; not given in the paper; a twentieth
                                # of a cell, removes numerical jitter
    d_max: float = 0.5          # metres; not given in the paper; under half
                                # a cell, so confident motion is not eaten
    flow_eps: float = 1e-6      # epsilon of eq:flow_shrinkage
    occ_prior: float = 0.01     # initial occupancy / motion probability; not given
                                # in the paper; about the occupied share of our grids

    # refinement (Sec. 3.5.1)
    s_ref: tuple = (2.0, 2.0)   # metres; not given in the paper; a refinement, not a new manoeuvre
    gamma_r: float = 1.5        # not given in the paper; > 1 as the paper requires

    # gradient routing (Sec. 4.1.2)
    alpha_scene_plan: float = 0.03
    alpha_action_world: float = 0.05
    alpha_world_action: float = 0.05

    # ablation switches (Sec. 4.4, Table 4) and the communication baseline
    use_infra: bool = True              # False: "Ego Only" (no infrastructure branch)
    action_conditioning: bool = True    # False: "w/o Action Conditioning"
    flow_transport: bool = True         # False: "w/o Flow Transport" (direct occupancy only)
    reliability: bool = True            # False: "w/o Reliability" (R = 1)
    temporal: bool = True               # False: "w/o Temporal Modeling" (current BEV frame only)
    coupling: bool = True               # False: "w/o World-Action Coupling" (no
                                        # refinement, no action conditioning)
    dense_fusion: bool = False          # True: dense float32 message, no INT8 compression

    @staticmethod
    def paper() -> "ModelConfig":
        """Sec. 4.1.2 exactly: d 256, 8 heads, 96 latents, K 6, 128 world channels, 12 x 64 x 64 message."""
        return ModelConfig()

    @staticmethod
    def lite() -> "ModelConfig":
        """Paper grid, horizons and message; widths shrunk for CPU training.

        Its step time is measured by ``benchmarks/train_throughput.py`` (see benchmarks/README.md).
        """
        # bev_channels 24 (< world_channels) keeps the scene encoders, run for both agents at 64 x 64,
        # cheap on a CPU (benchmarks/README.md); F^c reaches F^w by a 1 x 1 conv
        return ModelConfig(d_model=64, heads=4, n_latents=32, world_channels=32, bev_channels=24,
                           img_channels=16, hr_channels=8, resampler_layers=1, planner_layers=1,
                           token_patch=8, core_channels=8, decoder_channels=4)

    @staticmethod
    def tiny() -> "ModelConfig":
        """A 32 x 32 grid and 4 x 16 x 16 message for unit tests."""
        return ModelConfig(grid=GridConfig(nx=32, ny=32), d_model=32, heads=2, n_latents=8,
                           world_channels=16, bev_channels=16, img_channels=8, hr_channels=4,
                           resampler_layers=1, planner_layers=1, token_patch=4, img_size=32,
                           msg_channels=4, msg_height=16, msg_width=16, corr_radius=1)

    @staticmethod
    def preset(name: str) -> "ModelConfig":
        presets = {"paper": ModelConfig.paper, "lite": ModelConfig.lite, "tiny": ModelConfig.tiny}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return presets[name]()

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        return _from_dict(ModelConfig, d)

    @property
    def feat_size(self) -> tuple[int, int]:
        """Spatial size of the encoder features G^a, E, F^c, F^w: the message resolution."""
        return (self.msg_height, self.msg_width)

    @property
    def report_steps(self) -> tuple[int, ...]:
        """1-based steps reported at 1, 2, 3 s (steps 2, 4, 6 at 0.5 s)."""
        return tuple(int(round(s / self.step_dt)) for s in (1.0, 2.0, 3.0))


# --------------------------------------------------------------------------- losses
@dataclass(frozen=True)
class LossWeights(_Replace):
    """Table 1 of the paper, plus the loss constants the paper leaves open."""

    # Planning (Table 1)
    best: float = 1.00
    top: float = 1.25
    mode: float = 0.35
    act: float = 0.15
    tail: float = 0.70
    prog: float = 0.30
    smooth: float = 0.04
    div: float = 0.015
    # Safety
    col: float = 4.00
    road: float = 1.25
    # Occupancy
    tv: float = 0.75
    dir: float = 0.20
    pres: float = 0.50
    # Flow
    epe: float = 0.25
    mot: float = 0.20
    bg: float = 0.005
    # Joint
    world: float = 1.00
    flow: float = 2.00

    # open constants
    anchor_steps: tuple = (2, 4, 6)         # A: not given in the paper; the evaluation horizons 1, 2, 3 s
    anchor_weights: tuple = (1.0, 1.0, 1.0)  # w^a: not given in the paper; the metric averages them equally
    dense_weights: tuple = (1.0,) * 10       # w^d: not given in the paper; uniform dense supervision
    lambda_e: float = 0.5                    # not given in the paper; endpoint term at half the anchor weight
    sl1_beta: float = 1.0                    # not given in the paper; the standard
                                             # smooth-L1 transition (metres)
    tail_q: float = 0.25                     # q of MeanTop_q: not given in the
                                             # paper; the worst quarter of the batch
    div_margin: float = 2.0                  # m_div, metres: not given in the paper; about a lane half-width
    col_abs: float = 0.1                     # lambda_abs: not given in the paper; "weaker" absolute penalty
    col_delta: float = 0.05                  # delta_c: not given in the paper;
                                             # GT risk below this counts as safe
    col_q: float = 0.25                      # q_c: not given in the paper; as tail_q
    road_abs: float = 0.1                    # lambda^r_abs: not given in the paper; as col_abs
    road_delta: float = 0.05                 # delta_r: not given in the paper; as col_delta
    col_sharpness: float = 4.0               # 1/m: not given in the paper; softness
                                             # of the differentiable box overlap
    footprint_lateral: tuple = (-0.925, 0.0, 0.925)  # the three lateral points: ego half-width 1.85 / 2
    hbce_hard_fraction: float = 0.25         # not given in the paper; hardest quarter
                                             # of the valid cells (FIERY's top-k ratio)
    hbce_pos_weight: float = 2.0             # not given in the paper; occupied-cell
                                             # weight of FIERY's segmentation loss
    tv_alpha: float = 0.3                    # not given in the paper; Tversky FP weight
    tv_beta: float = 0.7                     # not given in the paper; FN weighted more: occupancy is sparse
    flow_time_weights: tuple = (1.0,) * 10   # omega_tau: not given in the paper; uniform
    motion_delta: float = 0.1                # delta_m, metres per step: not given in
                                             # the paper; 0.2 m/s counts as static
    motion_scale: float = 0.5                # s_m, metres per step: not given in the
                                             # paper; confidence saturates at 1.2 m/s
    eps: float = 1e-6

    @staticmethod
    def from_dict(d: dict) -> "LossWeights":
        return _from_dict(LossWeights, d)


# --------------------------------------------------------------------------- training
@dataclass(frozen=True)
class AugmentConfig(_Replace):
    """Sec. 4.1.2 training augmentations (applied in training only)."""

    photometric: float = 0.12
    bev_block_dropout: float = 0.04
    bev_noise: float = 0.01
    infra_dropout: float = 0.03
    block_size: int = 8   # cells; not given in the paper; an 8 x 8 block is about a car footprint

    @staticmethod
    def from_dict(d: dict) -> "AugmentConfig":
        return _from_dict(AugmentConfig, d)


@dataclass(frozen=True)
class TrainConfig(_Replace):
    """Optimisation recipe. ``TrainConfig()`` (= ``paper()``) is Sec. 4.1.2; ``lite()`` for short CPU runs."""

    batch_size: int = 8         # Sec. 4.1.2
    lr: float = 2e-4            # base learning rate, Sec. 4.1.2
    world_lr_mult: float = 1.25  # world-model parameters, Sec. 4.1.2
    weight_decay: float = 1e-2  # Sec. 4.1.2
    world_weight_decay: float = 5e-4  # world-model parameters, Sec. 4.1.2
    warmup_frac: float = 0.06   # linear warm-up over the first 6 % of the steps, then cosine, Sec. 4.1.2
    grad_clip: float = 2.0      # gradient-norm clip, Sec. 4.1.2
    ema_decay: float = 0.999    # Sec. 4.1.2
    # opt-in EMA warm-up, decay min(ema_decay, (1+n)/(10+n)) at update n; not given in the paper; chosen
    # because a short CPU run would otherwise evaluate weights close to their random initialization
    ema_warmup: bool = False
    epochs: int = 40            # at most, Sec. 4.1.2
    patience: int = 8           # early stop after 8 epochs without improvement, Sec. 4.1.2
    seed: int = 0
    num_workers: int = 0
    log_every: int = 10
    max_steps: int = 0          # 0: no cap; > 0 stops after that many optimizer steps (short budgets)

    @staticmethod
    def paper() -> "TrainConfig":
        """Sec. 4.1.2 exactly: AdamW, batch 8, lr 2e-4 (world x1.25), 6 % warm-up + cosine, EMA 0.999."""
        return TrainConfig()

    @staticmethod
    def lite() -> "TrainConfig":
        """The paper recipe with the EMA warm-up, for the short CPU runs of the lite and tiny models."""
        return TrainConfig(ema_warmup=True)

    @staticmethod
    def preset(name: str) -> "TrainConfig":
        """The recipe of a model preset: ``paper()`` for "paper", ``lite()`` for "lite" and "tiny"."""
        presets = {"paper": TrainConfig.paper, "lite": TrainConfig.lite, "tiny": TrainConfig.lite}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return presets[name]()

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        return _from_dict(TrainConfig, d)
