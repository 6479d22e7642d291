"""Hand-built tiny sequences for the evaluate and report tests (not a pytest conftest).

Every file is written here from first principles with the spec's column names, so the tests do
not depend on farnav's simulator or tracker.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from farnav.camera import Camera
from farnav.frames import write_frame
from farnav.spec import format_utc, parse_utc, write_camera_toml

T0 = "2012-04-25T12:18:54.000Z"
ARCSEC = np.pi / 180.0 / 3600.0

# No distortion, so a pixel offset at the principal point is exactly atan(offset / f).
SMALL_CAMERA = Camera(width=96, height=72, principal_point=(48.0, 36.0), focal_length_mm=20.187,
                      pixel_size_um=(8.6, 8.3), radial=(0.0, 0.0, 0.0), tangential=(0.0, 0.0),
                      saturation=4095.0)

TRUE_MOUNT_ROTVEC = np.radians([0.3, -0.2, 0.5])


def write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    """Write a CSV with a header; floats as repr, None as an empty cell."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            w.writerow(["" if v is None or (isinstance(v, float) and np.isnan(v)) else
                        (repr(float(v)) if isinstance(v, (float, np.floating)) else v)
                        for v in r])


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def _q(prefix: str) -> list[str]:
    return [f"{prefix}_{a}" for a in "xyzw"]


def make_sequence(root: Path, n: int = 20, *, camera: Camera = SMALL_CAMERA,
                  offsets_px: np.ndarray | None = None, visible: np.ndarray | None = None,
                  found: np.ndarray | None = None, att_err_rotvec=None,
                  truth: bool = True, truth_extras: bool = True, results_extras: bool = True,
                  n_stars_visible: np.ndarray | None = None, frames: bool = False,
                  clusters: bool = False, dt_s: float = 2.0, seed: int = 0) -> Path:
    """Write a consistent sequence directory with results and return its path.

    Args:
        root: directory to create.
        n: number of frames.
        camera: camera model written to camera.toml.
        offsets_px: (n, 2) reported minus true target position, pixels (default 0).
        visible: (n,) truth target_visible (default all).
        found: (n,) results target_found (default = visible).
        att_err_rotvec: rotation vector (3,) or (n, 3), rad: reported = R(err) * true attitude.
        truth: write truth.csv.
        truth_extras / results_extras: write the farnav extra columns of docs/design.md.
        n_stars_visible: (n,) truth column (default 12).
        frames: write 16-bit PNG frames with stars, the target and a hot pixel.
        clusters: write clusters.csv next to results.csv.
        dt_s: frame spacing, seconds.
        seed: random seed of the body attitude wander and frame noise.
    """
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    mount = Rotation.from_rotvec(TRUE_MOUNT_ROTVEC)
    write_camera_toml(root / "camera.toml", camera, Rotation.identity().as_quat())
    k = np.arange(n)
    # A slowly turning body attitude, so the LOS and attitudes differ from frame to frame.
    body = Rotation.from_rotvec(np.radians(30.0) * np.array([1.0, 0.5, -0.3])
                                + np.outer(k, np.radians([0.01, 0.02, -0.015])))
    cam_true = mount * body
    visible = np.ones(n, bool) if visible is None else np.asarray(visible, bool)
    found = visible.copy() if found is None else np.asarray(found, bool)
    offsets = np.zeros((n, 2)) if offsets_px is None else np.asarray(offsets_px, float)
    if att_err_rotvec is None:
        att_err_rotvec = np.zeros(3)
    err = Rotation.from_rotvec(np.broadcast_to(np.asarray(att_err_rotvec, float), (n, 3)).copy())
    cam_rep = err * cam_true
    cx, cy = camera.principal_point
    true_px = np.stack([cx + 6.0 * np.sin(0.3 * k), cy + 4.0 * np.cos(0.3 * k)], axis=-1)
    rep_px = true_px + offsets
    los_true = cam_true.inv().apply(camera.unproject(true_px))
    los_rep = cam_rep.inv().apply(camera.unproject(rep_px))
    t0 = parse_utc(T0)
    times = [format_utc(t0 + dt_s * i) for i in k]
    names = [f"frames/{i:05d}.png" for i in k]
    nsv = np.full(n, 12) if n_stars_visible is None else np.asarray(n_stars_visible)

    tel_header = ["frame", "time_utc", *_q("q_body_from_j2000"), "v_j2000_x", "v_j2000_y",
                  "v_j2000_z"]
    qb = body.as_quat()
    write_csv(root / "telemetry.csv", tel_header,
              [[names[i], times[i], *qb[i], 7000.0, -1200.0, 300.0] for i in k])

    if truth:
        hdr = ["frame", "time_utc", "target_visible", "target_x", "target_y", "los_x", "los_y",
               "los_z", *_q("q_cam_from_j2000"), "range_m"]
        if truth_extras:
            hdr += [*_q("q_cam_from_body"), "n_stars_visible", "eclipse", "target_radius_px",
                    *_q("q_aberration_true")]
        qt, qm = cam_true.as_quat(), mount.as_quat()
        abr_true = Rotation.from_rotvec(np.stack(
            [np.zeros(n), np.radians(0.004) * np.sin(0.2 * k), np.zeros(n)], -1)).as_quat()
        rows = []
        for i in k:
            r = [names[i], times[i], int(visible[i]), *true_px[i], *los_true[i], *qt[i],
                 20000.0 - 10 * i]
            if truth_extras:
                r += [*qm, int(nsv[i]), int(not visible[i]), 1.2, *abr_true[i]]
            rows.append(r)
        write_csv(root / "truth.csv", hdr, rows)

    hdr = ["frame", "time_utc", "target_found", "target_x", "target_y", "los_j2000_x",
           "los_j2000_y", "los_j2000_z", *_q("q_cam_from_j2000"), "n_clusters", "n_stars",
           "n_hotspots"]
    if results_extras:
        hdr += [*_q("q_cam_from_body"), *_q("q_aberration"), "attitude_updated",
                "target_confidence", "target_flags", "status"]
    qr = cam_rep.as_quat()
    mount_est = (cam_rep * body.inv()).as_quat()
    abr = Rotation.from_rotvec(np.stack(
        [np.zeros(n), np.radians(0.0045) * np.sin(0.2 * k), np.zeros(n)], -1)).as_quat()
    n_stars = rng.integers(4, 15, size=n)
    rows = []
    for i in k:
        tgt = [*rep_px[i], *los_rep[i]] if found[i] else [None] * 5
        r = [names[i], times[i], int(found[i]), *tgt, *qr[i], int(n_stars[i]) + 2,
             int(n_stars[i]), 1]
        if results_extras:
            r += [*mount_est[i], *abr[i], 1, 0.9 if found[i] else None,
                  0 if found[i] else None, "ok" if found[i] else "no_target"]
        rows.append(r)
    write_csv(root / "results.csv", hdr, rows)

    if frames or clusters:
        star_px = rng.uniform([8, 8], [camera.width - 8, camera.height - 8], size=(5, 2))
        hot_px = np.array([10.0, 60.0])
    if frames:
        yy, xx = np.mgrid[0:camera.height, 0:camera.width]
        for i in k:
            img = 200.0 + rng.normal(0.0, 8.0, size=xx.shape)
            drift = np.array([0.3 * i, -0.2 * i])
            for j, (sx, sy) in enumerate(star_px + drift):
                img += (800 + 300 * j) * np.exp(-((xx - sx) ** 2 + (yy - sy) ** 2) / 2.0)
            if visible[i]:
                tx, ty = true_px[i]
                img += 1500.0 * np.exp(-((xx - tx) ** 2 + (yy - ty) ** 2) / 3.0)
            img[int(hot_px[1]), int(hot_px[0])] = 4000
            write_frame(root / names[i], np.clip(img, 0, 4095).astype(np.uint16))
    if clusters:
        crow = []
        for i in k:
            drift = np.array([0.3 * i, -0.2 * i])
            m = 2 + (i % 4)  # frames differ in their number of clusters
            for j, (sx, sy) in enumerate((star_px + drift)[:m]):
                crow.append([names[i], sx, sy, 2.0, 9, 1200, "star", 1000 + j, j + 1, 0])
            crow.append([names[i], *hot_px, 0.5, 1, 4000, "hotspot", 0, 90, 0])
            if found[i]:
                crow.append([names[i], *rep_px[i], 3.0, 16, 1700, "target", 0, 99, 0])
            crow.append([names[i], 70.0, 20.0, 1.0, 3, 400, "unknown", 0, 0, 0])
        write_csv(root / "clusters.csv",
                  ["frame", "x", "y", "weighted_size", "n_pixels", "peak", "class", "hip",
                   "track_id", "flags"], crow)
    return root


def add_unknown_columns(path: Path) -> None:
    """Rewrite a CSV with unknown columns first, in the middle and last."""
    header, rows = read_csv(path)
    mid = len(header) // 2
    new_header = ["zz_first"] + header[:mid] + ["mystery_col"] + header[mid:] + ["last_extra"]
    new_rows = [["abc"] + r[:mid] + ["1e9"] + r[mid:] + [""] for r in rows]
    write_csv(path, new_header, new_rows)
