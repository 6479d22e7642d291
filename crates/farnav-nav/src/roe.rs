//! Relative orbit elements: the chaser's geometry, the maps between ROE and the RTN relative
//! state, the J2 secular state transition (a reference), the numerical state transition in the
//! full J2 field the filter propagates with, and the Gauss variational equations of an impulse.
//!
//! ROE (target minus chaser, metres, D'Amico 2010): `da = a_c (a_t - a_c)/a_c`, `dlambda`
//! (relative mean longitude), `de = (dex, dey)` and `di = (dix, diy)` (relative eccentricity and
//! inclination vectors), each times the chaser's semi-major axis `a`.
//!
//! The map to the RTN frame has three steps:
//! 1. the linear map of D'Amico to curvilinear coordinates (radial, arc along-track, arc
//!    cross-track) with the chaser's argument of latitude `u`;
//! 2. the chaser's own eccentricity and J2 short-period motion to first order in `dlambda`: a
//!    target `dlambda` ahead sits where the chaser will be `dt = dlambda / (a n)` later, so the
//!    arc is `v_t dt` and the radial offset `v_r dt` (`v_r`, `v_t` the chaser's radial and
//!    transverse velocity);
//! 3. the exact map from these spherical coordinates about the chaser's radius to Cartesian RTN,
//!    which carries the orbit's curvature (63 m of radial offset at 30 km: ten times the noise of a
//!    20 arcsec line of sight) and with it a weak observability of range.

use crate::{input_err, Mat3, Mat6, Result, Vec3, Vec6};
use nalgebra::{Matrix3x6, Matrix6};

/// Earth's gravitational parameter, m^3/s^2 (EGM2008 / WGS84).
pub const MU_EARTH: f64 = 3.986004418e14;
/// Earth's equatorial radius, m (WGS84).
pub const R_EARTH: f64 = 6378137.0;
/// Earth's second zonal harmonic (EGM2008).
pub const J2_EARTH: f64 = 1.08262668e-3;

/// ROE vector `(da, dlambda, dex, dey, dix, diy)`, metres.
pub type Roe = Vec6;

/// Gravitational acceleration with J2, J2000, m/s^2.
pub fn gravity_j2(r: &Vec3) -> Vec3 {
    let rn2 = r.norm_squared();
    let rn = rn2.sqrt();
    let z2 = r[2] * r[2] / rn2;
    let k = 1.5 * J2_EARTH * MU_EARTH * R_EARTH * R_EARTH / (rn2 * rn2 * rn);
    -MU_EARTH / (rn2 * rn) * r
        + k * Vec3::new(r[0] * (5.0 * z2 - 1.0), r[1] * (5.0 * z2 - 1.0), r[2] * (5.0 * z2 - 3.0))
}

/// What the maps need of the chaser at one time, from its J2000 position and velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChaserGeometry {
    /// `dcm_rtn_from_j2000`: rows are R, T, N in J2000.
    pub dcm_rtn_from_j2000: Mat3,
    /// Radius `|r|`, m.
    pub radius_m: f64,
    /// Argument of latitude (ascending node to position), rad.
    pub u_rad: f64,
    /// Osculating inclination, rad.
    pub inclination_rad: f64,
    /// Radial velocity `v . R`, m/s.
    pub v_r_mps: f64,
    /// Transverse velocity `|r x v| / |r|`, m/s.
    pub v_t_mps: f64,
    /// Radial velocity over transverse velocity (tangent of the flight-path angle).
    pub f: f64,
    /// Rate of `f`, 1/s.
    pub f_dot: f64,
    /// Arc per unit `dlambda`: `v_t / (a n)`.
    pub k_y: f64,
    /// Rate of `k_y`, 1/s.
    pub k_y_dot: f64,
    /// Mean motion `sqrt(mu / a^3)` of the configured semi-major axis, rad/s.
    pub n_rad_s: f64,
    /// Rate of the RTN frame about N, `|r x v| / |r|^2`, rad/s.
    pub omega_rad_s: f64,
}

impl ChaserGeometry {
    /// Geometry of the chaser state `r_j2000` (m), `v_j2000` (m/s) for the mean semi-major axis
    /// `a_m` (m) the maps scale with.
    pub fn new(r_j2000: &Vec3, v_j2000: &Vec3, a_m: f64) -> Result<Self> {
        if !(crate::finite3(r_j2000) && crate::finite3(v_j2000)) {
            return Err(input_err("chaser_state", "position or velocity not finite"));
        }
        let rn = r_j2000.norm();
        if !(rn > 0.5 * R_EARTH && rn < 1e9) {
            return Err(input_err("chaser_state", format!("radius {rn} m is not an Earth orbit")));
        }
        let h = r_j2000.cross(v_j2000);
        let hn = h.norm();
        if !(hn > 1e-6 * rn * v_j2000.norm().max(1.0)) {
            return Err(input_err("chaser_state", "position and velocity are parallel"));
        }
        if !(a_m > 0.5 * R_EARTH && a_m.is_finite()) {
            return Err(input_err("semi_major_axis_m", format!("{a_m} m is not an Earth orbit")));
        }
        let rhat = r_j2000 / rn;
        let nhat = h / hn;
        let that = nhat.cross(&rhat);
        let dcm = Mat3::from_rows(&[rhat.transpose(), that.transpose(), nhat.transpose()]);
        let mut node = Vec3::z().cross(&nhat);
        if node.norm() < 1e-9 {
            node = Vec3::x(); // equatorial: measure u from the x axis
        }
        let node = node.normalize();
        let u = rhat.dot(&nhat.cross(&node)).atan2(rhat.dot(&node));
        let v_r = v_j2000.dot(&rhat);
        let v_t = hn / rn;
        let acc = gravity_j2(r_j2000);
        let a_r = acc.dot(&rhat);
        let a_t = acc.dot(&that);
        let v_r_dot = a_r + v_t * v_t / rn;
        let v_t_dot = a_t - v_t * v_r / rn;
        let n = (MU_EARTH / (a_m * a_m * a_m)).sqrt();
        Ok(Self {
            dcm_rtn_from_j2000: dcm,
            radius_m: rn,
            u_rad: u,
            inclination_rad: nhat[2].clamp(-1.0, 1.0).acos(),
            v_r_mps: v_r,
            v_t_mps: v_t,
            f: v_r / v_t,
            f_dot: (v_r_dot * v_t - v_r * v_t_dot) / (v_t * v_t),
            k_y: v_t / (a_m * n),
            k_y_dot: v_t_dot / (a_m * n),
            n_rad_s: n,
            omega_rad_s: hn / (rn * rn),
        })
    }
}

/// The linear map of ROE to curvilinear RTN position (rows 0-2) and its rate (rows 3-5), with
/// the chaser corrections of step 2 of the module doc. `L` such that `[p; p_dot] = L roe`.
pub fn curvilinear_matrix(g: &ChaserGeometry) -> Mat6 {
    let (s, c) = g.u_rad.sin_cos();
    let n = g.n_rad_s;
    let mut l = Matrix6::zeros();
    // y = k_y dl + 2 (dex s - dey c)
    l[(1, 1)] = g.k_y;
    l[(1, 2)] = 2.0 * s;
    l[(1, 3)] = -2.0 * c;
    // x = da - dex c - dey s + f k_y dl
    l[(0, 0)] = 1.0;
    l[(0, 1)] = g.f * g.k_y;
    l[(0, 2)] = -c;
    l[(0, 3)] = -s;
    // z = dix s - diy c
    l[(2, 4)] = s;
    l[(2, 5)] = -c;
    // y_dot = k_y_dot dl + k_y dl_dot + 2 n (dex c + dey s), dl_dot = -1.5 n da
    l[(4, 0)] = -1.5 * n * g.k_y;
    l[(4, 1)] = g.k_y_dot;
    l[(4, 2)] = 2.0 * n * c;
    l[(4, 3)] = 2.0 * n * s;
    // x_dot = n (dex s - dey c) + d/dt (f k_y dl)
    let fk_dot = g.f_dot * g.k_y + g.f * g.k_y_dot;
    l[(3, 0)] = -1.5 * n * g.f * g.k_y;
    l[(3, 1)] = fk_dot;
    l[(3, 2)] = n * s;
    l[(3, 3)] = -n * c;
    // z_dot = n (dix c + diy s)
    l[(5, 4)] = n * c;
    l[(5, 5)] = n * s;
    l
}

/// Curvilinear position (radial, arc, arc) about the chaser radius `rc` to Cartesian RTN, m.
pub fn curvilinear_to_cartesian(p: &Vec3, rc: f64) -> Vec3 {
    let rho = rc + p[0];
    let (st, ct) = (p[1] / rc).sin_cos();
    let (sp, cp) = (p[2] / rc).sin_cos();
    Vec3::new(rho * cp * ct - rc, rho * cp * st, rho * sp)
}

/// Inverse of [`curvilinear_to_cartesian`].
pub fn cartesian_to_curvilinear(x: &Vec3, rc: f64) -> Vec3 {
    let q = Vec3::new(rc + x[0], x[1], x[2]);
    let rho = q.norm();
    Vec3::new(rho - rc, rc * x[1].atan2(rc + x[0]), rc * (x[2] / rho).clamp(-1.0, 1.0).asin())
}

/// Jacobian of [`curvilinear_to_cartesian`] with respect to `p`.
pub fn curvilinear_jacobian(p: &Vec3, rc: f64) -> Mat3 {
    let rho = rc + p[0];
    let (st, ct) = (p[1] / rc).sin_cos();
    let (sp, cp) = (p[2] / rc).sin_cos();
    let k = rho / rc;
    Mat3::new(
        cp * ct, -k * cp * st, -k * sp * ct,
        cp * st, k * cp * ct, -k * sp * st,
        sp, 0.0, k * cp,
    )
}

/// ROE to the Cartesian RTN relative state: position (m) and its rate in the rotating frame
/// (m/s), as the spec defines `r_rtn` and `v_rtn`.
pub fn roe_to_rtn(roe: &Roe, g: &ChaserGeometry) -> (Vec3, Vec3) {
    let s = curvilinear_matrix(g) * roe;
    let p = Vec3::new(s[0], s[1], s[2]);
    let pd = Vec3::new(s[3], s[4], s[5]);
    let rc = g.radius_m;
    let r = curvilinear_to_cartesian(&p, rc);
    // The rate of a map that also moves with the chaser's radius (rc_dot = v_r): a central
    // difference over `h` seconds is exact for the quadratic terms and costs two evaluations.
    let h = 1.0;
    let rp = curvilinear_to_cartesian(&(p + h * pd), rc + h * g.v_r_mps);
    let rm = curvilinear_to_cartesian(&(p - h * pd), rc - h * g.v_r_mps);
    (r, (rp - rm) / (2.0 * h))
}

/// Cartesian RTN position of the ROE and its Jacobian (3 x 6) with respect to the ROE.
pub fn roe_to_position(roe: &Roe, g: &ChaserGeometry) -> (Vec3, Matrix3x6<f64>) {
    let l = curvilinear_matrix(g);
    let l3: Matrix3x6<f64> = l.fixed_rows::<3>(0).into_owned();
    let p = l3 * roe;
    let d = curvilinear_jacobian(&p, g.radius_m);
    (curvilinear_to_cartesian(&p, g.radius_m), d * l3)
}

/// Inverse of [`roe_to_rtn`]: the ROE of a Cartesian RTN relative state (m, m/s).
///
/// Returns `None` when the linear map is singular (it is not for any orbit the geometry accepts).
pub fn rtn_to_roe(r_rtn: &Vec3, v_rtn: &Vec3, g: &ChaserGeometry) -> Option<Roe> {
    let rc = g.radius_m;
    let p = cartesian_to_curvilinear(r_rtn, rc);
    let h = 1.0;
    let pp = cartesian_to_curvilinear(&(r_rtn + h * v_rtn), rc + h * g.v_r_mps);
    let pm = cartesian_to_curvilinear(&(r_rtn - h * v_rtn), rc - h * g.v_r_mps);
    let pd = (pp - pm) / (2.0 * h);
    let s = Vec6::new(p[0], p[1], p[2], pd[0], pd[1], pd[2]);
    curvilinear_matrix(g).try_inverse().map(|li| li * s)
}

/// The plain linear map of D'Amico (2010) from ROE to RTN position / a and velocity / (a n) for
/// a circular chaser orbit, the reference the tests compare [`curvilinear_matrix`] against.
pub fn damico_linear(roe: &Roe, u: f64) -> (Vec3, Vec3) {
    let (s, c) = u.sin_cos();
    let (da, dl, dex, dey, dix, diy) = (roe[0], roe[1], roe[2], roe[3], roe[4], roe[5]);
    (
        Vec3::new(da - dex * c - dey * s, dl + 2.0 * (dex * s - dey * c), dix * s - diy * c),
        Vec3::new(dex * s - dey * c, -1.5 * da + 2.0 * (dex * c + dey * s), dix * c + diy * s),
    )
}

/// Closed-form inverse of [`damico_linear`] (position / a, velocity / (a n) in, ROE / a out).
pub fn damico_linear_inverse(x: &Vec3, xd: &Vec3, u: f64) -> Roe {
    let (s, c) = u.sin_cos();
    let da = 2.0 * xd[1] + 4.0 * x[0];
    let cc = 2.0 * xd[1] + 3.0 * x[0];
    let ss = xd[0];
    Vec6::new(
        da,
        x[1] - 2.0 * ss,
        cc * c + ss * s,
        cc * s - ss * c,
        x[2] * s + xd[2] * c,
        -x[2] * c + xd[2] * s,
    )
}

/// State transition of the ROE over `dt_s` with the secular effects of J2 (near-circular chaser,
/// Koenig, Guffanti and D'Amico 2017): the Keplerian drift `-1.5 n da` and J2's drifts of
/// `dlambda` and `diy` and the rotation of `de` at the rate of the argument of perigee.
pub fn stm_j2(a_m: f64, inclination_rad: f64, dt_s: f64) -> Mat6 {
    let n = (MU_EARTH / (a_m * a_m * a_m)).sqrt();
    let kappa = 0.75 * J2_EARTH * R_EARTH * R_EARTH * MU_EARTH.sqrt() / a_m.powf(3.5);
    let (si, ci) = inclination_rad.sin_cos();
    let p = 3.0 * ci * ci - 1.0;
    let q = 5.0 * ci * ci - 1.0;
    let s2 = 2.0 * si * ci;
    let (sw, cw) = (kappa * q * dt_s).sin_cos();
    let mut m = Mat6::identity();
    m[(1, 0)] = (-1.5 * n - 7.0 * kappa * p) * dt_s;
    m[(1, 4)] = -7.0 * kappa * s2 * dt_s;
    m[(2, 2)] = cw;
    m[(2, 3)] = -sw;
    m[(3, 2)] = sw;
    m[(3, 3)] = cw;
    m[(5, 0)] = 3.5 * kappa * s2 * dt_s;
    m[(5, 4)] = 2.0 * kappa * si * si * dt_s;
    m
}

/// Longest integration step of [`stm_numerical`], s (RK4; the phase error over a day at this step
/// is below 1e-6 rad).
pub const STM_MAX_STEP_S: f64 = 30.0;
/// Most integration steps of one [`stm_numerical`] call (a longer interval takes longer steps).
pub const STM_MAX_STEPS: usize = 20_000;

/// Gravity gradient `d gravity_j2 / d r` (central differences over 10 m), 1/s^2.
fn gravity_gradient(r: &Vec3) -> Mat3 {
    let h = 10.0;
    let mut g = Mat3::zeros();
    for k in 0..3 {
        let mut d = Vec3::zeros();
        d[k] = h;
        g.set_column(k, &((gravity_j2(&(r + d)) - gravity_j2(&(r - d))) / (2.0 * h)));
    }
    g
}

/// The chaser's J2000 position and velocity from its geometry.
fn chaser_state(g: &ChaserGeometry) -> (Vec3, Vec3) {
    let ct = g.dcm_rtn_from_j2000.transpose();
    (ct * Vec3::new(g.radius_m, 0.0, 0.0), ct * Vec3::new(g.v_r_mps, g.v_t_mps, 0.0))
}

/// `d (relative J2000 state) / d ROE` at zero separation for the chaser geometry `g` (the ROE map
/// of [`roe_to_rtn`] linearised there, then the spec's RTN-to-J2000 convention).
fn roe_to_j2000_jacobian(g: &ChaserGeometry) -> Mat6 {
    let c = g.dcm_rtn_from_j2000;
    let ct = c.transpose();
    let w = Vec3::new(0.0, 0.0, g.omega_rad_s).cross_matrix();
    let mut t = Mat6::zeros();
    t.fixed_view_mut::<3, 3>(0, 0).copy_from(&ct);
    t.fixed_view_mut::<3, 3>(3, 3).copy_from(&ct);
    t.fixed_view_mut::<3, 3>(3, 0).copy_from(&(ct * w));
    t * curvilinear_matrix(g)
}

/// State transition of the ROE from the chaser geometry `g0` to `g1`, `dt_s` later, from the
/// linearised relative dynamics in the full J2 field (`d2 dr/dt2 = G(r_c) dr`, `G` the gravity
/// gradient along the chaser's J2 arc from `g0`), integrated by RK4: the J2 short-period
/// effects of the relative elements, which [`stm_j2`] (secular only) leaves out, are in it (with
/// an e/i separation of 300-400 m they are 0.3-1 m, several arcsec at 10 km, and biased the
/// range of an angles-only fit by 2 %). `None` if `g1`'s map is singular.
pub fn stm_numerical(g0: &ChaserGeometry, g1: &ChaserGeometry, dt_s: f64) -> Option<Mat6> {
    let m_in = roe_to_j2000_jacobian(g0);
    let m_out = roe_to_j2000_jacobian(g1).try_inverse()?;
    if !(dt_s > 0.0 && dt_s.is_finite()) {
        return Some(m_out * m_in);
    }
    let steps = ((dt_s / STM_MAX_STEP_S).ceil() as usize).clamp(1, STM_MAX_STEPS);
    let h = dt_s / steps as f64;
    let (mut r, mut v) = chaser_state(g0);
    // phi = [[A], [B]] (position rows, velocity rows); d/dt A = B, d/dt B = G A.
    let mut a = nalgebra::Matrix3x6::<f64>::zeros();
    let mut b = nalgebra::Matrix3x6::<f64>::zeros();
    a.fixed_view_mut::<3, 3>(0, 0).fill_with_identity();
    b.fixed_view_mut::<3, 3>(0, 3).fill_with_identity();
    for _ in 0..steps {
        let g1s = gravity_gradient(&r);
        let (k1r, k1v, k1a, k1b) = (v, gravity_j2(&r), b, g1s * a);
        let r2 = r + 0.5 * h * k1r;
        let g2s = gravity_gradient(&r2);
        let (k2r, k2v) = (v + 0.5 * h * k1v, gravity_j2(&r2));
        let (k2a, k2b) = (b + 0.5 * h * k1b, g2s * (a + 0.5 * h * k1a));
        let r3 = r + 0.5 * h * k2r;
        let g3s = gravity_gradient(&r3);
        let (k3r, k3v) = (v + 0.5 * h * k2v, gravity_j2(&r3));
        let (k3a, k3b) = (b + 0.5 * h * k2b, g3s * (a + 0.5 * h * k2a));
        let r4 = r + h * k3r;
        let g4s = gravity_gradient(&r4);
        let (k4r, k4v) = (v + h * k3v, gravity_j2(&r4));
        let (k4a, k4b) = (b + h * k3b, g4s * (a + h * k3a));
        r += h / 6.0 * (k1r + 2.0 * k2r + 2.0 * k3r + k4r);
        v += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        a += h / 6.0 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a);
        b += h / 6.0 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b);
    }
    let mut phi = Mat6::zeros();
    phi.fixed_view_mut::<3, 6>(0, 0).copy_from(&a);
    phi.fixed_view_mut::<3, 6>(3, 0).copy_from(&b);
    Some(m_out * phi * m_in)
}

/// Gauss variational equations (near circular): the change of the target-minus-chaser ROE (m) by
/// a chaser impulse `dv_rtn` (m/s) at argument of latitude `u`, as the matrix `B` (6 x 3) with
/// `d_roe = B dv_rtn`. The chaser's burn moves the relative elements the other way.
pub fn impulse_matrix(u_rad: f64, n_rad_s: f64) -> nalgebra::Matrix6x3<f64> {
    let (s, c) = u_rad.sin_cos();
    let k = -1.0 / n_rad_s;
    nalgebra::Matrix6x3::new(
        0.0, 2.0 * k, 0.0,
        -2.0 * k, 0.0, 0.0,
        s * k, 2.0 * c * k, 0.0,
        -c * k, 2.0 * s * k, 0.0,
        0.0, 0.0, c * k,
        0.0, 0.0, s * k,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn circular_state(a: f64, inc: f64, u: f64) -> (Vec3, Vec3) {
        let v = (MU_EARTH / a).sqrt();
        let (su, cu) = u.sin_cos();
        let (si, ci) = inc.sin_cos();
        // RAAN 0: node along x.
        let r = a * Vec3::new(cu, su * ci, su * si);
        let vv = v * Vec3::new(-su, cu * ci, cu * si);
        (r, vv)
    }

    fn geom(u: f64) -> ChaserGeometry {
        let a = 7128137.0;
        let (r, v) = circular_state(a, 98.4f64.to_radians(), u);
        ChaserGeometry::new(&r, &v, a).unwrap()
    }

    #[test]
    fn geometry_of_circular_orbit_has_no_flight_path_angle() {
        let g = geom(0.7);
        assert!((g.u_rad - 0.7).abs() < 1e-12);
        assert!(g.f.abs() < 1e-12);
        assert!((g.k_y - 1.0).abs() < 1e-12);
        assert!((g.inclination_rad - 98.4f64.to_radians()).abs() < 1e-12);
        let dcm = g.dcm_rtn_from_j2000;
        assert!((dcm * dcm.transpose() - Mat3::identity()).norm() < 1e-12);
    }

    #[test]
    fn curvilinear_matrix_is_damico_map_on_circular_orbit() {
        let g = geom(1.3);
        let roe = Vec6::new(120.0, 30000.0, -200.0, 250.0, 300.0, -150.0);
        let s = curvilinear_matrix(&g) * roe;
        let (p, v) = damico_linear(&roe, 1.3);
        for k in 0..3 {
            assert!((s[k] - p[k]).abs() < 1e-6);
            // f_dot is not zero: J2's radial pull makes a circular-velocity state non-circular
            // (up to 2e-2 m/s^2 near the poles: 2.7e-6 /s of f_dot, 0.07 m/s at 25 km ahead)
            assert!((s[k + 3] - v[k] * g.n_rad_s).abs() < 0.1, "{k}: {} {}", s[k + 3], v[k]);
        }
    }

    #[test]
    fn damico_map_and_closed_form_inverse_agree() {
        let roe = Vec6::new(1e-5, 4e-3, -3e-5, 2e-5, 4e-5, -1e-5);
        for u in [0.0, 0.5, 2.0, -2.5] {
            let (x, xd) = damico_linear(&roe, u);
            let back = damico_linear_inverse(&x, &xd, u);
            assert!((back - roe).norm() < 1e-15, "{u}");
        }
    }

    #[test]
    fn rtn_to_roe_inverts_roe_to_rtn() {
        let roe = Vec6::new(80.0, -25000.0, 150.0, -300.0, 200.0, 400.0);
        for u in [0.1, 1.7, 3.0, -1.0] {
            let g = geom(u);
            let (r, v) = roe_to_rtn(&roe, &g);
            let back = rtn_to_roe(&r, &v, &g).unwrap();
            assert!((back - roe).norm() < 1e-4, "{u}: {back} vs {roe}");
        }
    }

    #[test]
    fn curvilinear_round_trip_and_jacobian() {
        let p = Vec3::new(120.0, 30000.0, -400.0);
        let rc = 7.1e6;
        let x = curvilinear_to_cartesian(&p, rc);
        assert!((cartesian_to_curvilinear(&x, rc) - p).norm() < 1e-7);
        // the curvature: about y^2 / (2 rc) of radial drop at 30 km
        assert!(((x[0] - p[0]) + 30000.0f64.powi(2) / (2.0 * rc)).abs() < 0.1);
        let j = curvilinear_jacobian(&p, rc);
        for k in 0..3 {
            let mut d = Vec3::zeros();
            d[k] = 1e-3;
            let num = (curvilinear_to_cartesian(&(p + d), rc) - curvilinear_to_cartesian(&(p - d), rc)) / 2e-3;
            assert!((num - j.column(k)).norm() < 1e-5);
        }
    }

    #[test]
    fn position_jacobian_matches_finite_differences() {
        let g = geom(0.4);
        let roe = Vec6::new(80.0, -25000.0, 150.0, -300.0, 200.0, 400.0);
        let (_, j) = roe_to_position(&roe, &g);
        for k in 0..6 {
            let mut d = Vec6::zeros();
            d[k] = 1e-2;
            let num = (roe_to_position(&(roe + d), &g).0 - roe_to_position(&(roe - d), &g).0) / 2e-2;
            assert!((num - j.column(k)).norm() < 1e-6);
        }
    }

    #[test]
    fn stm_composes_and_keeps_keplerian_drift() {
        let a = 7128137.0;
        let i = 98.4f64.to_radians();
        let p = stm_j2(a, i, 1000.0) * stm_j2(a, i, 2000.0);
        assert!((p - stm_j2(a, i, 3000.0)).norm() < 1e-9);
        let n = (MU_EARTH / a.powi(3)).sqrt();
        let m = stm_j2(a, i, 100.0);
        // J2 changes the drift by about 1e-3 of the Keplerian one at 750 km
        assert!((m[(1, 0)] / (-1.5 * n * 100.0) - 1.0).abs() < 3e-3);
    }

    #[test]
    fn impulse_tangential_changes_da_by_two_dv_over_n() {
        let b = impulse_matrix(0.3, 1e-3);
        let d = b * Vec3::new(0.0, 0.01, 0.0);
        assert!((d[0] + 20.0).abs() < 1e-12); // the target's da falls when the chaser speeds up
    }

    /// Both orbits integrated nonlinearly in the J2 field (RK4, 1 s), for the tests.
    fn integrate_pair(y: &mut [Vec3; 4], dt: f64) {
        let steps = dt.round() as usize;
        let h = dt / steps as f64;
        for _ in 0..steps {
            for (ri, vi) in [(0usize, 1usize), (2, 3)] {
                let (r, v) = (y[ri], y[vi]);
                let k1 = (v, gravity_j2(&r));
                let k2 = (v + 0.5 * h * k1.1, gravity_j2(&(r + 0.5 * h * k1.0)));
                let k3 = (v + 0.5 * h * k2.1, gravity_j2(&(r + 0.5 * h * k2.0)));
                let k4 = (v + h * k3.1, gravity_j2(&(r + h * k3.0)));
                y[ri] = r + h / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
                y[vi] = v + h / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
            }
        }
    }

    #[test]
    fn numerical_stm_follows_two_orbits_integrated_in_the_j2_field() {
        // 12 km ahead with a 300/400 m e/i ellipse and 40 m of da, over two orbits in steps of
        // 30 s: the chained transition against the nonlinear integration of both orbits.
        let a = 7128137.0;
        let (r, v) = circular_state(a, 98.0f64.to_radians(), 0.4);
        let g0 = ChaserGeometry::new(&r, &v, a).unwrap();
        let roe0 = Vec6::new(40.0, 12000.0, -150.0, 260.0, 100.0, 390.0);
        let (pr, pv) = roe_to_rtn(&roe0, &g0);
        let ct = g0.dcm_rtn_from_j2000.transpose();
        let w = Vec3::new(0.0, 0.0, g0.omega_rad_s);
        let mut y = [r, v, r + ct * pr, v + ct * (pv + w.cross(&pr))];
        let mut x = roe0;
        let mut x_sec = roe0;
        let mut g = g0;
        let n_steps = 2 * 200;
        for _ in 0..n_steps {
            integrate_pair(&mut y, 30.0);
            let g1 = ChaserGeometry::new(&y[0], &y[1], a).unwrap();
            x = stm_numerical(&g, &g1, 30.0).unwrap() * x;
            x_sec = stm_j2(a, g1.inclination_rad, 30.0) * x_sec;
            g = g1;
        }
        let c = g.dcm_rtn_from_j2000;
        let rel = c * (y[2] - y[0]);
        let (p_num, _) = roe_to_position(&x, &g);
        let (p_sec, _) = roe_to_position(&x_sec, &g);
        let err_num = (p_num - rel).norm();
        let err_sec = (p_sec - rel).norm();
        // 0.65 m, along-track: second-order terms of a transition linearised at zero
        // separation (the equivalent of 0.03 m of da over the two orbits)
        assert!(err_num < 1.0, "numerical transition off by {err_num} m");
        // the secular model misses the short-period J2 terms of the e/i ellipse: 14 m
        assert!(err_sec > 10.0 * err_num, "secular {err_sec} m vs numerical {err_num} m");
    }

    #[test]
    fn numerical_stm_of_no_time_is_identity_and_of_the_secular_size() {
        let a = 7128137.0;
        let (r, v) = circular_state(a, 98.4f64.to_radians(), 1.1);
        let g = ChaserGeometry::new(&r, &v, a).unwrap();
        assert!((stm_numerical(&g, &g, 0.0).unwrap() - Mat6::identity()).norm() < 1e-9);
        let n = (MU_EARTH / (a * a * a)).sqrt();
        let m = stm_numerical(&g, &g, 1e-9).unwrap();
        assert!((m - Mat6::identity()).norm() < 1e-6);
        // over an orbit, the Keplerian drift of dlambda per da dominates as in the secular model
        let (mut y, mut gg) = ([r, v, r, v], g);
        let mut phi = Mat6::identity();
        for _ in 0..200 {
            integrate_pair(&mut y, 30.0);
            let g1 = ChaserGeometry::new(&y[0], &y[1], a).unwrap();
            phi = stm_numerical(&gg, &g1, 30.0).unwrap() * phi;
            gg = g1;
        }
        assert!((phi[(1, 0)] / (-1.5 * n * 6000.0) - 1.0).abs() < 0.02, "{}", phi[(1, 0)]);
    }

    #[test]
    fn geometry_rejects_bad_states() {
        let a = 7.1e6;
        assert!(ChaserGeometry::new(&Vec3::new(f64::NAN, 0.0, 0.0), &Vec3::y(), a).is_err());
        assert!(ChaserGeometry::new(&Vec3::new(1.0, 0.0, 0.0), &Vec3::y(), a).is_err());
        let r = Vec3::new(a, 0.0, 0.0);
        assert!(ChaserGeometry::new(&r, &Vec3::new(7000.0, 0.0, 0.0), a).is_err());
        assert!(ChaserGeometry::new(&r, &Vec3::new(0.0, 7000.0, 0.0), -1.0).is_err());
    }
}
