"""Tests of farnav.sequence: opening a sequence directory and the errors for bad input."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from synth import edit_csv, read_rows, render_sequence, small_spec  # noqa: E402

from farnav.errors import FrameError, SequenceError  # noqa: E402
from farnav.frames import write_frame  # noqa: E402
from farnav.sequence import Sequence  # noqa: E402
from farnav.spec import parse_utc, parse_utc_many  # noqa: E402


@pytest.fixture(scope="module")
def small_seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("seq") / "small"
    render_sequence(out, small_spec(n_frames=4))
    return out


@pytest.fixture
def seq(small_seq, tmp_path) -> Path:
    """A private copy of the small sequence, free to break."""
    dst = tmp_path / "s"
    shutil.copytree(small_seq, dst)
    return dst


def _error(seq: Path, exc=SequenceError):
    with pytest.raises(exc) as e:
        Sequence.open(seq)
    return e.value


def test_open_reads_camera_telemetry_hotspots_and_truth(seq):
    s = Sequence.open(seq)
    assert len(s) == 4 and s.camera.width == 320 and s.camera.height == 240
    np.testing.assert_allclose(s.q_cam_from_body, [0, 0, 0, 1])
    _, rows = read_rows(seq / "telemetry.csv")
    for fr, rec in zip(s.frames, rows):
        assert fr.frame == rec["frame"] and fr.path == seq / rec["frame"]
        assert fr.time_utc == rec["time_utc"]
        assert fr.t_j2000_s == parse_utc(rec["time_utc"])
        assert np.linalg.norm(fr.q_body_from_j2000) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(fr.v_j2000_mps, [-4200.0, 5100.0, 3300.0])
    assert [fr.row for fr in s.frames] == [1, 2, 3, 4]
    np.testing.assert_allclose(s.hotspots, [[40.0, 30.0]])
    assert s.truth is not None and len(s.truth) == 4 and s.truth[0]["target_visible"] == "1"


def test_frames_are_read_lazily_and_checked(seq):
    s = Sequence.open(seq)
    img = s.read_frame(2)
    assert img.shape == (240, 320) and img.dtype == np.uint16 and img.flags.c_contiguous


def test_optional_files_and_empty_velocity(seq):
    (seq / "hotspots.csv").unlink()
    (seq / "truth.csv").unlink()
    for col in ("v_j2000_x", "v_j2000_y", "v_j2000_z"):
        edit_csv(seq / "telemetry.csv", 2, col, "")
    s = Sequence.open(seq)
    assert s.hotspots.shape == (0, 2) and s.truth is None
    assert s.frames[1].v_j2000_mps is None and s.frames[0].v_j2000_mps is not None


def test_extra_columns_are_ignored(seq):
    tel = seq / "telemetry.csv"
    header, rows = read_rows(tel)
    with open(tel, "w", encoding="utf-8") as fh:
        fh.write(",".join(["exposure_s", *header, "comment"]) + "\n")
        for r in rows:
            fh.write(",".join(["0.1", *[r[c] for c in header], "x"]) + "\n")
    assert len(Sequence.open(seq)) == 4


def test_missing_frame_names_telemetry_row_and_field(seq):
    (seq / "frames" / "000002.png").unlink()
    e = _error(seq)
    assert e.path == seq / "telemetry.csv" and e.row == 3 and e.field == "frame"
    assert "000002.png" in str(e) and "telemetry.csv" in str(e)


def test_bad_time_names_the_field(seq):
    edit_csv(seq / "telemetry.csv", 2, "time_utc", "2012-04-25 12:18:56")
    e = _error(seq)
    assert (e.row, e.field) == (2, "time_utc")


def test_impossible_date_names_the_row_and_field(seq):
    # A well-formed time ERFA rejects: the batch parse falls back to row by row.
    edit_csv(seq / "telemetry.csv", 3, "time_utc", "2012-02-30T00:00:00.000Z")
    with pytest.raises(SequenceError) as ei:
        Sequence.open(seq)
    assert (ei.value.row, ei.value.field) == (3, "time_utc")
    assert "is not a calendar date" in str(ei.value) and "bad day" not in str(ei.value)


def test_an_earlier_bad_row_is_named_before_a_later_bad_time(seq):
    edit_csv(seq / "telemetry.csv", 2, "q_body_from_j2000_x", "nan")
    edit_csv(seq / "telemetry.csv", 4, "time_utc", "2012-02-30T00:00:00.000Z")
    with pytest.raises(SequenceError) as ei:
        Sequence.open(seq)
    assert (ei.value.row, ei.value.field) == (2, "q_body_from_j2000_x")


def test_batch_time_parse_equals_one_by_one():
    texts = ["2012-04-25T12:18:54.000Z", "2012-04-25T12:18:54.125Z", "2016-12-31T23:59:60.500Z",
             "2017-01-01T00:00:00.000Z", "1999-02-28T00:00:00Z", " 2021-06-15T06:07:08.9Z "]
    got = parse_utc_many(texts)
    assert got.tolist() == [parse_utc(t) for t in texts]
    assert parse_utc_many([]).shape == (0,)
    for bad in ("2012-04-25T12:18:54", "2012-02-30T00:00:00Z", "2012-04-25T24:00:00Z"):
        with pytest.raises(ValueError):
            parse_utc_many(texts[:2] + [bad])


def test_non_increasing_time_gives_both_times(seq):
    _, rows = read_rows(seq / "telemetry.csv")
    edit_csv(seq / "telemetry.csv", 3, "time_utc", rows[1]["time_utc"])
    e = _error(seq)
    assert (e.row, e.field) == (3, "time_utc")
    assert str(e).count(rows[1]["time_utc"]) == 2


@pytest.mark.parametrize("value, field", [
    ("abc", "q_body_from_j2000_y"), ("nan", "q_body_from_j2000_y"),
    ("", "q_body_from_j2000_y"), ("3.0", "q_body_from_j2000_*")])
def test_malformed_quaternion_names_the_component(seq, value, field):
    edit_csv(seq / "telemetry.csv", 4, "q_body_from_j2000_y", value)
    e = _error(seq)
    assert (e.path.name, e.row, e.field) == ("telemetry.csv", 4, field)


def test_zero_quaternion_is_rejected(seq):
    for c in "xyzw":
        edit_csv(seq / "telemetry.csv", 1, f"q_body_from_j2000_{c}", "0")
    e = _error(seq)
    assert (e.row, e.field) == (1, "q_body_from_j2000_*") and "norm" in str(e)


@pytest.mark.parametrize("value", ["fast", "inf"])
def test_bad_velocity_names_the_component(seq, value):
    edit_csv(seq / "telemetry.csv", 2, "v_j2000_z", value)
    e = _error(seq)
    assert (e.row, e.field) == (2, "v_j2000_z")


def test_partial_velocity_is_rejected(seq):
    edit_csv(seq / "telemetry.csv", 2, "v_j2000_y", "")
    e = _error(seq)
    assert (e.row, e.field) == (2, "v_j2000_y")


def test_empty_telemetry_is_no_frames(seq):
    tel = seq / "telemetry.csv"
    tel.write_text(tel.read_text().splitlines()[0] + "\n")
    e = _error(seq)
    assert e.path == tel and "no frames" in str(e)


def test_missing_column_and_missing_files(seq):
    tel = seq / "telemetry.csv"
    lines = tel.read_text().splitlines()
    tel.write_text("\n".join(ln.rsplit(",", 1)[0] for ln in lines) + "\n")
    assert _error(seq).field == "v_j2000_z"
    tel.unlink()
    assert "missing" in str(_error(seq))
    (seq / "camera.toml").unlink()
    assert _error(seq).path == seq / "camera.toml"
    assert "does not exist" in str(_error(seq / "nowhere"))


def test_bad_hotspots_row(seq):
    (seq / "hotspots.csv").write_text("x,y\n1,2\n3,abc\n")
    e = _error(seq)
    assert (e.path.name, e.row, e.field) == ("hotspots.csv", 2, "y")


def test_wrong_image_size_names_frame_and_both_sizes(seq):
    write_frame(seq / "frames" / "000001.png", np.zeros((200, 300), dtype=np.uint16))
    s = Sequence.open(seq)    # lazily: opening does not decode
    s.read_frame(0)
    with pytest.raises(FrameError) as e:
        s.read_frame(1)
    msg = str(e.value)
    assert e.value.path == seq / "frames" / "000001.png"
    assert "300x200" in msg and "320x240" in msg
