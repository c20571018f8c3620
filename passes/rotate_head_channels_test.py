from collections import Counter

import numpy as np
import pytest

from qvla_compiler.core.rotation import block_diagonal_rotation, orthogonal_block
from qvla_compiler.passes.rotate_head_channels import HeadRotation, RotateHeadChannelsPass
from ir_testing import attention_graph, rel_err, run_ort


@pytest.mark.parametrize("size", [4, 8, 6])
def test_blocks_are_orthogonal(size):
    b = orthogonal_block(size)
    np.testing.assert_allclose(b @ b.T, np.eye(size), atol=1e-12)


def test_rotation_is_block_diagonal():
    r = block_diagonal_rotation(16, 8)
    assert np.all(r[:8, 8:] == 0) and np.all(r[8:, :8] == 0)
    with pytest.raises(ValueError):
        block_diagonal_rotation(16, 6)


@pytest.mark.parametrize("block", [4, 8])
def test_rotation_through_attention_is_exact_and_adds_no_node(block):
    model, layers = attention_graph(heads=2, head_dim=8)
    x = np.random.default_rng(0).standard_normal((2, 5, 16)).astype(np.float32)
    y0 = run_ort(model, {"x": x})[0]
    ops = Counter(n.op_type for n in model.graph)
    assert RotateHeadChannelsPass([HeadRotation(layers["v"], layers["o"], block)])(model).modified
    assert Counter(n.op_type for n in model.graph) == ops
    assert rel_err(run_ort(model, {"x": x})[0], y0) < 1e-5


def test_zigzag_deals_each_heads_largest_channels_to_different_blocks():
    from qvla_compiler.core.rotation import permuted_block_rotation, zigzag_permutation

    absmax = np.random.default_rng(1).permutation(16).astype(float)  # head 8, blocks of 2: 4 blocks a head
    perm = zigzag_permutation(absmax, head=8, block=2)
    assert sorted(perm[:8]) == list(range(8)) and sorted(perm[8:]) == list(range(8, 16))  # within each head
    for h in (0, 8):
        top4 = set(np.argsort(-absmax[h:h + 8])[:4] + h)
        blocks = [set(perm[h + b * 2: h + b * 2 + 2]) for b in range(4)]
        assert all(len(block & top4) == 1 for block in blocks)  # one of the 4 largest per block
    r = permuted_block_rotation(perm, 16, 2)
    x = np.random.default_rng(2).standard_normal((3, 16))
    np.testing.assert_allclose(r @ r.T, np.eye(16), atol=1e-12)
    np.testing.assert_allclose(x @ r, x[:, perm] @ block_diagonal_rotation(16, 2), atol=1e-12)


def test_zigzag_rotation_through_attention_is_exact():
    from qvla_compiler.core.rotation import zigzag_permutation

    model, layers = attention_graph(heads=2, head_dim=8)
    x = np.random.default_rng(0).standard_normal((2, 5, 16)).astype(np.float32)
    y0 = run_ort(model, {"x": x})[0]
    perm = zigzag_permutation(np.random.default_rng(3).random(16), head=8, block=2)
    assert RotateHeadChannelsPass([HeadRotation(layers["v"], layers["o"], 2, perm)])(model).modified
    assert rel_err(run_ort(model, {"x": x})[0], y0) < 1e-5


# --- through attention written as one node ----------------------------------------------------------


def _rotate_fused(form, rotate_block=64, **kwargs):
    """The compile's head rotation (W8A8, no smoothing) on one fused-attention block of the backbone:
    (what O got, float error of the rewritten model)."""
    from fused_attention_testing import feeds_for, fused_attention_graph
    from ir_testing import reparameterize
    from qvla_compiler.core.calib_buffer import CalibrationBuffer
    from qvla_compiler.core.config import QuantConfig

    model, layers = fused_attention_graph(form, region="llm", **kwargs)
    feeds = feeds_for(model, batch=4)
    y0 = run_ort(model, feeds)[0]
    transforms = reparameterize(model, list(layers.values()), list(layers.values()), CalibrationBuffer(feeds),
                                QuantConfig(bits="w8a8", smooth=0, rotate_block=rotate_block))
    return transforms["o_proj"], rel_err(run_ort(model, feeds)[0], y0)


@pytest.mark.parametrize("form,kwargs,block", [
    ("onnx-4d", dict(mask="float", causal=True), 8),  # head size: V's last axis, as for the hand-written pattern
    ("onnx-3d", {}, 8),  # head size from kv_num_heads: 16 channels in 2 heads, not 16
    ("onnx-3d", dict(heads=2, head_dim=32), 16),  # the configured block when it divides the head size
    ("onnx-4d", dict(head_dim=6), 2),
    ("mha", dict(causal=True), 8),
    ("gqa", {}, 8),
], ids=str)
def test_rotation_through_fused_attention_is_exact_and_sized_by_the_head(form, kwargs, block):
    rotate_block = 16 if kwargs.get("head_dim") == 32 else 64
    got, err = _rotate_fused(form, rotate_block, **kwargs)
    assert got["rotated"] and got["rotate_block"] == block and got["rotate_into"] == "v_proj"
    assert err < 1e-5


@pytest.mark.parametrize("form,kwargs,why", [
    ("onnx-3d", dict(head_dim=5), "head size 5 shares no factor with the rotation block 64"),
    ("onnx-4d", dict(past=2), "no head rotation through Attention: Attention appends V to a past_value cache"),
    ("gqa", dict(packed=True, kv_heads=1), "no head rotation through GroupQueryAttention: GroupQueryAttention reads packed QKV"),
    ("onnx-4d", dict(kv_heads=1), "grouped-query attention: V has fewer channels"),
])
def test_fused_attention_that_cannot_take_a_head_rotation_says_why(form, kwargs, why):
    got, err = _rotate_fused(form, **kwargs)
    assert not got["rotated"] and why in got["rotate_skipped"] and err == 0.0


def test_compile_zigzag_order_comes_from_the_buffer_and_stays_exact():
    from ir_testing import reparameterize
    from qvla_compiler.core.calib_buffer import CalibrationBuffer
    from qvla_compiler.core.config import QuantConfig

    model, layers = attention_graph(heads=2, head_dim=32)
    x = np.random.default_rng(4).standard_normal((8, 5, 64)).astype(np.float32)
    x[..., 3] *= 20  # an outlier channel in the residual stream
    y0 = run_ort(model, {"x": x})[0]
    transforms = reparameterize(model, list(layers.values()), list(layers.values()), CalibrationBuffer({"x": x}),
                                QuantConfig(bits="w8a8", layout="all", smooth=0, rotate_block=16, rotate_zigzag=True))
    o = transforms[layers["o"].name]
    assert o["rotated"] and o["rotate_zigzag"] and o["rotate_block"] == 16
    assert rel_err(run_ort(model, {"x": x})[0], y0) < 1e-5
