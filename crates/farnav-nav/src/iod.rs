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
//! allocates its normal matrix, whose size depends on the number of maneuvers. The filter's
//! update between attempts does not allocate.

use crate::filter::{gnomonic, tangent_basis, NavConfig};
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
    /// Known maneuvers' contribution to the ROE at `t` (scratch of an attempt).
    c: Vec6,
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

impl Iod {
    /// Buffers for `cap_meas` lines of sight and `cap_mans` maneuvers.
    pub fn new(cap_meas: usize, cap_mans: usize) -> Self {
        Self {
            meas: Vec::with_capacity(cap_meas),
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
        self.meas.push(Meas { t, m: *m_rtn, g: *g, phi: *phi, c: Vec6::zeros() });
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
        let mut any_c = false;
        for k in 0..n {
            let mk = self.meas[k];
            let mut c = Vec6::zeros();
            for man in self.mans.iter().filter(|mm| mm.t <= mk.t) {
                c += mk.phi * (man.bi * man.dv);
            }
            any_c |= c.norm() > 0.0;
            self.meas[k].c = c;
        }
        let mut best: Option<Fit> = None;
        let consider = |best: &mut Option<Fit>, x: Vec6, warm: bool| {
            if let Some(fit) = self.gauss_newton(x, cfg, warm) {
                if best.as_ref().is_none_or(|b| fit.cost < b.cost) {
                    *best = Some(fit);
                }
            }
        };
        if let Some(x) = self.last_x0.filter(|_| with_prior) {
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
            let (x_lin, x_null) = self.linear_solution()?;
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

    /// The least-squares solution of the linear system (meaningful with maneuvers) and the
    /// direction of its homogeneous part's smallest singular value.
    fn linear_solution(&self) -> Option<(Vec6, Vec6)> {
        let mut nrm = Mat6::zeros();
        let mut rhs = Vec6::zeros();
        for mk in &self.meas {
            let phi = mk.phi * self.phi0_inv;
            let l = curvilinear_matrix(&mk.g);
            let l3 = l.fixed_rows::<3>(0);
            let (e1, e2) = tangent_basis(&mk.m);
            for e in [e1, e2] {
                let row = e.transpose() * l3 * phi;
                let b = -(e.transpose() * l3 * mk.c)[(0, 0)];
                nrm += row.transpose() * row;
                rhs += row.transpose() * b;
            }
        }
        let eig = nalgebra::SymmetricEigen::new(nrm);
        let kmin = eig.eigenvalues.imin();
        let mut null: Vec6 = eig.eigenvectors.column(kmin).into_owned();
        // The direction that puts the target along the lines of sight, not behind the chaser.
        let mut side = 0.0;
        for mk in &self.meas {
            let phi = mk.phi * self.phi0_inv;
            let l = curvilinear_matrix(&mk.g);
            side += (l.fixed_rows::<3>(0) * phi * null).dot(&mk.m);
        }
        if side < 0.0 {
            null = -null;
        }
        let lin = nrm.cholesky().map(|c| c.solve(&rhs)).unwrap_or(null);
        Some((lin, null))
    }

    /// Gauss-Newton from `x` on the gnomonic residuals, with the maneuvers' execution errors as
    /// parameters beside the elements at the batch epoch (a batch that took the maneuvers as
    /// exact would fix the range to better than their execution allows). A `warm` start (the
    /// last solution) cuts outliers from the first iteration, a cold one from the fourth.
    fn gauss_newton(&self, x: Vec6, cfg: &NavConfig, warm: bool) -> Option<Fit> {
        let sig = cfg.sigma_los_rad();
        let w = 1.0 / (sig * sig);
        let cut2 = cfg.iod_outlier_sigma * cfg.iod_outlier_sigma;
        let m = self.mans.len();
        let np = 6 + 3 * m;
        let mut params = nalgebra::DVector::<f64>::zeros(np);
        params.fixed_rows_mut::<6>(0).copy_from(&x);
        let mut jac = nalgebra::DMatrix::<f64>::zeros(2, np);
        let mut result: Option<Fit> = None;
        for it in 0..cfg.iod_max_iterations {
            let x0: Vec6 = params.fixed_rows::<6>(0).into_owned();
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
                let (p, _) = roe_to_position(&roe, &mk.g);
                let rho = p.norm();
                if !(rho > 1.0) {
                    cost += cut2;
                    continue;
                }
                let u0 = p / rho;
                let (e1, e2) = tangent_basis(&u0);
                let dm = u0.dot(&mk.m);
                let Some((_, h)) = gnomonic(&roe, &mk.g, &u0, &e1, &e2).filter(|_| dm > 0.05) else {
                    cost += cut2;
                    continue;
                };
                let y = Vector2::new(e1.dot(&mk.m), e2.dot(&mk.m)) / dm;
                let r2 = y.norm_squared() * w;
                if (warm || it >= 3) && r2 > cut2 {
                    cost += cut2;
                    continue;
                }
                cost += r2.min(cut2);
                used += 1;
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
