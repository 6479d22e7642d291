"""Each failure case of the paper's method, pinned with a small simulated sequence.

The issue: run literally on realistic sequences, the paper's rule fails in known ways, and the
default robust mode must do better on every one of them. Each test renders one scenario of
``robust_scenarios.py``, tracks it with ``mode="paper"`` and ``mode="robust"``, scores both
against the truth with :func:`farnav.evaluate.evaluate_sequences` and asserts two things: the
failure in paper mode (so that the test documents it), and its absence in robust mode.

A frame is a *hit* when the target is visible and reported within 3 px of the truth, and a
*false target* when something is reported that is not a hit (evaluate's definitions). The
assertion messages print one character per frame: ``H`` hit, ``F`` false target in a frame with
the target visible, ``.`` visible but not reported, ``a`` absent and not reported, ``X`` absent
but something reported.
"""

from __future__ import annotations

import csv
import importlib.util
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

import robust_scenarios as rs  # noqa: E402

from farnav.config import PipelineConfig  # noqa: E402
from farnav.evaluate import FrameErrors, evaluate_sequences  # noqa: E402
from farnav.simulate import simulate  # noqa: E402

HAS_CORE = importlib.util.find_spec("farnav._core") is not None
pytestmark = pytest.mark.skipif(not HAS_CORE, reason="farnav._core (Rust extension) not built")

MODES = ("paper", "robust")
N_MIN = PipelineConfig.paper().track.n_min
"""The paper's N_min: frames of history before the hot-spot rule applies (10)."""
ATTITUDE_N_MIN = PipelineConfig.paper().attitude.n_min
"""The paper's n_min: fewest identified stars for an attitude update (10)."""
CONFIRM_FRAMES = PipelineConfig.robust().target.confirm_frames
"""Robust mode's frames a new target must persist before it is reported."""
TRUNCATED = 1
"""``target_flags`` bit: the target cluster touches exact-zero pixels (ROI window edge)."""
MERGED_STAR = 8
"""``target_flags`` bit: the target is merged with a catalog star."""


# --------------------------------------------------------------------------------------------
# Running a case


def _number(text: str | None) -> float:
    text = (text or "").strip()
    return float(text) if text else math.nan


@dataclass
class ModeRun:
    """One tracking run of a case's sequence, scored against the truth.

    Attributes:
        rows: the rows of results.csv, in telemetry order.
        clusters: clusters.csv rows grouped by frame path.
        metrics: evaluate's metrics of the whole sequence.
        errors: evaluate's per-frame classification and errors.
    """

    rows: list[dict[str, str]]
    clusters: dict[str, list[dict[str, str]]]
    metrics: dict
    errors: FrameErrors

    def column(self, name: str) -> np.ndarray:
        """A numeric results column as floats (NaN where empty)."""
        return np.array([_number(r.get(name)) for r in self.rows])

    @property
    def target_px(self) -> np.ndarray:
        """Reported target positions (n, 2), NaN where none was reported."""
        return np.stack([self.column("target_x"), self.column("target_y")], axis=-1)

    def timeline(self, frames: np.ndarray | None = None) -> str:
        """One character per frame (see the module doc), for assertion messages."""
        e = self.errors
        out = []
        for k in range(len(e.hit)):
            if e.hit[k]:
                c = "H"
            elif e.visible[k]:
                c = "F" if e.found[k] else "."
            else:
                c = "X" if e.found[k] else "a"
            out.append(c)
        s = "".join(out)
        if frames is not None:
            s = "".join(s[k] for k in frames)
        return s


@dataclass
class Case:
    """A rendered scenario with its truth and both tracking runs."""

    name: str
    seq_dir: Path
    truth: list[dict[str, str]]
    runs: dict[str, ModeRun] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.truth)

    def truth_column(self, name: str) -> np.ndarray:
        return np.array([_number(r.get(name)) for r in self.truth])

    @property
    def truth_px(self) -> np.ndarray:
        return np.stack([self.truth_column("target_x"), self.truth_column("target_y")], axis=-1)

    def describe(self, frames: np.ndarray | None = None) -> str:
        """Both runs' timelines and main metrics, for assertion messages."""
        lines = [f"case {self.name}" + ("" if frames is None else
                                        f", frames {frames.min()}..{frames.max()}")]
        for mode, run in self.runs.items():
            m = run.metrics
            lines.append(
                f"  {mode:6s} {run.timeline(frames)}  hit {m['hit_rate_pct']:.1f} %, "
                f"false {m['n_false_targets']}, absent-no-report {m['absent_no_report_pct']:.1f} %,"
                f" x&y<1px {m['xy_err_lt_1px_pct']:.1f} %, "
                f"attitude settled {m['attitude_err_settled_median_arcsec']:.1f} arcsec, "
                f"median stars {np.median(run.column('n_stars')):g}, "
                f"updates {int(np.nansum(run.column('attitude_updated')))}")
        return "\n".join(lines)


def _read_clusters(path: Path) -> dict[str, list[dict[str, str]]]:
    out: dict[str, list[dict[str, str]]] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            out.setdefault(row["frame"], []).append(row)
    return out


def _run_case(root: Path, name: str) -> Case:
    from farnav.track import track_sequence

    scenario = getattr(rs, f"{name}_scenario")()
    seq_dir = simulate(scenario, root / "seq", progress=False)[0]
    # The simulator's hot pixel list is truth for the test, not knowledge given to the pipeline.
    hot = seq_dir / "hotspots.csv"
    if hot.exists():
        hot.rename(seq_dir / "hotspots_truth.csv")
    with open(seq_dir / "truth.csv", newline="") as fh:
        case = Case(name=name, seq_dir=seq_dir, truth=list(csv.DictReader(fh)))
    for mode in MODES:
        results = root / f"results_{mode}.csv"
        clusters = root / f"clusters_{mode}.csv"
        track_sequence(seq_dir, results_path=results, clusters_path=clusters, mode=mode,
                       progress=False)
        ev = evaluate_sequences([(seq_dir, results)], write_json=False)
        with open(results, newline="") as fh:
            rows = list(csv.DictReader(fh))
        case.runs[mode] = ModeRun(rows=rows, clusters=_read_clusters(clusters),
                                  metrics=ev.total, errors=ev.frame_errors[0])
    return case


@pytest.fixture(scope="module")
def run_case(tmp_path_factory):
    """``run_case(name)``: the case of ``robust_scenarios.<name>_scenario``, rendered and tracked
    in both modes once per module."""
    cache: dict[str, Case] = {}

    def get(name: str) -> Case:
        if name not in cache:
            cache[name] = _run_case(tmp_path_factory.mktemp(name), name)
        return cache[name]

    return get


def _pct(mask: np.ndarray, frames: np.ndarray) -> float:
    """Percentage of ``frames`` where ``mask`` holds."""
    return 100.0 * float(np.mean(mask[frames])) if len(frames) else math.nan


# --------------------------------------------------------------------------------------------
# The cases


def test_hot_pixel_is_not_taken_as_target_before_it_is_flagged(run_case):
    """Hot pixels before they are flagged: zero displacement beats a slowly moving target in
    eq. 13 until N > N_min."""
    case = run_case("hot_pixels")
    paper, robust = case.runs["paper"], case.runs["robust"]
    early = np.arange(1, N_MIN + 1)        # frames with a predecessor, before N > N_min
    msg = case.describe()

    with open(case.seq_dir / "hotspots_truth.csv", newline="") as fh:
        hot_xy = np.array([[float(r["x"]), float(r["y"])] for r in csv.DictReader(fh)])
    d_hot = np.min(np.linalg.norm(paper.target_px[:, None, :] - hot_xy[None], axis=-1), axis=1)
    on_hot = np.isfinite(d_hot) & (d_hot <= 1.5)
    # Paper: a hot pixel is the target in (nearly) every early frame.
    assert _pct(paper.errors.false_target, early) >= 80.0, msg
    assert _pct(on_hot, early) >= 80.0, msg
    # Robust: never, and the target from confirmation on.
    assert not robust.errors.false_target.any(), msg
    assert _pct(robust.errors.hit, np.arange(CONFIRM_FRAMES - 1, N_MIN + 1)) >= 90.0, msg
    assert robust.metrics["hit_rate_pct"] >= 90.0, msg


def test_target_pointing_target_is_not_flagged_as_hot_spot(run_case):
    """Target pointing: the target is nearly as static as a hot pixel, and the velocity rule
    flags it after N_min frames."""
    case = run_case("target_pointing")
    paper, robust = case.runs["paper"], case.runs["robust"]
    late = np.arange(N_MIN + 2, case.n_frames)    # N > N_min holds for a track from frame 0
    msg = case.describe()

    tpx = case.truth_px
    flagged = np.zeros(case.n_frames, bool)
    for k, t in enumerate(case.truth):
        for c in paper.clusters.get(t["frame"], []):
            if (c["class"] == "hotspot"
                    and math.hypot(float(c["x"]) - tpx[k, 0], float(c["y"]) - tpx[k, 1]) < 2.0):
                flagged[k] = True
    # Paper: the target's own cluster is marked as a hot spot and the hit rate collapses.
    assert _pct(flagged, late) >= 80.0, msg
    assert _pct(paper.errors.hit, late) <= 10.0, msg
    # Robust: the target is kept.
    confirmed = np.arange(CONFIRM_FRAMES - 1, case.n_frames)
    assert _pct(robust.errors.hit, confirmed) >= 95.0, msg
    assert not robust.errors.false_target.any(), msg


def test_missing_target_during_eclipse_is_not_replaced(run_case):
    """A missing target (eclipse): the paper's rule still picks something."""
    case = run_case("eclipse")
    paper, robust = case.runs["paper"], case.runs["robust"]
    a, b = rs.ECLIPSE_FRAMES
    msg = case.describe()
    absent = ~robust.errors.visible
    assert np.array_equal(np.flatnonzero(absent), np.arange(a, b + 1)), msg

    # Paper: something is reported in most eclipsed frames.
    assert paper.metrics["absent_no_report_pct"] <= 50.0, msg
    # Robust: nothing is reported while the target is absent, and it is found again after.
    assert robust.metrics["absent_no_report_pct"] >= 99.0, msg
    assert not robust.errors.false_target.any(), msg
    after = np.arange(b + 1 + CONFIRM_FRAMES, case.n_frames)
    assert _pct(robust.errors.hit, after) >= 95.0, msg


def test_intruder_is_not_taken_as_target(run_case):
    """Intruders: another uncatalogued object crossing the field is picked by eq. 13."""
    case = run_case("intruder")
    paper, robust = case.runs["paper"], case.runs["robust"]
    ipx = np.stack([case.truth_column("intruder_x"), case.truth_column("intruder_y")], axis=-1)
    present = np.flatnonzero(np.isfinite(ipx).all(axis=1) & robust.errors.visible)
    assert len(present) >= 20
    msg = case.describe()

    on_intruder = np.linalg.norm(paper.target_px - ipx, axis=1) <= 3.0
    # Paper: the intruder is reported as the target in most frames where it is present.
    assert _pct(paper.errors.false_target, present) >= 50.0, msg
    assert _pct(on_intruder, present) >= 50.0, msg
    # Robust: at most 1 % false targets, and the target is kept while the intruder crosses.
    assert robust.metrics["false_target_of_reported_pct"] <= 1.0, msg
    assert _pct(robust.errors.hit, present) >= 95.0, msg


def test_star_target_merge_reports_the_target(run_case):
    """Star-target merge: the merged cluster is marked as a star, and another cluster (or none)
    is chosen."""
    case = run_case("merge")
    paper, robust = case.runs["paper"], case.runs["robust"]
    mid = case.n_frames // 2
    merged = np.arange(mid - 1, mid + 2)
    msg = case.describe() + "\n" + case.describe(np.arange(mid - 4, mid + 5))
    # The conjunction is set up at the middle frame: a catalog star within 3 px of the target.
    assert case.truth[mid]["star_near_target_hip"] not in ("", "0"), msg

    # Paper: the target is lost while merged with the star.
    assert _pct(paper.errors.hit, merged) == 0.0, msg
    # Robust: no other cluster is chosen...
    assert not robust.errors.false_target[merged].any(), msg
    assert robust.metrics["n_false_targets"] <= 1, msg
    # ...and the target is reported through the merge, flagged as merged with a star.
    assert _pct(robust.errors.hit, merged) >= 66.0, msg
    flags = robust.column("target_flags")
    assert robust.errors.hit[mid] and int(flags[mid]) & MERGED_STAR, msg


def test_roi_truncation_does_not_bias_the_y_centroid(run_case):
    """ROI products: windows that keep only their top rows cut the target's bottom, which
    biases the y centroid."""
    case = run_case("roi")
    paper, robust = case.runs["paper"], case.runs["robust"]
    dy = robust.target_px[:, 1] - case.truth_px[:, 1]
    msg = (case.describe() + "\n  robust y - true y (px): "
           + " ".join(f"{v:+.2f}" for v in dy[np.isfinite(dy)]))

    # Paper: the y error of the hits is above a pixel.
    assert paper.metrics["y_err_lt_1px_pct"] <= 20.0, msg
    # Robust: the target is found, recognised as truncated, and its y centred within a pixel.
    assert robust.metrics["hit_rate_pct"] >= 90.0, msg
    assert not robust.errors.false_target.any(), msg
    flags = robust.column("target_flags")
    reported = np.flatnonzero(robust.errors.found)
    assert _pct((np.nan_to_num(flags).astype(int) & TRUNCATED) > 0, reported) >= 90.0, msg
    assert robust.metrics["x_err_lt_1px_pct"] >= 95.0, msg
    assert robust.metrics["y_err_lt_1px_pct"] >= 90.0, msg


def test_uneven_background_keeps_the_stars(run_case):
    """Uneven background (vignetting, stray light, gradient): one global threshold misses the
    stars, so the attitude is not refined and the mount error stays in every line of sight."""
    case = run_case("uneven_background")
    paper, robust = case.runs["paper"], case.runs["robust"]
    msg = case.describe()
    stars_p = np.median(paper.column("n_stars"))
    stars_r = np.median(robust.column("n_stars"))

    # Paper: few stars are found, fewer than n_min, the attitude is never refined and the
    # 0.05 deg (2 px) mount error remains.
    assert stars_p * 3 <= stars_r, msg
    assert np.nansum(paper.column("attitude_updated")) == 0, msg
    assert paper.metrics["xy_err_lt_1px_pct"] <= 10.0, msg
    # Robust: the local background keeps the stars, and with them the attitude.
    assert np.nanmean(robust.column("attitude_updated")) >= 0.9, msg
    assert robust.metrics["hit_rate_pct"] >= 90.0, msg
    assert robust.metrics["xy_err_lt_1px_pct"] >= 90.0, msg
    assert robust.metrics["attitude_err_settled_median_arcsec"] < 60.0, msg


def test_few_stars_still_refine_the_attitude(run_case):
    """Few stars: at close range only a few bright stars are visible, with n_min = 10 the
    attitude is never refined, and a 0.5 deg mount error stays in every line of sight."""
    case = run_case("few_stars")
    paper, robust = case.runs["paper"], case.runs["robust"]
    msg = case.describe()
    # Fewer than n_min stars above 5 sigma in every frame: even a perfect star identification
    # could not give the paper's attitude update its 10 stars.
    assert case.truth_column("n_stars_visible").max() < ATTITUDE_N_MIN, msg

    mount_arcsec = rs.FEW_STARS_MOUNT_ERROR_DEG * 3600.0
    # Paper: never updated, the whole mount error in the attitude, no line of sight within 1 px.
    assert np.nansum(paper.column("attitude_updated")) == 0, msg
    assert paper.metrics["attitude_err_median_arcsec"] >= 0.8 * mount_arcsec, msg
    assert paper.metrics["xy_err_lt_1px_pct"] <= 5.0, msg
    # Robust: the few stars refine the attitude.
    assert robust.metrics["hit_rate_pct"] >= 90.0, msg
    assert robust.metrics["attitude_err_settled_median_arcsec"] < 60.0, msg
    assert robust.metrics["xy_err_lt_1px_pct"] >= 95.0, msg


def test_initial_acquisition_with_a_1_deg_mount_error(run_case):
    """Initial acquisition: a 1 deg (~40 px) mount error defeats nearest-neighbour star
    matching, so the attitude is never refined."""
    case = run_case("acquisition")
    paper, robust = case.runs["paper"], case.runs["robust"]
    msg = case.describe()
    settled = np.arange(10, case.n_frames)

    # Paper: almost no stars identified (chance matches only), the attitude stays ~1 deg off.
    assert np.median(paper.column("n_stars")) <= 0.1 * np.median(robust.column("n_stars")), msg
    assert np.median(paper.errors.attitude_err_arcsec) >= 0.8 * 3600.0, msg
    # Robust: converged within 10 frames and stays there.
    assert np.all(robust.errors.attitude_err_arcsec[settled] < 60.0), msg
    assert robust.metrics["mount_filter_err_final_arcsec"] < 60.0, msg
    assert robust.metrics["xy_err_lt_1px_pct"] >= 95.0, msg
