//! Initial relative orbit determination without a prior: a batch over the first orbit(s) of
//! lines of sight and known maneuvers.
//!
//! The ROE at the first line of sight's time, `x0`, are fitted to all collected lines of sight by
//! Gauss-Newton on the filter's own measurement model (gnomonic angles, its numerical J2 state transition,
//! maneuvers by the Gauss equations). Starting points:
//! - the linear solution: each line of sight `m` gives two equations `e . (L Phi x0 + c) = 0`
//!   for the two directions `e` normal to `m` (`L` the linear ROE map, `Phi` the state
//!   transition, `c` the known maneuvers' contribution). With maneuvers the system is
//!   inhomogeneous and fixes the scale (the range) through their known delta-v;
//! - the null direction of the homogeneous system scaled to a grid of ranges, whose scale only
//!   the curvature and J2 can fix (weakly: Woffinden and Geller 2009).
//!
//! Both are trimmed of gross outliers (lines of sight beyond `iod_outlier_sigma` times the
//! robust scale of the residuals, a median), and a cold Gauss-Newton cuts at that scale from its
//! first iteration: a cluster of lines of sight degrees off at the start (paper mode's camera
//! mount before star identification converges) would otherwise pull the start away and hold
//! the batch back for hours.
//!
//! The maneuvers' execution errors are parameters of the fit beside `x0`, with the commanded
//! execution covariance as their prior; a prior state (`target_prior`) enters as an information
//! term on `x0`.
//!
//! The best fit is handed to the filter once the data span an orbit, its range is determined to
//! `iod_max_rel_sigma_range` and its residuals fit the noise. Until then the filter reports
//! `initialising`. After that (and from the start with a prior) the batch is rerun every
//! `iod_prior_interval_s`, warm-started, and re-anchors the filter. A full buffer keeps the first
//! lines of sight and ends the re-anchoring (the EKF goes on alone).
//!
//! Allocation: the buffers are sized at construction; an attempt (at most one per interval)
//! allocates its normal matrix, whose size depends on the number of maneuvers, and the
//! residuals' scratch of the outlier trimming. The filter's update between attempts does not
//! allocate.

use crate::filter::{tangent_basis, NavConfig};
use crate::roe::{curvilinear_matrix, roe_to_position, ChaserGeometry};
use crate::{Mat3, Mat6, Vec3, Vec6};
use nalgebra::Vector2;

#[derive(Debug, Clone, Copy)]
struct Meas {
    t: f64,
    m: Vec3,
    g: ChaserGeometry,
    /// The filter's running ROE state transition at `t` (from its first call).
    phi: Mat6,
}

/// A line of sight's rows of the linear system (scratch of a cold attempt, beside [`Meas`]
/// so that the Gauss-Newton's pass over the lines of sight stays small).
#[derive(Debug, Clone, Copy)]
struct LinearRow {
    /// Linear map from the elements at the batch epoch to the curvilinear position at `t`.
    a: nalgebra::Matrix3x6<f64>,
    /// The known maneuvers' contribution to that position.
    b: Vec3,
}

#[derive(Debug, Clone, Copy)]
struct Man {
    t: f64,
    /// Commanded dv, m/s.
    dv: Vec3,
    /// Variance of its execution error per axis, (m/s)^2.
    var: f64,
    /// The Gauss matrix of the impulse (ROE change per m/s of chaser dv, RTN) carried back to the filter's first call by the inverse of its running state
    /// transition at `t`: `phi(t_k) bi` is the maneuver's effect at a later `t_k`.
    bi: nalgebra::Matrix6x3<f64>,
}

/// The batch's buffers (allocated once) and state.
#[derive(Debug, Clone)]
pub struct Iod {
    meas: Vec<Meas>,
    rows: Vec<LinearRow>,
    mans: Vec<Man>,
    cap_meas: usize,
    cap_mans: usize,
    closed: bool,
    last_attempt: f64,
    /// A-priori ROE, their information matrix, and their time (the batch epoch).
    prior: Option<(f64, Vec6, Mat6)>,
    /// The last solution at the batch epoch, the next attempt's starting point.
    last_x0: Option<Vec6>,
    /// A solution was accepted: later attempts re-anchor the filter from the last one.
    anchored: bool,
    /// Inverse of the running state transition at the batch epoch.
    phi0_inv: Mat6,
}

/// A batch solution propagated to the time of the attempt.
#[derive(Debug, Clone, Copy)]
pub struct Solution {
    /// ROE, m.
    pub x: Vec6,
    /// Covariance, m^2.
    pub p: Mat6,
    /// The solution meets the acceptance criteria (the filter may take over).
    pub accepted: bool,
}

/// A batch fit: truncated chi-square, parameters (elements at the epoch, then the execution
/// error of each maneuver, m/s), the Cholesky factor of the normal matrix, lines of sight used.
struct Fit {
    cost: f64,
    params: nalgebra::DVector<f64>,
    chol: nalgebra::Cholesky<f64, nalgebra::Dyn>,
    used: usize,
}

const RANGE_GRID_M: [f64; 7] = [500.0, 1500.0, 4000.0, 10000.0, 25000.0, 60000.0, 150000.0];

/// Rounds of the trimmed linear solution (each one solve of a 6 x 6 system).
const LINEAR_TRIM_ROUNDS: usize = 6;

/// Iterations of a cold Gauss-Newton whose outlier cut follows the residuals' robust scale.
const COLD_ITERATIONS: usize = 3;

/// Median of the norm of a 2-D standard normal deviate, sqrt(2 ln 2).
const MEDIAN_NORM_2D: f64 = 1.177_410_022_515_474_7;

/// A scale of 2-D residuals from their norms (reordered): the median over that of a 2-D
/// standard normal deviate, in the norms' unit. Gross outliers, while a minority, do not move
/// it (they are what the median ignores). Infinite when there are none.
fn robust_scale(norms: &mut [f64]) -> f64 {
    if norms.is_empty() {
        return f64::INFINITY;
    }
    for v in norms.iter_mut().filter(|v| !v.is_finite()) {
        *v = f64::INFINITY;
    }
    let mid = norms.len() / 2;
    let (_, med, _) = norms.select_nth_unstable_by(mid, f64::total_cmp);
    *med / MEDIAN_NORM_2D
}

/// The gnomonic residual of the line of sight `mk` against the elements `roe` at its time, and
/// its Jacobian with respect to them; `None` where the prediction is degenerate (on the chaser,
/// or more than 87 deg from the line of sight).
///
/// The plane is normal to the predicted direction itself, where the Jacobian of
/// `filter::gnomonic` reduces to the position's Jacobian projected on the plane's axes over the range.
fn gnomonic_residual(roe: &Vec6, mk: &Meas) -> Option<(Vector2<f64>, nalgebra::Matrix2x6<f64>)> {
    let (p, j) = roe_to_position(roe, &mk.g);
    let rho = p.norm();
    if !(rho > 1.0) {
        return None;
    }
    let u0 = p / rho;
    let (e1, e2) = tangent_basis(&u0);
    let dm = u0.dot(&mk.m);
    if !(dm > 0.05) {
        return None;
    }
    let mut h = nalgebra::Matrix2x6::zeros();
    h.set_row(0, &((e1.transpose() * j) / rho));
    h.set_row(1, &((e2.transpose() * j) / rho));
    Some((Vector2::new(e1.dot(&mk.m), e2.dot(&mk.m)) / dm, h))
}

/// The angle (rad, as its sine) between a predicted relative position `p` and the line of
/// sight `m`; infinite when `p` is on the chaser or behind it.
fn angle_off(p: &Vec3, m: &Vec3) -> f64 {
    let rho = p.norm();
    if !(rho > 1.0) || p.dot(m) <= 0.0 {
        return f64::INFINITY;
    }
    p.cross(m).norm() / rho
}

impl Iod {
    /// Buffers for `cap_meas` lines of sight and `cap_mans` maneuvers.
    pub fn new(cap_meas: usize, cap_mans: usize) -> Self {
        Self {
            meas: Vec::with_capacity(cap_meas),
            rows: Vec::with_capacity(cap_meas),
            mans: Vec::with_capacity(cap_mans),
            cap_meas,
            cap_mans,
            closed: false,
            last_attempt: f64::NEG_INFINITY,
            prior: None,
            last_x0: None,
            anchored: false,
            phi0_inv: Mat6::identity(),
        }
    }

    /// Make the batch start at the a-priori ROE `x` (m) with covariance `p` at time `t` (s).
    /// Returns false when the covariance is not positive definite.
    pub(crate) fn set_prior(&mut self, t: f64, x: &Vec6, p: &Mat6, phi: &Mat6) -> bool {
        match p.cholesky() {
            Some(c) => {
                self.phi0_inv = phi.try_inverse().unwrap_or_else(Mat6::identity);
                self.prior = Some((t, *x, c.inverse()));
                self.last_x0 = Some(*x);
                true
            }
            None => false,
        }
    }

    /// The batch epoch: the prior's time, else the first line of sight's.
    fn epoch(&self) -> f64 {
        match self.prior {
            Some((tp, _, _)) => tp,
            None => self.meas.first().map_or(0.0, |m| m.t),
        }
    }

    /// Lines of sight collected so far.
    pub fn len(&self) -> usize {
        self.meas.len()
    }

    /// True when no line of sight was collected.
    pub fn is_empty(&self) -> bool {
        self.meas.is_empty()
    }

    pub(crate) fn push_measurement(&mut self, t: f64, m_rtn: &Vec3, g: &ChaserGeometry, phi: &Mat6) {
        if self.closed || self.meas.len() >= self.cap_meas {
            return;
        }
        if self.meas.is_empty() && self.prior.is_none() {
            self.phi0_inv = phi.try_inverse().unwrap_or_else(Mat6::identity);
        }
        self.meas.push(Meas { t, m: *m_rtn, g: *g, phi: *phi });
    }

    pub(crate) fn push_maneuver(&mut self, t: f64, b: &nalgebra::Matrix6x3<f64>, dv: &Vec3, var: f64,
                                phi: &Mat6) {
        if (self.meas.is_empty() && self.prior.is_none()) || self.closed {
            return; // before the batch epoch: the batch estimates the elements after it
        }
        if self.mans.len() >= self.cap_mans {
            self.closed = true; // later lines of sight would need this maneuver: stop collecting
            return;
        }
        let bi = phi.try_inverse().unwrap_or_else(Mat6::identity) * b;
        self.mans.push(Man { t, dv: *dv, var, bi });
    }

    /// Try the batch at time `t_now` (the time of the last line of sight, geometry `g_now`);
    /// `now` skips the wait for the next interval (a filter locked out of its lines of sight).
    /// Returns the ROE and covariance at `t_now` when the batch is accepted.
    pub(crate) fn attempt(&mut self, t_now: f64, g_now: &ChaserGeometry, phi_now: &Mat6, cfg: &NavConfig,
                          now: bool) -> Option<Solution> {
        let n = self.meas.len();
        let with_prior = self.prior.is_some() || self.anchored;
        if n < if with_prior { 4 } else { cfg.iod_min_measurements } {
            return None;
        }
        let t0 = self.epoch();
        let interval = if with_prior { cfg.iod_prior_interval_s } else { cfg.iod_interval_s };
        if (!with_prior && t_now - t0 < cfg.iod_min_span_s)
            || (!now && t_now - self.last_attempt < interval) || self.closed || self.meas.len() >= self.cap_meas {
            return None;
        }
        self.last_attempt = t_now;
        let m = self.mans.len();
        let warm_start = self.last_x0.filter(|_| with_prior);
        let any_c = warm_start.is_none() && self.prepare_linear();
        let mut best: Option<Fit> = None;
        let consider = |best: &mut Option<Fit>, x: Vec6, warm: bool| {
            if let Some(fit) = self.gauss_newton(x, cfg, warm) {
                if best.as_ref().is_none_or(|b| fit.cost < b.cost) {
                    *best = Some(fit);
                }
            }
        };
        if let Some(x) = warm_start {
            consider(&mut best, x, true);
            // and from the prior itself when that fit is poor: a warm start that fell into a
            // wrong minimum (a false target taken early) would otherwise stay there
            let poor = best.as_ref().is_none_or(|b| {
                b.cost / ((2 * b.used).saturating_sub(6).max(1) as f64) > cfg.iod_max_chi2_dof
            });
            if let Some((_, xp, _)) = self.prior.filter(|(_, xp, _)| poor && *xp != x) {
                consider(&mut best, xp, false);
            }
        } else {
            let (x_lin, x_null) = self.linear_solution(cfg, any_c);
            if any_c {
                consider(&mut best, x_lin, false);
            }
            let l0 = curvilinear_matrix(&self.meas[0].g);
            let r0 = (l0.fixed_rows::<3>(0) * x_null).norm();
            if r0 > 0.0 {
                for rg in RANGE_GRID_M {
                    consider(&mut best, x_null * (rg / r0), false);
                }
            }
        }
        let fit = best?;
        let x0: Vec6 = fit.params.fixed_rows::<6>(0).into_owned();
        self.last_x0 = Some(x0);
        let dof = (2 * fit.used).saturating_sub(6).max(1) as f64;
        let fits = fit.used >= cfg.iod_min_measurements && fit.cost / dof <= cfg.iod_max_chi2_dof
            && t_now - t0 >= cfg.iod_min_span_s;
        if !fits && !with_prior {
            return None;
        }
        // Elements at t_now are linear in the parameters (x0 and the maneuvers' execution
        // errors): x = G p + const, so their covariance is G N^-1 G^T.
        let np = 6 + 3 * m;
        let phi = phi_now * self.phi0_inv;
        let mut g = nalgebra::DMatrix::<f64>::zeros(6, np);
        g.view_mut((0, 0), (6, 6)).copy_from(&phi);
        let mut x = phi * x0;
        for (j, man) in self.mans.iter().enumerate() {
            if man.t <= t_now {
                let pb = phi_now * man.bi;
                let dvj = Vec3::new(fit.params[6 + 3 * j], fit.params[7 + 3 * j], fit.params[8 + 3 * j]);
                x += pb * (man.dv + dvj);
                g.view_mut((0, 6 + 3 * j), (6, 3)).copy_from(&pb);
            }
        }
        let z = fit.chol.solve(&g.transpose());
        let pg = &g * z;
        let mut p = Mat6::from_fn(|i, j| pg[(i, j)]) * cfg.iod_covariance_inflation;
        p += cfg.process_noise(t_now - t0);
        let (pos, j) = roe_to_position(&x, g_now);
        let range = pos.norm();
        let uhat = pos / range;
        let pr: Mat3 = j * p * j.transpose();
        let sig = (uhat.transpose() * pr * uhat)[(0, 0)].max(0.0).sqrt();
        let accepted = fits && range > 1.0 && sig / range <= cfg.iod_max_rel_sigma_range;
        self.anchored |= accepted;
        if !(accepted || with_prior) || !(range > 1.0) {
            return None;
        }
        Some(Solution { x, p: 0.5 * (p + p.transpose()), accepted })
    }

    /// The rows of the linear system ([`LinearRow`]) for the lines of sight so far; true when
    /// known maneuvers contribute (the system is inhomogeneous).
    fn prepare_linear(&mut self) -> bool {
        let mut any_c = false;
        self.rows.clear();
        for mk in &self.meas {
            let mut c = Vec6::zeros();
            for man in self.mans.iter().filter(|mm| mm.t <= mk.t) {
                c += mk.phi * (man.bi * man.dv);
            }
            any_c |= c.norm() > 0.0;
            let l3 = curvilinear_matrix(&mk.g).fixed_rows::<3>(0).into_owned();
            self.rows.push(LinearRow { a: l3 * mk.phi * self.phi0_inv, b: l3 * c });
        }
        any_c
    }

    /// The least-squares solution of the linear system (meaningful with maneuvers) and the
    /// direction of its homogeneous part's smallest singular value, trimmed of gross outliers.
    ///
    /// Each round solves over the lines of sight kept so far, measures every line of sight's
    /// angle to its prediction by the better of the two solutions (the one whose residuals have
    /// the smaller robust scale, see [`robust_scale`]) and keeps those within
    /// `iod_outlier_sigma` of that scale (never less than of the noise). A cluster of lines of
    /// sight degrees off (the a-priori mount of paper mode before star identification
    /// converges) would otherwise pull the start, which the Gauss-Newton could not recover from.
    fn linear_solution(&self, cfg: &NavConfig, any_c: bool) -> (Vec6, Vec6) {
        let n = self.meas.len();
        let mut keep = vec![true; n];
        let mut ang_lin = vec![0.0; n];
        let mut ang_null = vec![0.0; n];
        let mut scratch = vec![0.0; n];
        let mut sol = self.solve_linear(&keep);
        for _ in 0..LINEAR_TRIM_ROUNDS {
            let (lin, null) = sol;
            for (k, (mk, lr)) in self.meas.iter().zip(&self.rows).enumerate() {
                ang_lin[k] = angle_off(&(lr.a * lin + lr.b), &mk.m);
                ang_null[k] = angle_off(&(lr.a * null), &mk.m);
            }
            scratch.copy_from_slice(&ang_lin);
            let s_lin = if any_c { robust_scale(&mut scratch) } else { f64::INFINITY };
            scratch.copy_from_slice(&ang_null);
            let s_null = robust_scale(&mut scratch);
            let (ang, scale) = if s_lin < s_null { (&ang_lin, s_lin) } else { (&ang_null, s_null) };
            if !scale.is_finite() {
                break;
            }
            let thr = cfg.iod_outlier_sigma * scale.max(cfg.sigma_los_rad());
            let mut changed = false;
            let mut kept = 0;
            for (kp, a) in keep.iter_mut().zip(ang.iter()) {
                let k_new = *a <= thr;
                changed |= k_new != *kp;
                *kp = k_new;
                kept += usize::from(k_new);
            }
            if !changed || kept < 6 {
                break;
            }
            sol = self.solve_linear(&keep);
        }
        sol
    }

    /// [`Self::linear_solution`] over the lines of sight `keep` marks.
    fn solve_linear(&self, keep: &[bool]) -> (Vec6, Vec6) {
        let mut nrm = Mat6::zeros();
        let mut rhs = Vec6::zeros();
        let kept = || self.meas.iter().zip(&self.rows).zip(keep).filter(|(_, k)| **k).map(|(r, _)| r);
        for (mk, lr) in kept() {
            let (e1, e2) = tangent_basis(&mk.m);
            for e in [e1, e2] {
                let row = e.transpose() * lr.a;
                nrm += row.transpose() * row;
                rhs -= row.transpose() * e.dot(&lr.b);
            }
        }
        let eig = nalgebra::SymmetricEigen::new(nrm);
        let kmin = eig.eigenvalues.imin();
        let mut null: Vec6 = eig.eigenvectors.column(kmin).into_owned();
        // The direction that puts the target along the lines of sight, not behind the chaser.
        let mut side = 0.0;
        for (mk, lr) in kept() {
            side += (lr.a * null).dot(&mk.m);
        }
        if side < 0.0 {
            null = -null;
        }
        let lin = nrm.cholesky().map(|c| c.solve(&rhs)).unwrap_or(null);
        (lin, null)
    }

    /// The gnomonic residual of the line of sight `mk` against the parameters `params`
    /// (elements at the epoch `x0`, then the maneuvers' execution errors) and its Jacobian with
    /// respect to the elements at `mk.t` (see [`gnomonic_residual`]).
    fn residual(&self, mk: &Meas, x0: &Vec6, params: &nalgebra::DVector<f64>)
        -> Option<(Vector2<f64>, nalgebra::Matrix2x6<f64>)> {
        let mut roe = mk.phi * (self.phi0_inv * x0);
        for (j, man) in self.mans.iter().enumerate() {
            if man.t <= mk.t {
                let dvj = Vec3::new(params[6 + 3 * j], params[7 + 3 * j], params[8 + 3 * j]);
                roe += mk.phi * (man.bi * (man.dv + dvj));
            }
        }
        gnomonic_residual(&roe, mk)
    }

    /// Gauss-Newton from `x` on the gnomonic residuals, with the maneuvers' execution errors as
    /// parameters beside the elements at the batch epoch (a batch that took the maneuvers as
    /// exact would fix the range to better than their execution allows).
    ///
    /// Lines of sight beyond `iod_outlier_sigma` are left out from the first iteration. A
    /// `warm` start (the last solution) measures them against the noise throughout; a cold one,
    /// whose residuals are still those of its starting point, for its first
    /// [`COLD_ITERATIONS`] against the larger of the noise and the residuals' robust scale
    /// (a cluster of gross outliers, a minority, does not move it), then against the noise.
    fn gauss_newton(&self, x: Vec6, cfg: &NavConfig, warm: bool) -> Option<Fit> {
        let sig = cfg.sigma_los_rad();
        let w = 1.0 / (sig * sig);
        let cut2 = cfg.iod_outlier_sigma * cfg.iod_outlier_sigma;
        let m = self.mans.len();
        let np = 6 + 3 * m;
        let mut params = nalgebra::DVector::<f64>::zeros(np);
        params.fixed_rows_mut::<6>(0).copy_from(&x);
        let mut jac = nalgebra::DMatrix::<f64>::zeros(2, np);
        let mut norms = Vec::with_capacity(self.meas.len());
        let mut result: Option<Fit> = None;
        for it in 0..cfg.iod_max_iterations {
            let x0: Vec6 = params.fixed_rows::<6>(0).into_owned();
            let thr2 = if warm || it >= COLD_ITERATIONS {
                cut2
            } else {
                norms.clear();
                norms.extend(self.meas.iter().map(|mk| {
                    self.residual(mk, &x0, &params).map_or(f64::INFINITY, |(y, _)| y.norm())
                }));
                let s = robust_scale(&mut norms) / sig;
                if s.is_finite() { cut2 * s.max(1.0).powi(2) } else { f64::INFINITY }
            };
            let mut nrm = nalgebra::DMatrix::<f64>::zeros(np, np);
            let mut rhs = nalgebra::DVector::<f64>::zeros(np);
            let mut cost = 0.0;
            let mut used = 0usize;
            for mk in &self.meas {
                let phi = mk.phi * self.phi0_inv;
                let mut roe = phi * x0;
                for (j, man) in self.mans.iter().enumerate() {
                    if man.t <= mk.t {
                        let dvj = Vec3::new(params[6 + 3 * j], params[7 + 3 * j], params[8 + 3 * j]);
                        roe += mk.phi * (man.bi * (man.dv + dvj));
                    }
                }
                let Some((y, h)) = gnomonic_residual(&roe, mk) else {
                    cost += cut2;
                    continue;
                };
                let r2 = y.norm_squared() * w;
                cost += r2.min(cut2);
                if r2 > thr2 {
                    continue;
                }
                used += usize::from(r2 <= cut2);
                jac.fill(0.0);
                jac.view_mut((0, 0), (2, 6)).copy_from(&(h * phi));
                for (j, man) in self.mans.iter().enumerate() {
                    if man.t <= mk.t {
                        let hb = (h * mk.phi) * man.bi;
                        jac.view_mut((0, 6 + 3 * j), (2, 3)).copy_from(&hb);
                    }
                }
                nrm.gemm_tr(w, &jac, &jac, 1.0);
                let yv = nalgebra::DVector::from_column_slice(y.as_slice());
                rhs.gemv_tr(w, &jac, &yv, 1.0);
            }
            for (j, man) in self.mans.iter().enumerate() {
                let info = 1.0 / man.var.max(1e-12);
                for k in 0..3 {
                    let i = 6 + 3 * j + k;
                    nrm[(i, i)] += info;
                    rhs[i] -= info * params[i];
                    cost += info * params[i] * params[i];
                }
            }
            if let Some((_, xp, info)) = &self.prior {
                let d = x0 - xp;
                cost += (d.transpose() * info * d)[(0, 0)];
                let mut blk = nrm.view_mut((0, 0), (6, 6));
                blk += info;
                let mut r6 = rhs.rows_mut(0, 6);
                r6 -= info * d;
            }
            let chol = nrm.cholesky()?;
            let dx = chol.solve(&rhs);
            if !dx.iter().all(|v| v.is_finite()) {
                return None;
            }
            // A step may not flip or more than double the scale: the angles constrain it weakly.
            let xn = x0.norm().max(1.0);
            let dn = dx.rows(0, 6).norm();
            let step = if dn > xn { dx * (xn / dn) } else { dx };
            let small = step.rows(0, 6).norm() < 1e-6 * xn;
            result = Some(Fit { cost, params: params.clone(), chol, used });
            params += step;
            if small {
                break;
            }
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::tests::run_with;
    use crate::filter::{Estimate, Status};

    fn first_estimate(out: &[(f64, Estimate, Vec3)]) -> Option<usize> {
        out.iter().position(|(_, e, _)| e.has_estimate)
    }

    #[test]
    fn batch_whose_first_lines_of_sight_are_seven_degrees_off_converges_and_rejects_them() {
        // 20 lines of sight at the start 6.8 deg off, all the same way (the a-priori camera mount
        // of paper mode): the batch starts at most one attempt later than without them (it has
        // those fewer lines of sight to fix the range with) and leaves them out.
        let bad = 20;
        let cfg = NavConfig::default();
        for maneuvers in [true, false] {
            let (_, clean) = run_with(cfg.clone(), false, maneuvers, 13, 12.0, 0);
            let (f, out) = run_with(cfg.clone(), false, maneuvers, 13, 12.0, bad);
            let first = first_estimate(&out).expect("no estimate");
            let first_clean = first_estimate(&clean).unwrap();
            let interval = (cfg.iod_interval_s / 30.0) as usize;
            assert!(first <= first_clean + interval, "maneuvers {maneuvers}: {first} vs {first_clean}");
            assert!(out[..first].iter().all(|(_, e, _)| e.status == Status::Initialising));
            let (_, e, p) = &out[first];
            let err = (e.range_m - p.norm()).abs() / p.norm();
            assert!(err < 0.05 && err < 3.0 * e.sigma_range_m / p.norm(), "range error {err}");
            // The batch's last solution, refitted: exactly the lines of sight off are cut.
            let iod = f.batch();
            let fit = iod.gauss_newton(iod.last_x0.unwrap(), &cfg, true).unwrap();
            let x0: Vec6 = fit.params.fixed_rows::<6>(0).into_owned();
            let cut = cfg.iod_outlier_sigma * cfg.sigma_los_rad();
            let off: Vec<usize> = (0..iod.len())
                .filter(|&k| iod.residual(&iod.meas[k], &x0, &fit.params).is_none_or(|(y, _)| y.norm() > cut))
                .collect();
            assert_eq!(off, (0..bad).collect::<Vec<_>>(), "maneuvers {maneuvers}");
            assert_eq!(fit.used, iod.len() - bad);
        }
    }

    #[test]
    fn robust_scale_ignores_a_minority_of_gross_outliers() {
        // Norms of 2-D unit normal deviates have the median sqrt(2 ln 2): a scale of 1.
        let mut noise = crate::filter::tests::Noise(99);
        let mut v: Vec<f64> = (0..2000).map(|_| noise.normal().hypot(noise.normal())).collect();
        let clean = robust_scale(&mut v.clone());
        assert!((clean - 1.0).abs() < 0.05, "{clean}");
        for x in v.iter_mut().take(600) {
            *x = 1e3;
        }
        v[700] = f64::NAN;
        assert!(robust_scale(&mut v) < 2.0);
        assert_eq!(robust_scale(&mut []), f64::INFINITY);
    }
}

#[cfg(test)]
mod jacobian_tests {
    use super::*;
    use crate::filter::gnomonic;
    use crate::filter::tests::geometry_at;

    #[test]
    fn gnomonic_residual_jacobian_is_the_filters_on_its_own_plane() {
        let g = geometry_at(1234.0);
        let roe = Vec6::new(30.0, 30000.0, 100.0, 300.0, -50.0, 400.0);
        let (p, _) = roe_to_position(&roe, &g);
        let u = p.normalize();
        let (e1, e2) = tangent_basis(&u);
        let m = (u + e1 * 1e-3 - e2 * 2e-3).normalize();
        let mk = Meas { t: 0.0, m, g, phi: Mat6::identity() };
        let (y, h) = gnomonic_residual(&roe, &mk).unwrap();
        let (_, h_ref) = gnomonic(&roe, &g, &u, &e1, &e2).unwrap();
        assert!((h - h_ref).norm() <= 1e-12 * h_ref.norm(), "{h} vs {h_ref}");
        let dm = u.dot(&m);
        assert!((y - Vector2::new(e1.dot(&m), e2.dot(&m)) / dm).norm() < 1e-15);
    }
}
