"""The core's cluster detection (eq. 1-2) against SEP, photutils and scikit-image / scipy.

- Hysteresis: a cluster is an 8-connected set of pixels above I1 with at least one above I2 (the
  paper: "connected pixels, each exceeding I1, at least one exceeding I2"). scikit-image's
  ``apply_hysteresis_threshold`` labels with ``ndimage.label``'s default 4-connectivity, so its
  mask is a subset of the 8-connected one; the exact reference is the same rule with
  ``skimage.measure.label(connectivity=2)``, each of whose components must be one core cluster
  with the same bounding box, pixel count, weighted size and centroid.
- Centroids: the brightness centre of eq. 1 equals SEP's isophotal barycentre (``sep.extract``
  with the same threshold, no filter, no deblending) and photutils' ``centroid_com`` of the
  cluster's pixels; on background-subtracted data of rendered stars (pixel-integrated Gaussians)
  all agree to far below 0.05 px.
"""

import numpy as np
import pytest
from scipy.special import erf

sep = pytest.importorskip("sep", reason="SEP is the centroid reference")
photutils_centroids = pytest.importorskip("photutils.centroids", reason="photutils reference")
skimage_filters = pytest.importorskip("skimage.filters", reason="scikit-image reference")
skimage_measure = pytest.importorskip("skimage.measure", reason="scikit-image reference")
ndimage = pytest.importorskip("scipy.ndimage")
_core = pytest.importorskip("farnav._core", reason="the Rust extension is not built")

BIG_CAPACITY = {"max_clusters": 20000, "max_runs": 200000}


def _fixed(i1, i2, subtract_background=False, **extra):
    return {"threshold": "fixed", "i1": float(i1), "i2": float(i2), "min_pixels": 1,
            "subtract_background": subtract_background, **extra}


def _render_stars(shape, xy, flux, sigma_px):
    """Pixel-integrated circular Gaussians (value units), pixel centres at integers."""
    h, w = shape
    img = np.zeros(shape)
    xs = np.arange(w)
    ys = np.arange(h)
    s = np.sqrt(2.0) * sigma_px
    for (x0, y0), f in zip(xy, flux):
        gx = 0.5 * (erf((xs + 0.5 - x0) / s) - erf((xs - 0.5 - x0) / s))
        gy = 0.5 * (erf((ys + 0.5 - y0) / s) - erf((ys - 0.5 - y0) / s))
        img += f * np.outer(gy, gx)
    return img


def _isolated_positions(rng, n, shape, border, min_sep):
    pts = []
    for _ in range(10000):
        if len(pts) == n:
            break
        p = rng.uniform([border, border], [shape[1] - 1 - border, shape[0] - 1 - border])
        if all(np.hypot(*(p - q)) > min_sep for q in pts):
            pts.append(p)
    return np.array(pts)


def _match(ax, ay, bx, by, radius=1.0):
    """Index into b of the nearest b within radius for each a (-1 if none)."""
    out = np.full(len(ax), -1)
    for i, (x, y) in enumerate(zip(ax, ay)):
        d = np.hypot(bx - x, by - y)
        j = int(np.argmin(d)) if len(d) else -1
        if j >= 0 and d[j] < radius:
            out[i] = j
    return out


def _star_field(seed, shape=(300, 400), n=25, pedestal=0.0, noise=1.5):
    rng = np.random.default_rng(seed)
    xy = _isolated_positions(rng, n, shape, border=12, min_sep=25)
    flux = rng.uniform(3000.0, 30000.0, len(xy))
    sigma = 1.1
    clean = _render_stars(shape, xy, flux, sigma)
    img = clean + pedestal + rng.normal(0.0, noise, shape)
    return img, xy


# ---- hysteresis -------------------------------------------------------------------------------

def _reference_components(intensity, low, high):
    """8-connected hysteresis components: list of (bbox, n_pixels, sum I, centroid x, y)."""
    labels = skimage_measure.label(intensity > low, connectivity=2)
    n = int(labels.max())
    idx = np.arange(1, n + 1)
    has_high = ndimage.maximum(intensity, labels, idx) > high
    out = []
    for obj, slc in zip(idx, ndimage.find_objects(labels)):
        if not has_high[obj - 1]:
            continue
        sub = labels[slc] == obj
        vals = np.where(sub, intensity[slc], 0.0)
        yy, xx = np.nonzero(sub)
        total = vals.sum()
        cy = (vals * np.arange(slc[0].start, slc[0].stop)[:, None]).sum() / total
        cx = (vals * np.arange(slc[1].start, slc[1].stop)[None, :]).sum() / total
        bbox = (slc[1].start, slc[0].start, slc[1].stop - 1, slc[0].stop - 1)
        out.append((bbox, int(sub.sum()), float(total), float(cx), float(cy)))
    out.sort()
    return out, labels


def _random_blobs(rng, shape, dtype, scale):
    field = ndimage.gaussian_filter(rng.normal(size=shape), 1.3)
    field = (field - field.min()) / (field.max() - field.min())
    if dtype == np.float32:
        return field.astype(np.float32)
    return np.round(field * scale).astype(dtype)


@pytest.mark.parametrize("dtype,saturation", [(np.float32, 1.0), (np.uint8, 255.0),
                                              (np.uint16, 4095.0)])
def test_hysteresis_clusters_equal_8_connected_reference_on_random_images(dtype, saturation):
    rng = np.random.default_rng(int(saturation))
    # Dyadic thresholds are exact in float32 and float64 alike: no rounding-edge pixels.
    low, high = 0.5625, 0.6875
    extra_8_connected = 0
    for trial in range(4):
        img = _random_blobs(rng, (160, 220), dtype, saturation)
        intensity = np.clip(img.astype(np.float64) / saturation, 0.0, 1.0)
        ref, labels8 = _reference_components(intensity, low, high)
        clusters, stats = _core.detect(img, saturation, _fixed(low, high), BIG_CAPACITY)
        assert not stats["cluster_overflow"] and not stats["run_overflow"]
        got = sorted(
            (tuple(int(v) for v in clusters["bbox"][k]), int(clusters["n_pixels"][k]),
             float(clusters["weighted_size"][k]), float(clusters["x"][k]), float(clusters["y"][k]))
            for k in range(len(clusters["x"])))
        assert len(got) == len(ref) > 10, f"trial {trial}: {len(got)} clusters, {len(ref)} expected"
        for g, r in zip(got, ref):
            assert g[:2] == r[:2], f"trial {trial}: bbox/n_pixels {g[:2]} != {r[:2]}"
            assert g[2] == pytest.approx(r[2], rel=1e-5)
            assert g[3] == pytest.approx(r[3], abs=1e-5) and g[4] == pytest.approx(r[4], abs=1e-5)
        # scikit-image's own (4-connected) hysteresis mask lies inside the clusters, and the
        # rule's 8-connectivity matters on these images.
        sk = skimage_filters.apply_hysteresis_threshold(intensity, low, high)
        mask8 = np.isin(labels8, np.unique(labels8[intensity > high]))
        assert not (sk & ~mask8).any()
        assert sum(r[1] for r in ref) == int(mask8.sum()) == int(clusters["n_pixels"].sum())
        extra_8_connected += int(mask8.sum() - sk.sum())
    assert extra_8_connected > 0


def test_hysteresis_drops_regions_without_a_high_pixel_and_keeps_single_pixels():
    img = np.zeros((20, 30), np.float32)
    img[3, 3:8] = 0.6          # above I1 only: no cluster
    img[10, 10] = 0.9          # one pixel above I2: a cluster of 1
    img[15, 20:23] = 0.6       # a low run joined diagonally to a high pixel
    img[16, 23] = 0.9
    clusters, _ = _core.detect(img, 1.0, _fixed(0.5, 0.8))
    found = sorted(zip(clusters["n_pixels"].tolist(), clusters["bbox"].tolist()))
    assert found == [(1, [10, 10, 10, 10]), (4, [20, 15, 23, 16])]


# ---- centroids --------------------------------------------------------------------------------

def test_centroids_match_sep_isophotal_barycentres_and_truth():
    img, truth = _star_field(1)
    data = np.ascontiguousarray(img, dtype=np.float32)
    thresh = 15.0
    objs = sep.extract(data.astype(np.float64), thresh, minarea=1, filter_kernel=None,
                       deblend_cont=1.0, clean=False)
    sat = 40000.0
    clusters, _ = _core.detect(data, sat, _fixed(thresh / sat, thresh / sat))
    j = _match(objs["x"], objs["y"], clusters["x"], clusters["y"])
    assert (j >= 0).all() and len(objs) == len(clusters["x"]) == len(truth)
    dx = clusters["x"][j] - objs["x"]
    dy = clusters["y"][j] - objs["y"]
    assert np.hypot(dx, dy).max() < 1e-3, "same pixels, same weights: same barycentre"
    np.testing.assert_array_equal(clusters["n_pixels"][j], objs["npix"])
    k = _match(truth[:, 0], truth[:, 1], clusters["x"], clusters["y"])
    err = np.hypot(clusters["x"][k] - truth[:, 0], clusters["y"][k] - truth[:, 1])
    assert err.max() < 0.05, f"isophotal centroid vs rendered truth: {err.max():.3f} px"


def test_centroids_with_background_subtracted_match_sep_on_sky_subtracted_data():
    pedestal = 200.0
    img, _ = _star_field(2, pedestal=pedestal, noise=2.0)
    data = np.ascontiguousarray(img, dtype=np.float32)
    bkg = sep.Background(data.astype(np.float64), bw=64, bh=64)
    sky_subtracted = data.astype(np.float64) - bkg.globalback
    thresh = 20.0
    objs = sep.extract(sky_subtracted, thresh, minarea=1, filter_kernel=None, deblend_cont=1.0,
                       clean=False)
    sat = 40000.0
    level = (pedestal + thresh) / sat
    clusters, stats = _core.detect(data, sat, _fixed(level, level, subtract_background=True,
                                                      background="global"))
    assert stats["background"] * sat == pytest.approx(bkg.globalback, abs=1.0)
    j = _match(objs["x"], objs["y"], clusters["x"], clusters["y"])
    assert (j >= 0).all() and len(objs) == len(clusters["x"])
    d = np.hypot(clusters["x"][j] - objs["x"], clusters["y"][j] - objs["y"])
    assert d.max() < 0.05, f"max |farnav - SEP| = {d.max():.4f} px"


def test_auto_thresholds_find_the_same_stars_as_sep_with_close_centroids():
    img, truth = _star_field(3, pedestal=150.0, noise=2.0)
    data = np.ascontiguousarray(img, dtype=np.float32)
    bkg = sep.Background(data.astype(np.float64), bw=64, bh=64)
    objs = sep.extract(data.astype(np.float64) - bkg, 6.0, err=bkg.globalrms, minarea=3,
                       filter_kernel=None, deblend_cont=1.0, clean=False)
    sat = 40000.0
    clusters, stats = _core.detect(data, sat, {"threshold": "auto", "background": "global",
                                               "k_low": 3.0, "k_high": 6.0, "min_pixels": 3})
    assert stats["noise"] * sat == pytest.approx(bkg.globalrms, rel=0.1)
    # Every rendered star is found by both; their centroids agree.
    for x, y in truth:
        i = _match([x], [y], objs["x"], objs["y"])[0]
        k = _match([x], [y], clusters["x"], clusters["y"])[0]
        assert i >= 0 and k >= 0
        assert np.hypot(clusters["x"][k] - objs["x"][i], clusters["y"][k] - objs["y"][i]) < 0.05


def test_centroids_match_photutils_centroid_com_on_cluster_cutouts():
    img, _ = _star_field(4, noise=1.0)
    data = np.ascontiguousarray(img, dtype=np.float32)
    sat = 40000.0
    low, high = 8.0, 60.0
    clusters, _ = _core.detect(data, sat, _fixed(low / sat, high / sat))
    assert len(clusters["x"]) >= 20
    labels = skimage_measure.label(data.astype(np.float64) > low, connectivity=2)
    for k in range(len(clusters["x"])):
        x0, y0, x1, y1 = clusters["bbox"][k]
        cut = data[y0:y1 + 1, x0:x1 + 1].astype(np.float64)
        lab = labels[y0:y1 + 1, x0:x1 + 1]
        own = np.bincount(lab[lab > 0]).argmax()
        cut = np.where(lab == own, cut, 0.0)
        assert int((lab == own).sum()) == clusters["n_pixels"][k]
        cx, cy = photutils_centroids.centroid_com(cut)
        assert clusters["x"][k] == pytest.approx(x0 + cx, abs=1e-4)
        assert clusters["y"][k] == pytest.approx(y0 + cy, abs=1e-4)
        assert clusters["weighted_size"][k] == pytest.approx(cut.sum() / sat, rel=1e-5)
