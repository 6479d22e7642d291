"""The cold start's sparse-star mount filter in farnav-core (``_core.SparseMountFilter``) against
its plain reference in numpy and scipy (``farnav.lost_in_space.ReferenceMountFilter``).

Three levels: the two filters stepped with the same synthetic cluster tables (0 to 3 stars a
frame, dark frames whose offsets vote for a shift, a 5 deg mount reset by lost-in-space, core
mount steps, wrong identifications, outages); the two ``ColdStart`` variants in lockstep over
rendered sequences through the real core; and ``farnav track``'s results.csv with either. The
mount, the camera attitude and the line of sight must agree to 1e-9 rad (the reference and the
core differ only in the order of floating-point operations), the statuses exactly.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))

from cold_start_helpers import blank_attitude, tiff_scenario  # noqa: E402

from farnav import _core  # noqa: E402
from farnav.camera import Camera  # noqa: E402
from farnav.catalog import load_hipparcos  # noqa: E402
from farnav.config import ColdStartConfig, PipelineConfig, load_config  # noqa: E402
from farnav.errors import ConfigError, InputError  # noqa: E402
from farnav.lost_in_space import ColdStart, ReferenceMountFilter, _StarLookup  # noqa: E402
from farnav.pipeline import core_camera  # noqa: E402
from farnav.simulate import simulate  # noqa: E402

ARCSEC = math.pi / (180.0 * 3600.0)
EPOCH = 2012.3
TOL_RAD = 1e-9


@pytest.fixture(scope="module", autouse=True)
def _private_cache(tmp_path_factory):
    """Lost-in-space databases built into a cache of this module, not the user's."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FARNAV_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield


def _angle(qa, qb) -> float:
    """Rotation angle between two quaternions (x, y, z, w), radians (sign-insensitive)."""
    qa, qb = np.asarray(qa, dtype=float), np.asarray(qb, dtype=float)
    return 2.0 * min(np.linalg.norm(qa - qb), np.linalg.norm(qa + qb))


# --- synthetic cluster tables ---


def _frame(cam, stars, m_true, q_tel, q_ab, rng, n_id, *, free_stars=0, clutter=0, hot=0,
           wrong=False, target=True):
    """A cluster table seen through the true mount: ``n_id`` identified stars (noise 0.2 px),
    ``free_stars`` brightest in-view stars left unidentified, ``clutter`` random clusters and
    ``hot`` hot spots; ``wrong``: one identified star carries the id of another star."""
    d = (q_ab.inv() * m_true * q_tel).apply(stars.los_j2000())
    px = cam.project(d)
    inview = np.flatnonzero((d[:, 2] > 0) & cam.in_image(px, 5.0))
    bright = inview[np.argsort(stars.mag[inview], kind="stable")]
    xs, ys, hip, cls = [], [], [], []
    ids = rng.choice(inview, size=min(n_id, inview.size), replace=False) if n_id else []
    for i in ids:
        xs.append(px[i, 0] + rng.normal(0, 0.2))
        ys.append(px[i, 1] + rng.normal(0, 0.2))
        hip.append(int(stars.hip[i]))
        cls.append(1)
    if wrong and hip:
        hip[0] = int(stars.hip[bright[-1]])
    for i in bright[:free_stars]:
        xs.append(px[i, 0] + rng.normal(0, 0.2))
        ys.append(px[i, 1] + rng.normal(0, 0.2))
        hip.append(0)
        cls.append(0)
    for kind, n in ((0, clutter), (3, hot)):
        for _ in range(n):
            xs.append(rng.uniform(0, cam.width - 1))
            ys.append(rng.uniform(0, cam.height - 1))
            hip.append(0)
            cls.append(kind)
    tx, ty = rng.uniform(50, cam.width - 50), rng.uniform(50, cam.height - 50)
    if target:
        xs.append(tx)
        ys.append(ty)
        hip.append(0)
        cls.append(2)
    cl = {"x": np.asarray(xs, float), "y": np.asarray(ys, float),
          "hip": np.asarray(hip, dtype=np.uint32), "class": np.asarray(cls, dtype=np.uint8)}
    return cl, ((tx, ty) if target else None)


def _plan(case: str, k: int, rng) -> dict:
    """What frame ``k`` of a synthetic case holds."""
    if case == "votes":
        # Dark frames first (the offsets vote for the shift), then 0 to 3 stars a frame.
        if k < 10:
            return {"n_id": 0, "free_stars": 3, "clutter": 2, "hot": 1}
        return {"n_id": int(rng.integers(0, 4)), "free_stars": int(rng.integers(0, 2)),
                "clutter": 1, "wrong": k % 7 == 0}
    if case == "mount5":
        return {"n_id": int(rng.integers(1, 4)), "clutter": 1, "core_step": k % 5 == 4,
                "wrong": k % 9 == 0}
    # outage: gaps without telemetry, dark frames without free clusters (check due), sparse stars
    if 8 <= k < 14 or k == 30:
        return {"skip": True}
    if 14 <= k < 19:
        return {"n_id": 0, "hot": 2, "target": k % 2 == 0}
    return {"n_id": int(rng.integers(0, 4)), "free_stars": int(rng.integers(0, 3)), "hot": 1}


CASES = {
    "votes": np.array([18.0, -11.0, 0.0]) / 2347.3 + np.array([0.0, 0.0, 0.004]),
    "mount5": np.radians([3.0, -4.0, 0.5]),
    "outage": np.array([60.0, 40.0, -200.0]) * ARCSEC,
}


def _synthetic_run(case: str, n_frames: int = 60, seed: int = 11):
    """Step both filters over one synthetic case; returns the per-frame differences and the
    final true and estimated mounts."""
    cam = Camera.vbs()
    stars = load_hipparcos(6.5, EPOCH)
    rng = np.random.default_rng(seed)
    prior = Rotation.from_rotvec([0.01, -0.02, 0.03])
    m_true = Rotation.from_rotvec(CASES[case]) * prior
    cfg = ColdStartConfig()
    lookup = _StarLookup(stars, core_camera(cam))
    ref = ReferenceMountFilter(cam, lookup, prior.as_quat(), cfg)
    core = _core.SparseMountFilter(cfg.filter_dict(), core_camera(cam), stars.hip.astype(float),
                                   stars.los_j2000(), stars.mag, prior.as_quat(), 1024)
    if case == "mount5":
        # Lost-in-space found the mount to 30 arcsec on the first frame.
        m_lis = Rotation.from_rotvec(np.array([20.0, -20.0, 10.0]) * ARCSEC) * m_true
        for f in (ref, core):
            f.set_mount(m_lis.as_quat(), cfg.lis_sigma_arcsec * ARCSEC)
            f.verified = True
    q0 = Rotation.random(random_state=seed)
    rate = np.array([1e-3, -2e-3, 5e-4])
    core_m = Rotation.from_rotvec([0.001, 0.0, -0.002]) * prior
    worst = {"mount": 0.0, "q_cam": 0.0, "los": 0.0, "sigma": 0.0, "feed": 0.0}
    flags = []
    for k in range(n_frames):
        plan = _plan(case, k, rng)
        if plan.pop("skip", False):
            continue
        core_step = plan.pop("core_step", False)
        q_tel = Rotation.from_rotvec(rate * k) * q0
        q_ab = Rotation.from_rotvec(rng.normal(0, 1e-4, 3))
        cl, target = _frame(cam, stars, m_true, q_tel, q_ab, rng, **plan)
        worst["feed"] = max(worst["feed"], _angle(
            ref.core_attitude(core_m.as_quat(), q_tel.as_quat()),
            core.core_attitude(core_m.as_quat(), q_tel.as_quat())))
        core_after = (Rotation.from_rotvec(rng.normal(0, 2e-5, 3)) * core_m if core_step
                      else core_m)
        n_stars = 10 if core_step else int(np.count_nonzero(cl["hip"]))
        result = SimpleNamespace(clusters=cl, q_aberration=q_ab.as_quat(),
                                 attitude_updated=core_step, n_stars=n_stars,
                                 target_found=target is not None,
                                 target_x=target[0] if target else math.nan,
                                 target_y=target[1] if target else math.nan)
        a = ref.step(q_tel.as_quat(), result, core_m.as_quat(), core_after.as_quat())
        b = core.step_clusters(q_tel.as_quat(), q_ab.as_quat(), core_m.as_quat(),
                               core_after.as_quat(), core_step, n_stars, cl["x"], cl["y"],
                               cl["hip"].astype(float), cl["class"].astype(float), target)
        core_m = core_after
        worst["mount"] = max(worst["mount"], _angle(a["q_cam_from_body"], b["q_cam_from_body"]))
        worst["q_cam"] = max(worst["q_cam"], _angle(a["q_cam_from_j2000"], b["q_cam_from_j2000"]))
        assert (a["los_j2000"] is None) == (b["los_j2000"] is None)
        if a["los_j2000"] is not None:
            worst["los"] = max(worst["los"], float(np.linalg.norm(a["los_j2000"]
                                                                  - b["los_j2000"])))
        worst["sigma"] = max(worst["sigma"], abs(a["mount_sigma_arcsec"]
                                                 - b["mount_sigma_arcsec"])
                             / a["mount_sigma_arcsec"])
        flags.append(((ref.verified, ref.dark_frames), (core.verified, core.dark_frames)))
        assert flags[-1][0] == flags[-1][1], (k, flags[-1])
    np.testing.assert_allclose(ref.information, core.information, rtol=1e-9)
    return worst, m_true, _rot(core.q_cam_from_body), flags


def _rot(q) -> Rotation:
    return Rotation.from_quat(np.asarray(q, dtype=float))


@pytest.mark.parametrize("case", sorted(CASES))
def test_core_filter_equals_the_reference_on_synthetic_sequences(case):
    worst, m_true, m_core, flags = _synthetic_run(case)
    assert worst["mount"] < TOL_RAD, worst
    assert worst["q_cam"] < TOL_RAD, worst
    assert worst["los"] < TOL_RAD, worst
    assert worst["feed"] < TOL_RAD, worst
    assert worst["sigma"] < 1e-9, worst
    # Both learned the mount (so the paths compared were the ones that matter): the vote shift
    # took the 20 px error out, the star updates the rest, the 5 deg reset stayed put.
    err = (m_true * m_core.inv()).magnitude() / ARCSEC
    assert err < 60.0, err
    if case == "outage":
        assert any(not v for (v, _), _ in flags), "the check never fell due"


def test_vote_shift_is_taken_by_both():
    """Ten dark frames alone: the votes move both mounts by the same 20 px shift."""
    worst, m_true, m_core, _ = _synthetic_run("votes", n_frames=10)
    assert worst["mount"] < TOL_RAD
    prior = Rotation.from_rotvec([0.01, -0.02, 0.03])
    assert (m_core * prior.inv()).magnitude() > 15.0 / 2347.3  # it moved, by about the shift
    # What a shift can see: the error off the boresight (the 0.004 rad roll stays).
    off_axis = (m_true * m_core.inv()).as_rotvec()[:2]
    assert np.linalg.norm(off_axis) < 3.0 / 2347.3


def test_filter_config_and_inputs_are_checked():
    cam = core_camera(Camera.vbs())
    hip, los, mag = np.array([1.0]), np.array([[0.0, 0.0, 1.0]]), np.array([5.0])
    q = [0.0, 0.0, 0.0, 1.0]
    with pytest.raises(ConfigError) as e:
        _core.SparseMountFilter({"gate_px": -1.0}, cam, hip, los, mag, q)
    assert e.value.field == "cold_start.gate_px"
    with pytest.raises(ConfigError) as e:
        _core.SparseMountFilter({"gate": 1.0}, cam, hip, los, mag, q)
    assert e.value.field == "cold_start.gate"
    f = _core.SparseMountFilter(None, cam, hip, los, mag, q)
    assert f.config == ColdStartConfig().filter_dict()
    with pytest.raises(InputError) as e:
        f.set_mount(q, 0.0)
    assert e.value.field == "sigma_rad"


# --- through the core: lockstep and farnav track ---


@pytest.fixture(scope="module")
def goal_sequences(tmp_path_factory) -> dict[str, Path]:
    """The cold start's goal cases (tests/test_lost_in_space.py): a 5 deg mount error, an
    attitude outage of the first 15 % and 5 % in the middle, 0 to 3 stars a frame."""
    root = tmp_path_factory.mktemp("goal")
    out = {"mount5": simulate(tiff_scenario("far-16km", 12, 1405, camera={"mount_error_deg": 5.0}),
                              root / "mount5", progress=False)[0]}
    n = 40
    out["outage"] = simulate(tiff_scenario("far-16km", n, 1406, camera={"mount_error_deg": 0.3}),
                             root / "outage", progress=False)[0]
    blank_attitude(out["outage"], list(range(int(0.15 * n))) + list(range(n // 2, n // 2 + 2)))
    out["sparse"] = simulate(tiff_scenario("far-3km", 60, 1407, camera={"mount_error_deg": 0.25},
                                       exposure={"auto": False, "fixed_s": 0.005}),
                             root / "sparse", progress=False)[0]
    return out


@pytest.mark.parametrize("name", ["mount5", "outage", "sparse"])
def test_cold_starts_agree_in_lockstep_through_the_core(goal_sequences, name):
    """Both ColdStart variants see the same core results frame by frame (the core fed by the
    core variant): every value they report agrees to 1e-9 rad."""
    from farnav.pipeline import Pipeline, load_star_catalog
    from farnav.sequence import Sequence
    from farnav.track import make_cold_start

    seq = Sequence.open(goal_sequences[name])
    config = PipelineConfig.robust()
    pipe = Pipeline.from_sequence(seq, config)
    t0 = seq.frames[0].t_j2000_s
    core = make_cold_start(seq.camera, seq.q_cam_from_body, t0, config)
    ref = ColdStart(seq.camera, core.db, load_star_catalog(config, t0), seq.q_cam_from_body,
                    config=config.cold_start, detect=core._detect, mount_filter="reference")
    worst = 0.0
    sources = []
    for i, fr in enumerate(seq.frames):
        image = seq.read_frame(i)
        aid_c = core.before(image, fr.t_j2000_s, fr.q_body_from_j2000, pipe.q_cam_from_body)
        aid_r = ref.before(image, fr.t_j2000_s, fr.q_body_from_j2000, pipe.q_cam_from_body)
        assert aid_c.source == aid_r.source and aid_c.n_matches == aid_r.n_matches
        sources.append(aid_c.source)
        assert (aid_c.q_body_for_core is None) == (aid_r.q_body_for_core is None)
        if aid_c.q_body_for_core is None:
            continue
        worst = max(worst, _angle(aid_c.q_body_for_core, aid_r.q_body_for_core))
        q_before = pipe.q_cam_from_body
        r = pipe.process(image, fr.t_j2000_s, aid_c.q_body_for_core, fr.v_j2000_mps)
        a = ref.after(fr.t_j2000_s, fr.q_body_from_j2000, aid_r, r, q_before, pipe.q_cam_from_body)
        b = core.after(fr.t_j2000_s, fr.q_body_from_j2000, aid_c, r, q_before,
                       pipe.q_cam_from_body)
        for key in ("q_cam_from_j2000", "q_cam_from_body"):
            if a[key] is not None or b[key] is not None:
                worst = max(worst, _angle(a[key], b[key]))
        assert (a["los_j2000"] is None) == (b["los_j2000"] is None)
        if a["los_j2000"] is not None:
            worst = max(worst, float(np.linalg.norm(np.asarray(a["los_j2000"])
                                                    - np.asarray(b["los_j2000"]))))
        assert math.isclose(a["mount_sigma_arcsec"], b["mount_sigma_arcsec"], rel_tol=1e-9)
        assert ref.verified == core.verified
    assert worst < TOL_RAD, worst
    if name == "mount5":
        assert sources[0] == "lost_in_space"


def _results(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _vec(row: dict, prefix: str, axes: str):
    if not row[f"{prefix}_{axes[0]}"]:
        return None
    return np.array([float(row[f"{prefix}_{k}"]) for k in axes])


@pytest.mark.parametrize("name", ["mount5", "outage", "sparse"])
def test_track_results_agree_with_the_reference_filter(goal_sequences, name, tmp_path,
                                                       monkeypatch):
    """farnav track's results.csv with the core filter and with the reference one: the same
    statuses and targets, lines of sight, attitudes and mounts within 1e-9 rad."""
    import farnav.lost_in_space as lis
    from farnav.track import track_sequence

    out = {}
    for mf in ("core", "reference"):
        monkeypatch.setattr(lis, "DEFAULT_MOUNT_FILTER", mf)
        out[mf] = tmp_path / f"{mf}.csv"
        track_sequence(goal_sequences[name], results_path=out[mf], progress=False)
    a, b = _results(out["core"]), _results(out["reference"])
    assert [r["status"] for r in a] == [r["status"] for r in b]
    assert [r["target_found"] for r in a] == [r["target_found"] for r in b]
    for ra, rb in zip(a, b):
        la, lb = _vec(ra, "los_j2000", "xyz"), _vec(rb, "los_j2000", "xyz")
        assert (la is None) == (lb is None)
        if la is not None:
            assert np.linalg.norm(la - lb) < TOL_RAD
        for prefix in ("q_cam_from_j2000", "q_cam_from_body"):
            qa, qb = _vec(ra, prefix, "xyzw"), _vec(rb, prefix, "xyzw")
            if qa is not None:
                assert _angle(qa, qb) < TOL_RAD, (prefix, ra["frame"])


# --- the [cold_start] table of the pipeline TOML ---


def test_cold_start_table_loads_and_reaches_the_filter(tmp_path):
    p = tmp_path / "pipeline.toml"
    p.write_text("[cold_start]\ngate_px = 4.5\nvote_frames = 9\nenabled = false\n")
    cfg = load_config(p)
    assert cfg.cold_start == ColdStartConfig(gate_px=4.5, vote_frames=9, enabled=False)
    assert "cold_start" not in cfg.to_core_dict()  # the core's own tables only
    stars = load_hipparcos(6.0, EPOCH)
    cold = ColdStart(Camera.vbs(), None, stars, [0.0, 0.0, 0.0, 1.0], config=cfg.cold_start)
    assert cold._mf.config["gate_px"] == 4.5 and cold._mf.config["vote_frames"] == 9
