"""Cold start: lost-in-space identification, mount errors of degrees, attitude outages, sparse-star
mount calibration (``farnav.lost_in_space`` and ``farnav track``).

References are independent of farnav: simulated frames against the simulator's truth (scipy
rotations), the real night-sky frames against cedar-solve's solution
(``tests/data/real_sky_reference.json``, made by ``tests/data/make_real_sky_reference.py``).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))

from cold_start_helpers import blank_attitude, tiff_scenario  # noqa: E402

from farnav.camera import Camera  # noqa: E402
from farnav.catalog import load_hipparcos  # noqa: E402
from farnav.errors import ConfigError  # noqa: E402
from farnav.evaluate import evaluate_sequences  # noqa: E402
from farnav.lost_in_space import Fingerprint, StarDatabase  # noqa: E402
from farnav.simulate import simulate  # noqa: E402
from farnav.track import NO_ATTITUDE_STATUS, track_sequence  # noqa: E402

DATA = Path(__file__).parent / "data"
REAL_SKY = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-sky"
if not REAL_SKY.is_dir():
    REAL_SKY = Path("/work/shared/data/real-sky")
ARCSEC = math.pi / (180.0 * 3600.0)
EPOCH = 2012.3


@pytest.fixture(scope="module", autouse=True)
def _private_cache(tmp_path_factory):
    """Databases built into a cache of this module, not the user's."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FARNAV_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield


@pytest.fixture(scope="module")
def vbs_db() -> StarDatabase:
    return StarDatabase.cached(Camera.vbs(), EPOCH)


def _field(camera: Camera, q: Rotation, n_stars: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """The ``n_stars`` brightest stars of the field of ``q`` (0.1 px noise) plus 3 false points."""
    stars = load_hipparcos(7.0, EPOCH)
    d = q.apply(stars.los_j2000())
    px = camera.project(d)
    m = np.flatnonzero((d[:, 2] > 0) & camera.in_image(px, 2.0))
    m = m[np.argsort(stars.mag[m])][:n_stars]
    xy = np.vstack([px[m] + rng.normal(0, 0.1, (len(m), 2)),
                    rng.uniform([0, 0], [camera.width - 1, camera.height - 1], (3, 2))])
    b = np.concatenate([10 ** (-0.4 * stars.mag[m]), np.full(3, 10 ** (-0.4 * 4.0))])
    return xy, b


def _boresight_arcsec(q_a, q_b) -> float:
    """Angle between the J2000 boresights (+z) of two camera attitudes, arcsec."""
    za = Rotation.from_quat(q_a).inv().apply([0.0, 0.0, 1.0])
    zb = Rotation.from_quat(q_b).inv().apply([0.0, 0.0, 1.0])
    return math.atan2(np.linalg.norm(np.cross(za, zb)), float(np.dot(za, zb))) / ARCSEC


def test_lost_in_space_solves_simulated_fields(vbs_db):
    """Random attitudes, 10 stars and 3 false points: every field solved, boresight within
    10 arcsec and the attitude within 60 arcsec of the truth."""
    rng = np.random.default_rng(140)
    cam = Camera.vbs()
    for _ in range(20):
        q = Rotation.random(random_state=int(rng.integers(1 << 31)))
        xy, b = _field(cam, q, 10, rng)
        sol = vbs_db.solve(xy, b)
        assert sol is not None
        assert sol.n_matches >= 8
        assert _boresight_arcsec(sol.q_cam_from_j2000, q.as_quat()) < 10.0
        err = (Rotation.from_quat(sol.q_cam_from_j2000) * q.inv()).magnitude() / ARCSEC
        assert err < 60.0
        # The false points are not matched.
        assert np.all(sol.matched_index < len(xy) - 3)


def test_lost_in_space_needs_a_pattern(vbs_db):
    """Three points are no pattern: no solution, no exception."""
    assert vbs_db.solve(np.array([[10.0, 10.0], [100.0, 50.0], [300.0, 400.0]])) is None
    assert vbs_db.solve(np.empty((0, 2))) is None


def test_database_for_another_camera_or_catalog_is_refused(vbs_db, tmp_path):
    path = tmp_path / "vbs.bin"
    vbs_db.save(path)
    assert StarDatabase.load(path, Camera.vbs(), EPOCH).fingerprint == vbs_db.fingerprint
    other = Camera(focal_length_mm=50.0)
    with pytest.raises(ConfigError, match="another camera or catalog.*fx_px"):
        StarDatabase.load(path, other, EPOCH)
    meta = json.loads((tmp_path / "vbs.bin.json").read_text())
    meta["catalog_sha1"] = "0" * 40
    (tmp_path / "vbs.bin.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="catalog_sha1"):
        StarDatabase.load(path, Camera.vbs(), EPOCH)
    (tmp_path / "vbs.bin.json").unlink()
    with pytest.raises(ConfigError, match="not a farnav lost-in-space database"):
        StarDatabase.load(path, Camera.vbs(), EPOCH)


def test_sequence_with_a_database_of_another_camera_is_refused(tmp_path):
    """A database shipped next to camera.toml but built for another camera stops the run at
    configuration, naming the file and what differs."""
    sc = tiff_scenario("far-16km", 2, 1409)
    seq = simulate(sc, tmp_path / "seq", progress=False)[0]
    StarDatabase.cached(Camera(focal_length_mm=30.0), EPOCH).save(seq / "lost_in_space.bin")
    with pytest.raises(ConfigError, match="lost_in_space.bin.*another camera.*fx_px"):
        track_sequence(seq, progress=False)


def test_fingerprint_names_what_differs():
    a = Fingerprint.of(Camera.vbs(), EPOCH, 7.5)
    b = Fingerprint.of(Camera(width=640), EPOCH, 7.5)
    assert any(t.startswith("width") for t in a.mismatch(b))
    assert a.key() != b.key()
    assert not a.mismatch(Fingerprint.of(Camera.vbs(), EPOCH + 0.01, 7.5))


@pytest.mark.skipif(not REAL_SKY.is_dir(), reason="shared real-sky frames not present")
@pytest.mark.parametrize("name", ["Alt40_Azi-45", "Alt60_Azi135"])
def test_real_sky_frames_without_prior_match_cedar_solve(name, tmp_path):
    """The real frames, no attitude at all: farnav's apparent camera attitude (aberration
    correction taken back out) within 10 arcsec of cedar-solve's."""
    ref = json.loads((DATA / "real_sky_reference.json").read_text())["frames"][name]
    seq = tmp_path / name
    shutil.copytree(REAL_SKY / name, seq)
    for p in seq.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    track_sequence(seq, progress=False)
    row = next(csv.DictReader(open(seq / "results.csv", newline="")))
    assert row["status"] != NO_ATTITUDE_STATUS
    assert int(row["n_stars"]) >= 10
    q_cam = Rotation.from_quat([float(row[f"q_cam_from_j2000_{k}"]) for k in "xyzw"])
    q_ab = Rotation.from_quat([float(row[f"q_aberration_{k}"]) for k in "xyzw"])
    apparent = q_ab.inv() * q_cam
    err = (apparent * Rotation.from_quat(ref["q_cam_from_j2000"]).inv()).magnitude() / ARCSEC
    assert err <= 10.0, f"{name}: {err:.1f} arcsec from cedar-solve"


# --- whole sequences ---


def _metrics(seq_dir: Path, results: Path) -> dict:
    return evaluate_sequences([(seq_dir, results)], write_json=False).total


def _within_1px(seq_dir: Path, results: Path) -> np.ndarray:
    """Per frame: a hit with both line-of-sight axes within 1 px."""
    fe = evaluate_sequences([(seq_dir, results)], write_json=False).frame_errors[0]
    with np.errstate(invalid="ignore"):
        return fe.hit & (np.abs(fe.err_x_px) < 1.0) & (np.abs(fe.err_y_px) < 1.0)


def test_5_deg_mount_error_costs_no_frame(tmp_path):
    """A 5 deg mount error: lost-in-space on the first frame gives the mount, the core tracks."""
    sc = tiff_scenario("far-16km", 12, 1405, camera={"mount_error_deg": 5.0})
    seq = simulate(sc, tmp_path / "seq", progress=False)[0]
    track_sequence(seq, progress=False)
    m = _metrics(seq, seq / "results.csv")
    assert m["hit_rate_pct"] >= 90.0
    assert m["n_false_targets"] == 0
    assert m["xy_err_lt_1px_pct"] == 100.0
    assert m["mount_err_final_arcsec"] < 20.0


def test_attitude_outage_first_15_and_middle_5_percent(tmp_path):
    """Telemetry without attitude for the first 15 % and 5 % in the middle: those frames are
    solved from the image, none is a no_attitude row, every line of sight within 1 px."""
    n = 40
    sc = tiff_scenario("far-16km", n, 1406, camera={"mount_error_deg": 0.3})
    full = simulate(sc, tmp_path / "seq", progress=False)[0]
    blank = tmp_path / "blank"
    shutil.copytree(full, blank)
    gap = list(range(int(0.15 * n))) + list(range(n // 2, n // 2 + max(1, int(0.05 * n))))
    blank_attitude(blank, gap)
    results = full / "results_outage.csv"
    track_sequence(blank, results_path=results, progress=False)
    rows = list(csv.DictReader(open(results, newline="")))
    assert all(r["status"] != NO_ATTITUDE_STATUS for r in rows)
    m = _metrics(full, results)
    assert m["hit_rate_pct"] >= 95.0
    assert m["n_false_targets"] == 0
    assert m["xy_err_lt_1px_pct"] == 100.0


def test_frame_that_nothing_solves_is_a_no_attitude_row(tmp_path):
    """No attitude in the telemetry and no stars in the image: a no_attitude row with no line of
    sight, no exception."""
    sc = tiff_scenario("far-16km", 3, 1408, stars={"enabled": False})
    seq = simulate(sc, tmp_path / "seq", progress=False)[0]
    blank_attitude(seq, range(3))
    track_sequence(seq, progress=False)
    rows = list(csv.DictReader(open(seq / "results.csv", newline="")))
    assert [r["status"] for r in rows] == [NO_ATTITUDE_STATUS] * 3
    assert all(r["los_j2000_x"] == "" and r["target_found"] == "0" for r in rows)


def test_sparse_star_mount_calibration(tmp_path):
    """Close range, short exposures: 0 to 3 stars a frame, 0.25 deg mount error. Offsets vote
    for the mount shift, the sparse-star filter refines it from single stars; the reported
    sigma shrinks and the lines of sight of the calibrated frames are within 1 px."""
    n = 60
    sc = tiff_scenario("far-3km", n, 1407, camera={"mount_error_deg": 0.25},
                   exposure={"auto": False, "fixed_s": 0.005})
    seq = simulate(sc, tmp_path / "seq", progress=False)[0]
    truth = list(csv.DictReader(open(seq / "truth.csv", newline="")))
    assert max(int(r["n_stars_visible"]) for r in truth) <= 6
    assert np.mean([int(r["n_stars_visible"]) for r in truth]) < 2.0
    track_sequence(seq, progress=False)
    rows = list(csv.DictReader(open(seq / "results.csv", newline="")))
    sigma = np.array([float(r["mount_sigma_arcsec"]) for r in rows])
    assert sigma[-1] < 0.1 * sigma[0]
    q_mount = Rotation.from_quat([[float(r[f"q_cam_from_body_{k}"]) for k in "xyzw"]
                                  for r in rows])
    q_true = Rotation.from_quat([[float(r[f"q_cam_from_body_{k}"]) for k in "xyzw"]
                                 for r in truth])
    err = (q_mount * q_true.inv())
    # The boresight of the mount (what moves a line of sight near the centre) within 20 arcsec.
    z = err.apply([0.0, 0.0, 1.0])
    bore = np.degrees(np.arctan2(np.hypot(z[:, 0], z[:, 1]), z[:, 2])) * 3600
    assert bore[-1] < 20.0
    ok = _within_1px(seq, seq / "results.csv")
    assert np.mean(ok[n // 2:]) >= 0.98


def test_target_recovered_on_the_first_frame_back(tmp_path):
    """After an eclipse the target is reported from the first frame it is back, where the lost
    track leads and as bright as before; nothing is reported while it is gone."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    import robust_scenarios as rs

    a, b = rs.ECLIPSE_FRAMES
    seq = simulate(rs.eclipse_scenario(), tmp_path / "seq", progress=False)[0]
    track_sequence(seq, progress=False)
    fe = evaluate_sequences([(seq, seq / "results.csv")], write_json=False).frame_errors[0]
    assert not fe.found[a:b + 1].any()
    assert not fe.false_target.any()
    assert fe.hit[b + 1], "first frame back not reported"
    assert fe.hit[b + 1:].all()


def _cold_start_with_stars(camera, q_mount_true, q_tel, n_stars, rng, mount_filter):
    """A ColdStart with the a-priori mount and a cluster table of ``n_stars`` (1 or 2) stars
    seen through the true mount (no noise, no aberration)."""
    from farnav.lost_in_space import ColdStart

    stars = load_hipparcos(6.5, EPOCH)
    d = (q_mount_true * q_tel).apply(stars.los_j2000())
    px = camera.project(d)
    m = np.flatnonzero((d[:, 2] > 0) & camera.in_image(px, 20.0))
    # Two stars: the two farthest apart in x, so that the roll about the boresight is seen.
    m = (rng.choice(m, size=1) if n_stars == 1
         else m[[int(np.argmin(px[m, 0])), int(np.argmax(px[m, 0]))]])
    cl = {"x": px[m, 0], "y": px[m, 1], "hip": stars.hip[m],
          "class": np.ones(n_stars, dtype=np.uint8)}
    cold = ColdStart(camera, None, stars, [0.0, 0.0, 0.0, 1.0], mount_filter=mount_filter)
    return cold, cl, stars.los_j2000()[m]


def _star_update(cold, cl, q_tel) -> None:
    """One star update of the cold start's mount filter with every cluster of ``cl``."""
    ident = np.array([0.0, 0.0, 0.0, 1.0])
    if hasattr(cold._mf, "_filter"):  # the reference
        cold._mf._filter(cl, np.arange(len(cl["x"])), Rotation.identity(), q_tel)
        return
    cold._mf.step_clusters(q_tel.as_quat(), ident, ident, ident, False, len(cl["x"]),
                           cl["x"], cl["y"], cl["hip"].astype(float),
                           cl["class"].astype(float))


@pytest.mark.parametrize("mount_filter", ["reference", "core"])
def test_sparse_star_filter_takes_two_constraints_per_star(mount_filter):
    """One star: the mount moves to explain it, except about the star's own direction, which it
    cannot see (two constraints); two stars: the whole mount (scipy reference rotations)."""
    cam = Camera.vbs()
    rng = np.random.default_rng(141)
    theta = np.array([150.0, -120.0, 300.0]) * ARCSEC
    q_tel = Rotation.random(random_state=7)
    q_true = Rotation.from_rotvec(theta)
    cold, cl, _ = _cold_start_with_stars(cam, q_true, q_tel, 1, rng, mount_filter)
    _star_update(cold, cl, q_tel)
    err = (q_true * cold.mount.inv()).as_rotvec()
    u = cam.unproject(np.array([[cl["x"][0], cl["y"][0]]]))[0]
    # The error left lies along the star's camera direction, as much as theta had there.
    assert np.linalg.norm(np.cross(err, u)) < 1.0 * ARCSEC
    assert abs(np.dot(err, u) - np.dot(theta, u)) < 1.0 * ARCSEC
    cold, cl, _ = _cold_start_with_stars(cam, q_true, q_tel, 2, rng, mount_filter)
    _star_update(cold, cl, q_tel)
    assert (q_true * cold.mount.inv()).magnitude() < 5.0 * ARCSEC
    # The sigma is reported along the worst axis and shrinks with each star.
    s1 = cold.mount_sigma_arcsec()
    _star_update(cold, cl, q_tel)
    assert cold.mount_sigma_arcsec() < s1
