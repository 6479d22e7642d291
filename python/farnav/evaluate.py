"""Score per-frame results against ground truth: the paper's Tab. 2 and the spec's "Metrics".

Reads any sequence directory in the sequence format (camera.toml, telemetry.csv, truth.csv) and a
results CSV, matches rows by ``frame`` and computes, vectorised over frames:

* hit: ``target_visible = 1``, ``target_found = 1`` and the reported position within 3 px of truth;
  hit rate = hits / frames with the target visible;
* false target: ``target_found = 1`` and not a hit, as a percentage of reported frames; and false
  alarms in frames without a visible target, as a percentage of those frames (its complement is
  "absent frames with no report");
* x / y angle errors of hits: reported and true LOS expressed in the *true* camera frame,
  ``atan2(x, z)`` and ``atan2(y, z)`` subtracted; one pixel is ``atan(1/fx)`` on x, ``atan(1/fy)``
  on y (the paper's "RA / Dec error in the camera system");
* attitude error: rotation angle between reported and true ``q_cam_from_j2000``, arcsec;
* mount error: rotation angle between the estimated mount ``q_cam_from_j2000_reported *
  inverse(q_body_from_j2000_telemetry)`` and the true ``q_cam_from_body`` of truth.csv, arcsec.

Extra columns are ignored unless listed in docs/design.md, and those are optional.

Metric keys (percentages ``*_pct``, angles ``*_arcsec``; NaN, or null in JSON, when undefined):
``n_frames, n_visible, n_absent, n_reported, n_hits, n_false_targets, n_false_in_absent,
n_wrong_object, hit_rate_pct, false_target_of_reported_pct, false_target_of_absent_pct``
(reported frames among frames without a visible target), ``absent_no_report_pct``,
``x_err_lt_1px_pct, x_err_lt_2px_pct, y_err_lt_1px_pct, y_err_lt_2px_pct, xy_err_lt_1px_pct``
(of hits), ``x_err_mean_abs_arcsec, y_err_mean_abs_arcsec``, ``attitude_err_median_arcsec,
attitude_err_mean_arcsec, attitude_err_p95_arcsec``, ``attitude_err_settled_median_arcsec`` and
``n_settled`` (frames after the first 10 with truth ``n_stars_visible >= 4`` when known),
``mount_err_median_arcsec, mount_err_final_arcsec`` (estimated mount vs truth),
``mount_filter_err_median_arcsec, mount_filter_err_final_arcsec`` (the results' own
``q_cam_from_body`` vs truth), ``pixel_x_arcsec, pixel_y_arcsec`` (one pixel).
"""

from __future__ import annotations

import json
import math
import posixpath
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .camera import Camera
from .errors import SequenceError
from .spec import (FORMAT_VERSION, RESULTS_COLUMNS, TELEMETRY_COLUMNS, TRUTH_COLUMNS, atomic_write,
                   parse_utc, parse_utc_many, read_camera_toml, read_csv_rows)

ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
HIT_RADIUS_PX = 3.0
"""A reported position within this distance of the true one (inclusive) is a hit, pixels."""
SETTLE_FRAMES = 10
"""The settled attitude error skips this many leading frames (filter start-up)."""
MIN_STARS_SETTLED = 4
"""The settled attitude error keeps only frames with truth ``n_stars_visible`` at least this."""
METRICS_JSON = "metrics.json"
COMBINED_JSON = "metrics_combined.json"

_XYZW = ("x", "y", "z", "w")
_XYZ = ("x", "y", "z")


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Results:
    """Columns of a results CSV, in telemetry order (row ``i`` is telemetry frame ``i``).

    Optional groups are None when the CSV lacks the columns; a row left empty in an optional
    group is NaN.

    Attributes:
        found: ``target_found`` (n,) bool.
        target_px: measured target centroid (n, 2), distorted image pixels; NaN when not found.
        los_j2000: unit line of sight (n, 3) in J2000; NaN when not found.
        q_cam_from_j2000: camera attitude used (n, 4), unit (x, y, z, w).
        n_clusters, n_stars, n_hotspots: counts (n,) as float.
        q_cam_from_body: the filter's mount estimate (n, 4), optional.
        q_aberration: eq. 24 correction quaternion (n, 4), optional.
        target_confidence: 0..1 (n,), optional.
        target_flags: bit set (n,) as float, optional.
        status: text status (n,), optional.
        rows: 1-based data row of each telemetry frame in the CSV (for messages).
        columns: the CSV header.
    """

    found: np.ndarray
    target_px: np.ndarray
    los_j2000: np.ndarray
    q_cam_from_j2000: np.ndarray
    n_clusters: np.ndarray
    n_stars: np.ndarray
    n_hotspots: np.ndarray
    q_cam_from_body: np.ndarray | None
    q_aberration: np.ndarray | None
    target_confidence: np.ndarray | None
    target_flags: np.ndarray | None
    status: tuple[str, ...] | None
    rows: np.ndarray
    columns: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class Truth:
    """Columns of truth.csv, in telemetry order.

    Attributes:
        visible: ``target_visible`` (n,) bool.
        target_px: true target position (n, 2), pixels; NaN where empty.
        los_j2000: true geometric line of sight (n, 3), J2000, unit; NaN where empty.
        q_cam_from_j2000: true camera attitude (n, 4).
        range_m: distance to the target (n,), m; NaN where empty.
        q_cam_from_body: true mount (n, 4), optional.
        n_stars_visible: stars above 5 sigma (n,), optional.
        q_aberration_true: exact aberration rotation (n, 4), optional.
        columns: the CSV header.
    """

    visible: np.ndarray
    target_px: np.ndarray
    los_j2000: np.ndarray
    q_cam_from_j2000: np.ndarray
    range_m: np.ndarray
    q_cam_from_body: np.ndarray | None
    n_stars_visible: np.ndarray | None
    q_aberration_true: np.ndarray | None
    columns: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class Run:
    """One sequence directory with one results file, matched by frame, in telemetry order.

    Attributes:
        name: label of the run (sequence directory name, made unique by the caller).
        seq_dir: the sequence directory.
        results_path: the results CSV.
        camera: the camera model of camera.toml.
        q_cam_from_body_apriori: a-priori mount of camera.toml (4,).
        frames: frame paths of telemetry.csv, relative to ``seq_dir``.
        t_j2000_s: exposure mid-times, TT seconds since J2000.0 (n,).
        q_body_from_j2000: telemetry attitude (n, 4).
        results: the results columns.
        truth: the truth columns, or None when the sequence has no truth.csv.
    """

    name: str
    seq_dir: Path
    results_path: Path
    camera: Camera
    q_cam_from_body_apriori: np.ndarray
    frames: tuple[str, ...]
    t_j2000_s: np.ndarray
    q_body_from_j2000: np.ndarray
    results: Results
    truth: Truth | None

    @property
    def n_frames(self) -> int:
        """Number of frames (telemetry rows)."""
        return len(self.frames)

    @property
    def t_s(self) -> np.ndarray:
        """Seconds since the first frame (n,)."""
        return self.t_j2000_s - self.t_j2000_s[0] if self.n_frames else self.t_j2000_s

    def q_cam_from_body_est(self) -> np.ndarray:
        """Estimated mount per frame, ``q_cam_from_j2000_reported * inv(q_body_from_j2000)`` (n, 4).

        Computed from the attitude the results report and the telemetry, so it is defined for
        results of any tool; farnav's own filtered estimate is ``results.q_cam_from_body``.
        """
        q_cam, q_body = self.results.q_cam_from_j2000, self.q_body_from_j2000
        out = np.full((self.n_frames, 4), math.nan)
        # Frames without attitude (no telemetry, none reported) have no estimate: NaN rows.
        ok = np.isfinite(q_cam).all(axis=-1) & np.isfinite(q_body).all(axis=-1)
        if ok.any():
            out[ok] = (Rotation.from_quat(q_cam[ok]) * Rotation.from_quat(q_body[ok]).inv()).as_quat()
        return out


def normalise_frame_path(text: str) -> str:
    """A frame path as written in a CSV, normalised for matching rows of different files."""
    # Outside tools may write "./frames/a.png" or Windows separators for the same file.
    s = text.strip().replace("\\", "/")
    return posixpath.normpath(s) if s else s


def _floats(rows: Sequence[dict[str, str]], name: str, path: Path,
            required: bool | np.ndarray = True) -> np.ndarray:
    """One numeric column; empty or NaN cells are NaN, and an error where ``required``."""
    raw = [(r.get(name) or "").strip() for r in rows]
    try:
        out = np.array([s if s else "nan" for s in raw], dtype=float)
    except ValueError:
        out = np.empty(len(raw))
        for i, s in enumerate(raw):
            try:
                out[i] = float(s) if s else math.nan
            except ValueError:
                raise SequenceError(f"'{s}' is not a number", path=path, row=i + 1,
                                    field=name) from None
    need = np.broadcast_to(np.asarray(required, dtype=bool), out.shape)
    bad = need & ~np.isfinite(out)
    if bad.any():
        i = int(np.argmax(bad))
        what = "is empty" if not raw[i] else f"'{raw[i]}' is not a finite number"
        raise SequenceError(f"value {what} but is required here", path=path, row=i + 1,
                            field=name)
    return out


def _flags(rows: Sequence[dict[str, str]], name: str, path: Path) -> np.ndarray:
    v = _floats(rows, name, path)
    bad = (v != 0.0) & (v != 1.0)
    if bad.any():
        i = int(np.argmax(bad))
        raise SequenceError(f"'{rows[i].get(name)}' is not 0 or 1", path=path, row=i + 1,
                            field=name)
    return v == 1.0


def _vectors(rows: Sequence[dict[str, str]], prefix: str, path: Path,
             required: bool | np.ndarray, *, unit: bool) -> np.ndarray:
    """``prefix_x/_y/_z`` as (n, 3), normalised when ``unit``; rows all-empty are NaN."""
    cols = [_floats(rows, f"{prefix}_{a}", path, required) for a in _XYZ]
    v = np.stack(cols, axis=-1)
    _check_groups(v, rows, prefix, _XYZ, path)
    if unit:
        n = np.linalg.norm(v, axis=-1)
        bad = np.isfinite(n) & ~(n > 1e-12)
        if bad.any():
            i = int(np.argmax(bad))
            raise SequenceError("line of sight is a zero vector", path=path, row=i + 1,
                                field=f"{prefix}_x")
        v = v / n[:, None]
    return v


def _quaternions(rows: Sequence[dict[str, str]], prefix: str, path: Path,
                 required: bool | np.ndarray) -> np.ndarray:
    """``prefix_x/_y/_z/_w`` as unit (n, 4); rows all-empty are NaN (allowed unless required)."""
    q = np.stack([_floats(rows, f"{prefix}_{a}", path, required) for a in _XYZW], axis=-1)
    _check_groups(q, rows, prefix, _XYZW, path)
    n = np.linalg.norm(q, axis=-1)
    bad = np.isfinite(n) & ~((n > 0.5) & (n < 1.5))
    if bad.any():
        i = int(np.argmax(bad))
        raise SequenceError(f"quaternion {q[i].tolist()} is not a unit quaternion (x, y, z, w)",
                            path=path, row=i + 1, field=f"{prefix}_x")
    return q / n[:, None]


def _check_groups(v: np.ndarray, rows, prefix: str, axes: Sequence[str], path: Path) -> None:
    finite = np.isfinite(v)
    partial = finite.any(axis=-1) & ~finite.all(axis=-1)
    if partial.any():
        i = int(np.argmax(partial))
        j = int(np.argmin(finite[i]))
        raise SequenceError("value is empty while the other components are filled", path=path,
                            row=i + 1, field=f"{prefix}_{axes[j]}")


def _has(columns: Iterable[str], prefix: str, axes: Sequence[str] = _XYZW) -> bool:
    cols = set(columns)
    return all(f"{prefix}_{a}" in cols for a in axes)


def _read_csv(path: Path, required: Sequence[str]) -> tuple[list[dict[str, str]], tuple[str, ...]]:
    rows = read_csv_rows(path, required)
    header = tuple(k for k in rows[0] if k is not None) if rows else tuple(required)
    for i, r in enumerate(rows):
        if None in r:  # csv.DictReader puts surplus cells under None
            raise SequenceError("row has more cells than the header", path=path, row=i + 1)
    return rows, header


def _order(frames: Sequence[str], rows: Sequence[dict[str, str]], path: Path,
           reference: Path) -> np.ndarray:
    """Index into ``rows`` of each telemetry frame; raises unless the frames match exactly."""
    index = {f: i for i, f in enumerate(frames)}
    where = np.full(len(frames), -1, dtype=np.int64)
    for j, r in enumerate(rows):
        f = normalise_frame_path(r.get("frame") or "")
        i = index.get(f)
        if i is None:
            raise SequenceError(f"frame '{f}' is not a frame of {reference.name}", path=path,
                                row=j + 1, field="frame")
        if where[i] >= 0:
            raise SequenceError(f"frame '{f}' appears twice (first in row {where[i] + 1})",
                                path=path, row=j + 1, field="frame")
        where[i] = j
    missing = np.flatnonzero(where < 0)
    if missing.size:
        k = int(missing[0])
        raise SequenceError(
            f"{missing.size} frame(s) of {reference.name} have no row here, the first is "
            f"'{frames[k]}' ({reference.name} row {k + 1})", path=path, field="frame")
    return where


def _read_results(path: Path, frames: Sequence[str], telemetry_path: Path) -> Results:
    rows, header = _read_csv(path, RESULTS_COLUMNS)
    order = _order(frames, rows, path, telemetry_path)
    # Parse in file order so that messages name the file's own rows, then reorder.
    found = _flags(rows, "target_found", path)
    target_px = np.stack([_floats(rows, "target_x", path, found),
                          _floats(rows, "target_y", path, found)], axis=-1)
    los = _vectors(rows, "los_j2000", path, found, unit=True)
    q = _quaternions(rows, "q_cam_from_j2000", path, False)
    counts = [_floats(rows, c, path) for c in ("n_clusters", "n_stars", "n_hotspots")]
    for c, v in zip(("n_clusters", "n_stars", "n_hotspots"), counts):
        bad = v < 0
        if bad.any():
            raise SequenceError("count is negative", path=path, row=int(np.argmax(bad)) + 1,
                                field=c)
    opt_q = {p: _quaternions(rows, p, path, False) if _has(header, p) else None
             for p in ("q_cam_from_body", "q_aberration")}
    conf = _floats(rows, "target_confidence", path, False) if "target_confidence" in header \
        else None
    flags = _floats(rows, "target_flags", path, False) if "target_flags" in header else None
    status = tuple((rows[j].get("status") or "") for j in order) if "status" in header else None

    def o(a):
        return None if a is None else a[order]

    return Results(found=found[order], target_px=target_px[order], los_j2000=los[order],
                   q_cam_from_j2000=q[order], n_clusters=counts[0][order],
                   n_stars=counts[1][order], n_hotspots=counts[2][order],
                   q_cam_from_body=o(opt_q["q_cam_from_body"]),
                   q_aberration=o(opt_q["q_aberration"]), target_confidence=o(conf),
                   target_flags=o(flags), status=status, rows=order + 1, columns=header)


def _read_truth(path: Path, frames: Sequence[str], telemetry_path: Path) -> Truth:
    rows, header = _read_csv(path, TRUTH_COLUMNS)
    order = _order(frames, rows, path, telemetry_path)
    visible = _flags(rows, "target_visible", path)
    target_px = np.stack([_floats(rows, "target_x", path, visible),
                          _floats(rows, "target_y", path, visible)], axis=-1)
    los = _vectors(rows, "los", path, visible, unit=True)
    q = _quaternions(rows, "q_cam_from_j2000", path, False)
    range_m = _floats(rows, "range_m", path, False)
    mount = _quaternions(rows, "q_cam_from_body", path, False) \
        if _has(header, "q_cam_from_body") else None
    nsv = _floats(rows, "n_stars_visible", path, False) if "n_stars_visible" in header else None
    abr = _quaternions(rows, "q_aberration_true", path, False) \
        if _has(header, "q_aberration_true") else None

    def o(a):
        return None if a is None else a[order]

    return Truth(visible=visible[order], target_px=target_px[order], los_j2000=los[order],
                 q_cam_from_j2000=q[order], range_m=range_m[order], q_cam_from_body=o(mount),
                 n_stars_visible=o(nsv), q_aberration_true=o(abr), columns=header)


def load_run(seq_dir: str | Path, results_path: str | Path | None = None, *,
             name: str | None = None, require_truth: bool = False) -> Run:
    """Read a sequence directory and a results CSV into arrays matched by frame.

    Args:
        seq_dir: sequence directory (camera.toml, telemetry.csv, optional truth.csv).
        results_path: results CSV; None means ``seq_dir/results.csv``.
        name: label of the run; default the directory name.
        require_truth: raise when truth.csv is missing.

    Raises:
        SequenceError: a missing file, a missing column, a bad value (naming file, row, field),
            or results / truth rows that do not cover exactly the telemetry frames.
    """
    seq_dir = Path(seq_dir)
    results_path = seq_dir / "results.csv" if results_path is None else Path(results_path)
    if not seq_dir.is_dir():
        raise SequenceError("is a file, not a sequence directory" if seq_dir.exists()
                            else "sequence directory is missing", path=seq_dir)
    camera, q_apriori = read_camera_toml(seq_dir / "camera.toml")
    tel_path = seq_dir / "telemetry.csv"
    tel_rows, _ = _read_csv(tel_path, TELEMETRY_COLUMNS)
    if not tel_rows:
        raise SequenceError("telemetry has no rows", path=tel_path)
    frames = tuple(normalise_frame_path(r.get("frame") or "") for r in tel_rows)
    seen: dict[str, int] = {}
    for i, f in enumerate(frames):
        if not f:
            raise SequenceError("frame path is empty", path=tel_path, row=i + 1, field="frame")
        if f in seen:
            raise SequenceError(f"frame '{f}' appears twice (first in row {seen[f] + 1})",
                                path=tel_path, row=i + 1, field="frame")
        seen[f] = i
    try:
        t = parse_utc_many([r.get("time_utc") or "" for r in tel_rows])
    except ValueError:
        # Row by row, to name the first bad one.
        for i, r in enumerate(tel_rows):
            try:
                parse_utc(r.get("time_utc") or "")
            except ValueError as exc:
                raise SequenceError(str(exc), path=tel_path, row=i + 1,
                                    field="time_utc") from None
        raise
    # Spec v2: a row's attitude may be empty (no attitude), or come from attitude.aem.
    q_body = _quaternions(tel_rows, "q_body_from_j2000", tel_path, False)
    aem_path = seq_dir / "attitude.aem"
    if aem_path.is_file() and not np.isfinite(q_body).all():
        from .ccsds import read_aem

        q_aem, ok = read_aem(aem_path).attitude_at(t)
        fill = ok & ~np.isfinite(q_body).all(axis=-1)
        q_body[fill] = q_aem[fill]
    results = _read_results(results_path, frames, tel_path)
    truth_path = seq_dir / "truth.csv"
    truth = None
    if truth_path.is_file():
        truth = _read_truth(truth_path, frames, tel_path)
    elif require_truth:
        raise SequenceError("truth.csv is missing: evaluation needs ground truth",
                            path=truth_path)
    return Run(name=name or seq_dir.resolve().name, seq_dir=seq_dir, results_path=results_path,
               camera=camera, q_cam_from_body_apriori=q_apriori, frames=frames, t_j2000_s=t,
               q_body_from_j2000=q_body, results=results, truth=truth)


# --------------------------------------------------------------------------------------------
# Per-frame errors
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class FrameErrors:
    """Per-frame comparison of one run with its truth; arrays of shape (n,).

    Attributes:
        visible, found, hit, false_target: frame classes (bool).
        dist_px: distance of the reported from the true position, pixels; NaN unless both exist.
        err_x_rad, err_y_rad: x / y angle errors in the true camera frame, rad; NaN unless a hit.
        err_x_px, err_y_px: the same in units of ``atan(1/fx)``, ``atan(1/fy)``.
        attitude_err_arcsec: angle between reported and true ``q_cam_from_j2000``.
        settled: frames after the first ``SETTLE_FRAMES`` with enough visible stars (bool).
        mount_err_arcsec: angle between estimated and true mount, or None without true mount.
        mount_filter_err_arcsec: the same for the results' own ``q_cam_from_body``, or None.
    """

    visible: np.ndarray
    found: np.ndarray
    hit: np.ndarray
    false_target: np.ndarray
    dist_px: np.ndarray
    err_x_rad: np.ndarray
    err_y_rad: np.ndarray
    err_x_px: np.ndarray
    err_y_px: np.ndarray
    attitude_err_arcsec: np.ndarray
    settled: np.ndarray
    mount_err_arcsec: np.ndarray | None
    mount_filter_err_arcsec: np.ndarray | None


def rotation_angle_arcsec(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Rotation angle between quaternions (..., 4) (x, y, z, w), arcsec; NaN rows give NaN."""
    a = np.atleast_2d(np.asarray(q_a, dtype=float))
    b = np.atleast_2d(np.asarray(q_b, dtype=float))
    a, b = np.broadcast_arrays(a, b)
    ok = np.isfinite(a).all(axis=-1) & np.isfinite(b).all(axis=-1)
    out = np.full(a.shape[0], math.nan)
    if ok.any():
        d = Rotation.from_quat(a[ok]) * Rotation.from_quat(b[ok]).inv()
        out[ok] = d.magnitude() * ARCSEC_PER_RAD
    return out


def compute_frame_errors(run: Run) -> FrameErrors:
    """Classify each frame and compute its errors against truth (vectorised).

    Raises:
        SequenceError: the run has no truth.
    """
    if run.truth is None:
        raise SequenceError("truth.csv is missing: evaluation needs ground truth",
                            path=run.seq_dir / "truth.csv")
    res, tru, cam = run.results, run.truth, run.camera
    visible, found = tru.visible, res.found
    dist = np.linalg.norm(res.target_px - tru.target_px, axis=-1)
    with np.errstate(invalid="ignore"):
        hit = visible & found & (dist <= HIT_RADIUS_PX)
    false_target = found & ~hit

    r_true = Rotation.from_quat(tru.q_cam_from_j2000)
    err = np.full((run.n_frames, 2), math.nan)
    if hit.any():
        idx = np.flatnonzero(hit)
        rt = r_true[idx]
        rep = rt.apply(res.los_j2000[idx])
        ref = rt.apply(tru.los_j2000[idx])
        for k in (0, 1):
            d = np.arctan2(rep[:, k], rep[:, 2]) - np.arctan2(ref[:, k], ref[:, 2])
            err[idx, k] = (d + math.pi) % (2.0 * math.pi) - math.pi
    px_x, px_y = cam.pixel_angle_rad

    att = rotation_angle_arcsec(res.q_cam_from_j2000, tru.q_cam_from_j2000)
    settled = np.arange(run.n_frames) >= SETTLE_FRAMES
    if tru.n_stars_visible is not None:
        with np.errstate(invalid="ignore"):
            settled &= tru.n_stars_visible >= MIN_STARS_SETTLED

    mount = filt = None
    if tru.q_cam_from_body is not None:
        mount = rotation_angle_arcsec(run.q_cam_from_body_est(), tru.q_cam_from_body)
        if res.q_cam_from_body is not None:
            filt = rotation_angle_arcsec(res.q_cam_from_body, tru.q_cam_from_body)
    return FrameErrors(visible=visible, found=found, hit=hit, false_target=false_target,
                       dist_px=dist, err_x_rad=err[:, 0], err_y_rad=err[:, 1],
                       err_x_px=err[:, 0] / px_x, err_y_px=err[:, 1] / px_y,
                       attitude_err_arcsec=att, settled=settled, mount_err_arcsec=mount,
                       mount_filter_err_arcsec=filt)


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------

def _pct(num: float, den: float) -> float:
    return 100.0 * num / den if den > 0 else math.nan


def _stat(fn, v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(fn(v)) if v.size else math.nan


def _last(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(v[-1]) if v.size else math.nan


def _metrics(parts: Sequence[tuple[Run, FrameErrors]]) -> dict[str, float | int | None]:
    """Metrics pooled over all frames of ``parts``; undefined values are NaN."""
    cat = lambda attr: np.concatenate([getattr(fe, attr) for _, fe in parts])  # noqa: E731
    visible, found, hit, false_t = cat("visible"), cat("found"), cat("hit"), cat("false_target")
    ex_px, ey_px = cat("err_x_px"), cat("err_y_px")
    ex_as, ey_as = cat("err_x_rad") * ARCSEC_PER_RAD, cat("err_y_rad") * ARCSEC_PER_RAD
    att, settled = cat("attitude_err_arcsec"), cat("settled")
    absent = ~visible
    n_hits = int(hit.sum())
    hx, hy = np.abs(ex_px[hit]), np.abs(ey_px[hit])
    m: dict[str, float | int | None] = {
        "n_frames": int(visible.size),
        "n_visible": int(visible.sum()),
        "n_absent": int(absent.sum()),
        "n_reported": int(found.sum()),
        "n_hits": n_hits,
        "n_false_targets": int(false_t.sum()),
        "n_false_in_absent": int((false_t & absent).sum()),
        "n_wrong_object": int((false_t & visible).sum()),
        "hit_rate_pct": _pct(n_hits, visible.sum()),
        "false_target_of_reported_pct": _pct(false_t.sum(), found.sum()),
        "false_target_of_absent_pct": _pct((found & absent).sum(), absent.sum()),
        "absent_no_report_pct": _pct((~found & absent).sum(), absent.sum()),
        "x_err_lt_1px_pct": _pct((hx < 1.0).sum(), n_hits),
        "x_err_lt_2px_pct": _pct((hx < 2.0).sum(), n_hits),
        "y_err_lt_1px_pct": _pct((hy < 1.0).sum(), n_hits),
        "y_err_lt_2px_pct": _pct((hy < 2.0).sum(), n_hits),
        "xy_err_lt_1px_pct": _pct(((hx < 1.0) & (hy < 1.0)).sum(), n_hits),
        "x_err_mean_abs_arcsec": _stat(np.mean, np.abs(ex_as[hit])),
        "y_err_mean_abs_arcsec": _stat(np.mean, np.abs(ey_as[hit])),
        "attitude_err_median_arcsec": _stat(np.median, att),
        "attitude_err_mean_arcsec": _stat(np.mean, att),
        "attitude_err_p95_arcsec": _stat(lambda v: np.percentile(v, 95.0), att),
        "attitude_err_settled_median_arcsec": _stat(np.median, att[settled]),
        "n_settled": int(settled.sum()),
    }
    for key, attr in (("mount_err", "mount_err_arcsec"),
                      ("mount_filter_err", "mount_filter_err_arcsec")):
        series = [getattr(fe, attr) for _, fe in parts]
        if all(s is None for s in series):
            m[f"{key}_median_arcsec"] = math.nan
            m[f"{key}_final_arcsec"] = math.nan
            continue
        have = [s for s in series if s is not None]
        m[f"{key}_median_arcsec"] = _stat(np.median, np.concatenate(have))
        # Pooled over several sequences, "final" is the worst of their final values.
        finals = [_last(s) for s in have]
        finals = [f for f in finals if math.isfinite(f)]
        m[f"{key}_final_arcsec"] = max(finals) if finals else math.nan
    pxs = {run.camera.pixel_angle_rad for run, _ in parts}
    if len(pxs) == 1:
        px_x, px_y = pxs.pop()
        m["pixel_x_arcsec"] = px_x * ARCSEC_PER_RAD
        m["pixel_y_arcsec"] = px_y * ARCSEC_PER_RAD
    else:
        m["pixel_x_arcsec"] = m["pixel_y_arcsec"] = math.nan
    return m


def pooled_metrics(parts: Sequence[tuple[Run, FrameErrors]]) -> dict[str, float | int | None]:
    """Metrics pooled over the frames of several runs (Tab. 2's "1-5" column); only each
    run's ``camera`` is used besides its frame errors."""
    return _metrics(parts)


def metrics_for(run: Run, errors: FrameErrors | None = None) -> dict[str, float | int | None]:
    """The metrics of one run (computing its frame errors when not given)."""
    return _metrics([(run, errors if errors is not None else compute_frame_errors(run))])


# --------------------------------------------------------------------------------------------
# The evaluation and its table
# --------------------------------------------------------------------------------------------

TABLE_ROWS: tuple[tuple[str, str, str], ...] = (
    # (label, metrics key, format)
    ("Nr Images", "n_frames", "int"),
    ("Hit Rate", "hit_rate_pct", "pct"),
    ("x err < 1 px (RA)", "x_err_lt_1px_pct", "pct"),
    ("x err < 2 px", "x_err_lt_2px_pct", "pct"),
    ("y err < 1 px (Dec)", "y_err_lt_1px_pct", "pct"),
    ("y err < 2 px", "y_err_lt_2px_pct", "pct"),
    ("False targets (% of reported)", "false_target_of_reported_pct", "pct"),
    ("False targets (% of absent)", "false_target_of_absent_pct", "pct"),
    ("Absent, no report", "absent_no_report_pct", "pct"),
    ("x & y err < 1 px", "xy_err_lt_1px_pct", "pct"),
    ("Mean |x err| (arcsec)", "x_err_mean_abs_arcsec", "arcsec"),
    ("Mean |y err| (arcsec)", "y_err_mean_abs_arcsec", "arcsec"),
    ("Attitude err median (arcsec)", "attitude_err_median_arcsec", "arcsec"),
    ("Attitude err settled median (arcsec)", "attitude_err_settled_median_arcsec", "arcsec"),
    ("Mount err median (arcsec)", "mount_err_median_arcsec", "arcsec"),
    ("Mount err final (arcsec)", "mount_err_final_arcsec", "arcsec"),
)
"""Rows of :meth:`Evaluation.format_table`: the paper's Tab. 2 rows (percent), then extras."""

NOT_AVAILABLE = "n/a"


def format_value(value: float | int | None, kind: str) -> str:
    """Format one table cell; undefined values are ``n/a``."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return NOT_AVAILABLE
    if kind == "int":
        return f"{int(value)}"
    if kind == "pct":
        return f"{value:.2f}"
    return f"{value:.2f}" if abs(value) < 100 else f"{value:.1f}"


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _jsonable(v)
        elif isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        elif isinstance(v, (np.integer, np.floating)):
            out[k] = v.item()
        else:
            out[k] = v
    return out


@dataclass(eq=False)
class Evaluation:
    """Metrics of one or several runs.

    Attributes:
        per_sequence: run name -> metrics dict (NaN where undefined, e.g. no absent frames).
        total: metrics pooled over the frames of all runs (Tab. 2's "1-5" column).
        runs: the runs, in the order given.
        frame_errors: per-frame errors of each run, in the same order.
        json_paths: metrics files written, if any.
    """

    per_sequence: dict[str, dict]
    total: dict
    runs: list[Run] = field(default_factory=list, repr=False)
    frame_errors: list[FrameErrors] = field(default_factory=list, repr=False)
    json_paths: list[Path] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready: ``{format_version, inputs, sequences, total}``, NaN as None."""
        return _jsonable({
            "format_version": FORMAT_VERSION,
            "inputs": {run.name: {"sequence": str(run.seq_dir), "results": str(run.results_path)}
                       for run in self.runs},
            "sequences": self.per_sequence,
            "total": self.total,
        })

    def table_rows(self) -> tuple[list[str], list[tuple[str, list[str]]]]:
        """Column headers and ``(label, cells)`` rows of the Tab. 2 layout.

        One column per run, plus ``total`` when there are several.
        """
        cols = list(self.per_sequence)
        dicts = [self.per_sequence[c] for c in cols]
        if len(cols) > 1:
            cols.append("total")
            dicts.append(self.total)
        rows = [(label, [format_value(d.get(key), kind) for d in dicts])
                for label, key, kind in TABLE_ROWS]
        return cols, rows

    def format_table(self) -> str:
        """Plain-text table in the layout of the paper's Tab. 2 (percentages, then extras)."""
        cols, rows = self.table_rows()
        w0 = max(len(label) for label, _ in rows)
        widths = [max(len(c), *(len(cells[i]) for _, cells in rows), 6) for i, c in enumerate(cols)]
        lines = ["  ".join([" " * w0] + [c.rjust(w) for c, w in zip(cols, widths)]).rstrip()]
        for i, (label, cells) in enumerate(rows):
            if i == 6:
                lines.append("")
            lines.append("  ".join([label.ljust(w0)] + [c.rjust(w) for c, w in zip(cells, widths)]))
        dicts = [self.per_sequence[c] for c in cols if c in self.per_sequence]
        if any("nav_n_rows" in d for d in dicts):
            lines.append("")
            for label, key, kind in NAV_TABLE_ROWS:
                cells = [format_value(d.get(key), kind) for d in dicts]
                lines.append("  ".join([label.ljust(w0)] + [c.rjust(w) for c, w in
                                                           zip(cells, widths)]))
        return "\n".join(lines)


def _unique_names(pairs: Sequence[tuple[Path, Path]]) -> list[str]:
    names: list[str] = []
    for seq, res in pairs:
        base = seq.resolve().name or str(seq)
        name = base if base not in names else f"{base}/{res.stem}"
        k = 2
        while name in names:
            name = f"{base}/{res.stem}#{k}"
            k += 1
        names.append(name)
    return names


NAV_TABLE_ROWS: tuple[tuple[str, str, str], ...] = (
    ("Nav rows with estimate", "nav_n_estimates", "int"),
    ("Range error median (%)", "nav_range_err_median_pct", "num"),
    ("Range error p95 (%)", "nav_range_err_p95_pct", "num"),
    ("Range err 2nd half med (%)", "nav_range_err_median_2nd_half_pct", "num"),
    ("Range err 2nd half p95 (%)", "nav_range_err_p95_2nd_half_pct", "num"),
    ("R error median |.| (m)", "nav_err_r_median_m", "num"),
    ("T error median |.| (m)", "nav_err_t_median_m", "num"),
    ("N error median |.| (m)", "nav_err_n_median_m", "num"),
    ("Within 3 sigma RTN (%)", "nav_within_3sigma_pct", "pct"),
)


def navigation_metrics(nav_path: str | Path, truth_path: str | Path) -> dict:
    """The spec's navigation metrics of a ``nav.csv`` against the truth's RTN columns.

    Rows are matched by ``time_utc``. Range error ``| |r| - |r_true| | / |r_true|`` in percent,
    median and 95th percentile over all rows with an estimate and over those in the second half
    of the sequence in time; the median |error| per RTN axis (m); the share of rows with an
    estimate whose error is within 3 sigma on all three axes (%).
    """
    from .navigate import read_nav_csv
    from .spec import NAV_TRUTH_COLUMNS

    nav = read_nav_csv(nav_path)
    truth_path = Path(truth_path)
    rows = read_csv_rows(truth_path, ("time_utc", *NAV_TRUTH_COLUMNS[:3]))
    by_time = {r["time_utc"]: r for r in rows}
    n = len(nav["time_utc"])
    tru = np.full((n, 3), np.nan)
    for k, tu in enumerate(nav["time_utc"]):
        r = by_time.get(tu)
        if r is not None:
            tru[k] = [float(r[c]) if r[c] else np.nan for c in NAV_TRUTH_COLUMNS[:3]]
    est = np.stack([nav["r_rtn_x"], nav["r_rtn_y"], nav["r_rtn_z"]], axis=1)
    sig = np.stack([nav["sigma_r_rtn_x"], nav["sigma_r_rtn_y"], nav["sigma_r_rtn_z"]], axis=1)
    t = np.array([_parse_time_or_nan(x) for x in nav["time_utc"]])
    return navigation_metrics_of(est, sig, tru, t)


def navigation_metrics_of(est: np.ndarray, sig: np.ndarray, tru: np.ndarray,
                          t: np.ndarray) -> dict:
    """:func:`navigation_metrics` of arrays: estimated ``r_rtn`` (n, 3) m, its 1-sigma (n, 3) m,
    the true ``r_rtn`` (n, 3) m (NaN rows where none) and the rows' times (n,) s."""
    n = len(t)
    ok = np.isfinite(est).all(axis=1) & np.isfinite(tru).all(axis=1)
    half = t >= (np.nanmin(t) + 0.5 * (np.nanmax(t) - np.nanmin(t))) if n else np.zeros(0, bool)
    rt = np.linalg.norm(tru, axis=1)
    rerr = np.abs(np.linalg.norm(est, axis=1) - rt) / np.where(rt > 0, rt, np.nan) * 100.0
    err = np.abs(est - tru)

    def stat(f, x):
        return float(f(x)) if x.size else math.nan

    m = {"nav_n_rows": int(n), "nav_n_estimates": int(ok.sum())}
    for tag, sel in (("", ok), ("_2nd_half", ok & half)):
        m[f"nav_range_err_median{tag}_pct"] = stat(np.median, rerr[sel])
        m[f"nav_range_err_p95{tag}_pct"] = stat(lambda x: np.percentile(x, 95), rerr[sel])
    for k, axis in enumerate("rtn"):
        m[f"nav_err_{axis}_median_m"] = stat(np.median, err[ok, k])
    within = np.all(err <= 3.0 * sig, axis=1)
    m["nav_within_3sigma_pct"] = stat(np.mean, within[ok]) * 100.0 if ok.any() else math.nan
    return m


def _parse_time_or_nan(text: str) -> float:
    from .spec import parse_utc

    try:
        return parse_utc(text)
    except ValueError:
        return math.nan


def evaluate_runs(runs: Sequence[Run]) -> Evaluation:
    """Metrics of already loaded runs (each must have truth); writes nothing."""
    errors = [compute_frame_errors(run) for run in runs]
    per = {run.name: _metrics([(run, fe)]) for run, fe in zip(runs, errors)}
    total = _metrics(list(zip(runs, errors)))
    return Evaluation(per_sequence=per, total=total, runs=list(runs), frame_errors=errors)


def _write_json(path: Path, doc: dict) -> None:
    with atomic_write(path) as fh:
        json.dump(doc, fh, indent=2, allow_nan=False)
        fh.write("\n")


def _check_json_outputs(resolved: Sequence[tuple[Path, Path]]) -> None:
    """Fail before reading anything when a metrics file could not be written."""
    from .outputs import check_writable

    for _, results in resolved:
        check_writable(results.resolve().parent / METRICS_JSON)


def _warn_stale_results(resolved: Sequence[tuple[Path, Path]]) -> None:
    """Warn when a results file is older than its sequence's truth.csv: the truth was written
    again (a new simulation) after the results were, and they score another sequence."""
    for seq, results in resolved:
        truth = seq / "truth.csv"
        try:
            stale = results.stat().st_mtime < truth.stat().st_mtime
        except OSError:
            continue  # a missing file is reported by load_run
        if stale:
            warnings.warn(f"{results} is older than {truth}: the results may be of an earlier "
                          "sequence (track it again)", stacklevel=3)


def evaluate_sequences(pairs: Sequence[tuple[str | Path, str | Path | None]],
                       write_json: bool = True) -> Evaluation:
    """Score results against truth for one or several sequences (the paper's Tab. 2).

    Args:
        pairs: ``(sequence directory, results CSV or None for SEQUENCE/results.csv)``.
        write_json: write ``metrics.json`` next to each results file, holding the runs whose
            results lie in that directory; with several runs also ``metrics_combined.json``
            (all runs and the pooled total) next to the first results file. Atomic writes.

    Returns:
        The evaluation: per-sequence and pooled metrics, the Tab. 2 table.

    Raises:
        SequenceError: missing truth, a bad file, or results not covering the telemetry frames.
    """
    if not pairs:
        raise SequenceError("no sequence given")
    resolved = [(Path(s), Path(s) / "results.csv" if r is None else Path(r)) for s, r in pairs]
    names = _unique_names(resolved)
    if write_json:
        _check_json_outputs(resolved)
    _warn_stale_results(resolved)
    runs = [load_run(s, r, name=n, require_truth=True) for (s, r), n in zip(resolved, names)]
    ev = evaluate_runs(runs)
    for run in runs:
        nav_path = run.seq_dir / "nav.csv"
        if nav_path.exists():
            ev.per_sequence[run.name].update(
                navigation_metrics(nav_path, run.seq_dir / "truth.csv"))
    if write_json:
        groups: dict[Path, list[int]] = {}
        for i, run in enumerate(runs):
            groups.setdefault(run.results_path.resolve().parent, []).append(i)
        for directory, idx in groups.items():
            sub = Evaluation(per_sequence={runs[i].name: ev.per_sequence[runs[i].name]
                                           for i in idx},
                             total=(ev.per_sequence[runs[idx[0]].name] if len(idx) == 1 else
                                    _metrics([(runs[i], ev.frame_errors[i]) for i in idx])),
                             runs=[runs[i] for i in idx])
            path = directory / METRICS_JSON
            _write_json(path, sub.to_dict())
            ev.json_paths.append(path)
        if len(runs) > 1:
            path = runs[0].results_path.resolve().parent / COMBINED_JSON
            _write_json(path, ev.to_dict())
            ev.json_paths.append(path)
    return ev
