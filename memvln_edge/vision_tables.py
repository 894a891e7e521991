"""The per-resolution inputs of the one vision graph: position-embedding taps and 2D rotary.

Qwen3-VL's vision tower is the same network at every frame size except for two tables that
depend on the patch grid: the learned position embedding (a side x side table, bilinearly
interpolated to the grid, align_corners=True, as transformers' `fast_pos_embed_interpolate`
does) and the 2D axial rotary embedding of every patch (rows then columns). `vision.onnx` takes
both as inputs (docs/bundle.md), so one graph, and one copy of the vision weights in memory,
serves every tier resolution, and the runtime computes the tables here, once per resolution.
The export computes them with the same functions, and its validation compares the graph fed
with them against transformers itself.

Patches are in the merge-block order of transformers' processor (memvln_edge.preprocess): every
merge x merge block of the grid is contiguous. Imports numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VisionPositions:
    """What the tables need beyond the patch and merge sizes (manifest dims.vision_positions)."""

    head_dim: int  # of the vision attention heads
    rope_theta: float
    table_side: int  # the learned position table is table_side x table_side

    def as_dict(self) -> dict[str, float | int]:
        return {
            "head_dim": self.head_dim,
            "rope_theta": self.rope_theta,
            "table_side": self.table_side,
        }


def merge_order_rows_cols(grid: int, merge: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of every patch of a grid x grid frame in merge-block order."""
    rows, cols = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    shape = (grid // merge, merge, grid // merge, merge)
    rows = rows.reshape(shape).transpose(0, 2, 1, 3).ravel()
    cols = cols.reshape(shape).transpose(0, 2, 1, 3).ravel()
    return rows, cols


def bilinear_taps(grid: int, side: int, merge: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [N, 4] into the side x side position table and weights [N, 4] for a grid x grid
    frame: bilinear, align_corners=True."""
    rows, cols = merge_order_rows_cols(grid, merge)

    def axis(coord: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        src = coord * ((side - 1) / (grid - 1)) if grid > 1 else np.zeros(coord.shape)
        lo = np.clip(np.floor(src).astype(np.int64), 0, side - 1)
        hi = np.clip(lo + 1, 0, side - 1)
        return lo, hi, (src - lo).astype(np.float32)

    h0, h1, dh = axis(rows)
    w0, w1, dw = axis(cols)
    idx = np.stack([h0 * side + w0, h0 * side + w1, h1 * side + w0, h1 * side + w1], axis=1)
    wts = np.stack([(1 - dh) * (1 - dw), (1 - dh) * dw, dh * (1 - dw), dh * dw], axis=1)
    return idx.astype(np.int64), wts.astype(np.float32)


def rotary(grid: int, merge: int, head_dim: int, theta: float) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin [N, head_dim] of the 2D axial rotary embedding (rows then cols, repeated twice),
    computed in float64 and rounded once to float32."""
    rows, cols = merge_order_rows_cols(grid, merge)
    spatial = head_dim // 2
    inv_freq = 1.0 / (theta ** (np.arange(0, spatial, 2, dtype=np.float64) / spatial))
    pos = np.stack([rows, cols], axis=-1).astype(np.float64)  # [N, 2]
    freqs = (pos[..., None] * inv_freq).reshape(len(rows), -1)  # [N, head_dim / 2]
    emb = np.concatenate([freqs, freqs], axis=-1)
    return np.cos(emb).astype(np.float32), np.sin(emb).astype(np.float32)


def vision_tables(
    resolution: int, patch_size: int, merge_size: int, positions: VisionPositions
) -> dict[str, np.ndarray]:
    """{vision.onnx input name (memvln_edge.bundle.graph_io): array} for frames of resolution x
    resolution pixels."""
    if resolution <= 0 or resolution % (patch_size * merge_size):
        raise ValueError(
            f"resolution {resolution}; expected a positive multiple of patch x merge = "
            f"{patch_size * merge_size}"
        )
    grid = resolution // patch_size
    idx, wts = bilinear_taps(grid, positions.table_side, merge_size)
    cos, sin = rotary(grid, merge_size, positions.head_dim, positions.rope_theta)
    return {"pos_idx": idx, "pos_wts": wts, "rotary_cos": cos[None], "rotary_sin": sin[None]}
