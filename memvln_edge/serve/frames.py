"""Frames on the wire: a StepRequest's image as an HxWx3 uint8 array, checked before it is decoded.

JPEG or PNG bytes (Pillow, those two formats only) or raw RGB with its width and height. The
pixel count is checked from the header before any pixel is decoded, so a small file that
decompresses to a huge image (a decompression bomb) costs nothing.
"""

from __future__ import annotations

import io

import numpy as np

ENCODED_FORMATS = ("JPEG", "PNG")


class FrameRejected(ValueError):
    """A frame the server will not decode; the message is one line for the gRPC status."""


def _check_pixels(width: int, height: int, max_pixels: int) -> None:
    if width <= 0 or height <= 0:
        raise FrameRejected(f"frame is {width}x{height}; expected width and height > 0")
    if width * height > max_pixels:
        raise FrameRejected(
            f"frame is {width}x{height} = {width * height:,} pixels; expected at most "
            f"{max_pixels:,} (the server's --max-pixels)"
        )


def decode_raw(rgb: bytes, width: int, height: int, max_pixels: int) -> np.ndarray:
    _check_pixels(width, height, max_pixels)
    if len(rgb) != width * height * 3:
        raise FrameRejected(
            f"raw frame has {len(rgb):,} bytes; expected width x height x 3 = "
            f"{width} x {height} x 3 = {width * height * 3:,}"
        )
    # A copy: the request's buffer is not ours to keep, and the policy may hold the frame.
    return np.frombuffer(rgb, dtype=np.uint8).reshape(height, width, 3).copy()


def decode_encoded(data: bytes, max_pixels: int) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise FrameRejected("frame has no image; expected JPEG/PNG bytes or a raw RGB image")
    try:
        with Image.open(io.BytesIO(data), formats=ENCODED_FORMATS) as img:
            _check_pixels(img.width, img.height, max_pixels)  # from the header alone
            rgb = img.convert("RGB")
            rgb.load()
    except FrameRejected:
        raise
    except UnidentifiedImageError:
        raise FrameRejected(
            f"frame bytes ({len(data):,}, starting {data[:8]!r}) are not a JPEG or PNG image; "
            "expected a JPEG/PNG file or a raw RGB image"
        ) from None
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise FrameRejected(
            f"frame image cannot be decoded ({type(exc).__name__}: {str(exc)[:120]}); expected "
            "a complete JPEG or PNG file"
        ) from None
    return np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))


def decode_request(request, max_pixels: int) -> np.ndarray:
    """The StepRequest's frame. Raises FrameRejected (one line) for anything undecodable."""
    kind = request.WhichOneof("image")
    if kind == "raw":
        raw = request.raw
        return decode_raw(raw.rgb, raw.width, raw.height, max_pixels)
    if kind == "encoded":
        return decode_encoded(request.encoded, max_pixels)
    raise FrameRejected("request has no frame; expected `encoded` (JPEG/PNG) or `raw` RGB")


def encode_frame(image: np.ndarray, fmt: str = "raw", quality: int = 95) -> dict:
    """StepRequest fields for ``image`` (HxWx3 uint8): raw (exact, the default), png (exact)
    or jpeg (lossy: actions may differ from a local run)."""
    from memvln_edge.serve import memvln_pb2 as pb

    if fmt == "raw":
        h, w = image.shape[:2]
        return {"raw": pb.RawImage(rgb=np.ascontiguousarray(image).tobytes(), width=w, height=h)}
    from PIL import Image

    buf = io.BytesIO()
    if fmt == "png":
        Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    elif fmt == "jpeg":
        Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    else:
        raise ValueError(f"frame format {fmt!r}; expected raw, png or jpeg")
    return {"encoded": buf.getvalue()}
