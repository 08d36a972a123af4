"""The values the paper gives, pinned where the library keeps them (Table 1 and Sec. 4.1.2).

Each expected value is written out as the paper prints it, with the place it comes from.
"""
from __future__ import annotations

import pytest
import torch

from v2xwam_lite import AugmentConfig, LossWeights, ModelConfig, TrainConfig
from v2xwam_lite.ablate import train_config
from v2xwam_lite.evaluate import OCC_THRESHOLD
from v2xwam_lite.model.comm import config_message_nbytes
from v2xwam_lite.train import EMA, build_optimizer


def test_loss_weights_are_table_1():
    w = LossWeights()
    # Table 1 (tab:loss_weights), Planning
    assert w.best == 1.00    # lambda_best
    assert w.top == 1.25     # lambda_top
    assert w.mode == 0.35    # lambda_mode
    assert w.act == 0.15     # lambda_act
    assert w.tail == 0.70    # lambda_tail
    assert w.prog == 0.30    # lambda_prog
    assert w.smooth == 0.04  # lambda_smooth
    assert w.div == 0.015    # lambda_div
    # Table 1, Safety
    assert w.col == 4.00     # lambda_col
    assert w.road == 1.25    # lambda_road
    # Table 1, Occupancy
    assert w.tv == 0.75      # lambda_Tv
    assert w.dir == 0.20     # lambda_dir
    assert w.pres == 0.50    # lambda_pres
    # Table 1, Flow
    assert w.epe == 0.25     # lambda_EPE
    assert w.mot == 0.20     # lambda_mot
    assert w.bg == 0.005     # lambda_bg
    # Table 1, Joint
    assert w.world == 1.00   # lambda_world
    assert w.flow == 2.00    # lambda_flow


def test_paper_model_is_sec_4_1_2():
    cfg = ModelConfig.paper()
    assert cfg.d_model == 256           # Sec. 4.1.2: "a feature dimension of 256"
    assert cfg.heads == 8               # Sec. 4.1.2: "with eight attention heads"
    assert cfg.n_latents == 96          # Sec. 4.1.2: "compressed into 96 latent tokens"
    assert cfg.modes == 6               # Sec. 4.1.2: "predicts six parallel trajectory modes"
    assert cfg.world_channels == 128    # Sec. 4.1.2: "The spatial world representation contains 128 channels"
    # Sec. 4.1.2: "a 12x64x64 message"
    assert (cfg.msg_channels, cfg.msg_height, cfg.msg_width) == (12, 64, 64)
    assert cfg.q_max == 127             # Sec. 4.1.2: "channel-wise INT8 quantization" (codes in [-127, 127])
    assert config_message_nbytes(cfg) == 49_200  # Sec. 4.1.2: "each message requires 49,200 bytes"
    assert cfg.comm_hz == 2.0           # Sec. 4.1.2: "the communication frequency of 2 Hz"
    assert config_message_nbytes(cfg) * cfg.comm_hz == 98_400  # Sec. 4.1.2: "98,400 B/s"
    assert cfg.alpha_scene_plan == 0.03    # Sec. 4.1.2: scene-to-planner routing coefficient
    assert cfg.alpha_action_world == 0.05  # Sec. 4.1.2: action-to-world routing coefficient
    assert cfg.alpha_world_action == 0.05  # Sec. 4.1.2: world-to-action routing coefficient


def test_paper_model_keeps_the_sec_4_1_1_input():
    cfg = ModelConfig.paper()
    g = cfg.grid
    assert (g.x_min, g.x_max) == (-50.0, 100.0)  # Sec. 4.1.1: [-50, 100] m along the forward axis
    assert (g.y_min, g.y_max) == (-50.0, 50.0)   # Sec. 4.1.1: [-50, 50] m along the lateral axis
    assert (g.z_min, g.z_max) == (-4.0, 4.0)     # Sec. 4.1.1: [-4, 4] m vertically
    assert (g.nx, g.ny) == (128, 128)            # Sec. 4.1.1: "a 128x128 grid"
    assert cfg.bev_in == 3                       # Sec. 4.1.1: occupancy, max height, log density
    assert cfg.img_size == 224                   # Sec. 4.1.1: "resized to 224x224 pixels"
    assert cfg.history == 4                      # Sec. 4.1.1: "Four historical BEV observations"
    assert cfg.horizon == 10                     # Sec. 4.1.1: "ten future steps"
    assert cfg.step_dt == 0.5                    # Sec. 4.1.1: "a temporal resolution of 0.5 s"


def test_train_config_defaults_are_sec_4_1_2():
    tc = TrainConfig()
    assert tc.batch_size == 8            # Sec. 4.1.2: "AdamW with a batch size of 8"
    assert tc.lr == 2e-4                 # Sec. 4.1.2: "The base learning rate is 2x10^-4"
    assert tc.world_lr_mult == 1.25      # Sec. 4.1.2: world-modeling parameters
                                         # "use a 1.25 learning-rate multiplier"
    assert tc.weight_decay == 1e-2       # Sec. 4.1.2: "weight decays are 10^-2 and 5x10^-4"
    assert tc.world_weight_decay == 5e-4  # Sec. 4.1.2: (same sentence, world-modeling parameters)
    assert tc.warmup_frac == 0.06        # Sec. 4.1.2: "linearly warmed up over
                                         # the first 6% of training steps"
    assert tc.grad_clip == 2.0           # Sec. 4.1.2: "The gradient norm is clipped at 2.0"
    assert tc.ema_decay == 0.999         # Sec. 4.1.2: "an exponential moving
                                         # average with a decay factor of 0.999"
    assert tc.ema_warmup is False        # Sec. 4.1.2 names no EMA warm-up: 0.999 from the first update
    assert tc.epochs == 40               # Sec. 4.1.2: "trained for at most 40 epochs"
    assert tc.patience == 8              # Sec. 4.1.2: "early stopping ... after eight consecutive epochs"
    assert TrainConfig.paper() == tc and TrainConfig.preset("paper") == tc  # what --preset paper trains with


def test_paper_recipe_uses_adamw_and_a_plain_ema():
    model = torch.nn.Linear(2, 2)
    model.world_parameters = lambda: []  # no world-model group in a plain module
    assert isinstance(build_optimizer(model, TrainConfig()), torch.optim.AdamW)  # Sec. 4.1.2: "using AdamW"
    ema = EMA(model, TrainConfig().ema_decay, warmup=TrainConfig().ema_warmup)
    assert ema.decay_at(1) == 0.999 and ema.decay_at(9_000) == 0.999  # Sec. 4.1.2: decay 0.999 throughout


def test_short_cpu_recipes_keep_the_ema_warm_up():
    # not from the paper: the lite/tiny recipe, the demo and the ablations warm the EMA decay up
    lite = TrainConfig.lite()
    assert lite.ema_warmup is True and lite.replace(ema_warmup=False) == TrainConfig()
    assert TrainConfig.preset("lite") == lite and TrainConfig.preset("tiny") == lite
    assert train_config(steps=10).ema_warmup is True
    warm = EMA(torch.nn.Linear(1, 1), lite.ema_decay, warmup=lite.ema_warmup)
    assert warm.decay_at(1) == pytest.approx(2 / 11)  # min(0.999, (1 + n) / (10 + n)) at n = 1


def test_augmentations_and_threshold_are_sec_4_1_2():
    a = AugmentConfig()
    assert a.photometric == 0.12         # Sec. 4.1.2: "photometric image
                                         # augmentation with a strength of 0.12"
    assert a.bev_block_dropout == 0.04   # Sec. 4.1.2: "spatial BEV block dropout with a probability of 0.04"
    assert a.bev_noise == 0.01           # Sec. 4.1.2: "Gaussian BEV noise with a standard deviation of 0.01"
    assert a.infra_dropout == 0.03       # Sec. 4.1.2: "infrastructure dropout with a probability of 0.03"
    assert OCC_THRESHOLD == 0.30         # Sec. 4.1.2: "The occupancy decision threshold is fixed at 0.30"
