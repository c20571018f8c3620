"""Orthogonal rotations folded into weights: normalised Hadamard blocks (power-of-two sizes) or
seeded random orthogonal ones, assembled block-diagonally (a rotation that acts within each
attention head, or within blocks of a residual stream), optionally after DuQuant's zigzag
permutation, which deals each head's channels out to its blocks by decreasing max|x| in the order
0, 1, ..., n-1, n-1, ..., 0, 0, 1, ... so that every block gets one of the n largest, one of the
next n, and so on: the outliers are spread evenly before each block's rotation smears them out."""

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


def zigzag_permutation(absmax: np.ndarray, head: int, block: int) -> np.ndarray:
    """perm with X[:, perm] the zigzag order within each head (module docstring): positions
    b*block .. (b+1)*block - 1 of a head hold the channels dealt to block b."""
    channels = absmax.size
    if channels % head or head % block:
        raise ValueError(f"{channels} channels, head {head}, block {block}: blocks must tile the heads")
    blocks = head // block
    perm = np.empty(channels, np.int64)
    for start in range(0, channels, head):
        order = start + np.argsort(-np.asarray(absmax[start:start + head]), kind="stable")
        dealt: list[list[int]] = [[] for _ in range(blocks)]
        for k, channel in enumerate(order):
            turn, i = divmod(k, blocks)
            dealt[i if turn % 2 == 0 else blocks - 1 - i].append(int(channel))
        perm[start:start + head] = np.concatenate(dealt)
    return perm


def permuted_block_rotation(perm: np.ndarray | None, channels: int, block: int, seed: int = 0) -> np.ndarray:
    """R = P B: X R = (X[:, perm]) B, the permutation P then the block-diagonal rotation B; both act
    within a head when perm does, so R does."""
    rotation = block_diagonal_rotation(channels, block, seed)
    if perm is None:
        return rotation
    return rotation[np.argsort(perm)]  # rows of B reordered: (P B)[perm[j]] = B[j]
