"""What the checkpoint contract and the bundle both use: the vision geometry and the special
tokens the host side builds inputs from, and file digests. Standard library only, so that the
runtime's bundle code imports it without importing the checkpoint validator."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class VisionGeometry:
    """What the host side needs to know about the vision tower to build its inputs."""

    patch_size: int
    merge_size: int
    temporal_patch_size: int
    in_channels: int
    image_mean: tuple[float, float, float]
    image_std: tuple[float, float, float]

    @property
    def factor(self) -> int:
        """Side lengths must be multiples of this (one merged token = factor x factor pixels)."""
        return self.patch_size * self.merge_size

    @property
    def patch_dim(self) -> int:
        return self.in_channels * self.temporal_patch_size * self.patch_size**2

    def tokens_per_frame(self, resolution: int) -> int:
        """Visual tokens of one square frame: (side / (patch * merge))^2."""
        return (resolution // self.factor) ** 2


@dataclass(frozen=True)
class SpecialTokens:
    image: int
    video: int
    vision_start: int
    vision_end: int


def digest_files(root: Path, files: list[Path]) -> str:
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(str(f.relative_to(root)).encode() + b"\0")
        h.update(sha256_file(f).encode())
    return h.hexdigest()


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()
