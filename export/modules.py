"""Export-first torch modules for MemVLN's Qwen3-VL graphs, loaded from the checkpoint's safetensors.

These re-implement the architecture of transformers' Qwen3-VL (the ground truth, see
export/validate.py) in the shape the ONNX graphs need, without calling transformers:

    VisionBlock, PatchMerger      one vision block; the (DeepStack) patch mergers
    DecoderLayer, RMSNorm         one text decoder layer (eager or GroupQueryAttention)
    LMHead                        last_hidden_state [B, H] -> logits [B, vocab] (--text-head)

memvln_export.parts assembles them into the graphs a part at a time (streamed export); the
per-resolution tables of the vision tower (bilinear position-embedding taps and weights, 2D
rotary cos/sin) are inputs of the one `vision.onnx`, computed by memvln_edge.vision_tables. The
decoder's M-RoPE is computed in-graph from `position_ids`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from memvln_edge.checkpoint import Checkpoint
from memvln_edge.errors import CheckpointError

VISION_PREFIX = "model.visual."
TEXT_PREFIX = "model.language_model."


def _take(state: dict[str, torch.Tensor], name: str) -> torch.Tensor:
    try:
        return state[name]
    except KeyError:
        raise CheckpointError(
            f"weights: tensor {name!r} is missing; expected a Qwen3-VL checkpoint"
        ) from None


def _linear(state: dict[str, torch.Tensor], prefix: str, bias: bool = True) -> nn.Linear:
    weight = _take(state, prefix + ".weight")
    b = state.get(prefix + ".bias") if bias else None
    if bias and b is None:
        b = torch.zeros(weight.shape[0])
    return _shared_linear(weight, b)


def _shared_linear(weight: torch.Tensor, bias: torch.Tensor | None) -> nn.Linear:
    """A Linear whose parameters share storage with the loaded tensors: exporting a large
    checkpoint must not hold a second copy of its weights."""
    layer = nn.Linear(1, 1, bias=bias is not None, device="meta")
    layer.in_features, layer.out_features = weight.shape[1], weight.shape[0]
    layer.weight = nn.Parameter(weight, requires_grad=False)
    if bias is not None:
        layer.bias = nn.Parameter(bias, requires_grad=False)
    return layer


def _layer_norm(state: dict[str, torch.Tensor], prefix: str, eps: float = 1e-6) -> nn.LayerNorm:
    weight = _take(state, prefix + ".weight")
    norm = nn.LayerNorm(weight.shape[0], eps=eps, device="meta")
    norm.weight = nn.Parameter(weight, requires_grad=False)
    norm.bias = nn.Parameter(_take(state, prefix + ".bias"), requires_grad=False)
    return norm


# --------------------------------------------------------------------------------------- dims


@dataclass(frozen=True)
class TextDims:
    hidden_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    vocab_size: int
    rms_norm_eps: float
    rope_theta: float
    mrope_section: tuple[int, int, int]
    attention_bias: bool

    @staticmethod
    def from_config(config: dict[str, Any]) -> TextDims:
        tc = config["text_config"]
        rope = tc.get("rope_parameters") or {
            "rope_type": "default",
            "rope_theta": tc.get("rope_theta", 5_000_000.0),
            "mrope_section": (tc.get("rope_scaling") or {}).get("mrope_section", [24, 20, 20]),
        }
        if rope.get("rope_type", "default") != "default":
            raise CheckpointError(
                f"config.json: text_config.rope_parameters.rope_type = {rope.get('rope_type')!r}; "
                "expected 'default' (the only M-RoPE variant the exporter implements)"
            )
        heads = tc["num_attention_heads"]
        head_dim = tc.get("head_dim") or tc["hidden_size"] // heads
        section = tuple(rope.get("mrope_section", [24, 20, 20]))
        if len(section) != 3 or sum(section) != head_dim // 2:
            raise CheckpointError(
                f"config.json: mrope_section = {list(section)}; expected three integers summing to head_dim/2 = {head_dim // 2}"
            )
        return TextDims(
            hidden_size=tc["hidden_size"],
            num_layers=tc["num_hidden_layers"],
            num_heads=heads,
            num_kv_heads=tc.get("num_key_value_heads") or heads,
            head_dim=head_dim,
            vocab_size=tc["vocab_size"],
            rms_norm_eps=float(tc.get("rms_norm_eps", 1e-6)),
            rope_theta=float(rope["rope_theta"]),
            mrope_section=section,  # type: ignore[arg-type]
            attention_bias=bool(tc.get("attention_bias", False)),
        )


@dataclass(frozen=True)
class VisionDims:
    hidden_size: int
    depth: int
    num_heads: int
    patch_size: int
    merge_size: int
    temporal_patch_size: int
    in_channels: int
    num_position_embeddings: int
    deepstack_indexes: tuple[int, ...]
    rope_theta: float
    hidden_act: str

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @staticmethod
    def from_config(config: dict[str, Any]) -> VisionDims:
        vc = config["vision_config"]
        act = vc.get("hidden_act", "gelu_pytorch_tanh")
        if act not in _VISION_ACTS:
            raise CheckpointError(
                f"config.json: vision_config.hidden_act = {act!r}; expected one of {sorted(_VISION_ACTS)}"
            )
        return VisionDims(
            hidden_size=vc["hidden_size"],
            depth=vc["depth"],
            num_heads=vc.get("num_heads", 16),
            patch_size=vc["patch_size"],
            merge_size=vc["spatial_merge_size"],
            temporal_patch_size=vc.get("temporal_patch_size", 2),
            in_channels=vc.get("in_channels", 3),
            num_position_embeddings=vc.get("num_position_embeddings", 2304),
            deepstack_indexes=tuple(vc.get("deepstack_visual_indexes", [8, 16, 24])),
            rope_theta=float((vc.get("rope_parameters") or {}).get("rope_theta", 10000.0)),
            hidden_act=act,
        )


_VISION_ACTS = {
    "gelu_pytorch_tanh": lambda: nn.GELU(approximate="tanh"),
    "gelu": lambda: nn.GELU(),
    "silu": lambda: nn.SiLU(),
}


def mrope_axis_index(head_dim: int, section: tuple[int, int, int]) -> torch.Tensor:
    """For each of the head_dim/2 rotary frequencies, which M-RoPE axis (0=t, 1=h, 2=w) drives it:
    interleaved layout, frequency j belongs to h when j % 3 == 1 and j < 3*section[1], to w when
    j % 3 == 2 and j < 3*section[2], else to t (Qwen3-VL's recomposition)."""
    axis = torch.zeros(head_dim // 2, dtype=torch.long)
    for dim, offset in ((1, 1), (2, 2)):
        axis[offset : section[dim] * 3 : 3] = dim
    return axis


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    half = x.shape[-1] // 2
    return torch.cat((-x[..., half:], x[..., :half]), dim=-1)


# ------------------------------------------------------------------------------------- vision


class VisionBlock(nn.Module):
    def __init__(self, state: dict[str, torch.Tensor], prefix: str, dims: VisionDims) -> None:
        super().__init__()
        self.norm1 = _layer_norm(state, prefix + "norm1")
        self.norm2 = _layer_norm(state, prefix + "norm2")
        self.qkv = _linear(state, prefix + "attn.qkv")
        self.proj = _linear(state, prefix + "attn.proj")
        self.fc1 = _linear(state, prefix + "mlp.linear_fc1")
        self.fc2 = _linear(state, prefix + "mlp.linear_fc2")
        self.act = _VISION_ACTS[dims.hidden_act]()
        self.heads = dims.num_heads
        self.scale = dims.head_dim**-0.5

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        f, n, c = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(f, n, 3, self.heads, c // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # [F, heads, N, hd]: per-frame attention
        q = q * cos + rotate_half(q) * sin
        k = k * cos + rotate_half(k) * sin
        attn = torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * self.scale, dim=-1)
        out = torch.matmul(attn, v).transpose(1, 2).reshape(f, n, c)
        x = x + self.proj(out)
        return x + self.fc2(self.act(self.fc1(self.norm2(x))))


class PatchMerger(nn.Module):
    """LayerNorm (before or after the 2x2 shuffle), Linear, exact GELU, Linear."""

    def __init__(
        self, state: dict[str, torch.Tensor], prefix: str, unit: int, postshuffle: bool
    ) -> None:
        super().__init__()
        self.norm = _layer_norm(state, prefix + "norm")
        self.fc1 = _linear(state, prefix + "linear_fc1")
        self.fc2 = _linear(state, prefix + "linear_fc2")
        self.act = nn.GELU()
        self.unit = unit
        self.postshuffle = postshuffle

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f, n, c = x.shape
        if self.postshuffle:
            x = self.norm(x.reshape(f, n // self.unit, c * self.unit))
        else:
            x = self.norm(x).reshape(f, n // self.unit, c * self.unit)
        return self.fc2(self.act(self.fc1(x)))


# ------------------------------------------------------------------------------------ decoder


def causal_bias(attention_mask: torch.Tensor, n: int, p: int) -> torch.Tensor:
    """[B, 1, L, P+L] additive mask: query i (at position P+i) sees keys <= P+i that the
    attention_mask keeps."""
    t = attention_mask.shape[1]
    q_pos = torch.arange(n, device=attention_mask.device) + p
    k_pos = torch.arange(t, device=attention_mask.device)
    allowed = (k_pos[None, :] <= q_pos[:, None])[None, None] & attention_mask[
        :, None, None, :
    ].bool()
    return torch.where(allowed, 0.0, torch.finfo(torch.float32).min)


def attend(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    bias: torch.Tensor,
    kv_heads: int,
    scale: float,
) -> torch.Tensor:
    """Eager grouped-query attention, the one in this file: q [B, heads, Lq, D] over k, v
    [B, kv_heads, T, D] plus the additive ``bias`` [B, 1, Lq or 1, T] (broadcast over heads) ->
    [B, Lq, heads * D]. Query head i reads key/value head i // (heads / kv_heads).

    The queries of one key/value head are grouped into one [rep * Lq, D] matrix and multiplied
    with that head's keys and values as they are, so no [B, heads, T, D] copy of the KV is made
    (an Expand of the whole past per call in ONNX): the same dot products, fewer bytes moved."""
    b, heads, lq, d = q.shape
    t, rep = k.shape[2], heads // kv_heads
    qg = q.reshape(b, kv_heads, rep * lq, d)
    scores = torch.matmul(qg, k.transpose(-1, -2)).reshape(b, kv_heads, rep, lq, t)
    scores = scores * scale + bias[:, :, None]
    probs = torch.softmax(scores, dim=-1).reshape(b, kv_heads, rep * lq, t)
    out = torch.matmul(probs, v).reshape(b, heads, lq, d)
    return out.transpose(1, 2).reshape(b, lq, -1)


def gqa(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    past_key: torch.Tensor,
    past_value: torch.Tensor,
    attention_mask: torch.Tensor,
    num_heads: int,
    kv_num_heads: int,
    scale: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Causal grouped-query attention with a KV cache in com.microsoft.GroupQueryAttention's
    layout: query [B, L, N*D], key/value [B, L, kvN*D], past [B, kvN, P, D] -> output
    [B, L, N*D], present [B, kvN, P+L, D].

    Under torch.onnx.export this is one GroupQueryAttention node (do_rotary=0: M-RoPE is applied
    before), with seqlens_k = ReduceSum(attention_mask, 1) - 1 and total_sequence_length =
    attention_mask.shape[1], both int32: with an all-ones mask the new tokens sit at P..P+L-1 and
    attend causally to the P past ones. GQA reads seqlens_k as right padding, so a B > 1 batch
    with left padding (or holes) in attention_mask is not what the eager path computes.
    Outside export it is ``attend`` with the causal bias."""
    b, n, _ = query.shape
    kv, p, d = past_key.shape[1], past_key.shape[2], past_key.shape[3]
    if torch.onnx.is_in_onnx_export():
        seqlens_k = (attention_mask.sum(1) - 1).to(torch.int32)
        total = torch.ones_like(attention_mask[0]).sum().to(torch.int32)
        out, present_k, present_v = torch.onnx.ops.symbolic_multi_out(
            "com.microsoft::GroupQueryAttention",
            (query, key, value, past_key, past_value, seqlens_k, total),
            {"num_heads": num_heads, "kv_num_heads": kv_num_heads, "scale": scale},
            dtypes=(query.dtype, past_key.dtype, past_value.dtype),
            shapes=(query.shape, (b, kv, p + n, d), (b, kv, p + n, d)),
            version=1,
        )
        return out, present_k, present_v
    q = query.reshape(b, n, num_heads, d).transpose(1, 2)
    k = torch.cat([past_key, key.reshape(b, n, kv_num_heads, d).transpose(1, 2)], dim=2)
    v = torch.cat([past_value, value.reshape(b, n, kv_num_heads, d).transpose(1, 2)], dim=2)
    return attend(q, k, v, causal_bias(attention_mask, n, p), kv_num_heads, scale), k, v


class RMSNorm(nn.Module):
    """RMSNorm over the last axis; ``fused``: one SimplifiedLayerNormalization node in ONNX."""

    def __init__(self, weight: torch.Tensor, eps: float, fused: bool = False) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight, requires_grad=False)
        self.eps = eps
        self.fused = fused

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused and torch.onnx.is_in_onnx_export():
            # One onnxruntime SimplifiedLayerNormalization node (RMSNorm over the last axis,
            # statistics in fp32; onnxruntime registers it in the ONNX domain) instead of the
            # six elementwise ops below.
            return torch.onnx.ops.symbolic(
                "SimplifiedLayerNormalization",
                (x, self.weight),
                {"axis": -1, "epsilon": float(self.eps), "stash_type": 1},
                dtype=x.dtype,
                shape=x.shape,
            )
        variance = x.pow(2).mean(-1, keepdim=True)
        return self.weight * (x * torch.rsqrt(variance + self.eps))


# A layer's attention: (q [B, Lq, heads, D] and k [B, L, kv_heads, D], both normed; v
# [B, L, kv_heads * D]; cos, sin [B, 1, L, D]; mask; past K/V [B, kv_heads, P, D]) ->
# (out [B, Lq, heads * D], present K/V [B, kv_heads, P + L, D]). M-RoPE is applied inside, in
# the layout each implementation computes in.


class EagerAttention:
    """MatMul/Softmax ops in [B, heads, L, D] layout (``attend``). ``mask`` is the prologue's
    additive causal bias [B, 1, L, P+L]; with ``last_only`` (one query, the last position: its
    causal window is every key, so only padding applies) it is the [B, P+L] attention mask."""

    def __init__(self, dims: TextDims, last_only: bool = False) -> None:
        self.kv_heads, self.head_dim = dims.num_kv_heads, dims.head_dim
        self.scale = dims.head_dim**-0.5
        self.last_only = last_only

    def __call__(self, q, k, v, cos, sin, mask, past_k, past_v):
        b, n = k.shape[0], k.shape[1]
        q, k = q.transpose(1, 2), k.transpose(1, 2)
        v = v.reshape(b, n, self.kv_heads, self.head_dim).transpose(1, 2)
        q_cos, q_sin = (cos[:, :, -1:], sin[:, :, -1:]) if self.last_only else (cos, sin)
        q = q * q_cos + rotate_half(q) * q_sin
        k = torch.cat([past_k, k * cos + rotate_half(k) * sin], dim=2)
        v = torch.cat([past_v, v], dim=2)
        if self.last_only:
            mask = torch.where(mask[:, None, None, :] > 0, 0.0, torch.finfo(q.dtype).min)
            mask = mask.to(q.dtype)
        return attend(q, k, v, mask, self.kv_heads, self.scale), k, v


class FusedAttention:
    """One ``gqa`` call (com.microsoft.GroupQueryAttention in ONNX) in [B, L, heads, D] layout,
    the one GQA takes; ``mask`` is the [B, P+L] attention mask. GQA takes as many queries as new
    keys: a last-position-only layer (DecoderLayer) gives it every position's query and keeps
    the last output."""

    def __init__(self, dims: TextDims, last_only: bool = False) -> None:
        self.heads, self.kv_heads = dims.num_heads, dims.num_kv_heads
        self.scale = dims.head_dim**-0.5

    def __call__(self, q, k, v, cos, sin, mask, past_k, past_v):
        b, n = k.shape[0], k.shape[1]
        cos, sin = cos.transpose(1, 2), sin.transpose(1, 2)  # [B, L, 1, hd]
        q = q * cos + rotate_half(q) * sin
        k = k * cos + rotate_half(k) * sin
        return gqa(
            q.reshape(b, n, -1), k.reshape(b, n, -1), v.reshape(b, n, -1), past_k, past_v, mask,
            self.heads, self.kv_heads, self.scale,
        )  # fmt: skip


class InPlaceAttention:
    """The last layer's one query (``last_only``) over a past read where the runtime keeps it,
    returning only the new tokens' KV: the past may be a longer buffer [B, kv_heads, C, D] whose
    first P = attention_mask width - L positions are valid (the runtime's KVArena buffer, bound
    as it is: no contiguous copy of it, no Concat of it into a present). The one query's scores
    over the past and over the new keys are computed apart and softmaxed together, so the
    arithmetic is EagerAttention's: the same dot products, positions >= P masked out. The
    buffer's unused positions must hold finite values (the arena's zeros or earlier KV).
    ``present`` is [B, kv_heads, L, D], the L new tokens' KV; the caller appends it."""

    def __init__(self, dims: TextDims, last_only: bool = True) -> None:
        if not last_only:
            raise ValueError("in-place attention is for the last layer's one query only")
        self.kv_heads, self.head_dim = dims.num_kv_heads, dims.head_dim
        self.scale = dims.head_dim**-0.5

    def __call__(self, q, k, v, cos, sin, mask, past_k, past_v):
        b, n = k.shape[0], k.shape[1]
        q, k = q.transpose(1, 2), k.transpose(1, 2)
        v = v.reshape(b, n, self.kv_heads, self.head_dim).transpose(1, 2)
        q = q * cos[:, :, -1:] + rotate_half(q) * sin[:, :, -1:]
        k = k * cos + rotate_half(k) * sin
        heads, d = q.shape[1], q.shape[3]
        rep, c = heads // self.kv_heads, past_k.shape[2]
        p = mask.shape[1] - n  # valid past positions (the rest of the buffer is masked out)
        keep = mask > 0
        keep = torch.cat([nn.functional.pad(keep[:, :p], (0, c - p), value=False), keep[:, p:]], 1)
        qg = q.reshape(b, self.kv_heads, rep, d)
        scores = torch.cat(
            [torch.matmul(qg, past_k.transpose(-1, -2)), torch.matmul(qg, k.transpose(-1, -2))], -1
        )
        scores = torch.where(keep[:, None, None, :], scores * self.scale, torch.finfo(q.dtype).min)
        probs = torch.softmax(scores, dim=-1)
        out = torch.matmul(probs[..., :c], past_v) + torch.matmul(probs[..., c:], v)
        return out.reshape(b, 1, heads * d), k, v


ATTENTION = {"eager": EagerAttention, "fused": FusedAttention, "in-place": InPlaceAttention}
ATTENTION_KINDS = ("eager", "fused")  # every layer's (--attention)
LAST_ATTENTION_KINDS = tuple(ATTENTION)  # the last layer's (--last-layer-attention)


class DecoderLayer(nn.Module):
    """One text decoder layer: h, cos, sin, mask, past K/V -> h, present K/V.

    Chosen here, once: ``attention`` (ATTENTION: "eager" or "fused"), ``last_only`` (the last
    layer: K/V, the present, for every new token, but o_proj and the MLP for the last position
    only, the one the action head reads; eager attention also computes only that position's
    query and attention row, fused attention computes every position's and keeps the last, so
    that the layer's KV stays in GroupQueryAttention's shared buffer like the others') and
    ``fused_norms`` (each RMSNorm one SimplifiedLayerNormalization node).
    """

    def __init__(
        self,
        state: dict[str, torch.Tensor],
        prefix: str,
        dims: TextDims,
        attention: str = "eager",
        last_only: bool = False,
        fused_norms: bool = False,
    ) -> None:
        super().__init__()
        eps, bias = dims.rms_norm_eps, dims.attention_bias

        def norm(name: str) -> RMSNorm:
            return RMSNorm(_take(state, prefix + name), eps, fused_norms)

        self.input_norm = norm("input_layernorm.weight")
        self.post_norm = norm("post_attention_layernorm.weight")
        a = prefix + "self_attn."
        self.q_proj = _linear(state, a + "q_proj", bias)
        self.k_proj = _linear(state, a + "k_proj", bias)
        self.v_proj = _linear(state, a + "v_proj", bias)
        self.o_proj = _linear(state, a + "o_proj", bias)
        self.q_norm = norm("self_attn.q_norm.weight")
        self.k_norm = norm("self_attn.k_norm.weight")
        m = prefix + "mlp."
        self.gate_proj = _linear(state, m + "gate_proj", False)
        self.up_proj = _linear(state, m + "up_proj", False)
        self.down_proj = _linear(state, m + "down_proj", False)
        self.heads, self.kv_heads, self.head_dim = dims.num_heads, dims.num_kv_heads, dims.head_dim
        self.one_query = last_only and attention in ("eager", "in-place")
        self.attention = ATTENTION[attention](dims, self.one_query)
        self.last_only = last_only

    def forward(self, h, cos, sin, mask, past_k, past_v):
        b, n, _ = h.shape
        x = self.input_norm(h)
        xq = x[:, -1:] if self.one_query else x
        q = self.q_norm(self.q_proj(xq).reshape(b, xq.shape[1], self.heads, self.head_dim))
        k = self.k_norm(self.k_proj(x).reshape(b, n, self.kv_heads, self.head_dim))
        out, k, v = self.attention(q, k, self.v_proj(x), cos, sin, mask, past_k, past_v)
        if self.last_only and not self.one_query:
            out = out[:, -1:]
        residual = h[:, -1:] if self.last_only else h
        return self.mlp(residual + self.o_proj(out)), k, v

    def mlp(self, h: torch.Tensor) -> torch.Tensor:
        x = self.post_norm(h)
        return h + self.down_proj(nn.functional.silu(self.gate_proj(x)) * self.up_proj(x))


class LMHead(nn.Module):
    """The full-vocabulary head (lm_head.weight, or the tied embedding)."""

    def __init__(self, weight: torch.Tensor) -> None:
        super().__init__()
        self.proj = _shared_linear(weight, None)

    def forward(self, last_hidden_state: torch.Tensor) -> torch.Tensor:
        # Through a rank-3 activation so the export is a MatMul (which the int8/int4 passes
        # quantise), not a Gemm.
        return self.proj(last_hidden_state[:, None])[:, 0]


def checkpoint_dims(ckpt: Checkpoint) -> tuple[TextDims, VisionDims]:
    return TextDims.from_config(ckpt.config), VisionDims.from_config(ckpt.config)
