"""Relative navigation inside a campaign task: the filter of ``farnav navigate`` over one mode's
lines of sight, scored against the simulator's relative-state truth.

The navigation inputs are those ``farnav simulate`` would write for the run (``orbit.csv`` with
its GNSS noise, ``maneuvers.csv``, ``target_prior.toml``), written into a temporary directory of
the worker and read back by the readers ``farnav navigate`` uses, so that a campaign navigates
exactly what the CLI would on the written sequence.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

NAV_FRAME_COLUMNS = (
    "nav_status", "nav_measurement_used", "nav_range_m", "nav_sigma_range_m",
    "nav_range_err_pct", "nav_r_err_m", "nav_t_err_m", "nav_n_err_m",
    "nav_sigma_r_m", "nav_sigma_t_m", "nav_sigma_n_m", "nav_within_3sigma",
)
"""Per-frame navigation columns of ``frames.parquet`` (when the campaign navigates).

``nav_range_err_pct`` is ``(|r| - |r_true|) / |r_true|`` in percent, signed; ``nav_*_err_m``
the estimate minus the truth per RTN axis (spec: target relative to the chaser, in the
chaser's RTN frame); ``nav_within_3sigma`` whether every axis lies within 3 sigma (False where
there is no estimate)."""


def navigation_inputs(sim: Any) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, np.ndarray],
                                         Any]:
    """The chaser orbit ``(t, r, v)``, the commanded maneuvers ``(t, dv_rtn)`` and the target
    prior (or None) of the sequence ``sim`` simulates, as ``farnav navigate`` reads them from
    its files."""
    from ..navigate import orbit_states_from, read_maneuvers, read_prior
    from ..simulate.engine import MANEUVER_COLUMNS, _write_csv
    from ..simulate.formation import write_navigation_inputs

    with tempfile.TemporaryDirectory(prefix="farnav-nav-") as td:
        d = Path(td)
        write_navigation_inputs(sim, d, _write_csv)
        _write_csv(d / "maneuvers.csv", MANEUVER_COLUMNS, sim.maneuver_rows())
        return (orbit_states_from(d), read_maneuvers(d / "maneuvers.csv"),
                read_prior(d / "target_prior.toml"))


def navigate_run(t_j2000_s: np.ndarray, los_j2000: np.ndarray, sim: Any,
                 inputs: tuple | None = None, config: Any = None) -> tuple[dict, dict]:
    """Navigate one mode's lines of sight and score them.

    Args:
        t_j2000_s: (n,) frame times, TT s since J2000.
        los_j2000: (n, 3) the target's line of sight per frame, NaN where none was reported.
        sim: the run's :class:`~farnav.simulate.engine.SequenceSimulator` (truth and inputs).
        inputs: :func:`navigation_inputs` of ``sim``, when already made (shared by the modes).
        config: a :class:`~farnav.navigate.NavConfig` (default: the defaults).

    Returns:
        ``(columns, metrics)``: :data:`NAV_FRAME_COLUMNS` arrays (n,), and the spec's navigation
        metrics (``evaluate.navigation_metrics_of``: ``nav_range_err_median_2nd_half_pct``,
        ``nav_within_3sigma_pct`` ...).
    """
    from ..evaluate import navigation_metrics_of
    from ..navigate import NavConfig, run_navigation

    orbit, maneuvers, prior = inputs if inputs is not None else navigation_inputs(sim)
    res = run_navigation(np.asarray(t_j2000_s, float), np.asarray(los_j2000, float), orbit,
                         maneuvers, prior, config or NavConfig())
    truth = np.asarray(sim.geom.rel_rtn, float)
    err = res.r_rtn - truth
    rt = np.linalg.norm(truth, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rerr = (np.linalg.norm(res.r_rtn, axis=1) - rt) / rt * 100.0
        within = np.all(np.abs(err) <= 3.0 * res.sigma_r_rtn, axis=1)
    cols = {
        "nav_status": list(res.status),
        "nav_measurement_used": np.asarray(res.measurement_used, bool),
        "nav_range_m": res.range_m, "nav_sigma_range_m": res.sigma_range_m,
        "nav_range_err_pct": rerr,
        "nav_r_err_m": err[:, 0], "nav_t_err_m": err[:, 1], "nav_n_err_m": err[:, 2],
        "nav_sigma_r_m": res.sigma_r_rtn[:, 0], "nav_sigma_t_m": res.sigma_r_rtn[:, 1],
        "nav_sigma_n_m": res.sigma_r_rtn[:, 2],
        "nav_within_3sigma": within & np.isfinite(err).all(axis=1),
    }
    metrics = navigation_metrics_of(res.r_rtn, res.sigma_r_rtn, truth, np.asarray(t_j2000_s))
    return cols, metrics


def empty_columns(n: int) -> dict:
    """:data:`NAV_FRAME_COLUMNS` of a run that did not navigate (so that tables concatenate)."""
    nan = np.full(n, math.nan)
    cols: dict = {c: nan.copy() for c in NAV_FRAME_COLUMNS}
    cols["nav_status"] = ["not_run"] * n
    cols["nav_measurement_used"] = np.zeros(n, bool)
    cols["nav_within_3sigma"] = np.zeros(n, bool)
    return cols
