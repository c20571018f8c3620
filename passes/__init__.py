"""One file per graph transform, each an onnx-ir pass (qvla_compiler.compiler lists them in order).

A transform's file owns its plan, its choice and its fold. Two shapes of pass live there:
- the fold, `...Pass(plan)`: given exactly what to do (groups and lambdas, rotations, alphas), it
  rewrites constants or nodes and nothing else; its sibling `*_test.py` builds a 1-3 node graph by
  hand and checks the op list and the outputs in ONNX Runtime;
- the transform on a compile, named for what it does (`SmoothActivations(ctx)`, `RotateHeads(ctx)`,
  `MatchAttentionTemperature(ctx)`, ...): it reads the compile's CompileContext
  (qvla_compiler.ir.context), measures what it needs on the calibration buffer, decides, records
  its decision in the context and runs its fold.
Passes import qvla_compiler.core and qvla_compiler.ir (where shared helpers live) and another
pass only for its public function (insert_qdq uses split_gemm), never the pipeline.
"""
