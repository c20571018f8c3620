"""Repairs around onnxscript 0.7's ORT fusions (`optimize_for_ort`, passes/fuse_ort_kernels.py):
each makes one of its rules exact where, as released, it is not; each has a test in
passes/fuse_ort_kernels_test.py that fails without it.

- `untranspose_reshaped_gemms`: its gemm_to_matmul_add rule drops a Gemm's transA/transB.
- `narrow_weight_casts` / `restore_narrow_weights`: its constant folding widens small INT4 weights
  to INT8 initializers.
- `cos_sin_cache_per_site`: its CosSinCacheFusion builds one RoPE cache (rows cos(p * inv_freq),
  p = 0..max(position_ids)) per inv_freq, sized by the first site's positions, and reuses it for
  every site of that inv_freq; each site gets a cache of its own positions instead (identical
  caches are deduplicated afterwards by the optimizer). What each fault broke:
  docs/design-notes.md, *onnxscript's ORT fusions*.
"""

from __future__ import annotations

import contextlib

import numpy as np
import onnx_ir as ir


def untranspose_reshaped_gemms(graph: ir.Graph) -> int:
    """Reshape -> Gemm(transA/transB) -> Reshape: the Gemm on transposed inputs instead.

    optimize_for_ort first rewrites Reshape(Gemm(Reshape(a), b, c)) into MatMul(a, b) + c without
    reading the Gemm's transA/transB (onnxscript 0.7's gemm_to_matmul_add rule), so a torchscript
    linear, Gemm(transB=1), came out multiplying by W instead of W^T: silently wrong wherever W is
    square (the variant corpus caught it). Here such a Gemm gets B^T (a constant used nowhere else
    is transposed in place, anything else through a Transpose node) and transB=0 (likewise A):
    exact, and the rule's rewrite is then right."""
    changed = 0
    for node in list(graph):
        if node.op_type != "Gemm" or node.domain not in ("", "ai.onnx") or len(node.inputs) < 2:
            continue
        fed = node.inputs[0].producer() is not None and node.inputs[0].producer().op_type == "Reshape"
        if not (fed and any(use.node.op_type == "Reshape" for use in node.outputs[0].uses())):
            continue  # not the rule's pattern: left as it is
        for index, name in ((0, "transA"), (1, "transB")):
            if node.attributes.get_int(name, 0) == 0:
                continue
            value = node.inputs[index]
            if value.const_value is not None and value.is_initializer() and len(value.uses()) == 1:
                array = np.ascontiguousarray(value.const_value.numpy().T)
                value.const_value, value.shape = ir.tensor(array, name=value.name), ir.Shape(array.shape)
            else:
                transpose = ir.node("Transpose", [value], attributes={"perm": [1, 0]})
                graph.insert_before(node, transpose)
                node.replace_input_with(index, transpose.outputs[0])
            node.attributes[name] = ir.AttrInt64(name, 0)
            changed += 1
    return changed


_NARROW = (ir.DataType.INT4, ir.DataType.UINT4)


def narrow_weight_casts(graph: ir.Graph) -> dict[str, ir.Value]:
    """{Cast output name: its INT4/UINT4 initializer}: the weights stored 4-bit and widened for ORT's
    int8 kernel at load (passes/lower_ort_cpu.py)."""
    return {n.outputs[0].name: n.inputs[0] for n in graph
            if n.op_type == "Cast" and n.inputs[0] is not None and n.inputs[0].is_initializer()
            and n.inputs[0].dtype in _NARROW}


def restore_narrow_weights(graph: ir.Graph, casts: dict[str, ir.Value]) -> int:
    """optimize_for_ort's constant folding turns a small Cast(INT4 initializer) into an INT8
    initializer (twice the bytes in the file); each such one is put back as the 4-bit initializer
    and its Cast, under the same name. Values are identical."""
    restored = 0
    for name, narrow in casts.items():
        wide = graph.initializers.get(name)
        if wide is None or wide.const_value is None or wide.dtype in _NARROW:
            continue
        if narrow.name not in graph.initializers:
            graph.register_initializer(narrow)
        cast = ir.node("Cast", [narrow], attributes={"to": wide.dtype})
        graph.insert_before(next(iter(graph)), cast)
        ir.convenience.replace_all_uses_with(wide, cast.outputs[0])
        graph.initializers.pop(name)
        cast.outputs[0].name, cast.outputs[0].shape, cast.outputs[0].type = name, wide.shape, wide.type
        restored += 1
    return restored


class _NothingReused(dict):
    """A cache that never hits: CosSinCacheFusion computes every site's cos/sin afresh."""

    def __contains__(self, key) -> bool:
        return False

    def __setitem__(self, key, value) -> None:
        pass


@contextlib.contextmanager
def cos_sin_cache_per_site():
    """onnxscript's CosSinCacheFusion rules without their cache shared across sites (module
    docstring). The rules hold bound methods of their CosSinCacheFusion instances, so the cache is
    swapped on those instances; a version without it (the bug fixed, the attribute renamed) runs
    unchanged, and `fuse_ort_kernels_test.py` checks the outputs either way."""
    from onnxscript.rewriter.ort_fusions import cos_sin_cache  # late: a private module, read only when fusing

    fusions = {id(f): f for rule in cos_sin_cache.cos_sin_cache_rules.rules
               if hasattr(f := getattr(rule._condition_function, "__self__", None), "_inv_freq_cos_sin_cache")}
    saved = {key: f._inv_freq_cos_sin_cache for key, f in fusions.items()}
    for f in fusions.values():
        f._inv_freq_cos_sin_cache = _NothingReused()
    try:
        yield
    finally:
        for key, f in fusions.items():
            f._inv_freq_cos_sin_cache = saved[key]
