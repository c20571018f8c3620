"""Two-fold held-out statistics of linear inputs, shared by the choices that are checked on
calibration samples the choice was not fitted on (the smoothing strength, a head rotation).

The buffer's samples are split in two folds: sample i is in fold i mod 2 (a probed value without
a per-sample leading axis: its whole batch, by batch index mod 2). Per fold, ChannelStats keeps
each channel's max |X| and a bounded random sample of X's rows. A candidate transform T of X (a
diagonal 1/lambda, a rotation R) is scored on fold f by

    E_f(T) = || Q_x(X'_f T) Q_w(T^-1 W) - X'_f W ||^2,

Q_x's static scale fitted on fold f (the compile's activation clip of |X_f T|), Q_w its weight
quantizer, X'_f the other fold's rows; a fixed subset of W's output columns stands for W (the
weight quantizer acts per column, so the error is a sum over columns).
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.quant_math import activation_clip, activation_scale, qrange, quantize_weight

FOLDS = 2
_ROW_VALUES = 2**20  # per statistic: floats of X kept for the held-out check (4 MB)
_CHECK_COLUMNS = 256


class ChannelStats:
    """Per-channel max|X| per fold, and a bounded random sample of X's rows per fold."""

    def __init__(self, channels: int, samples: int, seed: int = 0):
        """`samples`: how many sample-sized pieces will be added (buffer samples x step copies)."""
        self.absmax = np.zeros((FOLDS, channels))
        self.rows: list[list[np.ndarray]] = [[] for _ in range(FOLDS)]
        self.rows_per_sample = max(1, max(256, _ROW_VALUES // channels) // max(samples, 1))
        self.rng = np.random.default_rng(seed)

    def add(self, value: np.ndarray, folds: np.ndarray | int, samples: int = 1) -> None:
        """`folds`: the fold of each slice of `value` along axis 0 (one sample each), or one fold
        for the whole value, which then covers `samples` samples."""
        c = self.absmax.shape[1]
        if np.ndim(folds) == 0:
            slices, folds, per = [value.reshape(-1, c)], [int(folds)], self.rows_per_sample * samples
        else:
            slices, per = [value[i].reshape(-1, c) for i in range(value.shape[0])], self.rows_per_sample
        for rows, f in zip(slices, folds):
            self.absmax[f] = np.maximum(self.absmax[f], np.abs(rows).max(axis=0))
            keep = rows if len(rows) <= per else rows[np.sort(self.rng.choice(len(rows), per, replace=False))]
            self.rows[f].append(np.asarray(keep, np.float32))

    @property
    def total_absmax(self) -> np.ndarray:
        return self.absmax.max(axis=0)

    def fold_rows(self, f: int) -> np.ndarray:
        return np.concatenate(self.rows[f]) if self.rows[f] else np.zeros((0, self.absmax.shape[1]), np.float32)


class ChannelStatsObserver:
    """The per-batch callback of one statistics pass over the buffer (core.probes.run_with_probes):
    one ChannelStats per key, pooling the values listed for it (every step copy of an input), and
    the last axis of every probed value."""

    def __init__(self, pooled: dict[str, tuple[int, list[ir.Value]]], buffer: CalibrationBuffer, batch: int):
        """`pooled`: key -> (channels, the values pooled into its ChannelStats)."""
        self.stats = {k: ChannelStats(c, buffer.num_samples * len(xs)) for k, (c, xs) in pooled.items()}
        self.readers: dict[str, list[ChannelStats]] = {}
        for k, (_, xs) in pooled.items():
            for x in xs:
                self.readers.setdefault(x.name, []).append(self.stats[k])
        self.last_axis: dict[str, int] = {}
        # the samples a run really has: a model with a fixed batch axis runs at its own batch
        self.batch, self.num_samples, self.start = buffer.fixed_batch or batch, buffer.num_samples, 0

    def __call__(self, values: dict[str, np.ndarray]) -> None:
        samples = min(self.batch, self.num_samples - self.start)
        for name, v in values.items():
            for s in self.readers.get(name, ()):
                if v.ndim >= 2 and v.shape[0] == samples:
                    s.add(v, (self.start + np.arange(samples)) % 2)
                else:
                    s.add(v, (self.start // self.batch) % 2, samples)
            self.last_axis[name] = v.shape[-1]
        self.start += self.batch


def fold_rows(stats: ChannelStats) -> list[np.ndarray] | None:
    """Each fold's sampled rows of X, or None when a fold is empty (nothing is held out)."""
    fits = [stats.fold_rows(f) for f in range(FOLDS)]
    return None if min(len(r) for r in fits) == 0 else fits


def check_columns(weight: np.ndarray, seed: int) -> np.ndarray:
    """The fixed subset of output columns every candidate is compared on (float32)."""
    rng = np.random.default_rng(seed)
    columns = np.sort(rng.choice(weight.shape[1], min(weight.shape[1], _CHECK_COLUMNS), replace=False))
    return weight[:, columns].astype(np.float32)


def quantized_error(fit: np.ndarray, held: np.ndarray, w: np.ndarray, ref: np.ndarray, lam: np.ndarray, config,
                    rotation: np.ndarray | None = None) -> float:
    """|| Q_x(held / lam R) Q_w(R^T lam W) - ref ||^2 with Q_x's scale fitted on `fit`
    (R = identity without `rotation`); `config` a QuantConfig (bits, block, divisors, act bits
    and percentile)."""
    lam = lam.astype(np.float32)
    w = lam[:, None] * w
    fit, x = fit / lam, held / lam
    if rotation is not None:
        r = rotation.astype(np.float32)
        w, fit, x = r.T @ w, fit @ r, x @ r
    wq = quantize_weight(w, config.weight_bits, config.weight_block, config.clip_divisors, config.weight_qmax).dequantize()
    if config.act_bits is not None:
        lo, hi = qrange(config.act_bits)
        s = float(activation_scale(activation_clip(np.abs(fit), config.act_clip, config.act_percentile, config.act_bits),
                                   config.act_bits))
        x = np.clip(np.round(x / s), lo, hi) * s
    d = (x @ wq - ref).astype(np.float64)
    return float((d * d).sum())
