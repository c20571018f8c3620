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
