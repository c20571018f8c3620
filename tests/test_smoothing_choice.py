"""Held-out choice of a head rotation (passes/rotate_head_channels.py: choose_rotation)."""

import dataclasses

import numpy as np

from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.rotation import block_diagonal_rotation
from qvla_compiler.core.heldout import ChannelStats
from qvla_compiler.passes.rotate_head_channels import choose_rotation

W4A8 = QuantConfig(bits="w4a8", reduce_range=False)
W8A8 = QuantConfig(bits="w8a8", reduce_range=False)  # weight error small enough for the activation range to matter; machine-independent


def _stats(x: np.ndarray) -> ChannelStats:
    stats = ChannelStats(x.shape[-1], samples=len(x))
    stats.add(x, np.arange(len(x)) % 2)
    return stats


def test_rotation_kept_for_outlier_channels():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((8, 32, 64)).astype(np.float32)
    x[..., [3, 40]] *= 60.0  # two outlier channels set the per-tensor int8 range
    w = rng.standard_normal((64, 48)).astype(np.float32)
    choice = choose_rotation(_stats(x), w, None, block_diagonal_rotation(64, 32), W8A8)
    assert choice.validated and choice.rotate
    assert choice.heldout_error["rotated"] < 0.5 * choice.heldout_error["none"]


def test_rotation_dropped_where_the_grid_already_fits():
    """X and W already on their quantization grids: unrotated is exact, a Hadamard block mixes
    values off the grid."""
    rng = np.random.default_rng(1)
    x = rng.integers(-127, 128, (8, 32, 64)).astype(np.float32)
    x[:, 0, 0] = 127.0  # the per-tensor percentile range is the grid's
    w = rng.integers(-7, 8, (64, 48)).astype(np.float32)
    w[0] = 7.0  # every column's max |w| is 7: the int4 grid is the integers
    choice = choose_rotation(_stats(x), w, None, block_diagonal_rotation(64, 64), W4A8)
    assert choice.validated and not choice.rotate
    assert choice.heldout_error["none"] < choice.heldout_error["rotated"]


def test_single_sample_is_not_validated():
    x = np.random.default_rng(2).standard_normal((1, 16, 32)).astype(np.float32)
    stats = ChannelStats(32, samples=1)
    stats.add(x, np.array([0]))
    choice = choose_rotation(stats, np.ones((32, 8), np.float32), None, block_diagonal_rotation(32, 16), W4A8)
    assert choice.rotate and not choice.validated


def test_smoothing_factors_enter_the_check():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((8, 32, 64)).astype(np.float32)
    x[..., 5] *= 50.0
    w = rng.standard_normal((64, 16)).astype(np.float32)
    r = block_diagonal_rotation(64, 64)
    # the premise: a percentile clip keeps the outlier inside the activation grid (an mse clip cuts it)
    config = dataclasses.replace(W8A8, act_clip="percentile")
    plain = choose_rotation(_stats(x), w, None, r, config).heldout_error
    lam = np.where(np.arange(64) == 5, 50.0, 1.0).astype(np.float32)  # smoothing removes the outlier
    smoothed = choose_rotation(_stats(x), w, lam, r, config).heldout_error
    assert smoothed["none"] < 0.5 * plain["none"]
    # what is left for the rotation to gain is much less once smoothing took the outlier
    assert smoothed["none"] / smoothed["rotated"] < 0.8 * plain["none"] / plain["rotated"]


def test_rotation_pairs_r_with_its_transpose():
    """A non-symmetric R (random orthogonal 48-blocks): X R with R^T W is X W again, so the
    rotated error is quantization error only (pairing X R with R W would be ~100%)."""
    rng = np.random.default_rng(4)
    x = rng.standard_normal((8, 32, 96)).astype(np.float32)
    w = rng.standard_normal((96, 40)).astype(np.float32)
    r = block_diagonal_rotation(96, 48)
    assert not np.allclose(r, r.T)
    choice = choose_rotation(_stats(x), w, None, r, W8A8)
    assert choice.heldout_error["rotated"] < 0.05 and choice.heldout_error["none"] < 0.05


def test_quantized_v_pays_for_the_rotation_of_its_columns():
    """V's columns are rotated too: where W_v's columns are on the int4 grid and X_o has no
    outliers, the V term alone can make the rotation lose."""
    rng = np.random.default_rng(5)
    x_o = rng.standard_normal((8, 32, 64)).astype(np.float32)
    w_o = rng.standard_normal((64, 32)).astype(np.float32)
    x_v = rng.standard_normal((8, 32, 48)).astype(np.float32)
    w_v = rng.integers(-7, 8, (48, 64)).astype(np.float32)
    w_v[0] = 7.0  # every column's max |w| is 7: int4 represents W_v exactly
    r = block_diagonal_rotation(64, 64)
    o_only = choose_rotation(_stats(x_o), w_o, None, r, W4A8)
    with_v = choose_rotation(_stats(x_o), w_o, None, r, W4A8, v=(_stats(x_v), w_v, None))
    gap_o = o_only.heldout_error["rotated"] ** 2 - o_only.heldout_error["none"] ** 2
    gap_v = with_v.heldout_error["rotated"] ** 2 - with_v.heldout_error["none"] ** 2
    assert gap_v > gap_o + 0.005 and not with_v.rotate
