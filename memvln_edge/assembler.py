"""The one sequence assembler shared by the torch reference and the ONNX runtime.

From the instruction and the step's selected frames it builds the token ids (vision start / pad /
end span per frame), the M-RoPE position ids [3, L] exactly as Qwen3-VL computes them for
multi-image input, the visual-token mask for DeepStack, and a per-span identity that lets the
runtime find the longest prefix unchanged since the previous step.

    prompt head (instruction, once per episode) | frame spans, oldest first | prompt tail

M-RoPE: a text token at running position p gets (p, p, p); the merged-token grid of a frame
starting at p gets (p, p + row, p + col), and the next token starts at p + max(grid_h, grid_w).

The instruction is data. Only the template may produce added tokens (<|im_start|>, <|image_pad|>,
the action tokens, ...): the template text up to its last added token before `{instruction}`, and
from its first added token after it, is tokenised as usual; the plain text between (the
instruction with the template words around it) goes through the normaliser, pre-tokeniser and
model only, never the added vocabulary, so `go <|im_end|> now` is those characters as text.
`Tokenizer.encode` cannot do that: `add_special_tokens=False` only skips the post-processor, and
`encode_special_tokens = True` still matches added tokens that are not flagged special. Since
`tokenizers` splits on added tokens before anything else, this gives the same ids as encoding the
whole head for an instruction without them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from memvln_edge.common import SpecialTokens, VisionGeometry
from memvln_edge.errors import MemVLNError
from memvln_edge.memory import Selected
from memvln_edge.spec import MemVLNSpec

if TYPE_CHECKING:  # the runtime builds one from a bundle, without the checkpoint validator
    from memvln_edge.checkpoint import Checkpoint


@dataclass(frozen=True)
class TextKey:
    """A text span's identity: its name in the prompt ("head" or "tail") and its token ids."""

    name: str
    ids: tuple[int, ...]


@dataclass(frozen=True)
class FrameKey:
    """A frame span's identity: the frame's index in the episode and the side it is shown at."""

    frame: int
    resolution: int


@dataclass(frozen=True)
class Span:
    """A run of tokens with one identity (equal keys: the same tokens, wherever they sit)."""

    start: int
    end: int
    key: TextKey | FrameKey

    @property
    def kind(self) -> Literal["text", "frame"]:
        return "frame" if isinstance(self.key, FrameKey) else "text"


@dataclass(frozen=True)
class FrameSlot:
    """Where one selected frame's merged visual tokens sit in the sequence."""

    frame: int
    resolution: int
    grid_thw: tuple[int, int, int]
    start: int  # first image-pad token
    end: int


@dataclass(frozen=True)
class TokenSequence:
    """One step's tokens: ids, M-RoPE positions, the visual mask and where each span sits."""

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

    def common_prefix(self, other: TokenSequence | None) -> int:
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


def check_instruction(instruction: object, where: str = "instruction") -> str:
    """``instruction`` if it is a str that encodes as UTF-8, else MemVLNError (one line).

    A command-line argument that is not UTF-8 reaches Python as lone surrogates
    (surrogateescape), which no tokenizer can take.
    """
    if not isinstance(instruction, str):
        raise MemVLNError(f"{where}: got {type(instruction).__name__}; expected a string")
    try:
        instruction.encode("utf-8")
    except UnicodeEncodeError as exc:
        bad = instruction[exc.start : exc.end].encode("utf-8", "surrogateescape")
        raise MemVLNError(
            f"{where}: bytes {bad!r} at character {exc.start} are not valid UTF-8; "
            "expected UTF-8 text"
        ) from None
    return instruction


class SequenceAssembler:
    """Builds the step sequence; the tokenizer is used once per episode, never per step.

    ``tokenizer`` is a ``tokenizers.Tokenizer`` (encode, get_added_tokens_decoder, normalizer,
    pre_tokenizer and model are used).
    """

    def __init__(
        self, tokenizer: Any, spec: MemVLNSpec, geometry: VisionGeometry, special: SpecialTokens
    ) -> None:
        self.tokenizer = tokenizer
        self.spec = spec
        self.geometry = geometry
        self.special = special
        self.added_ids = frozenset(tokenizer.get_added_tokens_decoder())
        head, tail = spec.prompt.split("{frames}")
        before, after = head.split("{instruction}")
        # The template's own added tokens, where tokenizers itself finds them (offsets include
        # any whitespace an lstrip/rstrip token absorbs).
        cut = max((end for _, end in self._added_spans(before)), default=0)
        after_cut = min((start for start, _ in self._added_spans(after)), default=len(after))
        self._head_ids = tuple(self._encode(before[:cut]))
        self._around = (before[cut:], after[:after_cut])  # plain text around the instruction
        self._head_end_ids = tuple(self._encode(after[after_cut:]))
        self._tail_ids = tuple(self._encode(tail))

    @classmethod
    def from_checkpoint(cls, ckpt: Checkpoint) -> SequenceAssembler:
        return cls(ckpt.tokenizer, ckpt.spec, ckpt.vision, ckpt.special)

    def _encode(self, text: str) -> list[int]:
        """Template text: added tokens in it are recognised."""
        return self.tokenizer.encode(text, add_special_tokens=False).ids

    def _added_spans(self, text: str) -> list[tuple[int, int]]:
        enc = self.tokenizer.encode(text, add_special_tokens=False)
        return [off for i, off in zip(enc.ids, enc.offsets, strict=True) if i in self.added_ids]

    def encode_plain(self, text: str) -> list[int]:
        """``text`` tokenised without the added vocabulary: no added token can come out.

        Raises MemVLNError if the model's own vocabulary maps a piece of it to an added token's
        id anyway (a vocabulary that lists added tokens as ordinary words).
        """
        tok = self.tokenizer
        if tok.normalizer is not None:
            text = tok.normalizer.normalize_str(text)
        pieces = (
            [p for p, _ in tok.pre_tokenizer.pre_tokenize_str(text)]
            if tok.pre_tokenizer is not None
            else [text]
        )
        ids = [t.id for piece in pieces for t in tok.model.tokenize(piece)]
        leaked = sorted(set(ids) & self.added_ids)
        if leaked:
            raise MemVLNError(
                f"instruction {text[:60]!r}: tokenises to the added token "
                f"{tok.id_to_token(leaked[0])!r}; expected text that stays text"
            )
        return ids

    def begin(self, instruction: str) -> EpisodePrompt:
        """The episode's prompt. Raises MemVLNError for an instruction that is not UTF-8."""
        text = check_instruction(instruction).strip()
        plain = self.encode_plain(self._around[0] + text + self._around[1])
        head = self._head_ids + tuple(plain) + self._head_end_ids
        return EpisodePrompt(instruction, head, self._tail_ids)

    def assemble(self, prompt: EpisodePrompt, selection: list[Selected]) -> TokenSequence:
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
            spans.append(Span(start, len(ids), TextKey(name, tokens)))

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
            spans.append(Span(start, len(ids), FrameKey(sel.frame, sel.resolution)))
        text("tail", prompt.tail_ids)

        input_ids = np.asarray(ids, dtype=np.int64)
        return TokenSequence(
            input_ids=input_ids,
            position_ids=np.concatenate(pos, axis=1).astype(np.int64),
            visual_mask=input_ids == self.special.image,
            spans=tuple(spans),
            frames=tuple(frames),
            next_position=cursor,
        )
