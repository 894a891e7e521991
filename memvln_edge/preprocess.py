"""Frame preprocessing in numpy and pillow, identical to Qwen3-VL's image processor.

A frame (H x W x 3 uint8 RGB) is resized to its tier's square side with bicubic resampling,
rescaled to [0, 1], normalised with the checkpoint's mean and std, and flattened into patches in
the order the vision tower expects: merge blocks of 2x2 patches in raster order, each patch laid
out as (channel, temporal, row, col) with the still frame repeated over the temporal patch of 2.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from memvln_edge.common import VisionGeometry


def resize_frame(image: np.ndarray, side: int) -> np.ndarray:
    """Resize an HxWx3 uint8 RGB frame to side x side (bicubic, like the HF processor)."""
    if image.shape[0] == side and image.shape[1] == side:
        return image
    pil = (
        Image.fromarray(image, mode="RGB")
        if image.dtype == np.uint8
        else Image.fromarray(image.astype(np.uint8))
    )
    return np.asarray(pil.resize((side, side), resample=Image.Resampling.BICUBIC))


def normalize(image: np.ndarray, mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    """uint8 HxWxC -> float32 CxHxW, (x / 255 - mean) / std in the processor's order."""
    x = image.astype(np.float32) * np.float32(1 / 255)
    x = (x - np.asarray(mean, dtype=np.float32)) / np.asarray(std, dtype=np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def patchify(chw: np.ndarray, patch: int, merge: int, temporal: int) -> tuple[np.ndarray, int, int]:
    """CxHxW float32 -> ([grid_h * grid_w, C * temporal * patch * patch], grid_h, grid_w)."""
    c, h, w = chw.shape
    gh, gw = h // patch, w // patch
    x = chw.reshape(c, gh // merge, merge, patch, gw // merge, merge, patch)
    x = x.transpose(1, 4, 2, 5, 0, 3, 6)  # (bh, bw, mh, mw, C, ph, pw)
    x = np.broadcast_to(x[:, :, :, :, :, None], (*x.shape[:5], temporal, patch, patch))
    return np.ascontiguousarray(x.reshape(gh * gw, c * temporal * patch * patch)), gh, gw


def preprocess_frame(
    image: np.ndarray, side: int, geometry: VisionGeometry
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """One frame at one tier: (patches float32 [N, patch_dim], grid_thw (1, gh, gw))."""
    resized = resize_frame(image, side)
    chw = normalize(resized, geometry.image_mean, geometry.image_std)
    patches, gh, gw = patchify(
        chw, geometry.patch_size, geometry.merge_size, geometry.temporal_patch_size
    )
    return patches, (1, gh, gw)
