"""Scene tokenization, condition tokens and the latent resampler (Sec. 3.2.3)."""
import torch

from v2xwam_lite import ModelConfig
from v2xwam_lite.model.latent import (
    ConditionTokens,
    SceneResampler,
    SceneTokenizer,
    fourier_features,
    history_features,
    token_centres,
)

TINY = ModelConfig.tiny()  # 32 x 32 grid, 16 x 16 features, token_patch 4 -> 4 x 4 tokens


def test_token_centres_cover_the_grid_symmetrically():
    c = token_centres(TINY)
    assert c.shape == (16, 2)
    # token a of n = 4 along an axis sits at normalized -1 + (2a + 1) / 4
    expected_axis = torch.tensor([-0.75, -0.25, 0.25, 0.75])
    assert torch.allclose(c[:, 0], expected_axis.repeat_interleave(4))  # u_x, row-major over i
    assert torch.allclose(c[:, 1], expected_axis.repeat(4))             # u_y


def test_fourier_features_at_zero():
    f = fourier_features(torch.zeros(3, 2))
    assert f.shape == (3, 16)
    assert torch.all(f[:, :8] == 0) and torch.all(f[:, 8:] == 1)  # sin 0, cos 0


def test_history_differences_of_constant_velocity():
    t = torch.arange(-3, 1, dtype=torch.float32)  # 4 past steps, last at 0
    hist = torch.stack([5.0 * t, -1.0 * t], dim=-1)[None]  # (1, 4, 2), 5 m and -1 m per step
    f = history_features(hist)
    assert f.shape == (1, 2 * (4 + 3 + 2))
    d1, d2 = f[0, 8:14].view(3, 2), f[0, 14:].view(2, 2)
    assert torch.allclose(d1, torch.tensor([[5.0, -1.0]] * 3))
    assert torch.all(d2 == 0)


def test_tokenizer_shape():
    tok = SceneTokenizer(TINY)
    assert tok(torch.randn(2, TINY.bev_channels, 16, 16)).shape == (2, 16, TINY.d_model)


def test_condition_tokens_and_command():
    cond = ConditionTokens(TINY)
    args = (torch.randn(2, 4, 2), torch.randn(2, 5), torch.randn(2, 6))
    a = cond(*args, torch.tensor([0, 1]))
    b = cond(*args, torch.tensor([0, 2]))
    assert a.shape == (2, 3, TINY.d_model)
    assert torch.equal(a[:, :2], b[:, :2]) and torch.equal(a[0], b[0])  # only sample 1's
                                                                        # command token differs
    assert not torch.allclose(a[1, 2], b[1, 2])


def test_resampler_shape_and_dependence_on_tokens():
    torch.manual_seed(0)
    res = SceneResampler(TINY)
    tokens = torch.randn(2, 19, TINY.d_model)
    z = res(tokens)
    assert z.shape == (2, TINY.n_latents, TINY.d_model)
    assert not torch.allclose(z, res(tokens + torch.randn_like(tokens)))
    # cross-attention without positions inside the keys is invariant to the token order
    perm = torch.randperm(19)
    assert torch.allclose(z, res(tokens[:, perm]), atol=1e-5)
