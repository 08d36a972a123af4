"""Pair geometry and temporal confidence (eq:pair_geometry, eq:temporal_confidence) in closed form."""
import math

import numpy as np
import pytest
import torch

from v2xwam_lite import ModelConfig
from v2xwam_lite.contract import KAPPA_INDEX, random_batch
from v2xwam_lite.data.pair import pair_geometry, pose_pair_geometry
from v2xwam_lite.geometry import Transform3D
from v2xwam_lite.model.wam import V2XWAM

TINY = ModelConfig.tiny()


def test_pose_pair_geometry_of_a_quarter_turn():
    pose = Transform3D.from_pose2d(10.0, -5.0, math.pi / 2, z=6.0)
    g = pose_pair_geometry(pose, dt=-0.25, tau_c=0.5)
    assert g.dtype == np.float32 and g.shape == (6,)
    assert np.allclose(g, [10.0, -5.0, 1.0, 0.0, -0.25, math.exp(-0.5)], atol=1e-6)
    assert g[KAPPA_INDEX] == pytest.approx(math.exp(-0.5))


def test_pair_geometry_batched_and_float32():
    g = pair_geometry(torch.tensor([0.0, 3.0]), torch.tensor([1.0, -2.0]), torch.tensor([0.0, math.pi]),
                      torch.tensor([0.0, 1.0]), 0.5)
    assert g.dtype == torch.float32 and g.shape == (2, 6)
    expected = torch.tensor([[0.0, 1.0, 0.0, 1.0, 0.0, 1.0], [3.0, -2.0, 0.0, -1.0, 1.0, math.exp(-2.0)]])
    assert torch.allclose(g, expected, atol=1e-6)


def test_the_model_reads_kappa_from_the_batch():
    """kappa_t is taken from g_t as given, even where it disagrees with exp(-|dt| / tau_c)."""
    batch = random_batch(TINY, 2)
    batch["pair_geometry"][:, 4] = 0.0                        # dt = 0 would give kappa = 1
    batch["pair_geometry"][:, KAPPA_INDEX] = torch.tensor([0.25, 0.0])
    torch.manual_seed(0)
    out = V2XWAM(TINY)(batch)
    assert torch.equal(out["kappa"], torch.tensor([0.25, 0.0]))
    assert out["reliability_total"][1].abs().max() == 0      # R = kappa R_spa vanishes with kappa
    assert out["reliability_total"][0].abs().max() > 0
