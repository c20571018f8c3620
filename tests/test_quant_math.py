import numpy as np
import pytest

from qvla_compiler.core.quant_math import StreamingAbsHistogram, activation_clip, activation_scale, qrange, quantize_weight


@pytest.mark.parametrize("bits,block", [(8, 0), (4, 0), (4, 32), (4, 64), (8, 128)])
def test_weight_quantization_is_symmetric_in_range_and_mse_optimal_on_grid(bits, block):
    rng = np.random.default_rng(0)
    w = rng.standard_normal((130, 24)).astype(np.float32)  # K not a multiple of the block
    w[3, 5] = 12.0  # an outlier the clip search should not let dominate a per-channel scale blindly
    qw = quantize_weight(w, bits, block)
    lo, hi = qrange(bits)
    assert qw.q.dtype == np.int8 and qw.q.min() >= lo and qw.q.max() <= hi
    assert qw.scale.shape == ((24,) if block == 0 else (-(-130 // block), 24))
    err = ((qw.dequantize() - w) ** 2).sum()
    plain = quantize_weight(w, bits, block, divisors=(1.0,))  # maxabs / qmax only
    assert err <= ((plain.dequantize() - w) ** 2).sum() + 1e-6


def test_zero_weight_column_does_not_divide_by_zero():
    w = np.zeros((32, 4), np.float32)
    qw = quantize_weight(w, 4)
    assert np.all(qw.q == 0) and np.all(np.isfinite(qw.scale))


def test_streaming_percentile_matches_numpy_and_merge_is_exact():
    rng = np.random.default_rng(1)
    parts = [rng.standard_normal(20000) * s for s in (0.5, 1.0, 3.0, 0.1)]
    h = StreamingAbsHistogram()
    for p in parts:
        h.update(p)
    pooled = np.abs(np.concatenate(parts))
    for q in (50.0, 99.0, 99.9):
        assert h.percentile(q) == pytest.approx(np.percentile(pooled, q), rel=1e-2)
    a, b = StreamingAbsHistogram(), StreamingAbsHistogram()
    for p in parts[:2]:
        a.update(p)
    for p in parts[2:]:
        b.update(p)
    assert np.array_equal(a.merge(b).counts, h.counts)


def test_activation_scale_maps_percentile_to_qmax():
    assert activation_scale(12.7, 8) == pytest.approx(0.1)
    assert activation_scale(0.0, 8) > 0


def test_reduced_range_weights_stay_within_7_bits():
    from qvla_compiler.core.config import QuantConfig

    w = np.random.default_rng(0).standard_normal((64, 16)).astype(np.float32)
    q = quantize_weight(w, 8, qmax=63)
    assert np.abs(q.q).max() == 63
    np.testing.assert_allclose(q.dequantize(), w, atol=np.abs(w).max() / 63)
    assert QuantConfig(bits="w8a8", reduce_range=True).weight_qmax == 63
    assert QuantConfig(bits="w8a8", reduce_range=False).weight_qmax is None
    assert QuantConfig(bits="w4a8", reduce_range=True).weight_qmax is None  # 7 * 255 * 2 fits int16
    assert QuantConfig(bits="w8a16").weight_qmax is None  # weight-only computes in float: nothing saturates
    # the qdq form too: ORT's default level and OpenVINO run it on the same saturating U8S8 GEMMs
    assert QuantConfig(bits="w8a8", target="qdq").weight_qmax == 63
    assert QuantConfig(bits="w8a8", target="qdq", cpu="vnni").weight_qmax is None


def test_head_rotation_defaults_by_weight_bits():
    """rotate=None: 8-bit weights get the head rotation, 4-bit ones do not; explicit values win."""
    from qvla_compiler.core.config import QuantConfig

    assert [QuantConfig(bits=b).rotate_heads for b in ("w4a8", "w4a4", "w4a16", "w8a8", "w8a16")] == \
        [False, False, False, True, True]
    assert QuantConfig(bits="w4a8", rotate=True).rotate_heads
    assert not QuantConfig(bits="w8a8", rotate=False).rotate_heads


def _quantization_mse(x: np.ndarray, clip: float, bits: int) -> float:
    s = clip / qrange(bits)[1]
    lo, hi = qrange(bits)
    return float(np.mean((x - s * np.clip(np.round(x / s), lo, hi)) ** 2))


@pytest.mark.parametrize("bits", [4, 8])
@pytest.mark.parametrize("dist", ["laplace", "gaussian product", "uniform"])
def test_mse_clip_has_the_least_quantization_error_of_the_clips_tried(bits, dist):
    """On samples of a distribution the MSE clip (from the histogram alone) quantizes x with no
    more error than the percentile clips or the max, measured exactly on the samples."""
    rng = np.random.default_rng(1)
    n = 200_000
    x = {"laplace": rng.laplace(size=n), "gaussian product": rng.standard_normal(n) * rng.standard_normal(n),
         "uniform": rng.uniform(-1, 1, n)}[dist].astype(np.float32)
    hist = StreamingAbsHistogram()
    hist.update(x)
    mse = activation_clip(hist, "mse", 99.9, bits)
    assert mse == activation_clip(np.abs(x), "mse", 99.9, bits)  # from an array: the same histogram
    ours = _quantization_mse(x, mse, bits)
    for p in (99.0, 99.9, 99.99, 100.0):
        assert ours <= 1.01 * _quantization_mse(x, activation_clip(hist, "percentile", p, bits), bits), p
    if dist == "uniform":
        if bits == 8:
            assert mse == pytest.approx(1.0, rel=0.02)  # nothing to clip: the range itself
    else:
        assert mse < np.abs(x).max() * (0.5 if bits == 4 else 0.9)  # heavy tails are clipped


def test_percentile_clip_is_numpys_percentile_for_arrays():
    a = np.abs(np.random.default_rng(2).standard_normal(10_000))
    assert activation_clip(a, "percentile", 99.9, 8) == float(np.percentile(a, 99.9))
    from qvla_compiler.core.config import QuantConfig

    with pytest.raises(Exception, match="act_clip must be one of"):
        QuantConfig(act_clip="entropy")


def test_mse_clip_keeps_outliers_that_cost_more_clipped_and_falls_back_when_bins_are_too_coarse():
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.standard_normal(100_000), [1e4, -2e4]]).astype(np.float32)
    hist = StreamingAbsHistogram()
    hist.update(x)
    # clipping two values of 1e4 costs more squared error than rounding 1e5 unit values to zero
    assert activation_clip(hist, "mse", 99.9, 4) > 1e4
    coarse = StreamingAbsHistogram()
    coarse.range, coarse.counts[0], coarse.counts[-1] = 4096.0, 10**9, 1  # all but one value in bin 0
    assert coarse.mse_clip(7) == coarse.percentile(99.99) < 8 * coarse.range / coarse.bins
