"""Reliability of the command line on bad input: outputs never overwrite inputs, OS errors are
messages with exit status 2, bad frames can be skipped, overflows are flagged, the spec's
leniencies (normalised quaternions, byte-order marks, optional truth) hold, and stale outputs
are not scored."""

from __future__ import annotations

import csv
import importlib.util
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from synth import edit_csv, read_rows, render_sequence, small_spec  # noqa: E402

from farnav.cli import main  # noqa: E402
from farnav.errors import ConfigError, FarnavError, OutputError, SequenceError  # noqa: E402
from farnav.frames import write_frame  # noqa: E402
from farnav.outputs import SEQUENCE_INPUT_NAMES  # noqa: E402
from farnav.sequence import Sequence  # noqa: E402
from farnav.spec import ERFA_RANGE_WARNING, format_utc, parse_utc, read_camera_toml  # noqa: E402

HAS_CORE = importlib.util.find_spec("farnav._core") is not None
requires_core = pytest.mark.skipif(not HAS_CORE, reason="farnav._core (Rust extension) not built")
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rel") / "seq"
    render_sequence(out, small_spec(n_frames=6))
    return out


@pytest.fixture
def seq(rendered, tmp_path) -> Path:
    dst = tmp_path / "seq"
    shutil.copytree(rendered, dst)
    return dst


def _run(capsys, *args) -> tuple[int, str, str]:
    rc = main([*map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _fails(capsys, *args) -> str:
    rc, out, err = _run(capsys, *args)
    assert rc == 2, (out, err)
    assert err.startswith("farnav: error: ") and "Traceback" not in err
    return err


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture
def readonly_dir(tmp_path, monkeypatch) -> Path:
    """A directory in which no file can be created: by its mode, or (as root, whom modes do not
    stop) by making file creation in it fail as a read-only file system does."""
    d = tmp_path / "ro"
    d.mkdir()
    if not IS_ROOT:
        d.chmod(0o555)
        yield d
        d.chmod(0o755)
        return
    real = tempfile.mkstemp

    def mkstemp(*a, dir=None, **kw):
        if dir is not None and Path(dir).resolve().is_relative_to(d.resolve()):
            raise PermissionError(13, "Permission denied", str(dir))
        return real(*a, dir=dir, **kw)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    real_mkdir = Path.mkdir

    def mkdir(self, *a, **kw):
        if Path(self).resolve().is_relative_to(d.resolve()) and Path(self).resolve() != d.resolve():
            raise PermissionError(13, "Permission denied", str(self))
        return real_mkdir(self, *a, **kw)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    yield d


# ---- 1. outputs are never inputs of the same run ----

@pytest.mark.parametrize("name", ["telemetry.csv", "truth.csv", "camera.toml", "hotspots.csv",
                                  "orbit.csv", "attitude.aem"])
def test_output_onto_a_sequence_input_is_refused(seq, capsys, name):
    before = _snapshot(seq)
    err = _fails(capsys, "-q", "track", seq, "-o", seq / name)
    assert name in err and "would overwrite" in err
    assert _snapshot(seq) == before


def test_output_through_another_spelling_of_the_path_is_refused(seq, capsys, tmp_path):
    link = tmp_path / "link"
    link.symlink_to(seq)
    before = _snapshot(seq)
    _fails(capsys, "-q", "track", seq, "-o", link / "frames" / ".." / "telemetry.csv")
    _fails(capsys, "-q", "track", seq, "-o", seq / "frames" / "000002.png")
    _fails(capsys, "-q", "track", seq, "--clusters", seq / "frames" / "new.csv")
    assert _snapshot(seq) == before


def test_output_errors_are_farnav_input_errors():
    assert issubclass(OutputError, FarnavError)


def test_every_named_input_is_protected():
    assert set(SEQUENCE_INPUT_NAMES) >= {"camera.toml", "telemetry.csv", "hotspots.csv",
                                          "truth.csv", "orbit.csv", "maneuvers.csv",
                                          "target_prior.toml", "attitude.aem", "orbit.oem"}


def test_same_path_for_results_and_clusters_is_refused(seq, capsys, tmp_path):
    out = tmp_path / "out.csv"
    err = _fails(capsys, "-q", "track", seq, "-o", out, "--clusters", tmp_path / "." / "out.csv")
    assert "same file" in err and not out.exists()


def test_config_file_as_output_is_refused(seq, capsys, tmp_path):
    cfg = tmp_path / "p.toml"
    cfg.write_text('mode = "paper"\n')
    err = _fails(capsys, "-q", "track", seq, "--config", cfg, "--clusters", cfg)
    assert "input of this run" in err and cfg.read_text() == 'mode = "paper"\n'


# ---- 2. OS errors are messages naming the path, exit 2, checked before the work ----

def test_output_is_an_existing_directory(seq, capsys, tmp_path, monkeypatch):
    import farnav.track as track

    calls = []
    monkeypatch.setattr(track.Sequence, "read_frame", lambda self, i: calls.append(i))
    err = _fails(capsys, "-q", "track", seq, "-o", tmp_path)
    assert str(tmp_path) in err and "is a directory" in err
    assert calls == []  # refused before any frame was decoded


def test_output_in_a_read_only_directory(seq, capsys, readonly_dir):
    err = _fails(capsys, "-q", "track", seq, "-o", readonly_dir / "r.csv")
    assert str(readonly_dir / "r.csv") in err and "cannot be written" in err


def test_output_below_a_file(seq, capsys, tmp_path):
    f = tmp_path / "plain"
    f.write_text("x")
    err = _fails(capsys, "-q", "track", seq, "-o", f / "r.csv")
    assert "is a file, not a directory" in err


@pytest.mark.parametrize("name", ["camera.toml", "telemetry.csv"])
def test_input_that_is_a_directory(seq, capsys, name):
    (seq / name).unlink()
    (seq / name).mkdir()
    err = _fails(capsys, "-q", "track", seq)
    assert name in err and "directory" in err


@pytest.mark.skipif(IS_ROOT, reason="file modes do not stop root")
@pytest.mark.parametrize("name", ["camera.toml", "telemetry.csv"])
def test_unreadable_input(seq, capsys, name):
    (seq / name).chmod(0)
    try:
        err = _fails(capsys, "-q", "track", seq)
    finally:
        (seq / name).chmod(0o644)
    assert name in err


def test_binary_camera_toml(seq, capsys):
    (seq / "camera.toml").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    err = _fails(capsys, "-q", "track", seq)
    assert "camera.toml" in err and "UTF-8" in err


@requires_core
def test_evaluate_on_a_read_only_sequence(seq, capsys, monkeypatch):
    assert main(["-q", "track", str(seq)]) == 0
    capsys.readouterr()
    real = tempfile.mkstemp

    def mkstemp(*a, dir=None, **kw):
        if dir is not None and Path(dir).resolve() == seq.resolve():
            raise PermissionError(13, "Permission denied", str(dir))
        return real(*a, dir=dir, **kw)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    err = _fails(capsys, "evaluate", seq)
    assert "metrics.json" in err and "cannot be written" in err
    assert main(["evaluate", str(seq), "--no-json"]) == 0


@pytest.mark.parametrize("command", ["simulate", "demo"])
def test_simulate_and_demo_into_a_file_or_read_only_path(capsys, tmp_path, readonly_dir, command):
    f = tmp_path / "plain"
    f.write_text("x")
    for out in (f, readonly_dir / "new"):
        args = (["simulate", "--preset", "demo", out] if command == "simulate"
                else ["demo", "--out", out])
        err = _fails(capsys, "-q", *args)
        assert str(out) in err
    assert f.read_text() == "x"


# ---- 3. --skip-bad-frames ----

@requires_core
@pytest.mark.parametrize("damage", ["truncated", "wrong_size"])
def test_skip_bad_frames_keeps_tracking(seq, capsys, damage):
    bad = seq / "frames" / "000005.png"
    if damage == "truncated":
        bad.write_bytes(bad.read_bytes()[:200])
    else:
        write_frame(bad, np.full((120, 160), 100, dtype=np.uint16))
    results = seq / "results.csv"
    results.write_text("earlier\n")
    _fails(capsys, "-q", "track", seq)
    assert results.read_text() == "earlier\n"  # without the flag: the error, nothing written
    rc, out, _ = _run(capsys, "-q", "track", seq, "--skip-bad-frames")
    assert rc == 0
    with open(results, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6
    assert rows[5]["status"] == "bad_frame" and rows[5]["target_found"] == "0"
    assert rows[5]["q_cam_from_j2000_w"] != ""  # the spec: always filled
    assert all(r["status"] != "bad_frame" for r in rows[:5])
    assert "bad frames       1 skipped" in out
    # The evaluator reads such a file.
    assert main(["-q", "evaluate", str(seq), "--no-json"]) == 0


# ---- 4. capacity overflows are flagged, counted and warned about once ----

@requires_core
def test_cluster_overflow_is_flagged_counted_and_warned_once(seq, monkeypatch, capsys):
    import farnav.pipeline as pipeline

    monkeypatch.setattr(pipeline, "capacities_for",
                        lambda camera: {"max_clusters": 2, "max_runs": 65536, "max_stars": 4})
    rc, out, err = _run(capsys, "-q", "track", seq)
    assert rc == 0
    with open(seq / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    flagged = [r for r in rows if "clusters" in r["overflow"].split("|")]
    assert flagged and all(int(r["n_clusters"]) >= 2 for r in flagged)
    assert f"clusters in {len(flagged)} frames" in out
    assert err.count("more clusters than max_clusters") == 1


@requires_core
def test_no_overflow_leaves_the_column_empty(seq, capsys):
    assert _run(capsys, "-q", "track", seq)[0] == 0
    with open(seq / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert all(r["overflow"] == "" for r in rows)


def test_hotspots_beyond_capacity_is_an_error_naming_the_limit(seq, capsys):
    if not HAS_CORE:
        pytest.skip("needs the core's capacity")
    from farnav import _core

    limit = int(_core.default_capacities()["max_hot"])
    rows = "".join(f"{i % 300},{i // 300}\n" for i in range(limit + 1))
    (seq / "hotspots.csv").write_text("x,y\n" + rows)
    err = _fails(capsys, "-q", "track", seq)
    assert "hotspots.csv" in err and str(limit) in err and "max_hot" in err


# ---- 5. the spec's leniencies ----

def test_telemetry_quaternion_norm_away_from_one_is_normalised(seq):
    _, rows = read_rows(seq / "telemetry.csv")
    for f in ("x", "y", "z", "w"):
        v = float(rows[1][f"q_body_from_j2000_{f}"])
        edit_csv(seq / "telemetry.csv", 2, f"q_body_from_j2000_{f}", repr(v * 1.2))
    s = Sequence.open(seq)
    assert np.linalg.norm(s.frames[1].q_body_from_j2000) == pytest.approx(1.0, abs=1e-15)
    for f in ("x", "y", "z", "w"):
        edit_csv(seq / "telemetry.csv", 2, f"q_body_from_j2000_{f}", "2.0")  # norm 4
    with pytest.raises(SequenceError, match=r"norm 4.*\(0\.5, 1\.5\)"):
        Sequence.open(seq)


def test_one_norm_rule_for_telemetry_camera_and_core(tmp_path):
    from farnav.spec import QUATERNION_NORM_RANGE, quaternion_norm_ok

    assert QUATERNION_NORM_RANGE == (0.5, 1.5)
    assert quaternion_norm_ok(1.4) and not quaternion_norm_ok(1.6) and not quaternion_norm_ok(0.4)
    cam = tmp_path / "camera.toml"
    base = ("[camera]\nwidth = 8\nheight = 8\nprincipal_point = [4.0, 4.0]\n"
            "focal_length_mm = 20.0\npixel_size_um = [8.6, 8.3]\n")
    cam.write_text(base + "[mounting]\nq_cam_from_body = [0.0, 0.0, 0.0, 1.4]\n")
    np.testing.assert_allclose(read_camera_toml(cam)[1], [0, 0, 0, 1])
    cam.write_text(base + "[mounting]\nq_cam_from_body = [0.0, 0.0, 0.0, 1.6]\n")
    with pytest.raises(ConfigError):
        read_camera_toml(cam)


def test_csv_files_with_a_byte_order_mark_are_read(seq):
    for name in ("telemetry.csv", "hotspots.csv", "truth.csv"):
        p = seq / name
        p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    s = Sequence.open(seq)
    assert len(s) == 6 and len(s.hotspots) == 1 and s.truth is not None


@requires_core
def test_bom_results_are_evaluated(seq, capsys):
    assert main(["-q", "track", str(seq)]) == 0
    p = seq / "results.csv"
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert main(["-q", "evaluate", str(seq), "--no-json"]) == 0


@requires_core
def test_malformed_optional_truth_does_not_stop_tracking(seq, capsys):
    (seq / "truth.csv").write_text("frame,time\nnot,truth\n")
    rc, out, err = _run(capsys, "-q", "track", seq)
    assert rc == 0 and "truth" in err and "warning" in err
    assert (seq / "results.csv").is_file()


# ---- 6. stale outputs ----

def test_resimulating_removes_the_old_outputs(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["-q", "simulate", "--preset", "demo", str(out), "--frames", "2"]) == 0
    for name in ("results.csv", "metrics.json", "nav.csv", "report.html"):
        (out / name).write_text("old\n")
    assert main(["-q", "simulate", "--preset", "demo", str(out), "--frames", "2"]) == 0
    err = capsys.readouterr().err
    assert all(not (out / n).exists() for n in ("results.csv", "metrics.json", "nav.csv",
                                                "report.html"))
    assert "removed the outputs of an earlier run" in err


@requires_core
def test_evaluate_warns_when_results_are_older_than_truth(seq, capsys):
    assert main(["-q", "track", str(seq)]) == 0
    old = (seq / "truth.csv").stat().st_mtime - 60
    os.utime(seq / "results.csv", (old, old))
    rc, out, err = _run(capsys, "-q", "evaluate", seq, "--no-json")
    assert rc == 0 and "older than" in err and "truth.csv" in err


# ---- 7. messages ----

def test_short_row_names_the_missing_field(seq):
    tel = seq / "telemetry.csv"
    lines = tel.read_text().splitlines()
    lines[2] = ",".join(lines[2].split(",")[:4])
    tel.write_text("\n".join(lines) + "\n")
    with pytest.raises(SequenceError) as e:
        Sequence.open(seq)
    assert e.value.row == 2 and e.value.field == "q_body_from_j2000_z"
    assert "None" not in str(e.value) and "fewer cells" in str(e.value)


@pytest.mark.parametrize("line, field, words", [
    ('principal_point = ["c", 289.0]', "camera.principal_point", "not a list of 2 numbers"),
    ("width = 752.9", "camera.width", "not a whole number"),
    ('width = "752"', "camera.width", "not a whole number"),
    ("pixel_size_um = [8.6]", "camera.pixel_size_um", "not a list of 2 numbers"),
])
def test_camera_toml_values_of_the_wrong_kind_name_the_key(tmp_path, line, field, words):
    key = line.split(" = ")[0]
    lines = ["[camera]", "width = 752", "height = 580", "principal_point = [396.0, 289.0]",
             "focal_length_mm = 20.187", "pixel_size_um = [8.6, 8.3]"]
    lines = [line if ln.startswith(key + " ") else ln for ln in lines]
    cam = tmp_path / "camera.toml"
    cam.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError) as e:
        read_camera_toml(cam)
    assert e.value.field == field and words in str(e.value)
    assert "could not convert" not in str(e.value)


def test_impossible_dates_are_named_as_such():
    for text in ("2012-02-30T00:00:00.000Z", "2011-02-29T00:00:00.000Z", "2012-13-01T00:00:00Z"):
        with pytest.raises(ValueError, match="is not a calendar date"):
            parse_utc(text)


def test_far_future_dates_give_one_clear_warning():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t = parse_utc("2300-01-01T00:00:00.000Z")
        format_utc(t)
    msgs = [str(w.message) for w in caught]
    assert msgs == [ERFA_RANGE_WARNING, ERFA_RANGE_WARNING]
    assert not any("dubious" in m for m in msgs)


def test_sequence_path_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    err = _fails(capsys, "-q", "track", f)
    assert "is a file, not a sequence directory" in err and "does not exist" not in err


# ---- 8. command-line habits ----

def test_version(capsys):
    from farnav import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"farnav {__version__}"


@requires_core
def test_quiet_after_the_subcommand(seq, capsys):
    rc, out, err = _run(capsys, "track", "-q", seq)
    assert rc == 0 and "track:" not in err  # no progress bar


def test_demo_output_is_ignored_by_git():
    gitignore = Path(__file__).parents[1] / ".gitignore"
    assert "farnav-demo/" in gitignore.read_text().split()


@requires_core
def test_evaluate_says_where_it_wrote_the_metrics(seq, capsys):
    assert main(["-q", "track", str(seq)]) == 0
    rc, out, _ = _run(capsys, "-q", "evaluate", seq)
    assert rc == 0 and f"wrote {seq.resolve() / 'metrics.json'}" in out


def test_bench_writes_into_the_tree_only_when_run_from_it(tmp_path, monkeypatch):
    from farnav.bench.cli import default_results_path

    root = Path(__file__).parents[1].resolve()
    monkeypatch.chdir(root / "python")
    assert default_results_path() == root / "benchmarks" / "results.md"
    monkeypatch.chdir(tmp_path)
    assert default_results_path() == tmp_path.resolve() / "results.md"


@requires_core
def test_hot_map_overflow_is_flagged(seq, monkeypatch, capsys):
    import farnav.pipeline as pipeline

    real = pipeline.capacities_for
    monkeypatch.setattr(pipeline, "capacities_for", lambda camera: {**real(camera), "max_hot": 1})
    rc, out, err = _run(capsys, "-q", "track", seq)
    assert rc == 0
    with open(seq / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    flagged = [r for r in rows if "hot_map" in r["overflow"].split("|")]
    assert flagged and f"hot_map in {len(flagged)} frames" in out
    assert err.count("hot-pixel map (max_hot) is full") == 1


@pytest.mark.parametrize("kind", ["binary", "directory"])
def test_unreadable_scenario_and_config_files(seq, tmp_path, capsys, kind):
    bad = tmp_path / "bad.toml"
    if kind == "binary":
        bad.write_bytes(b"\xff\xfe\x00\x89")
    else:
        bad.mkdir()
    err = _fails(capsys, "-q", "simulate", bad, tmp_path / "out")
    assert str(bad) in err
    err = _fails(capsys, "-q", "track", seq, "--config", bad)
    assert str(bad) in err


@requires_core
def test_report_onto_an_input_is_refused(seq, capsys):
    assert main(["-q", "track", str(seq)]) == 0
    before = _snapshot(seq)
    for target in (seq / "telemetry.csv", seq / "results.csv"):
        err = _fails(capsys, "-q", "report", seq, "-o", target)
        assert "would overwrite" in err
    assert _snapshot(seq) == before


def test_navigate_onto_an_input_is_refused(seq, capsys):
    (seq / "results.csv").write_text("earlier\n")
    before = _snapshot(seq)
    for target in (seq / "orbit.csv", seq / "results.csv", seq / "telemetry.csv"):
        err = _fails(capsys, "-q", "navigate", seq, "-o", target)
        assert "would overwrite" in err
    assert _snapshot(seq) == before


@pytest.mark.parametrize("name", ["camera.toml", "telemetry.csv"])
def test_input_that_cannot_be_opened(seq, capsys, monkeypatch, name):
    # Root ignores file modes: the OS error is raised the way an unreadable file raises it.
    import builtins

    import farnav.spec as spec

    def fake_open(path, *a, **kw):
        if Path(path).name == name:
            raise PermissionError(13, "Permission denied", str(path))
        return builtins.open(path, *a, **kw)

    monkeypatch.setattr(spec, "open", fake_open, raising=False)
    err = _fails(capsys, "-q", "track", seq)
    assert str(seq / name) in err and "permission denied" in err
