"""The bundled VLA policy: a small GR00T-N1.5-shaped vision-language-action model.

Pieces (module-name prefixes in brackets, which the compiler's name override can use):
- vision encoder [vision.*]: 8x8 patch embedding (Conv) of the 64x64 front image -> 64 tokens,
  learned 2-D positions, pre-LayerNorm transformer layers (GELU MLP), projected to the LLM width.
- language backbone [llm.*]: Llama-style transformer (RMSNorm, SwiGLU MLP, separate q/k/v/o
  projections without bias) over [vision tokens | instruction word tokens | state token], with a
  key-padding mask on pad words (additive -1e9 before the Softmax). Output: RMSNorm'd features C.
- action head [dit.*]: a DiT over H action tokens. Block i is cross-attention (queries from the
  action tokens, keys/values from C) when i is even and self-attention when i is odd; each block is
      h = h + Attn(AdaLN(h, t)),   h = h + MLP(LN(h)),   MLP = fc2(GELU(fc1(.)))
  with AdaLN(h, t) = LN(h) * (1 + scale(t)) + shift(t) and attention written out as
  MatMul -> Softmax -> MatMul so the exported graph shows it.

Flow matching (GR00T convention): with a ~ data (normalised action chunk), e ~ N(0, I) and
t in [0, 1], x_t = (1 - t) e + t a and the target velocity is v = a - e. Sampling integrates
dx/dt = v(x, t) from t = 0 (x = noise) to t = 1 with N Euler steps x <- x + v(x, k/N) / N.

Normalisation: state and actions are standardised with the demonstrations' mean/std, which are
buffers of the module, so ``sample`` takes raw observations and returns env-unit actions.
"""

from __future__ import annotations

import functools

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from qvla_compiler.core.atomic import atomic_path
from qvla_compiler.runtime.contract import CHUNK, MAX_TOKENS, USE_WRIST
from qvla_compiler.runtime.tokenizer import Tokenizer, default_tokenizer


@dataclass
class VLAConfig:
    """Sizes of the policy. Defaults are the bundled model's."""

    vocab_size: int = 64
    # The policy's own words (runtime/tokenizer.py), for instructions beyond runtime/vocab.txt's;
    # () = vocab.txt (the bundled policy). Exported into the ONNX model's metadata.
    vocab: tuple[str, ...] = ()
    max_tokens: int = MAX_TOKENS  # the I/O contract's defaults (runtime/contract.py)
    state_dim: int = 8
    action_dim: int = 4
    horizon: int = CHUNK
    image_size: int = 64
    patch_size: int = 8
    use_wrist: bool = USE_WRIST
    vision_dim: int = 128
    vision_layers: int = 2
    vision_heads: int = 4
    vision_mlp: int = 512
    # >0: a small convolutional stem of this many channels (3x3 conv, 3x3 stride-2 conv, GELU)
    # before the patch embedding, which then patchifies the half-resolution map with
    # patch_size/2. Same 64 tokens; a stronger bias for locating small objects (the bundled policy
    # uses it). 0: plain ViT.
    vision_stem: int = 32
    llm_dim: int = 256
    llm_layers: int = 4
    llm_heads: int = 4
    llm_mlp: int = 512
    dit_dim: int = 256
    dit_blocks: int = 4
    dit_heads: int = 4
    dit_mlp: int = 768
    num_steps: int = 4
    # State entries the policy does not see (multiplied by 0 after normalisation): the gripper
    # velocity (3, 4, 5) is the previous action in disguise, and a behaviour-cloned policy that
    # sees it learns to repeat its last motion instead of looking at the image (copycat problem).
    drop_state_dims: tuple[int, ...] = (3, 4, 5)

    def __post_init__(self):
        self.drop_state_dims = tuple(int(i) for i in self.drop_state_dims)
        self.vocab = tuple(str(w) for w in self.vocab)
        if self.vocab and len(self.vocab) != self.vocab_size:
            raise ValueError(f"vocab has {len(self.vocab)} words but vocab_size is {self.vocab_size}")
        if any(not 0 <= i < self.state_dim for i in self.drop_state_dims):
            raise ValueError(f"drop_state_dims {self.drop_state_dims} out of range for state_dim {self.state_dim}")
        if self.vision_stem and self.patch_size % 2:
            raise ValueError(f"vision_stem needs an even patch_size, got {self.patch_size}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        for dim, heads, name in ((self.vision_dim, self.vision_heads, "vision"),
                                 (self.llm_dim, self.llm_heads, "llm"),
                                 (self.dit_dim, self.dit_heads, "dit")):
            if dim % heads:
                raise ValueError(f"{name} width {dim} is not divisible by its {heads} heads")
        if self.num_steps < 1 or self.horizon < 1:
            raise ValueError("num_steps and horizon must be >= 1")

    @functools.cached_property
    def tokenizer(self):
        """Built once per config: TorchPolicy asks for it on every chunk."""
        return Tokenizer(list(self.vocab)) if self.vocab else default_tokenizer()

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def prefix_len(self) -> int:
        """Backbone sequence length: image patches (x2 with the wrist view), words, state."""
        views = 2 if self.use_wrist else 1
        return views * self.num_patches + self.max_tokens + 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "VLAConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int,
              bias: torch.Tensor | None = None) -> torch.Tensor:
    """softmax(Q K^T / sqrt(d) + bias) V over (B, L, D) tensors split into ``heads`` heads.

    With autograd on (training) the same math runs through PyTorch's fused SDPA kernel, which saves
    the explicit path's intermediate copies; export and inference keep the explicit
    MatMul/Softmax/MatMul, the pattern the compiler's passes match."""
    b, lq, d = q.shape
    lk = k.shape[1]
    hd = d // heads
    q = q.reshape(b, lq, heads, hd).transpose(1, 2)
    k = k.reshape(b, lk, heads, hd).transpose(1, 2)
    v = v.reshape(b, lk, heads, hd).transpose(1, 2)
    if torch.is_grad_enabled():
        out = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return out.transpose(1, 2).reshape(b, lq, d)
    logits = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(hd))
    if bias is not None:
        logits = logits + bias
    probs = torch.softmax(logits, dim=-1)
    out = torch.matmul(probs, v)
    return out.transpose(1, 2).reshape(b, lq, d)


class Attention(nn.Module):
    """Multi-head attention with separate q/k/v/o projections; kv_dim != dim for cross-attention."""

    def __init__(self, dim: int, heads: int, kv_dim: int | None = None, bias: bool = True):
        super().__init__()
        kv_dim = dim if kv_dim is None else kv_dim
        self.heads = heads
        self.q_proj = nn.Linear(dim, dim, bias=bias)
        self.k_proj = nn.Linear(kv_dim, dim, bias=bias)
        self.v_proj = nn.Linear(kv_dim, dim, bias=bias)
        self.o_proj = nn.Linear(dim, dim, bias=bias)

    def forward(self, x, context=None, bias=None):
        context = x if context is None else context
        k, v = self.k_proj(context), self.v_proj(context)
        if k.shape[0] != x.shape[0]:
            # training: several (t, noise) draws per context (x's batch is a multiple of the
            # context's), so K/V are projected once per context and repeated
            if x.shape[0] % k.shape[0]:
                raise ValueError(f"query batch {x.shape[0]} is not a multiple of the context batch {k.shape[0]}")
            r = x.shape[0] // k.shape[0]
            k, v = k.repeat_interleave(r, 0), v.repeat_interleave(r, 0)
        return self.o_proj(attention(self.q_proj(x), k, v, self.heads, bias))


class RMSNorm(nn.Module):
    """x / sqrt(mean(x^2) + eps) * weight, written out (no fused op in the export)."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class GeluMLP(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.gate_proj = nn.Linear(dim, hidden, bias=False)
        self.up_proj = nn.Linear(dim, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, dim, bias=False)

    def forward(self, x):
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class VisionLayer(nn.Module):
    def __init__(self, dim: int, heads: int, mlp: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = GeluMLP(dim, mlp)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class VisionEncoder(nn.Module):
    """Patch-embedding ViT: (B, 3, S, S) in [0, 1] -> (B, (S/P)^2, out_dim)."""

    def __init__(self, cfg: VLAConfig):
        super().__init__()
        d = cfg.vision_dim
        if cfg.vision_stem:
            c = cfg.vision_stem
            self.stem = nn.Sequential(nn.Conv2d(3, c, 3, padding=1), nn.GELU(),
                                      nn.Conv2d(c, c, 3, stride=2, padding=1), nn.GELU())
            self.patch_embed = nn.Conv2d(c, d, kernel_size=cfg.patch_size // 2, stride=cfg.patch_size // 2)
        else:
            self.stem = nn.Identity()
            self.patch_embed = nn.Conv2d(3, d, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.pos_embed = nn.Parameter(torch.randn(1, cfg.num_patches, d) * 0.02)
        self.layers = nn.ModuleList(VisionLayer(d, cfg.vision_heads, cfg.vision_mlp)
                                    for _ in range(cfg.vision_layers))
        self.norm = nn.LayerNorm(d)
        self.proj = nn.Linear(d, cfg.llm_dim)

    def forward(self, image):
        x = self.patch_embed(self.stem(image * 2.0 - 1.0)).flatten(2).transpose(1, 2) + self.pos_embed
        for layer in self.layers:
            x = layer(x)
        return self.proj(self.norm(x))


class LLMLayer(nn.Module):
    def __init__(self, dim: int, heads: int, mlp: int):
        super().__init__()
        self.input_norm = RMSNorm(dim)
        self.attn = Attention(dim, heads, bias=False)
        self.post_attention_norm = RMSNorm(dim)
        self.mlp = SwiGLU(dim, mlp)

    def forward(self, x, bias):
        x = x + self.attn(self.input_norm(x), bias=bias)
        return x + self.mlp(self.post_attention_norm(x))


class LanguageBackbone(nn.Module):
    """Transformer over [vision tokens | word tokens | state token] -> features (B, L, llm_dim)."""

    def __init__(self, cfg: VLAConfig):
        super().__init__()
        d = cfg.llm_dim
        self.embed_tokens = nn.Embedding(cfg.vocab_size, d)
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.pos_embed = nn.Parameter(torch.randn(1, cfg.prefix_len, d) * 0.02)
        self.layers = nn.ModuleList(LLMLayer(d, cfg.llm_heads, cfg.llm_mlp) for _ in range(cfg.llm_layers))
        self.norm = RMSNorm(d)

    def forward(self, vision_tokens, tokens, state_n):
        words = self.embed_tokens(tokens)
        state_tok = self.state_proj(state_n).unsqueeze(1)
        x = torch.cat([vision_tokens, words, state_tok], dim=1) + self.pos_embed
        # Pad words (id 0) are masked out as keys; vision and state keys are always visible.
        pad = torch.where(tokens == 0, -1e9, 0.0).to(x.dtype)
        n_vis = vision_tokens.shape[1]
        bias = F.pad(pad, (n_vis, 1)).unsqueeze(1).unsqueeze(1)  # (B, 1, 1, L)
        for layer in self.layers:
            x = layer(x, bias)
        return self.norm(x)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of flow time t in [0, 1] (scaled by 1000 as in diffusion codebases)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = (t.float() * 1000.0)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class AdaLayerNorm(nn.Module):
    """LN(x) * (1 + scale(t)) + shift(t); the time embedding is (B or 1, dim)."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.linear = nn.Linear(dim, 2 * dim)

    def forward(self, x, temb):
        scale, shift = self.linear(F.silu(temb)).unsqueeze(1).chunk(2, dim=-1)
        return self.norm(x) * (1.0 + scale) + shift


class DiTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp: int, context_dim: int, cross: bool):
        super().__init__()
        self.cross = cross
        self.norm1 = AdaLayerNorm(dim)
        self.attn = Attention(dim, heads, kv_dim=context_dim if cross else dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = GeluMLP(dim, mlp)

    def forward(self, h, temb, context):
        x = self.norm1(h, temb)
        h = h + self.attn(x, context=context if self.cross else None)
        return h + self.mlp(self.norm2(h))


class ActionDiT(nn.Module):
    """Velocity field v(x_t, t | C) over a chunk of H normalised actions."""

    def __init__(self, cfg: VLAConfig):
        super().__init__()
        d = cfg.dit_dim
        self.dim = d
        self.action_in = nn.Linear(cfg.action_dim, d)
        self.pos_embed = nn.Parameter(torch.randn(1, cfg.horizon, d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(
            DiTBlock(d, cfg.dit_heads, cfg.dit_mlp, cfg.llm_dim, cross=(i % 2 == 0))
            for i in range(cfg.dit_blocks))
        self.norm_out = AdaLayerNorm(d)
        self.action_out = nn.Linear(d, cfg.action_dim)
        nn.init.zeros_(self.action_out.weight)
        nn.init.zeros_(self.action_out.bias)

    def forward(self, x, t, context):
        temb = self.time_mlp(timestep_embedding(t, self.dim))
        h = self.action_in(x) + self.pos_embed
        for block in self.blocks:
            h = block(h, temb, context)
        return self.action_out(self.norm_out(h, temb))


class VLA(nn.Module):
    def __init__(self, cfg: VLAConfig):
        super().__init__()
        self.cfg = cfg
        self.vision = VisionEncoder(cfg)
        self.llm = LanguageBackbone(cfg)
        self.dit = ActionDiT(cfg)
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))
        keep = torch.ones(cfg.state_dim)
        keep[list(cfg.drop_state_dims)] = 0.0
        self.register_buffer("state_keep", keep)

    def set_normalization(self, state_mean, state_std, action_mean, action_std) -> None:
        for name, value in (("state_mean", state_mean), ("state_std", state_std),
                            ("action_mean", action_mean), ("action_std", action_std)):
            getattr(self, name).copy_(torch.as_tensor(value, dtype=torch.float32))

    def encode(self, image, tokens, state, wrist=None):
        """Backbone features C (B, L, llm_dim) from raw observations."""
        vis = self.vision(image)
        if self.cfg.use_wrist:
            vis = torch.cat([vis, self.vision(wrist)], dim=1)
        state_n = (state - self.state_mean) / self.state_std * self.state_keep
        return self.llm(vis, tokens, state_n)

    def velocity(self, x, t, context):
        return self.dit(x, t, context)

    def normalize_actions(self, actions):
        return (actions - self.action_mean) / self.action_std

    def sample(self, image, tokens, state, noise, steps: int | None = None, wrist=None):
        """Action chunk (B, H, action_dim) in env units by ``steps`` Euler steps from ``noise``."""
        steps = self.cfg.num_steps if steps is None else steps
        context = self.encode(image, tokens, state, wrist)
        x = noise
        dt = 1.0 / steps
        for k in range(steps):
            t = torch.full((1,), k * dt, dtype=x.dtype, device=x.device)
            x = x + dt * self.velocity(x, t, context)
        actions = x * self.action_std + self.action_mean
        return actions.clamp(-1.0, 1.0)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


class ExportPolicy(nn.Module):
    """ONNX entry point: (image, tokens, state[, wrist], noise) -> actions, ``steps`` unrolled."""

    def __init__(self, model: VLA, steps: int):
        super().__init__()
        self.model = model
        self.steps = steps

    def forward(self, image, tokens, state, noise, wrist=None):
        return self.model.sample(image, tokens, state, noise, steps=self.steps, wrist=wrist)


def save_checkpoint(path, model: VLA, **extra) -> None:
    """fp32 state dict + config dict (+ extra metadata), written via a temp file + rename."""
    with atomic_path(path, suffix=".pt") as tmp:
        torch.save({"config": model.cfg.to_dict(), "state_dict": model.state_dict(), **extra}, tmp)


def load_checkpoint(path, map_location="cpu") -> VLA:
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(ckpt, dict) or "config" not in ckpt or "state_dict" not in ckpt:
        raise ValueError(f"{path}: not a qvla checkpoint (expected a dict with 'config' and 'state_dict')")
    model = VLA(VLAConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["state_dict"])
    return model.eval()
