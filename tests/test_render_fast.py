"""The fast (Rust) renderer against the numpy reference of simulate/render.py: the same noiseless
stamps, statistically the same readout (per-pixel mean and variance over seeds, hot pixels,
cosmic rays), and the same truth and star fluxes and centroids in simulated frames."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from farnav.simulate import World, override, preset_scenario
from farnav.simulate.engine import SequenceSimulator
from farnav.simulate.fast import draw_sources
from farnav.simulate.render import Sensor, add_stamps, render_stamps
from farnav.simulate.scenario import SensorConfig


@pytest.mark.parametrize("sigma, blur, defocus", [(0.9, 0.0, 0.0), (1.3, 7.5, 0.0),
                                                  (0.7, 2.0, 1.6), (1.0, 80.0, 0.0)])
def test_noiseless_stamps_equal_the_reference(sigma, blur, defocus):
    rng = np.random.default_rng(4)
    n = 40
    xs = rng.uniform(-5, 69, n)   # some beyond the borders: clipped
    ys = rng.uniform(-5, 53, n)
    ang = rng.uniform(0, 2 * np.pi, n)
    xe, ye = xs + blur * np.cos(ang), ys + blur * np.sin(ang)
    flux = rng.uniform(10, 5e4, n)
    ref = np.zeros((48, 64))
    st = render_stamps(xs, ys, xe, ye, flux, sigma, defocus)
    add_stamps(ref, st)
    fast = np.zeros((48, 64))
    peaks = draw_sources(fast, xs, ys, xe, ye, flux, sigma, defocus)
    # The fast path's tabulated erf is within 1e-10 of erf: pixels within 1e-9 of the flux.
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9 * flux.max())
    np.testing.assert_allclose(peaks, st.peaks, rtol=1e-9, atol=1e-9 * flux.max())


def _sensor(fast: bool, **cfg) -> Sensor:
    c = dataclasses.replace(SensorConfig(), **cfg)
    return Sensor(c, 40, 30, 4095.0, np.random.default_rng(11), fast=fast)


@pytest.mark.parametrize("cfg", [{}, {"vignetting": 0.4, "gradient_dn": 30.0, "glow_dn": 20.0,
                                      "gain_dn_per_e": 2.5, "read_noise_dn": 4.0}])
def test_the_readout_has_the_reference_mean_and_variance_per_pixel(cfg):
    cfg = {"cosmic_rays_per_frame": 0.0, **cfg}
    ref, fast = _sensor(False, **cfg), _sensor(True, **cfg)
    np.testing.assert_array_equal(ref.hot_x, fast.hot_x)  # fixed defects: same draw
    signal = np.zeros((30, 40))
    draw_sources(signal, np.array([12.3, 30.0]), np.array([9.6, 20.2]),
                 np.array([12.3, 31.0]), np.array([9.6, 21.0]), np.array([3000.0, 800.0]), 0.9)
    n = 600
    a = np.stack([ref.read_out(signal, 0.7, np.random.default_rng([1, k])) for k in range(n)])
    b = np.stack([fast.read_out(signal, 0.7, np.random.default_rng([2, k])) for k in range(n)])
    a, b = a.astype(float), b.astype(float)
    var = a.var(axis=0) + 1e-9
    # Mean: within 5.5 standard errors per pixel. The log of the ratio of two variance
    # estimates of 600 samples each scatters by sqrt(2 * 2 / 600) = 8.2 % rms and is
    # symmetric (the ratio itself is skewed): within 6 of those per pixel, the largest of 1200
    # pixels being beyond that once in about 10^6 trials; and the ratio of the mean variances
    # over the 1200 pixels within 2 %.
    z = (a.mean(0) - b.mean(0)) / np.sqrt((a.var(0) + b.var(0)) / n + 1e-12)
    assert np.abs(z).max() < 5.5
    assert np.abs(np.log((b.var(axis=0) + 1e-9) / var)).max() < 6.0 * np.sqrt(4 / n)
    assert abs(b.var(axis=0).mean() / var.mean() - 1) < 0.02
    # The same hot pixels at the same level (plus noise).
    hot = (ref.hot_y, ref.hot_x)
    np.testing.assert_allclose(b.mean(0)[hot], a.mean(0)[hot], rtol=0.01)


def test_cosmic_rays_hit_as_often_and_as_hard():
    cfg = {"cosmic_rays_per_frame": 3.0, "n_hot_pixels": 0}
    ref, fast = _sensor(False, **cfg), _sensor(True, **cfg)
    signal = np.zeros((30, 40))
    n = 300
    a = np.stack([ref.read_out(signal, 0.5, np.random.default_rng([3, k])) for k in range(n)])
    b = np.stack([fast.read_out(signal, 0.5, np.random.default_rng([4, k])) for k in range(n)])
    ha, hb = (a > 300).sum(axis=(1, 2)), (b > 300).sum(axis=(1, 2))
    assert abs(ha.mean() - hb.mean()) < 5 * np.sqrt((ha.var() + hb.var()) / n)
    assert abs(a[a > 300].mean() / b[b > 300].mean() - 1) < 0.05


def test_the_fast_renderer_is_reproducible_and_seeded():
    s = _sensor(True, cosmic_rays_per_frame=2.0)
    sig = np.zeros((30, 40))
    x = s.read_out(sig, 0.5, np.random.default_rng(5))
    y = s.read_out(sig, 0.5, np.random.default_rng(5))
    z = s.read_out(sig, 0.5, np.random.default_rng(6))
    assert x.dtype == np.uint16 and x.shape == (30, 40)
    np.testing.assert_array_equal(x, y)
    assert (x != z).any()


def _frame_signals(fast: bool, k: int = 3):
    sc = override(preset_scenario("far-16km"), n_frames=6)
    world = World(sc, fast_render=fast)
    sim = SequenceSimulator(world, 0)
    captured = {}
    real = world.sensor.read_out

    def spy(signal, e, rng):
        # A numpy image (reference) or the fast renderer's canvas.
        captured["signal"] = signal.copy() if isinstance(signal, np.ndarray) else signal.signal()
        captured["e"] = e
        return real(signal, e, rng)

    world.sensor.read_out = spy
    img, info = sim.render(k)
    return sim, img, info, captured


def test_simulated_frames_have_the_same_truth_stars_fluxes_and_centroids():
    ref_sim, ref_img, ref_info, ref_cap = _frame_signals(False)
    fast_sim, fast_img, fast_info, fast_cap = _frame_signals(True)
    assert ref_sim.truth_row(3, "f", ref_info) == fast_sim.truth_row(3, "f", fast_info)
    np.testing.assert_allclose(fast_cap["signal"], ref_cap["signal"], rtol=1e-8, atol=1e-6)
    # Star images of the noisy frames: flux and centroid in windows around the brightest stars.
    sig = ref_cap["signal"]
    e = ref_cap["e"]
    sensor = ref_sim.w.sensor
    bg = sensor.cfg.bias_dn + sensor.background_rate() * e
    order = np.argsort(sig.ravel())[::-1]
    centres = []
    for idx in order:
        y, x = divmod(int(idx), sig.shape[1])
        if 6 <= x < sig.shape[1] - 6 and 6 <= y < sig.shape[0] - 6 and \
                all(abs(x - cx) > 12 or abs(y - cy) > 12 for cx, cy in centres):
            centres.append((x, y))
        if len(centres) == 5:
            break
    yy, xx = np.mgrid[-5:6, -5:6]
    for x, y in centres:
        win = (slice(y - 5, y + 6), slice(x - 5, x + 6))
        stats = []
        for img in (ref_img, fast_img, sig + bg):
            w = img[win].astype(float) - bg
            f = w.sum()
            stats.append((f, (w * xx).sum() / f, (w * yy).sum() / f))
        (fr, xr, yr), (ff, xf, yf), (ft, xt, yt) = stats
        noise = np.sqrt(ft + 121 * (sensor.cfg.read_noise_dn ** 2 + sensor.background_rate() * e))
        assert abs(ff - ft) < 5 * noise and abs(fr - ft) < 5 * noise
        tol = 5 * noise / ft * 3.0 + 0.02
        assert abs(xf - xt) < tol and abs(yf - yt) < tol
        assert abs(xr - xt) < tol and abs(yr - yt) < tol


def test_the_batched_aberration_fit_is_align_vectors_per_frame():
    """The simulator fits every frame's aberration rotation with one batched SVD; against
    ``Rotation.align_vectors`` of the apparent (``erfa.ab``) on the geometric directions."""
    import erfa
    from scipy.spatial.transform import Rotation

    from farnav.simulate.engine import SequenceSimulator, World
    from farnav.simulate.orbit import aberration_velocity
    from farnav.simulate.scenario import preset_scenario

    sim = SequenceSimulator(World(preset_scenario("far-16km"), fast_render=True), 0)
    g = sim.geom
    d_cam = sim.w.aberration_grid_cam()
    for k in (0, 77, sim.n_frames - 1):
        rc = Rotation.from_quat(sim.cam_quat[k])
        v = aberration_velocity(g.v_earth[k], g.v_c[k])
        app = erfa.ab(rc.inv().apply(d_cam), v, g.sun_dist_au[k], np.sqrt(1 - v @ v))
        ref, _ = Rotation.align_vectors(rc.apply(app), d_cam)
        got = Rotation.from_quat(sim._aberration_rotation(k))
        assert (got * ref.inv()).magnitude() < 1e-13
        assert ref.magnitude() > 1e-5  # about 20 arcsec: a real rotation, not the identity


def test_the_canvas_gives_the_frames_of_a_fresh_image_and_is_cleared():
    """The fast renderer's SimCanvas (kept between frames, only drawn blocks read and zeroed)
    against drawing into a zeroed array and reading that out, with the same seeds."""
    s = _sensor(True, cosmic_rays_per_frame=2.0)
    canvas = s.canvas()
    for k in range(4):
        xs = np.array([3.0 + 7 * k, 30.5, -1.0, 38.7])
        ys = np.array([4.0, 12.2 + k, 28.9, 1.0])
        flux = np.array([800.0, 60.0, 300.0, 20.0 * (k + 1)])
        arr = np.zeros((30, 40))
        pa = s.draw(arr, xs, ys, xs + 1.5, ys + 0.3, flux, 0.9)
        pc = s.draw(canvas, xs, ys, xs + 1.5, ys + 0.3, flux, 0.9)
        np.testing.assert_array_equal(pa, pc)
        np.testing.assert_array_equal(canvas.signal(), arr)
        a = s.read_out(arr, 0.5, np.random.default_rng([9, k]))
        b = s.read_out(canvas, 0.5, np.random.default_rng([9, k]))
        np.testing.assert_array_equal(a, b)
        assert not canvas.signal().any()


def test_stars_near_the_boresight_are_those_of_a_full_catalog_scan():
    world = World(preset_scenario("far-16km"))
    rng = np.random.default_rng(5)
    bore = rng.normal(size=3)
    for _ in range(300):
        # Small steps (the cached cone is reused) and occasional jumps (it is rebuilt).
        step = rng.normal(size=3) * (0.3 if rng.uniform() < 0.1 else 0.01)
        bore = (bore + step) / np.linalg.norm(bore + step)
        full = np.flatnonzero(world.star_los @ bore > world.cos_fov)
        np.testing.assert_array_equal(world.stars_near(bore), full)


@pytest.mark.parametrize("x0, y0", [(5, 7), (-4, -3), (36, 26), (-9, 2), (41, 0)])
def test_a_patch_on_the_canvas_is_the_reference_add_and_is_read_out(x0, y0):
    """Sensor.add_patch onto the SimCanvas (clipped, its blocks marked) against slicing it into
    an array: the same signal, and the same frame as reading out that array."""
    patch = np.random.default_rng(3).uniform(0.0, 3000.0, (6, 9))
    ref, fast = _sensor(False), _sensor(True)
    arr = ref.canvas()
    ref.add_patch(arr, patch, x0, y0)
    canvas = fast.canvas()
    fast.add_patch(canvas, patch, x0, y0)
    np.testing.assert_array_equal(canvas.signal(), arr)
    inside = patch[max(0, -y0):max(0, 30 - y0), max(0, -x0):max(0, 40 - x0)]
    assert arr.sum() == pytest.approx(inside.sum())
    a = fast.read_out(arr, 0.5, np.random.default_rng(8))
    b = fast.read_out(canvas, 0.5, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not canvas.signal().any()


def test_a_bad_patch_is_an_input_error_and_changes_nothing():
    from farnav import _core
    from farnav.errors import InputError

    canvas = _core.SimCanvas(20, 10)
    with pytest.raises(InputError, match="C-contiguous"):
        canvas.add_patch(np.ones((4, 6))[:, ::2], 0, 0)
    with pytest.raises(InputError, match="patch value"):
        canvas.add_patch(np.array([[1.0, np.nan]]), 0, 0)
    with pytest.raises(TypeError):
        canvas.add_patch(np.ones((2, 2), np.float32), 0, 0)
    assert not canvas.signal().any()
    canvas.add_patch(np.ones((3, 4)), 18, -1)               # clipped to 2 x 2
    assert canvas.signal().sum() == 4.0 and canvas.signal()[0:2, 18:20].sum() == 4.0


def test_simulate_with_the_fast_renderer_writes_the_same_sequence_but_its_images(tmp_path):
    from farnav.cli import main
    from farnav.frames import read_frame

    ref, fast = tmp_path / "ref", tmp_path / "fast"
    args = ["-q", "simulate", "--preset", "far-16km", "--frames", "4"]
    assert main([*args, str(ref)]) == 0
    assert main([*args, "--renderer", "fast", str(fast)]) == 0
    for name in ("truth.csv", "telemetry.csv", "camera.toml", "scenario.toml"):
        assert (ref / name).read_bytes() == (fast / name).read_bytes(), name
    a, b = read_frame(ref / "frames" / "000002.png"), read_frame(fast / "frames" / "000002.png")
    assert a.shape == b.shape and a.dtype == b.dtype and not np.array_equal(a, b)
    # The same scene under independent noise: the same background level, and the pixels agree
    # where the stars and the target are (correlation about 0.8; noise alone gives 0).
    assert abs(float(np.median(a)) - float(np.median(b))) <= 1.0
    assert np.corrcoef(a.ravel().astype(float), b.ravel().astype(float))[0, 1] > 0.6
