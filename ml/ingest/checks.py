"""One image file -> a clean BGR uint8 picture, or the reason it is bad.

Order: size on disk -> header (format, pixel count *before decoding*: a decompression bomb is
refused unread, size, aspect) -> full decode (truncated / corrupt files fail here) -> EXIF
orientation applied -> any mode (16-bit, grey, palette, RGBA, CMYK, float) to 3-channel 8-bit
-> content checks on a work-size grey copy: exposure (mean grey, clipped share), one colour
(std), blur (variance of the Laplacian). Duplicates: :mod:`ml.ingest.dedup`.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image, ImageOps

from ml.config import IngestParams

FORMATS = ("JPEG", "PNG", "BMP", "TIFF", "WEBP", "MPO")


class BadImage(Exception):
    """A file that fails a check: ``check`` is a short key (decode, size, blurred ...), the
    message the one-line reason."""

    def __init__(self, check: str, reason: str) -> None:
        super().__init__(reason)
        self.check = check


@dataclass(frozen=True)
class Decoded:
    """A decoded, normalised image: ``bgr`` (H x W x 3 uint8, upright), the file's format and
    mode, and whether EXIF orientation turned it."""

    bgr: np.ndarray
    format: str
    mode: str
    exif_rotated: bool


@dataclass(frozen=True)
class Quality:
    """Content measures on the work-size grey copy (see :func:`measure`)."""

    contrast: float  # grey-level std
    brightness: float  # mean grey
    clipped: float  # share of pixels with a channel >= 254, or all channels <= 1 (the larger)
    sharpness: float  # variance of the Laplacian


def _looks_like_text(data: bytes) -> bool:
    head = data[:512]
    return bool(head) and all(b in b"\t\n\r" or 32 <= b < 127 for b in head)


def _open(data: bytes, params: IngestParams) -> Image.Image:
    """The image's header, checked before any pixel is decoded."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            image = Image.open(io.BytesIO(data), formats=FORMATS)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as err:
        raise BadImage("pixels", f"decompression bomb refused before decoding ({err})") from None
    except Exception as err:  # noqa: BLE001 - a hostile file may make a decoder raise anything
        hint = " (it is a text file)" if _looks_like_text(data) else ""
        raise BadImage("decode", f"not a decodable image: {type(err).__name__}{hint}") from None
    width, height = image.size
    if width * height > params.max_pixels:
        raise BadImage("pixels", f"{width} x {height} = {width * height} pixels is over "
                       f"ingest.max_pixels {params.max_pixels} (decompression bomb?), not decoded")
    if min(width, height) < params.min_side_px:
        raise BadImage("size", f"{width} x {height} is smaller than ingest.min_side_px "
                       f"{params.min_side_px}")
    if max(width, height) / min(width, height) > params.max_aspect:
        raise BadImage("aspect", f"{width} x {height} has an aspect over ingest.max_aspect "
                       f"{params.max_aspect}")
    return image


def _to_rgb8(image: Image.Image) -> np.ndarray:
    """Any PIL mode as RGB uint8 (16-bit scaled by 1/257, float and 32-bit stretched)."""
    mode = image.mode
    if mode.startswith("I;16") or mode in ("I", "F"):
        arr = np.asarray(image).astype(np.float64)
        if mode != "F" and arr.min() >= 0 and arr.max() <= 65535:
            grey = arr / 257.0
        else:
            lo, hi = float(arr.min()), float(arr.max())
            grey = (arr - lo) * (255.0 / max(hi - lo, 1e-9))
        grey = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=2)
    if mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in image.info):
        rgba = image.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return np.asarray(Image.alpha_composite(white, rgba).convert("RGB"))
    return np.asarray(image.convert("RGB"))


def decode(data: bytes, params: IngestParams) -> Decoded:
    """The file's bytes as an upright BGR uint8 image; :class:`BadImage` otherwise."""
    image = _open(data, params)
    fmt, mode = image.format or "?", image.mode
    try:
        image.load()
        rotated = _orientation(image) not in (0, 1)
        rgb = _to_rgb8(ImageOps.exif_transpose(image) if rotated else image)
    except Exception as err:  # noqa: BLE001 - truncated / corrupt data raise many types
        detail = str(err).splitlines()[0][:80] if str(err) else type(err).__name__
        raise BadImage("decode", f"truncated or corrupt {fmt}: {detail}") from None
    return Decoded(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), fmt, mode, rotated)


def _orientation(image: Image.Image) -> int:
    try:
        return int(image.getexif().get(0x0112, 1))
    except Exception:  # noqa: BLE001 - a broken EXIF block is no orientation
        return 1


def work_copy(bgr: np.ndarray, side_px: int) -> np.ndarray:
    """``bgr`` shrunk (INTER_AREA) so its long side is at most ``side_px``; never enlarged."""
    h, w = bgr.shape[:2]
    scale = side_px / max(h, w)
    if scale >= 1.0:
        return bgr
    return cv2.resize(bgr, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)


def measure(work: np.ndarray) -> Quality:
    """:class:`Quality` of a BGR uint8 work-size image."""
    grey = cv2.cvtColor(work, cv2.COLOR_BGR2GRAY)
    mean, std = cv2.meanStdDev(grey)
    b, g, r = cv2.split(work)
    brightest = cv2.max(cv2.max(b, g), r)
    high = float(np.count_nonzero(brightest >= 254)) / grey.size
    low = float(np.count_nonzero(brightest <= 1)) / grey.size
    sharp = float(cv2.Laplacian(grey, cv2.CV_32F).var())
    return Quality(float(std[0, 0]), float(mean[0, 0]), max(high, low), sharp)


def judge(q: Quality, params: IngestParams) -> None:
    """:class:`BadImage` naming the first content check ``q`` fails (exposure, one colour, blur)."""
    if q.brightness < params.min_brightness:
        raise BadImage("underexposed", f"underexposed (mean grey {q.brightness:.0f} < "
                       f"ingest.min_brightness {params.min_brightness})")
    if q.brightness > params.max_brightness:
        raise BadImage("overexposed", f"overexposed (mean grey {q.brightness:.0f} > "
                       f"ingest.max_brightness {params.max_brightness})")
    if q.clipped > params.max_clipped_frac:
        kind = "overexposed" if q.brightness >= 128 else "underexposed"
        raise BadImage(kind, f"{kind}: {q.clipped:.0%} of pixels clipped "
                       f"(> ingest.max_clipped_frac {params.max_clipped_frac})")
    if q.contrast < params.min_std:
        raise BadImage("one-colour", f"one colour (grey std {q.contrast:.1f} < "
                       f"ingest.min_std {params.min_std})")
    if q.sharpness < params.min_sharpness:
        raise BadImage("blurred", f"blurred (Laplacian variance {q.sharpness:.1f} < "
                       f"ingest.min_sharpness {params.min_sharpness})")
