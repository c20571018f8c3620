"""Numerics of symmetric quantization, independent of any graph.

Weights (K, N) as ONNX MatMul stores them (y = x @ W): symmetric integers q in [-2^(b-1), 2^(b-1)-1]
with w ~= s * q. One scale per output channel (column) or per block of `block` rows along K within
a column. For each group the scale is s = maxabs / qmax / d for the divisor d in the grid that
minimises sum((w - s * clip(round(w / s)))^2), the MSE clip search of the official QuantVLA code.

Activations: one static scale per tensor, s = c / qmax, from a clip c of |x| over the calibration
buffer: its `percentile` (act_clip "percentile"), or (act_clip "mse") the c with the least expected
squared error of quantizing x, from the histogram of |x| (bin centres m, counts n):

    E(c) = sum_{m > c} n (m - c)^2 + sum_{m <= c} n min(m^2, (c / qmax)^2 / 12)

(clipped values lose m - c; the rest round with the uniform error of a step c / qmax, or to zero
when below half a step; where a step spans 4 bins or more, the rounding error of the bin centre
itself). Heavy tails (the product gelu(g) * u before a down projection) make a
fixed percentile clip too much or too little; the MSE clip follows the distribution.

Scales are stored in the float type of the tensor they scale (float16 / bfloat16 models keep their
type, passes/insert_qdq.py): `representable_scale` rounds a scale to that type, never to zero or
to a float16 subnormal, and the weight's clip search runs on the rounded scales, so the integers
are the nearest ones for the scale the model really multiplies by. For float32 nothing changes. `StreamingAbsHistogram` computes that percentile in bounded memory: a fixed number of
bins over [0, range); when a larger value arrives the range doubles and pairs of bins merge, which
is exact because the range is kept a power of two and bin edges stay aligned.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def qrange(bits: int) -> tuple[int, int]:
    return -(2 ** (bits - 1)), 2 ** (bits - 1) - 1


@dataclasses.dataclass
class QuantizedWeight:
    q: np.ndarray  # int8 (K, N), values inside qrange(bits)
    scale: np.ndarray  # float32 (N,) per channel, or (ceil(K / block), N) per block
    bits: int
    block: int  # 0 = per output channel

    def dequantize(self) -> np.ndarray:
        if self.block == 0:
            return self.q.astype(np.float32) * self.scale[None, :]
        rows = np.repeat(self.scale, self.block, axis=0)[: self.q.shape[0]]
        return self.q.astype(np.float32) * rows


def representable_scale(scale, dtype) -> np.ndarray:
    """`scale` (float32) rounded to the float type `dtype` it will be stored in (returned as
    float32 values of that type), at least the type's smallest normal number: a float16 scale
    must not round to 0 (Q would divide by it) nor lose precision as a subnormal. float32 as is."""
    scale = np.asarray(scale, np.float32)
    dtype = np.dtype(dtype)
    if dtype == np.float32:
        return scale
    tiny = np.float32(np.finfo(np.float16).tiny) if dtype == np.float16 else np.finfo(np.float32).tiny
    return np.maximum(scale, tiny).astype(dtype).astype(np.float32)


def quantize_weight(w: np.ndarray, bits: int, block: int = 0, divisors=(0.5, 0.75, 1.0, 1.25, 1.5),
                    qmax: int | None = None, scale_dtype=np.float32) -> QuantizedWeight:
    """Symmetric per-channel/per-block weights; `qmax` narrows the grid to [-qmax, qmax].
    `scale_dtype`: the float type the scales will be stored in (float16, ml_dtypes.bfloat16); the
    returned scales are float32 holding values of that type."""
    w = np.asarray(w, dtype=np.float32)
    k, n = w.shape
    lo, hi = qrange(bits)
    if qmax is not None:
        lo, hi = -qmax, qmax
    group = k if block == 0 else block
    groups = -(-k // group)
    padded = np.zeros((groups * group, n), np.float32)
    padded[:k] = w
    g = padded.reshape(groups, group, n)  # zero padding never raises a group's maxabs or its MSE
    maxabs = np.abs(g).max(axis=1)  # (groups, N)
    maxabs = np.where(maxabs > 0, maxabs, 1.0)
    best_err = np.full(maxabs.shape, np.inf, np.float64)
    best_scale = np.zeros(maxabs.shape, np.float32)
    for d in divisors:
        s = representable_scale(maxabs / hi / d, scale_dtype)
        err = ((g - s[:, None, :] * np.clip(np.round(g / s[:, None, :]), lo, hi)) ** 2).sum(axis=1)
        better = err < best_err
        best_err = np.where(better, err, best_err)
        best_scale = np.where(better, s, best_scale)
    q = np.clip(np.round(g / best_scale[:, None, :]), lo, hi).astype(np.int8).reshape(groups * group, n)[:k]
    scale = best_scale[0] if block == 0 else best_scale
    return QuantizedWeight(q=q, scale=scale.astype(np.float32), bits=bits, block=block)


ACT_CLIPS = ("percentile", "mse")
_MSE_CANDIDATES = 512


def activation_clip(abs_values, clip: str, percentile: float, bits: int) -> float:
    """The clip c of |x| (module docstring): `abs_values` a StreamingAbsHistogram or an array of |x|."""
    if clip == "percentile":
        if isinstance(abs_values, StreamingAbsHistogram):
            return abs_values.percentile(percentile)
        return float(np.percentile(abs_values, percentile))
    hist = abs_values
    if not isinstance(hist, StreamingAbsHistogram):
        hist = StreamingAbsHistogram()
        hist.update(abs_values)
    return hist.mse_clip(qrange(bits)[1])


def _clip_errors(candidates: np.ndarray, m: np.ndarray, n: np.ndarray, qmax: int, width: float) -> np.ndarray:
    """E(c) of StreamingAbsHistogram.mse_clip for each candidate c (bin centres m, counts n)."""
    c = candidates[:, None]
    step = c / qmax
    err = np.where(m > c, (m - c) ** 2, np.minimum(m * m, step**2 / 12.0))
    # Where a step spans several bins, the rounding error at the bin centres is exact enough and
    # better than the uniform model at coarse grids (A4).
    exact = (m - step * np.clip(np.round(m / step), 0, qmax)) ** 2
    return (n * np.where(step >= 4 * width, exact, err)).sum(axis=1)


def activation_scale(abs_percentile: float, bits: int) -> np.float32:
    return np.float32(max(float(abs_percentile), 1e-8) / qrange(bits)[1])


class StreamingAbsHistogram:
    """Percentiles of |x| over many arrays without keeping them.

    The range is always a power of two, so two histograms (or one that grew) line up exactly
    after doubling the narrower one's bin width.
    """

    def __init__(self, bins: int = 4096):
        self.bins = bins
        self.counts = np.zeros(bins, np.int64)
        self.range = 0.0  # 0 until the first value arrives

    def _grow_to(self, new_range: float) -> None:
        while self.range < new_range:
            merged = self.counts.reshape(-1, 2).sum(axis=1)  # bins 2i, 2i+1 -> bin i at twice the width
            self.counts = np.concatenate([merged, np.zeros(self.bins - merged.size, np.int64)])
            self.range *= 2.0

    def update(self, x: np.ndarray) -> None:
        a = np.abs(np.asarray(x, np.float32)).ravel()
        if a.size == 0:
            return
        needed = 2.0 ** np.ceil(np.log2(max(float(a.max()), 2.0**-40) * (1 + 2**-20)))
        if self.range == 0.0:
            self.range = needed
        self._grow_to(needed)
        hist, _ = np.histogram(a, bins=self.bins, range=(0.0, self.range))
        self.counts += hist

    def merge(self, other: "StreamingAbsHistogram") -> "StreamingAbsHistogram":
        out = StreamingAbsHistogram(self.bins)
        out.range = max(self.range, other.range)
        for h in (self, other):
            if h.range:
                copy = StreamingAbsHistogram(h.bins)
                copy.counts, copy.range = h.counts.copy(), h.range
                copy._grow_to(out.range)
                out.counts += copy.counts
        return out

    def mse_clip(self, qmax: int) -> float:
        """The clip c minimising E(c) (module docstring) over candidates from the median of |x| to its
        largest bin's upper edge. A clip landing within the first 8 bins (too coarse to rank: a
        few huge outliers set the range) falls back to the 99.99th percentile."""
        total = int(self.counts.sum())
        if total == 0:
            return 0.0
        width = self.range / self.bins
        low = max(self.percentile(50.0), width)
        occupied = np.nonzero(self.counts)[0]
        top = (occupied[-1] + 1) * width
        if top <= low:
            return float(top)
        candidates = np.unique(np.append(np.geomspace(low, top, _MSE_CANDIDATES), top))
        m = (occupied + 0.5) * width
        n = self.counts[occupied].astype(np.float64)
        errors = np.concatenate([_clip_errors(candidates[i:i + 64], m, n, qmax, width)
                                 for i in range(0, len(candidates), 64)])  # 64 candidates at a time: bounded memory
        best = float(candidates[int(np.argmin(errors))])
        if best < 8 * width:  # too few bins below the clip to trust the rounding estimate
            return self.percentile(99.99)
        return best

    def percentile(self, p: float) -> float:
        total = int(self.counts.sum())
        if total == 0:
            return 0.0
        cdf = np.cumsum(self.counts)
        target = p / 100.0 * total
        i = min(int(np.searchsorted(cdf, target)), self.bins - 1)
        below = cdf[i - 1] if i > 0 else 0
        frac = (target - below) / max(self.counts[i], 1)
        return (i + min(max(frac, 0.0), 1.0)) * self.range / self.bins
