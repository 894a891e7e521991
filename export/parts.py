"""The streamed export: each graph traced a part at a time from lazily read weights.

    decoder.onnx = prologue (M-RoPE cos/sin, mask, DeepStack gathers)
                   -> layers.0 -> ... -> layers.{N-1}   (one traced + quantised part each)
                   -> epilogue (final norm, the ten action rows of lm_head)
    vision.onnx  = patch embedding -> blocks.0 .. blocks.{D-1} (DeepStack mergers inside the
                   blocks that feed them) -> merger, stacked DeepStack features; the per-resolution
                   tables (bilinear position taps, 2D rotary cos/sin) are graph inputs
                   (memvln_edge.vision_tables), so one graph serves every tier resolution
    lm_head.onnx = the full vocabulary head (text actions; optional)

`LazyState` reads a tensor from its shard (plain reads at the header's offsets, no mmap that
would count the whole checkpoint as resident) when a module takes it, as float32; a part's module
and its trace are dropped before the next part is built. The precision pass (memvln_export.
quantize) runs on each part; memvln_export.stitch joins them. The modules are export/modules.py's
own (VisionBlock, PatchMerger, DecoderLayer, RMSNorm), so the graphs compute what the whole-model
trace computed.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from memvln_edge import bundle as B
from memvln_edge.checkpoint import Checkpoint, TensorInfo
from memvln_edge.errors import CheckpointError
from memvln_edge.vision_tables import VisionPositions
from memvln_export import modules as M
from memvln_export import trace
from memvln_export.smooth import SmoothedLayer
from memvln_export.stitch import DataFile, Part, stack_nodes, stitch

_TORCH_DTYPES = {"BF16": torch.bfloat16, "F16": torch.float16, "F32": torch.float32}


class LazyState(Mapping[str, torch.Tensor]):
    """Checkpoint tensors by name, each read from disk when asked for, as float32."""

    def __init__(self, tensors: Mapping[str, TensorInfo]) -> None:
        self._tensors = tensors

    def info(self, name: str) -> TensorInfo:
        try:
            return self._tensors[name]
        except KeyError:
            raise CheckpointError(
                f"weights: tensor {name!r} is missing; expected a Qwen3-VL checkpoint"
            ) from None

    def _read(self, info: TensorInfo, start: int, nbytes: int, shape: tuple[int, ...]):
        if info.dtype not in _TORCH_DTYPES:
            raise CheckpointError(
                f"{info.shard.name}: dtype {info.dtype}; expected BF16, F16 or F32 weights"
            )
        buf = bytearray(nbytes)
        with open(info.shard, "rb") as f:
            f.seek(start)
            if f.readinto(buf) != nbytes:
                raise CheckpointError(f"{info.shard.name}: truncated; expected a complete shard")
        if not nbytes:
            return torch.zeros(shape)
        return torch.frombuffer(buf, dtype=_TORCH_DTYPES[info.dtype]).reshape(shape).float()

    def __getitem__(self, name: str) -> torch.Tensor:
        info = self.info(name)
        return self._read(info, info.start, info.nbytes, info.shape)

    def rows(self, name: str, start: int, stop: int) -> torch.Tensor:
        """Rows start..stop-1 of a matrix, reading only their bytes."""
        info = self.info(name)
        row = info.nbytes // info.shape[0]
        return self._read(info, info.start + start * row, (stop - start) * row,
                          (stop - start, *info.shape[1:]))  # fmt: skip

    def __contains__(self, name: object) -> bool:
        return name in self._tensors

    def __iter__(self) -> Iterator[str]:
        return iter(self._tensors)

    def __len__(self) -> int:
        return len(self._tensors)


def head_name(tied: bool) -> str:
    """The head's tensor: the text embedding when the checkpoint ties them (the contract's
    tie_word_embeddings, as transformers decides: a tied checkpoint's saved lm_head is unused)."""
    return M.TEXT_PREFIX + "embed_tokens.weight" if tied else "lm_head.weight"


def action_rows(state: LazyState, plan: PartsPlan) -> torch.Tensor:
    name = head_name(plan.tied)
    return torch.cat([state.rows(name, i, i + 1) for i in plan.action_ids])


# ------------------------------------------------------------------------------- part modules


class DecoderPrologue(nn.Module):
    """Graph inputs -> M-RoPE cos/sin, the attention mask or bias, and each DeepStack level's
    [B, L, H] addend: what every layer shares."""

    def __init__(self, dims: M.TextDims, num_deepstack: int, attention: str) -> None:
        super().__init__()
        inv_freq = 1.0 / (
            dims.rope_theta
            ** (torch.arange(0, dims.head_dim, 2, dtype=torch.float) / dims.head_dim)
        )
        self.register_buffer("inv_freq", inv_freq)
        self.register_buffer("mrope_axis", M.mrope_axis_index(dims.head_dim, dims.mrope_section))
        self.num_deepstack = num_deepstack
        self.hidden = dims.hidden_size
        self.eager = attention == "eager"

    def rotary(self, position_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pos = position_ids.float()[self.mrope_axis]  # [hd/2, B, L]: each frequency's axis
        freqs = pos.permute(1, 2, 0) * self.inv_freq
        emb = torch.cat([freqs, freqs], dim=-1)[:, None]  # [B, 1, L, hd]
        return emb.cos(), emb.sin()

    def forward(self, inputs_embeds, position_ids, attention_mask, visual_mask, deepstack_embeds):
        b, n, _ = inputs_embeds.shape
        cos, sin = self.rotary(position_ids)
        outs = [cos, sin]
        if self.eager:
            outs.append(M.causal_bias(attention_mask, n, attention_mask.shape[1] - n))
        flat = visual_mask.reshape(-1)
        rank = torch.where(
            flat, torch.cumsum(flat.to(torch.int64), 0) - 1, deepstack_embeds.shape[1]
        )
        zero = torch.zeros(1, self.hidden, dtype=inputs_embeds.dtype)
        for i in range(self.num_deepstack):
            table = torch.cat([deepstack_embeds[i], zero], dim=0)
            outs.append(table[rank].reshape(b, n, self.hidden))
        return tuple(outs)


class DecoderLayerPart(nn.Module):
    """One decoder layer (plus its DeepStack addend): h, cos, sin, mask, past -> h, present."""

    def __init__(self, layer: M.DecoderLayer, index: int) -> None:
        super().__init__()
        self.layers = nn.ModuleDict({str(index): layer})  # node names /layers.{i}/...
        self.index = str(index)

    def forward(self, h, cos, sin, mask, past_k, past_v, deepstack=None):
        layer = self.layers[self.index]
        # The last layer's own ops (M-RoPE, attention, residuals) are traced at the graph root, as
        # they always have been: calling forward skips the module scope, and the fp16 pass keeps
        # root nodes fp32 (quantize._fp16), so the attention the action head reads stays fp32.
        step = layer.forward if layer.last_only else layer
        h, k, v = step(h, cos, sin, mask, past_k, past_v)
        if deepstack is not None:
            h = h + deepstack
        return h, k, v


class DecoderEpilogue(nn.Module):
    def __init__(self, norm: M.RMSNorm, rows: torch.Tensor) -> None:
        super().__init__()
        self.norm = norm
        self.action_head = M._shared_linear(rows.contiguous(), None)

    def forward(self, h):
        last = self.norm(h[:, -1, :])
        return self.action_head(last), last


class VisionPrologue(nn.Module):
    """pixel_values + the resolution's bilinear taps -> patch embeddings with positions."""

    def __init__(self, state: LazyState) -> None:
        super().__init__()
        p = M.VISION_PREFIX
        conv = state[p + "patch_embed.proj.weight"]
        self.patch_embed = M._shared_linear(conv.reshape(conv.shape[0], -1),
                                            state[p + "patch_embed.proj.bias"])  # fmt: skip
        self.pos_table = nn.Parameter(state[p + "pos_embed.weight"], requires_grad=False)

    def forward(self, pixel_values, pos_idx, pos_wts):
        pos = (self.pos_table[pos_idx] * pos_wts[:, :, None]).sum(1)
        return self.patch_embed(pixel_values) + pos


class VisionBlockPart(nn.Module):
    def __init__(self, block: M.VisionBlock, index: int, merger: M.PatchMerger | None) -> None:
        super().__init__()
        self.blocks = nn.ModuleDict({str(index): block})
        self.deepstack = merger
        self.index = str(index)

    def forward(self, x, cos, sin):
        x = self.blocks[self.index](x, cos, sin)
        return (x, self.deepstack(x)) if self.deepstack is not None else (x,)


class VisionMerger(nn.Module):
    def __init__(self, merger: M.PatchMerger) -> None:
        super().__init__()
        self.merger = merger

    def forward(self, x):
        return self.merger(x)


# ------------------------------------------------------------------------------ tracing parts

_DYN = torch.export.Dim.DYNAMIC


def _spec(name: str, t: torch.Tensor) -> B.TensorSpec:
    dtype = {torch.float32: "float32", torch.int64: "int64", torch.bool: "bool"}[t.dtype]
    return B.TensorSpec(name, tuple(f"{name}_{i}" for i in range(t.dim())), dtype)


def trace_part(
    module: nn.Module,
    inputs: dict[str, tuple[torch.Tensor, dict]],
    outputs: list[str],
    path: Path,
) -> Path:
    """Trace `module` to `path` with its weights as external data; `inputs`: name -> (example,
    dynamic dims). Output specs are named only; shapes come from the trace."""
    names = list(inputs)
    examples = tuple(inputs[n][0] for n in names)
    shapes = tuple(inputs[n][1] for n in names)
    specs_in = tuple(_spec(n, inputs[n][0]) for n in names)
    with torch.no_grad():
        results = module(*examples)
    if isinstance(results, torch.Tensor):
        results = (results,)
    specs_out = tuple(_spec(n, r) for n, r in zip(outputs, results, strict=True))
    trace._export(module.eval(), examples, shapes, specs_in, specs_out, path, external=True)
    return path


@dataclass(frozen=True)
class PartsPlan:
    """What the streamed build needs from the checkpoint."""

    text: M.TextDims
    vision: M.VisionDims
    action_ids: tuple[int, ...]
    attention: str
    tied: bool
    dims: B.ModelDims  # the bundle's view of the same shapes: its graph I/O contract
    # The last layer's attention (it computes o_proj and the MLP for the last position only):
    # "eager" (one query) or "fused" (GroupQueryAttention over every new position, its KV in
    # the runtime's shared buffer like every other fused layer's; not for float16 compute,
    # whose last layer stays float32 at the graph root: quantize._half_block_list)
    # or "in-place" (eager's one query over the runtime's KV buffer as it is, returning only
    # the new tokens' KV: M.InPlaceAttention; the default).
    last_attention: str = "in-place"

    @property
    def num_deepstack(self) -> int:
        return min(len(self.vision.deepstack_indexes), self.text.num_layers)

    @property
    def last_in_place(self) -> bool:
        """Whether the graph's last layer is in-place (a last layer that takes DeepStack is an
        ordinary layer: none is)."""
        last = self.text.num_layers - 1
        return self.last_attention == "in-place" and last >= self.num_deepstack


def _layer_inputs(plan: PartsPlan, i: int, last: bool) -> dict[str, tuple[torch.Tensor, dict]]:
    t = plan.text
    b, n, p = 2, 5, 3
    x = {
        "h": (torch.randn(b, n, t.hidden_size), {0: _DYN, 1: _DYN}),
        "cos": (torch.randn(b, 1, n, t.head_dim), {0: _DYN, 2: _DYN}),
        "sin": (torch.randn(b, 1, n, t.head_dim), {0: _DYN, 2: _DYN}),
    }
    # The fused layers and the last layer (last_only: its one query sees every key) take the
    # [B, P+L] attention mask; the other eager layers take the prologue's causal bias.
    if plan.attention == "fused" or last:
        x["mask"] = (torch.ones(b, p + n, dtype=torch.int64), {0: _DYN, 1: _DYN})
    else:
        x["mask"] = (torch.zeros(b, 1, n, p + n), {0: _DYN, 2: _DYN, 3: _DYN})
    # An in-place last layer reads a past buffer longer than the mask's P valid positions (the
    # runtime's KVArena): traced so, its length is a dim of its own.
    c = p + 2 if last and plan.last_attention == "in-place" else p
    x["past_key"] = (torch.randn(b, t.num_kv_heads, c, t.head_dim), {0: _DYN, 2: _DYN})
    x["past_value"] = (torch.randn(b, t.num_kv_heads, c, t.head_dim), {0: _DYN, 2: _DYN})
    if i < plan.num_deepstack:
        x["deepstack"] = (torch.randn(b, n, t.hidden_size), {0: _DYN, 1: _DYN})
    return x


def decoder_parts(
    state: LazyState, plan: PartsPlan, work: Path, on_part, smoothing=None
) -> list[Part]:
    """Trace the decoder's parts into `work`, calling on_part(name, file) after each (the
    precision pass, which may replace the file); return them wired for stitch().
    `smoothing`: (ActivationStats, alpha) to fold SmoothQuant scales into every layer."""
    t = plan.text
    fused = plan.attention == "fused"
    n_ds = plan.num_deepstack
    mask_name = "attention_mask" if fused else "/bias"
    ds_names = [f"/deepstack.{i}" for i in range(n_ds)]
    parts = []

    b, n, p, v = 2, 5, 3, 2
    visual = torch.zeros(b, n, dtype=torch.bool)
    visual[0, 1] = visual[1, 2] = True
    pro_in = {
        "inputs_embeds": (torch.randn(b, n, t.hidden_size), {0: _DYN, 1: _DYN}),
        "position_ids": (torch.arange(p, p + n).expand(3, b, n).contiguous(), {1: _DYN, 2: _DYN}),
        "attention_mask": (torch.ones(b, p + n, dtype=torch.int64), {0: _DYN, 1: _DYN}),
        "visual_mask": (visual, {0: _DYN, 1: _DYN}),
        "deepstack_embeds": (
            torch.randn(len(plan.vision.deepstack_indexes), v, t.hidden_size),
            {1: _DYN},
        ),  # fmt: skip
    }
    pro_out = ["cos", "sin"] + ([] if fused else ["bias"]) + [f"ds{i}" for i in range(n_ds)]
    pro = DecoderPrologue(t, n_ds, plan.attention)
    file = trace_part(pro, pro_in, pro_out, work / "prologue.onnx")
    wired = {"cos": "/cos", "sin": "/sin", "bias": "/bias"}
    wired.update({f"ds{i}": ds_names[i] for i in range(n_ds)})
    parts.append(Part(on_part("prologue", file), "prologue", {k: k for k in pro_in},
                      {o: wired[o] for o in pro_out}))  # fmt: skip

    h = "inputs_embeds"
    last = t.num_layers - 1
    for i in range(t.num_layers):
        prefix = f"{M.TEXT_PREFIX}layers.{i}."
        tensors: Mapping[str, torch.Tensor] = _LayerState(state, prefix)
        if smoothing is not None:
            stats, alpha = smoothing
            tensors = SmoothedLayer(tensors, prefix, stats, i, alpha, t.num_heads,
                                    t.num_kv_heads, t.head_dim)  # fmt: skip
        is_last = i == last and i >= n_ds
        attention = plan.last_attention if is_last else plan.attention
        layer = M.DecoderLayer(tensors, prefix, t, attention, last_only=is_last, fused_norms=fused)
        part = DecoderLayerPart(layer, i)
        ins = _layer_inputs(plan, i, is_last)
        file = trace_part(part, ins, ["h_out", "present_key", "present_value"],
                          work / f"layers.{i}.onnx")  # fmt: skip
        del part, layer
        key, value = B.past_names(i)
        pkey, pvalue = B.present_names(i)
        wiring = {"h": h, "cos": "/cos", "sin": "/sin", "mask": "attention_mask" if is_last else mask_name, "past_key": key,
                  "past_value": value}  # fmt: skip
        if i < n_ds:
            wiring["deepstack"] = ds_names[i]
        h = f"/layers.{i}/h"
        parts.append(Part(on_part(f"layers.{i}", file), f"layers.{i}", wiring,
                          {"h_out": h, "present_key": pkey, "present_value": pvalue}))  # fmt: skip

    norm = M.RMSNorm(state[M.TEXT_PREFIX + "norm.weight"], t.rms_norm_eps, fused)
    epi = DecoderEpilogue(norm, action_rows(state, plan))
    file = trace_part(epi, {"h": (torch.randn(2, 5, t.hidden_size), {0: _DYN, 1: _DYN})},
                      ["action_logits", "last_hidden_state"], work / "epilogue.onnx")  # fmt: skip
    parts.append(Part(on_part("epilogue", file), "epilogue", {"h": h},
                      {"action_logits": "action_logits",
                       "last_hidden_state": "last_hidden_state"}))  # fmt: skip
    return parts


class _LayerState(Mapping[str, torch.Tensor]):
    """The tensors under one prefix (what a module constructor may `get` without a KeyError)."""

    def __init__(self, state: LazyState, prefix: str) -> None:
        self._state, self._prefix = state, prefix

    def __getitem__(self, name: str) -> torch.Tensor:
        if not name.startswith(self._prefix) or name not in self._state:
            raise KeyError(name)
        return self._state[name]

    def __iter__(self) -> Iterator[str]:
        return (n for n in self._state if n.startswith(self._prefix))

    def __len__(self) -> int:
        return sum(1 for _ in self)


def vision_parts(state: LazyState, plan: PartsPlan, work: Path, on_part) -> list[Part]:
    """Trace the vision tower's resolution-free parts (wired for any resolution)."""
    vd = plan.vision
    if any(i >= vd.depth for i in vd.deepstack_indexes):
        raise CheckpointError(
            f"config.json: vision_config.deepstack_visual_indexes {list(vd.deepstack_indexes)}; "
            f"expected indexes below depth {vd.depth}"
        )
    f, n = 2, 4 * vd.merge_size**2
    patch_dim = vd.in_channels * vd.temporal_patch_size * vd.patch_size**2
    p = M.VISION_PREFIX
    parts = []
    pro_in = {
        "pixel_values": (torch.randn(f, n, patch_dim), {0: _DYN, 1: _DYN}),
        "pos_idx": (torch.randint(0, vd.num_position_embeddings, (n, 4)), {0: _DYN}),
        "pos_wts": (torch.rand(n, 4), {0: _DYN}),
    }
    file = trace_part(VisionPrologue(state), pro_in, ["x"], work / "vision.prologue.onnx")
    parts.append(Part(on_part("vision.prologue", file), "patch_embed",
                      {"pixel_values": "pixel_values", "pos_idx": "pos_idx",
                       "pos_wts": "pos_wts"}, {"x": "/patch_embed/x"}))  # fmt: skip
    x = "/patch_embed/x"
    unit = vd.merge_size**2
    at = {layer: j for j, layer in enumerate(vd.deepstack_indexes)}
    for i in range(vd.depth):
        block = M.VisionBlock(_LayerState(state, f"{p}blocks.{i}."), f"{p}blocks.{i}.", vd)
        merger = None
        if i in at:
            mp = f"{p}deepstack_merger_list.{at[i]}."
            merger = M.PatchMerger(_LayerState(state, mp), mp, unit, postshuffle=True)
        ins = {
            "x": (torch.randn(f, n, vd.hidden_size), {0: _DYN, 1: _DYN}),
            "cos": (torch.randn(1, n, vd.head_dim), {1: _DYN}),
            "sin": (torch.randn(1, n, vd.head_dim), {1: _DYN}),
        }
        outs = ["x_out"] + (["deepstack"] if merger is not None else [])
        file = trace_part(VisionBlockPart(block, i, merger), ins, outs,
                          work / f"vision.blocks.{i}.onnx")  # fmt: skip
        del block, merger
        wired = {"x_out": f"/blocks.{i}/x"}
        if i in at:
            wired["deepstack"] = f"/deepstack.{at[i]}"
        parts.append(Part(on_part(f"vision.blocks.{i}", file), f"blocks.{i}",
                          {"x": x, "cos": "rotary_cos", "sin": "rotary_sin"}, wired))  # fmt: skip
        x = f"/blocks.{i}/x"
    merger = M.PatchMerger(
        _LayerState(state, p + "merger."), p + "merger.", unit, postshuffle=False
    )
    file = trace_part(VisionMerger(merger), {"x": (torch.randn(f, n, vd.hidden_size), {0: _DYN, 1: _DYN})},
                      ["image_embeds"], work / "vision.merger.onnx")  # fmt: skip
    parts.append(Part(on_part("vision.merger", file), "merger", {"x": x},
                      {"image_embeds": "image_embeds"}))  # fmt: skip
    return parts


def stitch_vision(
    parts: list[Part], plan: PartsPlan, dst: Path, data: DataFile
) -> tuple[tuple[B.TensorSpec, ...], tuple[B.TensorSpec, ...]]:
    ins, outs = B.graph_io("vision", plan.dims)
    n_ds = len(plan.vision.deepstack_indexes)
    nodes, consts = stack_nodes([f"/deepstack.{j}" for j in range(n_ds)], "deepstack_embeds", 1)
    stitch(parts, ins, outs, dst, data, consts, nodes)
    return ins, outs


def stitch_decoder(
    parts: list[Part], plan: PartsPlan, dst: Path, data: DataFile
) -> tuple[tuple[B.TensorSpec, ...], tuple[B.TensorSpec, ...]]:
    ins, outs = B.graph_io("decoder", plan.dims, last_kv_in_place=plan.last_in_place)
    stitch(parts, ins, outs, dst, data)
    return ins, outs


def lm_head_part(state: LazyState, plan: PartsPlan, work: Path) -> Path:
    head = M.LMHead(state[head_name(plan.tied)])
    return trace_part(head, {"last_hidden_state": (torch.randn(2, plan.text.hidden_size), {0: _DYN})},
                      ["logits"], work / "lm_head.onnx")  # fmt: skip


def embedding_chunks(state: LazyState, rows: int = 8192) -> Iterator[tuple[int, np.ndarray]]:
    """(first row, float32 rows) of the text-embedding table, a chunk at a time."""
    name = M.TEXT_PREFIX + "embed_tokens.weight"
    total = state.info(name).shape[0]
    for start in range(0, total, rows):
        yield start, state.rows(name, start, min(total, start + rows)).numpy()


def vision_positions(vd: M.VisionDims) -> VisionPositions:
    """What the vision graph's table inputs are computed from (memvln_edge.vision_tables)."""
    return VisionPositions(vd.head_dim, vd.rope_theta, math.isqrt(vd.num_position_embeddings))


def plan_of(ckpt: Checkpoint, attention: str, last_attention: str = "in-place") -> PartsPlan:
    text, vision = M.checkpoint_dims(ckpt)
    geo = ckpt.vision
    dims = B.ModelDims(
        hidden_size=text.hidden_size,
        num_layers=text.num_layers,
        num_heads=text.num_heads,
        num_kv_heads=text.num_kv_heads,
        head_dim=text.head_dim,
        vocab_size=text.vocab_size,
        num_deepstack=len(vision.deepstack_indexes),
        patch_size=geo.patch_size,
        merge_size=geo.merge_size,
        temporal_patch_size=geo.temporal_patch_size,
        in_channels=geo.in_channels,
        patch_dim=geo.patch_dim,
        image_mean=tuple(geo.image_mean),  # type: ignore[arg-type]
        image_std=tuple(geo.image_std),  # type: ignore[arg-type]
        rope=B.RopeConfig(text.rope_theta, tuple(text.mrope_section)),  # type: ignore[arg-type]
        vision_positions=vision_positions(vision),
    )
    return PartsPlan(
        text, vision, tuple(ckpt.action_token_ids), attention, ckpt.tied_embeddings, dims,
        last_attention,
    )  # fmt: skip
