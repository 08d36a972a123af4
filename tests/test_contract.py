"""The batch contract (docs/DESIGN.md section 4) is one definition: producers and consumers agree with it."""
import dataclasses
import re

import pytest
import torch

from v2xwam_lite import ModelConfig, losses, model
from v2xwam_lite.contract import (
    INPUTS,
    OUTPUT_KEYS,
    TARGETS,
    input_spec,
    random_batch,
    validate_batch,
    validate_targets,
)
from v2xwam_lite.model.wam import V2XWAM

TINY = ModelConfig.tiny()


def test_input_spec_is_the_design_table_for_the_paper_grid():
    s, h = 224, 4
    assert input_spec(ModelConfig.lite()) == {
        "img_ego": ((3, s, s), "float"), "img_inf": ((3, s, s), "float"),
        "bev_ego": ((h, 3, 128, 128), "float"), "bev_inf": ((h, 3, 128, 128), "float"),
        "ego_hist": ((h, 2), "float"), "ego_state": ((5,), "float"), "command": ((), "int"),
        "pair_geometry": ((6,), "float"), "drivable": ((1, 128, 128), "float"), "infra_valid": ((), "bool")}


@pytest.mark.parametrize("preset", ["tiny", "lite"])
def test_random_batch_passes_both_checks(preset):
    cfg = ModelConfig.preset(preset)
    batch = random_batch(cfg, 2)
    validate_batch(batch, cfg)
    validate_targets(batch, cfg)
    validate_targets(batch)                                   # sizes read from the batch agree
    X, Y, T = cfg.grid.nx, cfg.grid.ny, cfg.horizon
    assert batch["flow"].shape == (2, T, 2, X, Y) and batch["agents"].shape == (2, T, 3, 5)
    assert set(INPUTS) | set(TARGETS) | {"meta"} == set(batch)


def test_random_batch_seed_agents_and_valid_fraction():
    a = random_batch(TINY, 2, seed=7)
    b = random_batch(TINY, 2, torch.Generator().manual_seed(7))
    assert all(torch.equal(a[k], b[k]) for k in INPUTS)
    assert not torch.equal(a["img_ego"], random_batch(TINY, 2, seed=8)["img_ego"])
    full = random_batch(TINY, 3, agents=4, valid_fraction=1.0)
    assert full["agents"].shape == (3, TINY.horizon, 4, 5) and full["agents_present"].shape == (3, 4, 7)
    assert full["agents_valid"].all() and full["agents_present_valid"].all()
    g = full["pair_geometry"]
    assert torch.allclose(g[:, 5], torch.exp(-g[:, 4].abs() / TINY.tau_c))         # kappa_t of dt


@pytest.mark.parametrize("switch", [{}, {"use_infra": False}, {"coupling": False}, {"reliability": False}])
def test_model_outputs_are_exactly_the_contract_output_keys(switch):
    cfg = dataclasses.replace(TINY, **switch)
    torch.manual_seed(0)
    out = V2XWAM(cfg)(random_batch(cfg, 1))
    assert tuple(out) == OUTPUT_KEYS
    assert set(losses.OUTPUT_KEYS) <= set(OUTPUT_KEYS)


def test_model_validate_batch_is_the_contract_check():
    assert model.validate_batch is validate_batch
    batch = random_batch(TINY)
    net = V2XWAM(TINY)
    net.validate_batch(batch)
    with pytest.raises(ValueError, match=re.escape("batch['bev_inf'] must have shape (2, 4, 3, 32, 32)")):
        net.validate_batch(dict(batch, bev_inf=batch["bev_inf"][:, 1:]))
    with pytest.raises(ValueError, match="img_ego.*float64 but the model's weights are torch.float32"):
        net.validate_batch(dict(batch, img_ego=batch["img_ego"].double()))


def test_validate_targets_against_a_config_and_between_keys():
    batch = random_batch(TINY)
    longer = dataclasses.replace(TINY, horizon=TINY.horizon + 2)
    with pytest.raises(ValueError, match=re.escape("batch['traj'] must have shape (2, 12, 2), got (2, 10,")):
        validate_targets(batch, longer)
    with pytest.raises(ValueError, match=re.escape("batch['agents_valid'] must have shape (2, 10, 3)")):
        validate_targets(dict(batch, agents_valid=batch["agents_valid"][:, :, :2]))
    with pytest.raises(ValueError, match=re.escape("batch['traj'] must have shape (B, T, 2), got (2, 20)")):
        validate_targets(dict(batch, traj=batch["traj"].flatten(1)))


def test_present_actors_are_optional_but_checked():
    batch = random_batch(TINY)
    validate_targets({k: v for k, v in batch.items() if not k.startswith("agents_present")})
    with pytest.raises(ValueError, match=re.escape("batch['agents_present'] must have shape (2, 3, 7)")):
        validate_targets(dict(batch, agents_present=batch["agents_present"][..., :5]))
    with pytest.raises(ValueError, match=re.escape("batch['agents_present_valid'] must be a bool tensor")):
        validate_targets(dict(batch, agents_present_valid=batch["agents_present_valid"].float()))
