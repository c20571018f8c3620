"""Which kinds of onnxscript's ORT fusions run: `only_fusion_kinds(kinds)`.

`optimize_for_ort` applies every fusion of `fuse_xformers` in a fixed order. qvla groups them by the
kernel they emit (FUSION_FUNCTIONS) so that one kind can be left out where its kernel is slower than the
ops it replaces (QuantConfig.fusions says which run; passes/fuse_ort_kernels.py applies them):

    norm       SimplifiedLayerNormalization, Skip(Simplified)LayerNormalization
    gelu       Gelu, FastGelu, BiasGelu (com.microsoft)
    rotary     RotaryEmbedding and its cos/sin cache
    attention  the SDPA pattern and what becomes of it: MultiHeadAttention, Attention,
               GroupQueryAttention (with packed QKV)
    sdpa-as-mha  an SDPA no attention pattern took, as MultiHeadAttention between Transposes and
               Reshapes to and from its (B, S, N*H) layout (onnxscript's `replace_sdpa_by_mha`)

For the duration of the block the fusion functions of the kinds left out are replaced in
onnxscript's driver module by ones that fuse nothing (count 0), so the others run in upstream's
order, unchanged. The SDPA fusion belongs to `attention`: alone (no MHA pattern and no
`sdpa-as-mha`) it is only an intermediate function that the driver's final inlining undoes, the
unfused attention again. `auto` (QuantConfig.fusions) is every kind but `sdpa-as-mha`, the one kind
measured slower than the ops it replaces (docs/design-notes.md, *Fusion kinds*). The rules every kind
shares (Gemm -> MatMul + Add, FusedMatMul, Softmax upcasts) always run: ORT's own optimizer applies
them at load anyway.
An onnxscript whose driver lacks one of these names is refused (RuntimeError naming it) rather
than fused in an unknown way.
"""

from __future__ import annotations

import contextlib
from collections.abc import Collection, Iterator

from qvla_compiler.core.config import FUSION_KINDS

FUSION_FUNCTIONS: dict[str, tuple[str, ...]] = {  # kind -> onnxscript's fusion functions of that kind
    "norm": ("fuse_rms_normalization", "fuse_skip_layer_normalization", "fuse_skip_rms_normalization"),
    "gelu": ("fuse_erfgelu", "fuse_gelu", "fuse_bias_gelu"),
    "rotary": ("fuse_rotary_embedding", "fuse_cos_sin_cache", "fuse_partial_rotary_embedding"),
    "attention": ("fuse_sdpa", "fuse_gqa", "fuse_qkv_gqa", "fuse_mha1", "fuse_mha2", "fuse_mha_scale",
                  "fuse_mha_bias", "fuse_attention"),
    "sdpa-as-mha": ("replace_sdpa_by_mha",),
}
assert tuple(FUSION_FUNCTIONS) == FUSION_KINDS


def _fuses_nothing(model, **_kwargs) -> int:
    return 0


@contextlib.contextmanager
def only_fusion_kinds(kinds: Collection[str]) -> Iterator[None]:
    """Inside the block, `optimize_for_ort` applies only the fusions of `kinds` (of FUSION_KINDS)."""
    unknown = set(kinds) - set(FUSION_KINDS)
    if unknown:
        raise ValueError(f"unknown fusion kind(s) {', '.join(sorted(unknown))}; known: {', '.join(FUSION_KINDS)}")
    from onnxscript.rewriter.ort_fusions import _core  # late: a private module of onnxscript 0.7

    left_out = [name for kind, names in FUSION_FUNCTIONS.items() if kind not in kinds for name in names]
    missing = [name for names in FUSION_FUNCTIONS.values() for name in names if not hasattr(_core, name)]
    if missing:
        raise RuntimeError(f"onnxscript's fusion driver has no {', '.join(missing)}: qvla's fusion kinds need "
                           "the onnxscript version pyproject.toml pins")
    saved = {name: getattr(_core, name) for name in left_out}
    try:
        for name in left_out:
            setattr(_core, name, _fuses_nothing)
        yield
    finally:
        for name, function in saved.items():
            setattr(_core, name, function)
