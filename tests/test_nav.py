"""Relative navigation: dynamics and maps against solve_ivp, the filter against the simulator's
J2 physics, start-up with and without prior, gating, and every bad input of the spec."""

from __future__ import annotations

import csv
import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from farnav import SequenceError, _core
from farnav.cli import main as cli_main
from farnav.evaluate import navigation_metrics
from farnav.navigate import NavConfig, navigate, orbit_states_from, read_nav_csv
from farnav.simulate.formation import rtn_relative, write_synthetic_sequences
from farnav.simulate.orbit import (MU_EARTH, _accel, elements_to_state, roe_to_state,
                                   state_to_roe, sun_synchronous_inclination)
from farnav.simulate.scenario import Day, preset_scenario
from farnav.spec import NAV_COLUMNS

A = 6378137.0 + 750e3
INC = sun_synchronous_inclination(A)
N = math.sqrt(MU_EARTH / A**3)


def _two(t_end: float, yc: np.ndarray, yt: np.ndarray, t_eval: np.ndarray) -> tuple:
    y0 = np.concatenate([yc, yt])
    f = lambda t, y: np.concatenate([_accel(t, y[:6], True), _accel(t, y[6:], True)])  # noqa: E731
    sol = solve_ivp(f, (0.0, t_end), y0, method="DOP853", rtol=1e-12, atol=1e-6, t_eval=t_eval)
    y = sol.y.T
    return y[:, :3], y[:, 3:6], y[:, 6:9], y[:, 9:12]


def _chaser0() -> tuple[np.ndarray, np.ndarray]:
    return elements_to_state(A, 0.001, INC, 0.3, math.radians(90.0), math.radians(20.0))


def _target_from_roe(rc, vc, roe_m):
    r_rtn, v_rtn = _core.roe_to_rtn(list(roe_m), list(rc), list(vc), A)
    dcm = np.array(_rtn(rc, vc))
    w = np.linalg.norm(np.cross(rc, vc)) / (rc @ rc)
    v_in = np.asarray(v_rtn) + np.cross([0, 0, w], r_rtn)
    return rc + dcm.T @ np.asarray(r_rtn), vc + dcm.T @ v_in


def _rtn(r, v):
    rh = r / np.linalg.norm(r)
    nh = np.cross(r, v)
    nh /= np.linalg.norm(nh)
    return [rh, np.cross(nh, rh), nh]


def test_roe_maps_invert_each_other_and_match_damico_linear_map():
    rc, vc = _chaser0()
    roe = np.array([60.0, -12000.0, 150.0, -250.0, 200.0, 300.0])
    r, v = _core.roe_to_rtn(list(roe), list(rc), list(vc), A)
    back = _core.rtn_to_roe(r, v, list(rc), list(vc), A)
    np.testing.assert_allclose(back, roe, atol=1e-3)
    # The plain linear map of the simulator (independent code) on the same elements: equal up
    # to the curvature (y^2 / 2r = 10 m at 12 km) and the chaser's e = 0.001 (~12 m).
    from farnav.simulate.orbit import argument_of_latitude
    u = argument_of_latitude(rc[None], vc[None])
    pos, _ = roe_to_state(roe[None] / A, u)
    assert np.max(np.abs(np.asarray(r) - pos[0] * A)) < 40.0
    # The simulator's closed-form inverse of its linear map round-trips too.
    x, xd = roe_to_state(roe[None] / A, u)
    np.testing.assert_allclose(state_to_roe(x[0], xd[0], float(u[0])) * A, roe, atol=1e-6)


def test_j2_state_transition_against_solve_ivp_of_both_spacecraft():
    rc, vc = _chaser0()
    roe0 = np.array([20.0, 10000.0, 100.0, 250.0, -150.0, 300.0])
    rt, vt = _target_from_roe(rc, vc, roe0)
    t = np.linspace(0.0, 4 * 2 * math.pi / N, 17)
    r_c, v_c, r_t, v_t = _two(t[-1], np.r_[rc, vc], np.r_[rt, vt], t)
    true_rtn, _ = rtn_relative(r_c, v_c, r_t, v_t)
    orbits = t * N / (2 * math.pi)
    worst_n, worst_n_kepler = 0.0, 0.0
    for k in range(1, len(t)):
        h = np.cross(r_c[k], v_c[k])
        inc = math.acos(h[2] / np.linalg.norm(h))
        phi = np.array(_core.roe_stm_j2(A, inc, float(t[k])))
        pred, _ = _core.roe_to_rtn(list(phi @ roe0), list(r_c[k]), list(v_c[k]), A)
        err = np.asarray(pred) - true_rtn[k]
        # Radial and normal within a few metres over 4 orbits at 10 km (J2's short-period
        # motion, left out of the secular model); along-track a drift of ~10 m per orbit from
        # the initial osculating (not mean) da of 1 m, which the filter's process noise absorbs.
        assert abs(err[0]) < 5.0 and abs(err[2]) < 5.0, (k, err)
        assert abs(err[1]) < 3.0 + 12.0 * orbits[k], (k, err)
        phi_k = np.eye(6)
        phi_k[1, 0] = -1.5 * N * t[k]
        pred_k, _ = _core.roe_to_rtn(list(phi_k @ roe0), list(r_c[k]), list(v_c[k]), A)
        worst_n = max(worst_n, abs(err[2]))
        worst_n_kepler = max(worst_n_kepler, abs(pred_k[2] - true_rtn[k][2]))
    # J2's secular terms matter: without them (Keplerian STM) the normal error grows.
    assert worst_n_kepler > 1.5 * worst_n


def test_numerical_state_transition_against_solve_ivp_of_both_spacecraft():
    """The filter's propagation (linearised relative dynamics in the J2 field, chained over 30 s
    steps between chaser states) follows both spacecraft integrated by solve_ivp: radial and
    normal within 0.2 m over 4 orbits at 10 km, along-track a drift of 0.3 m per orbit (the
    second-order terms of a transition linearised at zero separation), where the secular model
    errs by tens of metres."""
    rc, vc = _chaser0()
    roe0 = np.array([20.0, 10000.0, 100.0, 250.0, -150.0, 300.0])
    rt, vt = _target_from_roe(rc, vc, roe0)
    period = 2 * math.pi / N
    t = np.arange(0.0, 4 * period, 30.0)
    r_c, v_c, r_t, v_t = _two(t[-1], np.r_[rc, vc], np.r_[rt, vt], t)
    true_rtn, _ = rtn_relative(r_c, v_c, r_t, v_t)
    x = roe0.copy()
    worst, worst_sec = 0.0, 0.0
    for k in range(1, len(t)):
        phi = np.array(_core.roe_stm_numerical(list(r_c[k - 1]), list(v_c[k - 1]), list(r_c[k]),
                                               list(v_c[k]), A, float(t[k] - t[k - 1])))
        x = phi @ x
        if k % 40 == 0:
            pred, _ = _core.roe_to_rtn(list(x), list(r_c[k]), list(v_c[k]), A)
            err = np.asarray(pred) - true_rtn[k]
            assert abs(err[0]) < 0.2 and abs(err[2]) < 0.2, (k, err)
            assert abs(err[1]) < 0.1 + 0.4 * t[k] / period, (k, err)
            worst = max(worst, float(np.abs(err).max()))
            h = np.cross(r_c[k], v_c[k])
            sec = np.array(_core.roe_stm_j2(A, math.acos(h[2] / np.linalg.norm(h)), float(t[k])))
            pred_s, _ = _core.roe_to_rtn(list(sec @ roe0), list(r_c[k]), list(v_c[k]), A)
            worst_sec = max(worst_sec, float(np.abs(np.asarray(pred_s) - true_rtn[k]).max()))
    assert worst_sec > 10.0 * worst, (worst_sec, worst)


def test_gauss_impulse_against_propagated_truth():
    rc, vc = _chaser0()
    roe0 = np.array([0.0, 8000.0, 0.0, 200.0, 0.0, 200.0])
    rt, vt = _target_from_roe(rc, vc, roe0)
    dv = np.array([0.005, 0.02, -0.01])
    dcm = np.array(_rtn(rc, vc))
    vc2 = vc + dcm.T @ dv
    t = np.array([0.0, 2 * 2 * math.pi / N])
    base = _two(t[-1], np.r_[rc, vc], np.r_[rt, vt], t)
    kick = _two(t[-1], np.r_[rc, vc2], np.r_[rt, vt], t)
    d_true = rtn_relative(*[x[-1:] for x in kick])[0][0] - rtn_relative(*[x[-1:] for x in base])[0][0]
    from farnav.simulate.orbit import argument_of_latitude
    u0 = float(argument_of_latitude(rc[None], vc[None])[0])
    b = np.array(_core.roe_impulse_matrix(u0, N))
    inc = INC
    phi = np.array(_core.roe_stm_j2(A, inc, float(t[-1])))
    r_end, v_end = kick[0][-1], kick[1][-1]
    p1, _ = _core.roe_to_rtn(list(phi @ (roe0 + b @ dv)), list(r_end), list(v_end), A)
    p0, _ = _core.roe_to_rtn(list(phi @ roe0), list(base[0][-1]), list(base[1][-1]), A)
    d_model = np.asarray(p1) - np.asarray(p0)
    # 2 cm/s along-track moves the target by 3 pi (2 dv / n) = 0.7 km in two orbits; the
    # Gauss equations get it to < 1 %
    assert np.linalg.norm(d_true) > 500.0
    assert np.linalg.norm(d_model - d_true) < 0.01 * np.linalg.norm(d_true)


# --------------------------------------------------------------------------------------------
# The filter on the simulator's sequences (synthetic lines of sight)


def _scenario(seed: int = 23, n_frames: int = 900):
    sc = preset_scenario("argon-campaign")
    return dataclasses.replace(
        sc, sequence=dataclasses.replace(sc.sequence, seed=seed),
        campaign=dataclasses.replace(sc.campaign, days=(
            Day(name="nav", start_offset_s=36000.0, n_frames=n_frames, cadence_s=30.0),)))


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("navseq")
    return write_synthetic_sequences(_scenario(), out, false_target_rate=0.03)[0]


def _copy(seq: Path, tmp_path: Path) -> Path:
    d = tmp_path / "s"
    shutil.copytree(seq, d)
    (d / "nav.csv").unlink(missing_ok=True)
    return d


def test_navigate_with_prior_is_consistent_and_gates_false_targets(seq, tmp_path):
    d = _copy(seq, tmp_path)
    s = navigate(d)
    assert s.with_prior and s.estimates == s.rows
    with open(d / "nav.csv", newline="") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == NAV_COLUMNS
    m = navigation_metrics(d / "nav.csv", d / "truth.csv")
    assert m["nav_within_3sigma_pct"] >= 90.0
    assert m["nav_range_err_median_2nd_half_pct"] < 5.0
    nav = read_nav_csv(d / "nav.csv")
    truth = list(csv.DictReader(open(d / "truth.csv")))
    false = np.array([r["false_target"] == "1" for r in truth])
    late = np.arange(len(truth)) > 60
    assert false[late].sum() >= 5
    assert not nav["measurement_used"][false & late].any()
    assert set(nav["status"]) <= {"ok", "reset"}


def test_navigate_without_prior_initialises_from_the_batch(seq, tmp_path):
    d = _copy(seq, tmp_path)
    (d / "target_prior.toml").unlink()
    s = navigate(d)
    assert not s.with_prior
    nav = read_nav_csv(d / "nav.csv")
    first = int(np.argmax(np.isfinite(nav["range_m"])))
    assert 0 < first < len(nav["range_m"])
    assert set(nav["status"][:first]) == {"initialising"}
    assert np.all(np.isnan(nav["range_m"][:first]))
    m = navigation_metrics(d / "nav.csv", d / "truth.csv")
    assert m["nav_within_3sigma_pct"] >= 90.0
    assert m["nav_range_err_median_pct"] < 5.0


def test_start_up_without_prior_is_not_held_back_by_lines_of_sight_seven_degrees_off(seq, tmp_path):
    # Paper mode's first lines of sight of a day come through the a-priori camera mount, about
    # 7 deg off, all the same way, until star identification converges.
    clean = _copy(seq, tmp_path / "clean")
    (clean / "target_prior.toml").unlink()
    navigate(clean)
    off = _copy(seq, tmp_path / "off")
    (off / "target_prior.toml").unlink()
    rows = list(csv.DictReader(open(off / "results.csv")))
    bad = [i for i, r in enumerate(rows) if r["target_found"] == "1"][:15]
    for i in bad:
        m = np.array([float(rows[i][f"los_j2000_{c}"]) for c in "xyz"])
        e = np.cross(m, [0.0, 0.0, 1.0])
        m = m + math.tan(math.radians(7.0)) * e / np.linalg.norm(e)
        m /= np.linalg.norm(m)
        rows[i].update({f"los_j2000_{c}": f"{v:.15f}" for c, v in zip("xyz", m)})
    with open(off / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    navigate(off)
    first = [int(np.argmax(np.isfinite(read_nav_csv(d / "nav.csv")["range_m"])))
             for d in (clean, off)]
    # at most one batch attempt later (iod_interval_s, 60 rows, and the attempt waits for a row
    # with a line of sight): it has 15 fewer lines of sight
    assert 0 < first[0] <= first[1] <= first[0] + 65, first
    m, m_clean = (navigation_metrics(d / "nav.csv", d / "truth.csv") for d in (off, clean))
    assert m["nav_within_3sigma_pct"] >= 90.0
    # 7.5 hours: the range is still settling (the clean run: 1.8 %)
    err, err_clean = (x["nav_range_err_median_2nd_half_pct"] for x in (m, m_clean))
    assert err < 5.0 and err <= err_clean + 0.5, (err, err_clean)


def test_no_line_of_sight_gives_empty_rows_with_status(seq, tmp_path):
    d = _copy(seq, tmp_path)
    rows = list(csv.DictReader(open(d / "results.csv")))
    with open(d / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            r.update(target_found="0", los_j2000_x="", los_j2000_y="", los_j2000_z="")
            w.writerow(r)
    (d / "orbit.csv").unlink()  # not even needed then
    navigate(d)
    nav = read_nav_csv(d / "nav.csv")
    assert set(nav["status"]) == {"no_measurements"}
    assert np.all(np.isnan(nav["range_m"])) and not nav["measurement_used"].any()


def _expect_bad(d: Path, capsys, *words):
    assert cli_main(["-q", "navigate", str(d)]) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, err
    assert not (d / "nav.csv").exists()


def test_missing_orbit_is_exit_2(seq, tmp_path, capsys):
    d = _copy(seq, tmp_path)
    (d / "orbit.csv").unlink()
    _expect_bad(d, capsys, "orbit.csv", "missing")


def test_malformed_orbit_names_row_and_field(seq, tmp_path, capsys):
    d = _copy(seq, tmp_path)
    lines = (d / "orbit.csv").read_text().splitlines()
    parts = lines[5].split(",")
    parts[3] = "abc"
    lines[5] = ",".join(parts)
    (d / "orbit.csv").write_text("\n".join(lines) + "\n")
    _expect_bad(d, capsys, "orbit.csv", "row 5", "r_j2000_z")


def test_orbit_times_out_of_order(seq, tmp_path, capsys):
    d = _copy(seq, tmp_path)
    lines = (d / "orbit.csv").read_text().splitlines()
    lines[3], lines[4] = lines[4], lines[3]
    (d / "orbit.csv").write_text("\n".join(lines) + "\n")
    _expect_bad(d, capsys, "orbit.csv", "row 4", "time_utc")


def test_maneuvers_out_of_order_and_bad_numbers(seq, tmp_path, capsys):
    d = _copy(seq, tmp_path)
    text = (d / "maneuvers.csv").read_text().splitlines()
    assert len(text) >= 3
    (d / "maneuvers.csv").write_text("\n".join([text[0], text[2], text[1]]) + "\n")
    _expect_bad(d, capsys, "maneuvers.csv", "row 2", "time_utc")
    bad = text[1].split(",")
    bad[2] = "nan"
    (d / "maneuvers.csv").write_text("\n".join([text[0], ",".join(bad)]) + "\n")
    _expect_bad(d, capsys, "maneuvers.csv", "row 1", "dv_rtn_y")


def test_non_finite_prior(seq, tmp_path, capsys):
    d = _copy(seq, tmp_path)
    text = (d / "target_prior.toml").read_text()
    lines = [("r_rtn = [nan, 30000.0, 0.0]" if ln.startswith("r_rtn") else ln)
             for ln in text.splitlines()]
    (d / "target_prior.toml").write_text("\n".join(lines) + "\n")
    _expect_bad(d, capsys, "target_prior.toml", "target_prior.r_rtn")


def test_nav_config_toml_and_unknown_key(tmp_path):
    p = tmp_path / "nav.toml"
    p.write_text("[navigation]\nsigma_los_arcsec = 15.0\norbit_window_s = 1200.0\n")
    cfg = NavConfig.load(p)
    assert cfg.sigma_los_arcsec == 15.0 and cfg.orbit_window_s == 1200.0
    p.write_text("[navigation]\nsigma_los = 15.0\n")
    with pytest.raises(SequenceError.__mro__[1]) as e:  # InputError family: ConfigError
        NavConfig.load(p)
    assert "navigation.sigma_los" in str(e.value)
    p.write_text("[navigation]\nsigma_los_arcsec = -1.0\n")
    with pytest.raises(Exception, match="sigma_los_arcsec"):
        NavConfig.load(p)


def test_orbit_smoothing_removes_gnss_noise(seq):
    from farnav.navigate import OrbitSmoother

    t, r, v = orbit_states_from(seq)
    truth = list(csv.DictReader(open(seq / "truth.csv")))
    from farnav.spec import parse_utc_many
    tt = parse_utc_many([x["time_utc"] for x in truth])
    rt = np.array([[float(x[f"r_chaser_j2000_{a}"]) for a in "xyz"] for x in truth])
    vt = np.array([[float(x[f"v_chaser_j2000_{a}"]) for a in "xyz"] for x in truth])
    rs, vs = OrbitSmoother(t, r, v, NavConfig()).states(tt)
    # 3 m / 3 cm/s of GNSS noise per axis: smoothed to well below (the residuals of a window's
    # polynomial over ~180 states, and the maneuvers' kinks)
    assert np.median(np.linalg.norm(rs - rt, axis=1)) < 1.5
    assert np.median(np.linalg.norm(vs - vt, axis=1)) < 0.01


@pytest.mark.slow
def test_filter_consistency_over_seeds(tmp_path):
    within, errs = [], []
    for seed in (1, 2, 3, 4, 5):
        d = write_synthetic_sequences(_scenario(seed, 1200), tmp_path / f"s{seed}",
                                      false_target_rate=0.02)[0]
        navigate(d)
        m = navigation_metrics(d / "nav.csv", d / "truth.csv")
        within.append(m["nav_within_3sigma_pct"])
        errs.append(m["nav_range_err_median_2nd_half_pct"])
    assert np.median(within) >= 90.0, within
    assert np.median(errs) < 3.0, errs


def test_oem_out_holds_the_estimate_and_orbit_oem_stands_in_for_orbit_csv(seq, tmp_path):
    """``--oem`` writes the target's J2000 states; read back by brahe (an independent reader)
    and expressed in the chaser's RTN frame they are nav.csv's estimates. Without orbit.csv, an
    orbit.oem of the same states gives the same navigation."""
    brahe = pytest.importorskip("brahe")
    import brahe.ccsds as bccsds

    from farnav.ccsds import write_oem
    from farnav.navigate import OrbitSmoother

    d = _copy(seq, tmp_path)
    assert cli_main(["navigate", str(d), "--oem", str(d / "target.oem")]) == 0
    nav = read_nav_csv(d / "nav.csv")
    has = np.isfinite(nav["range_m"])
    r_rtn_nav = np.stack([nav[f"r_rtn_{a}"] for a in "xyz"], axis=1)[has]
    states = bccsds.OEM.from_file(str(d / "target.oem")).segments[0].states
    assert len(states) == int(has.sum())
    r_t = np.array([s.position for s in states])
    v_t = np.array([s.velocity for s in states])
    tt = np.array([s.epoch.seconds_past_j2000_as_time_system(brahe.TimeSystem.TT)
                   for s in states])
    t, r_c, v_c = orbit_states_from(d)
    rc, vc = OrbitSmoother(t, r_c, v_c, NavConfig()).states(tt)
    r_rtn, _ = rtn_relative(rc, vc, r_t, v_t)
    np.testing.assert_allclose(r_rtn, r_rtn_nav, rtol=0, atol=1e-3)
    # orbit.oem in place of orbit.csv
    e = tmp_path / "e"
    shutil.copytree(d, e)
    write_oem(e / "orbit.oem", t, r_c, v_c, "CHASER")
    (e / "orbit.csv").unlink()
    (e / "nav.csv").unlink()
    navigate(e)
    nav_e = read_nav_csv(e / "nav.csv")
    # The OEM holds the states to its own digits: the same navigation within 0.1 % of range.
    np.testing.assert_allclose(nav_e["range_m"], nav["range_m"], rtol=1e-3, equal_nan=True)


def test_binary_nav_config_and_prior_are_exit_2_naming_the_file(seq, tmp_path, capsys):
    """Every TOML input goes through one reader: a binary file is a message, not a traceback."""
    d = _copy(seq, tmp_path)
    bad = tmp_path / "nav.toml"
    bad.write_bytes(b"\xff\xfe\x00binary")
    assert cli_main(["navigate", str(d), "--config", str(bad)]) == 2
    assert "nav.toml" in capsys.readouterr().err
    (d / "target_prior.toml").write_bytes(b"\xff\xfe\x00binary")
    assert cli_main(["navigate", str(d)]) == 2
    err = capsys.readouterr().err
    assert "target_prior.toml" in err and "UTF-8" in err


@pytest.mark.slow
def test_no_range_bias_from_maneuvers_on_exact_lines_of_sight(tmp_path):
    """An ARGON day (seed 24, day 3: 12 to 7 km, 6 cm/s normal and 1-2 cm/s tangential burns,
    a 250-300 m e/i ellipse) with exact inputs: no GNSS noise, no execution errors, 0.01 arcsec
    lines of sight. The secular J2 model left a +2.4 % range bias here (15 % of rows within
    3 sigma); the numerical transition leaves 0.16 %."""
    sc = preset_scenario("argon-campaign")
    sc = dataclasses.replace(
        sc, sequence=dataclasses.replace(sc.sequence, seed=24),
        navigation=dataclasses.replace(sc.navigation, maneuver_error_frac=0.0,
                                       maneuver_error_deg=0.0, gnss_sigma_r_m=0.0,
                                       gnss_sigma_v_mps=0.0),
        campaign=dataclasses.replace(sc.campaign, days=(sc.campaign.days[2],)))
    d = write_synthetic_sequences(sc, tmp_path / "s", sigma_los_arcsec=0.01)[0]
    for prior in (True, False):
        if not prior:
            (d / "target_prior.toml").unlink()
        navigate(d, config=NavConfig(sigma_los_arcsec=1.0))
        m = navigation_metrics(d / "nav.csv", d / "truth.csv")
        assert m["nav_range_err_median_2nd_half_pct"] < 0.5, (prior, m)
        assert m["nav_within_3sigma_pct"] >= 90.0, (prior, m)
