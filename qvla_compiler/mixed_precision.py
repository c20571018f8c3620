"""Mixed precision chosen by measurement: which quantized weights stay float.

Ranking. A first compile with --layer-error measures every quantized linear's own rounding SQNR
(passes/measure_layer_error.py); a weight shared by unrolled steps ranks by its worst copy, and the
weights are ordered lowest SQNR first.

--keep-float N keeps the first N float.

--error-budget E keeps the fewest first k float such that the relative action error

    e(k) = ||y_k - y|| / ||y - x_0||

of the model compiled with them float is at most E, where y is the float model's output, y_k the
candidate's, and x_0 the noise input when an Euler chain carries it to an output of its shape
(what the policy adds to the noise; the noise passes the chain exactly and would dilute a plain
relative error), else 0 (a one-step denoise graph's velocity is compared with its own norm).
e(k) is held out: the ranking and every candidate are calibrated on the buffer's fold 0 (samples
i even; for a fixed batch axis, batches) and e(k) is measured on fold 1. k is found by doubling,
then bisection, which assumes e falls as k grows. It need not (every compile recalibrates the rest:
docs/design-notes.md, *Mixed precision search*), so k is the fewest measured k that meets E with
k - 1 missing it, not a minimum over every k. The result is compiled with that k on the whole
buffer, as --keep-float k would.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.probes import as_float32, make_session
from qvla_compiler.ir.graph import policy_inputs
from qvla_compiler.pipeline import compile_inputs, run_pipeline


def rank_weights(model: ir.Model, buffer: CalibrationBuffer, config: QuantConfig, overrides, noise_input) -> list[dict]:
    """Quantized weights, lowest own-rounding SQNR first (a probe compile of a copy, qdq form)."""
    probe = run_pipeline(model.clone(), compile_inputs(buffer, _plain(config, layer_error=True, target="qdq"), overrides,
                                                       noise_input))
    worst: dict[str, dict] = {}
    for entry in probe.report["layers"]:
        if entry["quantized"] and entry.get("local_sqnr_db") is not None:
            mine = worst.setdefault(entry["weight"], {"weight": entry["weight"], "linears": [], "local_sqnr_db": float("inf"),
                                                      "fp32_bytes": 4 * entry["in_features"] * entry["out_features"]})
            mine["linears"].append(entry["name"])
            mine["local_sqnr_db"] = min(mine["local_sqnr_db"], entry["local_sqnr_db"])
    return sorted(worst.values(), key=lambda w: (w["local_sqnr_db"], w["weight"]))


def compile_keeping_float(model: ir.Model, buffer: CalibrationBuffer | None, config: QuantConfig, overrides,
                          noise_input):
    """--keep-float N or --error-budget E (module docstring)."""
    start = time.perf_counter()
    flag = "--error-budget" if config.error_budget else "--keep-float"
    if buffer is None:
        raise QvlaInputError(f"{flag} ranks the linears by their error on the calibration buffer: --calib is required")
    budget = None
    if config.error_budget:
        fit, heldout = split_folds(buffer)
        ranking = rank_weights(model, fit, config, overrides, noise_input)
        budget = _search_budget(model, fit, heldout, config, ranking, overrides, noise_input)
        kept = ranking[:budget["kept"]]
    else:
        kept = rank_weights(model, buffer, config, overrides, noise_input)[:config.keep_float]
    result = run_pipeline(model, compile_inputs(buffer, _plain(config, kept_float=tuple(w["weight"] for w in kept)),
                                                overrides, noise_input))
    result.report["kept_float"] = kept
    result.report["config"].update(keep_float=config.keep_float, error_budget=config.error_budget)
    if budget is not None:
        result.report["error_budget"] = budget
    result.report["compile_seconds"] = round(time.perf_counter() - start, 3)
    return result


def split_folds(buffer: CalibrationBuffer) -> tuple[CalibrationBuffer, CalibrationBuffer]:
    """(fold 0, fold 1): alternate samples, or alternate batches when the batch axis is fixed."""
    unit = buffer.fixed_batch or 1
    units = buffer.num_samples // unit
    if units < 2:
        raise QvlaInputError(f"--error-budget measures on held-out samples: the buffer needs at least {2 * unit} "
                             f"samples, it has {buffer.num_samples}")
    index = np.arange(units * unit).reshape(units, unit)
    folds = [index[f::2].reshape(-1) for f in (0, 1)]
    return tuple(CalibrationBuffer({k: v[i] for k, v in buffer.arrays.items()}, buffer.fixed_batch) for i in folds)


def relative_action_error(got: list[np.ndarray], ref: list[np.ndarray], noise: np.ndarray | None) -> float:
    """||got - ref|| / ||ref - x_0|| over every output (x_0 = noise where an output has its shape)."""
    num = den = 0.0
    for g, r in zip(got, ref):
        base = noise if noise is not None and noise.shape == r.shape else 0.0
        num += float(np.sum((g.astype(np.float64) - r) ** 2))
        den += float(np.sum((r.astype(np.float64) - base) ** 2))
    return float(np.sqrt(num / max(den, 1e-24)))


def _search_budget(model, fit, heldout, config, ranking, overrides, noise_input) -> dict:
    """The fewest leading weights of `ranking` kept float for e(k) <= budget (doubling, bisection).
    Keeping all of them gives the float model only when nothing else is quantized (no weight-only
    options): then e = 0 without a compile; otherwise the budget can be out of reach ("met": false),
    and the candidate that came closest is the result."""
    chain = policy_inputs(model.graph, noise_input).chain
    # x_0 only where an Euler chain carries the noise to the output (a one-step denoise graph's
    # output is a velocity: its own norm is the reference)
    noise_name = chain[0].name if len(chain) > 1 else None
    feeds = list(heldout.batches(config.calib_batch))
    reference = _outputs(model, feeds)
    noise = np.concatenate([as_float32(f[noise_name]) for f in feeds]) if noise_name in (feeds[0] if feeds else {}) else None
    measured: dict[int, float] = {}
    n = len(ranking)
    all_float_is_float = config.kept_float_weights == "float" and config.attention_weights == "float"

    def error(k: int) -> float:
        if k not in measured:
            if k >= n and all_float_is_float:
                measured[k] = 0.0  # nothing quantized: the float model itself
            elif k >= n:
                measured[k] = float("inf")  # every ranked weight float, the weight-only ones still quantized
            else:
                cand = run_pipeline(model.clone(), compile_inputs(fit, _plain(
                    config, target="qdq", layer_error=False, kept_float=tuple(w["weight"] for w in ranking[:k])),
                    overrides, noise_input))
                measured[k] = relative_action_error(_outputs(cand.model, feeds), reference, noise)
        return measured[k]

    lo, hi = -1, 0  # e(lo) > budget (lo = -1: none tried), e(hi) <= budget once found
    while error(hi) > config.error_budget and hi < n:
        lo, hi = hi, min(max(1, 2 * hi), n)
    met = error(hi) <= config.error_budget
    if not met:  # out of reach: the measured candidate that came closest
        hi = min((k for k, e in measured.items() if e != float("inf")), key=lambda k: (measured[k], k))
    while met and hi - lo > 1:
        mid = (lo + hi) // 2
        if error(mid) <= config.error_budget:
            hi = mid
        else:
            lo = mid
    finite = lambda e: None if e == float("inf") else round(e, 6)  # noqa: E731
    return {"budget": config.error_budget, "met": met, "kept": hi, "weights": n, "heldout_error": finite(measured[hi]),
            "fit_samples": fit.num_samples, "heldout_samples": heldout.num_samples,
            "measured": [{"kept": k, "heldout_error": finite(e)} for k, e in sorted(measured.items())]}


def _outputs(model: ir.Model, feeds: list[dict]) -> list[np.ndarray]:
    """Every graph output over the feeds, concatenated along the batch axis (float32)."""
    session = make_session(model)
    runs = [session.run(None, f) for f in feeds]
    return [np.concatenate([as_float32(r[i]) for r in runs]) for i in range(len(runs[0]))] if runs else []


def _plain(config: QuantConfig, **changes) -> QuantConfig:
    """`config` with the mixed-precision search switched off (a single compile)."""
    return dataclasses.replace(config, keep_float=0, error_budget=0.0, **changes)
