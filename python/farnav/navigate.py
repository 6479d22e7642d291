"""``farnav navigate``: the target's relative orbit from the lines of sight, causally.

Inputs (spec section "Navigation (version 2)"): a results file (any, with the required columns),
the chaser's orbit (``orbit.csv``, or ``orbit.oem`` in its place),
``maneuvers.csv`` (optional, commanded impulses) and ``target_prior.toml`` (optional). Output:
``nav.csv``, one row per results row, the estimate from the rows up to and including it.

The chaser's GNSS states are smoothed before they define the RTN frame: over windows of
``orbit_window_s``, a J2 orbit is propagated from the state nearest the window's centre and a
low-order polynomial fitted to the residuals of all positions and velocities in the window
(so that metres of GNSS noise do not become arcseconds of line-of-sight geometry). The filter
itself is ``farnav._core.NavFilter`` (crate ``farnav-nav``).

Row statuses: those of the filter (``ok``, ``initialising``, ``reset``), ``no_measurements``
(the results file has no line of sight at all) and ``no_orbit`` (the row lies outside the orbit
data: no chaser state to navigate with).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from . import spec
from .errors import ConfigError, SequenceError

MU_EARTH = 3.986004418e14
R_EARTH = 6378137.0
J2_EARTH = 1.08262668e-3


@dataclass(frozen=True, kw_only=True)
class NavConfig:
    """Navigation configuration, ``[navigation]`` of ``NAV.toml``; the filter's fields are those
    of the Rust ``farnav_nav::NavConfig`` with the same names, units and defaults.

    Attributes:
        semi_major_axis_m: mean semi-major axis of the chaser, m; 0 takes the mean osculating
            one of the orbit data. Default 0.
        sigma_los_arcsec: 1-sigma of each line-of-sight angle, arcsec. Default 20.
        gate_chi2: innovation gate, chi-square with 2 dof. Default 16.
        process_noise_m2_s: process noise per ROE (da, dlambda, dex, dey, dix, diy), m^2/s.
        scale_noise_per_s: relative variance per second added along the state (a random walk
            of the range scale the angles cannot see), 1/s. Default 4.6e-9 (2 %/sqrt(day)).
        batch_until_accepted: stop re-running the batch once accepted (the EKF goes on alone);
            false keeps re-anchoring the filter on the batch. Default false.
        maneuver_error_frac: 1-sigma execution error per axis, fraction of |dv|. Default 0.05.
        maneuver_error_floor_mps: added 1-sigma execution error per axis, m/s. Default 0.0005.
        update_iterations: iterations of the iterated EKF update. Default 3.
        max_consecutive_rejections: rejections in a row before the covariance is inflated.
        rejection_inflation: that inflation factor (covariance). Default 25.
        lockout_rejections: rejections in a row after which the re-anchoring batch is rerun at
            once (a filter that took wrong lines of sight, e.g. paper mode's before its mount
            is calibrated, rejects the good ones after them; row status ``reset``); 0 waits
            for the batch's interval. Default 5.
        iod_capacity: lines of sight the start-up batch can hold. Default 8000.
        iod_max_maneuvers: maneuvers the start-up batch can hold. Default 64.
        iod_min_span_s: shortest span of the start-up batch, s. Default 5900.
        iod_min_measurements: fewest lines of sight of the start-up batch. Default 60.
        iod_interval_s: time between batch attempts without a prior, s. Default 1800.
        iod_prior_interval_s: time between batch runs after a prior, s. Default 600.
        iod_max_rel_sigma_range: batch accepted below this 1-sigma range / range. Default 0.05.
        iod_max_chi2_dof: ... and below this chi-square per degree of freedom. Default 4.
        iod_covariance_inflation: factor on the batch covariance. Default 4.
        iod_max_iterations: Gauss-Newton iterations per start. Default 15.
        iod_outlier_sigma: batch residual cut, sigma. Default 5.
        orbit_window_s: span of one orbit-smoothing window, s. Default 1800.
        orbit_degree: degree of the residual polynomial of a window. Default 4.
        orbit_sigma_r_m: GNSS position noise assumed by the smoothing's weights, m. Default 3.
        orbit_sigma_v_mps: GNSS velocity noise assumed by the smoothing's weights, m/s.
            Default 0.03.
        orbit_margin_s: rows up to this far outside the orbit data are still navigated
            (the smoothing extrapolates), s. Default 60.
    """

    semi_major_axis_m: float = 0.0
    sigma_los_arcsec: float = 20.0
    gate_chi2: float = 16.0
    process_noise_m2_s: tuple[float, ...] = (2e-6, 2e-4, 2e-5, 2e-5, 2e-5, 2e-5)
    scale_noise_per_s: float = 4.6e-9
    batch_until_accepted: bool = False
    maneuver_error_frac: float = 0.05
    maneuver_error_floor_mps: float = 0.0005
    update_iterations: int = 3
    max_consecutive_rejections: int = 40
    rejection_inflation: float = 25.0
    lockout_rejections: int = 5
    iod_capacity: int = 8000
    iod_max_maneuvers: int = 64
    iod_min_span_s: float = 5900.0
    iod_min_measurements: int = 60
    iod_interval_s: float = 1800.0
    iod_prior_interval_s: float = 600.0
    iod_max_rel_sigma_range: float = 0.05
    iod_max_chi2_dof: float = 4.0
    iod_covariance_inflation: float = 4.0
    iod_max_iterations: int = 15
    iod_outlier_sigma: float = 5.0
    orbit_window_s: float = 1800.0
    orbit_degree: int = 4
    orbit_sigma_r_m: float = 3.0
    orbit_sigma_v_mps: float = 0.03
    orbit_margin_s: float = 60.0

    _PYTHON_ONLY = ("semi_major_axis_m", "orbit_window_s", "orbit_degree", "orbit_sigma_r_m",
                    "orbit_sigma_v_mps", "orbit_margin_s")

    def filter_dict(self, semi_major_axis_m: float) -> dict:
        """The Rust filter's configuration dict."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
             if f.name not in self._PYTHON_ONLY}
        d["process_noise_m2_s"] = [float(q) for q in self.process_noise_m2_s]
        d["semi_major_axis_m"] = float(semi_major_axis_m)
        return d

    @classmethod
    def load(cls, path: str | Path) -> NavConfig:
        """Read ``[navigation]`` of a TOML file; unknown keys and bad values name the key."""
        path = Path(path)
        doc = spec.read_toml(path, "navigation config")
        table = doc.get("navigation", {})
        if not isinstance(table, dict):
            raise ConfigError("[navigation] must be a table", path=path, field="navigation")
        return cls.from_dict(table, path=path)

    @classmethod
    def from_dict(cls, table: dict, path: Path | None = None) -> NavConfig:
        """Build from a dict of field values, checking names, types and the filter's ranges."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        values = {}
        for key, value in table.items():
            if key not in fields or key.startswith("_"):
                raise ConfigError("unknown key", path=path, field=f"navigation.{key}")
            default = fields[key].default
            try:
                if isinstance(default, tuple):
                    value = tuple(float(v) for v in value)
                    if len(value) != 6:
                        raise ValueError
                elif isinstance(default, bool):
                    if not isinstance(value, bool):
                        raise ValueError
                elif isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError
                elif isinstance(default, int) and not isinstance(default, bool):
                    if int(value) != value:
                        raise ValueError
                    value = int(value)
                else:
                    value = float(value)
            except (TypeError, ValueError):
                raise ConfigError(f"bad value {value!r}", path=path,
                                  field=f"navigation.{key}") from None
            values[key] = value
        cfg = cls(**values)
        if not (cfg.orbit_window_s > 0 and 1 <= cfg.orbit_degree <= 8
                and cfg.orbit_sigma_r_m > 0 and cfg.orbit_sigma_v_mps > 0
                and cfg.orbit_margin_s >= 0 and cfg.semi_major_axis_m >= 0):
            raise ConfigError("orbit smoothing values out of range", path=path,
                              field="navigation.orbit_window_s")
        from . import _core

        try:
            _core.NavFilter(cfg.filter_dict(cfg.semi_major_axis_m or 7.0e6))
        except ConfigError as exc:
            raise ConfigError(str(exc), path=path,
                              field=f"navigation.{getattr(exc, 'field', None)}") from None
        return cfg


# --------------------------------------------------------------------------------------------
# Readers


def _number(text: str, path: Path, row: int, field: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise SequenceError(f"'{text}' is not a number", path=path, row=row, field=field) from None
    if not math.isfinite(v):
        raise SequenceError(f"'{text}' is not finite", path=path, row=row, field=field)
    return v


def _time(text: str, path: Path, row: int) -> float:
    try:
        return spec.parse_utc(text)
    except (ValueError, TypeError) as exc:
        raise SequenceError(str(exc), path=path, row=row, field="time_utc") from None


def read_orbit_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``orbit.csv``: times (TT s since J2000), positions (m) and velocities (m/s), J2000.

    Raises:
        SequenceError: missing file or column, a bad number or time, times not increasing,
            a state that is not an Earth orbit (naming the row and field).
    """
    path = Path(path)
    rows = spec.read_csv_rows(path, spec.ORBIT_COLUMNS)
    if len(rows) < 2:
        raise SequenceError("needs at least two states", path=path)
    try:
        t = spec.parse_utc_many([r["time_utc"] for r in rows])
    except (ValueError, TypeError):
        for i, row in enumerate(rows, start=1):
            _time(row["time_utc"], path, i)
        raise
    try:
        y = np.array([[float(r[c]) for c in spec.ORBIT_COLUMNS[1:]] for r in rows])
        bad = not np.all(np.isfinite(y))
    except (TypeError, ValueError):
        bad = True
    if bad:
        for i, row in enumerate(rows, start=1):
            for col in spec.ORBIT_COLUMNS[1:]:
                _number(row[col], path, i, col)
    steps = np.flatnonzero(~(np.diff(t) > 0))
    if steps.size:
        raise SequenceError("times must increase", path=path, row=int(steps[0]) + 2,
                            field="time_utc")
    rn = np.linalg.norm(y[:, :3], axis=1)
    off = np.flatnonzero(~((rn > 0.9 * R_EARTH) & (rn < 1e9)))
    if off.size:
        i = int(off[0])
        raise SequenceError(f"|r| = {rn[i]:.0f} m is not an Earth orbit", path=path, row=i + 1,
                            field="r_j2000_x")
    return t, y[:, :3].copy(), y[:, 3:].copy()


def orbit_states_from(seq_dir: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The chaser's orbit of a sequence: ``orbit.csv``, or ``orbit.oem`` standing in for it when
    there is no ``orbit.csv`` (the spec). Returns (t_j2000_s (n,), r_m (n, 3), v_mps (n, 3))."""
    seq_dir = Path(seq_dir)
    oem = seq_dir / "orbit.oem"
    if oem.exists() and not (seq_dir / "orbit.csv").exists():
        from .ccsds import read_oem

        e = read_oem(oem)
        return (np.asarray(e.t_j2000_s, float), np.asarray(e.r_m, float),
                np.asarray(e.v_mps, float))
    return read_orbit_csv(seq_dir / "orbit.csv")


def read_maneuvers(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``maneuvers.csv``: times (TT s since J2000) and dv (m/s, RTN); none if no file."""
    path = Path(path)
    if not path.exists():
        return np.zeros(0), np.zeros((0, 3))
    rows = spec.read_csv_rows(path, spec.MANEUVER_COLUMNS)
    t = np.empty(len(rows))
    dv = np.empty((len(rows), 3))
    for i, row in enumerate(rows, start=1):
        t[i - 1] = _time(row["time_utc"], path, i)
        if i > 1 and t[i - 1] < t[i - 2]:
            raise SequenceError("maneuvers must be in time order", path=path, row=i,
                                field="time_utc")
        for k, col in enumerate(spec.MANEUVER_COLUMNS[1:]):
            dv[i - 1, k] = _number(row[col], path, i, col)
        if np.linalg.norm(dv[i - 1]) > 100.0:
            raise SequenceError(f"|dv| = {np.linalg.norm(dv[i - 1]):.1f} m/s is not an "
                                "impulsive maneuver of a rendezvous", path=path, row=i,
                                field="dv_rtn_x")
    return t, dv


@dataclass(frozen=True)
class TargetPrior:
    """``target_prior.toml``: time (TT s since J2000), RTN state (m, m/s), 1-sigma per axis."""

    t_j2000_s: float
    r_rtn: np.ndarray
    v_rtn: np.ndarray
    sigma_r: np.ndarray
    sigma_v: np.ndarray


def read_prior(path: str | Path) -> TargetPrior | None:
    """Read ``target_prior.toml``, or None when there is no such file."""
    path = Path(path)
    if not path.exists():
        return None
    doc = spec.read_toml(path, "target prior", SequenceError)
    tab = doc.get("target_prior")
    if not isinstance(tab, dict):
        raise SequenceError("missing [target_prior] table", path=path, field="target_prior")
    try:
        t = spec.parse_utc(str(tab.get("time_utc", "")))
    except ValueError as exc:
        raise SequenceError(str(exc), path=path, field="target_prior.time_utc") from None
    out = {}
    for key, default in (("r_rtn", None), ("v_rtn", (0.0, 0.0, 0.0)), ("sigma_r", None),
                         ("sigma_v", None)):
        v = tab.get(key, default)
        try:
            arr = np.asarray(v, dtype=float)
            ok = arr.shape == (3,) and bool(np.all(np.isfinite(arr)))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise SequenceError(f"{v!r} is not three finite numbers", path=path,
                                field=f"target_prior.{key}")
        if key.startswith("sigma") and not np.all(arr > 0):
            raise SequenceError("sigmas must be positive", path=path, field=f"target_prior.{key}")
        out[key] = arr
    if not np.linalg.norm(out["r_rtn"]) > 1.0:
        raise SequenceError("the prior puts the target on the chaser", path=path,
                            field="target_prior.r_rtn")
    return TargetPrior(t, out["r_rtn"], out["v_rtn"], out["sigma_r"], out["sigma_v"])


def read_los(path: str | Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """A results file's times (text and TT s since J2000) and lines of sight (NaN rows: none)."""
    path = Path(path)
    cols = ("time_utc", "target_found", "los_j2000_x", "los_j2000_y", "los_j2000_z")
    rows = spec.read_csv_rows(path, cols)
    texts = [r["time_utc"] for r in rows]
    try:
        t = spec.parse_utc_many(texts) if rows else np.zeros(0)
    except ValueError:
        for i, s in enumerate(texts, start=1):
            _time(s, path, i)
        raise
    los = np.full((len(rows), 3), np.nan)
    for i, row in enumerate(rows, start=1):
        found = row["target_found"].strip()
        if found not in ("0", "1"):
            raise SequenceError(f"'{found}' is not 0 or 1", path=path, row=i,
                                field="target_found")
        if found == "1":
            v = np.array([_number(row[c], path, i, c) for c in cols[2:]])
            if abs(np.linalg.norm(v) - 1.0) > 1e-3:
                raise SequenceError("line of sight is not a unit vector", path=path, row=i,
                                    field="los_j2000_x")
            los[i - 1] = v / np.linalg.norm(v)
        if i > 1 and t[i - 1] < t[i - 2]:
            raise SequenceError("rows must be in time order", path=path, row=i, field="time_utc")
    return texts, t, los


# --------------------------------------------------------------------------------------------
# Orbit smoothing


def _accel(_t: float, y: np.ndarray) -> np.ndarray:
    r = y[:3]
    rn2 = r @ r
    rn = math.sqrt(rn2)
    z2 = r[2] * r[2] / rn2
    k = 1.5 * J2_EARTH * MU_EARTH * R_EARTH**2 / (rn2 * rn2 * rn)
    acc = -MU_EARTH / (rn2 * rn) * r + k * np.array(
        [r[0] * (5 * z2 - 1), r[1] * (5 * z2 - 1), r[2] * (5 * z2 - 3)])
    return np.concatenate([y[3:], acc])


class OrbitSmoother:
    """Smoothed chaser states from noisy GNSS states (see the module doc).

    Args:
        t, r, v: the orbit data (TT s since J2000, m, m/s).
        cfg: window, polynomial degree and noise weights.
    """

    def __init__(self, t: np.ndarray, r: np.ndarray, v: np.ndarray, cfg: NavConfig):
        self.t, self.r, self.v = np.asarray(t, float), np.asarray(r, float), np.asarray(v, float)
        self.cfg = cfg
        w = cfg.orbit_window_s
        span = self.t[-1] - self.t[0]
        n_nodes = max(1, int(math.ceil(span / (w / 2.0))) + 1)
        self.nodes = np.linspace(self.t[0], self.t[-1], n_nodes) if n_nodes > 1 else self.t[:1]
        self._fits: dict[int, tuple] = {}

    def _fit(self, j: int) -> tuple:
        if j in self._fits:
            return self._fits[j]
        cfg = self.cfg
        tc = float(self.nodes[j])
        half = 0.5 * cfg.orbit_window_s
        sel = np.flatnonzero(np.abs(self.t - tc) <= half)
        need = 2 * (cfg.orbit_degree + 1)
        if sel.size < need:
            sel = np.sort(np.argsort(np.abs(self.t - tc))[:need])
        k0 = int(sel[np.argmin(np.abs(self.t[sel] - tc))])
        t0 = float(self.t[k0])
        y0 = np.concatenate([self.r[k0], self.v[k0]])
        lo = min(float(self.t[sel].min()), tc - half) - cfg.orbit_margin_s - 1.0
        hi = max(float(self.t[sel].max()), tc + half) + cfg.orbit_margin_s + 1.0
        sols = []
        for end in (lo, hi):
            if end != t0:
                sols.append(solve_ivp(_accel, (t0, end), y0, method="DOP853", rtol=1e-9,
                                      atol=1e-3, dense_output=True).sol)
        fit = (t0, sols, None)
        ref = self._ref(fit, self.t[sel])
        tau = (self.t[sel] - t0) / half
        d = cfg.orbit_degree
        powers = np.arange(d + 1)
        a_pos = tau[:, None] ** powers / cfg.orbit_sigma_r_m
        a_vel = np.zeros_like(a_pos)
        a_vel[:, 1:] = powers[1:] * tau[:, None] ** (powers[1:] - 1) / half / cfg.orbit_sigma_v_mps
        a = np.vstack([a_pos, a_vel])
        b = np.vstack([(self.r[sel] - ref[:, :3]) / cfg.orbit_sigma_r_m,
                       (self.v[sel] - ref[:, 3:]) / cfg.orbit_sigma_v_mps])
        coef, *_ = np.linalg.lstsq(a, b, rcond=None)
        fit = (t0, sols, coef)
        self._fits[j] = fit
        return fit

    @staticmethod
    def _ref(fit: tuple, t: np.ndarray) -> np.ndarray:
        t0, sols, _ = fit
        out = np.empty((t.size, 6))
        for sol in sols:
            lo, hi = sorted((sol.t_min, sol.t_max))
            k = (t >= lo) & (t <= hi)
            if k.any():
                out[k] = sol(t[k]).T
        return out

    def states(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Smoothed positions (n, 3) m and velocities (n, 3) m/s at times ``t``."""
        t = np.atleast_1d(np.asarray(t, float))
        j = np.clip(np.searchsorted(self.nodes, t), 0, len(self.nodes) - 1)
        jm = np.clip(j - 1, 0, len(self.nodes) - 1)
        j = np.where(np.abs(self.nodes[jm] - t) < np.abs(self.nodes[j] - t), jm, j)
        r = np.empty((t.size, 3))
        v = np.empty((t.size, 3))
        half = 0.5 * self.cfg.orbit_window_s
        d = self.cfg.orbit_degree
        powers = np.arange(d + 1)
        for jj in np.unique(j):
            k = j == jj
            fit = self._fit(int(jj))
            ref = self._ref(fit, t[k])
            tau = (t[k] - fit[0]) / half
            coef = fit[2]
            p = (tau[:, None] ** powers) @ coef
            dp = (powers[1:] * tau[:, None] ** (powers[1:] - 1)) @ coef[1:] / half
            r[k] = ref[:, :3] + p
            v[k] = ref[:, 3:] + dp
        return r, v


def mean_semi_major_axis(r: np.ndarray, v: np.ndarray) -> float:
    """Mean of the osculating semi-major axes of states (n, 3), m."""
    e = 0.5 * np.sum(v * v, axis=1) - MU_EARTH / np.linalg.norm(r, axis=1)
    return float(np.mean(-MU_EARTH / (2.0 * e)))


# --------------------------------------------------------------------------------------------
# Navigation


@dataclass(frozen=True)
class NavSummary:
    """What ``navigate`` did."""

    nav_path: Path
    rows: int
    estimates: int
    measurements: int
    used: int
    with_prior: bool
    seconds: float
    first_estimate_utc: str | None

    def format(self) -> str:
        first = self.first_estimate_utc or "none"
        return (f"{self.nav_path}: {self.rows} rows, {self.estimates} with an estimate "
                f"(first {first}), {self.used} of {self.measurements} lines of sight used, "
                f"{'prior' if self.with_prior else 'no prior'}, {self.seconds:.1f} s")


@dataclass
class NavResult:
    """The per-row output of :func:`run_navigation`, arrays of the rows."""

    t_j2000_s: np.ndarray
    r_rtn: np.ndarray
    v_rtn: np.ndarray
    sigma_r_rtn: np.ndarray
    range_m: np.ndarray
    sigma_range_m: np.ndarray
    measurement_used: np.ndarray
    status: list[str]


def run_navigation(t: np.ndarray, los: np.ndarray, orbit: tuple[np.ndarray, ...],
                   maneuvers: tuple[np.ndarray, np.ndarray], prior: TargetPrior | None,
                   cfg: NavConfig, *, prior_path: Path | None = None) -> NavResult:
    """Run the filter over rows (times, lines of sight with NaN rows) with the given orbit data,
    maneuvers and prior. Pure: no files."""
    from . import _core

    n = t.size
    nan3 = np.full((n, 3), np.nan)
    res = NavResult(t, nan3.copy(), nan3.copy(), nan3.copy(), np.full(n, np.nan),
                    np.full(n, np.nan), np.zeros(n, bool), ["no_measurements"] * n)
    if n == 0 or not np.isfinite(los).all(axis=1).any():
        return res
    t_orb, r_orb, v_orb = orbit
    smoother = OrbitSmoother(t_orb, r_orb, v_orb, cfg)
    inside = (t >= t_orb[0] - cfg.orbit_margin_s) & (t <= t_orb[-1] + cfg.orbit_margin_s)
    idx = np.flatnonzero(inside)
    for k in np.flatnonzero(~inside):
        res.status[k] = "no_orbit"
    if idx.size == 0:
        return res
    r_c, v_c = smoother.states(t[idx])
    a = cfg.semi_major_axis_m or mean_semi_major_axis(r_c, v_c)
    filt = _core.NavFilter(cfg.filter_dict(a))
    t_start = float(t[idx[0]])
    if prior is not None:
        if prior.t_j2000_s > t_start + 1e-3:
            raise SequenceError("the prior's time is after the first row to navigate",
                                path=prior_path, field="target_prior.time_utc")
        if not t_orb[0] - cfg.orbit_margin_s <= prior.t_j2000_s:
            raise SequenceError("the prior's time is before the orbit data", path=prior_path,
                                field="target_prior.time_utc")
        rp, vp = smoother.states(np.array([prior.t_j2000_s]))
        filt.set_prior(prior.t_j2000_s, list(rp[0]), list(vp[0]), list(prior.r_rtn),
                       list(prior.v_rtn), list(prior.sigma_r), list(prior.sigma_v))
        t_start = prior.t_j2000_s
    mt, mdv = maneuvers
    keep = (mt > t_start) & (mt <= t[idx[-1]])
    mt, mdv = mt[keep], mdv[keep]
    mr, mv = smoother.states(mt) if mt.size else (np.zeros((0, 3)), np.zeros((0, 3)))
    out = filt.run(np.ascontiguousarray(t[idx]), r_c, v_c, np.ascontiguousarray(los[idx]),
                   np.ascontiguousarray(mt), mr, mv, np.ascontiguousarray(mdv))
    has = out["has_estimate"]
    rows = idx[has]
    res.r_rtn[rows] = out["r_rtn"][has]
    res.v_rtn[rows] = out["v_rtn"][has]
    res.sigma_r_rtn[rows] = out["sigma_r_rtn"][has]
    res.range_m[rows] = out["range_m"][has]
    res.sigma_range_m[rows] = out["sigma_range_m"][has]
    res.measurement_used[idx] = out["measurement_used"]
    for k, s in zip(idx, out["status"], strict=True):
        res.status[k] = s
    return res


def write_nav_csv(path: str | Path, times_utc: list[str], res: NavResult) -> None:
    """Write ``nav.csv`` with exactly the spec's columns, atomically."""
    f = spec.format_float
    with spec.atomic_write(path) as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(spec.NAV_COLUMNS)
        for k, tu in enumerate(times_utc):
            vals = [*res.r_rtn[k], *res.v_rtn[k], *res.sigma_r_rtn[k], res.range_m[k],
                    res.sigma_range_m[k]]
            w.writerow([tu, *(f(float(x), 12) for x in vals),
                        "1" if res.measurement_used[k] else "0", res.status[k]])


def read_nav_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``nav.csv`` back into arrays (NaN where empty)."""
    path = Path(path)
    rows = spec.read_csv_rows(path, spec.NAV_COLUMNS)
    out: dict[str, np.ndarray] = {}
    for c in spec.NAV_COLUMNS[1:-2]:
        out[c] = np.array([float(r[c]) if r[c] else np.nan for r in rows])
    out["measurement_used"] = np.array([r["measurement_used"] == "1" for r in rows])
    out["status"] = np.array([r["status"] for r in rows])
    out["time_utc"] = np.array([r["time_utc"] for r in rows])
    return out


def target_states_j2000(res: NavResult, orbit: tuple[np.ndarray, ...], cfg: NavConfig
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The target's J2000 state at the rows with an estimate: the chaser's smoothed state plus
    the relative state, ``r = r_c + [R T N] r_rtn``, ``v = v_c + [R T N] (v_rtn + w x r_rtn)``
    (the spec's RTN convention, inverted). Returns (t_j2000_s (k,), r_m (k, 3), v_mps (k, 3))."""
    from .simulate.orbit import rtn_axes

    has = np.isfinite(res.r_rtn).all(axis=1) & np.isfinite(res.v_rtn).all(axis=1)
    t = res.t_j2000_s[has]
    if t.size == 0:
        return t, np.zeros((0, 3)), np.zeros((0, 3))
    r_c, v_c = OrbitSmoother(*orbit, cfg).states(t)
    dcm = rtn_axes(r_c, v_c)                      # rows R, T, N in J2000
    h = np.linalg.norm(np.cross(r_c, v_c), axis=1)
    w = np.zeros((t.size, 3))
    w[:, 2] = h / np.einsum("ij,ij->i", r_c, r_c)
    rel, vel = res.r_rtn[has], res.v_rtn[has] + np.cross(w, res.r_rtn[has])
    return (t, r_c + np.einsum("nji,nj->ni", dcm, rel), v_c + np.einsum("nji,nj->ni", dcm, vel))


def navigate(seq_dir: str | Path, results: str | Path | None = None, out: str | Path | None = None,
             config: str | Path | NavConfig | None = None, *,
             oem: str | Path | None = None) -> NavSummary:
    """Navigate a sequence: read its inputs, run the filter causally, write ``nav.csv``.

    Args:
        seq_dir: the sequence directory (``orbit.csv``, optional ``maneuvers.csv`` and
            ``target_prior.toml``).
        results: results file (default ``SEQ/results.csv``).
        out: output (default ``SEQ/nav.csv``).
        config: a ``NAV.toml`` path or a :class:`NavConfig` (default: the defaults).
        oem: also write the estimate as a CCSDS OEM of the target (J2000 states of the rows
            with an estimate), for orbit determination tools.

    Raises:
        SequenceError / ConfigError: bad input, naming the file, row and field; nothing is
            written then.
    """
    t_start = time.perf_counter()
    seq_dir = Path(seq_dir)
    results = Path(results) if results is not None else seq_dir / "results.csv"
    out = Path(out) if out is not None else seq_dir / "nav.csv"
    from .outputs import check_outputs

    outputs = {"-o/--output": out}
    if oem is not None:
        outputs["--oem"] = Path(oem)
    check_outputs(outputs, sequence=seq_dir,
                  inputs=[results, None if isinstance(config, NavConfig) else config])
    cfg = config if isinstance(config, NavConfig) else (
        NavConfig.load(config) if config is not None else NavConfig())
    texts, t, los = read_los(results)
    has_los = bool(np.isfinite(los).all(axis=1).any())
    orbit = orbit_states_from(seq_dir) if has_los else None
    man = read_maneuvers(seq_dir / "maneuvers.csv")
    prior_path = seq_dir / "target_prior.toml"
    prior = read_prior(prior_path)
    if has_los:
        res = run_navigation(t, los, orbit, man, prior, cfg, prior_path=prior_path)
    else:
        res = run_navigation(t, los, (np.zeros(0),) * 3, man, None, cfg)
    write_nav_csv(out, texts, res)
    if oem is not None and has_los:
        from .ccsds import write_oem

        t_oem, r_oem, v_oem = target_states_j2000(res, orbit, cfg)
        if t_oem.size:
            write_oem(oem, t_oem, r_oem, v_oem, "TARGET",
                      comments=("farnav navigate: the target's estimated state",))
    has = np.isfinite(res.range_m)
    first = texts[int(np.argmax(has))] if has.any() else None
    return NavSummary(out, len(texts), int(has.sum()), int(np.isfinite(los).all(axis=1).sum()),
                      int(res.measurement_used.sum()), prior is not None,
                      time.perf_counter() - t_start, first)
