"""Camera model of the sequence format, in numpy.

This is the ground-segment twin of ``farnav-core``'s ``camera`` module, used by the simulator and
the evaluator. Directions are in the camera frame (+z boresight, +x along columns, +y along rows);
pixels are ``(x, y)`` = (column, row), zero-based, pixel centres at integers. Distortion
coefficients are in pixel units, applied to offsets from the principal point.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


class CameraFieldError(ValueError):
    """A ``[camera]`` value of the wrong type, length or kind; ``field`` names the key."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


_MISSING = object()


def _value(d: Mapping, key: str, default: object) -> object:
    if key in d:
        return d[key]
    if default is _MISSING:
        raise KeyError(key)
    return default


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(d: Mapping, key: str, default: object = _MISSING) -> float:
    v = _value(d, key, default)
    if not _is_number(v):
        raise CameraFieldError(key, f"{v!r} is not a number")
    return float(v)


def _integer(d: Mapping, key: str) -> int:
    v = _value(d, key, _MISSING)
    if not _is_number(v) or not float(v).is_integer():
        raise CameraFieldError(key, f"{v!r} is not a whole number of pixels")
    return int(v)


def _numbers(d: Mapping, key: str, n: int, default: object = _MISSING) -> tuple[float, ...]:
    v = _value(d, key, default)
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(map(_is_number, v)):
        raise CameraFieldError(key, f"{v!r} is not a list of {n} numbers")
    return tuple(float(x) for x in v)


@dataclass(frozen=True, kw_only=True)
class Camera:
    """Pinhole camera with pixel-unit radial and tangential distortion (spec camera model).

    Attributes:
        width: image columns, pixels.
        height: image rows, pixels.
        principal_point: (cx, cy), pixels.
        focal_length_mm: effective focal length, mm.
        pixel_size_um: pixel pitch (x, y), micrometres.
        radial: (k1, k2, k3) on r^2, r^4, r^6 with r in pixels.
        tangential: (p1, p2) with offsets in pixels.
        saturation: pixel value of full scale; intensity is value / saturation clipped to [0, 1].
    """

    width: int = 752
    height: int = 580
    principal_point: tuple[float, float] = (396.0, 289.0)
    focal_length_mm: float = 20.187
    pixel_size_um: tuple[float, float] = (8.6, 8.3)
    radial: tuple[float, float, float] = (2.6e-8, 0.0, 0.0)
    tangential: tuple[float, float] = (0.0, 0.0)
    saturation: float = 4095.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError("width and height must be positive")
        if self.focal_length_mm <= 0 or min(self.pixel_size_um) <= 0:
            raise ValueError("focal_length_mm and pixel_size_um must be positive")
        if self.saturation <= 0:
            raise ValueError("saturation must be positive")

    @classmethod
    def vbs(cls) -> Camera:
        """The VBS far range camera of the paper (Tab. 1), 12-bit."""
        return cls()

    @classmethod
    def from_dict(cls, d: Mapping) -> Camera:
        """Build from the ``[camera]`` table of ``camera.toml``.

        Raises:
            KeyError: a required key is missing (the key).
            CameraFieldError: a value of the wrong type or length (names the key).
        """
        return cls(
            width=_integer(d, "width"),
            height=_integer(d, "height"),
            principal_point=_numbers(d, "principal_point", 2),
            focal_length_mm=_number(d, "focal_length_mm"),
            pixel_size_um=_numbers(d, "pixel_size_um", 2),
            radial=_numbers(d, "radial", 3, (0.0, 0.0, 0.0)),
            tangential=_numbers(d, "tangential", 2, (0.0, 0.0)),
            saturation=_number(d, "saturation", 4095.0),
        )

    @property
    def fx(self) -> float:
        """Focal length along x, pixels."""
        return self.focal_length_mm / (self.pixel_size_um[0] * 1e-3)

    @property
    def fy(self) -> float:
        """Focal length along y, pixels."""
        return self.focal_length_mm / (self.pixel_size_um[1] * 1e-3)

    @property
    def pixel_angle_rad(self) -> tuple[float, float]:
        """Angle of one pixel at the principal point, ``(atan(1/fx), atan(1/fy))``, radians."""
        return math.atan(1.0 / self.fx), math.atan(1.0 / self.fy)

    def distort(self, xu: np.ndarray, yu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal offsets from the principal point to distorted offsets, pixels."""
        k1, k2, k3 = self.radial
        p1, p2 = self.tangential
        r2 = xu * xu + yu * yu
        k = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xu * k + 2.0 * p1 * xu * yu + p2 * (r2 + 2.0 * xu * xu)
        yd = yu * k + p1 * (r2 + 2.0 * yu * yu) + 2.0 * p2 * xu * yu
        return xd, yd

    def project(self, dirs_cam: np.ndarray) -> np.ndarray:
        """Directions (..., 3) in the camera frame to pixels (..., 2); NaN where z <= 0."""
        d = np.asarray(dirs_cam, dtype=float)
        z = d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xu = np.where(z > 0, self.fx * d[..., 0] / z, np.nan)
            yu = np.where(z > 0, self.fy * d[..., 1] / z, np.nan)
        xd, yd = self.distort(xu, yu)
        return np.stack([self.principal_point[0] + xd, self.principal_point[1] + yd], axis=-1)

    def unproject(self, pixels: np.ndarray, *, iterations: int = 20) -> np.ndarray:
        """Pixels (..., 2) to unit directions (..., 3) in the camera frame.

        Inverts the distortion by fixed-point iteration, which round-trips to far better than
        1e-3 px over the VBS image.
        """
        p = np.asarray(pixels, dtype=float)
        xd = p[..., 0] - self.principal_point[0]
        yd = p[..., 1] - self.principal_point[1]
        xu, yu = xd.copy(), yd.copy()
        for _ in range(iterations):
            xe, ye = self.distort(xu, yu)
            xu = xu - (xe - xd)
            yu = yu - (ye - yd)
        v = np.stack([xu / self.fx, yu / self.fy, np.ones_like(xu)], axis=-1)
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def in_image(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """True where a pixel position lies on the image, at least ``margin_px`` from the edge."""
        p = np.asarray(pixels, dtype=float)
        x, y = p[..., 0], p[..., 1]
        return ((x >= -0.5 + margin_px) & (x <= self.width - 0.5 - margin_px)
                & (y >= -0.5 + margin_px) & (y <= self.height - 0.5 - margin_px))
