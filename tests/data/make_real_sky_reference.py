"""Reference attitudes of the shared real night-sky frames from an independent solver.

Run with an interpreter that has ``cedar-solve`` (which pins numpy < 2 and Pillow < 9, so not
farnav's environment)::

    /path/to/cedar/venv/bin/python tests/data/make_real_sky_reference.py \
        ../shared/data/real-sky tests/data/real_sky_reference.json

For each frame, cedar-solve's own centroid extraction and its bundled database (not farnav's
detector or catalog) solve the image; the reference ``q_cam_from_j2000`` is then the least-squares
rotation (scipy ``align_vectors``) taking the matched stars' catalog directions (from cedar-solve's
star table, J2000 at its proper-motion epoch) to the matched centroids' directions through the
pinhole model of the frame's ``camera.toml`` (cedar-solve's centroids, whose first pixel centre
is at 0.5, moved to the spec's convention, centre at 0). It is the apparent attitude (no aberration removed).
"""

import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import tetra3
from PIL import Image
from scipy.spatial.transform import Rotation


def camera_dirs(cam: dict, yx: np.ndarray) -> np.ndarray:
    f_px = cam["focal_length_mm"] * 1e3 / np.asarray(cam["pixel_size_um"], dtype=float)
    cx, cy = cam["principal_point"]
    d = np.column_stack([(yx[:, 1] - cx) / f_px[0], (yx[:, 0] - cy) / f_px[1], np.ones(len(yx))])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def main(root: str, out: str) -> None:
    t3 = tetra3.Tetra3()  # the bundled default database
    ids = np.asarray(t3.star_catalog_IDs)
    table = np.asarray(t3.star_table)
    refs = {}
    for seq in sorted(p for p in Path(root).iterdir() if (p / "camera.toml").is_file()):
        cam = tomllib.loads((seq / "camera.toml").read_text())["camera"]
        img = np.asarray(Image.open(seq / "frames" / "000000.tiff"))
        cents = tetra3.get_centroids_from_image(img.astype(np.float32))
        fov = math.degrees(2 * math.atan(cam["width"] * cam["pixel_size_um"][0] * 1e-3
                                         / (2 * cam["focal_length_mm"])))
        r = t3.solve_from_centroids(cents, (cam["height"], cam["width"]), fov_estimate=fov,
                                    return_matches=True)
        if r.get("RA") is None:
            raise SystemExit(f"{seq.name}: cedar-solve found no solution ({r['status']})")
        # cedar-solve puts the first pixel's centre at 0.5, farnav (and the spec) at 0.
        yx = np.asarray(r["matched_centroids"], dtype=float) - 0.5
        hip = np.asarray(r["matched_catID"]).ravel().astype(int)
        rows = np.array([np.flatnonzero(ids == h)[0] for h in hip])
        ra, dec = table[rows, 0].astype(float), table[rows, 1].astype(float)
        los = np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
        rot, _ = Rotation.align_vectors(camera_dirs(cam, yx), los)
        resid = np.degrees(np.arccos(np.clip(np.sum(rot.apply(los) * camera_dirs(cam, yx), 1),
                                             -1, 1))) * 3600
        refs[seq.name] = {
            "q_cam_from_j2000": rot.as_quat().tolist(),
            "n_matches": int(len(hip)),
            "rms_arcsec": float(np.sqrt(np.mean(resid ** 2))),
            "cedar_ra_deg": float(r["RA"]), "cedar_dec_deg": float(r["Dec"]),
            "cedar_roll_deg": float(r["Roll"]), "cedar_fov_deg": float(r["FOV"]),
            "hip": hip.tolist(),
        }
        print(seq.name, refs[seq.name]["n_matches"], "matches, rms",
              round(refs[seq.name]["rms_arcsec"], 1), "arcsec")
    meta = {"solver": f"cedar-solve {getattr(tetra3, '__version__', '')}".strip(),
            "database": "cedar-solve bundled default_database",
            "attitude": "apparent q_cam_from_j2000 (x, y, z, w), align_vectors of the matches "
                        "through camera.toml's pinhole model"}
    Path(out).write_text(json.dumps({"meta": meta, "frames": refs}, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
