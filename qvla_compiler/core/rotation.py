"""Orthogonal rotations folded into weights: normalised Hadamard blocks (power-of-two sizes) or
seeded random orthogonal ones, assembled block-diagonally (a rotation that acts within each
attention head, or within blocks of a residual stream)."""

from __future__ import annotations

import numpy as np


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
