"""CCSDS message readers compared: correctness and speed on real-sized AEM and OEM files.

Readers: ``brahe`` (Rust core), ``ccsds-ndm-py`` (Rust core, module ``ccsds_ndm``), ``ccsds-ndm``
(pure Python; it also installs a module ``ccsds_ndm``, so it lives in its own directory, given
with ``--pure-path``, e.g. ``pip install --no-deps --target /tmp/ccsds-ndm-pure ccsds-ndm``) and
farnav's own reader (``farnav.ccsds``). Every reading runs in its own process.

The files are generated here: small messages for the correctness matrix (version 2 AEM with
QUATERNION, OEM version 2 in EME2000, several segments, comments, INTERPOLATION and
INTERPOLATION_DEGREE, and the bad inputs of the spec), a 100 000-line OEM and a one-day AEM at
10 Hz (864 000 states). Times are CPU seconds of the reading process (the machine may be shared;
wall times are given too), best of ``--repeat``.

Usage::

    python benchmarks/ccsds_readers.py [--pure-path DIR] [--out benchmarks/ccsds.md]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

READERS = ("farnav", "brahe", "ccsds-ndm-py", "ccsds-ndm")
T0 = datetime(2012, 4, 25, 0, 0, 0)


# ------------------------------------------------------------------------------------------
# Files


def _epoch(dt_s: float) -> str:
    return (T0 + timedelta(seconds=dt_s)).isoformat(timespec="milliseconds")


def _quats(n: int, seed: int = 1) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    t = np.arange(n) * 0.1
    return (Rotation.from_rotvec(np.outer(np.radians(0.06) * t, [0.0, 0.6, 0.8]))
            * Rotation.from_rotvec([0.3, -0.2, 0.1])).as_quat()


def _orbit(t: np.ndarray) -> np.ndarray:
    w = 2.0 * math.pi / 5800.0
    a = w * t
    r = 7000.0
    return np.column_stack([r * np.cos(a), r * np.sin(a) * 0.8, r * np.sin(a) * 0.6,
                            -r * w * np.sin(a), r * w * np.cos(a) * 0.8,
                            r * w * np.cos(a) * 0.6])


def aem_text(segments: list[tuple[np.ndarray, np.ndarray, dict]], version: str = "2.0",
             epochs: list[str] | None = None) -> str:
    out = [f"CCSDS_AEM_VERS = {version}", "COMMENT header", "CREATION_DATE = 2026-01-01T00:00:00",
           "ORIGINATOR = BENCH", ""]
    for t, q, meta_over in segments:
        meta = {"OBJECT_NAME": "CHASER", "OBJECT_ID": "2010-028A", "CENTER_NAME": "EARTH",
                "REF_FRAME_A": "EME2000", "REF_FRAME_B": "SC_BODY_1", "TIME_SYSTEM": "UTC",
                "START_TIME": _epoch(t[0]), "STOP_TIME": _epoch(t[-1]),
                "ATTITUDE_TYPE": "QUATERNION"}
        meta.update(meta_over)
        out += ["META_START", "COMMENT metadata"]
        out += [f"{k} = {v}" for k, v in meta.items() if v is not None]
        out += ["META_STOP", "", "DATA_START", "COMMENT data"]
        ep = epochs or [_epoch(x) for x in t.tolist()]
        out += [f"{e} " + " ".join(repr(v) for v in row) for e, row in zip(ep, q.tolist())]
        out += ["DATA_STOP", ""]
    return "\n".join(out) + "\n"


def oem_text(segments: list[tuple[np.ndarray, dict]], version: str = "2.0",
             epochs: list[str] | None = None) -> str:
    out = [f"CCSDS_OEM_VERS = {version}", "COMMENT header", "CREATION_DATE = 2026-01-01T00:00:00",
           "ORIGINATOR = BENCH", ""]
    for t, meta_over in segments:
        meta = {"OBJECT_NAME": "CHASER", "OBJECT_ID": "2010-028A", "CENTER_NAME": "EARTH",
                "REF_FRAME": "EME2000", "TIME_SYSTEM": "UTC", "START_TIME": _epoch(t[0]),
                "STOP_TIME": _epoch(t[-1])}
        meta.update(meta_over)
        out += ["META_START", "COMMENT metadata"]
        out += [f"{k} = {v}" for k, v in meta.items() if v is not None]
        out += ["META_STOP", "COMMENT data"]
        ep = epochs or [_epoch(x) for x in t.tolist()]
        out += [f"{e} " + " ".join(repr(v) for v in row)
                for e, row in zip(ep, _orbit(t).tolist())]
        out.append("")
    return "\n".join(out) + "\n"


def correctness_cases() -> list[tuple[str, str, str, bool]]:
    """(name, kind, text, should be accepted by farnav)."""
    t = np.arange(0.0, 10.0)
    q = _quats(10)
    t2 = np.arange(20.0, 30.0)
    to = np.arange(0.0, 600.0, 60.0)
    lag = {"INTERPOLATION_METHOD": "LAGRANGE", "INTERPOLATION_DEGREE": "5"}
    olag = {"INTERPOLATION": "LAGRANGE", "INTERPOLATION_DEGREE": "7"}
    bad_ep = [_epoch(x) for x in (0, 1, 2, 4, 3, 5, 6, 7, 8, 9)]
    cases = [
        ("AEM v2, 2 segments, comments, LAGRANGE 5", "AEM",
         aem_text([(t, q, lag), (t2, q, lag)]), True),
        ("OEM v2, 2 segments, comments, LAGRANGE 7", "OEM",
         oem_text([(to, olag), (to + 900.0, olag)]), True),
        ("OEM v3 (502.0-B-3)", "OEM", oem_text([(to, {})], version="3.0"), True),
        ("AEM version 1.0", "AEM", aem_text([(t, q, {})], version="1.0"), False),
        ("OEM version 1.0", "OEM", oem_text([(to, {})], version="1.0"), False),
        ("AEM REF_FRAME_A = ICRF", "AEM", aem_text([(t, q, {"REF_FRAME_A": "ICRF"})]), False),
        ("OEM REF_FRAME = ITRF", "OEM", oem_text([(to, {"REF_FRAME": "ITRF"})]), False),
        ("AEM ATTITUDE_TYPE = EULER_ANGLE", "AEM",
         aem_text([(t, q[:, :3] * 90.0, {"ATTITUDE_TYPE": "EULER_ANGLE",
                                         "EULER_ROT_SEQ": "ZYX"})]), False),
        ("AEM overlapping segments", "AEM", aem_text([(t, q, {}), (t + 5.0, q, {})]), False),
        ("OEM overlapping segments", "OEM", oem_text([(to, {}), (to + 120.0, {})]), False),
        ("AEM epochs not increasing", "AEM", aem_text([(t, q, {})], epochs=bad_ep), False),
        ("OEM epochs not increasing", "OEM",
         oem_text([(to, {})], epochs=[_epoch(x) for x in (0, 60, 180, 120, 240, 300, 360,
                                                           420, 480, 540)]), False),
        ("AEM TIME_SYSTEM = TDB", "AEM", aem_text([(t, q, {"TIME_SYSTEM": "TDB"})]), False),
        ("OEM TIME_SYSTEM = UT1", "OEM", oem_text([(to, {"TIME_SYSTEM": "UT1"})]), False),
        ("AEM epoch after STOP_TIME", "AEM",
         aem_text([(t, q, {"STOP_TIME": _epoch(8.0)})]), False),
        ("OEM malformed number", "OEM",
         oem_text([(to, {})]).replace(repr(float(_orbit(to)[3, 1])), "1.2.3"), False),
    ]
    return cases


def big_files(tmp: Path) -> dict[str, Path]:
    """The one-day 10 Hz AEM and the 100 000-line OEM."""
    out = {}
    p = tmp / "day_10hz.aem"
    if not p.exists():
        n = 864_000
        t = np.arange(n) * 0.1
        q = _quats(n)
        epochs = [(T0 + timedelta(milliseconds=100 * k)).isoformat(timespec="milliseconds")
                  for k in range(n)]
        head = aem_text([(t[:1], q[:1], {"STOP_TIME": epochs[-1]})])
        head = head[:head.index("DATA_START")] + "DATA_START\n"
        with open(p, "w") as fh:
            fh.write(head)
            fh.writelines(f"{e} {a!r} {b!r} {c!r} {d!r}\n"
                          for e, (a, b, c, d) in zip(epochs, q.tolist()))
            fh.write("DATA_STOP\n")
    out["AEM 864 000 states (1 day at 10 Hz)"] = p
    p = tmp / "oem_100k.oem"
    if not p.exists():
        t = np.arange(100_000) * 10.0
        p.write_text(oem_text([(t, {"INTERPOLATION": "HERMITE",
                                    "INTERPOLATION_DEGREE": "7"})]))
    out["OEM 100 000 states"] = p
    return out


# ------------------------------------------------------------------------------------------
# One reading (in a worker process)


def _read(reader: str, kind: str, path: str) -> dict:
    """Read ``path`` to numpy arrays (epochs and values) with one library."""
    info: dict = {}
    if reader == "farnav":
        from farnav import ccsds

        if kind == "AEM":
            m = ccsds.read_aem(path)
            vals = m.q_body_from_j2000
            # What a tracking run does: the attitude at the frame times only.
            t0 = time.process_time()
            m2 = ccsds.read_aem(path)
            tq = m2.t_j2000_s[0] + np.arange(0.0, m2.t_j2000_s[-1] - m2.t_j2000_s[0], 10.3)
            m2.attitude_at(tq)
            info["run_cpu_s"] = time.process_time() - t0
            info["interp"] = [s.interpolation + f" {s.degree}" for s in m.segments]
        else:
            m = ccsds.read_oem(path)
            vals = np.hstack([m.r_m, m.v_mps])
            info["interp"] = [s.interpolation + f" {s.degree}" for s in m.segments]
        info["segments"] = len(m.segments)
        info["comments"] = sum(len(s.comments) for s in m.segments)
        epochs = m.t_j2000_s
    elif reader == "brahe":
        import brahe
        from brahe import ccsds as b

        if kind == "AEM":
            m = b.AEM.from_file(path)
            states = [s for seg in m.segments for s in seg.states]
            vals = np.array([s.quaternion.to_vector(False) if s.quaternion is not None
                             else [np.nan] * 4 for s in states])  # Euler angles: no quaternion
            info["interp"] = [f"{s.interpolation_method} {s.interpolation_degree}"
                              for s in m.segments]
            info["comments"] = sum(len(s.comments) + len(s.metadata_comments)
                                   for s in m.segments)
        else:
            m = b.OEM.from_file(path)
            states = [s for seg in m.segments for s in seg.states]
            vals = np.array([np.concatenate([s.position, s.velocity]) for s in states]) / 1e3
            info["interp"] = [f"{s.interpolation} {s.interpolation_degree}"
                              for s in m.segments]
            info["comments"] = sum(len(s.comments) for s in m.segments)
        info["segments"] = len(m.segments)
        epochs = np.array([s.epoch.seconds_past_j2000_as_time_system(brahe.TimeSystem.TT)
                           for s in states])
    elif reader == "ccsds-ndm-py":
        import ccsds_ndm as c

        if kind == "AEM":
            m = c.Aem.from_file(path)
            vals = np.vstack([s.data.attitude_states_numpy for s in m.segments])
            epochs = [e for s in m.segments for e in s.data.attitude_states_epochs]
            info["interp"] = [f"{s.metadata.interpolation_method} "
                              f"{s.metadata.interpolation_degree}" for s in m.segments]
            info["comments"] = sum(len(s.metadata.comment) + len(s.data.comment)
                                   for s in m.segments)
        else:
            m = c.Oem.from_file(path)
            vals = np.vstack([s.data.state_vector_numpy for s in m.segments])
            epochs = [e for s in m.segments for e in s.data.state_vector_epochs]
            info["interp"] = [f"{s.metadata.interpolation} {s.metadata.interpolation_degree}"
                              for s in m.segments]
            info["comments"] = sum(len(s.metadata.comment) + len(s.data.comment)
                                   for s in m.segments)
        info["segments"] = len(m.segments)
        epochs = np.array(epochs, dtype="datetime64[ns]")
        epochs = (epochs - epochs[0]).astype(np.float64) * 1e-9
    else:  # ccsds-ndm, pure Python
        from ccsds_ndm.ndm_io import NdmIo

        m = NdmIo().from_path(path)
        segs = m.body.segment
        if kind == "AEM":
            rows = [s for seg in segs for s in seg.data.attitude_state]
            vals = np.array([[float(v) for v in (r.quaternion_state.q1, r.quaternion_state.q2,
                                                 r.quaternion_state.q3, r.quaternion_state.qc)]
                             for r in rows])
            epochs = [r.epoch for r in rows]
            info["interp"] = [f"{s.metadata.interpolation_method} "
                              f"{s.metadata.interpolation_degree}" for s in segs]
        else:
            rows = [s for seg in segs for s in seg.data.state_vector]
            vals = np.array([[float(getattr(r, k).value if hasattr(getattr(r, k), "value")
                                    else getattr(r, k)) for k in ("x", "y", "z", "x_dot",
                                                                  "y_dot", "z_dot")]
                             for r in rows])
            epochs = [r.epoch for r in rows]
            info["interp"] = [f"{s.metadata.interpolation} {s.metadata.interpolation_degree}"
                              for s in segs]
        info["segments"] = len(segs)
        epochs = np.array(epochs, dtype="datetime64[ns]")
        epochs = (epochs - epochs[0]).astype(np.float64) * 1e-9
    info.setdefault("comments", "?")
    info["n"] = int(len(vals))
    info["first"] = [float(x) for x in np.asarray(vals)[0]]
    info["span_s"] = float(np.asarray(epochs)[-1] - np.asarray(epochs)[0])
    return info


def open_sequence_cost(aem: Path, work: Path, n_frames: int = 100, repeat: int = 3
                       ) -> tuple[float, float]:
    """CPU seconds of ``Sequence.open`` without and with the one-day AEM (frames over the day).

    The frames are empty files: opening a sequence checks that they exist, not their pixels.
    """
    from farnav.camera import Camera
    from farnav.sequence import Sequence
    from farnav.spec import TELEMETRY_COLUMNS, write_camera_toml

    seq = work / "seq_day"
    (seq / "frames").mkdir(parents=True, exist_ok=True)
    write_camera_toml(seq / "camera.toml", Camera.vbs(), [0.0, 0.0, 0.0, 1.0])
    rows = [",".join(TELEMETRY_COLUMNS)]
    for k in range(n_frames):
        name = f"frames/{k:06d}.png"
        (seq / name).touch()
        t = T0 + timedelta(seconds=30.0 + k * 86000.0 / n_frames)
        rows.append(f"{name},{t.isoformat(timespec='milliseconds')}Z" + "," * 7)
    (seq / "telemetry.csv").write_text("\n".join(rows) + "\n")

    def cost() -> float:
        best = math.inf
        for _ in range(repeat):
            t0 = time.process_time()
            s = Sequence.open(seq)
            best = min(best, time.process_time() - t0)
        return best, s

    (seq / "attitude.aem").unlink(missing_ok=True)
    without, s = cost()
    assert all(f.q_body_from_j2000 is None for f in s.frames)
    (seq / "attitude.aem").symlink_to(aem.resolve())
    with_aem, s = cost()
    assert all(f.q_body_from_j2000 is not None for f in s.frames)
    return without, with_aem


def worker(reader: str, kind: str, path: str) -> None:
    t0, w0 = time.process_time(), time.perf_counter()
    try:
        info = _read(reader, kind, path)
        info["ok"] = True
    except BaseException as exc:  # the library's own exception types differ
        info = {"ok": False, "error": f"{type(exc).__name__}: {exc}".splitlines()[0][:160]}
    info["cpu_s"] = time.process_time() - t0
    info["wall_s"] = time.perf_counter() - w0
    print(json.dumps(info))


def run(reader: str, kind: str, path: Path, pure_path: str | None, timeout_s: float) -> dict:
    env = dict(os.environ)
    if reader == "ccsds-ndm":
        if not pure_path:
            return {"ok": False, "error": "not installed (give --pure-path)", "skipped": True}
        env["PYTHONPATH"] = pure_path + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, __file__, "--worker", reader, kind, str(path)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"ok": False, "error": f"timeout after {timeout_s:.0f} s", "timeout": True,
                "cpu_s": float("nan"), "wall_s": timeout_s}
    try:
        return json.loads(res.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"ok": False, "error": (res.stderr.strip().splitlines() or ["crashed"])[-1][:160]}


# ------------------------------------------------------------------------------------------
# Report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pure-path", default=os.environ.get("CCSDS_NDM_PURE_PATH"),
                    help="directory holding the pure-Python ccsds-ndm package")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("ccsds.md"))
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None, help="keep the generated files here")
    ap.add_argument("--slow-timeout", type=float, default=300.0,
                    help="seconds allowed to one reading of a big file")
    ap.add_argument("--worker", nargs=3, metavar=("READER", "KIND", "FILE"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        worker(*a.worker)
        return 0
    from importlib.metadata import PackageNotFoundError, version

    def ver(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "-"

    versions = {"farnav": ver("farnav"), "brahe": ver("brahe"),
                "ccsds-ndm-py": ver("ccsds-ndm-py"), "ccsds-ndm": "-"}
    if a.pure_path:
        meta = list(Path(a.pure_path).glob("ccsds_ndm-*.dist-info"))
        versions["ccsds-ndm"] = (meta[0].name.removesuffix(".dist-info").split("-")[1]
                                 if meta else "?")
    tmp_ctx = tempfile.TemporaryDirectory() if a.work is None else None
    work = Path(tmp_ctx.name) if tmp_ctx else a.work
    work.mkdir(parents=True, exist_ok=True)

    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    lines = ["# CCSDS readers compared", "",
             f"Produced by `benchmarks/ccsds_readers.py` on {stamp}, {os.cpu_count()} cores, "
             f"load average {os.getloadavg()[0]:.1f} at the start (a shared machine: the CPU "
             "seconds are the comparable figures). "
             "Versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()) + ".", ""]
    # Correctness.
    lines += ["## Correctness", "",
              "Each cell: `ok` read (n states, segments, comments, interpolation as read) or "
              "`rejected` with the library's message. The last column is what farnav needs.", "",
              "| case | " + " | ".join(READERS) + " | farnav needs |",
              "|---" * (len(READERS) + 2) + "|"]
    reads_small: dict[tuple[str, str], bool] = {}
    for name, kind, text, accept in tqdm_iter(correctness_cases(), "correctness"):
        p = work / f"case.{kind.lower()}"
        p.write_text(text)
        cells = []
        for r in READERS:
            res = run(r, kind, p, a.pure_path, 120.0)
            reads_small.setdefault((r, kind), bool(res["ok"]))
            if res.get("skipped"):
                cells.append("-")
            elif res["ok"]:
                cells.append(f"ok ({res['n']}, {res['segments']} seg, {res['comments']} com, "
                             f"{'/'.join(res['interp'])})")
            else:
                cells.append("rejected: " + res["error"].replace("|", "/")[:90])
        need = "accept" if accept else "reject"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {need} |")
    # Speed.
    lines += ["", "## Speed", "",
              "Reading a file to numpy arrays of epochs and values, CPU seconds of the reading "
              f"process (wall seconds in brackets), best of {a.repeat}. For farnav also the "
              "reading a tracking run does: the epochs of every line and the numbers of the "
              "lines around one frame every 10.3 s.", "",
              "| file | size | " + " | ".join(READERS) + " | farnav, a run's reading |",
              "|---" * (len(READERS) + 3) + "|"]
    for label, p in big_files(work).items():
        kind = "AEM" if p.suffix == ".aem" else "OEM"
        cells = []
        run_cpu = float("nan")
        for r in READERS:
            best = None
            reps = 1 if r == "ccsds-ndm" else a.repeat
            for _ in range(reps):
                if not reads_small.get((r, kind), True):
                    res = {"ok": False, "error": f"does not read the small {kind} either"}
                else:
                    res = run(r, kind, p, a.pure_path, a.slow_timeout)
                if not res["ok"]:
                    best = res
                    break
                if best is None or res["cpu_s"] < best["cpu_s"]:
                    best = res
            if best.get("skipped"):
                cells.append("-")
            elif best["ok"]:
                cells.append(f"{best['cpu_s']:.2f} s ({best['wall_s']:.1f})")
                if r == "farnav" and "run_cpu_s" in best:
                    run_cpu = best["run_cpu_s"]
            else:
                cells.append("failed: " + best["error"].replace("|", "/")[:70])
        size = f"{p.stat().st_size / 1e6:.0f} MB"
        lines.append(f"| {label} | {size} | " + " | ".join(cells)
                     + (f" | {run_cpu:.2f} s |" if math.isfinite(run_cpu) else " | - |"))
    big = big_files(work)
    without, with_aem = open_sequence_cost(big["AEM 864 000 states (1 day at 10 Hz)"], work)
    lines += ["", "What the one-day AEM adds to a run: `Sequence.open` of a 100-frame sequence "
              f"spread over the day takes {without:.2f} s CPU without attitude.aem and "
              f"{with_aem:.2f} s with it (+{with_aem - without:.2f} s; best of 3, in this "
              "process)."]
    lines += ["", "## Choice", "", CHOICE, ""]
    a.out.write_text("\n".join(lines))
    print(a.out)
    if tmp_ctx:
        tmp_ctx.cleanup()
    return 0


CHOICE = """\
- **farnav reads the messages itself** (`farnav.ccsds.read_aem`, `read_oem`): the keyword lines
  one by one, the epochs of every data line at once from byte columns, the numbers of a data line
  when it is needed (all at once with numpy's text reader when most are). The libraries build one
  object per state and have no partial reading: on the one-day 10 Hz AEM brahe, the fastest,
  takes over three times the spec's budget of one second added to a run and ccsds-ndm-py eleven
  times; farnav's reading for a run takes about half a second. (For all numbers of the 100 000-line
  OEM ccsds-ndm-py is the fastest; a run needs only the lines around its frames.) Neither library
  checks what the spec demands: brahe rejects a version 1 AEM and AEM epochs that do not
  increase, but takes frames other than EME2000, other attitude types, overlapping segments, OEM
  epochs that do not increase and other time systems (UT1 ends in a panic without Earth
  orientation data); ccsds-ndm-py takes all of them. farnav rejects each, naming the file, the
  line and the keyword.
- **ccsds-ndm-py writes** the TDM, OEM and AEM (`write_tdm`, `write_oem`, `write_aem`): it is the
  only one of the three that writes a TDM, it validates what it writes and prints numbers at full
  double precision. It is farnav's runtime dependency.
- **brahe reads back** what farnav writes in the tests (AEM and OEM), an independent
  implementation; the TDM is read back by a plain KVN parse in the test.
- ccsds-ndm (pure Python) does not read a version 2 AEM with quaternions and is the slowest."""


def tqdm_iter(items, desc):
    try:
        from tqdm import tqdm
    except ImportError:
        return items
    return tqdm(items, desc=desc, file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
