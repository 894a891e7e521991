"""The transformers reference with its large weights streamed from disk, for validation at any size.

The full Qwen3-VL in float32 is 4 bytes a parameter (17.7 GB for the 4B, and the 2B's
151,936 x 2,048 embedding table alone is 1.24 GB), more than the export's memory budget. This
model is transformers' own Qwen3VLForConditionalGeneration, with every large module streamed:

    layers   model.language_model.layers.{i}, model.visual.blocks.{i},
             model.visual.merger, model.visual.deepstack_merger_list.{j}:
             on the meta device; a forward pre-hook materialises a module's weights from the
             checkpoint (memvln_export.parts.LazyState, float32) just before transformers
             calls it, and a forward hook drops them after
    table    model.language_model.embed_tokens: StreamedEmbedding reads only the rows of the
             ids asked for
    head     lm_head (embed_tokens' rows when tied): StreamedHead computes the logits a chunk
             of rows at a time
    resident the rest (norms, the vision patch and position embeddings, rotary tables), float32

transformers' own forward runs unchanged (its M-RoPE, masks, DeepStack injection, attention), so
the ground truth is still transformers, and every number is what the fully resident float32
model computes: the same weights (bf16/fp16 widen to float32 exactly), the same ops; the head's
rows are independent dot products, so computing them in chunks changes nothing. At most one
module's weights (or one chunk of the head) are resident at a time.
"""

from __future__ import annotations

from typing import Any

import torch

from memvln_edge.checkpoint import Checkpoint
from memvln_export import budget
from memvln_export.parts import LazyState

LAYERS = "model.language_model.layers."
EMBED = "model.language_model.embed_tokens.weight"
VISION = "model.visual."


class StreamedEmbedding(torch.nn.Module):
    """nn.Embedding's forward, reading only the requested rows from the checkpoint (cached:
    an episode asks for the same few hundred ids again and again)."""

    def __init__(self, state: LazyState, name: str, hidden: int) -> None:
        super().__init__()
        self.state, self.name, self.hidden = state, name, hidden
        self.rows: dict[int, torch.Tensor] = {}

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        unique, inverse = torch.unique(ids, return_inverse=True)
        for i in unique.tolist():
            if i not in self.rows:
                self.rows[i] = self.state.rows(self.name, i, i + 1)[0]
        table = torch.stack([self.rows[i] for i in unique.tolist()])
        return table[inverse]


class StreamedHead(torch.nn.Module):
    """A bias-free Linear to the vocabulary whose weight rows are read a chunk at a time."""

    def __init__(self, state: LazyState, name: str) -> None:
        super().__init__()
        self.state, self.name = state, name
        self.vocab = state.info(name).shape[0]

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        out = torch.empty((*hidden.shape[:-1], self.vocab), dtype=torch.float32)
        step = budget.HEAD_CHUNK_ROWS
        for start in range(0, self.vocab, step):
            stop = min(self.vocab, start + step)
            out[..., start:stop] = hidden @ self.state.rows(self.name, start, stop).T
        return out


def streamed_hf_model(ckpt: Checkpoint, state: LazyState | None = None) -> Any:
    """A float32 CPU Qwen3VLForConditionalGeneration whose large weights stream (see above)."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.models.qwen3_vl.modeling_qwen3_vl import (
        Qwen3VLTextDecoderLayer,
        Qwen3VLVisionBlock,
    )

    state = state or LazyState(ckpt.tensors)
    config = Qwen3VLConfig(**ckpt.config)
    config.tie_word_embeddings = ckpt.tied_embeddings
    text_config, vision_config = config.text_config, config.vision_config
    n_layers, n_blocks = text_config.num_hidden_layers, vision_config.depth
    vocab = text_config.vocab_size
    # Build everything but the layers, blocks and the vocabulary-sized tables, on the CPU, in
    # float32 whatever config.json's dtype says (released configs say bfloat16).
    text_config.num_hidden_layers, vision_config.depth, text_config.vocab_size = 0, 0, 1
    model = Qwen3VLForConditionalGeneration(config).to(torch.float32).eval()
    text_config.num_hidden_layers, vision_config.depth, text_config.vocab_size = (
        n_layers,
        n_blocks,
        vocab,
    )
    with torch.device("meta"):
        layers = [Qwen3VLTextDecoderLayer(text_config, i).float() for i in range(n_layers)]
        blocks = [Qwen3VLVisionBlock(vision_config).float() for _ in range(n_blocks)]
    text, visual = model.model.language_model, model.model.visual
    text.layers = torch.nn.ModuleList(layers)
    visual.blocks = torch.nn.ModuleList(blocks)
    text.config.num_hidden_layers = n_layers
    streamed = {f"{LAYERS}{i}.": m for i, m in enumerate(layers)}
    streamed |= {f"{VISION}blocks.{i}.": m for i, m in enumerate(blocks)}
    streamed[f"{VISION}merger."] = visual.merger.to("meta")
    for j, m in enumerate(visual.deepstack_merger_list):
        streamed[f"{VISION}deepstack_merger_list.{j}."] = m.to("meta")
    text.embed_tokens = StreamedEmbedding(state, EMBED, text_config.hidden_size)
    model.lm_head = StreamedHead(state, EMBED if ckpt.tied_embeddings else "lm_head.weight")
    with torch.no_grad():
        for name, tensor in model.state_dict().items():
            if tensor.device.type != "meta":
                tensor.copy_(state[name])
    for prefix, module in streamed.items():
        module.register_forward_pre_hook(_load(state, prefix))
        module.register_forward_hook(_release)
    model.streamed_layers = n_layers
    return model


def _load(state: LazyState, prefix: str):
    def hook(module: torch.nn.Module, _args) -> None:
        module.to_empty(device="cpu")
        with torch.no_grad():
            for name, param in module.named_parameters():
                param.copy_(state[prefix + name])

    return hook


def _release(module: torch.nn.Module, _args, _output) -> None:
    module.to("meta")
