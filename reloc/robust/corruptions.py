"""Deterministic, seeded image corruptions with severity levels 1-5.

Every corruption is a function ``f(image, severity, rng) -> image`` on an RGB uint8 (H, W, 3) array; it
keeps shape and dtype, and a given rng state always gives the same output. Strength grows with
severity; sizes (blur lengths, streaks) scale with the image so a level means the same at any
resolution. Photometric ones work in linear light where physics does (exposure, noise, haze).

``zoom`` is the geometric one: a different focal length and an off-centre sensor crop, so it also
changes the intrinsics; ``corrupt`` returns the adjusted intrinsics next to the image.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

import cv2
import numpy as np

from reloc.datasets import Intrinsics
from reloc.errors import ConfigError

SEVERITIES = (1, 2, 3, 4, 5)


# ----------------------------------------------------------------------------- helpers
def _check(image: np.ndarray, severity: int) -> None:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an RGB uint8 (H, W, 3) image, got {image.dtype} {image.shape}")
    if severity not in SEVERITIES:
        raise ValueError(f"severity must be one of {SEVERITIES}, got {severity!r}")


def _level(values: tuple[float, ...], severity: int) -> float:
    return values[severity - 1]


def _to_float(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float32) / 255.0


def _to_uint8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)


def _filter(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    return cv2.filter2D(image, -1, kernel.astype(np.float32), borderType=cv2.BORDER_REFLECT)


def _smooth_field(
    shape: tuple[int, int], rng: np.random.Generator, cells: tuple[int, int] = (6, 10)
) -> np.ndarray:
    """Low-frequency noise in [-1, 1] (fog patches): a coarse random grid upsampled smoothly."""
    coarse = rng.uniform(-1.0, 1.0, size=cells).astype(np.float32)
    return np.clip(cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC), -1.0, 1.0)


def _sensor_noise(
    linear: np.ndarray, photons: float, read_noise: float, rng: np.random.Generator
) -> np.ndarray:
    """Shot noise (Gaussian approximation of Poisson for ``photons`` at full scale) plus read noise."""
    sigma = np.sqrt(np.maximum(linear, 0.0) / photons + read_noise**2)
    return linear + sigma * rng.standard_normal(linear.shape).astype(np.float32)


# ----------------------------------------------------------------------------- blur
def motion_kernel(length: float, angle_deg: float) -> np.ndarray:
    """A normalised line of ``length`` pixels at ``angle_deg``, drawn anti-aliased at 4x and reduced."""
    size = int(np.ceil(length)) | 1
    up = 4
    canvas = np.zeros((size * up, size * up), np.float32)
    c = (size * up - 1) / 2.0
    dx, dy = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    half = (length * up - up) / 2.0
    p0 = (round((c - half * dx) * 16), round((c - half * dy) * 16))
    p1 = (round((c + half * dx) * 16), round((c + half * dy) * 16))
    cv2.line(canvas, p0, p1, 1.0, thickness=up, lineType=cv2.LINE_AA, shift=4)
    kernel = cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA)
    return kernel / kernel.sum()


def disk_kernel(radius: float) -> np.ndarray:
    """A normalised disk (defocus point-spread function), anti-aliased by 8x supersampling."""
    size = 2 * int(np.ceil(radius)) + 1
    up = 8
    coords = (np.arange(size * up) + 0.5) / up - size / 2.0
    inside = (coords[None, :] ** 2 + coords[:, None] ** 2) <= radius**2
    kernel = inside.reshape(size, up, size, up).mean(axis=(1, 3)).astype(np.float32)
    return kernel / kernel.sum()


def motion_blur(image: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
    """Camera shake: a linear kernel of growing length (1.5 % to 12 % of the short side), random angle."""
    _check(image, severity)
    length = max(2.0, _level((0.015, 0.03, 0.05, 0.08, 0.12), severity) * min(image.shape[:2]))
    return _filter(image, motion_kernel(length, rng.uniform(0.0, 180.0)))


def defocus_blur(image: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
    """Out of focus: a disk of radius 0.6 % to 4.5 % of the short side (rng unused: no randomness)."""
    _check(image, severity)
    radius = max(1.0, _level((0.006, 0.012, 0.02, 0.03, 0.045), severity) * min(image.shape[:2]))
    return _filter(image, disk_kernel(radius))


# ----------------------------------------------------------------------------- lighting
def dusk(image: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
    """Evening: less light (exposure x0.6 to x0.15), warmer colour temperature, a little sensor noise."""
    _check(image, severity)
    exposure = _level((0.6, 0.45, 0.32, 0.22, 0.15), severity)
    t = severity / 5.0
    warm = np.array([1.0, 1.0 - 0.25 * t, 1.0 - 0.55 * t], np.float32)  # less blue, some less green
    lin = srgb_to_linear(_to_float(image)) * exposure * warm
    lin = _sensor_noise(lin, photons=4000.0 * exposure, read_noise=0.001, rng=rng)
    return _to_uint8(linear_to_srgb(lin))


def night(image: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
    """Night: very little light (exposure x0.08 to x0.01) partly made up by camera gain, so the mean
    brightness drops while the noise grows; colours desaturate towards a cool cast."""
    _check(image, severity)
    exposure = _level((0.08, 0.05, 0.03, 0.018, 0.01), severity)
    gain = _level((4.0, 5.0, 6.0, 7.0, 8.0), severity)
    lin = srgb_to_linear(_to_float(image))
    grey = lin @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    t = 0.4 + 0.1 * severity  # dim light: rods see no colour; a bluish moonlight cast
    lin = (1 - t) * lin + t * grey[..., None] * np.array([0.8, 0.95, 1.25], np.float32)
    lin = lin * exposure
    lin = _sensor_noise(lin, photons=4000.0 * exposure, read_noise=0.0004, rng=rng) * gain
    return _to_uint8(linear_to_srgb(lin))


# ----------------------------------------------------------------------------- weather
def fog(image: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
    """Fog / haze: I = J t + A (1 - t), t = exp(-beta d), with a pseudo-depth d that grows towards the
    top of the frame (the horizon is usually far) and drifts in patches (smooth random field)."""
    _check(image, severity)
    h, w = image.shape[:2]
    beta = _level((0.35, 0.7, 1.1, 1.6, 2.3), severity)
    depth = np.linspace(1.0, 0.5, h, dtype=np.float32)[:, None] + 0.15 * _smooth_field((h, w), rng)
    t = np.exp(-beta * np.clip(depth, 0.2, 1.3))[..., None]
    airlight = np.array([0.82, 0.84, 0.87], np.float32)
    lin = srgb_to_linear(_to_float(image)) * t + srgb_to_linear(airlight) * (1.0 - t)
    return _to_uint8(linear_to_srgb(lin))


def rain(image: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
    """Rain: bright, slightly blurred streaks at a common wind angle (more and longer with severity),
    over a scene dimmed and hazed by the rain."""
    _check(image, severity)
    h, w = image.shape[:2]
    count = int(_level((40, 90, 160, 250, 380), severity) * h * w / (480 * 270))
    length = _level((0.04, 0.05, 0.065, 0.08, 0.1), severity) * h
    wind = rng.normal(0.0, 12.0)
    layer = np.zeros((h, w), np.float32)
    for _ in range(count):
        x, y = rng.uniform(0, w), rng.uniform(-0.1 * h, h)
        a = np.radians(90.0 + wind + rng.normal(0.0, 3.0))
        n = length * rng.uniform(0.5, 1.0)
        p0 = (round(x * 16), round(y * 16))
        p1 = (round((x + n * np.cos(a)) * 16), round((y + n * np.sin(a)) * 16))
        cv2.line(layer, p0, p1, float(rng.uniform(0.5, 1.0)), thickness=1, lineType=cv2.LINE_AA, shift=4)
    layer = cv2.GaussianBlur(layer, (3, 3), 0.8)[..., None]
    x = _to_float(image)
    dim = 1.0 - 0.05 * severity
    x = x * dim + (1.0 - dim) * 0.55  # wet haze: lower contrast
    alpha = 0.75
    return _to_uint8(x * (1.0 - alpha * layer) + alpha * layer * 0.9)


# ----------------------------------------------------------------------------- compression
def jpeg(image: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
    """JPEG compression at quality 50, 25, 15, 10, 6 (rng unused: no randomness)."""
    _check(image, severity)
    quality = int(_level((50, 25, 15, 10, 6), severity))
    _, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- another lens
def zoom_transform(shape: tuple[int, ...], severity: int, rng: np.random.Generator) -> np.ndarray:
    """The 2x3 affine map from original to new pixel coordinates (continuous, COLMAP convention) of a
    lens with 1.1x to 1.85x the focal length whose sensor is off-centre by up to half the free margin."""
    h, w = shape[:2]
    z = _level((1.1, 1.25, 1.4, 1.6, 1.85), severity)
    crop_w, crop_h = w / z, h / z
    x0 = (w - crop_w) / 2 * (1.0 + 0.5 * rng.uniform(-1.0, 1.0))
    y0 = (h - crop_h) / 2 * (1.0 + 0.5 * rng.uniform(-1.0, 1.0))
    return np.array([[z, 0.0, -z * x0], [0.0, z, -z * y0]])


def warp_affine(image: np.ndarray, pixel_map: np.ndarray) -> np.ndarray:
    """Resample ``image`` under a continuous-coordinate affine map (pixel centres at +0.5)."""
    m = pixel_map.copy()
    # OpenCV indexes pixel centres at integers: conjugate by the half-pixel shift.
    m[:, 2] += m[:, :2].sum(axis=1) * 0.5 - 0.5
    h, w = image.shape[:2]
    return cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def zoom(image: np.ndarray, severity: int, rng: np.random.Generator) -> np.ndarray:
    """Another lens and sensor: a longer focal length and an off-centre crop, at the same image size."""
    _check(image, severity)
    return warp_affine(image, zoom_transform(image.shape, severity, rng))


def transform_intrinsics(intr: Intrinsics, pixel_map: np.ndarray) -> Intrinsics:
    """Intrinsics after an axis-aligned pixel map u' = a u + b (same image size)."""
    (ax, _, bx), (_, ay, by) = pixel_map
    return Intrinsics(
        intr.fx * ax, intr.fy * ay, intr.cx * ax + bx, intr.cy * ay + by, intr.width, intr.height
    )


# ----------------------------------------------------------------------------- registry
CORRUPTIONS: dict[str, Callable[[np.ndarray, int, np.random.Generator], np.ndarray]] = {
    "motion_blur": motion_blur,
    "defocus_blur": defocus_blur,
    "dusk": dusk,
    "night": night,
    "fog": fog,
    "rain": rain,
    "jpeg": jpeg,
    "zoom": zoom,
}
ALIASES = {
    "blur": "motion_blur",
    "defocus": "defocus_blur",
    "haze": "fog",
    "intrinsics": "zoom",
    "lens": "zoom",
}


def resolve_corruptions(spec: str) -> list[str]:
    """``"all"``, ``"none"`` (clean images only) or a comma list (aliases allowed: blur, defocus, haze,
    intrinsics) -> canonical names."""
    if spec.strip() == "all":
        return list(CORRUPTIONS)
    if spec.strip() == "none":
        return []
    names = []
    for raw in (s.strip() for s in spec.split(",")):
        if not raw:
            continue
        name = ALIASES.get(raw, raw)
        if name not in CORRUPTIONS:
            raise ConfigError(
                f"unknown corruption {raw!r}; expected 'all', 'none' or some of "
                f"{', '.join(CORRUPTIONS)} (aliases: {', '.join(ALIASES)})"
            )
        if name not in names:
            names.append(name)
    if not names:
        raise ConfigError("no corruption named")
    return names


def parse_levels(spec: str) -> list[int]:
    """``"1-5"``, ``"1,3,5"`` -> sorted severities."""
    levels: set[int] = set()
    try:
        for part in (p.strip() for p in spec.split(",") if p.strip()):
            lo, _, hi = part.partition("-")
            levels.update(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise ConfigError(f"bad severity list {spec!r}; expected e.g. '1-5' or '1,3,5'") from None
    if not levels or not levels <= set(SEVERITIES):
        raise ConfigError(f"severities must be within {SEVERITIES[0]}-{SEVERITIES[-1]}, got {spec!r}")
    return sorted(levels)


def frame_rng(seed: int, name: str, severity: int, index: int) -> np.random.Generator:
    """The rng of one frame of one clip: the same (seed, corruption, level, frame) gives the same image."""
    return np.random.default_rng([seed, zlib.crc32(name.encode()), severity, index])


def corrupt(
    name: str,
    image: np.ndarray,
    severity: int,
    rng: np.random.Generator,
    intrinsics: Intrinsics | None = None,
) -> tuple[np.ndarray, Intrinsics | None]:
    """Apply canonical corruption ``name``; returns the image and the intrinsics of the corrupted image."""
    if name not in CORRUPTIONS:
        raise ValueError(f"unknown corruption {name!r}")
    if name != "zoom" or intrinsics is None:
        return CORRUPTIONS[name](image, severity, rng), intrinsics
    _check(image, severity)
    pixel_map = zoom_transform(image.shape, severity, rng)
    scaled = intrinsics.scaled_to(image.shape[1], image.shape[0])
    return warp_affine(image, pixel_map), transform_intrinsics(scaled, pixel_map)
