"""The float type a model computes in (float32, float16, bfloat16), and rewriting it to another.

A model stored in float16 or bfloat16 compiles in its own type: quantization scales are stored in
the type of the tensor they quantize (QuantizeLinear / DequantizeLinear allow float16 and
bfloat16 scales from opset 19/21). Where ONNX Runtime's CPU provider has no kernel for the type,
the compiler computes in float32 instead:

- float16: ORT's CPU provider runs it (its InsertCastTransformer wraps nodes without a float16
  kernel in Casts). Its integer kernels run float32 between Casts the lowering writes
  (MatMulIntegerToFloat has no float16 kernel; passes/lower_ort_cpu.py says why MatMulNBits too).
- bfloat16: ORT's CPU provider has no bfloat16 kernel for MatMul, Add, Mul, Softmax, ... and its
  Python API cannot feed or return bfloat16 arrays. Every ORT session the compiler opens
  (calibration probes, ATM/OHB, checks, the census) runs on a float32 copy
  (`convert_float_type(copy, BFLOAT16, FLOAT)`: exact, every bfloat16 value is a float32 value),
  with bfloat16 feeds cast to float32; the `ort-cpu` target computes in float32 behind Casts at the
  graph inputs and outputs, so the compiled model keeps its bfloat16 interface
  (`float32_behind_casts`).
"""

from __future__ import annotations

import numpy as np
import onnx_ir as ir

FLOAT_TYPES = (ir.DataType.FLOAT, ir.DataType.FLOAT16, ir.DataType.BFLOAT16)
# Attributes that name an element type (Cast.to, EyeLike/Random*.dtype, QuantizeLinear-21 and
# DequantizeLinear-23 output_dtype).
_TYPE_ATTRIBUTES = ("to", "dtype", "output_dtype")


def type_name(dtype: ir.DataType) -> str:
    """float32 / float16 / bfloat16 (ONNX calls float32 "FLOAT")."""
    return "float32" if dtype == ir.DataType.FLOAT else dtype.name.lower()


def np_dtype(dtype: ir.DataType) -> np.dtype:
    """The numpy dtype of an ONNX element type (bfloat16 is ml_dtypes.bfloat16)."""
    return np.dtype(dtype.numpy())


def float_type_of(value: ir.Value | None) -> ir.DataType | None:
    if value is None:
        return None
    dtype = value.dtype if value.dtype is not None else (value.const_value.dtype if value.const_value is not None else None)
    return dtype if dtype in FLOAT_TYPES else None


def linear_float_type(node: ir.Node) -> ir.DataType:
    """The float type a MatMul/Gemm computes in: its inputs' declared type, else what their
    producers say (a DequantizeLinear's scale type; the type a Cast on the weight's way casts to,
    so a weight stored float16 behind Cast(to=FLOAT) computes in float32), else the weight's own
    type; float32 when nothing says."""
    for v in node.inputs[:2]:
        if float_type_of(v) is not None and v.const_value is None:
            return float_type_of(v)
    for v in node.inputs[1::-1]:  # the weight's way first: the activation's may be long
        while v is not None:
            producer = v.producer()
            if producer is not None and producer.op_type == "DequantizeLinear" and len(producer.inputs) > 1:
                found = float_type_of(producer.inputs[1])
                if found is not None:
                    return found
            if producer is None or producer.op_type not in ("Transpose", "Identity", "Cast"):
                break
            if producer.op_type == "Cast":
                return ir.DataType(producer.attributes.get_int("to"))
            v = producer.inputs[0]
        if float_type_of(v) is not None:
            return float_type_of(v)
    return ir.DataType.FLOAT


def graph_float_types(model: ir.Model) -> set[ir.DataType]:
    """The float types of the model's graph inputs, outputs and initializers."""
    g = model.graph
    values = [*g.inputs, *g.outputs, *g.initializers.values()]
    return {t for t in map(float_type_of, values) if t is not None}


def has_float_type(model: ir.Model, dtype: ir.DataType) -> bool:
    """Any value, initializer, Constant or Cast of `dtype` anywhere in the model (subgraphs too)."""
    if dtype in graph_float_types(model):
        return True
    for graph in model.graphs():
        for node in graph:
            if any(o.dtype == dtype for o in node.outputs):
                return True
            for attr in node.attributes.values():
                if attr.name in _TYPE_ATTRIBUTES and attr.type == ir.AttributeType.INT and attr.value == dtype:
                    return True
                if attr.type == ir.AttributeType.TENSOR and attr.value.dtype == dtype:
                    return True
    return False


def _converted(tensor: ir.TensorProtocol, dst: ir.DataType) -> ir.TensorProtocol:
    """`tensor` in `dst`, computed when first read (a weight is not held twice meanwhile)."""
    def convert() -> ir.Tensor:
        with np.errstate(over="ignore"):  # to float16: beyond 65504 is +-inf, as torch's .half() makes it
            return ir.Tensor(tensor.numpy().astype(np_dtype(dst)))

    return ir.LazyTensor(convert, dst, tensor.shape, name=tensor.name)


def convert_float_type(model: ir.Model, src: ir.DataType, dst: ir.DataType) -> int:
    """Rewrite every `src` float in `model` (all graphs) to `dst`, in place: initializers, value
    types (graph inputs and outputs included), Constant / ConstantOfShape tensors, and the element
    type attributes of Cast / EyeLike / Random* / Q / DQ. From float32, Constant `value_float(s)`
    and a ConstantOfShape without a value (float32 zeros) become `dst` tensors too. Returns the
    number of values, tensors and attributes changed. Float to wider float is exact."""
    changed = 0
    for graph in model.graphs():
        values = list(graph.inputs) + [o for n in graph for o in n.outputs]
        for value in graph.initializers.values():
            if value.const_value is not None and value.const_value.dtype == src:
                value.const_value = _converted(value.const_value, dst)
                changed += 1
            values.append(value)
        for value in dict.fromkeys(values):
            if value.dtype == src:  # a new type object: a clone shares its original's (`.dtype =` writes through)
                value.type = ir.TensorType(dst)
                changed += 1
        for node in graph:
            for name, attr in list(node.attributes.items()):
                if name in _TYPE_ATTRIBUTES and attr.type == ir.AttributeType.INT and attr.value == src:
                    node.attributes[name] = ir.AttrInt64(name, dst)
                    changed += 1
                elif attr.type == ir.AttributeType.TENSOR and attr.value.dtype == src:
                    array = attr.value.numpy().astype(np_dtype(dst))
                    node.attributes[name] = ir.AttrTensor(name, ir.Tensor(array, name=attr.value.name))
                    changed += 1
            if src == ir.DataType.FLOAT and node.op_type == "Constant" and node.domain == "":
                for name in ("value_float", "value_floats"):
                    if name in node.attributes:
                        array = np.asarray(node.attributes.pop(name).value, np.float32)
                        node.attributes["value"] = ir.AttrTensor("value", ir.Tensor(array.astype(np_dtype(dst))))
                        node.outputs[0].type = ir.TensorType(dst)
                        changed += 1
            if src == ir.DataType.FLOAT and node.op_type == "ConstantOfShape" and "value" not in node.attributes:
                node.attributes["value"] = ir.AttrTensor("value", ir.Tensor(np.zeros(1, np_dtype(dst))))
                node.outputs[0].type = ir.TensorType(dst)
                changed += 1
    return changed


def float32_behind_casts(model: ir.Model, src: ir.DataType, renamed: dict[str, str] | None = None) -> int:
    """Compute in float32 what the model computes in `src`, keeping its `src` inputs and outputs:
    Cast(to=FLOAT) after every `src` graph input, Cast(to=src) before every `src` graph output
    (names unchanged: an output's float32 value inside is renamed NAME_float32, recorded in
    `renamed`). Returns the number of Casts added."""
    graph = model.graph
    inputs = [v for v in graph.inputs if v.dtype == src and v.name not in graph.initializers]
    outputs = [(i, v) for i, v in enumerate(graph.outputs) if v.dtype == src]
    convert_float_type(model, src, ir.DataType.FLOAT)
    casts = 0
    for value in inputs:
        uses = list(value.uses())
        cast = ir.node("Cast", [value], {"to": ir.DataType.FLOAT}, name=f"{value.name}_to_float32")
        cast.outputs[0].name = f"{value.name}_float32"
        cast.outputs[0].dtype, cast.outputs[0].shape = ir.DataType.FLOAT, value.shape
        if len(graph):
            graph.insert_before(graph.node(0), cast)
        else:
            graph.append(cast)
        value.type = ir.TensorType(src)
        for use in uses:
            use.node.replace_input_with(use.idx, cast.outputs[0])
        casts += 1
    for i, value in outputs:
        if value.is_graph_input():  # an input passed straight through keeps its own type
            continue
        name = value.name
        cast = ir.node("Cast", [value], {"to": src}, name=f"{name}_to_{src.name.lower()}")
        graph.append(cast)
        value.name = f"{name}_float32"
        if renamed is not None:
            renamed[name] = value.name
        cast.outputs[0].name, cast.outputs[0].dtype, cast.outputs[0].shape = name, src, value.shape
        graph.outputs[i] = cast.outputs[0]
        casts += 1
    return casts
