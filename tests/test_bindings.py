"""The binding layer ``farnav._core``: array intake, error classes and messages, the config dict,
GIL release and result objects."""

import sys
import threading
import time
import tracemalloc

import numpy as np
import pytest

_core = pytest.importorskip("farnav._core", reason="the Rust extension is not built")

import farnav  # noqa: E402
from farnav.errors import ConfigError, CoreError, FarnavError, FrameError, InputError  # noqa: E402

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
# Above the 100-count background of _stars_image in 12-bit intensity.
FIXED = {"threshold": "fixed", "i1": 0.04, "i2": 0.08, "subtract_background": False}


def _catalog(n=400, seed=0):
    rng = np.random.default_rng(seed)
    ra = rng.uniform(0.0, 2.0 * np.pi, n)
    dec = np.arcsin(rng.uniform(-1.0, 1.0, n))
    return _core.StarCatalog(ra, dec, rng.uniform(2.0, 7.0, n), np.arange(1, n + 1))


def _stars_image(shape=(580, 752), n=30, seed=1, dtype=np.uint16, peak=3000.0):
    rng = np.random.default_rng(seed)
    img = rng.normal(100.0, 3.0, shape)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    for x0, y0 in rng.uniform([10, 10], [shape[1] - 10, shape[0] - 10], (n, 2)):
        sl = (slice(int(y0) - 5, int(y0) + 6), slice(int(x0) - 5, int(x0) + 6))
        img[sl] += peak * np.exp(-((xx[sl] - x0) ** 2 + (yy[sl] - y0) ** 2) / (2 * 1.2**2))
    return np.clip(img, 0, 4095).astype(dtype)


def _processor(config=None, camera=None):
    return _core.FrameProcessor(config, camera or _core.CameraModel.vbs(), _catalog(), IDENTITY)


# ---- images -----------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype,fix", [(np.float64, "astype(np.float32)"),
                                       (np.int32, "astype(np.float32)"),
                                       (np.int16, "astype(np.uint16)"),
                                       (np.uint32, "astype(np.float32)"),
                                       (np.bool_, "astype(np.uint16)"),
                                       (np.complex64, "astype(np.float32)")])
def test_image_of_wrong_dtype_is_refused_with_the_fix(dtype, fix):
    img = np.zeros((20, 30), dtype)
    with pytest.raises(FrameError, match="uint8, uint16 or float32") as e:
        _core.detect(img, 1.0)
    assert np.dtype(dtype).name in str(e.value) or np.dtype(dtype).str in str(e.value)
    assert fix in str(e.value)
    assert e.value.field == "image"


def test_big_endian_image_is_refused_naming_byte_order():
    with pytest.raises(FrameError, match="native byte order.*astype\\(np.uint16\\)"):
        _core.detect(np.zeros((20, 30), ">u2"), 4095.0)


@pytest.mark.parametrize("shape", [(30,), (4, 20, 30), (1, 2, 3, 4)])
def test_image_that_is_not_2d_is_refused(shape):
    with pytest.raises(FrameError, match="2-D"):
        _core.detect(np.zeros(shape, np.float32), 1.0)


def test_image_that_is_not_an_array_is_refused():
    with pytest.raises(FrameError, match=r"np\.asarray"):
        _core.detect([[0.0, 1.0], [2.0, 3.0]], 1.0)


@pytest.mark.parametrize("make", [lambda a: a.T, lambda a: a[:, ::2], lambda a: a[::-1],
                                  lambda a: np.asfortranarray(a)])
def test_non_contiguous_image_is_refused_with_the_fix(make):
    img = make(np.zeros((40, 60), np.float32))
    with pytest.raises(FrameError, match=r"not C-contiguous.*np\.ascontiguousarray\(image\)"):
        _core.detect(img, 1.0, FIXED)


def test_empty_image_is_refused():
    with pytest.raises(FrameError, match="empty"):
        _core.detect(np.zeros((0, 10), np.float32), 1.0)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_row_window_of_a_larger_array_is_read_in_place(dtype):
    img = _stars_image(dtype=np.float32, peak=150.0 if dtype == np.uint8 else 3000.0)
    img = np.clip(img, 0, 255 if dtype == np.uint8 else 4095).astype(dtype)
    sat = 255.0 if dtype == np.uint8 else 4095.0
    # The window's neighbours are saturated: any read outside the window would show.
    big = np.full((img.shape[0] + 70, img.shape[1] + 150), sat, dtype)
    big[40:40 + img.shape[0], 70:70 + img.shape[1]] = img
    view = big[40:40 + img.shape[0], 70:70 + img.shape[1]]
    assert not view.flags.c_contiguous
    cfg = {"threshold": "fixed", "i1": 130.0 / sat, "i2": 160.0 / sat, "subtract_background": False}
    ref, _ = _core.detect(np.ascontiguousarray(view), sat, cfg)
    tracemalloc.start()
    try:
        got, _ = _core.detect(view, sat, cfg)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < view.nbytes / 4, f"{peak} bytes allocated for a {view.nbytes}-byte image"
    assert len(ref["x"]) > 10
    for key in ("x", "y", "n_pixels", "weighted_size", "bbox", "flags"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)


def test_row_strided_view_and_read_only_array_are_accepted():
    img = _stars_image(dtype=np.float32)
    ref, _ = _core.detect(img, 4095.0, FIXED)
    doubled = np.repeat(img, 2, axis=0)[::2]  # every other row of a buffer twice as tall
    assert doubled.strides[0] == 2 * img.strides[0]
    got, _ = _core.detect(doubled, 4095.0, FIXED)
    np.testing.assert_array_equal(got["x"], ref["x"])
    frozen = img.copy()
    frozen.setflags(write=False)
    got, _ = _core.detect(frozen, 4095.0, FIXED)
    np.testing.assert_array_equal(got["y"], ref["y"])


def test_process_frame_refuses_an_image_of_the_wrong_size():
    fp = _processor()
    with pytest.raises(FrameError, match="752x580"):
        fp.process_frame(np.zeros((100, 100), np.uint16), 0.0, IDENTITY)
    with pytest.raises(FrameError, match="float32"):
        fp.process_frame(np.zeros((580, 752)), 0.0, IDENTITY)


# ---- GIL --------------------------------------------------------------------------------------

def _python_progress_share(fn, args_list, min_total_s=0.3, reference_s=0.02, before=None):
    """How fast a pure-Python loop runs while ``fn(*args)`` runs on another thread, relative to
    while that thread sleeps (which releases the GIL): near 0 if ``fn`` holds the GIL, near 1
    if it releases it. The median over calls, each against the sleep just before it, so that
    the load of a shared machine affects both sides alike.

    ``fn`` is called directly (a builtin: no Python frame) between two reads of the loop's
    counter; ``before()``, if given, runs before each call, outside the measurement. The
    interpreter may switch threads right after a call returns (a few ms under load), so calls
    should last 50 ms or more.
    """
    old_interval = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)
    try:
        return _progress_share(fn, args_list, min_total_s, reference_s, before)
    finally:
        sys.setswitchinterval(old_interval)


def _progress_share(fn, args_list, min_total_s, reference_s, before):
    counter = [0]
    ratios = []
    done = threading.Event()

    def worker():
        try:
            total = 0.0
            for args in args_list:
                if before is not None:
                    before()
                c0, t0 = counter[0], time.perf_counter()
                time.sleep(reference_s)
                t1, c1 = time.perf_counter(), counter[0]
                c2, t2 = counter[0], time.perf_counter()
                fn(*args)
                t3, c3 = time.perf_counter(), counter[0]
                ref_rate = (c1 - c0) / (t1 - t0)
                if ref_rate > 0:
                    ratios.append((c3 - c2) / (t3 - t2) / ref_rate)
                total += t3 - t2
                if total >= min_total_s and len(ratios) >= 3:
                    break
        finally:
            done.set()

    th = threading.Thread(target=worker)
    th.start()
    while not done.is_set():
        counter[0] += 1
    th.join()
    return float(np.median(ratios))


def test_progress_share_tells_a_gil_holding_call():
    # sorted() of floats runs in C holding the GIL throughout; time.sleep releases it.
    values = np.random.default_rng(0).normal(size=600_000).tolist()
    assert _python_progress_share(sorted, [(values,)] * 20, min_total_s=0.3) < 0.15
    assert _python_progress_share(time.sleep, [(0.05,)] * 20, min_total_s=0.1) > 0.5


# A big frame keeps each call long against thread-switch latencies (~30 ms detect, ~0.15 s
# process_frame in a release build).
BIG = 3072


def test_detect_releases_the_gil():
    big = np.random.default_rng(0).normal(0.1, 0.01, (BIG, BIG)).astype(np.float32)
    share = _python_progress_share(_core.detect, [(big, 1.0)] * 40)
    assert share > 0.2, f"Python ran at {share:.0%} of its speed during detect"


def test_process_frame_releases_the_gil():
    cam = _core.CameraModel(BIG, BIG, ((BIG - 1) / 2, (BIG - 1) / 2), 20.0, (8.6, 8.6))
    # Thresholds in the noise: thousands of clusters, so the whole pipeline has work to do.
    config = {"detect": {"threshold": "fixed", "i1": 410 / 4095, "i2": 420 / 4095,
                         "subtract_background": False}}
    fp = _core.FrameProcessor(config, cam, _catalog(), IDENTITY,
                              {"max_runs": 4_000_000, "max_clusters": 4096})
    img = np.random.default_rng(1).normal(400, 10, (BIG, BIG)).clip(0, 4095).astype(np.uint16)
    # reset() before each frame keeps every frame a first frame (no 4096 x 4096 linking).
    share = _python_progress_share(fp.process_frame, [(img, float(t), IDENTITY) for t in range(40)],
                                   before=fp.reset)
    assert share > 0.2, f"Python ran at {share:.0%} of its speed during process_frame"


# ---- errors -----------------------------------------------------------------------------------

def test_every_error_is_a_farnav_error_subclass():
    cases = [
        (lambda: _core.default_config("fast"), ConfigError),
        (lambda: _core.CameraModel(752, 580, (396, 289), -1.0, (8.6, 8.3)), ConfigError),
        (lambda: _core.CameraModel(0, 580, (396, 289), 20.0, (8.6, 8.3)), ConfigError),
        (lambda: _core.StarCatalog([0.0, 1.0], [0.0], [5.0, 5.0], [1, 2]), ConfigError),
        (lambda: _core.StarCatalog([0.0], [0.0], [5.0], [-3]), ConfigError),
        (lambda: _core.detect(np.zeros((5, 5)), 1.0), FrameError),
        (lambda: _core.q_method(np.eye(3)[:1], np.eye(3)[:1]), CoreError),
        (lambda: _core.solve_assignment([[np.nan]]), CoreError),
        (lambda: _core.aberration_correction([0, 0, 0, 0], [0, 0, 0]), InputError),
        (lambda: _core.aberration_correction(IDENTITY, [0, 0]), InputError),
    ]
    for fn, cls in cases:
        with pytest.raises(cls) as e:
            fn()
        assert isinstance(e.value, FarnavError)
        assert str(e.value)


def test_camera_error_names_the_field():
    with pytest.raises(ConfigError) as e:
        _core.CameraModel(752, 580, (396, 289), 20.0, (8.6, float("nan")))
    assert e.value.field.startswith("pixel_size_um")
    with pytest.raises(ConfigError) as e:
        _core.CameraModel(752, 580, (396, 289, 1), 20.0, (8.6, 8.3))
    assert e.value.field == "principal_point"


def test_process_frame_input_errors_name_the_input():
    fp = _processor()
    img = np.zeros((580, 752), np.uint16)
    with pytest.raises(InputError) as e:
        fp.process_frame(img, 0.0, [0.0, 0.0, 0.0, 0.0])
    assert e.value.field == "q_body_from_j2000"
    with pytest.raises(InputError) as e:
        fp.process_frame(img, 0.0, IDENTITY, [1.0, 2.0])
    assert e.value.field == "v_j2000_mps"
    fp.process_frame(img, 10.0, IDENTITY)
    with pytest.raises(InputError):
        fp.process_frame(img, 10.0, IDENTITY)  # time must increase
    with pytest.raises(InputError):
        fp.process_frame(img, float("nan"), IDENTITY)
    with pytest.raises(InputError) as e:
        _core.FrameProcessor(None, _core.CameraModel.vbs(), _catalog(), [np.nan, 0, 0, 1])
    assert e.value.field == "q_cam_from_body_prior"


# ---- config -----------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["robust", "paper"])
def test_default_config_round_trips_through_frame_processor(mode):
    d = _core.default_config(mode)
    assert d["mode"] == mode
    assert set(d) == {"mode", "detect", "starid", "track", "target", "attitude", "aberration"}
    assert _core.resolve_config(d) == d
    assert _processor(d).config == d
    # The mode alone selects the same defaults.
    assert _core.resolve_config({"mode": mode}) == d
    assert _processor({"mode": mode}).config == d


def test_robust_and_paper_defaults_differ_and_none_means_robust():
    robust, paper = _core.default_config("robust"), _core.default_config("paper")
    assert robust != paper
    assert _core.default_config() == robust == _core.resolve_config(None) == _core.resolve_config({})
    assert _processor(None).config == robust


def test_partial_config_overrides_only_the_given_keys_of_its_mode():
    paper = _core.default_config("paper")
    got = _core.resolve_config({"mode": "paper", "track": {"w_p": 2, "dp_max_px": 6.5},
                                "aberration": {"orbital": False}})
    assert got["track"]["w_p"] == 2.0 and isinstance(got["track"]["w_p"], float)
    assert got["track"]["dp_max_px"] == 6.5
    assert got["aberration"]["orbital"] is False
    for table in paper:
        if table in ("track", "aberration"):
            continue
        assert got[table] == paper[table]
    assert {k: v for k, v in got["track"].items() if k not in ("w_p", "dp_max_px")} == \
        {k: v for k, v in paper["track"].items() if k not in ("w_p", "dp_max_px")}


def test_config_values_keep_their_python_types():
    d = _core.default_config()
    for table, values in d.items():
        if table == "mode":
            continue
        for key, v in values.items():
            assert isinstance(v, (bool, int, float, str)), f"{table}.{key}"


@pytest.mark.parametrize("config,path", [
    ({"track": {"dp_maxpx": 3.0}}, "track.dp_maxpx"),
    ({"detect": {"I1": 0.1}}, "detect.I1"),
    ({"trak": {}}, "trak"),
    ({"aberration": {"enabled": True, "yearly": False}}, "aberration.yearly"),
])
def test_unknown_config_key_raises_config_error_with_the_key_path(config, path):
    with pytest.raises(ConfigError, match=f"unknown key '{path}'") as e:
        _core.resolve_config(config)
    assert e.value.field == path
    with pytest.raises(ConfigError, match=f"unknown key '{path}'"):
        _processor(config)


@pytest.mark.parametrize("config,path,what", [
    ({"track": {"n_min": "ten"}}, "track.n_min", "integer"),
    ({"track": {"n_min": 2.5}}, "track.n_min", "integer"),
    ({"track": {"n_min": -1}}, "track.n_min", "integer"),
    ({"track": {"w_p": True}}, "track.w_p", "number"),
    ({"track": {"w_p": "1.0"}}, "track.w_p", "number"),
    ({"aberration": {"enabled": 1}}, "aberration.enabled", "bool"),
    ({"detect": {"threshold": "Auto"}}, "detect.threshold", "'auto', 'fixed'"),
    ({"mode": "fast"}, "mode", "'paper', 'robust'"),
    ({"mode": 1}, "mode", "'paper', 'robust'"),
    ({"starid": 3}, "starid", "table"),
    ({"track": {1: 2.0}}, "track", "strings"),
])
def test_config_value_of_wrong_type_names_the_key(config, path, what):
    with pytest.raises(ConfigError, match=what) as e:
        _core.resolve_config(config)
    assert f"'{path}'" in str(e.value)


def test_config_numpy_scalars_are_accepted():
    got = _core.resolve_config({"track": {"w_p": np.float32(0.25), "n_min": np.int64(12)}})
    assert got["track"]["w_p"] == 0.25 and got["track"]["n_min"] == 12


def test_invalid_config_value_is_a_config_error_from_the_core():
    with pytest.raises(ConfigError):
        _core.resolve_config({"attitude": {"lambda": 1.5}})
    with pytest.raises(ConfigError):
        _processor({"attitude": {"lambda": 1.5}})


def test_capacities_are_checked_by_key():
    caps = _core.default_capacities()
    assert set(caps) == {"max_clusters", "max_runs", "max_stars", "max_hot"}
    fp = _core.FrameProcessor(None, _core.CameraModel.vbs(), _catalog(), IDENTITY, caps)
    assert fp.config == _core.default_config()
    with pytest.raises(ConfigError, match="unknown key 'capacities.max_cluster'"):
        _core.FrameProcessor(None, _core.CameraModel.vbs(), _catalog(), IDENTITY,
                             {"max_cluster": 10})
    with pytest.raises(ConfigError, match="capacities.max_runs"):
        _core.detect(np.zeros((5, 5), np.float32), 1.0, None, {"max_runs": 0})


def test_detect_config_takes_the_detect_table_keys():
    with pytest.raises(ConfigError, match="unknown key 'detect.w_p'"):
        _core.detect(np.zeros((5, 5), np.float32), 1.0, {"w_p": 1.0})
    defaults = _core.default_config()["detect"]
    _core.detect(np.zeros((5, 5), np.float32), 1.0, defaults)


# ---- results ----------------------------------------------------------------------------------

def test_frame_result_of_an_empty_frame():
    r = _processor().process_frame(np.zeros((580, 752), np.uint16), 0.0, IDENTITY)
    assert r.status == "empty" and not r.target_found
    assert np.isnan(r.target_x) and np.isnan(r.target_y) and r.los_j2000 is None
    assert r.target_flags == 0 and r.target_cluster is None
    assert r.n_clusters == 0 and r.n_stars == 0 and r.n_hotspots == 0
    for q in (r.q_cam_from_j2000, r.q_cam_from_body, r.q_aberration):
        assert q.shape == (4,) and np.linalg.norm(q) == pytest.approx(1.0)
    assert all(len(v) == 0 for v in r.clusters.values())
    assert set(r.stats) == {"detect", "starid", "track"}
    assert "empty" in repr(r)


def test_frame_result_cluster_table_and_types():
    fp = _processor({"detect": FIXED})
    r = fp.process_frame(_stars_image(), 0.0, IDENTITY, [0.0, 7500.0, 0.0])
    c = r.clusters
    assert set(c) == {"x", "y", "weighted_size", "n_pixels", "peak", "flags", "class", "hip",
                      "track_id"}
    assert r.n_clusters == len(c["x"]) >= 25
    assert all(len(v) == r.n_clusters for v in c.values())
    assert c["class"].dtype == np.uint8 and set(np.unique(c["class"])) <= {0, 1, 2, 3}
    assert c["x"].dtype == np.float64 and c["n_pixels"].dtype.kind == "u"
    assert ((c["x"] >= -0.5) & (c["x"] <= 751.5)).all()
    assert r.status in ("target", "no_target")
    assert isinstance(r.attitude_updated, bool) and isinstance(r.cluster_overflow, bool)
    assert 0.0 <= r.i1 <= r.i2 <= 1.0
    # The result is a snapshot: later frames do not change it.
    x0 = c["x"].copy()
    fp.process_frame(np.zeros((580, 752), np.uint16), 1.0, IDENTITY)
    np.testing.assert_array_equal(r.clusters["x"], x0)
    assert isinstance(fp.q_cam_from_body, np.ndarray) and fp.q_cam_from_body.shape == (4,)
    fp.reset()
    fp.set_hotspots(np.array([[10.0, 20.0], [30.5, 40.5]]))
    fp.set_hotspots(np.zeros((0, 2)))


def test_frame_result_cannot_be_built_from_python():
    with pytest.raises(TypeError):
        _core.FrameResult()


def test_star_catalog_and_camera_basics():
    cat = _catalog(123)
    assert len(cat) == 123 and "123" in repr(cat)
    cam = _core.CameraModel.vbs()
    assert (cam.width, cam.height, cam.principal_point) == (752, 580, (396.0, 289.0))
    assert cam.radial == (2.6e-8, 0.0, 0.0) and cam.tangential == (0.0, 0.0)
    assert isinstance(farnav.FarnavError, type)
