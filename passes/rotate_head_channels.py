"""Block-diagonal orthogonal rotation of an O projection's input, folded into V and W_o.

The O projection reads X = merge_heads(P V) with V = x W_v + b_v and P the softmax weights. For an
orthogonal R acting within each head (block diagonal, blocks dividing the head size),

    X R = merge_heads(P (V R)),   so   W_v' = W_v R,  b_v' = b_v R,  W_o' = R^T W_o

and X W_o = (X R)(R^T W_o) exactly. A rotation spreads an outlier channel over its block, which
flattens the per-tensor activation range of X before it is quantized (the DuQuant/QuaRot effect).
R's blocks are normalised Hadamard matrices (power-of-two size) or seeded random orthogonal ones.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import onnx_ir as ir

from qvla_compiler.ir.fold import rotate_input_channels, rotate_output_channels
from qvla_compiler.ir.linear import LinearLayer


def orthogonal_block(size: int, seed: int = 0) -> np.ndarray:
    if size & (size - 1) == 0:
        h = np.ones((1, 1))
        while h.shape[0] < size:
            h = np.block([[h, h], [h, -h]])
        return h / np.sqrt(size)
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((size, size)))
    return q * np.sign(np.diag(r))


def block_diagonal_rotation(channels: int, block: int, seed: int = 0) -> np.ndarray:
    if channels % block:
        raise ValueError(f"{channels} channels do not split into blocks of {block}")
    r = np.zeros((channels, channels))
    b = orthogonal_block(block, seed)
    for i in range(0, channels, block):
        r[i : i + block, i : i + block] = b
    return r


@dataclasses.dataclass
class HeadRotation:
    v: LinearLayer
    o: LinearLayer
    block: int  # divides the head size


class RotateHeadChannelsPass(ir.passes.InPlacePass):
    def __init__(self, rotations: Sequence[HeadRotation], seed: int = 0):
        super().__init__()
        self.rotations, self.seed = rotations, seed

    def call(self, model: ir.Model) -> ir.passes.PassResult:
        for rot in self.rotations:
            r = block_diagonal_rotation(rot.o.in_features, rot.block, self.seed)
            rotate_output_channels(rot.v.node, rot.v.bias, r)
            rotate_input_channels(rot.o.node, r)
        return ir.passes.PassResult(model, modified=bool(self.rotations))
