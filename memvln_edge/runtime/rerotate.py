"""Re-rotating cached keys to new M-RoPE positions, on host arrays (numpy).

The decoder stores keys after the rotary embedding (export/modules.py: ``k * cos +
rotate_half(k) * sin`` before the KV concatenation), so a cached key carries the angles of the
position it was computed at. Frequency j < head_dim / 2 rotates the pair (j, j + head_dim / 2)
by ``pos[axis_j] * inv_freq_j``, with ``inv_freq_j = theta ** (-2j / head_dim)`` and ``axis_j``
the M-RoPE axis (t, h, w) that drives it in Qwen3-VL's interleaved layout
(export/modules.py, mrope_axis_index; export/parts.py, DecoderPrologue.rotary). Rotations of a
pair compose by adding angles, so a key moved from position p to p' is the cached key rotated by
``(p' - p)[axis_j] * inv_freq_j``:

    k' = k * cos(delta) + rotate_half(k) * sin(delta)

which is exactly the key the graph would compute at p' from the same pre-rotary key (to float32
rounding). When a frame moves by d tokens in the sequence without changing tier, its three
position components all shift by d (memvln_edge/assembler.py), so every frequency turns by
``d * inv_freq_j``; the per-axis form below is general all the same.
"""

from __future__ import annotations

import numpy as np


def mrope_axis(head_dim: int, section: tuple[int, int, int]) -> np.ndarray:
    """Axis (0 = t, 1 = h, 2 = w) of each of the head_dim / 2 frequencies, interleaved: j is h
    when j % 3 == 1 and j < 3 * section[1], w when j % 3 == 2 and j < 3 * section[2], else t
    (the same rule as memvln_export.modules.mrope_axis_index)."""
    axis = np.zeros(head_dim // 2, dtype=np.int64)
    for dim, offset in ((1, 1), (2, 2)):
        axis[offset : section[dim] * 3 : 3] = dim
    return axis


class Rerotator:
    """Turns cached post-rotary keys [B, kv_heads, n, head_dim] to new positions."""

    def __init__(self, head_dim: int, theta: float, section: tuple[int, int, int]) -> None:
        if head_dim % 2 or sum(section) != head_dim // 2:
            raise ValueError(
                f"mrope_section {list(section)} with head_dim {head_dim}; expected an even "
                f"head_dim and sections summing to head_dim / 2"
            )
        self.head_dim = head_dim
        # float32 as the graph's prologue computes them: the same frequencies to the bit.
        exponent = np.arange(0, head_dim, 2, dtype=np.float32) / np.float32(head_dim)
        self.inv_freq = (np.float32(1.0) / (np.float32(theta) ** exponent)).astype(np.float32)
        self.axis = mrope_axis(head_dim, section)

    @classmethod
    def for_bundle(cls, bundle) -> Rerotator:
        """From the bundle's manifest (dims.rope)."""
        d = bundle.dims
        return cls(d.head_dim, d.rope.theta, d.rope.mrope_section)

    def tables(self, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """cos, sin [n, head_dim] (float32) of the rotation by position change ``delta`` [3, n]
        (new minus old M-RoPE position ids). Angles are formed in float64 and rounded once."""
        delta = np.asarray(delta, dtype=np.float64)
        angle = delta[self.axis].T * self.inv_freq.astype(np.float64)  # [n, hd/2]
        angle = np.concatenate([angle, angle], axis=-1)
        return np.cos(angle).astype(np.float32), np.sin(angle).astype(np.float32)

    def apply(self, keys: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
        """keys [B, kv_heads, n, head_dim] rotated by (cos, sin) [n, head_dim]; same dtype.
        A new array: the cache it came from is left as it was."""
        k = keys.astype(np.float32, copy=False)
        half = self.head_dim // 2
        turned = np.empty_like(k)
        turned[..., :half] = -k[..., half:]
        turned[..., half:] = k[..., :half]
        out = k * cos
        out += turned * sin
        return out.astype(keys.dtype, copy=False)

    def rerotate(self, keys: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """keys [B, kv_heads, n, head_dim] computed at positions p, as if computed at
        p + delta ([3, n] or [3] for one shift of every token)."""
        delta = np.asarray(delta)
        if delta.ndim == 1:
            delta = np.broadcast_to(delta[:, None], (3, keys.shape[2]))
        cos, sin = self.tables(delta)
        return self.apply(keys, cos, sin)
