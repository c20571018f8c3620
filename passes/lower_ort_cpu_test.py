import numpy as np
import pytest

from qvla_compiler.census import INTEGER_KERNELS, kernels_in_ort
from qvla_compiler.passes.insert_qdq import InsertQdqPass, LinearQuantPlan
from qvla_compiler.passes.lower_ort_cpu import LowerOrtCpuPass
from qvla_compiler.core.quant_math import quantize_weight
from ir_testing import check_model, linear_graph, op_types, rel_err, run_ort


def _qdq_model(bits, act_bits, block, opset=21, **kw):
    model, layers = linear_graph(opset=opset, **kw)
    layer = layers[0]
    w = layer.weight.const_value.numpy()
    qw = quantize_weight(w.T if layer.transposed else w, bits, block)
    InsertQdqPass([LinearQuantPlan(l, qw, 0.05 if act_bits else None, act_bits) for l in layers])(model)
    return model


X = np.random.default_rng(7).standard_normal((2, 5, 64)).astype(np.float32)
# MatMulNBits runs at accuracy level 4: it re-quantizes its input to int8 per K block at run time,
# as ORT's own lowering of the weight-only QDQ form does (with blocks of its choosing)
NBITS_TOL = 2e-2

CASES = {
    # (weight bits, act bits, block): (ops after lowering, max rel. error vs the QDQ model)
    (8, 8, 0): (["MatMulIntegerToFloat", "QuantizeLinear"], 1e-5),
    (4, 8, 0): (["Cast", "MatMulIntegerToFloat", "QuantizeLinear"], 1e-5),
    (4, 4, 0): (["Clip", "Cast", "MatMulIntegerToFloat", "QuantizeLinear"], 1e-5),
    (4, None, 0): (["MatMulNBits"], NBITS_TOL),
    (8, None, 0): (["MatMulNBits"], NBITS_TOL),
    (4, None, 32): (["MatMulNBits"], NBITS_TOL),
    (4, 8, 32): (["MatMulNBits"], 5e-2),
}


@pytest.mark.parametrize("bits,act_bits,block", list(CASES))
def test_qdq_linear_lowers_to_one_integer_kernel(bits, act_bits, block):
    qdq = _qdq_model(bits, act_bits, block)
    expected = run_ort(qdq, {"x": X})[0]
    model = _qdq_model(bits, act_bits, block)
    lowering = LowerOrtCpuPass()
    assert lowering(model).modified
    ops, tol = CASES[(bits, act_bits, block)]
    assert op_types(model) == sorted(ops)
    assert not lowering.skipped
    check_model(model)
    assert rel_err(run_ort(model, {"x": X})[0], expected) < tol
    # what ORT actually runs: the producer of y0 in its optimized graph
    assert kernels_in_ort(model, {"y0": "y0"})["y0"] in INTEGER_KERNELS


def test_steps_sharing_weight_all_lowered_and_transpose_gone():
    model = _qdq_model(8, 8, 0, opset=18, transposed=True, steps=3)
    LowerOrtCpuPass()(model)
    # one quantized activation serves the three steps reading the same input
    assert op_types(model) == ["MatMulIntegerToFloat"] * 3 + ["QuantizeLinear"]
    kernels = kernels_in_ort(model, {f"y{s}": f"y{s}" for s in range(3)})
    assert set(kernels.values()) == {"MatMulIntegerToFloat"}


def test_int4_weight_shared_by_steps_is_widened_once():
    model = _qdq_model(4, 8, 0, opset=21, transposed=True, steps=3)
    LowerOrtCpuPass()(model)
    assert op_types(model) == ["Cast"] + ["MatMulIntegerToFloat"] * 3 + ["QuantizeLinear"]


def test_float_graph_is_left_alone():
    model, _ = linear_graph()
    assert not LowerOrtCpuPass()(model).modified
    assert op_types(model) == ["Add", "MatMul"]


def test_k_below_nbits_block_is_reported_not_lowered():
    model = _qdq_model(4, None, 0, k=8)
    lowering = LowerOrtCpuPass()
    lowering(model)
    assert "mm0" in lowering.skipped and "MatMul" in op_types(model)


# float16 / bfloat16 models: ORT's integer kernels run float32 behind Casts (module docstring)

import onnx_ir as ir  # noqa: E402

from qvla_compiler.core.config import QuantConfig  # noqa: E402
from qvla_compiler.ir.results import DtypeRecord, Roles  # noqa: E402
from qvla_compiler.passes.lower_ort_cpu import LowerOrtCpu  # noqa: E402
from ir_testing import compile_results  # noqa: E402
from qvla_compiler.core.float_types import convert_float_type, np_dtype  # noqa: E402

F16, BF16 = ir.DataType.FLOAT16, ir.DataType.BFLOAT16


def _low_precision_qdq_model(dtype, bits, act_bits, block, **kw):
    model, layers = linear_graph(opset=21, **kw)
    convert_float_type(model, ir.DataType.FLOAT, dtype)
    layer = layers[0]
    w = layer.weight.const_value.numpy().astype(np.float32)
    qw = quantize_weight(w.T if layer.transposed else w, bits, block, scale_dtype=np_dtype(dtype))
    InsertQdqPass([LinearQuantPlan(l, qw, 0.05 if act_bits else None, act_bits) for l in layers])(model)
    return model


def _kernel(model):
    return next(n for n in model.graph if n.domain == "com.microsoft")


@pytest.mark.parametrize("bits,act_bits,block", list(CASES))
def test_float16_linear_runs_its_kernel_in_float32_between_casts(bits, act_bits, block):
    x = X.astype(np.float16)
    expected = run_ort(_low_precision_qdq_model(F16, bits, act_bits, block), {"x": x})[0].astype(np.float32)
    model = _low_precision_qdq_model(F16, bits, act_bits, block)
    lowering = LowerOrtCpuPass()
    assert lowering(model).modified
    ops, tol = CASES[(bits, act_bits, block)]
    # x -> Cast(float32) -> [QuantizeLinear] -> kernel -> Cast(float16): one Cast each side
    assert op_types(model) == sorted(ops + ["Cast", "Cast"])
    assert lowering.kernel_casts == 2 and not lowering.skipped
    kernel = _kernel(model)
    assert kernel.outputs[0].dtype == ir.DataType.FLOAT
    assert all(v.dtype in (ir.DataType.FLOAT, ir.DataType.UINT8, ir.DataType.INT8, None)
               for v in kernel.inputs if v is not None and v.const_value is not None)  # float32 copies of scales, bias
    assert model.graph.inputs[0].dtype == F16 and model.graph.outputs[0].dtype == F16  # the interface is kept
    check_model(model)
    y = run_ort(model, {"x": x})[0]
    assert y.dtype == np.float16
    assert rel_err(y.astype(np.float32), expected) < max(tol, 2e-3)  # float16 rounding of the QDQ reference
    # the census reads the kernel's own output, which the lowering names and records
    assert lowering.kernel_outputs == {"mm0": "y0/float32"}
    assert kernels_in_ort(model, lowering.kernel_outputs)["mm0"] in INTEGER_KERNELS


@pytest.mark.parametrize("bits,act_bits,block", [(8, 8, 0), (4, 4, 0), (4, None, 0), (4, 8, 32)])
def test_bfloat16_graph_computes_in_float32_behind_its_bfloat16_interface(bits, act_bits, block):
    import ml_dtypes

    x = X.astype(ml_dtypes.bfloat16)
    qdq = _low_precision_qdq_model(BF16, bits, act_bits, block)
    expected = run_ort(qdq, {"x": x})[0]  # ORT runs the session's exact float32 copy of the bfloat16 QDQ model
    model = _low_precision_qdq_model(BF16, bits, act_bits, block)
    results = compile_results(QuantConfig(bits="w4a8"), select=False)
    results[Roles].outputs.update({"mm0": "y0"})
    LowerOrtCpu(results)(model)
    ops, tol = CASES[(bits, act_bits, block)]
    assert op_types(model) == sorted(ops + ["Cast", "Cast"])  # Cast after the input, before the output
    assert model.graph.inputs[0].dtype == BF16 and model.graph.outputs[0].dtype == BF16
    assert model.graph.outputs[0].name == "y0"
    assert not any(v.const_value.dtype == BF16 for v in model.graph.initializers.values())
    assert results[DtypeRecord].entries["dtype"] == {"model": "float32", "scales": "float32", "kernel_casts": 2,
                                                     "compute": "float32"}
    check_model(model)
    assert rel_err(run_ort(model, {"x": x})[0], expected) < tol
    assert kernels_in_ort(model, results[Roles].outputs)["mm0"] in INTEGER_KERNELS


def test_float16_steps_sharing_weight_and_input_share_the_casts_and_the_quantized_input():
    model = _low_precision_qdq_model(F16, 4, 8, 0, transposed=True, steps=3)
    results = compile_results(QuantConfig(bits="w4a8"), select=False)
    results[Roles].outputs.update({f"mm{s}": f"y{s}" for s in range(3)})
    LowerOrtCpu(results)(model)
    # one input Cast and one QuantizeLinear for the shared x, one INT4 widening, a Cast back per step
    assert op_types(model) == sorted(["Cast"] * 5 + ["MatMulIntegerToFloat"] * 3 + ["QuantizeLinear"])
    assert results[DtypeRecord].entries["dtype"]["kernel_casts"] == 4
    assert results[Roles].outputs == {f"mm{s}": f"y{s}/float32" for s in range(3)}
    assert set(kernels_in_ort(model, results[Roles].outputs).values()) == {"MatMulIntegerToFloat"}


def test_float32_model_gets_no_casts():
    model = _qdq_model(8, 8, 0)
    lowering = LowerOrtCpuPass()
    lowering(model)
    assert lowering.kernel_casts == 0 and lowering.kernel_outputs == {}
    assert op_types(model) == ["MatMulIntegerToFloat", "QuantizeLinear"]


def test_census_follows_a_cast_bias_that_ort_folds_into_the_kernel():
    """TorchScript bfloat16/float16 exports add each bias through a Cast (corpus model v02, issue
    18). ORT folds Cast(constant), then the bias Add into MatMulNBits: the linear's own output
    name is gone from its graph and the census reads the Add's output instead."""
    import onnx_ir as ir

    from qvla_compiler.census import census_names

    model, layers = linear_graph(opset=21, bias=False)
    w = layers[0].weight.const_value.numpy()
    InsertQdqPass([LinearQuantPlan(layers[0], quantize_weight(w, 4, 32), None, None)])(model)
    y = model.graph.outputs[0]
    b = ir.Value(name="b64", shape=ir.Shape([32]), type=ir.TensorType(ir.DataType.DOUBLE),
                 const_value=ir.tensor(np.linspace(-1, 1, 32), name="b64"))
    model.graph.register_initializer(b)
    cast = ir.node("Cast", [b], {"to": ir.DataType.FLOAT}, name="bias_cast")
    add = ir.node("Add", [y, cast.outputs[0]], name="bias_add")
    model.graph.extend([cast, add])
    add.outputs[0].name, add.outputs[0].dtype, add.outputs[0].shape = "z", ir.DataType.FLOAT, y.shape
    model.graph.outputs[0] = add.outputs[0]
    LowerOrtCpuPass()(model)
    assert kernels_in_ort(model, {"mm0": "y0"})["mm0"] == "?"  # fused away
    names = census_names(model, layers, {"mm0": "y0"})
    assert names == {"mm0": ["y0", "z"]} and kernels_in_ort(model, names)["mm0"] == "MatMulNBits"


def test_census_finds_a_qdq_matmul_that_ort_fuses_without_its_bias():
    """In the --target qdq form ORT fuses DQ -> MatMul into MatMulIntegerToFloat and keeps the bias
    Add in float: the linear's output is the Add's, its kernel shows at the MatMul's own output."""
    from qvla_compiler.census import census_names

    model, layers = linear_graph(k=64, n=32, opset=21)
    w = layers[0].weight.const_value.numpy()
    InsertQdqPass([LinearQuantPlan(layers[0], quantize_weight(w, 8, 0, qmax=63), 0.05, 8)])(model)
    assert kernels_in_ort(model, {"mm0": "y0"})["mm0"] == "Add"
    names = census_names(model, layers, {"mm0": "y0"})
    assert names["mm0"][0] == "y0" and kernels_in_ort(model, names)["mm0"] == "MatMulIntegerToFloat"


@pytest.mark.parametrize("act_bits", [8, 4])
def test_prefer_memory_keeps_int4_weights_4bit_on_the_static_activation_grid(act_bits):
    """--prefer memory: MatMulNBits (4-bit weights in memory) reads the static activation QDQ, so
    the result is the QDQ model's, at ORT's basic and default levels, up to accuracy level 4's
    per-block re-quantization of that input (NBITS_TOL)."""
    expected = run_ort(_qdq_model(4, act_bits, 0), {"x": X})[0]
    model = _qdq_model(4, act_bits, 0)
    assert LowerOrtCpuPass(prefer="memory")(model).modified
    assert op_types(model) == ["DequantizeLinear", "MatMulNBits", "QuantizeLinear"]
    check_model(model)
    for optimize in (False, True):
        assert rel_err(run_ort(model, {"x": X}, optimize=optimize)[0], expected) < NBITS_TOL
    assert kernels_in_ort(model, {"y0": "y0"})["y0"] == "MatMulNBits"
    w8 = _qdq_model(8, 8, 0)  # int8 weights are 1 byte either way: the integer GEMM stays
    LowerOrtCpuPass(prefer="memory")(w8)
    assert op_types(w8) == ["MatMulIntegerToFloat", "QuantizeLinear"]


@pytest.mark.parametrize("act_bits,prefer", [(None, "speed"), (8, "memory")])
def test_nbits_weight_shared_by_steps_is_packed_once(act_bits, prefer):
    """Unrolled steps sharing a weight read one packed MatMulNBits weight, not one copy per step."""
    expected = run_ort(_qdq_model(4, act_bits, 0, steps=3), {"x": X})
    model = _qdq_model(4, act_bits, 0, steps=3)
    LowerOrtCpuPass(prefer=prefer)(model)
    nbits = [n for n in model.graph if n.op_type == "MatMulNBits"]
    assert len(nbits) == 3 and len({n.inputs[1].name for n in nbits}) == 1 and len({n.inputs[2].name for n in nbits}) == 1
    assert len([v for v in model.graph.initializers.values() if v.name.endswith("_nbits")]) == 1
    got = run_ort(model, {"x": X})
    assert max(rel_err(g, e) for g, e in zip(got, expected)) < NBITS_TOL


@pytest.mark.parametrize("bits", [8, 4])
def test_weight_only_linears_chained_directly_both_lower(bits):
    """A weight-only linear reading another's output directly (no QuantizeLinear between): each
    is matched when the lowering reaches it, so the second reads the first's replacement."""
    import onnx
    import onnx_ir as ir
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(3)
    dtype = TensorProto.INT4 if bits == 4 else TensorProto.INT8
    nodes, inits = [], []
    src = "x"
    for i, (k, n) in enumerate([(64, 48), (48, 32)]):
        q = rng.integers(-(2 ** (bits - 1)), 2 ** (bits - 1), (k, n)).astype(np.int8)
        w = helper.make_tensor(f"w{i}", dtype, (k, n), q.flatten().tolist())
        inits += [w, numpy_helper.from_array(np.full(n, 0.01, np.float32), f"s{i}")]
        nodes += [helper.make_node("DequantizeLinear", [f"w{i}", f"s{i}"], [f"wd{i}"], axis=1),
                  helper.make_node("MatMul", [src, f"wd{i}"], [f"y{i}"], name=f"mm{i}")]
        src = f"y{i}"
    graph = helper.make_graph(nodes, "chain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 64])],
                              [helper.make_tensor_value_info("y1", TensorProto.FLOAT, [2, 32])], inits)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 21)], ir_version=10)
    x = rng.standard_normal((2, 64)).astype(np.float32)
    expected = run_ort(ir.serde.deserialize_model(proto), {"x": x})[0]
    model = ir.serde.deserialize_model(proto)
    LowerOrtCpuPass()(model)
    assert op_types(model) == ["MatMulNBits", "MatMulNBits"]
    nbits = [n for n in model.graph if n.op_type == "MatMulNBits"]
    assert nbits[1].inputs[0] is nbits[0].outputs[0]
    onnx.checker.check_model(ir.serde.serialize_model(model))
    assert rel_err(run_ort(model, {"x": x})[0], expected) < NBITS_TOL


@pytest.mark.parametrize("bits", [8, 4])
def test_ort_lowers_the_weight_only_qdq_form_to_the_kernel_we_emit(bits, tmp_path):
    """The premise of always emitting accuracy level 4: ORT itself turns the portable weight-only
    DequantizeLinear -> MatMul into MatMulNBits at level 4 (so `qdq` and `ort-cpu` run alike)."""
    import onnx
    from qvla_compiler.core.probes import make_session

    path = str(tmp_path / "optimized.onnx")
    make_session(_qdq_model(bits, None, 0), threads=1, optimized_path=path)
    nodes = onnx.load(path).graph.node
    assert [n.op_type for n in nodes] == ["MatMulNBits"]
    assert {a.name: a.i for a in nodes[0].attribute}["accuracy_level"] == 4


def test_weight_only_int8_full_range_codes_do_not_saturate():
    """Weight-only W8 keeps the full int8 grid (no ±63 as for the U8S8 GEMM): MatMulNBits' int8
    path must not saturate on all-+127 codes times a constant input over K = 1024."""
    import onnx_ir as ir
    from onnx import TensorProto, helper, numpy_helper

    k, n = 1024, 16
    graph = helper.make_graph(
        [helper.make_node("DequantizeLinear", ["w", "s"], ["wd"], axis=1),
         helper.make_node("MatMul", ["x", "wd"], ["y"], name="mm")], "full_range",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, k])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, n])],
        [numpy_helper.from_array(np.full((k, n), 127, np.int8), "w"), numpy_helper.from_array(np.full(n, 0.01, np.float32), "s")])
    model = ir.serde.deserialize_model(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 21)], ir_version=10))
    LowerOrtCpuPass()(model)
    assert op_types(model) == ["MatMulNBits"]
    y = run_ort(model, {"x": np.ones((1, k), np.float32)})[0]
    assert rel_err(y, np.full((1, n), k * 1.27, np.float32)) < 1e-5


# --cpu: a kernel per linear from the deployment class's table (qvla_compiler/core/kernel_choice.py)

from qvla_compiler.core.calib_buffer import CalibrationBuffer  # noqa: E402
from qvla_compiler.core.kernel_choice import TABLE_KEYS, KernelTable, load_table  # noqa: E402
from qvla_compiler.ir.results import LinearRows, LoweringRecord  # noqa: E402
from qvla_compiler.passes.lower_ort_cpu import LinearRowsObserver, static_rows  # noqa: E402


def _bytes(model) -> bytes:
    return ir.serde.serialize_model(model).SerializeToString()


def _table(bits=(4, 8), **ratios) -> KernelTable:
    """A class table of one cell per weight bits at 8x64x32: every key at 3x float32, but `ratios`."""
    timing = {key: {"ratio": 3.0, "range": [2.9, 3.1]} for key in TABLE_KEYS}
    timing.update({key: {"ratio": r, "range": [r * 0.99, r * 1.01]} for key, r in ratios.items()})
    return KernelTable("vnni", "vnni", tuple({"M": 8, "K": 64, "N": 32, "bits": b, "ratios": timing} for b in bits))


@pytest.mark.parametrize("bits,act_bits,block", list(CASES))
@pytest.mark.parametrize("cpu", ["generic", "amx"])  # amx: no table measured, the generic rule
def test_generic_table_lowers_every_linear_as_without_a_table(bits, act_bits, block, cpu):
    plain, tabled = _qdq_model(bits, act_bits, block), _qdq_model(bits, act_bits, block)
    LowerOrtCpuPass()(plain)
    lowering = LowerOrtCpuPass(kernels=load_table(cpu), rows={"mm0": 1})
    lowering(tabled)
    assert _bytes(plain) == _bytes(tabled)
    integer = "int4_cast" if bits == 4 else "matmul_integer_to_float"
    assert lowering.choices["mm0"].form == (integer if act_bits and not block else "matmul_nbits")
    assert lowering.choices["mm0"].reason.startswith(f"{cpu} table")


def _gemv_w4a8(shape=(1, 1, 2048)):
    """The W4A8 GEMV of 2048 x 2048 where the vnni table measured MatMulNBits 0.11-0.12x float32 and
    the INT4 -> int8 MatMulIntegerToFloat 0.20x (bench/results/kernel_table_vnni.md)."""
    model = _qdq_model(4, 8, 0, k=2048, n=2048)
    model.graph.inputs[0].shape = ir.Shape(list(shape))
    return model


def test_vnni_table_runs_a_w4a8_gemv_on_matmul_nbits_with_the_layouts_numbers():
    x = np.random.default_rng(1).standard_normal((1, 1, 2048)).astype(np.float32)
    expected = run_ort(_gemv_w4a8(), {"x": x})[0]  # the QDQ model
    model = _gemv_w4a8()
    lowering = LowerOrtCpuPass(kernels=load_table("vnni"))
    lowering(model)
    choice = lowering.choices["mm0"]
    assert choice.form == "matmul_nbits" and "M=1 K=2048 N=2048 W4" in choice.reason
    assert lowering.rows_used == {"mm0": 1}  # from the input's static shape
    # the static activation grid stays: MatMulNBits reads its dequantized values (as --prefer memory)
    assert op_types(model) == ["DequantizeLinear", "MatMulNBits", "QuantizeLinear"]
    check_model(model)
    for optimize in (False, True):
        assert rel_err(run_ort(model, {"x": x}, optimize=optimize)[0], expected) < NBITS_TOL
    assert kernels_in_ort(model, {"y0": "y0"})["y0"] == "MatMulNBits"


def test_rows_come_from_the_shape_else_the_calibration_run_else_the_generic_rule():
    shape = ("B", "T", 2048)  # symbolic: the rows of a call are not in the graph
    measured = LowerOrtCpuPass(kernels=load_table("vnni"), rows={"mm0": 1})
    measured(_gemv_w4a8(shape))
    assert measured.choices["mm0"].form == "matmul_nbits" and measured.rows_used == {"mm0": 1}
    unknown = LowerOrtCpuPass(kernels=load_table("vnni"), rows={"mm0": None})
    unknown(_gemv_w4a8(shape))
    assert unknown.choices["mm0"].form == "int4_cast" and "rows unknown" in unknown.choices["mm0"].reason
    static = LowerOrtCpuPass(kernels=load_table("vnni"), rows={"mm0": 1})  # the graph's 50 rows win
    static(_gemv_w4a8((1, 50, 2048)))
    assert static.rows_used == {"mm0": 50} and static.choices["mm0"].form == "int4_cast"
    assert static_rows(ir.Value(shape=ir.Shape([2, 3, 7]))) == 6 and static_rows(ir.Value(shape=ir.Shape([7]))) == 1
    assert static_rows(ir.Value(shape=ir.Shape(["B", 3, 7]))) is None and static_rows(ir.Value()) is None


@pytest.mark.parametrize("bits,act_bits,block", [(8, 8, 0), (4, 8, 0), (4, 4, 0), (4, 8, 32)])
def test_float_choice_keeps_the_qdq_models_numbers(bits, act_bits, block):
    """`float`: the weight's DequantizeLinear becomes its float values; the activation Q/DQ, the
    MatMul and the bias Add stay, so the outputs are the QDQ model's up to float rounding."""
    expected = run_ort(_qdq_model(bits, act_bits, block), {"x": X})[0]
    model = _qdq_model(bits, act_bits, block)
    lowering = LowerOrtCpuPass(kernels=_table(qdq_float=1.0), rows={"mm0": 8})
    lowering(model)
    assert lowering.choices["mm0"].form == "float"
    assert op_types(model) == ["Add", "DequantizeLinear", "MatMul", "QuantizeLinear"]
    assert not [v for v in model.graph.initializers.values() if v.dtype in (ir.DataType.INT4, ir.DataType.INT8)]
    check_model(model)
    for optimize in (False, True):
        assert rel_err(run_ort(model, {"x": X}, optimize=optimize)[0], expected) < 1e-6
    assert kernels_in_ort(model, {"y0": "y0"})["y0"] not in INTEGER_KERNELS  # counted honestly by the census


def test_float_copy_of_a_weight_shared_by_steps_is_stored_once():
    expected = run_ort(_qdq_model(8, 8, 0, steps=3), {"x": X})
    model = _qdq_model(8, 8, 0, steps=3)
    LowerOrtCpuPass(kernels=_table(qdq_float=1.0), rows={f"mm{s}": 8 for s in range(3)})(model)
    assert len([v for v in model.graph.initializers.values() if v.name.endswith("_w_float")]) == 1
    assert max(rel_err(g, e) for g, e in zip(run_ort(model, {"x": X}), expected)) < 1e-6


@pytest.mark.parametrize("bits", [8, 4])
def test_weight_only_and_float16_linears_never_go_float(bits):
    """A weight-only linear's bytes are the point of quantizing it; the tables time float32 linears."""
    lowering = LowerOrtCpuPass(kernels=_table(matmul_nbits=3.0), rows={"mm0": 8})
    lowering(_qdq_model(bits, None, 0))
    assert lowering.choices["mm0"].form == "matmul_nbits"
    f16 = LowerOrtCpuPass(kernels=_table(qdq_float=1.0), rows={"mm0": 8})
    f16(_low_precision_qdq_model(F16, bits, 8, 0))
    assert f16.choices["mm0"].form == ("int4_cast" if bits == 4 else "matmul_integer_to_float")
    assert "float not a candidate" in f16.choices["mm0"].reason


def test_a8_linear_the_table_puts_on_matmul_nbits_keeps_its_activation_grid():
    """An INT8-weight A8 linear on MatMulNBits: the --prefer memory form, for 8-bit weights too."""
    expected = run_ort(_qdq_model(8, 8, 0), {"x": X})[0]
    model = _qdq_model(8, 8, 0)
    lowering = LowerOrtCpuPass(kernels=_table(qdq_matmul_nbits=1.0), rows={"mm0": 8})
    lowering(model)
    assert lowering.choices["mm0"].form == "matmul_nbits"
    assert op_types(model) == ["DequantizeLinear", "MatMulNBits", "QuantizeLinear"]
    assert rel_err(run_ort(model, {"x": X})[0], expected) < NBITS_TOL


@pytest.mark.parametrize("bits,act_bits", [(4, 8), (8, 8), (4, None)])
def test_prefer_memory_does_not_read_the_table(bits, act_bits):
    plain, tabled = _qdq_model(bits, act_bits, 0), _qdq_model(bits, act_bits, 0)
    LowerOrtCpuPass(prefer="memory")(plain)
    lowering = LowerOrtCpuPass(prefer="memory", kernels=_table(qdq_float=1.0, matmul_nbits=0.5), rows={"mm0": 8})
    lowering(tabled)
    assert _bytes(plain) == _bytes(tabled)
    assert lowering.choices["mm0"].reason.startswith("--prefer memory")


def test_rows_observer_measures_rows_per_sample():
    model, layers = linear_graph()
    s = np.zeros((2, 3), np.float32)  # the buffer's first input: its axis 0 counts the run's samples
    results = compile_results(QuantConfig(), CalibrationBuffer({"s": s, "x": X}), layers)
    observer = LinearRowsObserver()
    assert observer.start(model, results) == ["x", "s"]
    observer.update({"s": s, "x": X})  # (2, 5, 64): 5 rows a sample
    observer.update({"s": s[:1], "x": X[:1]})
    observer.finish(results)
    assert results[LinearRows].rows == {"mm0": 5}
    observer.update({"s": s, "x": X[:1]})  # 5 rows for 2 samples: not a per-sample count
    observer.finish(results)
    assert results[LinearRows].rows == {"mm0": None}


def test_compile_pass_records_each_linears_choice():
    model = _qdq_model(4, 8, 0)
    results = compile_results(QuantConfig(cpu="vnni"), select=False)
    results[Roles].outputs.update({"mm0": "y0"})
    results.put(LinearRows({"mm0": 8}))
    LowerOrtCpu(results)(model)
    record = results[LoweringRecord]
    assert record.kernel_choice("mm0") == {"form": "int4_cast", "reason": record.choices["mm0"].reason, "rows": 8}
    assert record.choices["mm0"].reason.startswith("vnni table: M=8 K=256 N=256 W4 (nearest to M=8 K=64 N=32)")
