"""Both spacecraft propagated with J2: the physics a navigation filter is tested against.

The chaser starts from the scenario's orbit and flies its planned impulses as executed, with
errors; the target is passive. The target starts on the chaser's own orbit a time
``dlambda / (a n)`` ahead (the J2 field is axisymmetric and the model autonomous, so that alone
is a relative orbit without drift), displaced by the other relative elements through the linear
map. Chaser and target are integrated together (DOP853, one 12-dimensional system, so the
integration errors of the relative state stay far below a millimetre) between impulses.

Also here: the navigation inputs of a simulated sequence, ``orbit.csv`` (GNSS-like noise),
``target_prior.toml`` and the truth columns of the spec.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from .. import spec
from .orbit import MU_EARTH, ChaserOrbit, RelativeMotion, _accel, argument_of_latitude, rtn_axes
from .scenario import NavigationConfig, RelativeConfig

ORBIT_COLUMNS = ("time_utc", "r_j2000_x", "r_j2000_y", "r_j2000_z",
                 "v_j2000_x", "v_j2000_y", "v_j2000_z")

_RTOL = 1e-12
_ATOL = 1e-6


def _accel2(t: float, y: np.ndarray) -> np.ndarray:
    return np.concatenate([_accel(t, y[:6], True), _accel(t, y[6:], True)])


def rtn_relative(r_c: np.ndarray, v_c: np.ndarray, r_t: np.ndarray,
                 v_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The spec's ``r_rtn`` (n, 3) m and ``v_rtn`` (n, 3) m/s, the rate in the rotating frame."""
    dcm = rtn_axes(r_c, v_c)
    dr = np.einsum("nij,nj->ni", dcm, r_t - r_c)
    dv = np.einsum("nij,nj->ni", dcm, v_t - v_c)
    w = np.linalg.norm(np.cross(r_c, v_c), axis=-1) / np.sum(r_c * r_c, axis=-1)
    omega = np.zeros_like(dr)
    omega[:, 2] = w
    return dr, dv - np.cross(omega, dr)


class _Arc:
    """Chaser and target on piecewise dense outputs, evaluated at any time of the span."""

    def __init__(self, t_lo: float, t_hi: float):
        self.t_lo, self.t_hi = t_lo, t_hi
        self.bounds: list[float] = []
        self.sols: list = []

    def add(self, t0: float, t1: float, y0: np.ndarray) -> np.ndarray:
        if t1 == t0:
            return y0
        sol = solve_ivp(_accel2, (t0, t1), y0, method="DOP853", rtol=_RTOL, atol=_ATOL,
                        dense_output=True)
        if not sol.success:  # pragma: no cover
            raise RuntimeError(f"formation integration failed: {sol.message}")
        self.bounds.append(min(t0, t1))
        self.sols.append(sol)
        return sol.y[:, -1]

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        if t.size and (t.min() < self.t_lo - 1e-6 or t.max() > self.t_hi + 1e-6):
            raise ValueError("time outside the integrated span")
        order = np.argsort(self.bounds)
        starts = np.asarray(self.bounds)[order]
        seg = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        out = np.empty((12, t.size))
        for s in np.unique(seg):
            k = seg == s
            out[:, k] = self.sols[order[s]].sol(t[k])
        return out


class ChaserTrajectory:
    """The maneuvered chaser, with the interface of :class:`~.orbit.ChaserOrbit`."""

    def __init__(self, base: ChaserOrbit, arc: _Arc):
        self.cfg = base.cfg
        self.epoch_j2000_s = base.epoch_j2000_s
        self.a_m = base.a_m
        self.inclination_rad = base.inclination_rad
        self.raan_rad = base.raan_rad
        self.mean_motion = base.mean_motion
        self.r0, self.v0 = base.r0, base.v0
        self.t_end_s = base.t_end_s
        self.BACKWARD_S = base.BACKWARD_S
        self._arc = arc

    def state(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position (n, 3) m and velocity (n, 3) m/s at times ``t_s`` (s after the epoch)."""
        y = self._arc(t_s)
        return y[:3].T.copy(), y[3:6].T.copy()


class Formation:
    """Chaser and target propagated with J2; the chaser's impulses executed with errors.

    Args:
        orbit: the chaser's unmaneuvered orbit (its initial state and span).
        relative: the planned relative motion (initial ROE, impulses as commanded).
        cfg: execution errors.
        seed: the scenario's seed.
    """

    def __init__(self, orbit: ChaserOrbit, relative: RelativeMotion, cfg: NavigationConfig,
                 seed: int):
        self.base = orbit
        a, n = orbit.a_m, orbit.mean_motion
        roe0 = np.asarray(relative._roe[0], float) * a       # metres
        t_lo, t_hi = -orbit.BACKWARD_S, orbit.t_end_s
        y_c = np.concatenate([orbit.r0, orbit.v0])
        # The target: the chaser's own orbit dt ahead, then the remaining elements.
        dt = roe0[1] / (a * n)
        if dt != 0.0:
            shifted = solve_ivp(lambda t, y: _accel(t, y, True), (0.0, dt), y_c,
                                method="DOP853", rtol=_RTOL, atol=_ATOL)
            y_t = shifted.y[:, -1]
        else:
            y_t = y_c.copy()
        rest = roe0.copy()
        rest[1] = 0.0
        y_t = _displace(y_t, rest, a, n)
        y0 = np.concatenate([y_c, y_t])
        rng = np.random.default_rng([seed, 211])
        self.commanded = list(relative.impulses)
        self.executed: list[tuple[float, np.ndarray]] = []
        arc = _Arc(t_lo, t_hi)
        arc.add(0.0, t_lo, y0)
        y, t = y0, 0.0
        for imp in sorted(self.commanded, key=lambda m: m.time_s):
            if not 0.0 <= imp.time_s <= t_hi:
                continue
            y = arc.add(t, imp.time_s, y).copy()
            dv = np.asarray(imp.dv_rtn_m_s, float)
            mag = 1.0 + cfg.maneuver_error_frac * rng.standard_normal()
            turn = Rotation.from_rotvec(math.radians(cfg.maneuver_error_deg)
                                        * rng.standard_normal(3))
            dv_exec = turn.apply(dv * mag)
            dcm = rtn_axes(y[None, :3], y[None, 3:6])[0]
            y[3:6] += dcm.T @ dv_exec
            self.executed.append((float(imp.time_s), dv_exec))
            t = imp.time_s
        arc.add(t, t_hi, y)
        self._arc = arc
        self.chaser = ChaserTrajectory(orbit, arc)

    def states(self, t_s: np.ndarray) -> tuple[np.ndarray, ...]:
        """Chaser and target positions and velocities (n, 3) at ``t_s`` (s after the epoch)."""
        y = self._arc(t_s)
        return y[:3].T, y[3:6].T, y[6:9].T, y[9:12].T

    def rtn_state(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target position (n, 3) m and rotating-frame velocity (n, 3) m/s in the chaser's RTN."""
        r_c, v_c, r_t, v_t = self.states(t_s)
        return rtn_relative(r_c, v_c, r_t, v_t)


def _displace(y: np.ndarray, roe_m: np.ndarray, a: float, n: float) -> np.ndarray:
    """Move a state by the relative elements ``roe_m`` (m) through the linear map, in its RTN."""
    from .orbit import roe_to_state

    r, v = y[:3], y[3:]
    u = argument_of_latitude(r[None], v[None])
    pos, vel = roe_to_state(roe_m[None] / a, u)
    pos, vel = pos[0] * a, vel[0] * a * n
    dcm = rtn_axes(r[None], v[None])[0]
    w = np.linalg.norm(np.cross(r, v)) / (r @ r)
    v_rot = vel + np.cross([0.0, 0.0, w], pos)
    return np.concatenate([r + dcm.T @ pos, v + dcm.T @ v_rot])


def uses_formation(relative: RelativeConfig, nav: NavigationConfig) -> bool:
    """Whether the scenario's relative motion comes from :class:`Formation`."""
    return nav.propagation == "numerical"


# --------------------------------------------------------------------------------------------
# Navigation inputs of a sequence


def gnss_rows(world, t0_s: float, t1_s: float, seed: int, day: int) -> list[list[str]]:
    """``orbit.csv`` rows from ``t0_s`` to ``t1_s`` (s after the epoch): true chaser + noise."""
    nav = world.sc.navigation
    t = np.arange(t0_s, t1_s + 1e-9, nav.gnss_cadence_s)
    r, v = world.orbit.state(t)
    rng = np.random.default_rng([seed, day, 307])
    r = r + nav.gnss_sigma_r_m * rng.standard_normal(r.shape)
    v = v + nav.gnss_sigma_v_mps * rng.standard_normal(v.shape)
    f = spec.format_float
    return [[spec.format_utc(world.epoch_j2000_s + tk), *(f(float(x), 13) for x in rk),
             *(f(float(x), 12) for x in vk)] for tk, rk, vk in zip(t, r, v, strict=True)]


def prior_text(time_utc: str, r_rtn: np.ndarray, v_rtn: np.ndarray, frac: float,
               seed: int, day: int) -> str:
    """A coarse ``target_prior.toml``: the truth scaled by 1 +- ``frac``, sigmas to match."""
    sign = 1.0 if np.random.default_rng([seed, day, 401]).random() < 0.5 else -1.0
    k = 1.0 + sign * frac
    rng_m = float(np.linalg.norm(r_rtn))
    sr = [max(0.05 * rng_m, 50.0), max(1.5 * frac * rng_m, 100.0), max(0.05 * rng_m, 50.0)]
    sv = [0.1, 0.1, 0.1]

    def arr(x) -> str:
        return "[" + ", ".join(f"{float(v)!r}" for v in x) + "]"

    return ("[target_prior]\n"
            f'time_utc = "{time_utc}"\n'
            f"r_rtn = {arr(np.asarray(r_rtn) * k)}\n"
            f"v_rtn = {arr(np.asarray(v_rtn) * k)}\n"
            f"sigma_r = {arr(sr)}\n"
            f"sigma_v = {arr(sv)}\n")


def write_navigation_inputs(sim, out_dir: Path, write_csv) -> None:
    """Write ``orbit.csv`` and ``target_prior.toml`` of a simulated sequence."""
    w = sim.w
    nav = w.sc.navigation
    t0, t1 = float(sim.t_s[0]), float(sim.t_s[-1])
    write_csv(out_dir / "orbit.csv", ORBIT_COLUMNS, gnss_rows(w, t0, t1, w.seed, sim.day))
    prior = Path(out_dir) / "target_prior.toml"
    if nav.prior_range_error_frac > 0:
        g = sim.geom
        text = prior_text(sim.frame_time_utc(0), g.rel_rtn[0], g.vel_rtn[0],
                          nav.prior_range_error_frac, w.seed, sim.day)
        with spec.atomic_write(prior) as fh:
            fh.write(text)
    elif prior.exists():
        prior.unlink()


# --------------------------------------------------------------------------------------------
# Synthetic lines of sight (navigation without the image pipeline)


def write_synthetic_sequences(scenario, out_dir: str | Path, *, sigma_los_arcsec: float = 20.0,
                              false_target_rate: float = 0.0, progress: bool = False) -> list[Path]:
    """Navigation inputs of a scenario with lines of sight made from the truth, no frames.

    Each sequence directory gets ``results.csv`` (the true line of sight plus ``sigma_los_arcsec``
    of white noise per axis where the target is visible; with ``false_target_rate`` a row
    reports instead a false target 0.2 to 2 deg off), ``truth.csv`` (the navigation truth
    columns), ``orbit.csv``, ``maneuvers.csv`` and ``target_prior.toml``. The stars are not
    needed and not loaded.

    Returns:
        The sequence directories written.
    """
    import csv as _csv

    from .engine import MANEUVER_COLUMNS, SequenceSimulator, World
    from .scenario import replace

    sc = replace(scenario, stars={"enabled": False})
    world = World(sc)
    out = Path(out_dir)
    written = []
    arcsec = math.pi / (180.0 * 3600.0)

    def write_csv(path: Path, header, rows) -> None:
        with spec.atomic_write(path) as fh:
            wr = _csv.writer(fh, lineterminator="\n")
            wr.writerow(header)
            wr.writerows(rows)

    for day, (name, _, _, _) in enumerate(world.days):
        sim = SequenceSimulator(world, day)
        target = out / name if name else out
        target.mkdir(parents=True, exist_ok=True)
        g = sim.geom
        n = sim.n_frames
        rng = np.random.default_rng([world.seed, day, 503])
        los = g.los.copy()
        e1 = np.cross(los, [0.0, 0.0, 1.0])
        e1 /= np.linalg.norm(e1, axis=1)[:, None]
        e2 = np.cross(los, e1)
        noise = rng.standard_normal((n, 2)) * sigma_los_arcsec * arcsec
        meas = los + e1 * noise[:, :1] + e2 * noise[:, 1:]
        false = rng.random(n) < false_target_rate
        off = np.radians(rng.uniform(0.2, 2.0, n))
        ang = rng.uniform(0, 2 * math.pi, n)
        fdir = los + np.tan(off)[:, None] * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
        meas = np.where(false[:, None], fdir, meas)
        meas /= np.linalg.norm(meas, axis=1)[:, None]
        found = sim.target_visible | false
        f = spec.format_float
        res_rows, truth_rows = [], []
        for k in range(n):
            frame = f"frames/{k:06d}.png"
            tu = sim.frame_time_utc(k)
            q = sim.cam_quat[k]
            lo = [f(float(x), 15) for x in meas[k]] if found[k] else ["", "", ""]
            res_rows.append([frame, tu, "1" if found[k] else "0", "", "", *lo,
                             *(f(float(x), 12) for x in q), "0", "0", "0"])
            truth_rows.append([frame, tu, "1" if sim.target_visible[k] else "0",
                               *(f(float(x), 12) for x in g.los[k]), f(float(g.range_m[k])),
                               "1" if sim.eclipse[k] else "0", "1" if false[k] else "0",
                               *(f(float(x)) for x in g.rel_rtn[k]),
                               *(f(float(x)) for x in g.vel_rtn[k]),
                               *(f(float(x), 13) for x in g.r_c[k]),
                               *(f(float(x), 12) for x in g.v_c[k])])
        write_csv(target / "results.csv", spec.RESULTS_COLUMNS, res_rows)
        write_csv(target / "truth.csv",
                  ("frame", "time_utc", "target_visible", "los_x", "los_y", "los_z", "range_m",
                   "eclipse", "false_target", *spec.NAV_TRUTH_COLUMNS), truth_rows)
        write_csv(target / "maneuvers.csv", MANEUVER_COLUMNS, sim.maneuver_rows())
        write_navigation_inputs(sim, target, write_csv)
        written.append(target)
    return written
