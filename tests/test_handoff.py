"""Handoff: the `--target qdq` output runs in OpenVINO and in the ONNX reference evaluator, not only in ORT.

Small graphs (bench/block_graphs.py's linear and attention blocks, conftest's tiny GR00T- and pi0-shaped
exports) are compiled with `qvla_compiler.cli.main` at W8A8 and W4A8 and run on the same feeds in:
- ORT with basic optimizations, which executes the QDQ graph as written (float arithmetic on the
  dequantized integers): the ONNX semantics, checked against `onnx.reference.ReferenceEvaluator`;
- OpenVINO's CPU plugin (INFERENCE_PRECISION_HINT f32, 1 thread), which lowers QDQ to its own
  integer FullyConnected (W8A8) or to 4-bit weight decompression (W4A8).

Tolerance: a runtime's output may differ from ORT's on the same quantized model by at most
HANDOFF_REL (max |a - b| / max |b|): below the quantization error of these models vs float
(0.2-4 %), so a runtime that computed something else would fail. Measured on the machine this was
written on (AVX-512 without VNNI): W4A8 agrees to 1e-7. W8A8 agrees because the default `--cpu
generic` gives both targets 7-bit weights: OpenVINO's int8 GEMM, like the kernels ORT fuses QDQ
into, sums pairs of u8 x s8 products in int16 with saturation on x86 CPUs without VNNI/AMX-INT8,
and full-range weights (`--cpu vnni`) deviated there by 0.019 (gr00t) to 0.44 (the attention
block, quantization error vs float 0.017), as ORT's own default level did (0.019-0.47).
`test_full_range_w8a8_departs_only_by_int16_saturation` shows that this is the whole difference. The `ort-cpu` form (com.microsoft MatMulIntegerToFloat)
loads in OpenVINO too; the reference evaluator refuses it.
"""

from __future__ import annotations

import importlib
import json
import sys

import numpy as np
import onnx
import onnx_ir as ir
import pytest
from onnx import TensorProto, helper, numpy_helper

import tiny_vla
from bench.block_graphs import attention_graph, linear_graph
from qvla_compiler.cli import main as compile_main

try:
    import openvino as ov
except ImportError:  # the optional extra: pip install -e .[handoff]
    ov = None

needs_openvino = pytest.mark.skipif(ov is None, reason="openvino is not installed (pip install -e .[handoff])")

HANDOFF_REL = 2e-2  # runtime vs ORT on the same quantized model
EXACT_REL = 1e-4  # two executions of the same arithmetic (accumulation order only)
CASES = ("linear", "attention", "gr00t", "pi0")


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b).max() / max(float(np.abs(b).max()), 1e-12))


def run_ort(path, feeds, as_written: bool = True, all_outputs: bool = False):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    if as_written:  # no QDQ fusion: the graph's own float arithmetic
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    outputs = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"]).run(None, feeds)
    return outputs if all_outputs else outputs[0]


def run_openvino(path, feeds) -> np.ndarray:
    core = ov.Core()
    compiled = core.compile_model(core.read_model(str(path)), "CPU",
                                  {"INFERENCE_NUM_THREADS": 1, "NUM_STREAMS": 1, "INFERENCE_PRECISION_HINT": "f32",
                                   "ENABLE_CPU_PINNING": False})
    return compiled.create_infer_request().infer(feeds, share_outputs=False)[compiled.output(0)]


def run_reference(path, feeds, all_outputs: bool = False):
    """onnx.reference.ReferenceEvaluator. It implements QuantizeLinear/DequantizeLinear from opset 19
    only (onnx 1.23: 'No implementation for DequantizeLinear version 18'), so an opset-18 model (W8A8
    keeps the export's opset; INT4 needs 21) is converted up first; the ops' int8 semantics did not
    change between 13 and 19."""
    from onnx import version_converter
    from onnx.reference import ReferenceEvaluator

    model = onnx.load(str(path))
    opset = next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    if opset < 19:
        model = version_converter.convert_version(model, 19)
    outputs = ReferenceEvaluator(model).run(None, feeds)
    return outputs if all_outputs else outputs[0]


def _source(case: str, root, tiny_vla_export):
    """(float model, calibration arrays, test feeds, extra compile flags) of one small graph."""
    rng = np.random.default_rng(0)
    if case in ("linear", "attention"):
        model, _ = linear_graph(k=64, n=32) if case == "linear" else attention_graph(heads=2, head_dim=8)
        path = root / f"{case}.onnx"
        ir.save(model, path)
        width = 64 if case == "linear" else 16
        calib = {"x": rng.standard_normal((16, 5, width)).astype(np.float32)}
        feeds = {"x": np.random.default_rng(1).standard_normal((2, 5, width)).astype(np.float32)}
        # one bare linear has no block structure to read a role from; x is the region's only input
        flags = ["--layout", "all", "--noise-input", "x"] + (["--role-override", "*=mlp"] if case == "linear" else [])
        return path, calib, feeds, flags
    path = tiny_vla_export(case, dynamo=True)
    return path, tiny_vla.make_inputs(path, batch=8, seed=1), tiny_vla.make_inputs(path, batch=2, seed=3), []


@pytest.fixture(scope="module")
def compiled(tmp_path_factory, tiny_vla_export):
    """compiled(case, bits, target) -> (float path, compiled path, feeds); each compile runs once."""
    root = tmp_path_factory.mktemp("handoff")
    cache: dict = {}

    def get(case: str, bits: str, target: str = "qdq", cpu: str = "generic"):
        key = (case, bits, target, cpu)
        if key not in cache:
            src, calib, feeds, flags = _source(case, root, tiny_vla_export)
            buf = root / f"{case}.calib.npz"
            np.savez(buf, **calib)
            out = root / f"{case}.{bits}.{target}.{cpu}.onnx"
            rc = compile_main([str(src), "--calib", str(buf), "-o", str(out), "--bits", bits, "--target", target,
                               "--cpu", cpu, *flags])
            assert rc == 0, f"qvla-compile {case} {bits} {target}: exit {rc}"
            cache[key] = (src, out, feeds)
        return cache[key]

    return get


@pytest.mark.parametrize("bits", ["w8a8", "w4a8"])
@pytest.mark.parametrize("case", CASES)
def test_qdq_output_runs_in_the_onnx_reference_evaluator(compiled, case, bits):
    """ORT as written == the ONNX semantics. The two differ in float accumulation order only, which
    can move a value across a rounding boundary of a later QuantizeLinear: a one-step flip, which
    a denoising chain carries to its output (pi0 W4A8: 1.4e-3). So every quantized activation is
    compared: where the two first part, they differ by one step in a few values only."""
    src, out, feeds = compiled(case, bits)
    with_q = out.with_name(out.stem + ".q.onnx")
    names = _expose_quantized_activations(out, with_q)
    ref = dict(zip(["y", *names], run_reference(with_q, feeds, all_outputs=True)))
    ort_out = dict(zip(["y", *names], run_ort(with_q, feeds, all_outputs=True)))
    steps = {n: np.abs(ref[n].astype(np.int32) - ort_out[n].astype(np.int32)) for n in names}  # graph order
    first = next((d for d in steps.values() if d.any()), None)  # where the two first part: a few one-step flips
    assert first is None or (first.max() == 1 and first.mean() < 1e-2), (int(first.max()), float(first.mean()))
    if all(np.array_equal(ref[n], ort_out[n]) for n in names):
        assert rel(ref["y"], ort_out["y"]) < EXACT_REL
    assert 0 < rel(ort_out["y"], run_ort(src, feeds)) < 0.5  # a quantized model (W4 attention: 0.17), not the float one


def _expose_quantized_activations(path, dest) -> list[str]:
    """A copy of the model whose graph outputs also hold every QuantizeLinear's output."""
    model = onnx.load(str(path))
    names = [n.output[0] for n in model.graph.node if n.op_type == "QuantizeLinear"]
    assert names, "no QuantizeLinear in a quantized model"
    zero_point_type = {i.name: i.data_type for i in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "QuantizeLinear":
            dtype = zero_point_type.get(node.input[2], TensorProto.UINT8) if len(node.input) > 2 else TensorProto.UINT8
            model.graph.output.append(onnx.helper.make_tensor_value_info(node.output[0], dtype, None))
    onnx.save(model, str(dest))
    return names


@needs_openvino
@pytest.mark.parametrize("bits", ["w8a8", "w4a8"])
@pytest.mark.parametrize("case", CASES)
def test_qdq_output_runs_in_openvino(compiled, case, bits):
    src, out, feeds = compiled(case, bits)
    ort_out, ov_out = run_ort(out, feeds), run_openvino(out, feeds)
    assert ov_out.shape == ort_out.shape and ov_out.dtype == np.float32
    quant_noise = rel(ort_out, run_ort(src, feeds))
    err = rel(ov_out, ort_out)
    assert err < HANDOFF_REL, f"OpenVINO vs ORT {err:.3g} (quantization error vs float {quant_noise:.3g})"


@needs_openvino
@pytest.mark.parametrize("case", CASES)
def test_full_range_w8a8_departs_only_by_int16_saturation(compiled, case, tmp_path):
    """`--cpu vnni` keeps full-range int8 weights; the only difference they make is the int16
    saturation: with the weights limited to 7 bits OpenVINO's integer FullyConnected gives ORT's
    (and the reference evaluator's) output on any x86 CPU."""
    _, out, feeds = compiled(case, "w8a8", cpu="vnni")
    assert max(abs(onnx.numpy_helper.to_array(t)).max() for t in onnx.load(str(out)).graph.initializer
               if t.data_type == TensorProto.INT8 and t.dims) > 63  # really the full-range grid
    reduced = tmp_path / "reduced.onnx"
    assert importlib.import_module("bench.handoff").fit_int16(out, reduced) > 0
    ort_out = run_ort(reduced, feeds)
    assert rel(run_openvino(reduced, feeds), ort_out) < EXACT_REL
    assert rel(run_ort(reduced, feeds, as_written=False), ort_out) < EXACT_REL  # ORT's own fused kernels, too


@needs_openvino
@pytest.mark.parametrize("bits", ["w8a8", "w4a8", "w4a16"])
def test_ort_cpu_output_loads_in_openvino(compiled, bits):
    """Recorded: OpenVINO's ONNX frontend implements com.microsoft MatMulIntegerToFloat (W8A8, W4A8) and
    MatMulNBits (weight-only), so the ORT-lowered form loads and matches ORT; the ONNX reference
    evaluator (standard ops only) refuses it."""
    _, out, feeds = compiled("gr00t", bits, "ort-cpu")
    domains = {n.domain for n in onnx.load(str(out)).graph.node}
    assert "com.microsoft" in domains
    ort_out = run_ort(out, feeds, as_written=False)
    assert rel(run_openvino(out, feeds), ort_out) < HANDOFF_REL
    with pytest.raises(Exception, match="com.microsoft|MatMulIntegerToFloat|MatMulNBits"):
        run_reference(out, feeds)


# --- qvla-eval --runtime openvino on a stand-in policy (the qvla I/O contract, no training) ---

def _policy(path, tokens_type=TensorProto.INT64):
    """actions = tanh(state W + mean(image) + noise / 4), shaped like the bundled policy's I/O."""
    from qvla_compiler.runtime.envs import STATE_DIM

    rng = np.random.default_rng(0)
    h = 8
    inputs = [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["B", 3, 64, 64]),
              helper.make_tensor_value_info("tokens", tokens_type, ["B", 20]),
              helper.make_tensor_value_info("state", TensorProto.FLOAT, ["B", STATE_DIM]),
              helper.make_tensor_value_info("noise", TensorProto.FLOAT, ["B", h, 4])]
    inits = [numpy_helper.from_array(rng.normal(0, 0.5, (STATE_DIM, h * 4)).astype(np.float32), "W"),
             numpy_helper.from_array(np.array([-1, h, 4], np.int64), "shape"),
             numpy_helper.from_array(np.array([-1, 1, 1], np.int64), "one"),
             numpy_helper.from_array(np.array(0.25, np.float32), "quarter")]
    nodes = [helper.make_node("MatMul", ["state", "W"], ["sw"]), helper.make_node("Reshape", ["sw", "shape"], ["s3"]),
             helper.make_node("ReduceMean", ["image"], ["im"], axes=[1, 2, 3], keepdims=1),
             helper.make_node("Reshape", ["im", "one"], ["im3"]),
             helper.make_node("Cast", ["tokens"], ["tf"], to=TensorProto.FLOAT),
             helper.make_node("Mul", ["noise", "quarter"], ["nz"]),
             helper.make_node("Add", ["s3", "im3"], ["a1"]), helper.make_node("Add", ["a1", "nz"], ["a2"]),
             helper.make_node("Tanh", ["a2"], ["actions"])]
    graph = helper.make_graph(nodes, "policy", inputs, [helper.make_tensor_value_info("actions", TensorProto.FLOAT,
                                                                                      ["B", h, 4])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


def _eval(tmp_path, model, runtime, *extra):
    from qvla_compiler.runtime import evaluate

    out = tmp_path / f"{runtime}.json"
    rc = evaluate.main([str(model), "--suite", "spatial", "--episodes", "2", "--max-steps", "10", "--threads", "1",
                        "--no-progress", "--runtime", runtime, "--out", str(out), *extra])
    assert rc == 0
    return json.loads(out.read_text())


@needs_openvino
def test_eval_runs_the_policy_in_openvino(tmp_path):
    model = _policy(tmp_path / "p.onnx")
    ov_res = _eval(tmp_path, model, "openvino", "--reference", str(model))
    ort_res = _eval(tmp_path, model, "onnxruntime")
    assert ov_res["runtime"] == "openvino" and ort_res["runtime"] == "onnxruntime"
    info = ov_res["runtime_info"]
    assert info["inference_precision_hint"] == "f32" and info["inference_num_threads"] == 1
    assert info["version"] == ov.get_version() and ov_res["versions"]["openvino"] == info["version"]
    assert ov_res["reference_runtime"] == "onnxruntime" and ort_res["runtime_info"]["name"] == "onnxruntime"
    assert ov_res["episodes"] == ort_res["episodes"]  # same seeds, same actions up to float rounding
    assert ov_res["action_error"]["max_abs"] < 1e-5  # vs the same float model in ORT on the same feeds


@needs_openvino
def test_eval_openvino_bad_inputs_are_one_line_exit_2(tmp_path, capsys):
    from qvla_compiler.runtime import evaluate

    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not onnx")
    assert evaluate.main([str(garbage), "--runtime", "openvino"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "could not be loaded by OpenVINO" in err
    wrong = _policy(tmp_path / "float_tokens.onnx", tokens_type=TensorProto.FLOAT)
    assert evaluate.main([str(wrong), "--runtime", "openvino", "--episodes", "1", "--threads", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'tokens'" in err  # the signature check reads OpenVINO's inputs too


def test_eval_without_openvino_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    from qvla_compiler.runtime import evaluate

    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino -> ImportError
    model = _policy(tmp_path / "p.onnx")
    out = tmp_path / "r.json"
    assert evaluate.main([str(model), "--runtime", "openvino", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("qvla-eval: error: ") and "pip install -e .[handoff]" in err
    assert not out.exists()
