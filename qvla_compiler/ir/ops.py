"""The op-type sets the analyses walk through, in one table (default ONNX domain unless noted).

A set names what the ops have in common for the walk that uses it; a walk that needs a different
property gets its own set here rather than a private copy beside its code.
"""

from __future__ import annotations

# Type conversions: every walk that passes a Cast passes the CastLike float16/bfloat16 exports
# write (torch.onnx's dynamo `type_as`, e.g. an RMSNorm computed in float32 and cast back).
CAST_OPS = frozenset({"Cast", "CastLike"})
# Outputs carry only the input's shape, never its contents (data dependence stops here).
SHAPE_ONLY_OPS = frozenset({"Shape", "Size"})
# A weight may pass these between its constant and the MatMul/Gemm that reads it.
WEIGHT_PASS_OPS = CAST_OPS | {"Identity"}
# Element moves that keep each channel's values intact: a per-channel fold passes through them.
LAYOUT_OPS = frozenset({"Reshape", "Transpose", "Squeeze", "Unsqueeze", "Identity"})
# Views that regroup rows, never a channel's values: a linear applied to a flattened 2-D input.
ROW_VIEW_OPS = frozenset({"Reshape", "Flatten", "Squeeze", "Unsqueeze"})
# Reshaping, repeating, concatenating, slicing, casting: head split/merge and GQA repeat paths.
SHAPING_OPS = frozenset({"Reshape", "Transpose", "Unsqueeze", "Squeeze", "Expand", "Tile", "Flatten", "Identity",
                         "Concat", "Split", "Slice"}) | CAST_OPS
# Non-linearities that mark an MLP's hidden activation (com.microsoft fused GELUs included).
ACTIVATION_OPS = frozenset({"Erf", "Tanh", "Sigmoid", "Gelu", "FastGelu", "BiasGelu", "QuickGelu", "Relu",
                            "LeakyRelu", "Elu", "Selu", "Celu", "Softplus", "Softsign", "HardSigmoid",
                            "HardSwish", "Mish", "PRelu"})
# Pointwise functions of linear outputs (an activation, a gate product, a split into gate/up).
POINTWISE_OPS = ACTIVATION_OPS | CAST_OPS | {"Mul", "Add", "Sub", "Div", "Pow", "Sqrt", "Neg", "Abs", "Exp", "Log",
                                             "Identity", "Min", "Max", "Clip", "Split", "Slice"}
# Residual Add fused with the norm that reads the sum (ORT's transformer optimizer, com.microsoft):
# output 0 = norm(input + skip [+ bias]) * gamma [+ beta], output 3 = input + skip [+ bias].
SKIP_NORM_OPS = frozenset({"SkipLayerNormalization", "SkipSimplifiedLayerNormalization"})
# Normalization and its hand-written pieces (QK-norms, RMSNorm as ReduceMean/Pow/Sqrt/Reciprocal).
NORM_OPS = frozenset({"ReduceMean", "LayerNormalization", "SimplifiedLayerNormalization", "RMSNormalization",
                      "Reciprocal", "Pow", "Sqrt"}) | SKIP_NORM_OPS
# Norms whose output 0 is normalize(x) * scale [+ bias] with a constant scale at input `scale` (and
# bias at input `bias`, None: none): {op type: (scale index, bias index)}.
AFFINE_NORM_INPUTS = {"LayerNormalization": (1, 2), "RMSNormalization": (1, None),
                      "SimplifiedLayerNormalization": (1, None), "SkipLayerNormalization": (2, 3),
                      "SkipSimplifiedLayerNormalization": (2, None)}
# Attention as one node (qvla_compiler.ir.fused_attention): {(domain, op type)}. The ONNX op is
# opset 23's; the com.microsoft ones are what ORT's transformer optimizer fuses attention into.
FUSED_ATTENTION_OPS = frozenset({("", "Attention"), ("com.microsoft", "MultiHeadAttention"),
                                 ("com.microsoft", "GroupQueryAttention"), ("com.microsoft", "Attention")})
# Between QK^T and Softmax: scale, mask, soft-capping, casts and reshapes of the scores.
SCORE_OPS = frozenset({"Mul", "Div", "Add", "Sub", "Where", "Identity", "Reshape", "Transpose",
                       "Unsqueeze", "Squeeze", "Expand", "Tanh", "Clip", "Min", "Max", "Neg"}) | CAST_OPS
# Between a q/k projection and QK^T: shaping, norms, RoPE arithmetic (also written with ScatterND),
# and Gather, which picks q, k or v out of a packed projection (torch's in_proj: proj[0], proj[1], ...).
PROJECTION_OPS = SHAPING_OPS | NORM_OPS | {"Mul", "Div", "Add", "Sub", "Neg", "ScatterND", "Gather"}
# Binary elementwise maps that, with one constant operand, keep an Euler chain's x (x * std + mean).
ELEMENTWISE_AFFINE_OPS = frozenset({"Add", "Sub", "Mul", "Div"})
# Views that take part of a constant or regroup it (a packed weight read in parts): folded into weights.
WEIGHT_VIEW_OPS = frozenset({"Split", "Slice", "Gather", "Reshape", "Squeeze", "Unsqueeze"})
# Between a stored weight and a MatMul that reads it when it is no linear: expert picks, batches.
WEIGHT_SELECT_OPS = frozenset({"Gather", "GatherElements", "Slice", "Reshape", "Transpose", "Squeeze", "Unsqueeze",
                               "Expand", "Identity"}) | CAST_OPS
# Between PV and the O projection: the head merge (no repeat).
HEAD_MERGE_OPS = SHAPING_OPS - {"Expand", "Tile"}
# Between an MLP's down projection and its residual Add: bias, gate, cast, reshape.
RESIDUAL_PATH_OPS = frozenset({"Mul", "Div", "Identity", "Reshape", "Transpose", "Add", "Sub"}) | CAST_OPS
# The pieces of x / rms(x) (hand-written RMS norm), for the residual-stream rotation.
RMS_OPS = frozenset({"Pow", "Mul", "ReduceMean", "Add", "Sqrt", "Reciprocal", "Div", "Identity"}) | CAST_OPS
# Along a token axis: a residual stream's channels pass through unchanged.
TOKEN_OPS = frozenset({"Concat", "Slice", "Gather"})
# Reshapes that keep the channel axis last (checked by the residual-rotation planner).
CHANNEL_LAST_RESHAPE_OPS = frozenset({"Unsqueeze", "Squeeze", "Reshape", "Expand"})
