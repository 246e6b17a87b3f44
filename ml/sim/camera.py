"""The camera: exposure and white-balance jitter, defocus blur, sensor noise, encoding."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from ml.config import SimParams


def develop(
    radiance: np.ndarray, rng: np.random.Generator, sim: SimParams
) -> tuple[np.ndarray, float]:
    """Turn a (H, W, 3) float32 BGR scene (1.0 = white) into a photo.

    Applies an exposure gain in [1 - exposure_jitter, 1 + exposure_jitter], a small white-balance
    error, a Gaussian defocus of sigma in [0, blur_max] pixels and signal-dependent noise of
    ``noise_sigma`` grey levels. Returns (BGR uint8 H x W x 3, the blur sigma used).
    """
    gain = 1.0 + rng.uniform(-sim.exposure_jitter, sim.exposure_jitter)
    balance = 1.0 + rng.normal(0.0, 0.007, 3)
    img = radiance * (gain * balance * 255.0).astype(np.float32)
    sigma = float(rng.uniform(0.0, sim.blur_max))
    if sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    if sim.noise_sigma > 0:
        img += sensor_noise(img, rng, sim.noise_sigma)
    img += np.float32(0.5)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8), sigma


def sensor_noise(img: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """(H, W, 3) float32 noise of std ``sigma`` grey levels for a (H, W, 3) 0..255 image:
    full-resolution luminance noise growing with brightness (shot noise) plus coarser colour
    noise. Uniformly distributed (cheaper to draw than Gaussian, looks the same)."""
    h, w = img.shape[:2]
    level = np.sqrt(img[..., 1] * np.float32(0.8 / 255.0) + np.float32(0.2))
    luma = rng.random((h, w), dtype=np.float32) - np.float32(0.5)
    luma *= level
    luma *= np.float32(sigma * math.sqrt(12.0))
    chroma = rng.random(((h + 3) // 4, (w + 3) // 4, 3), dtype=np.float32) - np.float32(0.5)
    chroma = cv2.resize(chroma, (w, h), interpolation=cv2.INTER_LINEAR)
    chroma *= np.float32(0.8 * sigma * math.sqrt(12.0))
    chroma += luma[..., None]
    return chroma


def encode(image: np.ndarray, image_format: str, jpeg_quality: int = 92) -> bytes:
    """Encode a BGR uint8 image as ``"png"`` or ``"jpg"`` bytes (deterministic)."""
    if image_format == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    elif image_format in ("jpg", "jpeg"):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {image.shape} image as {image_format}")
    return buf.tobytes()


def write_image(path: Path, image: np.ndarray, image_format: str, jpeg_quality: int = 92) -> None:
    """Write a BGR uint8 image to ``path`` (parent folders are created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode(image, image_format, jpeg_quality))
