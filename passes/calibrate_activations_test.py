import numpy as np
import pytest

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.ir.context import CompileContext
from qvla_compiler.passes.calibrate_activations import CalibrateActivations
from ir_testing import linear_graph, op_types


@pytest.mark.parametrize("per_step", [False, True])
def test_scale_is_the_percentile_over_qmax_pooled_by_weight(per_step):
    model, layers = linear_graph(steps=2)  # two steps read one x and share the weight
    x = np.random.default_rng(0).standard_normal((4, 5, 64)).astype(np.float32)
    config = QuantConfig(bits="w8a8", act_percentile=100.0, per_step_scales=per_step, atm=False, ohb=False)
    ctx = CompileContext(config, CalibrationBuffer({"x": x}), layers=list(layers))
    before = op_types(model)
    assert not CalibrateActivations(ctx)(model).modified
    assert op_types(model) == before
    assert set(ctx.act_scales) == {"mm0", "mm1"}
    for scale in ctx.act_scales.values():
        assert scale == pytest.approx(np.abs(x).max() / 127, rel=2e-2)  # histogram bins bound the error


def test_weight_only_needs_no_scales_and_no_buffer_needs_no_run():
    model, layers = linear_graph()
    ctx = CompileContext(QuantConfig(bits="w4a16"), None, layers=list(layers))
    CalibrateActivations(ctx)(model)
    assert ctx.act_scales == {} and ctx.teacher is None
