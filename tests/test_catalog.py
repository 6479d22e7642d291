"""The Hipparcos loader against an independent propagation (astropy / ERFA pmsafe)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from farnav.catalog import (HIP_EPOCH_JYEAR, StarTable, _parsed, catalog_file, load_hipparcos,
                            propagate_proper_motion)

ARCSEC = math.pi / (180.0 * 3600.0)


def _raw_row(hip: int) -> np.ndarray:
    arr = _parsed(str(catalog_file()))
    return arr[np.flatnonzero(arr[:, 0] == hip)[0]]


def _parallax_mas(hip: int) -> float:
    with open(catalog_file()) as fh:
        for line in fh:
            f = line.split()
            if int(f[0]) == hip:
                return float(f[6])
    raise KeyError(hip)


def _astropy_position(hip: int, epoch_jyear: float) -> tuple[float, float]:
    from astropy import units as u
    from astropy.coordinates import SkyCoord
    from astropy.time import Time

    row = _raw_row(hip)
    c = SkyCoord(ra=row[1] * u.rad, dec=row[2] * u.rad, pm_ra_cosdec=row[3] * u.mas / u.yr,
                 pm_dec=row[4] * u.mas / u.yr, distance=(1000.0 / _parallax_mas(hip)) * u.pc,
                 radial_velocity=0.0 * u.km / u.s, frame="icrs",
                 obstime=Time(HIP_EPOCH_JYEAR, format="jyear", scale="tt"))
    moved = c.apply_space_motion(new_obstime=Time(epoch_jyear, format="jyear", scale="tt"))
    return float(moved.ra.rad), float(moved.dec.rad)


def _sep(ra1, dec1, ra2, dec2) -> float:
    v1 = np.array([math.cos(dec1) * math.cos(ra1), math.cos(dec1) * math.sin(ra1), math.sin(dec1)])
    v2 = np.array([math.cos(dec2) * math.cos(ra2), math.cos(dec2) * math.sin(ra2), math.sin(dec2)])
    return math.atan2(np.linalg.norm(np.cross(v1, v2)), float(v1 @ v2))


def test_catalog_has_all_rows_and_parses_once():
    arr = _parsed(str(catalog_file()))
    assert arr.shape == (117955, 7)
    assert _parsed(str(catalog_file())) is arr


@pytest.mark.parametrize("hip", [32349, 91262, 87937])  # Sirius, Vega, Barnard's star
def test_position_matches_astropy_space_motion(hip):
    stars = load_hipparcos(mag_limit=12.0, epoch_jyear=2012.31)
    i = stars.index_of(hip)
    ra_ref, dec_ref = _astropy_position(hip, 2012.31)
    assert _sep(stars.ra_rad[i], stars.dec_rad[i], ra_ref, dec_ref) < 0.05 * ARCSEC


def test_position_matches_erfa_pmsafe_for_sirius():
    import erfa

    row = _raw_row(32349)
    # pmsafe takes d(RA)/dt, not mu_alpha*, and parallax in arcsec.
    out = erfa.pmsafe(row[1], row[2], row[3] * 1e-3 * ARCSEC / math.cos(row[2]),
                      row[4] * 1e-3 * ARCSEC, _parallax_mas(32349) * 1e-3, 0.0,
                      2400000.5 + 48348.5625, 0.0, 2451545.0 + (2012.31 - 2000.0) * 365.25, 0.0)
    ra_ref, dec_ref = out[0], out[1]
    stars = load_hipparcos(mag_limit=2.0, epoch_jyear=2012.31)
    i = stars.index_of(32349)
    assert _sep(stars.ra_rad[i], stars.dec_rad[i], ra_ref, dec_ref) < 0.05 * ARCSEC


def test_sirius_and_vega_known_positions_at_j2000():
    # SIMBAD ICRS J2000 positions: Sirius 06 45 08.917 -16 42 58.02, Vega 18 36 56.336 +38 47 01.28.
    stars = load_hipparcos(mag_limit=1.0, epoch_jyear=2000.0)
    for hip, ra_h, dec_d in ((32349, (6, 45, 8.917), (-16, 42, 58.02)),
                             (91262, (18, 36, 56.336), (38, 47, 1.28))):
        ra = math.radians(15.0 * (ra_h[0] + ra_h[1] / 60 + ra_h[2] / 3600))
        sign = -1.0 if dec_d[0] < 0 else 1.0
        dec = math.radians(sign * (abs(dec_d[0]) + dec_d[1] / 60 + dec_d[2] / 3600))
        i = stars.index_of(hip)
        assert _sep(stars.ra_rad[i], stars.dec_rad[i], ra, dec) < 0.1 * ARCSEC


def test_barnards_star_moves_about_10_3_arcsec_per_year():
    a = load_hipparcos(mag_limit=10.0, epoch_jyear=2000.0)
    b = load_hipparcos(mag_limit=10.0, epoch_jyear=2010.0)
    i, j = a.index_of(87937), b.index_of(87937)
    rate = _sep(a.ra_rad[i], a.dec_rad[i], b.ra_rad[j], b.dec_rad[j]) / ARCSEC / 10.0
    assert 10.2 < rate < 10.45


def test_magnitude_cut_and_table_layout():
    stars = load_hipparcos(mag_limit=5.0, epoch_jyear=2012.3)
    assert isinstance(stars, StarTable)
    assert stars.hip.dtype == np.int32
    assert np.all(stars.mag <= 5.0)
    assert 1300 < len(stars) < 1700
    arr = _parsed(str(catalog_file()))
    assert len(stars) == int(np.sum(arr[:, 5] <= 5.0))
    los = stars.los_j2000()
    assert los.shape == (len(stars), 3)
    np.testing.assert_allclose(np.linalg.norm(los, axis=1), 1.0, atol=1e-12)
    i = 0
    np.testing.assert_allclose(los[i], [math.cos(stars.dec_rad[i]) * math.cos(stars.ra_rad[i]),
                                        math.cos(stars.dec_rad[i]) * math.sin(stars.ra_rad[i]),
                                        math.sin(stars.dec_rad[i])])
    assert np.all((stars.ra_rad >= 0) & (stars.ra_rad < 2 * math.pi))
    with pytest.raises(KeyError):
        stars.index_of(1)  # a faint star, cut away


def test_zero_motion_is_identity():
    ra = np.array([0.1, 3.0])
    dec = np.array([-0.5, 1.2])
    r2, d2 = propagate_proper_motion(ra, dec, np.zeros(2), np.zeros(2), 21.0)
    np.testing.assert_allclose(r2, ra, atol=1e-14)
    np.testing.assert_allclose(d2, dec, atol=1e-14)
