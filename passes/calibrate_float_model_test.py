import numpy as np
import pytest

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.ir.results import ActivationScales, QuantizedWeights, Selection, TeacherStats
from qvla_compiler.passes import calibrate_float_model
from qvla_compiler.passes.calibrate_float_model import CalibrateFloatModel
from qvla_compiler.passes.insert_qdq import ActivationRanges
from qvla_compiler.passes.round_weights import GptqHessians, HessianObserver
from ir_testing import compile_results, linear_graph, op_types


def _calibrate(model, layers, config, buffer, observers=None):
    """CalibrateFloatModel with the activation-range observer (or `observers`) on given layers."""
    results = compile_results(config, buffer, layers)
    assert not CalibrateFloatModel(results, [ActivationRanges()] if observers is None else observers)(model).modified
    return results


def _scales(results):
    return results[ActivationScales].scales if ActivationScales in results else {}


@pytest.mark.parametrize("per_step", [False, True])
def test_scale_is_the_percentile_over_qmax_pooled_by_weight(per_step):
    model, layers = linear_graph(steps=2)  # two steps read one x and share the weight
    x = np.random.default_rng(0).standard_normal((4, 5, 64)).astype(np.float32)
    config = QuantConfig(bits="w8a8", act_percentile=100.0, per_step_scales=per_step, atm=False, ohb=False)
    before = op_types(model)
    scales = _scales(_calibrate(model, layers, config, CalibrationBuffer({"x": x})))
    assert op_types(model) == before
    assert set(scales) == {"mm0", "mm1"}
    for scale in scales.values():
        assert scale == pytest.approx(np.abs(x).max() / 127, rel=2e-2)  # histogram bins bound the error


def test_no_buffer_needs_no_run_and_the_pass_declares_its_observers_results(monkeypatch):
    model, layers = linear_graph()
    monkeypatch.setattr(calibrate_float_model, "run_with_probes", lambda *a, **k: pytest.fail("no buffer: no run"))
    results = _calibrate(model, layers, QuantConfig(bits="w4a16"), None)
    assert ActivationScales not in results and TeacherStats not in results
    calibrate = CalibrateFloatModel(results, [ActivationRanges(), HessianObserver()])
    assert set(calibrate.reads) >= {Selection} and calibrate.writes == (ActivationScales, GptqHessians)


def test_every_observer_is_fed_by_one_run_over_the_buffer(monkeypatch):
    """Activation ranges and GPTQ's Hessians from the same batches: one ORT session, not one each."""
    model, layers = linear_graph(steps=2)
    x = np.random.default_rng(1).standard_normal((4, 5, 64)).astype(np.float32)
    runs = []
    real = calibrate_float_model.run_with_probes
    monkeypatch.setattr(calibrate_float_model, "run_with_probes", lambda *a, **k: runs.append(a[1]) or real(*a, **k))
    config = QuantConfig(bits="w8a8", weights="gptq", atm=False, ohb=False)
    results = _calibrate(model, layers, config, CalibrationBuffer({"x": x}), [ActivationRanges(), HessianObserver()])
    assert runs == [["x"]]  # both observers probe x: one probe, one run
    assert set(_scales(results)) == {"mm0", "mm1"} and list(results[GptqHessians].hessians) == [("x",)]
    assert QuantizedWeights not in results  # the rounding is RoundWeights' (passes/round_weights.py)


@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_float16_and_bfloat16_models_calibrate_like_float32(dtype):
    """Probe values come back float32 whatever the model's type (bfloat16: ORT runs a float32
    copy, feeds given as ml_dtypes.bfloat16 or as np.savez's raw 2-byte records), so histograms
    see the model's own values; the scales agree with the float32 model's up to input rounding."""
    import ml_dtypes
    import onnx_ir as ir

    from qvla_compiler.core.float_types import convert_float_type

    dt = {"float16": (ir.DataType.FLOAT16, np.float16), "bfloat16": (ir.DataType.BFLOAT16, ml_dtypes.bfloat16)}[dtype]
    x = np.random.default_rng(0).standard_normal((4, 5, 64)).astype(np.float32)
    config = QuantConfig(bits="w8a8", act_percentile=100.0, atm=False, ohb=False)
    scales = {}
    for name, (ir_type, np_type) in {"float32": (None, np.float32), dtype: dt}.items():
        model, layers = linear_graph(opset=21, steps=2)
        if ir_type is not None:
            convert_float_type(model, ir.DataType.FLOAT, ir_type)
        feed = x.astype(np_type)
        if dtype == "bfloat16" and name == dtype:
            feed = feed.view(np.dtype("V2"))  # what np.load returns for a saved bfloat16 array
        scales[name] = _scales(_calibrate(model, layers, config, CalibrationBuffer({"x": feed})))
    assert set(scales[dtype]) == {"mm0", "mm1"}
    for node, scale in scales[dtype].items():
        assert scale == pytest.approx(scales["float32"][node], rel=1e-2)


def test_mse_clip_scale_is_the_histograms_mse_clip_over_qmax():
    from qvla_compiler.core.quant_math import StreamingAbsHistogram

    model, layers = linear_graph()
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((8, 5, 64)) * rng.standard_normal((8, 5, 64))).astype(np.float32)
    scales = {}
    for clip in ("percentile", "mse"):
        config = QuantConfig(bits="w4a4", act_clip=clip, atm=False, ohb=False)
        scales[clip] = _scales(_calibrate(model, layers, config, CalibrationBuffer({"x": x})))["mm0"]
    hist = StreamingAbsHistogram()
    hist.update(x)
    assert scales["mse"] == pytest.approx(hist.mse_clip(7) / 7, rel=1e-6)
    assert scales["percentile"] == pytest.approx(hist.percentile(99.9) / 7, rel=1e-6)
    assert scales["mse"] < 0.8 * scales["percentile"]  # A4 on a heavy tail: the MSE clip cuts deeper


def test_a_weight_shared_by_steps_has_one_hessian_of_its_steps_inputs_summed():
    """--weights gptq: one H per set of inputs a weight multiplies (two steps, two inputs: one
    8 K^2 accumulator, not one per step), equal to the sum of each input's X^T X."""
    import onnx
    import onnx_ir as ir
    from onnx import helper

    from ir_testing import linear_layer

    rng = np.random.default_rng(4)
    w = onnx.numpy_helper.from_array((rng.standard_normal((64, 32)) / 8).astype(np.float32), "W")
    nodes = [helper.make_node("MatMul", ["x", "W"], ["y0"], name="mm0"), helper.make_node("Tanh", ["x"], ["h"], name="t"),
             helper.make_node("MatMul", ["h", "W"], ["y1"], name="mm1")]
    value = lambda name, k: helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, ["B", 5, k])  # noqa: E731
    model = ir.from_proto(helper.make_model(helper.make_graph(nodes, "steps", [value("x", 64)],
                                                              [value("y0", 32), value("y1", 32)], [w]),
                                            opset_imports=[helper.make_opsetid("", 18)]))
    layers = [linear_layer(model, "mm0", region="action"), linear_layer(model, "mm1", region="action")]
    x = rng.standard_normal((6, 5, 64)).astype(np.float32)
    config = QuantConfig(bits="w4a8", weights="gptq", atm=False, ohb=False)
    gptq = _calibrate(model, layers, config, CalibrationBuffer({"x": x}), [HessianObserver()])[GptqHessians]
    assert list(gptq.hessians) == [("x", "h")]
    assert [g.bytes for g in gptq.groups] == [8 * 64**2]
    rows = x.reshape(-1, 64).astype(np.float64)
    steps = np.tanh(x.reshape(-1, 64)).astype(np.float64)  # ORT's float32 Tanh: within float32 rounding
    expected = rows.T @ rows + steps.T @ steps
    np.testing.assert_allclose(gptq.hessians[("x", "h")].h, expected, rtol=0, atol=1e-5 * np.abs(expected).max())
