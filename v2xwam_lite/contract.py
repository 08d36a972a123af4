"""The batch contract (docs/DESIGN.md section 4): keys, shapes and dtypes of inputs, targets and outputs.

One definition that the sample builder produces and the model, the losses, the trainer and the
tests consume. Shapes are per sample (the batch dimension B comes first after collate) and
symbolic:

* ``H`` history frames, ``T`` future steps, ``S`` image size, ``C`` LiDAR BEV channels and the
  grid ``X`` x ``Y`` come from a :class:`~v2xwam_lite.config.ModelConfig` (:func:`contract_dims`);
* ``N`` (future actors), ``M`` (present actors) and ``U`` (UniV2X obstacle tracks) are padded per
  batch, so they are read from the batch itself, as are ``T``, ``X`` and ``Y`` when no config is given.

Dtype kinds: ``float`` (any floating dtype), ``int`` (any integer dtype), ``bool``.
"""
from __future__ import annotations

import math

import torch

from .config import ModelConfig

COMMANDS = ("follow", "left", "right", "stop")  # route command r_t: its index is the value
N_COMMANDS = len(COMMANDS)
PAIR_GEOMETRY = ("dx", "dy", "sin_dpsi", "cos_dpsi", "dt", "kappa")  # g_t of eq:pair_geometry
KAPPA_INDEX = PAIR_GEOMETRY.index("kappa")  # kappa_t is the last entry of g_t

# key: (per-sample shape, dtype kind); docs/DESIGN.md section 4
INPUTS = {
    "img_ego": ((3, "S", "S"), "float"),           # current camera image in [0, 1]
    "img_inf": ((3, "S", "S"), "float"),
    "bev_ego": (("H", "C", "X", "Y"), "float"),    # LiDAR BEV history in the current ego frame, oldest first
    "bev_inf": (("H", "C", "X", "Y"), "float"),
    "ego_hist": (("H", 2), "float"),               # past ego positions, metres, last (0, 0)
    "ego_state": ((5,), "float"),                  # vx, vy, ax, ay, yaw rate
    "command": ((), "int"),                        # index into COMMANDS
    "pair_geometry": ((len(PAIR_GEOMETRY),), "float"),  # g_t
    "drivable": ((1, "X", "Y"), "float"),          # drivable raster M_drv
    "infra_valid": ((), "bool"),                   # an infrastructure frame was paired
}
INFRA_KEYS = ("img_inf", "bev_inf", "pair_geometry", "infra_valid")  # may be absent without use_infra

TARGETS = {
    "traj": (("T", 2), "float"),                   # future ego waypoints P*, metres
    "traj_valid": (("T",), "bool"),
    "occ_present": (("X", "Y"), "float"),          # present occupancy
    "occ": (("T", "X", "Y"), "float"),             # future occupancy O*, ego footprint excluded
    "world_valid": (("T",), "bool"),
    "flow": (("T", 2, "X", "Y"), "float"),         # V*, metres (dx, dy) of the current ego frame
    "flow_valid": (("T", "X", "Y"), "bool"),       # Gamma
    "agents": (("T", "N", 5), "float"),            # future actor boxes x, y, length, width, yaw
    "agents_valid": (("T", "N"), "bool"),
    "agents_present": (("M", 7), "float"),         # present actors x, y, length, width, yaw, vx, vy
    "agents_present_valid": (("M",), "bool"),
    # the UniV2X protocol's obstacles (vehicles and cyclists) at the present and T future steps, one slot
    # per track, gaps not filled (metrics.interpolate_track_gaps fills them)
    "agents_univ2x": (("T+1", "U", 5), "float"),
    "agents_univ2x_valid": (("T+1", "U"), "bool"),
    "occ_ego_seen": (("T", "X", "Y"), "bool"),       # occ cells of actors the ego LiDAR sees now
    "occ_roadside_only": (("T", "X", "Y"), "bool"),  # occ cells of actors only the roadside LiDAR sees now
    "roadside_critical": ((), "bool"),              # an actor the ego cannot see now comes near its path
}
# read by the baselines, the UniV2X metrics and the evaluation diagnostics, checked when present
OPTIONAL_TARGETS = ("agents_present", "agents_present_valid", "agents_univ2x", "agents_univ2x_valid",
                    "occ_ego_seen", "occ_roadside_only", "roadside_critical")

# every key the model's forward returns (V2XWAM.forward), in its order; the same for every ablation
OUTPUT_KEYS = (
    "modes", "mode_logits", "mode_index", "rho", "cv_prior", "traj_prelim", "actions_prelim",  # planner
    "flow_raw", "flow", "motion_logits", "motion_conf", "occ", "occ_direct", "occ_transport",  # world
    "occ_present", "mu_mix", "world_tokens", "occ_direct_logits", "occ_present_logits",
    "traj", "traj_delta", "actions",                                                           # refiner
    "reliability", "reliability_total", "kappa", "message_q", "message_scales", "message_bytes",  # scene
)


def contract_dims(cfg: ModelConfig) -> dict[str, int]:
    """The symbolic sizes a model config fixes: H, T, S, C, X, Y."""
    return {"H": cfg.history, "T": cfg.horizon, "S": cfg.img_size, "C": cfg.bev_in,
            "X": cfg.grid.nx, "Y": cfg.grid.ny}


def resolve_shape(shape: tuple, dims: dict) -> tuple:
    """A symbolic shape with every known symbol replaced by its size (unknown symbols stay names)."""
    return tuple(dims.get(s, s) if isinstance(s, str) else s for s in shape)


def input_spec(cfg: ModelConfig) -> dict[str, tuple[tuple[int, ...], str]]:
    """Per-sample shape and dtype kind of every model input for ``cfg``."""
    dims = contract_dims(cfg)
    return {key: (resolve_shape(shape, dims), kind) for key, (shape, kind) in INPUTS.items()}


def dtype_kind(x: torch.Tensor) -> str:
    """"bool", "float" or "int": the contract's dtype kind of a tensor."""
    if x.dtype == torch.bool:
        return "bool"
    return "float" if x.is_floating_point() else "int"


def _shape_text(shape: tuple) -> str:
    """A shape as Python prints a tuple, symbols unquoted: (2, 10, 2), (B, T, 2), (4,)."""
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _bind(x: torch.Tensor, shape: tuple, dims: dict) -> tuple:
    """Bind the still unknown symbols of ``(B,) + shape`` to the sizes of ``x``; the resolved shape."""
    full = ("B",) + tuple(shape)
    if x.dim() == len(full):
        for sym, size in zip(full, x.shape, strict=True):
            if isinstance(sym, str) and sym not in dims:
                dims[sym] = int(size)
    return resolve_shape(full, dims)


def check_key(batch: dict, key: str, shape: tuple, kind: str, dims: dict, dtype=None) -> None:
    """Raise ValueError unless batch[key] is a finite tensor of shape (B,) + shape and that kind.

    Args:
        shape: per-sample shape; names in it are looked up in ``dims``, and a name not there yet
            (``B`` included) is bound to the size ``batch[key]`` has (``dims`` is updated).
        kind: "float", "int" or "bool". dtype: if given, the dtype every float tensor must have.
    """
    x = batch[key]
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"batch[{key!r}] must be a torch.Tensor, got {type(x).__name__}")
    want = _bind(x, shape, dims)
    if tuple(x.shape) != want:
        raise ValueError(f"batch[{key!r}] must have shape {_shape_text(want)}, got {tuple(x.shape)}")
    if dtype_kind(x) != kind:
        raise ValueError(f"batch[{key!r}] must be a {kind} tensor, got {x.dtype}")
    if kind == "float" and dtype is not None and x.dtype != dtype:
        raise ValueError(f"batch[{key!r}] is {x.dtype} but the model's weights are {dtype}")
    if kind == "float" and not torch.isfinite(x).all():
        raise ValueError(f"batch[{key!r}] contains non-finite values (NaN or inf)")


def _batch_size(batch: dict, key: str) -> int:
    x = batch[key]
    return x.shape[0] if isinstance(x, torch.Tensor) and x.dim() else -1


def validate_batch(batch: dict, cfg: ModelConfig, dtype: torch.dtype | None = None) -> None:
    """Check the model inputs of a collated batch before any computation.

    Raises ValueError naming the key for a missing key, a wrong shape or dtype, a non-finite
    value or a route command outside 0..3. Without ``cfg.use_infra`` the infrastructure keys
    may be absent (they are checked when present). ``dtype``: if given, the floating-point
    dtype every float input must have (the model passes its weights' dtype).
    """
    if not isinstance(batch, dict):
        raise ValueError(f"batch must be a dict of tensors, got {type(batch).__name__}")
    missing = [k for k in INPUTS if k not in batch and (cfg.use_infra or k not in INFRA_KEYS)]
    if missing:
        raise ValueError(f"batch is missing key(s) {missing} of the input contract")
    dims = dict(contract_dims(cfg), B=_batch_size(batch, "bev_ego"))
    for key, (shape, kind) in INPUTS.items():
        if key in batch:
            check_key(batch, key, shape, kind, dims, dtype)
    cmd = batch["command"]
    if ((cmd < 0) | (cmd >= N_COMMANDS)).any():
        raise ValueError(f"batch['command'] values must lie in 0..{N_COMMANDS - 1}, got {cmd.tolist()}")


def validate_targets(batch: dict, cfg: ModelConfig | None = None, inputs: tuple = ()) -> None:
    """Check the training targets of a collated batch, as :func:`validate_batch` checks inputs.

    Raises ValueError naming the key for a missing target, a wrong shape or dtype kind or a
    non-finite value. The :data:`OPTIONAL_TARGETS` are checked when present.

    Args:
        batch: the collated batch.
        cfg: if given, T, X and Y must be its sizes; otherwise (and always for B, N and M) each
            size is taken from the first key that carries it (``traj`` gives B and T).
        inputs: input keys the caller reads as well (e.g. ``("drivable",)``), checked the same way.
    """
    if not isinstance(batch, dict):
        raise ValueError(f"batch must be a dict of tensors, got {type(batch).__name__}")
    keys = [k for k in TARGETS if k not in OPTIONAL_TARGETS or k in batch] + list(inputs)
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ValueError(f"batch is missing key(s) {missing} of the target contract")
    dims = {} if cfg is None else {k: contract_dims(cfg)[k] for k in ("T", "X", "Y")}
    spec = {**TARGETS, **INPUTS}
    for key in keys:
        check_key(batch, key, *spec[key], dims)


# --------------------------------------------------------------------------- a random batch
def _rand(gen, *shape):
    return torch.rand(*shape, generator=gen)


def _randn(gen, *shape):
    return torch.randn(*shape, generator=gen)


def _random_bev(gen, cfg: ModelConfig, b: int) -> torch.Tensor:
    """(B, H, C, X, Y) BEV history: sparse binary occupancy, then uniform channels."""
    h, c, X, Y = cfg.history, cfg.bev_in, cfg.grid.nx, cfg.grid.ny
    return torch.cat([(_rand(gen, b, h, 1, X, Y) < 0.1).float(), _rand(gen, b, h, c - 1, X, Y)], dim=2)


def _random_inputs(cfg: ModelConfig, b: int, gen: torch.Generator) -> dict:
    """Model inputs: images, BEV histories, ego history/state, command, g_t, map, infra_valid."""
    h, s, X, Y = cfg.history, cfg.img_size, cfg.grid.nx, cfg.grid.ny
    speed = 2.0 + 8.0 * _rand(gen, b)  # m/s forward
    steps = torch.arange(-(h - 1), 1, dtype=torch.float32) * cfg.step_dt  # (H,) seconds, last 0
    ego_hist = torch.stack([speed[:, None] * steps, 0.1 * _randn(gen, b, h)], dim=-1)  # (B, H, 2)
    ego_hist[:, -1] = 0.0
    ego_state = torch.cat([speed[:, None], 0.3 * _randn(gen, b, 4)], dim=1)  # (B, 5)
    dt = 0.2 * _randn(gen, b)
    dpsi = math.pi * (2 * _rand(gen, b) - 1)
    geometry = torch.stack([40 * _randn(gen, b), 20 * _randn(gen, b), torch.sin(dpsi), torch.cos(dpsi),
                            dt, torch.exp(-dt.abs() / cfg.tau_c)], dim=1)  # (B, 6) g_t
    return {"img_ego": _rand(gen, b, 3, s, s), "img_inf": _rand(gen, b, 3, s, s),
            "bev_ego": _random_bev(gen, cfg, b), "bev_inf": _random_bev(gen, cfg, b),
            "ego_hist": ego_hist, "ego_state": ego_state,
            "command": torch.randint(0, N_COMMANDS, (b,), generator=gen), "pair_geometry": geometry,
            "drivable": (_rand(gen, b, 1, X, Y) < 0.5).float(),
            "infra_valid": torch.ones(b, dtype=torch.bool)}


def _random_targets(cfg: ModelConfig, b: int, n: int, valid_fraction: float, gen: torch.Generator) -> dict:
    """Targets and masks: trajectory, occupancy and its visibility split, flow, actors, UniV2X tracks."""
    T, X, Y = cfg.horizon, cfg.grid.nx, cfg.grid.ny
    tau = torch.arange(1, T + 1, dtype=torch.float32) * cfg.step_dt
    traj = torch.stack([6.0 * tau.expand(b, T), 0.2 * _randn(gen, b, T)], dim=-1)  # (B, T, 2)
    agents = torch.cat([60 * _rand(gen, b, T, n, 2) - 20, 4.0 + _rand(gen, b, T, n, 1),
                        1.8 + 0.2 * _rand(gen, b, T, n, 1), math.pi * (2 * _rand(gen, b, T, n, 1) - 1)], -1)
    present = torch.cat([agents[:, 0], 3 * _randn(gen, b, n, 2)], dim=-1)  # (B, N, 7)
    out = {"traj": traj, "traj_valid": torch.ones(b, T, dtype=torch.bool),
           "occ_present": (_rand(gen, b, X, Y) < 0.05).float(),
           "occ": (_rand(gen, b, T, X, Y) < 0.05).float(), "world_valid": torch.ones(b, T, dtype=torch.bool),
           "flow": _randn(gen, b, T, 2, X, Y), "flow_valid": _rand(gen, b, T, X, Y) < 0.05,
           "agents": agents, "agents_valid": _rand(gen, b, T, n) < valid_fraction,
           "agents_present": present, "agents_present_valid": _rand(gen, b, n) < valid_fraction}
    # the same actors as UniV2X obstacle tracks: the present box, then the future ones
    out["agents_univ2x"] = torch.cat([present[:, None, :, :5], agents], dim=1)             # (B, T + 1, N, 5)
    out["agents_univ2x_valid"] = torch.cat([out["agents_present_valid"][:, None], out["agents_valid"]], dim=1)
    # visibility split of occ, drawn from nothing (the generator is not advanced): even y columns seen
    # by the ego, odd ones by the roadside unit only; no sample is roadside-critical
    even = torch.arange(Y) % 2 == 0                                                        # (Y,)
    out["occ_ego_seen"] = (out["occ"] > 0.5) & even
    out["occ_roadside_only"] = (out["occ"] > 0.5) & ~even
    out["roadside_critical"] = torch.zeros(b, dtype=torch.bool)
    return out


def random_batch(cfg: ModelConfig, batch_size: int = 2, seed: int | torch.Generator = 0, agents: int = 3,
                 valid_fraction: float = 0.8) -> dict:
    """A random collated batch of the full contract for ``cfg`` (tests, FLOP counts, timings).

    Values are plausible in range (images in [0, 1], sparse occupancy and flow mask, a
    forward-driving ego, g_t with kappa_t = exp(-|dt| / tau_c)) but carry no scene: use real
    samples for anything measured on quality. It passes :func:`validate_batch` and
    :func:`validate_targets`.

    Args:
        cfg: model config giving H, T, the grid, the image size and the BEV channels.
        batch_size: B.
        seed: an int seed, or a torch.Generator to draw from (it is advanced).
        agents: N, the padded actor count of ``agents`` and ``agents_present``.
        valid_fraction: chance that an actor slot is valid (1.0: every slot).
    Returns:
        dict of tensors with batch dimension first, plus ``meta`` (lists, as after collate).
    """
    gen = seed if isinstance(seed, torch.Generator) else torch.Generator().manual_seed(int(seed))
    b = batch_size
    batch = {**_random_inputs(cfg, b, gen), **_random_targets(cfg, b, agents, valid_fraction, gen)}
    batch["meta"] = {"sequence": ["0000"] * b, "vehicle_frame": [f"{i:06d}" for i in range(b)],
                     "infrastructure_frame": [f"{i + 100:06d}" for i in range(b)],
                     "timestamp": [float(i) for i in range(b)]}
    return batch
