"""Random calls through the Python API (``farnav._core`` and ``farnav.pipeline``): any shape,
dtype, layout, NaN, inf, extreme times, quaternions and velocities give a result or a
``FarnavError``, never another exception or a crash. Seeded, a few seconds."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from farnav.camera import Camera
from farnav.config import PipelineConfig
from farnav.errors import FarnavError

pytestmark = pytest.mark.skipif(importlib.util.find_spec("farnav._core") is None,
                                reason="farnav._core (Rust extension) not built")

N_CALLS = 3000
W, H = 48, 40

_SPECIAL = (np.nan, np.inf, -np.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e-300)
_DTYPES = (np.uint8, np.uint16, np.float32, np.float64, np.int16, np.int32, np.uint32, np.int8,
           np.bool_, np.complex64)


def _float(rng: np.random.Generator, scale: float) -> float:
    if rng.random() < 0.25:
        return float(rng.choice(_SPECIAL))
    return float(rng.normal(0.0, scale))


def _vector(rng: np.random.Generator, n: int, scale: float):
    kind = rng.integers(8)
    if kind == 0:
        return None
    if kind == 1:
        return [_float(rng, scale) for _ in range(int(rng.integers(0, 7)))]  # any length
    if kind == 2:
        return np.array([_float(rng, scale) for _ in range(n)], dtype=np.float32)
    if kind == 3:
        return "abc"
    if kind == 4:
        return np.zeros((2, n))
    return np.array([_float(rng, scale) for _ in range(n)])


def _image(rng: np.random.Generator):
    shape_kind = rng.integers(10)
    if shape_kind == 0:
        shape = tuple(int(v) for v in rng.integers(0, 60, size=int(rng.integers(0, 4))))
    elif shape_kind == 1:
        shape = (int(rng.integers(0, 60)), int(rng.integers(0, 60)))
    else:
        shape = (H, W)
    dtype = _DTYPES[int(rng.integers(len(_DTYPES)))] if rng.random() < 0.3 else \
        (np.uint8, np.uint16, np.float32)[int(rng.integers(3))]
    img = (rng.random(shape) * 4000).astype(dtype)
    if np.issubdtype(img.dtype, np.floating) and img.size and rng.random() < 0.4:
        flat = img.reshape(-1)
        k = int(rng.integers(1, 6))
        flat[rng.integers(0, flat.size, size=k)] = rng.choice([np.nan, np.inf, -np.inf, -5.0], k)
    if img.ndim and img.size and rng.random() < 0.3:
        # Bright spots, so that clusters, tracks and stars happen.
        for _ in range(int(rng.integers(1, 12))):
            idx = tuple(int(rng.integers(0, s)) for s in img.shape)
            img[idx] = 100 if img.dtype in (np.uint8, np.int8, np.bool_) else 3000
    layout = rng.integers(6)
    if layout == 0 and img.ndim == 2 and img.shape[1] > 1:
        img = img[:, ::2]  # strided
    elif layout == 1 and img.ndim == 2:
        img = np.asfortranarray(img)
    elif layout == 2 and img.ndim == 2:
        img = img.T
    elif layout == 3:
        img = img.tolist() if img.size < 50 else img
    return img


def _processor(rng: np.random.Generator):
    from farnav import _core

    cam = _core.CameraModel(W, H, [W / 2, H / 2], 0.5, [10.0, 10.0], [0.0, 0.0, 0.0],
                            [0.0, 0.0], 4095.0)
    n = 40
    cat = _core.StarCatalog(rng.uniform(0, 2 * math.pi, n), rng.uniform(-1.5, 1.5, n),
                            rng.uniform(0, 7, n), np.arange(1, n + 1, dtype=np.uint32))
    cfg = _core.default_config(("robust", "paper")[int(rng.integers(2))])
    caps = {"max_clusters": int(rng.integers(1, 40)), "max_runs": int(rng.integers(1, 400)),
            "max_stars": int(rng.integers(1, 40)), "max_hot": int(rng.integers(1, 10))}
    return _core.FrameProcessor(cfg, cam, cat, np.array([0.0, 0.0, 0.0, 1.0]), caps)


def _check(r) -> None:
    assert r.status in ("target", "no_target", "empty")
    for q in (r.q_cam_from_j2000, r.q_cam_from_body, r.q_aberration):
        assert np.all(np.isfinite(q))
    if r.target_found:
        assert np.all(np.isfinite(r.los_j2000)) and math.isfinite(r.target_x)


def _one_call(rng: np.random.Generator, state: dict) -> None:
    from farnav import _core
    from farnav.pipeline import Pipeline

    kind = rng.integers(10)
    if kind == 0 or "fp" not in state:
        state["fp"] = _processor(rng)
        state["t"] = 0.0
    fp = state["fp"]
    if kind == 1:
        fp.set_hotspots(_vector(rng, 2, 20.0) if rng.random() < 0.5
                        else rng.normal(20, 30, size=(int(rng.integers(0, 30)), 2)))
        return
    if kind == 2:
        fp.reset()
        return
    if kind == 3:
        _core.CameraModel(int(rng.integers(-2, 3000)), int(rng.integers(-2, 3000)),
                          _vector(rng, 2, 300.0), _float(rng, 20.0), _vector(rng, 2, 8.0),
                          _vector(rng, 3, 1e-8), _vector(rng, 2, 1e-6), _float(rng, 4000.0))
        return
    if kind == 4:
        cfg = PipelineConfig.for_mode("robust").to_core_dict()
        table = ("detect", "track", "starid", "target", "attitude")[int(rng.integers(5))]
        key = list(cfg[table])[int(rng.integers(len(cfg[table])))]
        values = [_float(rng, 5.0), -1, 2**40, "x", None, True, [1.0]]
        cfg[table][key] = values[int(rng.integers(len(values)))]
        _core.resolve_config(cfg)
        return
    if kind == 5:
        pipe = Pipeline(PipelineConfig.for_mode("paper"),
                        Camera(width=W, height=H, principal_point=(W / 2, H / 2),
                               focal_length_mm=0.5, pixel_size_um=(10.0, 10.0)),
                        _Stars(rng), _vector(rng, 4, 1.0))
        _check(pipe.process(_image(rng), _float(rng, 1e9), _vector(rng, 4, 1.0),
                            _vector(rng, 3, 1e4)))
        return
    # process_frame: mostly increasing times, sometimes anything.
    if rng.random() < 0.7:
        state["t"] += float(rng.uniform(0.01, 10.0))
        t = state["t"]
    else:
        t = _float(rng, 1e12)
    q = _vector(rng, 4, 1.0) if rng.random() < 0.4 else \
        np.array([0.0, 0.0, math.sin(t % 1.0 * 1e-3), math.cos(t % 1.0 * 1e-3)])
    v = _vector(rng, 3, 1e4) if rng.random() < 0.5 else None
    _check(fp.process_frame(_image(rng), t, q, v))


class _Stars:
    def __init__(self, rng: np.random.Generator):
        n = int(rng.integers(0, 20))
        self.hip = np.arange(1, n + 1, dtype=np.uint32)
        self.ra_rad = rng.uniform(0, 2 * math.pi, n)
        self.dec_rad = rng.uniform(-1.5, 1.5, n)
        self.mag = rng.uniform(-1, 8, n)


def test_random_api_calls_raise_only_farnav_errors():
    rng = np.random.default_rng(20261222)
    state: dict = {}
    outcomes = {"ok": 0, "farnav_error": 0}
    for i in range(N_CALLS):
        try:
            with np.errstate(all="ignore"):  # the generator's own casts of 1e308 to float32
                _one_call(rng, state)
            outcomes["ok"] += 1
        except FarnavError:
            outcomes["farnav_error"] += 1
        except Exception as exc:  # noqa: BLE001 - the point of the test
            raise AssertionError(f"call {i}: {type(exc).__name__}: {exc}") from exc
    # Both outcomes must be common, or the generator tests nothing.
    assert outcomes["ok"] > N_CALLS // 10 and outcomes["farnav_error"] > N_CALLS // 10, outcomes
