"""Campaign files, the in-memory task, and the dask engine (LocalCluster, an external scheduler
with a worker in another directory, retries of lost workers, failed tasks)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pq = pytest.importorskip("pyarrow.parquet")

from farnav.campaign import (CampaignError, campaign_from_dict, load_campaign,  # noqa: E402
                             preset_campaign, run_campaign)
from farnav.campaign.tasks import run_task  # noqa: E402
from farnav.cli import main  # noqa: E402

MINIMAL = """\
[campaign]
frames = 60                  # frames per run, overriding the presets' lengths (optional)
modes = ["paper", "robust"]  # each run is tracked in each mode

[[run]]
preset = "far-16km"
seeds = [1, 2]               # one run per seed
"""

FRAMES = 8
FRAME_KEYS = ("run_id", "preset", "seed", "mode", "frame", "time_utc", "target_visible",
              "target_found", "hit", "x_err_px", "y_err_px", "attitude_err_arcsec")
RUN_KEYS = ("run_id", "preset", "seed", "mode", "n_frames", "hit_rate_pct",
            "false_target_of_reported_pct", "x_err_lt_1px_pct", "y_err_lt_1px_pct", "status",
            "error")


def _write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------------------------
# Campaign files


def test_the_minimal_file_parses_as_written(tmp_path):
    spec = load_campaign(_write(tmp_path, MINIMAL))
    assert [r.run_id for r in spec.runs] == ["far-16km-s1", "far-16km-s2"]
    assert spec.modes == ("paper", "robust")
    assert all(r.n_frames == 60 and r.scenario.sequence.n_frames == 60 for r in spec.runs)
    assert [r.scenario.sequence.seed for r in spec.runs] == [1, 2]
    assert spec.n_frames == 120
    assert load_campaign(_write(tmp_path, MINIMAL), frames=5).n_frames == 10


def test_dispersions_are_drawn_reproducibly_from_the_seed(tmp_path):
    text = MINIMAL + """
[run.dispersions]
"camera.mount_error_deg" = { uniform = [0.0, 0.5] }
"sensor.read_noise_dn" = { normal = [2.0, 0.3] }
"target.albedo" = { lognormal = [-5.3, 0.2] }
"attitude.mode" = { choice = ["orbit_fixed", "target_pointing"] }
"sensor.n_hot_pixels" = { integers = [0, 20] }
"attitude.offset_deg[2]" = { normal = [0.0, 0.1] }
"relative.dlambda_m" = 12000.0
"""
    a = load_campaign(_write(tmp_path, text))
    b = load_campaign(_write(tmp_path, text))
    assert [r.params for r in a.runs] == [r.params for r in b.runs]
    r1, r2 = a.runs
    assert r1.params["camera.mount_error_deg"] != r2.params["camera.mount_error_deg"]
    for r in a.runs:
        sc = r.scenario
        assert sc.camera.mount_error_deg == r.params["camera.mount_error_deg"]
        assert 0.0 <= sc.camera.mount_error_deg <= 0.5
        assert sc.sensor.read_noise_dn == r.params["sensor.read_noise_dn"]
        assert sc.attitude.mode in ("orbit_fixed", "target_pointing")
        assert isinstance(sc.sensor.n_hot_pixels, int) and 0 <= sc.sensor.n_hot_pixels <= 20
        assert sc.attitude.offset_deg[2] == r.params["attitude.offset_deg[2]"]
        assert sc.attitude.offset_deg[:2] == (0.0, 0.0)
        assert sc.relative.dlambda_m == 12000.0
    # One parameter's draw does not depend on which others are dispersed.
    only = load_campaign(_write(tmp_path, MINIMAL + """
[run.dispersions]
"camera.mount_error_deg" = { uniform = [0.0, 0.5] }
""", "d.toml"))
    assert [r.params["camera.mount_error_deg"] for r in only.runs] == \
        [r.params["camera.mount_error_deg"] for r in a.runs]
    assert a.parameters[0] == "camera.mount_error_deg"


def test_the_draws_follow_their_distributions():
    doc = {"run": [{"preset": "far-16km", "n_seeds": 400,
                    "dispersions": {"sensor.read_noise_dn": {"normal": [3.0, 0.5]},
                                    "sensor.sky_dn_per_s": {"uniform": [10.0, 30.0]}}}]}
    spec = campaign_from_dict(doc)
    x = np.array([r.params["sensor.read_noise_dn"] for r in spec.runs])
    u = np.array([r.params["sensor.sky_dn_per_s"] for r in spec.runs])
    assert abs(x.mean() - 3.0) < 4 * 0.5 / math.sqrt(400)
    assert abs(x.std() - 0.5) < 0.07
    assert 10.0 <= u.min() and u.max() <= 30.0 and abs(u.mean() - 20.0) < 1.5


@pytest.mark.parametrize("text, key", [
    ('[[run]]\npreset = "far-99km"\n', "run[0].preset"),
    ('[[run]]\npreset = "far-16km"\n[run.dispersions]\n"sensor.nonsense" = 1.0\n',
     "run[0].dispersions.sensor.nonsense"),
    ('[[run]]\npreset = "far-16km"\n[run.dispersions]\n"optics.focus" = 1.0\n',
     "run[0].dispersions.optics.focus"),
    ('[[run]]\npreset = "far-16km"\n[run.dispersions]\n'
     '"sensor.read_noise_dn" = { normal = [2.0, -1.0] }\n',
     "run[0].dispersions.sensor.read_noise_dn"),
    ('[[run]]\npreset = "far-16km"\n[run.dispersions]\n'
     '"sensor.read_noise_dn" = { cauchy = [2.0, 1.0] }\n',
     "run[0].dispersions.sensor.read_noise_dn"),
    ('[[run]]\npreset = "far-16km"\n[run.dispersions]\n'
     '"sensor.read_noise_dn" = { uniform = [3.0, 1.0] }\n',
     "run[0].dispersions.sensor.read_noise_dn"),
    ('[[run]]\npreset = "far-16km"\n[run.dispersions]\n'
     '"sensor.read_noise_dn" = { normal = [-50.0, 1.0] }\n', "run[0].dispersions"),
    ('[campaign]\nmodes = ["fast"]\n[[run]]\npreset = "far-16km"\n', "campaign.modes"),
    ('[campaign]\nframs = 3\n[[run]]\npreset = "far-16km"\n', "campaign.frams"),
    ('[[run]]\npreset = "far-16km"\nseeds = [1, 1]\n', "run[0].seeds"),
])
def test_bad_campaigns_exit_2_before_any_work_naming_the_field(tmp_path, capsys, text, key):
    path = _write(tmp_path, text)
    with pytest.raises(CampaignError) as exc:
        load_campaign(path)
    assert exc.value.field == key and exc.value.path == path
    out = tmp_path / "out"
    assert main(["-q", "campaign", str(path), str(out)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and key in err
    assert not out.exists()


def test_unknown_preset_and_unreachable_scheduler_exit_2(tmp_path, capsys, monkeypatch):
    import farnav.campaign.engine as engine

    assert main(["-q", "campaign", "--preset", "nope", str(tmp_path / "o")]) == 2
    assert "--preset" in capsys.readouterr().err
    monkeypatch.setattr(engine, "CONNECT_TIMEOUT_S", 1.0)
    path = _write(tmp_path, MINIMAL)
    out = tmp_path / "out"
    assert main(["-q", "campaign", str(path), str(out), "--scheduler",
                 "tcp://127.0.0.1:9"]) == 2
    assert "--scheduler" in capsys.readouterr().err
    assert not out.exists()


def test_shipped_campaigns_parse():
    argon = preset_campaign("argon")
    assert [r.n_frames for r in argon.runs] == [1634, 2978, 3319, 5415, 2731]
    assert argon.n_frames == 16077 and argon.reference == "argon"
    assert len(preset_campaign("presets").runs) == 9
    disp = preset_campaign("dispersed-16km")
    assert len(disp.runs) == 20 and len(disp.parameters) == 5


# --------------------------------------------------------------------------------------------
# The task: the in-memory path scores like simulate + track + evaluate on files


def test_the_in_memory_task_matches_farnav_track_and_evaluate_on_files(tmp_path):
    from farnav import simulate
    from farnav.evaluate import evaluate_sequences
    from farnav.track import track_sequence

    spec = campaign_from_dict({"campaign": {"frames": 12, "modes": ["robust"],
                                            "renderer": "reference"},
                               "run": [{"preset": "far-16km", "seeds": [1]}]})
    run = spec.runs[0]
    res = run_task(run, spec.modes, spec.renderer)
    seq = tmp_path / "seq"
    simulate.simulate(run.scenario, seq, progress=False)
    track_sequence(seq, results_path=seq / "r.csv", mode="robust", progress=False)
    ev = evaluate_sequences([(seq, seq / "r.csv")], write_json=False).total
    m = res["metrics"]["robust"]
    for key in ("n_frames", "n_visible", "n_reported", "n_hits", "n_false_targets"):
        assert m[key] == ev[key], key
    for key in ("hit_rate_pct", "x_err_lt_1px_pct", "y_err_lt_1px_pct",
                "attitude_err_median_arcsec", "x_err_mean_abs_arcsec"):
        assert m[key] == pytest.approx(ev[key], rel=1e-6, abs=1e-6), key
    fr = res["frames"]
    assert list(fr["frame"]) == list(range(12))
    assert fr["target_found"].sum() == ev["n_reported"]


# --------------------------------------------------------------------------------------------
# The engine


def _tables(out: Path):
    frames = pq.read_table(out / "frames.parquet").to_pydict()
    runs = pq.read_table(out / "runs.parquet").to_pydict()
    return frames, runs


def _comparable(frames: dict, runs: dict) -> tuple[dict, dict]:
    runs = {k: v for k, v in runs.items() if k not in ("seconds", "cpu_seconds", "worker_pid")}
    return frames, runs


def _equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        va, vb = np.asarray(a[k]), np.asarray(b[k])
        if va.dtype.kind == "f":
            np.testing.assert_array_equal(va, vb, err_msg=k)
        else:
            assert list(a[k]) == list(b[k]), k


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("local")
    path = _write(tmp, MINIMAL)
    out = tmp / "out"
    assert main(["-q", "campaign", str(path), str(out), "--frames", str(FRAMES),
                 "--workers", "2"]) == 0
    return out


def test_the_minimal_campaign_writes_its_tables_on_a_local_cluster(local_run):
    frames, runs = _tables(local_run)
    for k in FRAME_KEYS:
        assert k in frames, k
    for k in RUN_KEYS:
        assert k in runs, k
    assert len(frames["frame"]) == 2 * 2 * FRAMES
    assert sorted(set(zip(runs["run_id"], runs["mode"]))) == [
        ("far-16km-s1", "paper"), ("far-16km-s1", "robust"),
        ("far-16km-s2", "paper"), ("far-16km-s2", "robust")]
    assert set(runs["status"]) == {"ok"}
    assert all(n == FRAMES for n in runs["n_frames"])
    md = (local_run / "campaign.md").read_text()
    assert "Wilson" in md and "far-16km" in md and "Failed runs: 0" in md
    html = (local_run / "campaign.html").read_text()
    assert html.startswith("<!DOCTYPE html>") and "data:image/png;base64," in html
    # Hits are within 3 px; their errors are defined, misses' are not.
    hit = np.asarray(frames["hit"])
    assert np.isfinite(np.asarray(frames["x_err_px"], float)[hit]).all()
    assert np.isnan(np.asarray(frames["x_err_px"], float)[~hit]).all()


def _start(cmd: list[str], cwd: Path, log: Path) -> subprocess.Popen:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    return subprocess.Popen(cmd, cwd=cwd, stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                            env=env)


def _wait_for(path: Path, timeout_s: float = 60.0) -> None:
    t0 = time.monotonic()
    while not path.exists() or path.stat().st_size == 0:
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"{path} did not appear")
        time.sleep(0.2)


def test_an_external_scheduler_with_a_worker_elsewhere_gives_the_same_tables(local_run,
                                                                             tmp_path):
    import json

    sched_dir, worker_dir, client_dir = (tmp_path / d for d in ("sched", "worker", "client"))
    for d in (sched_dir, worker_dir, client_dir):
        d.mkdir()
    sfile = sched_dir / "scheduler.json"
    procs = [_start([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host",
                     "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file",
                     str(sfile)], sched_dir, sched_dir / "log")]
    try:
        _wait_for(sfile)
        address = json.loads(sfile.read_text())["address"]
        procs.append(_start([sys.executable, "-m", "distributed.cli.dask_worker", address,
                             "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                             "--local-directory", str(worker_dir)], worker_dir,
                            worker_dir / "log"))
        from dask.distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(1, timeout=60)
            worker_cwds = c.run(os.getcwd)
        assert all(Path(p).resolve() == worker_dir.resolve() for p in worker_cwds.values())
        out = client_dir / "out"
        path = _write(client_dir, MINIMAL)
        old = os.getcwd()
        os.chdir(client_dir)
        try:
            assert main(["-q", "campaign", str(path), str(out), "--frames", str(FRAMES),
                         "--scheduler", address]) == 0
        finally:
            os.chdir(old)
        # The worker wrote nothing into its directory but dask's own scratch space.
        stray = [p for p in worker_dir.iterdir() if p.name not in ("log",)
                 and not p.name.startswith("dask-")]
        assert stray == []
        a = _comparable(*_tables(local_run))
        b = _comparable(*_tables(out))
        _equal(a[0], b[0])
        _equal(a[1], b[1])
        assert "external cluster" in (out / "campaign.md").read_text()
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_task_that_kills_its_worker_is_retried_and_a_failing_one_is_reported(tmp_path,
                                                                              capfd):
    spec = campaign_from_dict({"campaign": {"frames": 4, "modes": ["robust"]},
                               "run": [{"preset": "far-16km", "seeds": [1, 2, 3]}]})
    marker = tmp_path / "killed"
    out = tmp_path / "out"
    res = run_campaign(spec, out, workers=1, progress=True,
                       fault={"kill_once": str(marker), "run_id": "far-16km-s2",
                              "raise": "far-16km-s3"})
    assert marker.exists()  # the worker did die once
    frames, runs = _tables(out)
    status = dict(zip(runs["run_id"], runs["status"]))
    assert status == {"far-16km-s1": "ok", "far-16km-s2": "ok", "far-16km-s3": "failed"}
    err = dict(zip(runs["run_id"], runs["error"]))
    assert "injected failure in far-16km-s3" in err["far-16km-s3"]
    assert sorted(set(frames["run_id"])) == ["far-16km-s1", "far-16km-s2"]
    assert res.n_failed == 1
    md = (out / "campaign.md").read_text()
    assert "Failed runs: 1" in md and "far-16km-s3" in md
    # The progress bar counted every frame once, the lost attempt's included only once.
    assert "12/12" in capfd.readouterr().err.replace(" ", "")


def test_saved_sequences_are_the_frames_the_campaign_tracked(tmp_path):
    from farnav.evaluate import evaluate_sequences
    from farnav.track import track_sequence

    spec = campaign_from_dict({"campaign": {"frames": 10, "modes": ["robust"],
                                            "save_sequences": True},
                               "run": [{"preset": "far-16km", "seeds": [4]},
                                       {"preset": "argon-campaign", "days": ["day2"]}]})
    out = tmp_path / "out"
    run_campaign(spec, out, workers=1, progress=False)
    frames, runs = _tables(out)
    saved = sorted(p.name for p in (out / "sequences").iterdir())
    assert saved == sorted(runs["run_id"])
    for rid in saved:
        seq = out / "sequences" / rid
        assert len(list((seq / "frames").iterdir())) == 10
        assert (seq / "truth.csv").is_file() and (seq / "camera.toml").is_file()
        track_sequence(seq, results_path=seq / "r.csv", mode="robust", progress=False)
        ev = evaluate_sequences([(seq, seq / "r.csv")], write_json=False).total
        row = runs["run_id"].index(rid)
        for key in ("n_frames", "n_visible", "n_reported", "n_hits"):
            assert runs[key][row] == ev[key], (rid, key)
        assert runs["x_err_lt_1px_pct"][row] == pytest.approx(ev["x_err_lt_1px_pct"], abs=1e-9)
    # Nothing half-written beside them.
    assert [p.name for p in (out / "sequences").iterdir() if p.name.startswith(".")] == []


def test_save_sequences_must_be_a_boolean(tmp_path, capsys):
    path = _write(tmp_path, MINIMAL.replace("[campaign]", "[campaign]\nsave_sequences = 1"))
    assert main(["-q", "campaign", str(path), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "campaign.save_sequences" in err and str(path) in err
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------
# The summary's statistics


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (95, 100), (100, 100), (937, 1000)])
def test_wilson_intervals_match_scipy(k, n):
    from scipy.stats import binomtest

    from farnav.campaign.tables import wilson_interval

    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(100 * ci.low, abs=1e-9)
    assert hi == pytest.approx(100 * ci.high, abs=1e-9)


def test_sensitivities_are_spearman_correlations_over_runs():
    import pyarrow as pa
    from scipy.stats import spearmanr

    from farnav.campaign.engine import EngineInfo
    from farnav.campaign.report import Summary
    from farnav.simulate.engine import build_camera

    spec = campaign_from_dict({"campaign": {"frames": 3, "modes": ["robust"]},
                               "run": [{"preset": "far-16km", "n_seeds": 12, "dispersions": {
                                   "sensor.read_noise_dn": {"uniform": [1.0, 8.0]}}}]})
    rng = np.random.default_rng(0)
    x = np.array([r.params["sensor.read_noise_dn"] for r in spec.runs])
    hit = 100 - 3 * x + rng.normal(0, 2, x.size)
    runs = pa.table({"run_id": [r.run_id for r in spec.runs], "preset": ["far-16km"] * 12,
                     "mode": ["robust"] * 12, "status": ["ok"] * 12, "error": [""] * 12,
                     "hit_rate_pct": hit, "sensor.read_noise_dn": x})
    frames = pa.table({"frame": pa.array([], pa.int64())})
    s = Summary(spec, frames, runs, EngineInfo(), build_camera(spec.runs[0].scenario.camera))
    (row,) = [r for r in s.sensitivities() if r[2] == "hit_rate_pct"]
    ref = spearmanr(x, hit)
    assert row[:2] == ("robust", "sensor.read_noise_dn")
    assert row[3] == pytest.approx(ref.statistic) and row[4] == pytest.approx(ref.pvalue)
    assert row[3] < -0.8
    assert "Sensitivities" in s.markdown()
