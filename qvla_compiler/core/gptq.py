"""GPTQ: weight rounding with error feedback through the input's second moment (Frantar et al. 2022).

For a linear y = x W with W (K, N) and calibration inputs X (rows, K), rounding to nearest
minimises each |w - q| alone; GPTQ minimises the output error

    || X W - X Q ||_F^2  =  sum_n (w_n - q_n)^T H (w_n - q_n),     H = X^T X  (K x K)

one input row k at a time: after rounding row k of W, the rows not yet rounded absorb its error
through H^-1 (the optimal update of the remaining weights, OBS):

    e   = (W[k] - Q[k]) / U[k, k]          U = chol(H^-1) upper, so U[k, k:] is the row of
    W[k+1:] -= U[k, k+1:]^T e              H^-1 restricted to rows not yet rounded, scaled

processed in blocks of rows with a lazy update of the rest (the paper's algorithm; the same as
onnxruntime.quantization's GPTQ and auto-gptq). Damping H += damp * mean(diag H) * I keeps the
Cholesky defined; inputs that are always zero (diag H = 0) get diag 1 and weight 0. With
`act_order` the rows are visited by decreasing diag H (largest activations first).

The integer grid and the scales are the RTN ones of `quant_math.quantize_weight` (the MSE-searched
clip per channel or per block, computed from the float weight), so the stored format, the kernels
and every later pass are unchanged: only which integer each weight rounds to differs.

Memory: H is float64 K x K per distinct input tensor (8 K^2 bytes: 32 MB at K = 2048, 2 GB at a
real-size MLP's K = 16384), one per unrolled step of a shared weight. Holding every H of a model at
once is what made a compile's peak memory grow with depth, so the weights are rounded in groups
(`hessian_groups`) whose Hessians fit a budget: each group's inputs are accumulated in one pass
over the calibration buffer (the first group's during the activation calibration pass itself), its
weights rounded, its Hessians freed. Weights that share an input (q/k/v after one norm) stay in one
group, so no input is accumulated twice. Every H is the same sum whatever the grouping. The default
budget is half the float model's weight bytes (at least 256 MB): the compile holds the model about
twice anyway, and a real-size model is not cut into a pass over the buffer per layer (pi0.5's full
action expert: 18 groups at 256 MB, 541 s under load, each pass building an ORT session of the
1.7 GB graph; 3 groups by default, 126 s idle, the same integer weights).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from qvla_compiler.core.quant_math import QuantizedWeight, qrange, quantize_weight

_BLOCK_ROWS = 128  # rows rounded before the lazy update of the rest (speed only; same result)


class HessianAccumulator:
    """H = sum X^T X over streamed activations (..., K) (float64), and how many rows made it."""

    def __init__(self):
        self.h: np.ndarray | None = None
        self.rows = 0

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        x = x.reshape(-1, x.shape[-1])
        if self.h is None:
            self.h = np.zeros((x.shape[1], x.shape[1]), np.float64)
        self.h += x.T @ x
        self.rows += x.shape[0]


@dataclasses.dataclass(frozen=True)
class HessianGroup:
    """Weights rounded together, and the distinct inputs whose X^T X they need."""

    weights: tuple[str, ...]
    inputs: tuple[str, ...]
    bytes: int  # the inputs' float64 Hessians together


def hessian_budget(weight_bytes: int, megabytes: float | None) -> int:
    """Bytes of Hessians held at once: `megabytes`, or by default half the float model's weight
    bytes, at least 256 MB."""
    if megabytes is not None:
        return int(megabytes * 2**20)
    return max(256 * 2**20, weight_bytes // 2)


def hessian_groups(readers: Sequence[tuple[str, str, int]], budget_bytes: int) -> list[HessianGroup]:
    """`readers` = (weight key, input name, K) per linear, in the order their weights are rounded:
    the weights in that order, packed greedily into groups whose Hessians (8 K^2 bytes per distinct
    input) fit `budget_bytes`. Weights linked through a shared input form one unit (never split); a
    unit larger than the budget is a group of its own."""
    parent: dict[str, str] = {}

    def root(node: str) -> str:
        while parent.setdefault(node, node) != node:
            node = parent[node]
        return node

    width = {name: k for _, name, k in readers}
    for key, name, _ in readers:  # union-find over weights and the inputs they read
        parent[root(f"w:{key}")] = root(f"x:{name}")
    units: dict[str, tuple[dict, dict]] = {}  # root -> (weight keys, input names), first-seen order
    for key, name, _ in readers:
        keys, names = units.setdefault(root(f"w:{key}"), ({}, {}))
        keys[key] = names[name] = None
    groups: list[HessianGroup] = []
    for keys, names in units.values():
        size = sum(8 * width[n] ** 2 for n in names)
        if groups and groups[-1].bytes + size <= budget_bytes:
            last = groups.pop()
            groups.append(HessianGroup((*last.weights, *keys), (*last.inputs, *names), last.bytes + size))
        else:
            groups.append(HessianGroup(tuple(keys), tuple(names), size))
    return groups


def gptq_quantize(w: np.ndarray, h: np.ndarray, bits: int, block: int = 0, divisors=(0.5, 0.75, 1.0, 1.25, 1.5),
                  qmax: int | None = None, scale_dtype=np.float32, damp: float = 0.01,
                  act_order: bool = False) -> QuantizedWeight:
    """`w` (K, N) rounded by GPTQ with Hessian `h` (K, K) onto the RTN grid and scales."""
    w = np.asarray(w, np.float64)
    k, n = w.shape
    if h.shape != (k, k):
        raise ValueError(f"Hessian {h.shape} does not fit a weight with K = {k}")
    grid = quantize_weight(w.astype(np.float32), bits, block, divisors, qmax, scale_dtype)
    lo, hi = qrange(bits) if qmax is None else (-qmax, qmax)
    # the scale of each weight element, as (K, N)
    scales = (np.broadcast_to(grid.scale[None, :], (k, n)) if block == 0
              else np.repeat(grid.scale, block, axis=0)[:k]).astype(np.float64)

    h = np.array(h, np.float64)
    dead = np.diag(h) <= 0
    h[dead, dead] = 1.0
    w = w.copy()
    w[dead] = 0.0
    order = np.argsort(-np.diag(h), kind="stable") if act_order else np.arange(k)
    w, h, scales = w[order], h[order][:, order], scales[order]
    h[np.diag_indices(k)] += damp * float(np.mean(np.diag(h)))
    u = _upper_cholesky_of_inverse(h)

    q = np.zeros((k, n), np.int64)
    for start in range(0, k, _BLOCK_ROWS):
        stop = min(start + _BLOCK_ROWS, k)
        wb, errs = w[start:stop].copy(), np.zeros((stop - start, n))
        ub = u[start:stop, start:stop]
        for i in range(stop - start):
            row = np.clip(np.round(wb[i] / scales[start + i]), lo, hi)
            q[start + i] = row
            err = (wb[i] - row * scales[start + i]) / ub[i, i]
            wb[i + 1:] -= np.outer(ub[i, i + 1:], err)
            errs[i] = err
        w[stop:] -= u[start:stop, stop:].T @ errs
    restored = np.empty_like(q)
    restored[order] = q
    return QuantizedWeight(q=restored.astype(np.int8), scale=grid.scale, bits=bits, block=block)


def _upper_cholesky_of_inverse(h: np.ndarray) -> np.ndarray:
    """U upper triangular with U^T U = H^-1 (H symmetric positive definite after damping).

    H = V V^T with V upper triangular (the Cholesky factor of H with rows and columns reversed), so
    U = V^-1: one Cholesky and one triangular inverse (~K^3 / 3 flops each), not an inverse of H and
    a second Cholesky."""
    v = np.ascontiguousarray(np.linalg.cholesky(h[::-1, ::-1])[::-1, ::-1])
    return _upper_triangular_inverse(v)


def _upper_triangular_inverse(v: np.ndarray) -> np.ndarray:
    """inv([[A, B], [0, C]]) = [[A^-1, -A^-1 B C^-1], [0, C^-1]], recursively: the work is in GEMMs."""
    k = v.shape[0]
    if k <= 128:
        return np.triu(np.linalg.inv(v))
    m = k // 2
    a, c = _upper_triangular_inverse(v[:m, :m]), _upper_triangular_inverse(v[m:, m:])
    out = np.zeros_like(v)
    out[:m, :m], out[m:, m:] = a, c
    out[:m, m:] = -(a @ v[:m, m:]) @ c
    return out


def output_error(x: np.ndarray, w: np.ndarray, wq: np.ndarray) -> float:
    """|| X W - X W_q ||_F^2 / || X W ||_F^2 (how tests and the bench compare roundings)."""
    x = np.asarray(x, np.float64).reshape(-1, w.shape[0])
    ref = x @ w
    return float(((ref - x @ wq) ** 2).sum() / max((ref**2).sum(), 1e-300))
