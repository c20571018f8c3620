"""--error-budget and --keep-float: the weights kept float are the ones measurement picks."""

import numpy as np
import onnxruntime as ort
import onnx_ir as ir
import pytest
import tiny_vla

from qvla_compiler.compiler import compile_model
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.core.model_io import load_model
from qvla_compiler.mixed_precision import rank_weights, relative_action_error, split_folds


def _run(model: ir.Model, feeds: dict) -> np.ndarray:
    sess = ort.InferenceSession(ir.serde.serialize_model(model).SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, feeds)[0]


def _heldout_error(path, fit, heldout, config, kept) -> float:
    """e(k) computed here from scratch: candidate calibrated on fold 0, float vs it on fold 1."""
    feeds = heldout.arrays
    ref = _run(load_model(path), feeds)
    cand = compile_model(load_model(path), fit, QuantConfig(bits=config.bits, target="qdq", kept_float=kept))
    got = _run(cand.model, feeds)
    return float(np.linalg.norm(got - ref) / np.linalg.norm(ref - feeds["noise"]))


def test_error_budget_keeps_the_fewest_ranked_weights_that_meet_it(gr00t_dynamo_onnx):
    buf = CalibrationBuffer(tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=16, seed=1))
    fit, heldout = split_folds(buf)
    plain = QuantConfig(bits="w4a4")
    none_kept = _heldout_error(gr00t_dynamo_onnx, fit, heldout, plain, ())
    budget = 0.6 * none_kept
    result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w4a4", error_budget=budget))
    report = result.report["error_budget"]
    measured = {m["kept"]: m["heldout_error"] for m in report["measured"]}
    k = report["kept"]
    assert report["met"] and 0 < k < report["weights"]
    assert measured[k] <= budget < measured[k - 1]  # the fewest: one weight fewer misses the budget
    assert measured[0] == pytest.approx(none_kept, rel=1e-4)
    ranking = [w["weight"] for w in rank_weights(load_model(gr00t_dynamo_onnx), fit, plain, (), None)]
    kept = [w["weight"] for w in result.report["kept_float"]]
    assert kept == ranking[:k] == list(result.report["config"]["kept_float"])
    assert measured[k] == pytest.approx(_heldout_error(gr00t_dynamo_onnx, fit, heldout, plain, tuple(kept)), rel=1e-4)
    layers = result.report["layers"]
    assert all(not l["quantized"] for l in layers if l["weight"] in kept)
    census = result.report["census"]
    assert census["selected"] == census["on_integer_kernel"] > 0


def test_a_budget_the_quantized_model_meets_keeps_nothing_float(gr00t_dynamo_onnx):
    buf = CalibrationBuffer(tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=8, seed=2))
    result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w8a8", error_budget=10.0))
    assert result.report["error_budget"]["kept"] == 0 and result.report["kept_float"] == []
    assert [m["kept"] for m in result.report["error_budget"]["measured"]] == [0]
    plain = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w8a8"))
    assert result.report["census"] == plain.report["census"]


def test_split_folds_alternates_samples_or_fixed_batches():
    arrays = {"x": np.arange(12, dtype=np.float32).reshape(12, 1)}
    fit, held = split_folds(CalibrationBuffer(arrays))
    assert fit.arrays["x"][:, 0].tolist() == [0, 2, 4, 6, 8, 10] and held.arrays["x"][:, 0].tolist() == [1, 3, 5, 7, 9, 11]
    fit, held = split_folds(CalibrationBuffer(arrays, fixed_batch=3))
    assert fit.arrays["x"][:, 0].tolist() == [0, 1, 2, 6, 7, 8] and held.fixed_batch == 3
    with pytest.raises(QvlaInputError, match="at least 6 samples"):
        split_folds(CalibrationBuffer({"x": arrays["x"][:5]}, fixed_batch=3))


def test_relative_action_error_is_relative_to_the_update_where_the_output_has_the_noise_shape():
    noise = np.ones((2, 3))
    ref, got = 3 * np.ones((2, 3)), 3.5 * np.ones((2, 3))
    assert relative_action_error([got], [ref], noise) == pytest.approx(0.25)
    assert relative_action_error([got[:, :1]], [ref[:, :1]], noise) == pytest.approx(0.5 / 3)
    assert relative_action_error([ref], [ref], None) == 0.0


def test_budget_options_are_validated():
    with pytest.raises(QvlaInputError, match="error_budget must be >= 0"):
        QuantConfig(error_budget=-0.1)
    with pytest.raises(QvlaInputError, match="give one"):
        QuantConfig(error_budget=0.1, keep_float=2)


def test_a_budget_out_of_reach_says_so(gr00t_dynamo_onnx):
    """With the float remainder weight-only int4, keeping every ranked weight float is not the float
    model: a budget below what int4 weights alone cost is reported unmet, not as error 0."""
    buf = CalibrationBuffer(tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=8, seed=2))
    result = compile_model(load_model(gr00t_dynamo_onnx), buf,
                           QuantConfig(bits="w8a8", kept_float_weights="int4", error_budget=1e-6))
    b = result.report["error_budget"]
    finite = {m["kept"]: m["heldout_error"] for m in b["measured"] if m["heldout_error"] is not None}
    assert not b["met"] and b["weights"] not in finite and len(finite) == len(b["measured"]) - 1
    assert b["kept"] == min(finite, key=finite.get) and b["heldout_error"] == finite[b["kept"]] > 1e-6
    assert result.report["census"]["weight_only"] > 0
