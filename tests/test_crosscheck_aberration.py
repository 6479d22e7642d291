"""The aberration correction (eq. 18-24) against ERFA.

The scene is made with ``erfa.ab`` (rigorous relativistic stellar aberration) for an observer moving
with the Earth's barycentric velocity from ``erfa.epv00`` plus a 7.5 km/s orbital velocity. The
camera sees the apparent star field; the attitude fitted to it (q-method against the geometric
catalog directions) is off by the aberration angle, ~20-30 arcsec. The core's ``q_aberration``,
composed as documented in ``aberration.rs`` (``q_true = q_aberration * q_apparent``), must bring
the attitude back to the truth up to the part the paper's first-order, boresight-only model
leaves out: the differential aberration across the field, about 1 % of the angle.
"""

import numpy as np
import pytest

erfa = pytest.importorskip("erfa", reason="pyerfa is the reference")
Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
_core = pytest.importorskip("farnav._core", reason="the Rust extension is not built")

C_MPS = 299_792_458.0
AU_M = 149_597_870_700.0
DAY_S = 86_400.0
ORBITAL_SPEED_MPS = 7_500.0


def _tt_of_utc(y, mo, d, h, mi, s):
    u1, u2 = erfa.dtf2d("UTC", y, mo, d, h, mi, s)
    return erfa.taitt(*erfa.utctai(u1, u2))


def _t_j2000_s(tt1, tt2):
    return ((tt1 - 2451545.0) + tt2) * DAY_S


def _earth_velocity(tt1, tt2):
    """(heliocentric, barycentric) Earth velocity, m/s; ERFA takes TDB, within 2 ms of TT."""
    pvh, pvb = erfa.epv00(tt1, tt2)
    return (np.asarray(pvh["v"]) * AU_M / DAY_S, np.asarray(pvb["v"]) * AU_M / DAY_S,
            float(np.linalg.norm(pvh["p"])))


def _angle(a, b):
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b)))


def _field_offsets(rng, n, half_fov_rad, symmetric):
    """Tangent-plane offsets (n, 2) of stars uniform in a cone; in +/- pairs when symmetric."""
    m = n // 2 if symmetric else n
    theta = np.arccos(rng.uniform(np.cos(half_fov_rad), 1.0, m))
    phi = rng.uniform(0.0, 2.0 * np.pi, m)
    d = np.column_stack([np.tan(theta) * np.cos(phi), np.tan(theta) * np.sin(phi)])
    return np.vstack([d, -d]) if symmetric else d


def _scene(seed, date, symmetric):
    """(q_true, geometric J2000 directions, camera observations, v_obs m/s, field offsets)."""
    rng = np.random.default_rng(seed)
    tt1, tt2 = _tt_of_utc(*date)
    _, v_bary, sun_dist_au = _earth_velocity(tt1, tt2)
    # An orbital velocity perpendicular to a random radius, as in a circular low orbit.
    along = np.cross(rng.normal(size=3), rng.normal(size=3))
    v_obs = v_bary + ORBITAL_SPEED_MPS * along / np.linalg.norm(along)
    q_true = Rotation.random(random_state=rng.integers(1 << 31))
    d = _field_offsets(rng, 40, np.radians(9.0), symmetric)
    r_geo_cam = np.column_stack([d, np.ones(len(d))])
    r_geo_cam /= np.linalg.norm(r_geo_cam, axis=1, keepdims=True)
    u = q_true.inv().apply(r_geo_cam)
    beta = v_obs / C_MPS
    u_apparent = erfa.ab(u, beta, sun_dist_au, np.sqrt(1.0 - beta @ beta))
    return q_true, u, q_true.apply(u_apparent), v_obs, r_geo_cam


DATES = [(2012, 4, 25, 12, 18, 54.0), (2003, 1, 3, 0, 0, 0.0), (2021, 7, 4, 6, 30, 0.0),
         (2025, 9, 21, 18, 0, 0.0), (2017, 12, 21, 9, 15, 0.0)]


def _errors(q_true, u, r_cam, v_obs):
    """(fitted error, corrected error, boresight aberration angle |b x v|/c), radians."""
    q_apparent = Rotation.from_quat(_core.q_method(r_cam, u))
    q_ab = Rotation.from_quat(_core.aberration_correction(q_apparent.as_quat(), v_obs))
    boresight = q_true.inv().apply([0.0, 0.0, 1.0])
    expected = np.linalg.norm(np.cross(boresight, v_obs)) / C_MPS
    before = (q_true.inv() * q_apparent).magnitude()
    after = (q_true.inv() * q_ab * q_apparent).magnitude()
    # The opposite composition doubles the error: the sign of eq. 24 matters here.
    wrong = (q_true.inv() * q_ab.inv() * q_apparent).magnitude()
    assert wrong > 1.8 * before
    # Predicting catalog stars with q_ab^-1 * q_true reproduces what the camera sees, up to the
    # differential aberration: a change of scale (1 - b.v/c) of the field, below |v|/c sin(9 deg).
    resid = np.linalg.norm((q_ab.inv() * q_true).apply(u) - r_cam, axis=1).max()
    assert resid < 1.05 * np.linalg.norm(v_obs) / C_MPS * np.sin(np.radians(9.0)) + 0.02 * expected
    return before, after, expected


@pytest.mark.parametrize("date", DATES)
def test_correction_leaves_under_1_percent_of_aberration_on_a_balanced_field(date):
    """Stars in pairs about the boresight: what is left is of second order in the field angle."""
    for seed in range(6):
        q_true, u, r_cam, v_obs, _ = _scene(seed + 31 * date[0], date, symmetric=True)
        before, after, expected = _errors(q_true, u, r_cam, v_obs)
        assert before == pytest.approx(expected, rel=0.01)
        assert after < 0.01 * before, f"seed {seed}: {after / before:.4f} of {before * 206265:.1f} arcsec"


def test_correction_on_a_random_field_leaves_the_differential_aberration_tilt():
    """An unbalanced field tilts the fit by the field's scale change (1 - b.v/c) acting on the
    offset of its centroid from the boresight: at most ~|v|/c |mean offset|, which the paper's
    boresight-only model does not include (measured: median 1 %, below 1.1 arcsec in 300 fields).
    """
    ratios = []
    for seed, date in enumerate(DATES * 10):
        q_true, u, r_cam, v_obs, r_geo_cam = _scene(seed + 17 * date[0], date, symmetric=False)
        before, after, expected = _errors(q_true, u, r_cam, v_obs)
        tilt = np.linalg.norm(v_obs) / C_MPS * np.linalg.norm(r_geo_cam[:, :2].mean(axis=0))
        assert abs(before - expected) < 1.5 * tilt + 0.01 * expected
        assert after < 1.5 * tilt + 0.01 * expected, f"seed {seed}"
        assert after < np.radians(1.5 / 3600.0)
        ratios.append(after / before)
    assert np.median(ratios) < 0.02, f"residual / aberration angle: {np.round(ratios, 4)}"


def test_correction_is_identity_without_velocity_and_orthogonal_to_boresight():
    rng = np.random.default_rng(5)
    q = Rotation.random(random_state=1).as_quat()
    np.testing.assert_allclose(_core.aberration_correction(q, np.zeros(3)), [0, 0, 0, 1], atol=0)
    q_ab = _core.aberration_correction(q, rng.normal(size=3) * 30_000.0)
    # A tilt of the boresight only: no rotation about the camera z axis.
    assert abs(q_ab[2]) < 1e-15
    assert np.linalg.norm(q_ab) == pytest.approx(1.0, abs=1e-15)


def test_annual_velocity_of_eq_19_follows_erfa_earth_velocity():
    """Eq. 19 is a circular ecliptic orbit at the mean speed.

    Measured over 2000-2025 against ERFA's heliocentric Earth velocity: direction within 1.25 deg
    (mean versus true anomaly and flight-path angle, both of order the eccentricity 0.0167), speed
    within -1.71 % .. +1.68 % (the paper quotes 1.66 % for the speed alone).
    """
    angles, speed_errors = [], []
    for year in range(2000, 2026):
        for month in (1, 3, 4, 6, 7, 9, 10, 12):
            tt1, tt2 = _tt_of_utc(year, month, 5, 0, 0, 0.0)
            v_helio, v_bary, _ = _earth_velocity(tt1, tt2)
            v = _core.annual_velocity_j2000(_t_j2000_s(tt1, tt2))
            assert np.linalg.norm(v) == pytest.approx(29_782.0, rel=1e-12)
            angles.append(np.degrees(_angle(v, v_helio)))
            speed_errors.append(np.linalg.norm(v) / np.linalg.norm(v_helio) - 1.0)
            # The barycentric velocity (what aberration uses) differs by the Sun's ~13 m/s.
            assert np.degrees(_angle(v, v_bary)) < 1.4
    assert max(angles) < 1.3, f"max direction error {max(angles):.3f} deg"
    assert max(np.abs(speed_errors)) < 0.018, f"speed error {min(speed_errors):.4f}..{max(speed_errors):.4f}"
    # The comparison discriminates: the error does vary over the year.
    assert max(speed_errors) - min(speed_errors) > 0.03
