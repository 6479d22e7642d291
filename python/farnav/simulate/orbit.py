"""Chaser orbit (two-body + J2), relative orbit of the target (D'Amico ROE), Sun and Earth shadow.

Times are seconds after the scenario epoch unless a name says ``t_j2000_s`` (TT seconds since
J2000.0). Positions and velocities are in J2000 (EME2000 axes), metres and m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import erfa
import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from .scenario import Maneuver, OrbitConfig, RelativeConfig

MU_EARTH = 3.986004418e14
"""Earth's gravitational parameter, m^3/s^2 (EGM2008 / WGS84)."""
R_EARTH = 6378137.0
"""Equatorial radius, m (WGS84)."""
J2_EARTH = 1.08262668e-3
"""Second zonal harmonic (EGM2008)."""
SUN_SYNC_RATE = 2.0 * math.pi / (365.2421897 * 86400.0)
"""Mean motion of the Sun in right ascension (nodal rate of a sun-synchronous orbit), rad/s."""

_J2000_JD = 2451545.0
_DAY_S = 86400.0
_AU_M = erfa.DAU
_C_M_S = erfa.CMPS


def sun_synchronous_inclination(a_m: float, e: float = 0.0) -> float:
    """Inclination (rad) whose secular J2 nodal rate equals the Sun's mean motion."""
    p = a_m * (1.0 - e * e)
    n = math.sqrt(MU_EARTH / a_m**3)
    cos_i = -SUN_SYNC_RATE / (1.5 * n * J2_EARTH * (R_EARTH / p) ** 2)
    return math.acos(cos_i)


def elements_to_state(a: float, e: float, i: float, raan: float, argp: float,
                      nu: float) -> tuple[np.ndarray, np.ndarray]:
    """Keplerian elements (m, -, rad) to position (m) and velocity (m/s)."""
    p = a * (1.0 - e * e)
    r = p / (1.0 + e * math.cos(nu))
    r_pf = np.array([r * math.cos(nu), r * math.sin(nu), 0.0])
    v_pf = math.sqrt(MU_EARTH / p) * np.array([-math.sin(nu), e + math.cos(nu), 0.0])
    co, so = math.cos(raan), math.sin(raan)
    ci, si = math.cos(i), math.sin(i)
    cw, sw = math.cos(argp), math.sin(argp)
    rot = np.array([
        [co * cw - so * sw * ci, -co * sw - so * cw * ci, so * si],
        [so * cw + co * sw * ci, -so * sw + co * cw * ci, -co * si],
        [sw * si, cw * si, ci],
    ])
    return rot @ r_pf, rot @ v_pf


def osculating_elements(r: np.ndarray, v: np.ndarray) -> dict[str, np.ndarray]:
    """Osculating a (m), e, i, raan, u (argument of latitude) (rad) of states (..., 3)."""
    r = np.asarray(r, float)
    v = np.asarray(v, float)
    rn = np.linalg.norm(r, axis=-1)
    h = np.cross(r, v)
    hn = np.linalg.norm(h, axis=-1)
    energy = 0.5 * np.sum(v * v, axis=-1) - MU_EARTH / rn
    a = -MU_EARTH / (2.0 * energy)
    e_vec = np.cross(v, h) / MU_EARTH - r / rn[..., None]
    inc = np.arccos(np.clip(h[..., 2] / hn, -1.0, 1.0))
    raan = np.mod(np.arctan2(h[..., 0], -h[..., 1]), 2.0 * math.pi)
    return {"a": a, "e": np.linalg.norm(e_vec, axis=-1), "i": inc, "raan": raan,
            "u": argument_of_latitude(r, v)}


def argument_of_latitude(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle from the ascending node to the position in the orbit plane, rad in [0, 2 pi)."""
    h = np.cross(r, v)
    nhat = h / np.linalg.norm(h, axis=-1, keepdims=True)
    node = np.cross(np.array([0.0, 0.0, 1.0]), nhat)
    node /= np.linalg.norm(node, axis=-1, keepdims=True)
    rhat = r / np.linalg.norm(r, axis=-1, keepdims=True)
    y = np.sum(rhat * np.cross(nhat, node), axis=-1)
    x = np.sum(rhat * node, axis=-1)
    return np.mod(np.arctan2(y, x), 2.0 * math.pi)


def rtn_axes(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``dcm_rtn_from_j2000`` (..., 3, 3): rows are R (radial), T (along-track), N (normal)."""
    rhat = r / np.linalg.norm(r, axis=-1, keepdims=True)
    h = np.cross(r, v)
    nhat = h / np.linalg.norm(h, axis=-1, keepdims=True)
    that = np.cross(nhat, rhat)
    return np.stack([rhat, that, nhat], axis=-2)


def _accel(_t: float, y: np.ndarray, j2: bool) -> np.ndarray:
    # On Python floats: the integrators call this some ten thousand times a run, where numpy's
    # overhead on 3-vectors is most of the cost.
    x, yy, z, vx, vy, vz = y.tolist()
    rn2 = x * x + yy * yy + z * z
    rn = math.sqrt(rn2)
    f = -MU_EARTH / (rn2 * rn)
    ax, ay, az = f * x, f * yy, f * z
    if j2:
        z2 = z * z / rn2
        k = 1.5 * J2_EARTH * MU_EARTH * R_EARTH**2 / (rn2 * rn2 * rn)
        ax += k * (x * (5.0 * z2 - 1.0))
        ay += k * (yy * (5.0 * z2 - 1.0))
        az += k * (z * (5.0 * z2 - 3.0))
    return np.array([vx, vy, vz, ax, ay, az])


def sun_earth_state(t_j2000_s: np.ndarray) -> dict[str, np.ndarray]:
    """Sun direction and distance from the Earth, and the Earth's barycentric velocity.

    Uses ``erfa.epv00`` (TDB taken as TT: the 1.7 ms difference is irrelevant here).

    Returns:
        dict with ``sun_dir`` (n, 3) unit J2000, ``sun_dist_au`` (n,), ``v_earth_m_s`` (n, 3)
        barycentric velocity of the Earth, J2000 (BCRS axes).
    """
    t = np.atleast_1d(np.asarray(t_j2000_s, float))
    sun, v_earth = _epv00_sun_v(t)
    dist = np.linalg.norm(sun, axis=-1)
    return {"sun_dir": sun / dist[:, None], "sun_dist_au": dist,
            "v_earth_m_s": v_earth * (_AU_M / _DAY_S)}


_EPV00_NODE_S = 60.0
"""Spacing of the nodes ``sun_earth_state`` interpolates between for long time series, s."""


def _epv00_sun_v(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Sun's geocentric position (n, 3) au and the Earth's barycentric velocity (n, 3)
    au/day at TT seconds ``t``: ``erfa.epv00`` at each time, or, for more times than nodes
    every ``_EPV00_NODE_S`` over their span, a cubic spline through ``erfa.epv00`` at the
    nodes (a frame sequence asks for thousands of times; within 1e-13 au and 1e-14 au/day of
    the direct values, see the tests)."""
    lo, hi = (float(t.min()), float(t.max())) if t.size else (0.0, 0.0)
    n_nodes = max(4, math.ceil((hi - lo) / _EPV00_NODE_S) + 1)
    if t.size <= n_nodes:
        pvh, pvb = erfa.epv00(_J2000_JD, t / _DAY_S)
        return -pvh["p"], pvb["v"]
    nodes = np.linspace(lo, hi, n_nodes)
    pvh, pvb = erfa.epv00(_J2000_JD, nodes / _DAY_S)
    spline = CubicSpline(nodes, np.concatenate([-pvh["p"], pvb["v"]], axis=1))
    out = spline(t)
    return out[:, :3], out[:, 3:]


def in_earth_shadow(r_m: np.ndarray, sun_dir: np.ndarray) -> np.ndarray:
    """True where a geocentric position is inside the Earth's cylindrical shadow."""
    along = np.sum(r_m * sun_dir, axis=-1)
    perp = np.linalg.norm(r_m - along[..., None] * sun_dir, axis=-1)
    return (along < 0.0) & (perp < R_EARTH)


class ChaserOrbit:
    """The chaser's orbit, integrated once (DOP853) and evaluated by dense output.

    Args:
        cfg: orbit configuration.
        epoch_j2000_s: epoch of the elements, TT seconds since J2000.0.
        t_end_s: last time needed, s after the epoch.
    """

    def __init__(self, cfg: OrbitConfig, epoch_j2000_s: float, t_end_s: float):
        self.cfg = cfg
        self.epoch_j2000_s = float(epoch_j2000_s)
        a = R_EARTH + cfg.altitude_km * 1e3
        e = cfg.eccentricity
        inc = (sun_synchronous_inclination(a, e) if cfg.sun_synchronous
               else math.radians(cfg.inclination_deg))
        sun = sun_earth_state(np.array([self.epoch_j2000_s]))["sun_dir"][0]
        ra_sun = math.atan2(sun[1], sun[0])
        raan = ra_sun + math.radians(15.0 * (cfg.ltan_h - 12.0))
        argp = math.radians(cfg.arg_perigee_deg)
        nu = math.radians(cfg.arg_latitude_deg) - argp
        self.a_m = a
        self.inclination_rad = inc
        self.raan_rad = raan % (2.0 * math.pi)
        self.mean_motion = math.sqrt(MU_EARTH / a**3)
        r0, v0 = elements_to_state(a, e, inc, raan, argp, nu)
        self.r0, self.v0 = r0, v0
        t_end = max(float(t_end_s), 1.0)
        y0 = np.concatenate([r0, v0])
        opts = dict(method="DOP853", rtol=1e-11, atol=1e-5, dense_output=True, args=(cfg.j2,))
        self._sol = solve_ivp(_accel, (0.0, t_end), y0, **opts)
        # A short backward arc: exposures of a frame at the epoch start before it.
        self._back = solve_ivp(_accel, (0.0, -self.BACKWARD_S), y0, **opts)
        if not (self._sol.success and self._back.success):  # pragma: no cover
            raise RuntimeError(f"orbit integration failed: {self._sol.message}")
        self.t_end_s = t_end

    BACKWARD_S = 120.0
    """Span integrated before the epoch, s."""

    def state(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position (n, 3) m and velocity (n, 3) m/s at times ``t_s`` (s after the epoch)."""
        t = np.atleast_1d(np.asarray(t_s, float))
        if t.size and (t.min() < -self.BACKWARD_S or t.max() > self.t_end_s + 1e-6):
            raise ValueError("time outside the integrated span")
        y = self._sol.sol(np.clip(t, 0.0, self.t_end_s))
        neg = t < 0
        if np.any(neg):
            y[:, neg] = self._back.sol(t[neg])
        return y[:3].T.copy(), y[3:].T.copy()


# --------------------------------------------------------------------------------------------
# Relative motion

@dataclass(frozen=True)
class Impulse:
    """A maneuver as applied: time (s after epoch), chaser dv in RTN (m/s), argument of latitude."""

    time_s: float
    dv_rtn_m_s: tuple[float, float, float]
    u_rad: float


class RelativeMotion:
    """Target position relative to the chaser from piecewise-Keplerian relative orbit elements.

    ROE (target minus chaser, dimensionless, scaled by the chaser's a): ``(da, dl, dex, dey, dix,
    diy)``. Between impulses only ``dl`` changes, by ``-1.5 n da`` per second; an impulse changes
    them by the near-circular Gauss equations. The linear map to RTN is that of D'Amico (2010).
    Waypoints are planned with the explicit maneuvers that precede them; keep the two apart in
    time.

    Args:
        cfg: relative-orbit configuration.
        orbit: the chaser orbit (for a, n, and the argument of latitude at the maneuver times).
    """

    def __init__(self, cfg: RelativeConfig, orbit: ChaserOrbit):
        self.cfg = cfg
        self.orbit = orbit
        self.a = orbit.a_m
        self.n = orbit.mean_motion
        a = self.a
        if cfg.model == "hcw":
            r0, v0 = orbit.state(np.array([0.0]))
            u0 = float(argument_of_latitude(r0, v0)[0])
            roe0 = state_to_roe(np.asarray(cfg.r0_rtn_m) / a,
                                np.asarray(cfg.v0_rtn_m_s) / (a * self.n), u0)
        else:
            pe, pi_ = math.radians(cfg.de_phase_deg), math.radians(cfg.di_phase_deg)
            roe0 = np.array([cfg.da_m, cfg.dlambda_m, cfg.de_m * math.cos(pe),
                             cfg.de_m * math.sin(pe), cfg.di_m * math.cos(pi_),
                             cfg.di_m * math.sin(pi_)]) / a
        self._t = [0.0]
        self._roe = [roe0]
        self.impulses: list[Impulse] = []
        maneuvers = sorted(cfg.maneuvers, key=lambda m: m.time_s)
        maneuvers += self._plan(roe0, cfg, maneuvers)
        for m in sorted(maneuvers, key=lambda m: m.time_s):
            self._apply(m)

    def _u_at(self, t: float) -> float:
        r, v = self.orbit.state(np.array([t]))
        return float(argument_of_latitude(r, v)[0])

    def _time_of_u(self, t_from: float, u_target: float) -> float:
        """First time >= t_from at which the chaser's argument of latitude is ``u_target``."""
        u = self._u_at(t_from)
        du = (u_target - u) % (2.0 * math.pi)
        t = t_from + du / self.n
        for _ in range(3):  # J2 and eccentricity change the rate slightly: correct
            err = (self._u_at(min(t, self.orbit.t_end_s)) - u_target + math.pi) % (2 * math.pi)
            t -= (err - math.pi) / self.n
        return t

    def _plan(self, roe0: np.ndarray, cfg: RelativeConfig,
              fixed: list[Maneuver]) -> list[Maneuver]:
        """Maneuvers that realise the waypoints (tangential pair + normal burn each)."""
        if not cfg.waypoints:
            return []
        planned: list[Maneuver] = []
        na = self.n * self.a
        sim = RelativeMotion.__new__(RelativeMotion)  # a scratch copy to propagate the plan
        sim.cfg, sim.orbit, sim.a, sim.n = cfg, self.orbit, self.a, self.n
        sim._t, sim._roe, sim.impulses = [0.0], [roe0], []
        wps = cfg.waypoints
        pending = list(fixed)
        for k, wp in enumerate(wps):
            if wp.time_s > self.orbit.t_end_s:
                break
            while pending and pending[0].time_s <= wp.time_s:
                sim._apply(pending.pop(0))
            cur = sim.roe(np.array([wp.time_s]))[0]
            if k + 1 < len(wps):
                dt = wps[k + 1].time_s - wp.time_s
                da_new = -(wps[k + 1].dlambda_m / self.a - cur[1]) / (1.5 * self.n * dt)
            else:
                da_new = 0.0
            de_cur = cur[2:4]
            de_dir = de_cur / np.linalg.norm(de_cur) if np.linalg.norm(de_cur) > 0 else \
                np.array([math.cos(math.radians(cfg.de_phase_deg)),
                          math.sin(math.radians(cfg.de_phase_deg))])
            d_de = wp.de_m / self.a * de_dir - de_cur
            di_cur = cur[4:6]
            di_dir = di_cur / np.linalg.norm(di_cur) if np.linalg.norm(di_cur) > 0 else \
                np.array([math.cos(math.radians(cfg.di_phase_deg)),
                          math.sin(math.radians(cfg.di_phase_deg))])
            d_di = wp.di_m / self.a * di_dir - di_cur
            # Target-minus-chaser ROE change X needs a chaser burn producing -X.
            d_da = da_new - cur[0]
            me = float(np.linalg.norm(d_de))
            u1 = math.atan2(d_de[1], d_de[0]) if me > 0 else self._u_at(wp.time_s)
            v1 = -na * (d_da + me) / 4.0
            v2 = -na * (d_da - me) / 4.0
            t1 = self._time_of_u(wp.time_s, u1 % (2 * math.pi))
            t2 = t1 + math.pi / self.n
            mi = float(np.linalg.norm(d_di))
            new = [Maneuver(time_s=t1, dv_rtn_m_s=(0.0, v1, 0.0)),
                   Maneuver(time_s=t2, dv_rtn_m_s=(0.0, v2, 0.0))]
            if mi > 0:
                ui = math.atan2(-d_di[1], -d_di[0])
                t3 = self._time_of_u(wp.time_s, ui % (2 * math.pi))
                new.append(Maneuver(time_s=t3, dv_rtn_m_s=(0.0, 0.0, na * mi)))
            for m in sorted(new, key=lambda m: m.time_s):
                if m.time_s <= self.orbit.t_end_s and abs(max(m.dv_rtn_m_s, key=abs)) > 1e-6:
                    sim._apply(m)
                    planned.append(m)
        return planned

    def _apply(self, m: Maneuver) -> None:
        if m.time_s < 0 or m.time_s > self.orbit.t_end_s:
            return
        u = self._u_at(m.time_s)
        roe = self.roe(np.array([m.time_s]))[0].copy()
        # The chaser's burn moves the target-minus-chaser elements the other way.
        vr, vt, vn = (-np.asarray(m.dv_rtn_m_s, float)) / (self.n * self.a)
        su, cu = math.sin(u), math.cos(u)
        roe += np.array([2.0 * vt, -2.0 * vr, su * vr + 2.0 * cu * vt, -cu * vr + 2.0 * su * vt,
                         cu * vn, su * vn])
        idx = int(np.searchsorted(self._t, m.time_s, side="right"))
        self._t.insert(idx, float(m.time_s))
        self._roe.insert(idx, roe)
        del self._t[idx + 1:], self._roe[idx + 1:]
        self.impulses.append(Impulse(float(m.time_s), tuple(float(x) for x in m.dv_rtn_m_s), u))

    def roe(self, t_s: np.ndarray) -> np.ndarray:
        """ROE (n, 6) at times ``t_s`` (s after the epoch), dimensionless."""
        t = np.atleast_1d(np.asarray(t_s, float))
        seg = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, None)
        t0 = np.asarray(self._t)[seg]
        base = np.asarray(self._roe)[seg].copy()
        base[:, 1] -= 1.5 * self.n * base[:, 0] * (t - t0)
        return base

    def rtn_state(self, t_s: np.ndarray, u_rad: np.ndarray,
                  r_chaser_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target position (n, 3) m and velocity (n, 3) m/s relative to the chaser, Cartesian RTN.

        Velocity is the rate of change of the RTN coordinates (rotating frame).
        """
        roe = self.roe(t_s)
        u = np.asarray(u_rad, float)
        rc = np.asarray(r_chaser_m, float)
        x, xd = roe_to_state(roe, u)
        pos_c = x * self.a
        vel_c = xd * self.a * self.n
        if not self.cfg.curvilinear:
            return pos_c, vel_c
        h = 1.0
        pos = _curvilinear_to_cartesian(pos_c, rc)
        vel = (_curvilinear_to_cartesian(pos_c + h * vel_c, rc)
               - _curvilinear_to_cartesian(pos_c - h * vel_c, rc)) / (2.0 * h)
        return pos, vel


def roe_to_state(roe: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear map of ROE (n, 6) to RTN position / a and rotating-frame velocity / (a n)."""
    da, dl, dex, dey, dix, diy = (roe[:, k] for k in range(6))
    su, cu = np.sin(u), np.cos(u)
    pos = np.stack([da - dex * cu - dey * su, dl + 2.0 * (dex * su - dey * cu),
                    dix * su - diy * cu], axis=-1)
    vel = np.stack([dex * su - dey * cu, -1.5 * da + 2.0 * (dex * cu + dey * su),
                    dix * cu + diy * su], axis=-1)
    return pos, vel


def state_to_roe(x: np.ndarray, xd: np.ndarray, u: float) -> np.ndarray:
    """Inverse of :func:`roe_to_state` for one state (position / a, velocity / (a n))."""
    su, cu = math.sin(u), math.cos(u)
    da = 2.0 * xd[1] + 4.0 * x[0]
    c = 2.0 * xd[1] + 3.0 * x[0]   # dex cos u + dey sin u
    s = xd[0]                      # dex sin u - dey cos u
    return np.array([da, x[1] - 2.0 * s, c * cu + s * su, c * su - s * cu,
                     x[2] * su + xd[2] * cu, -x[2] * cu + xd[2] * su])


def _curvilinear_to_cartesian(p: np.ndarray, rc: np.ndarray) -> np.ndarray:
    """Curvilinear RTN (radial, arc along-track, arc cross-track), m, to Cartesian RTN, m."""
    r = rc + p[:, 0]
    th = p[:, 1] / rc
    ph = p[:, 2] / rc
    return np.stack([r * np.cos(ph) * np.cos(th) - rc, r * np.cos(ph) * np.sin(th),
                     r * np.sin(ph)], axis=-1)


def aberration_velocity(v_earth_m_s: np.ndarray, v_sc_m_s: np.ndarray | None) -> np.ndarray:
    """Observer barycentric velocity in units of c."""
    v = np.asarray(v_earth_m_s, float)
    if v_sc_m_s is not None:
        v = v + np.asarray(v_sc_m_s, float)
    return v / _C_M_S
