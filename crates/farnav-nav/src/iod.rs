//! Initial relative orbit determination without a prior: a batch over the first orbit(s) of
//! lines of sight and known maneuvers.
//!
//! The ROE at the first line of sight's time, `x0`, are fitted to all collected lines of sight by
//! Gauss-Newton on the filter's own measurement model (gnomonic angles, J2 state transition,
//! maneuvers by the Gauss equations). Starting points:
//! - the linear solution: each line of sight `m` gives two equations `e . (L Phi x0 + c) = 0`
//!   for the two directions `e` normal to `m` (`L` the linear ROE map, `Phi` the state
//!   transition, `c` the known maneuvers' contribution). With maneuvers the system is
//!   inhomogeneous and fixes the scale (the range) through their known delta-v;
//! - the null direction of the homogeneous system scaled to a grid of ranges, whose scale only
//!   the curvature and J2 can fix (weakly: Woffinden and Geller 2009).
//!
//! The best fit is handed to the filter once the data span an orbit, its range is determined to
//! `iod_max_rel_sigma_range` and its residuals fit the noise. Until then the filter reports
//! `initialising`. A full buffer keeps the first lines of sight (the batch epoch stays fixed).

use crate::filter::{gnomonic, tangent_basis, NavConfig};
use crate::roe::{curvilinear_matrix, roe_to_position, stm_j2, ChaserGeometry};
use crate::{Mat3, Mat6, Vec3, Vec6};
use nalgebra::{Matrix2, Vector2};

#[derive(Debug, Clone, Copy)]
struct Meas {
    t: f64,
    m: Vec3,
    g: ChaserGeometry,
    /// Known maneuvers' contribution to the ROE at `t` (scratch of an attempt).
    c: Vec6,
}

#[derive(Debug, Clone, Copy)]
struct Man {
    t: f64,
    d: Vec6,
    cov: Mat6,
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
        }
    }

    /// Make the batch start at the a-priori ROE `x` (m) with covariance `p` at time `t` (s).
    /// Returns false when the covariance is not positive definite.
    pub(crate) fn set_prior(&mut self, t: f64, x: &Vec6, p: &Mat6) -> bool {
        match p.cholesky() {
            Some(c) => {
                self.prior = Some((t, *x, c.inverse()));
                self.last_x0 = Some(*x);
                true
            }
            None => false,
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

    pub(crate) fn push_measurement(&mut self, t: f64, m_rtn: &Vec3, g: &ChaserGeometry) {
        if self.closed || self.meas.len() >= self.cap_meas {
            return;
        }
        self.meas.push(Meas { t, m: *m_rtn, g: *g, c: Vec6::zeros() });
    }

    pub(crate) fn push_maneuver(&mut self, t: f64, d: &Vec6, cov: &Mat6) {
        if (self.meas.is_empty() && self.prior.is_none()) || self.closed {
            return; // before the batch epoch: the batch estimates the elements after it
        }
        if self.mans.len() >= self.cap_mans {
            self.closed = true; // later lines of sight would need this maneuver: stop collecting
            return;
        }
        self.mans.push(Man { t, d: *d, cov: *cov });
    }

    /// Try the batch at time `t_now` (the time of the last line of sight, geometry `g_now`).
    /// Returns the ROE and covariance at `t_now` when the batch is accepted.
    pub(crate) fn attempt(&mut self, t_now: f64, g_now: &ChaserGeometry, cfg: &NavConfig)
        -> Option<Solution> {
        let n = self.meas.len();
        let with_prior = self.prior.is_some();
        if n < if with_prior { 4 } else { cfg.iod_min_measurements } {
            return None;
        }
        let t0 = match self.prior {
            Some((tp, _, _)) => tp,
            None => self.meas[0].t,
        };
        let interval = if with_prior { cfg.iod_prior_interval_s } else { cfg.iod_interval_s };
        if (!with_prior && t_now - t0 < cfg.iod_min_span_s) || t_now - self.last_attempt < interval {
            return None;
        }
        self.last_attempt = t_now;
        let a = cfg.semi_major_axis_m;
        let mut any_c = false;
        for k in 0..n {
            let mk = self.meas[k];
            let mut c = Vec6::zeros();
            for man in self.mans.iter().filter(|m| m.t <= mk.t) {
                c += stm_j2(a, mk.g.inclination_rad, mk.t - man.t) * man.d;
            }
            any_c |= c.norm() > 0.0;
            self.meas[k].c = c;
        }
        let mut best: Option<(f64, Vec6, Mat6, usize)> = None;
        let mut consider = |x: Vec6, me: &Self| {
            if let Some(fit) = me.gauss_newton(x, cfg, t0) {
                if best.as_ref().is_none_or(|b| fit.0 < b.0) {
                    best = Some(fit);
                }
            }
        };
        if let Some(x) = self.last_x0.filter(|_| with_prior) {
            consider(x, self);
        } else {
            let (x_lin, x_null) = self.linear_solution(cfg, t0)?;
            if any_c {
                consider(x_lin, self);
            }
            let l0 = curvilinear_matrix(&self.meas[0].g);
            let r0 = (l0.fixed_rows::<3>(0) * x_null).norm();
            if r0 > 0.0 {
                for rg in RANGE_GRID_M {
                    consider(x_null * (rg / r0), self);
                }
            }
        }
        let (cost, x0, n_inv, used) = best?;
        self.last_x0 = Some(x0);
        let dof = (2 * used).saturating_sub(6).max(1) as f64;
        let fits = used >= cfg.iod_min_measurements && cost / dof <= cfg.iod_max_chi2_dof
            && t_now - t0 >= cfg.iod_min_span_s;
        if !fits && !with_prior {
            return None;
        }
        // Elements and covariance at t_now: the batch's, the maneuvers' execution errors, and
        // the process noise over the span, all inflated for the model errors the batch ignores.
        let phi = stm_j2(a, g_now.inclination_rad, t_now - t0);
        let mut x = phi * x0;
        let mut p = phi * n_inv * phi.transpose() * cfg.iod_covariance_inflation;
        for man in self.mans.iter().filter(|m| m.t <= t_now) {
            let pm = stm_j2(a, g_now.inclination_rad, t_now - man.t);
            x += pm * man.d;
            p += pm * man.cov * pm.transpose();
        }
        p += cfg.process_noise(t_now - t0);
        let (pos, j) = roe_to_position(&x, g_now);
        let range = pos.norm();
        let uhat = pos / range;
        let pr: Mat3 = j * p * j.transpose();
        let sig = (uhat.transpose() * pr * uhat)[(0, 0)].max(0.0).sqrt();
        let accepted = fits && range > 1.0 && sig / range <= cfg.iod_max_rel_sigma_range;
        if !(accepted || with_prior) || !(range > 1.0) {
            return None;
        }
        Some(Solution { x, p: 0.5 * (p + p.transpose()), accepted })
    }

    /// The least-squares solution of the linear system (meaningful with maneuvers) and the
    /// direction of its homogeneous part's smallest singular value.
    fn linear_solution(&self, cfg: &NavConfig, t0: f64) -> Option<(Vec6, Vec6)> {
        let a = cfg.semi_major_axis_m;
        let mut nrm = Mat6::zeros();
        let mut rhs = Vec6::zeros();
        for mk in &self.meas {
            let phi = stm_j2(a, mk.g.inclination_rad, mk.t - t0);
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
            let phi = stm_j2(a, mk.g.inclination_rad, mk.t - t0);
            let l = curvilinear_matrix(&mk.g);
            side += (l.fixed_rows::<3>(0) * phi * null).dot(&mk.m);
        }
        if side < 0.0 {
            null = -null;
        }
        let lin = nrm.cholesky().map(|c| c.solve(&rhs)).unwrap_or(null);
        Some((lin, null))
    }

    /// Gauss-Newton from `x` on the gnomonic residuals; returns (truncated chi-square, x0, its
    /// covariance, lines of sight used).
    fn gauss_newton(&self, mut x: Vec6, cfg: &NavConfig, t0: f64) -> Option<(f64, Vec6, Mat6, usize)> {
        let a = cfg.semi_major_axis_m;
        let sig = cfg.sigma_los_rad();
        let w = 1.0 / (sig * sig);
        let cut2 = cfg.iod_outlier_sigma * cfg.iod_outlier_sigma;
        let mut result = None;
        for it in 0..cfg.iod_max_iterations {
            let mut nrm = Mat6::zeros();
            let mut rhs = Vec6::zeros();
            let mut cost = 0.0;
            let mut used = 0usize;
            for mk in &self.meas {
                let phi = stm_j2(a, mk.g.inclination_rad, mk.t - t0);
                let roe = phi * x + mk.c;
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
                if it >= 3 && r2 > cut2 {
                    cost += cut2;
                    continue;
                }
                cost += r2.min(cut2);
                used += 1;
                let hp = h * phi;
                nrm += hp.transpose() * Matrix2::identity() * hp * w;
                rhs += hp.transpose() * y * w;
            }
            if let Some((_, xp, info)) = &self.prior {
                let d = x - xp;
                cost += (d.transpose() * info * d)[(0, 0)];
                nrm += info;
                rhs -= info * d;
            }
            let chol = nrm.cholesky()?;
            let dx = chol.solve(&rhs);
            let n_inv = chol.inverse();
            if !dx.iter().all(|v| v.is_finite()) {
                return None;
            }
            // A step may not flip or more than double the scale: the angles constrain it weakly.
            let xn = x.norm().max(1.0);
            let step = if dx.norm() > xn { dx * (xn / dx.norm()) } else { dx };
            result = Some((cost, x, n_inv, used));
            x += step;
            if step.norm() < 1e-6 * xn {
                break;
            }
        }
        result
    }
}
