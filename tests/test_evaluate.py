"""Tests of farnav.evaluate on hand-built sequences with known errors."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))

from conftest_report_helpers import (ARCSEC, SMALL_CAMERA, add_unknown_columns,  # noqa: E402
                                     make_sequence, read_csv, write_csv)

from farnav.errors import InputError  # noqa: E402
from farnav.evaluate import (COMBINED_JSON, METRICS_JSON, Evaluation,  # noqa: E402
                             evaluate_sequences, load_run, rotation_angle_arcsec)


def _one(seq: Path, results: Path | None = None, **kw) -> dict:
    ev = evaluate_sequences([(seq, results)], **kw)
    assert isinstance(ev, Evaluation)
    return next(iter(ev.per_sequence.values()))


def test_offsets_classify_hits_and_pixel_thresholds(tmp_path):
    off = np.array([[0.5, 0.0], [1.5, 0.0], [0.0, 0.5], [0.0, 1.5], [5.0, 0.0],
                    [0.5, 1.5], [2.5, 0.0], [0.0, 0.0]])
    seq = make_sequence(tmp_path / "s", n=len(off), offsets_px=off)
    ev = evaluate_sequences([(seq, None)], write_json=False)
    fe = ev.frame_errors[0]
    # 5 px misses (a false target on a visible frame); 2.5 px is within the 3 px hit radius.
    assert fe.hit.tolist() == [True, True, True, True, False, True, True, True]
    ax, ay = np.abs(fe.err_x_px), np.abs(fe.err_y_px)
    with np.errstate(invalid="ignore"):
        assert (ax < 1).tolist() == [True, False, True, True, False, True, False, True]
        assert (ax < 2).tolist() == [True, True, True, True, False, True, False, True]
        assert (ay < 1).tolist() == [True, True, True, False, False, False, True, True]
    # Undistorted camera: a 0.5 px offset near the principal point is close to 0.5 px of angle.
    assert ax[0] == pytest.approx(0.5, abs=2e-3)
    assert ax[1] == pytest.approx(1.5, abs=5e-3)
    m = ev.per_sequence["s"]
    assert m["n_frames"] == 8 and m["n_visible"] == 8 and m["n_reported"] == 8
    assert m["n_hits"] == 7
    assert m["hit_rate_pct"] == pytest.approx(100 * 7 / 8)
    assert m["x_err_lt_1px_pct"] == pytest.approx(100 * 5 / 7)
    assert m["x_err_lt_2px_pct"] == pytest.approx(100 * 6 / 7)
    assert m["y_err_lt_1px_pct"] == pytest.approx(100 * 5 / 7)
    assert m["y_err_lt_2px_pct"] == pytest.approx(100.0)
    assert m["xy_err_lt_1px_pct"] == pytest.approx(100 * 3 / 7)
    assert m["false_target_of_reported_pct"] == pytest.approx(100 / 8)
    assert m["n_wrong_object"] == 1
    assert math.isnan(m["false_target_of_absent_pct"])  # no absent frames
    px_x = math.degrees(math.atan(1 / SMALL_CAMERA.fx)) * 3600
    assert m["pixel_x_arcsec"] == pytest.approx(px_x)
    mean_abs_x = np.mean(np.abs(fe.err_x_rad[fe.hit])) / ARCSEC
    assert m["x_err_mean_abs_arcsec"] == pytest.approx(mean_abs_x)
    assert m["x_err_mean_abs_arcsec"] == pytest.approx(px_x * (0.5 + 1.5 + 0.5 + 2.5) / 7, rel=5e-3)


def test_angle_error_matches_independent_pixel_geometry(tmp_path):
    # Cross-check against the pinhole geometry directly: for an undistorted camera the x angle
    # error is atan((x_rep - cx) / fx) - atan((x_true - cx) / fx) when the attitude is exact.
    off = np.column_stack([np.linspace(-2.0, 2.0, 12), np.linspace(1.0, -1.0, 12)])
    seq = make_sequence(tmp_path / "s", n=12, offsets_px=off)
    ev = evaluate_sequences([(seq, None)], write_json=False)
    fe = ev.frame_errors[0]
    _, truth_rows = read_csv(seq / "truth.csv")
    _, res_rows = read_csv(seq / "results.csv")
    cam = SMALL_CAMERA
    xt = np.array([float(r[3]) for r in truth_rows])
    yt = np.array([float(r[4]) for r in truth_rows])
    xr = np.array([float(r[3]) for r in res_rows])
    yr = np.array([float(r[4]) for r in res_rows])
    cx, cy = cam.principal_point
    ex = np.arctan((xr - cx) / cam.fx) - np.arctan((xt - cx) / cam.fx)
    # atan2(y, z) of the unit direction equals atan(yu / fy) even off-axis.
    ey = np.arctan((yr - cy) / cam.fy) - np.arctan((yt - cy) / cam.fy)
    np.testing.assert_allclose(fe.err_x_rad, ex, atol=1e-10)
    np.testing.assert_allclose(fe.err_y_rad, ey, atol=1e-10)


def test_false_targets_in_absent_frames(tmp_path):
    n = 10
    visible = np.array([1, 1, 1, 1, 1, 1, 0, 0, 0, 0], bool)
    found = np.array([1, 1, 1, 1, 1, 0, 1, 0, 0, 0], bool)
    seq = make_sequence(tmp_path / "s", n=n, visible=visible, found=found)
    m = _one(seq, write_json=False)
    assert m["n_visible"] == 6 and m["n_absent"] == 4 and m["n_reported"] == 6
    assert m["n_hits"] == 5
    assert m["hit_rate_pct"] == pytest.approx(100 * 5 / 6)
    assert m["n_false_targets"] == 1 and m["n_false_in_absent"] == 1
    assert m["false_target_of_reported_pct"] == pytest.approx(100 / 6)
    assert m["false_target_of_absent_pct"] == pytest.approx(25.0)
    assert m["absent_no_report_pct"] == pytest.approx(75.0)


def test_known_attitude_rotation_is_recovered(tmp_path):
    seq = make_sequence(tmp_path / "s", n=15, att_err_rotvec=[10 * ARCSEC, 0, 0])
    m = _one(seq, write_json=False)
    assert m["attitude_err_median_arcsec"] == pytest.approx(10.0, abs=1e-5)
    assert m["attitude_err_mean_arcsec"] == pytest.approx(10.0, abs=1e-5)
    assert m["attitude_err_p95_arcsec"] == pytest.approx(10.0, abs=1e-5)
    # Telemetry is exact here, so the estimated mount inherits the same 10 arcsec error.
    assert m["mount_err_median_arcsec"] == pytest.approx(10.0, abs=1e-4)
    assert m["mount_err_final_arcsec"] == pytest.approx(10.0, abs=1e-4)
    assert m["mount_filter_err_median_arcsec"] == pytest.approx(10.0, abs=1e-4)


def test_rotation_angle_matches_quaternion_dot_formula():
    rng = np.random.default_rng(3)
    a = Rotation.random(50, random_state=rng)
    b = Rotation.from_rotvec(rng.normal(scale=1e-4, size=(50, 3))) * a
    qa, qb = a.as_quat(), b.as_quat()
    dot = np.abs(np.sum(qa * qb, axis=1)).clip(max=1.0)
    ref = 2 * np.arccos(dot) / ARCSEC
    np.testing.assert_allclose(rotation_angle_arcsec(qa, qb), ref, rtol=1e-5)
    np.testing.assert_allclose(rotation_angle_arcsec(qa, -qb), ref, rtol=1e-5)


def test_q_and_minus_q_give_the_same_metrics(tmp_path):
    rv = np.zeros((12, 3))
    rv[:, 1] = np.linspace(0, 30, 12) * ARCSEC
    seq = make_sequence(tmp_path / "s", n=12, att_err_rotvec=rv,
                        offsets_px=np.full((12, 2), 0.3))
    before = _one(seq, write_json=False)
    header, rows = read_csv(seq / "results.csv")
    qcols = [i for i, h in enumerate(header)
             if h.startswith(("q_cam_from_j2000", "q_cam_from_body"))]
    for r in rows:
        for i in qcols:
            r[i] = repr(-float(r[i]))
    write_csv(seq / "results.csv", header, rows)
    header, rows = read_csv(seq / "truth.csv")
    qcols = [i for i, h in enumerate(header) if h.startswith("q_cam_from_j2000")]
    for r in rows[::2]:
        for i in qcols:
            r[i] = repr(-float(r[i]))
    write_csv(seq / "truth.csv", header, rows)
    after = _one(seq, write_json=False)
    for key, v in before.items():
        if isinstance(v, float) and math.isnan(v):
            assert math.isnan(after[key]), key
        else:
            assert after[key] == pytest.approx(v, rel=1e-9, abs=1e-7), key


def test_settled_attitude_error_skips_start_and_star_poor_frames(tmp_path):
    n = 20
    rv = np.zeros((n, 3))
    rv[:10, 0] = 100 * ARCSEC  # filter start-up
    rv[10:, 0] = 5 * ARCSEC
    rv[15:17, 0] = 500 * ARCSEC  # too few stars there
    nsv = np.full(n, 12)
    nsv[15:17] = 2
    seq = make_sequence(tmp_path / "s", n=n, att_err_rotvec=rv, n_stars_visible=nsv)
    m = _one(seq, write_json=False)
    assert m["attitude_err_settled_median_arcsec"] == pytest.approx(5.0, abs=1e-5)
    assert m["n_settled"] == 8
    # Without the column, only the first 10 frames are dropped.
    seq2 = make_sequence(tmp_path / "t", n=n, att_err_rotvec=rv, truth_extras=False)
    m2 = _one(seq2, write_json=False)
    assert m2["n_settled"] == 10
    assert math.isnan(m2["mount_err_median_arcsec"])


def test_results_in_other_order_match_by_frame(tmp_path):
    off = np.column_stack([np.linspace(0, 4, 10), np.zeros(10)])
    seq = make_sequence(tmp_path / "s", n=10, offsets_px=off)
    before = _one(seq, write_json=False)
    header, rows = read_csv(seq / "results.csv")
    write_csv(seq / "results.csv", header, rows[::-1])
    header, rows = read_csv(seq / "truth.csv")
    write_csv(seq / "truth.csv", header, rows[3:] + rows[:3])
    assert _one(seq, write_json=False) == pytest.approx(before, nan_ok=True)


def test_missing_frame_in_results_raises_naming_the_file(tmp_path):
    seq = make_sequence(tmp_path / "s", n=6)
    header, rows = read_csv(seq / "results.csv")
    write_csv(seq / "results.csv", header, rows[:-1])
    with pytest.raises(InputError) as exc:
        evaluate_sequences([(seq, None)], write_json=False)
    assert exc.value.path.name == "results.csv"
    assert exc.value.field == "frame"
    assert "frames/00005.png" in str(exc.value)


def test_unknown_frame_in_results_raises_naming_row_and_field(tmp_path):
    seq = make_sequence(tmp_path / "s", n=6)
    header, rows = read_csv(seq / "results.csv")
    rows[2][0] = "frames/other.png"
    write_csv(seq / "results.csv", header, rows)
    with pytest.raises(InputError) as exc:
        evaluate_sequences([(seq, None)], write_json=False)
    assert exc.value.path.name == "results.csv"
    assert exc.value.row == 3 and exc.value.field == "frame"
    assert "results.csv, row 3, field 'frame'" in str(exc.value)


def test_duplicate_frame_in_truth_raises(tmp_path):
    seq = make_sequence(tmp_path / "s", n=6)
    header, rows = read_csv(seq / "truth.csv")
    rows[4] = list(rows[1])
    write_csv(seq / "truth.csv", header, rows)
    with pytest.raises(InputError) as exc:
        evaluate_sequences([(seq, None)], write_json=False)
    assert exc.value.path.name == "truth.csv" and exc.value.row == 5


def test_found_without_position_raises(tmp_path):
    seq = make_sequence(tmp_path / "s", n=6)
    header, rows = read_csv(seq / "results.csv")
    rows[1][header.index("target_y")] = ""
    write_csv(seq / "results.csv", header, rows)
    with pytest.raises(InputError) as exc:
        evaluate_sequences([(seq, None)], write_json=False)
    assert (exc.value.path.name, exc.value.row, exc.value.field) == ("results.csv", 2, "target_y")


def test_bad_quaternion_and_bad_flag_raise(tmp_path):
    seq = make_sequence(tmp_path / "s", n=6)
    header, rows = read_csv(seq / "results.csv")
    good = [list(r) for r in rows]
    rows[3][header.index("q_cam_from_j2000_w")] = "7"
    write_csv(seq / "results.csv", header, rows)
    with pytest.raises(InputError) as exc:
        evaluate_sequences([(seq, None)], write_json=False)
    assert exc.value.row == 4 and exc.value.field.startswith("q_cam_from_j2000")
    good[0][header.index("target_found")] = "yes"
    write_csv(seq / "results.csv", header, good)
    with pytest.raises(InputError) as exc:
        evaluate_sequences([(seq, None)], write_json=False)
    assert (exc.value.row, exc.value.field) == (1, "target_found")


def test_bad_telemetry_time_names_its_row(tmp_path):
    seq = make_sequence(tmp_path / "s", n=6)
    header, rows = read_csv(seq / "telemetry.csv")
    rows[4][header.index("time_utc")] = "2012-02-30T00:00:00.000Z"
    write_csv(seq / "telemetry.csv", header, rows)
    with pytest.raises(InputError) as exc:
        evaluate_sequences([(seq, None)], write_json=False)
    assert (exc.value.path.name, exc.value.row, exc.value.field) == ("telemetry.csv", 5, "time_utc")


def test_missing_truth_raises(tmp_path):
    seq = make_sequence(tmp_path / "s", n=4, truth=False)
    with pytest.raises(InputError) as exc:
        evaluate_sequences([(seq, None)], write_json=False)
    assert exc.value.path.name == "truth.csv"
    # The loader itself accepts it (the report works without truth).
    assert load_run(seq).truth is None


def test_table_has_tab2_rows_and_a_total_column(tmp_path):
    a = make_sequence(tmp_path / "day1", n=12, offsets_px=np.full((12, 2), 0.4))
    b = make_sequence(tmp_path / "day2", n=8, offsets_px=np.full((8, 2), 1.4), seed=1)
    ev = evaluate_sequences([(a, None), (b, None)])
    text = ev.format_table()
    lines = text.splitlines()
    assert lines[0].split() == ["day1", "day2", "total"]
    for label in ("Nr Images", "Hit Rate", "x err < 1 px (RA)", "x err < 2 px",
                  "y err < 1 px (Dec)", "y err < 2 px", "False targets (% of reported)",
                  "False targets (% of absent)", "x & y err < 1 px", "Mean |x err| (arcsec)",
                  "Mean |y err| (arcsec)", "Attitude err median (arcsec)",
                  "Mount err median (arcsec)"):
        assert any(line.startswith(label) for line in lines), label
    nr = next(line for line in lines if line.startswith("Nr Images")).split()[-3:]
    assert nr == ["12", "8", "20"]
    x1 = next(line for line in lines if line.startswith("x err < 1 px")).split()[-3:]
    assert x1 == ["100.00", "0.00", "60.00"]
    assert ev.total["n_frames"] == 20
    assert ev.total["x_err_lt_1px_pct"] == pytest.approx(60.0)
    # JSON next to each results file, and the combined one next to the first.
    for seq in (a, b):
        doc = json.loads((seq / METRICS_JSON).read_text())
        assert list(doc["sequences"]) == [seq.name]
        assert doc["total"]["n_frames"] == doc["sequences"][seq.name]["n_frames"]
    combined = json.loads((a / COMBINED_JSON).read_text())
    assert set(combined["sequences"]) == {"day1", "day2"}
    assert combined["total"]["n_frames"] == 20
    assert combined == json.loads(json.dumps(ev.to_dict()))
    assert set(ev.json_paths) == {a / METRICS_JSON, b / METRICS_JSON, a / COMBINED_JSON}


def test_single_sequence_table_has_no_total_and_json_has_nulls(tmp_path):
    seq = make_sequence(tmp_path / "s", n=5)
    ev = evaluate_sequences([(seq, None)])
    assert ev.format_table().splitlines()[0].split() == ["s"]
    doc = json.loads((seq / METRICS_JSON).read_text())
    assert doc["sequences"]["s"]["false_target_of_absent_pct"] is None
    assert doc["format_version"] == 1


def test_two_results_of_one_sequence_get_distinct_names(tmp_path):
    seq = make_sequence(tmp_path / "s", n=6)
    other = seq / "results_b.csv"
    other.write_text((seq / "results.csv").read_text())
    ev = evaluate_sequences([(seq, None), (seq, other)])
    assert list(ev.per_sequence) == ["s", "s/results_b"]
    doc = json.loads((seq / METRICS_JSON).read_text())
    assert set(doc["sequences"]) == {"s", "s/results_b"}


def test_metrics_ignore_unknown_columns_and_missing_extras(tmp_path):
    off = np.column_stack([np.linspace(-3, 3, 14), np.linspace(2, -2, 14)])
    vis = np.ones(14, bool)
    vis[[3, 9]] = False
    seq = make_sequence(tmp_path / "s", n=14, offsets_px=off, visible=vis,
                        att_err_rotvec=[0, 3 * ARCSEC, 0])
    before = _one(seq, write_json=False)
    for name in ("telemetry.csv", "truth.csv", "results.csv"):
        add_unknown_columns(seq / name)
    assert _one(seq, write_json=False) == pytest.approx(before, nan_ok=True)
    # Without farnav's extra columns everything but the mount metrics is unchanged.
    bare = make_sequence(tmp_path / "bare", n=14, offsets_px=off, visible=vis,
                         att_err_rotvec=[0, 3 * ARCSEC, 0], truth_extras=False,
                         results_extras=False)
    m = _one(bare, write_json=False)
    for key, v in before.items():
        if key.startswith(("mount", "n_settled", "attitude_err_settled")):
            continue
        assert m[key] == pytest.approx(v, nan_ok=True), key
    assert math.isnan(m["mount_err_median_arcsec"])


def test_frames_without_attitude_are_evaluated_not_refused(tmp_path):
    """Spec v2: telemetry rows with all quaternion fields empty are frames without attitude;
    evaluation scores the other frames and gives no attitude error where none was reported."""
    import csv

    from farnav.evaluate import compute_frame_errors, load_run
    from farnav.simulate import override, preset_scenario, simulate
    from farnav.track import track_sequence

    (seq,) = simulate(override(preset_scenario("far-16km"), n_frames=6), tmp_path / "s",
                      progress=False)
    (seq / "attitude.aem").unlink()
    tel = seq / "telemetry.csv"
    rows = list(csv.reader(tel.open()))
    cols = [i for i, c in enumerate(rows[0]) if c.startswith("q_body_from_j2000_")]
    for r in rows[1:3]:
        for i in cols:
            r[i] = ""
    with tel.open("w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)
    track_sequence(seq, progress=False, cold_start=False)
    run = load_run(seq)
    assert np.isnan(run.q_body_from_j2000[:2]).all()
    assert np.isfinite(run.q_body_from_j2000[2:]).all()
    est = run.q_cam_from_body_est()
    assert np.isnan(est[:2]).all() and np.isfinite(est[2:]).all()
    errs = compute_frame_errors(run)
    assert np.isfinite(errs.attitude_err_arcsec[2:]).all()
