"""CCSDS messages: AEM and OEM in, TDM, OEM and AEM out (spec: "CCSDS interchange").

Interpolation is checked against scipy (Slerp, KroghInterpolator, BarycentricInterpolator),
the files farnav writes are read back by an independent reader (brahe for AEM and OEM, a plain
KVN parse here for the TDM), and a simulated sequence is tracked from telemetry.csv and from
AEM + OEM sampled at another cadence.
"""

from __future__ import annotations

import csv
import math
import shutil
from pathlib import Path

import erfa
import numpy as np
import pytest
from scipy.interpolate import BarycentricInterpolator, KroghInterpolator
from scipy.spatial.transform import Rotation, Slerp

from farnav import ccsds, simulate, spec
from farnav.cli import main
from farnav.sequence import Sequence
from farnav.track import NO_ATTITUDE_STATUS, track_sequence

ARCSEC = math.pi / (180.0 * 3600.0)
T0 = "2012-04-25T12:00:00.000"
T0_S = spec.parse_utc(T0 + "Z")


def _epoch(dt_s: float) -> str:
    return ccsds.ccsds_epoch_from_tt(T0_S + dt_s)


def _aem(segments: list[dict], version: str = "2.0") -> str:
    """An AEM text; each segment: t (s after T0), q (n, 4) and metadata overrides."""
    out = [f"CCSDS_AEM_VERS = {version}", "COMMENT header comment",
           "CREATION_DATE = 2026-01-01T00:00:00", "ORIGINATOR = TEST", ""]
    for seg in segments:
        t, q = seg["t"], seg["q"]
        meta = {"OBJECT_NAME": "CHASER", "OBJECT_ID": "2010-028A", "CENTER_NAME": "EARTH",
                "REF_FRAME_A": "EME2000", "REF_FRAME_B": "SC_BODY_1", "TIME_SYSTEM": "UTC",
                "START_TIME": _epoch(t[0]), "STOP_TIME": _epoch(t[-1]),
                "ATTITUDE_TYPE": "QUATERNION"}
        meta.update(seg.get("meta", {}))
        out += ["META_START", "COMMENT metadata comment"]
        out += [f"{k} = {v}" for k, v in meta.items() if v is not None]
        out += ["META_STOP", "", "DATA_START", "COMMENT data comment"]
        epochs = seg.get("epochs") or [_epoch(x) for x in t]
        out += [f"{e} " + " ".join(repr(float(v)) for v in qq) for e, qq in zip(epochs, q)]
        out += ["DATA_STOP", ""]
    return "\n".join(out) + "\n"


def _oem(segments: list[dict], version: str = "2.0") -> str:
    out = [f"CCSDS_OEM_VERS = {version}", "CREATION_DATE = 2026-01-01T00:00:00",
           "ORIGINATOR = TEST", ""]
    for seg in segments:
        t, y = seg["t"], seg["y"]
        meta = {"OBJECT_NAME": "CHASER", "OBJECT_ID": "2010-028A", "CENTER_NAME": "EARTH",
                "REF_FRAME": "EME2000", "TIME_SYSTEM": "UTC", "START_TIME": _epoch(t[0]),
                "STOP_TIME": _epoch(t[-1])}
        meta.update(seg.get("meta", {}))
        out += ["META_START", "COMMENT metadata comment"]
        out += [f"{k} = {v}" for k, v in meta.items() if v is not None]
        out += ["META_STOP", "COMMENT data comment"]
        epochs = seg.get("epochs") or [_epoch(x) for x in t]
        out += [f"{e} " + " ".join(repr(float(v)) for v in row) for e, row in zip(epochs, y)]
        out.append("")
    return "\n".join(out) + "\n"


def _kepler(t_s: np.ndarray) -> np.ndarray:
    """A circular orbit (n, 6) in km, km/s: smooth enough to interpolate, with a known truth."""
    r, w = 7000.0, 2.0 * math.pi / 5800.0
    a = w * np.asarray(t_s, float)
    return np.column_stack([r * np.cos(a), r * np.sin(a) * 0.8, r * np.sin(a) * 0.6,
                            -r * w * np.sin(a), r * w * np.cos(a) * 0.8, r * w * np.cos(a) * 0.6])


def _rotating(t_s: np.ndarray) -> np.ndarray:
    """Attitudes (n, 4) turning about a fixed axis at 0.2 deg/s from a fixed start."""
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    start = Rotation.from_rotvec([0.3, -0.2, 0.1])
    return (Rotation.from_rotvec(np.outer(np.radians(0.2) * np.asarray(t_s), axis))
            * start).as_quat()


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------------------------------
# Reading and interpolation


def test_aem_slerp_segments_comments_and_coverage(tmp_path):
    t1 = np.arange(0.0, 10.0, 1.0)
    t2 = np.arange(20.0, 30.0, 2.0)
    path = _write(tmp_path, "a.aem", _aem([{"t": t1, "q": _rotating(t1)},
                                           {"t": t2, "q": _rotating(t2)}]))
    aem = ccsds.read_aem(path)
    assert len(aem.segments) == 2
    assert aem.segments[0].comments == ["metadata comment", "data comment"]
    assert aem.segments[0].interpolation == "LINEAR"
    q_all = aem.q_body_from_j2000
    np.testing.assert_allclose(np.abs(np.sum(q_all * np.vstack([_rotating(t1), _rotating(t2)]),
                                             axis=1)), 1.0, atol=1e-12)
    tq = np.array([0.5, 3.25, 9.0, 15.0, 21.0, 29.0, 40.0, -1.0])
    q, ok = aem.attitude_at(T0_S + tq)
    np.testing.assert_array_equal(ok, [True, True, True, False, True, False, False, False])
    ref = Slerp(T0_S + t1, Rotation.from_quat(_rotating(t1)))(T0_S + tq[:3])
    ang = (Rotation.from_quat(q[:3]) * ref.inv()).magnitude()
    assert np.all(ang < 1e-3 * ARCSEC)
    assert np.all(np.isnan(q[~ok]))
    # Rotation at a constant rate: SLERP between samples is the motion itself.
    ang = (Rotation.from_quat(q[ok]) * Rotation.from_quat(_rotating(tq[ok])).inv()).magnitude()
    assert np.all(ang < 1e-3 * ARCSEC)


def test_aem_useable_times_limit_coverage(tmp_path):
    t = np.arange(0.0, 10.0, 1.0)
    meta = {"USEABLE_START_TIME": _epoch(2.0), "USEABLE_STOP_TIME": _epoch(7.0)}
    aem = ccsds.read_aem(_write(tmp_path, "a.aem", _aem([{"t": t, "q": _rotating(t),
                                                            "meta": meta}])))
    _, ok = aem.attitude_at(T0_S + np.array([1.0, 2.0, 5.0, 7.0, 8.0]))
    np.testing.assert_array_equal(ok, [False, True, True, True, False])


@pytest.mark.parametrize(("frame_a", "frame_b", "direction", "inverted"), [
    ("EME2000", "SC_BODY_1", None, False),
    ("EME2000", "SC_BODY_1", "A2B", False),
    ("EME2000", "SC_BODY_1", "B2A", True),
    ("SC_BODY_1", "EME2000", None, True),
    ("SC_BODY_1", "EME2000", "B2A", False),
])
def test_aem_direction(tmp_path, frame_a, frame_b, direction, inverted):
    """A2B from EME2000 to the body is q_body_from_j2000; the other ways round invert it."""
    t = np.arange(0.0, 5.0)
    q = _rotating(t)
    meta = {"REF_FRAME_A": frame_a, "REF_FRAME_B": frame_b, "ATTITUDE_DIR": direction}
    aem = ccsds.read_aem(_write(tmp_path, "a.aem", _aem([{"t": t, "q": q, "meta": meta}])))
    got = Rotation.from_quat(aem.q_body_from_j2000)
    want = Rotation.from_quat(q).inv() if inverted else Rotation.from_quat(q)
    assert np.all((got * want.inv()).magnitude() < 1e-9)
    r_j2000 = np.array([0.0, 0.6, 0.8])
    np.testing.assert_allclose(got.apply(r_j2000),
                               want.apply(np.tile(r_j2000, (len(t), 1))), atol=1e-12)


def test_aem_scalar_first_quaternion_type(tmp_path):
    t = np.arange(0.0, 4.0)
    q = _rotating(t)
    text = _aem([{"t": t, "q": q[:, [3, 0, 1, 2]], "meta": {"QUATERNION_TYPE": "FIRST"}}])
    aem = ccsds.read_aem(_write(tmp_path, "a.aem", text))
    np.testing.assert_allclose(aem.q_body_from_j2000, q, atol=1e-15)


def test_aem_lagrange_honours_degree(tmp_path):
    t = np.arange(0.0, 40.0, 4.0)
    # A non-uniform motion, so that the degree matters.
    q = Rotation.from_rotvec(np.outer(1e-3 * t**2, [0.0, 0.6, 0.8])).as_quat()
    tq = np.array([5.0, 17.3, 30.9])
    for degree in (3, 5):
        meta = {"INTERPOLATION_METHOD": "LAGRANGE", "INTERPOLATION_DEGREE": str(degree)}
        aem = ccsds.read_aem(_write(tmp_path, "a.aem", _aem([{"t": t, "q": q, "meta": meta}])))
        got, ok = aem.attitude_at(T0_S + tq)
        assert ok.all()
        for k, tk in enumerate(tq):
            lo = int(np.clip(np.searchsorted(t, tk, "right") - (degree + 1) // 2, 0,
                             len(t) - degree - 1))
            nodes = slice(lo, lo + degree + 1)
            ref = BarycentricInterpolator(t[nodes], q[nodes])(tk)
            ref = ref / np.linalg.norm(ref)
            np.testing.assert_allclose(got[k] * np.sign(got[k] @ ref), ref, atol=1e-12)


@pytest.mark.parametrize("degree", [None, 3, 5, 9])
def test_oem_hermite_against_krogh(tmp_path, degree):
    t = np.arange(0.0, 1200.0, 60.0)
    y = _kepler(t)
    meta = {} if degree is None else {"INTERPOLATION": "HERMITE",
                                      "INTERPOLATION_DEGREE": str(degree)}
    oem = ccsds.read_oem(_write(tmp_path, "o.oem", _oem([{"t": t, "y": y, "meta": meta}])))
    seg = oem.segments[0]
    assert seg.interpolation == "HERMITE"
    assert seg.degree == (ccsds.DEFAULT_HERMITE_DEGREE if degree is None else degree)
    tq = np.array([30.0, 333.3, 1139.0])
    r, v, ok = oem.state_at(T0_S + tq)
    assert ok.all()
    m = max(2, (seg.degree + 2) // 2)
    for k, tk in enumerate(tq):
        lo = int(np.clip(np.searchsorted(t, tk, "right") - m // 2, 0, len(t) - m))
        tn = np.repeat(t[lo:lo + m], 2)
        yy = np.empty((2 * m, 3))
        yy[0::2], yy[1::2] = y[lo:lo + m, :3], y[lo:lo + m, 3:]
        krogh = KroghInterpolator(tn, yy)
        # 1 mm: the epochs are TT seconds since J2000 (~4e8 s, resolution 6e-8 s).
        np.testing.assert_allclose(r[k], 1000.0 * krogh(tk), rtol=0, atol=1e-3)
        np.testing.assert_allclose(v[k], 1000.0 * krogh.derivative(tk), rtol=0, atol=1e-6)
    # Against the orbit itself: 60 s samples of a 97 min orbit, mm-level with 4 nodes.
    if degree in (None, 9):
        np.testing.assert_allclose(r, 1000.0 * _kepler(tq)[:, :3], atol=1e-2)


def test_oem_lagrange_segments_and_gap(tmp_path):
    t1 = np.arange(0.0, 600.0, 60.0)
    t2 = np.arange(900.0, 1500.0, 60.0)
    meta = {"INTERPOLATION": "LAGRANGE", "INTERPOLATION_DEGREE": "5"}
    text = _oem([{"t": t1, "y": _kepler(t1), "meta": meta},
                 {"t": t2, "y": _kepler(t2), "meta": meta}], version="3.0")
    oem = ccsds.read_oem(_write(tmp_path, "o.oem", text))
    assert [s.comments for s in oem.segments] == [["metadata comment", "data comment"]] * 2
    tq = np.array([100.0, 700.0, 1000.0])
    r, v, ok = oem.state_at(T0_S + tq)
    np.testing.assert_array_equal(ok, [True, False, True])
    for k in (0, 2):
        tt = t1 if k == 0 else t2
        lo = int(np.clip(np.searchsorted(tt, tq[k], "right") - 3, 0, len(tt) - 6))
        ref = BarycentricInterpolator(tt[lo:lo + 6], _kepler(tt)[lo:lo + 6])(tq[k])
        np.testing.assert_allclose(r[k], 1000.0 * ref[:3], atol=1e-3)
        np.testing.assert_allclose(v[k], 1000.0 * ref[3:], atol=1e-6)
    assert np.isnan(r[1]).all() and np.isnan(v[1]).all()
    np.testing.assert_allclose(oem.r_m[:len(t1)], 1000.0 * _kepler(t1)[:, :3])


def test_oem_accelerations_and_covariance(tmp_path):
    """Nine numbers a line (with accelerations) and a covariance section after the data."""
    t = np.arange(0.0, 600.0, 60.0)
    y = _kepler(t)
    acc = np.column_stack([y, -y[:, :3] * 1e-6])
    text = _oem([{"t": t, "y": acc}])
    cov = ["COVARIANCE_START", f"EPOCH = {_epoch(0.0)}", "COV_REF_FRAME = EME2000"]
    cov += [" ".join(["1.0e-3"] * (k + 1)) for k in range(6)] + ["COVARIANCE_STOP", ""]
    path = _write(tmp_path, "o.oem", text + "\n".join(cov) + "\n")
    oem = ccsds.read_oem(path)
    np.testing.assert_allclose(oem.r_m, 1000.0 * y[:, :3])
    np.testing.assert_allclose(oem.v_mps, 1000.0 * y[:, 3:])
    assert len(oem.t_j2000_s) == len(t)


def test_epochs_day_of_year_and_time_systems(tmp_path):
    """Day-of-year epochs and TAI, TT, GPS are converted like ERFA does."""
    t = np.arange(0.0, 3.0)
    for ts, offset in (("UTC", 0.0), ("TAI", -34.0), ("TT", -34.0 - 32.184),
                       ("GPS", -34.0 + 19.0)):
        epochs = [f"2012-116T12:00:0{k}.000" for k in range(3)]
        text = _aem([{"t": t, "q": _rotating(t), "epochs": epochs,
                      "meta": {"TIME_SYSTEM": ts, "START_TIME": epochs[0],
                               "STOP_TIME": epochs[-1]}}])
        aem = ccsds.read_aem(_write(tmp_path, "a.aem", text))
        # 2012-04-25 (day 116) had TAI - UTC = 34 s.
        np.testing.assert_allclose(aem.t_j2000_s, T0_S + t + offset, atol=1e-6)
    u1, u2 = erfa.dtf2d("UTC", 2012, 4, 25, 12, 0, 0.0)
    tt1, tt2 = erfa.taitt(*erfa.utctai(u1, u2))
    assert abs(((tt1 - 2451545.0) + tt2) * 86400.0 - T0_S) < 1e-6


def test_irregular_lines_take_the_line_by_line_path(tmp_path):
    """Epochs of different widths and leading blanks read the same as the usual layout."""
    t = np.arange(0.0, 4.0)
    q = _rotating(t)
    epochs = ["2012-04-25T12:00:00", "  2012-04-25T12:00:01.5", "2012-04-25T12:00:02.25Z",
              "2012-04-25T12:00:03.000"]
    text = _aem([{"t": t, "q": q, "epochs": epochs}])
    aem = ccsds.read_aem(_write(tmp_path, "a.aem", text))
    np.testing.assert_allclose(aem.t_j2000_s - T0_S, [0.0, 1.5, 2.25, 3.0], atol=1e-6)


# ------------------------------------------------------------------------------------------
# Bad input: file, line and keyword named; exit 2 from the CLI


def _line_of(text: str, needle: str, nth: int = 0) -> int:
    lines = [i + 1 for i, s in enumerate(text.splitlines()) if needle in s]
    return lines[nth]


def _bad_aems() -> list[tuple[str, str, str, str, int]]:
    """(id, text, keyword, needle of the line that must be named, which occurrence)."""
    t = np.arange(0.0, 5.0)
    q = _rotating(t)
    out = []
    text = _aem([{"t": t, "q": q}], version="1.0")
    out.append(("version", text, "CCSDS_AEM_VERS", "CCSDS_AEM_VERS", 0))
    text = _aem([{"t": t, "q": q, "meta": {"REF_FRAME_A": "ICRF"}}])
    out.append(("frame", text, "REF_FRAME_A", "REF_FRAME_A", 0))
    text = _aem([{"t": t, "q": q, "meta": {"ATTITUDE_TYPE": "EULER_ANGLE"}}])
    out.append(("type", text, "ATTITUDE_TYPE", "ATTITUDE_TYPE", 0))
    text = _aem([{"t": t, "q": q}, {"t": t + 3.0, "q": q}])
    out.append(("overlap", text, "START_TIME", "START_TIME =", 1))
    epochs = [_epoch(x) for x in (0.0, 1.0, 3.0, 2.0, 4.0)]
    text = _aem([{"t": t, "q": q, "epochs": epochs}])
    out.append(("monotonic", text, "EPOCH", epochs[3] + " ", 0))
    text = _aem([{"t": t, "q": q, "meta": {"TIME_SYSTEM": "TDB"}}])
    out.append(("time_system", text, "TIME_SYSTEM", "TIME_SYSTEM", 0))
    text = _aem([{"t": t, "q": q * 2.0}])
    out.append(("norm", text, "QC", _epoch(0.0) + " ", 0))
    return out


def _bad_oems() -> list[tuple[str, str, str, str, int]]:
    t = np.arange(0.0, 300.0, 60.0)
    y = _kepler(t)
    out = []
    out.append(("version", _oem([{"t": t, "y": y}], version="1.0"), "CCSDS_OEM_VERS",
                "CCSDS_OEM_VERS", 0))
    out.append(("frame", _oem([{"t": t, "y": y, "meta": {"REF_FRAME": "ITRF"}}]), "REF_FRAME",
                "REF_FRAME", 0))
    out.append(("overlap", _oem([{"t": t, "y": y}, {"t": t + 120.0, "y": y}]), "START_TIME",
                "START_TIME =", 1))
    epochs = [_epoch(x) for x in (0.0, 60.0, 60.0, 180.0, 240.0)]
    out.append(("monotonic", _oem([{"t": t, "y": y, "epochs": epochs}]), "EPOCH",
                epochs[2] + " ", 1))
    out.append(("time_system", _oem([{"t": t, "y": y, "meta": {"TIME_SYSTEM": "UT1"}}]),
                "TIME_SYSTEM", "TIME_SYSTEM", 0))
    bad = _oem([{"t": t, "y": y}]).replace(repr(float(y[2, 4])), "fast")
    out.append(("number", bad, "Y_DOT", _epoch(120.0) + " ", 0))
    return out


@pytest.mark.parametrize(("name", "text", "keyword", "needle", "nth"), _bad_aems(),
                         ids=[c[0] for c in _bad_aems()])
def test_bad_aem_names_file_line_keyword(tmp_path, name, text, keyword, needle, nth):
    path = _write(tmp_path, "attitude.aem", text)
    with pytest.raises(ccsds.CcsdsError) as info:
        aem = ccsds.read_aem(path)
        aem.q_body_from_j2000  # noqa: B018 - the numbers are read here
    line = _line_of(text, needle, nth)
    msg = str(info.value)
    assert str(path) in msg and f"line {line}," in msg and f"keyword {keyword}" in msg, msg
    assert info.value.line == line and info.value.keyword == keyword


@pytest.mark.parametrize(("name", "text", "keyword", "needle", "nth"), _bad_oems(),
                         ids=[c[0] for c in _bad_oems()])
def test_bad_oem_names_file_line_keyword(tmp_path, name, text, keyword, needle, nth):
    path = _write(tmp_path, "orbit.oem", text)
    with pytest.raises(ccsds.CcsdsError) as info:
        ccsds.read_oem(path).v_mps  # noqa: B018
    line = _line_of(text, needle, nth)
    msg = str(info.value)
    assert str(path) in msg and f"line {line}," in msg and f"keyword {keyword}" in msg, msg


# ------------------------------------------------------------------------------------------
# Writers: round trips through independent readers


def _read_tdm_plain(path: Path) -> dict:
    """A plain KVN reading of a TDM (independent of the writer's library)."""
    meta: dict[str, str] = {}
    header: dict[str, str] = {}
    obs: dict[str, list[tuple[str, float]]] = {"ANGLE_1": [], "ANGLE_2": []}
    where = "header"
    for raw in path.read_text().splitlines():
        s = raw.strip()
        if not s or s.startswith("COMMENT"):
            continue
        if s in ("META_START", "META_STOP", "DATA_START", "DATA_STOP"):
            where = {"META_START": "meta", "DATA_START": "data"}.get(s, "none")
            continue
        key, _, value = (x.strip() for x in s.partition("="))
        if where == "header":
            header[key] = value
        elif where == "meta":
            meta[key] = value
        elif where == "data":
            epoch, number = value.split()
            obs[key].append((epoch, float(number)))
    return {"header": header, "meta": meta, "obs": obs}


def test_tdm_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    los = rng.standard_normal((50, 3))
    los /= np.linalg.norm(los, axis=1)[:, None]
    times = [spec.format_utc(T0_S + 30.0 * k) for k in range(50)]
    path = ccsds.write_tdm(tmp_path / "los.tdm", times, los)
    tdm = _read_tdm_plain(path)
    assert tdm["header"]["CCSDS_TDM_VERS"] == "2.0"
    m = tdm["meta"]
    assert (m["TIME_SYSTEM"], m["PARTICIPANT_1"], m["PARTICIPANT_2"], m["MODE"], m["PATH"],
            m["ANGLE_TYPE"], m["REFERENCE_FRAME"]) == ("UTC", "CHASER", "TARGET", "SEQUENTIAL",
                                                      "2,1", "RADEC", "EME2000")
    ra = np.array([v for _, v in tdm["obs"]["ANGLE_1"]])
    dec = np.array([v for _, v in tdm["obs"]["ANGLE_2"]])
    assert [e for e, _ in tdm["obs"]["ANGLE_1"]] == [t[:-1] for t in times]
    # Full double precision: the same directions to the last bits.
    back = np.column_stack([np.cos(np.radians(dec)) * np.cos(np.radians(ra)),
                            np.cos(np.radians(dec)) * np.sin(np.radians(ra)),
                            np.sin(np.radians(dec))])
    assert np.max(np.linalg.norm(back - los, axis=1)) < 1e-14
    assert np.all((ra >= 0.0) & (ra < 360.0)) and np.all(np.abs(dec) <= 90.0)
    # RA, Dec as ERFA defines them.
    ra_e, dec_e = erfa.c2s(los)
    np.testing.assert_allclose(np.radians(ra), erfa.anp(ra_e), atol=1e-14)
    np.testing.assert_allclose(np.radians(dec), dec_e, atol=1e-14)


def test_tdm_needs_a_line_of_sight(tmp_path):
    with pytest.raises(ValueError, match="at least one"):
        ccsds.write_tdm(tmp_path / "los.tdm", [], np.zeros((0, 3)))
    assert not (tmp_path / "los.tdm").exists()


def test_oem_round_trip_through_brahe(tmp_path):
    bccsds = pytest.importorskip("brahe.ccsds")
    import brahe

    t = T0_S + np.arange(0.0, 600.0, 10.0)
    y = _kepler(t - T0_S) * 1000.0
    path = ccsds.write_oem(tmp_path / "target.oem", t, y[:, :3], y[:, 3:], "TARGET",
                           comments=["round trip"])
    other = bccsds.OEM.from_file(str(path))
    seg = other.segments[0]
    assert (seg.ref_frame, seg.center_name, seg.object_name, seg.time_system) == (
        "EME2000", "EARTH", "TARGET", "UTC")
    assert seg.interpolation == "HERMITE" and seg.interpolation_degree == 7
    states = seg.states
    assert len(states) == len(t)
    r = np.array([s.position for s in states])
    v = np.array([s.velocity for s in states])
    np.testing.assert_allclose(r, y[:, :3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(v, y[:, 3:], rtol=0, atol=1e-9)
    tt = np.array([s.epoch.seconds_past_j2000_as_time_system(brahe.TimeSystem.TT)
                   for s in states])
    np.testing.assert_allclose(tt, t, rtol=0, atol=1e-6)
    back = ccsds.read_oem(path)
    np.testing.assert_allclose(back.t_j2000_s, t, atol=1e-6)
    np.testing.assert_allclose(back.r_m, y[:, :3], rtol=1e-15, atol=1e-9)


def test_oem_leaves_out_states_without_estimate(tmp_path):
    t = T0_S + np.arange(0.0, 300.0, 60.0)
    y = _kepler(t - T0_S) * 1000.0
    y[:2] = np.nan
    back = ccsds.read_oem(ccsds.write_oem(tmp_path / "t.oem", t, y[:, :3], y[:, 3:], "TARGET"))
    np.testing.assert_allclose(back.t_j2000_s, t[2:], atol=1e-6)
    with pytest.raises(ValueError, match="finite"):
        ccsds.write_oem(tmp_path / "u.oem", t[:2], y[:2, :3], y[:2, 3:], "TARGET")


def test_aem_round_trip_through_brahe(tmp_path):
    bccsds = pytest.importorskip("brahe.ccsds")
    t = T0_S + np.arange(0.0, 20.0, 0.1)
    q = _rotating(t - T0_S)
    path = ccsds.write_aem(tmp_path / "attitude.aem", t, q, "CHASER")
    other = bccsds.AEM.from_file(str(path))
    seg = other.segments[0]
    assert (seg.ref_frame_a, seg.ref_frame_b, seg.attitude_type) == (
        "EME2000", "SC_BODY_1", "QUATERNION")
    qb = np.array([s.quaternion.to_vector(False) for s in seg.states])  # (x, y, z, w)
    np.testing.assert_allclose(qb, q, rtol=0, atol=1e-15)
    back = ccsds.read_aem(path)
    np.testing.assert_allclose(back.q_body_from_j2000, q, atol=1e-15)
    np.testing.assert_allclose(back.t_j2000_s, t, atol=1e-6)


# ------------------------------------------------------------------------------------------
# Sequences: telemetry without attitude, messages as the source, both ways the same LOS


def _empty_telemetry_fields(seq: Path, prefixes: tuple[str, ...]) -> None:
    tel = seq / "telemetry.csv"
    with open(tel, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k in r:
            if k.startswith(prefixes):
                r[k] = ""
    with open(tel, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _results(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _los(rows: list[dict[str, str]]) -> np.ndarray:
    return np.array([[float(r[f"los_j2000_{c}"]) if r["target_found"] == "1" else np.nan
                      for c in "xyz"] for r in rows])


@pytest.fixture(scope="module")
def sim_seq(tmp_path_factory) -> tuple[Path, object]:
    """A short simulated sequence (25 frames at 30 s) and its scenario."""
    sc = simulate.override(simulate.preset_scenario("far-8km"), n_frames=25)
    out = tmp_path_factory.mktemp("ccsds") / "seq"
    simulate.simulate(sc, out, progress=False)
    return out, sc


def _copy(seq: Path, dest: Path, messages: bool) -> Path:
    shutil.copytree(seq, dest)
    if not messages:
        (dest / "attitude.aem").unlink()
        (dest / "orbit.oem").unlink()
    return dest


def test_simulator_writes_messages_of_the_telemetry(sim_seq):
    seq, _ = sim_seq
    s = Sequence.open(seq)  # attitude and velocity from the messages
    with open(seq / "telemetry.csv", newline="") as fh:
        tel = list(csv.DictReader(fh))
    q_tel = np.array([[float(r[f"q_body_from_j2000_{c}"]) for c in "xyzw"] for r in tel])
    v_tel = np.array([[float(r[f"v_j2000_{c}"]) for c in "xyz"] for r in tel])
    q = np.array([f.q_body_from_j2000 for f in s.frames])
    v = np.array([f.v_j2000_mps for f in s.frames])
    ang = (Rotation.from_quat(q) * Rotation.from_quat(q_tel).inv()).magnitude()
    assert np.max(ang) < 1e-3 * ARCSEC
    np.testing.assert_allclose(v, v_tel, atol=1e-6)


def test_simulator_messages_are_reproducible(sim_seq, tmp_path):
    seq, sc = sim_seq
    from farnav.simulate.engine import SequenceSimulator, World
    from farnav.simulate.messages import write_messages

    write_messages(SequenceSimulator(World(sc), 0), tmp_path)
    for name in ("attitude.aem", "orbit.oem"):
        assert (tmp_path / name).read_bytes() == (seq / name).read_bytes(), name


def test_los_same_from_csv_and_from_messages_at_another_cadence(sim_seq, tmp_path):
    seq, sc = sim_seq
    a = _copy(seq, tmp_path / "csv", messages=False)
    b = _copy(seq, tmp_path / "ccsds", messages=True)
    from farnav.simulate.engine import SequenceSimulator, World
    from farnav.simulate.messages import write_messages

    sim = SequenceSimulator(World(sc), 0)
    write_messages(sim, b, cadence_s=7.0, offset_s=3.1)  # 7 s samples, frames every 30 s
    _empty_telemetry_fields(b, ("q_body_from_j2000_", "v_j2000_"))
    aem = ccsds.read_aem(b / "attitude.aem")
    assert len(aem.t_j2000_s) > 3 * len(sim.t_s)
    track_sequence(a, progress=False)
    assert main(["-q", "track", str(b), "--tdm", str(b / "los.tdm")]) == 0
    ra, rb = _results(a / "results.csv"), _results(b / "results.csv")
    la, lb = _los(ra), _los(rb)
    both = np.isfinite(la[:, 0]) & np.isfinite(lb[:, 0])
    assert both.sum() >= 0.8 * len(ra)
    ang = np.arccos(np.clip(np.sum(la[both] * lb[both], axis=1), -1.0, 1.0)) / ARCSEC
    assert np.median(ang) < 1.0, ang
    # The TDM carries the lines of sight of results.csv.
    tdm = _read_tdm_plain(b / "los.tdm")
    found = [r for r in rb if r["target_found"] == "1"]
    assert [e for e, _ in tdm["obs"]["ANGLE_1"]] == [r["time_utc"][:-1] for r in found]
    ra_deg = np.radians([v for _, v in tdm["obs"]["ANGLE_1"]])
    dec_deg = np.radians([v for _, v in tdm["obs"]["ANGLE_2"]])
    back = np.column_stack([np.cos(dec_deg) * np.cos(ra_deg), np.cos(dec_deg) * np.sin(ra_deg),
                            np.sin(dec_deg)])
    lf = _los(found)
    sep = np.arccos(np.clip(np.sum(back * lf, axis=1) / np.linalg.norm(lf, axis=1), -1, 1))
    assert np.max(sep) / ARCSEC < 0.1


def test_frames_outside_coverage_have_no_attitude(sim_seq, tmp_path):
    seq, _ = sim_seq
    b = _copy(seq, tmp_path / "part", messages=True)
    full = ccsds.read_aem(seq / "attitude.aem")
    t, q = full.t_j2000_s, full.q_body_from_j2000
    keep = slice(5, 20)  # frames 5..19 covered
    ccsds.write_aem(b / "attitude.aem", t[keep], q[keep], "CHASER")
    orbit = ccsds.read_oem(seq / "orbit.oem")
    ccsds.write_oem(b / "orbit.oem", orbit.t_j2000_s[:10], orbit.r_m[:10], orbit.v_mps[:10],
                    "CHASER")
    s = Sequence.open(b)
    has_q = np.array([f.q_body_from_j2000 is not None for f in s.frames])
    has_v = np.array([f.v_j2000_mps is not None for f in s.frames])
    np.testing.assert_array_equal(np.flatnonzero(has_q), np.arange(5, 20))
    np.testing.assert_array_equal(np.flatnonzero(has_v), np.arange(10))
    track_sequence(b, progress=False)
    rows = _results(b / "results.csv")
    status = [r["status"] for r in rows]
    assert all(st == NO_ATTITUDE_STATUS for k, st in enumerate(status) if not has_q[k])
    assert not any(st == NO_ATTITUDE_STATUS for k, st in enumerate(status) if has_q[k])
    for k, r in enumerate(rows):
        if not has_q[k]:
            assert r["target_found"] == "0" and r["los_j2000_x"] == ""
    # Before the first attitude there is no camera attitude; after the last, the last one.
    assert rows[0]["q_cam_from_j2000_x"] == ""
    assert rows[20]["q_cam_from_j2000_x"] == rows[19]["q_cam_from_j2000_x"] != ""


def test_empty_telemetry_quaternion_without_messages(sim_seq, tmp_path):
    seq, _ = sim_seq
    b = _copy(seq, tmp_path / "noatt", messages=False)
    _empty_telemetry_fields(b, ("q_body_from_j2000_",))
    s = Sequence.open(b)
    assert all(f.q_body_from_j2000 is None for f in s.frames)
    assert all(f.v_j2000_mps is not None for f in s.frames)
    with open(b / "telemetry.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    rows[3]["q_body_from_j2000_w"] = "1.0"  # one field of four: an error
    with open(b / "telemetry.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    assert main(["-q", "track", str(b)]) == 2


@pytest.mark.parametrize("case", ["aem-frame", "aem-version", "oem-monotonic", "oem-time"])
def test_cli_exit_2_on_bad_message(sim_seq, tmp_path, capsys, case):
    seq, _ = sim_seq
    b = _copy(seq, tmp_path / "bad", messages=True)
    name = "attitude.aem" if case.startswith("aem") else "orbit.oem"
    text = (b / name).read_text()
    swap = {"aem-frame": ("REF_FRAME_A          = EME2000", "REF_FRAME_A = ICRF"),
            "aem-version": ("CCSDS_AEM_VERS       = 2.0", "CCSDS_AEM_VERS = 1.0"),
            "oem-time": ("TIME_SYSTEM          = UTC", "TIME_SYSTEM = MET")}
    if case in swap:
        old, new = swap[case]
        assert old in text
        text = text.replace(old, new)
        line, keyword = _line_of(text, new), new.split()[0]
    else:
        lines = text.splitlines()
        data = [i for i, s in enumerate(lines) if s[:4].isdigit()]
        lines[data[3]], lines[data[4]] = lines[data[4]], lines[data[3]]
        text = "\n".join(lines) + "\n"
        line, keyword = data[4] + 1, "EPOCH"
    (b / name).write_text(text)
    assert main(["-q", "track", str(b)]) == 2
    err = capsys.readouterr().err
    assert f"{b / name}, line {line}, keyword {keyword}" in err, err
