"""One file per graph transform, each an onnx-ir pass (qvla_compiler.pipeline lists them in order).

A file is named after the transform's compile pass and holds, beside it, what only it needs:
- `Name(results)`: the transform on a compile, a `CompilePass` (qvla_compiler.ir.results). It
  declares the typed results it `reads` (and `optional`ly reads) and `writes`; it measures what
  it needs, decides, puts its findings in the store and runs its fold. The pipeline checks the
  declarations' order when it is built.
- `NamePass(...)`: the same rewrite on a model alone, given exactly what to do (groups and
  lambdas, rotations, alphas, fixed values, a feed to check against); it rewrites constants or
  nodes and nothing else, and its sibling `*_test.py` builds a 1-3 node graph by hand and checks
  the op list and the outputs in ONNX Runtime.
- an `Observer` when the transform needs statistics of the float model: CalibrateFloatModel runs
  the buffer once and feeds every observer the pipeline names.
Passes import qvla_compiler.core and qvla_compiler.ir (where shared helpers live) and another
pass only for its public function (insert_qdq_test uses split_gemm), never the pipeline.
"""
