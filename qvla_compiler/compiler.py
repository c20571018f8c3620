"""The Python entry point: `compile_model` is `qvla-compile` (the CLI parses, checks and calls it).

    compile_model(model, buffer, config)    --fix-input folded first (FixInputs), then the pipeline
                                            (qvla_compiler.pipeline: the passes, in order), or with
                                            --keep-float / --error-budget the mixed-precision search
                                            above it (qvla_compiler.mixed_precision), which runs the
                                            pipeline on copies and then on the model
    analyze(model)                          the analysis passes alone: every linear's role and region,
                                            and the coverage gaps (qvla-compile --explain)

The report's census is computed from ONNX Runtime's own optimized graph, so "on an integer kernel"
is what ORT runs, not what we meant to emit.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import onnx_ir as ir

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.ir.linear import LinearLayer
from qvla_compiler.ir.results import CompileInputs, Results, Roles
from qvla_compiler.mixed_precision import compile_keeping_float
from qvla_compiler.passes.fix_inputs import FixInputs
from qvla_compiler.pipeline import CompileResult, compile_inputs, run_pipeline
from qvla_compiler.pipeline import analyze as run_analysis

__all__ = ["CompileResult", "analyze", "compile_model"]


def compile_model(model: ir.Model, buffer: CalibrationBuffer | None, config: QuantConfig, overrides=(), *,
                  noise_input: str | None = None, fixed_inputs: Mapping[str, np.ndarray] | None = None) -> CompileResult:
    """Compile `model` in place. `noise_input` names the graph input carrying the noisy action x_t
    (default: found from the graph); `fixed_inputs` (name -> value, --fix-input) are folded into the
    graph first and dropped from the buffer."""
    inputs = compile_inputs(buffer, config, overrides, noise_input, fixed_inputs)
    if not (inputs.config.keep_float or inputs.config.error_budget):
        return run_pipeline(model, inputs)
    fixed = _fix_inputs(model, inputs)  # once, before the search compiles copies of the folded model
    result = compile_keeping_float(model, fixed.inputs.buffer, inputs.config, inputs.overrides, noise_input)
    result.report.update(fixed.report())
    return result


def analyze(model: ir.Model, overrides=(), noise_input: str | None = None, *,
            fixed_inputs: Mapping[str, np.ndarray] | None = None) -> list[LinearLayer]:
    """Every linear with its role and region, as a compile finds them (the model is normalized in
    place first: exact rewrites, no value changes)."""
    return run_analysis(model, compile_inputs(None, QuantConfig(), overrides, noise_input, fixed_inputs))[Roles].layers


def _fix_inputs(model: ir.Model, inputs: CompileInputs) -> Results:
    results = Results(inputs)
    FixInputs(results)(model)
    return results
