"""The one sequence assembler shared by the torch reference and the ONNX runtime.

From the instruction and the step's selected frames it builds the token ids (vision start / pad /
end span per frame), the M-RoPE position ids [3, L] exactly as Qwen3-VL computes them for
multi-image input, the visual-token mask for DeepStack, and a per-span identity that lets the
runtime find the longest prefix unchanged since the previous step.

    prompt head (instruction, once per episode) | frame spans, oldest first | prompt tail

M-RoPE: a text token at running position p gets (p, p, p); the merged-token grid of a frame
starting at p gets (p, p + row, p + col), and the next token starts at p + max(grid_h, grid_w).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from memvln_edge.checkpoint import Checkpoint, SpecialTokens, VisionGeometry
from memvln_edge.memory import Selected
from memvln_edge.spec import MemVLNSpec


@dataclass(frozen=True)
class Span:
    """A run of tokens with one identity: ("text", name, ids) or ("frame", frame, resolution)."""

    start: int
    end: int
    key: tuple


@dataclass(frozen=True)
class FrameSlot:
    """Where one selected frame's merged visual tokens sit in the sequence."""

    frame: int
    resolution: int
    grid_thw: tuple[int, int, int]
    start: int  # first image-pad token
    end: int


@dataclass(frozen=True)
class Sequence:
    input_ids: np.ndarray  # int64 [L]
    position_ids: np.ndarray  # int64 [3, L]
    visual_mask: np.ndarray  # bool [L]
    spans: tuple[Span, ...]
    frames: tuple[FrameSlot, ...]
    next_position: int  # M-RoPE position of a token appended after the sequence

    def __len__(self) -> int:
        return int(self.input_ids.shape[0])

    @property
    def num_visual(self) -> int:
        return int(self.visual_mask.sum())

    def common_prefix(self, other: Sequence | None) -> int:
        """Tokens at the start that are identical in both (same spans, ids and positions)."""
        if other is None:
            return 0
        n = 0
        for a, b in zip(self.spans, other.spans, strict=False):
            if a != b:
                break
            n = a.end
        return n


@dataclass(frozen=True)
class EpisodePrompt:
    """The tokenised prompt of one episode: built once per reset(instruction)."""

    instruction: str
    head_ids: tuple[int, ...]
    tail_ids: tuple[int, ...]


class SequenceAssembler:
    """Builds the step sequence; the tokenizer is used once per episode, never per step."""

    def __init__(
        self, tokenizer: Any, spec: MemVLNSpec, geometry: VisionGeometry, special: SpecialTokens
    ) -> None:
        self.tokenizer = tokenizer
        self.spec = spec
        self.geometry = geometry
        self.special = special
        head, tail = spec.prompt.split("{frames}")
        self._head_template = head
        self._tail_ids = tuple(self._encode(tail))

    @classmethod
    def from_checkpoint(cls, ckpt: Checkpoint) -> SequenceAssembler:
        return cls(ckpt.tokenizer, ckpt.spec, ckpt.vision, ckpt.special)

    def _encode(self, text: str) -> list[int]:
        return self.tokenizer.encode(text, add_special_tokens=False).ids

    def begin(self, instruction: str) -> EpisodePrompt:
        head = self._head_template.replace("{instruction}", instruction.strip())
        return EpisodePrompt(instruction, tuple(self._encode(head)), self._tail_ids)

    def assemble(self, prompt: EpisodePrompt, selection: list[Selected]) -> Sequence:
        ids: list[int] = []
        pos: list[np.ndarray] = []
        spans: list[Span] = []
        frames: list[FrameSlot] = []
        cursor = 0  # running M-RoPE position

        def text(name: str, tokens: tuple[int, ...]) -> None:
            nonlocal cursor
            start = len(ids)
            ids.extend(tokens)
            pos.append(np.broadcast_to(np.arange(cursor, cursor + len(tokens)), (3, len(tokens))))
            cursor += len(tokens)
            spans.append(Span(start, len(ids), ("text", name, tokens)))

        text("head", prompt.head_ids)
        merge = self.geometry.merge_size
        for sel in selection:
            start = len(ids)
            grid = (
                1,
                sel.resolution // self.geometry.patch_size,
                sel.resolution // self.geometry.patch_size,
            )
            gh, gw = grid[1] // merge, grid[2] // merge
            ids.append(self.special.vision_start)
            pos.append(np.full((3, 1), cursor))
            cursor += 1
            rows, cols = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
            pad_start = len(ids)
            ids.extend([self.special.image] * (gh * gw))
            pos.append(
                np.stack([np.full(gh * gw, cursor), cursor + rows.ravel(), cursor + cols.ravel()])
            )
            cursor += max(gh, gw)
            frames.append(FrameSlot(sel.frame, sel.resolution, grid, pad_start, len(ids)))
            ids.append(self.special.vision_end)
            pos.append(np.full((3, 1), cursor))
            cursor += 1
            spans.append(Span(start, len(ids), ("frame", sel.frame, sel.resolution)))
        text("tail", prompt.tail_ids)

        input_ids = np.asarray(ids, dtype=np.int64)
        return Sequence(
            input_ids=input_ids,
            position_ids=np.concatenate(pos, axis=1).astype(np.int64),
            visual_mask=input_ids == self.special.image,
            spans=tuple(spans),
            frames=tuple(frames),
            next_position=cursor,
        )
