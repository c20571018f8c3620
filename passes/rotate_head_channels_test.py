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
