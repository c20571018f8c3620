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

This module is the rounding; the compile's GPTQ (which inputs' H to accumulate, in groups that fit
--gptq-memory, each H factored once by `factor_hessian` and freed after its group) is
passes/round_weights.py. Why groups, with the measurements: docs/design-notes.md, *GPTQ memory*.
"""

from __future__ import annotations

import dataclasses
import numpy as np

from qvla_compiler.core.quant_math import QuantizedWeight, qrange, quantize_weight

_BLOCK_ROWS = 128  # rows rounded before the lazy update of the rest (speed only; same result)


@dataclasses.dataclass(frozen=True)
class HessianFactor:
    """What GPTQ needs of one H: U = chol(H_damped^-1) upper in the rows' visiting order, that
    order (None: 0..K-1), and the inputs that are always zero. It depends on H alone, so the weights
    that multiply the same inputs (q/k/v after one norm, gate/up) share one factorisation."""

    u: np.ndarray
    order: np.ndarray | None
    dead: np.ndarray


def factor_hessian(h: np.ndarray, damp: float = 0.01, act_order: bool = False,
                   overwrite: bool = False) -> HessianFactor:
    """Damp, order and factor H (K, K). With `overwrite` H's memory is used as scratch (the caller
    drops it): at K = 16384 H is 2 GB, and the peak is H, LAPACK's copy and the factor (3 x 8 K^2
    bytes) rather than the half dozen copies a reorder, a flip and a separate inverse would make."""
    h = np.asarray(h, np.float64) if overwrite else np.array(h, np.float64)
    k = h.shape[0]
    dead = np.diag(h) <= 0
    h[dead, dead] = 1.0
    order = None
    if act_order:
        order = np.argsort(-np.diag(h), kind="stable")
        h = h[np.ix_(order, order)]
    h[np.diag_indices(k)] += damp * float(np.mean(np.diag(h)))
    return HessianFactor(_upper_cholesky_of_inverse(h), order, dead)


def gptq_quantize(w: np.ndarray, h: np.ndarray | HessianFactor, bits: int, block: int = 0,
                  divisors=(0.5, 0.75, 1.0, 1.25, 1.5), qmax: int | None = None, scale_dtype=np.float32,
                  damp: float = 0.01, act_order: bool = False) -> QuantizedWeight:
    """`w` (K, N) rounded by GPTQ with Hessian `h` (K, K), or its `factor_hessian` (then `damp` and
    `act_order` are the factor's), onto the RTN grid and scales."""
    w = np.asarray(w, np.float64)
    k, n = w.shape
    factor = h if isinstance(h, HessianFactor) else None
    if (factor.u.shape if factor else h.shape) != (k, k):
        raise ValueError(f"Hessian {(factor.u if factor else h).shape} does not fit a weight with K = {k}")
    factor = factor or factor_hessian(h, damp, act_order)
    grid = quantize_weight(w.astype(np.float32), bits, block, divisors, qmax, scale_dtype)
    lo, hi = qrange(bits) if qmax is None else (-qmax, qmax)
    # the scale of each weight element, as (K, N)
    scales = (np.broadcast_to(grid.scale[None, :], (k, n)) if block == 0
              else np.repeat(grid.scale, block, axis=0)[:k]).astype(np.float64)

    w = w.copy()
    w[factor.dead] = 0.0
    if factor.order is not None:
        w, scales = w[factor.order], scales[factor.order]
    u = factor.u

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
    if factor.order is not None:
        restored = np.empty_like(q)
        restored[factor.order] = q
        q = restored
    return QuantizedWeight(q=q.astype(np.int8), scale=grid.scale, bits=bits, block=block)


def _upper_cholesky_of_inverse(h: np.ndarray) -> np.ndarray:
    """U upper triangular with U^T U = H^-1 (H symmetric positive definite after damping).

    H = V V^T with V upper triangular (the Cholesky factor of H with rows and columns reversed), so
    U = V^-1: one Cholesky and one triangular inverse (~K^3 / 3 flops each), not an inverse of H and
    a second Cholesky. Both after the Cholesky work in its output's memory."""
    lower = np.linalg.cholesky(h[::-1, ::-1])
    _reverse_in_place(lower.reshape(-1))  # lower[::-1, ::-1], contiguous: V
    return _invert_upper_in_place(lower)


def _reverse_in_place(flat: np.ndarray, chunk: int = 1 << 20) -> None:
    """flat[::-1] into flat's own memory, a chunk at a time (a plain flat[:] = flat[::-1] buffers a
    full copy)."""
    n = flat.size
    for i in range(0, n // 2, chunk):
        j = min(i + chunk, n // 2)
        head = flat[i:j].copy()
        flat[i:j] = flat[n - j:n - i][::-1]
        flat[n - j:n - i] = head[::-1]


def _invert_upper_in_place(v: np.ndarray) -> np.ndarray:
    """inv([[A, B], [0, C]]) = [[A^-1, -A^-1 B C^-1], [0, C^-1]], recursively, into v (the blocks
    A, C are inverted in place first; B is read once): the work is in GEMMs."""
    k = v.shape[0]
    if k <= 128:
        v[...] = np.triu(np.linalg.inv(v))
        return v
    m = k // 2
    a, c = _invert_upper_in_place(v[:m, :m]), _invert_upper_in_place(v[m:, m:])
    v[:m, m:] = -(a @ v[:m, m:]) @ c
    return v


def output_error(x: np.ndarray, w: np.ndarray, wq: np.ndarray) -> float:
    """|| X W - X W_q ||_F^2 / || X W ||_F^2 (how tests and the bench compare roundings)."""
    x = np.asarray(x, np.float64).reshape(-1, w.shape[0])
    ref = x @ w
    return float(((ref - x @ wq) ** 2).sum() / max((ref**2).sum(), 1e-300))
