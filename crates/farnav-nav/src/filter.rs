//! The navigation filter: an iterated extended Kalman filter on the ROE with gated
//! line-of-sight updates, maneuvers by the Gauss equations and a Joseph-form covariance update.
//!
//! Life of a filter: [`NavFilter::new`] (allocates every buffer), then either
//! [`NavFilter::set_prior`] (start from a coarse a-priori state) or nothing (the filter reports
//! [`Status::Initialising`] and collects lines of sight for the batch of [`crate::iod`] until the
//! batch fixes the range), then [`NavFilter::maneuver`] and [`NavFilter::update`] in time order.

use crate::iod::Iod;
use crate::roe::{impulse_matrix, roe_to_position, roe_to_rtn, rtn_to_roe, stm_j2, stm_numerical,
                 ChaserGeometry};
use crate::{config_err, finite3, input_err, Mat3, Mat6, Result, Vec3, Vec6};
use nalgebra::{Matrix2, Matrix2x6, Matrix6x2, Vector2};

const ARCSEC: f64 = core::f64::consts::PI / (180.0 * 3600.0);

/// Configuration of [`NavFilter`]; every field with its unit and default.
#[derive(Debug, Clone, PartialEq)]
pub struct NavConfig {
    /// Mean semi-major axis of the chaser, m, the scale of the ROE and of the mean motion.
    /// Default 7128137 (750 km altitude).
    pub semi_major_axis_m: f64,
    /// 1-sigma noise of each of the two line-of-sight angles, arcsec. Default 20.
    pub sigma_los_arcsec: f64,
    /// Innovation gate: a line of sight whose normalised innovation squared (chi-square, 2 dof)
    /// exceeds it is rejected. Default 16.0 (p = 3.4e-4: a false target 0.2 deg off is 36 sigma).
    pub gate_chi2: f64,
    /// Process noise of each ROE (da, dlambda, dex, dey, dix, diy), m^2/s, added as
    /// `q dt` per step: differential perturbations the model leaves out. Default
    /// (2e-6, 2e-4, 2e-5, 2e-5, 2e-5, 2e-5).
    pub process_noise_m2_s: [f64; 6],
    /// Relative variance per second added along the state (a random walk of the scale),
    /// 1/s. Default 4.6e-9 (2 % per square root of a day).
    pub scale_noise_per_s: f64,
    /// Stop re-running the batch once it is accepted (then the EKF alone goes on); false keeps
    /// re-anchoring the filter on the batch until the batch's buffer is full. Default false.
    pub batch_until_accepted: bool,
    /// 1-sigma execution error of a maneuver per RTN axis, as a fraction of its magnitude.
    /// Default 0.05.
    pub maneuver_error_frac: f64,
    /// 1-sigma execution error of a maneuver per RTN axis added to the proportional one, m/s.
    /// Default 0.0005.
    pub maneuver_error_floor_mps: f64,
    /// Iterations of the iterated EKF update (1 is the plain EKF). Default 3.
    pub update_iterations: usize,
    /// Rejected lines of sight in a row after which the covariance is inflated (the filter has
    /// lost the target, or the target its model). Default 40.
    pub max_consecutive_rejections: usize,
    /// Factor on the covariance after `max_consecutive_rejections`. Default 25.
    pub rejection_inflation: f64,
    /// Rejected lines of sight in a row after which the batch is rerun at once instead of at
    /// its next interval, while it re-anchors the filter: a filter that took wrong lines of
    /// sight its wide start covariance let in (those of a camera mount not yet calibrated, 7
    /// deg off) then rejects every good one. 0 waits for the interval. Default 5.
    pub lockout_rejections: usize,
    /// Capacity of the initial orbit determination's buffer of lines of sight. Default 8000.
    pub iod_capacity: usize,
    /// Capacity of its buffer of maneuvers. Default 64.
    pub iod_max_maneuvers: usize,
    /// Shortest span of lines of sight the batch needs, s. Default 5900 (about one orbit).
    pub iod_min_span_s: f64,
    /// Fewest lines of sight the batch needs. Default 60.
    pub iod_min_measurements: usize,
    /// Time between two batch attempts, s. Default 1800.
    pub iod_interval_s: f64,
    /// Time between two batch runs while a filter started from a prior has not yet fixed the
    /// range, s. Default 600.
    pub iod_prior_interval_s: f64,
    /// The batch is accepted when its 1-sigma range over the range is below this. Default 0.05.
    pub iod_max_rel_sigma_range: f64,
    /// ... and its chi-square per degree of freedom below this. Default 4.
    pub iod_max_chi2_dof: f64,
    /// Factor on the batch covariance handed to the filter (the batch ignores model errors).
    /// Default 4.
    pub iod_covariance_inflation: f64,
    /// Gauss-Newton iterations of the batch, per starting point. Default 15.
    pub iod_max_iterations: usize,
    /// Residual beyond which a line of sight is left out of the batch, in sigma. Default 5.
    pub iod_outlier_sigma: f64,
}

impl Default for NavConfig {
    fn default() -> Self {
        Self {
            semi_major_axis_m: 7128137.0,
            sigma_los_arcsec: 20.0,
            gate_chi2: 16.0,
            process_noise_m2_s: [2e-6, 2e-4, 2e-5, 2e-5, 2e-5, 2e-5],
            scale_noise_per_s: 4.6e-9,
            batch_until_accepted: false,
            maneuver_error_frac: 0.05,
            maneuver_error_floor_mps: 0.0005,
            update_iterations: 3,
            max_consecutive_rejections: 40,
            rejection_inflation: 25.0,
            lockout_rejections: 5,
            iod_capacity: 8000,
            iod_max_maneuvers: 64,
            iod_min_span_s: 5900.0,
            iod_min_measurements: 60,
            iod_interval_s: 1800.0,
            iod_prior_interval_s: 600.0,
            iod_max_rel_sigma_range: 0.05,
            iod_max_chi2_dof: 4.0,
            iod_covariance_inflation: 4.0,
            iod_max_iterations: 15,
            iod_outlier_sigma: 5.0,
        }
    }
}

impl NavConfig {
    /// Check every field; the first bad one is named.
    pub fn validate(&self) -> Result<()> {
        let pos = |v: f64| v > 0.0 && v.is_finite();
        let checks: [(bool, &'static str); 15] = [
            (self.semi_major_axis_m > 0.5 * crate::roe::R_EARTH && self.semi_major_axis_m < 1e9,
             "semi_major_axis_m"),
            (pos(self.sigma_los_arcsec), "sigma_los_arcsec"),
            (pos(self.gate_chi2), "gate_chi2"),
            (self.process_noise_m2_s.iter().all(|q| *q >= 0.0 && q.is_finite()), "process_noise_m2_s"),
            (self.maneuver_error_frac >= 0.0 && self.maneuver_error_frac.is_finite()
             && self.scale_noise_per_s >= 0.0 && self.scale_noise_per_s.is_finite(), "maneuver_error_frac"),
            (self.maneuver_error_floor_mps >= 0.0 && self.maneuver_error_floor_mps.is_finite(),
             "maneuver_error_floor_mps"),
            ((1..=20).contains(&self.update_iterations), "update_iterations"),
            (self.rejection_inflation >= 1.0 && self.rejection_inflation.is_finite(), "rejection_inflation"),
            ((1..=1_000_000).contains(&self.iod_capacity), "iod_capacity"),
            (self.iod_max_maneuvers <= 10_000, "iod_max_maneuvers"),
            (self.iod_min_span_s >= 0.0 && self.iod_interval_s >= 0.0 && self.iod_min_span_s.is_finite()
             && self.iod_interval_s.is_finite() && self.iod_prior_interval_s >= 0.0
             && self.iod_prior_interval_s.is_finite(), "iod_min_span_s"),
            (pos(self.iod_max_rel_sigma_range) && pos(self.iod_max_chi2_dof), "iod_max_rel_sigma_range"),
            (self.iod_covariance_inflation >= 1.0 && self.iod_covariance_inflation.is_finite(),
             "iod_covariance_inflation"),
            ((1..=100).contains(&self.iod_max_iterations) && pos(self.iod_outlier_sigma)
             && self.iod_min_measurements >= 4, "iod_max_iterations"),
            (self.lockout_rejections <= 1_000_000, "lockout_rejections"),
        ];
        for (ok, field) in checks {
            if !ok {
                return Err(config_err(field, "out of range"));
            }
        }
        Ok(())
    }

    pub(crate) fn sigma_los_rad(&self) -> f64 {
        self.sigma_los_arcsec * ARCSEC
    }

    pub(crate) fn process_noise(&self, dt: f64) -> Mat6 {
        Mat6::from_diagonal(&(Vec6::from_column_slice(&self.process_noise_m2_s) * dt.abs()))
    }

    /// Covariance (RTN, m^2/s^2) of the execution error of an impulse `dv`.
    pub(crate) fn maneuver_covariance(&self, dv: &Vec3) -> Mat3 {
        let s = self.maneuver_error_frac * dv.norm() + self.maneuver_error_floor_mps;
        Mat3::identity() * (s * s)
    }
}

/// What the filter says about a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// An estimate exists.
    Ok,
    /// No estimate yet: the batch has not fixed the range.
    Initialising,
    /// The covariance would have become non-finite, or the target was lost (lines of sight
    /// rejected in a row): the covariance was reset or inflated, or the state re-anchored on the
    /// batch at once. An estimate exists.
    Reset,
}

impl Status {
    /// The word written to `nav.csv`.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Initialising => "initialising",
            Status::Reset => "reset",
        }
    }
}

/// The filter's answer for one row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Status of the row.
    pub status: Status,
    /// The row's line of sight was used.
    pub measurement_used: bool,
    /// The fields below hold an estimate (false while initialising).
    pub has_estimate: bool,
    /// Target position relative to the chaser, RTN, m.
    pub r_rtn: [f64; 3],
    /// Its rate in the rotating RTN frame, m/s.
    pub v_rtn: [f64; 3],
    /// 1-sigma of `r_rtn` per axis, m.
    pub sigma_r_rtn: [f64; 3],
    /// `|r_rtn|`, m.
    pub range_m: f64,
    /// Its 1-sigma, m.
    pub sigma_range_m: f64,
    /// ROE (da, dlambda, dex, dey, dix, diy), m.
    pub roe: [f64; 6],
    /// Their 1-sigma, m.
    pub sigma_roe: [f64; 6],
    /// Normalised innovation squared of the row's line of sight (NaN without one).
    pub nis: f64,
}

impl Estimate {
    fn empty(status: Status) -> Self {
        let nan3 = [f64::NAN; 3];
        Self {
            status,
            measurement_used: false,
            has_estimate: false,
            r_rtn: nan3,
            v_rtn: nan3,
            sigma_r_rtn: nan3,
            range_m: f64::NAN,
            sigma_range_m: f64::NAN,
            roe: [f64::NAN; 6],
            sigma_roe: [f64::NAN; 6],
            nis: f64::NAN,
        }
    }
}

/// Angles-only relative navigation filter (see the module doc).
#[derive(Debug, Clone)]
pub struct NavFilter {
    cfg: NavConfig,
    x: Vec6,
    p: Mat6,
    p_init: Mat6,
    t: f64,
    initialised: bool,
    /// The batch is rerun every `iod_prior_interval_s` over all lines of sight so far and
    /// replaces the filter's state (an EKF alone gains range information from its own changing
    /// linearisation point, the classic angles-only collapse), until its buffer is full.
    batch_phase: bool,
    started: bool,
    rejections: usize,
    iod: Iod,
    /// The chaser geometry of the last call and its time: the start of the next step.
    geo: Option<(f64, ChaserGeometry)>,
    /// ROE state transition from the first call to the last (numerical, see
    /// [`stm_numerical`]); the batch takes its transitions from it.
    phi_run: Mat6,
}

impl NavFilter {
    /// A filter with every buffer allocated.
    pub fn new(cfg: NavConfig) -> Result<Self> {
        cfg.validate()?;
        let iod = Iod::new(cfg.iod_capacity, cfg.iod_max_maneuvers);
        Ok(Self {
            cfg,
            x: Vec6::zeros(),
            p: Mat6::zeros(),
            p_init: Mat6::zeros(),
            t: f64::NEG_INFINITY,
            initialised: false,
            batch_phase: false,
            started: false,
            rejections: 0,
            iod,
            geo: None,
            phi_run: Mat6::identity(),
        })
    }

    /// The batch of the initial orbit determination (for the tests of [`crate::iod`]).
    #[cfg(test)]
    pub(crate) fn batch(&self) -> &Iod {
        &self.iod
    }

    /// The configuration.
    pub fn config(&self) -> &NavConfig {
        &self.cfg
    }

    /// True once an estimate exists (prior or batch).
    pub fn is_initialised(&self) -> bool {
        self.initialised
    }

    /// Current ROE (m) and covariance (m^2) at the time of the last call.
    pub fn state(&self) -> (Vec6, Mat6) {
        (self.x, self.p)
    }

    fn check_time(&mut self, t: f64) -> Result<()> {
        if !t.is_finite() {
            return Err(input_err("time", "not finite"));
        }
        if self.started && t < self.t - 1e-6 {
            return Err(input_err("time", format!("{t} s is before the previous call at {} s", self.t)));
        }
        if !self.started {
            self.t = t;
            self.started = true;
        }
        Ok(())
    }

    /// Start from an a-priori relative state at time `t` (s): `r_rtn` (m), `v_rtn` (m/s) and their
    /// 1-sigma per axis, uncorrelated.
    pub fn set_prior(&mut self, t: f64, g: &ChaserGeometry, r_rtn: &Vec3, v_rtn: &Vec3,
                     sigma_r: &Vec3, sigma_v: &Vec3) -> Result<()> {
        let ok = |v: &Vec3| finite3(v);
        if !(ok(r_rtn) && ok(v_rtn)) {
            return Err(input_err("target_prior", "state not finite"));
        }
        if !(ok(sigma_r) && ok(sigma_v) && sigma_r.iter().chain(sigma_v.iter()).all(|s| *s > 0.0)) {
            return Err(input_err("target_prior", "sigmas must be finite and positive"));
        }
        if !(r_rtn.norm() > 1.0) {
            return Err(input_err("target_prior", "the prior puts the target on the chaser"));
        }
        self.check_time(t)?;
        self.advance(t, g);
        let x = rtn_to_roe(r_rtn, v_rtn, g).ok_or_else(|| input_err("target_prior", "singular map"))?;
        // Covariance through the Jacobian of the inverse map, by central differences (once).
        let cart = Vec6::new(r_rtn[0], r_rtn[1], r_rtn[2], v_rtn[0], v_rtn[1], v_rtn[2]);
        let sig = Vec6::new(sigma_r[0], sigma_r[1], sigma_r[2], sigma_v[0], sigma_v[1], sigma_v[2]);
        let mut jac = Mat6::zeros();
        for k in 0..6 {
            let h = if k < 3 { 1.0 } else { 1e-3 };
            let mut d = Vec6::zeros();
            d[k] = h;
            let a = cart + d;
            let b = cart - d;
            let ra = rtn_to_roe(&a.fixed_rows::<3>(0).into(), &a.fixed_rows::<3>(3).into(), g);
            let rb = rtn_to_roe(&b.fixed_rows::<3>(0).into(), &b.fixed_rows::<3>(3).into(), g);
            match (ra, rb) {
                (Some(ra), Some(rb)) => jac.set_column(k, &((ra - rb) / (2.0 * h))),
                _ => return Err(input_err("target_prior", "singular map")),
            }
        }
        let pc = Mat6::from_diagonal(&sig.component_mul(&sig));
        let p = jac * pc * jac.transpose();
        self.x = x;
        self.p = 0.5 * (p + p.transpose());
        self.p_init = self.p;
        self.t = t;
        self.initialised = true;
        self.batch_phase = self.iod.set_prior(t, &self.x, &self.p, &self.phi_run);
        Ok(())
    }

    /// Move the running state transition to the geometry `g` at `t` and return the step's
    /// transition (identity for the first call or no time step).
    fn advance(&mut self, t: f64, g: &ChaserGeometry) -> Mat6 {
        let step = match self.geo {
            Some((t0, g0)) if t > t0 => stm_numerical(&g0, g, t - t0)
                .unwrap_or_else(|| stm_j2(self.cfg.semi_major_axis_m, g.inclination_rad, t - t0)),
            _ => Mat6::identity(),
        };
        if self.geo.is_none_or(|(t0, _)| t >= t0) {
            self.phi_run = step * self.phi_run;
            self.geo = Some((t, *g));
        }
        step
    }

    fn propagate(&mut self, t: f64, phi: &Mat6) {
        let dt = t - self.t;
        if dt > 0.0 {
            if self.initialised {
                let phi = *phi;
                self.x = phi * self.x;
                let mut p = phi * self.p * phi.transpose() + self.cfg.process_noise(dt);
                // Scale noise along the state itself: angles say nothing about the scale, so an
                // EKF would otherwise keep, and grow, what its moving linearisation invents.
                p += self.x * self.x.transpose() * (self.cfg.scale_noise_per_s * dt);
                self.p = 0.5 * (p + p.transpose());
            }
            self.t = t;
        }
    }

    /// A commanded impulsive maneuver of the chaser at time `t` (s): `dv_rtn` in the chaser's RTN
    /// frame at `t`, m/s. Its execution error enters as process noise.
    pub fn maneuver(&mut self, t: f64, g: &ChaserGeometry, dv_rtn: &Vec3) -> Result<()> {
        if !finite3(dv_rtn) {
            return Err(input_err("dv_rtn", "not finite"));
        }
        self.check_time(t)?;
        let step = self.advance(t, g);
        let b = impulse_matrix(g.u_rad, g.n_rad_s);
        let var = self.cfg.maneuver_covariance(dv_rtn)[(0, 0)];
        let cov = b * self.cfg.maneuver_covariance(dv_rtn) * b.transpose();
        let d = b * dv_rtn;
        if self.initialised {
            self.propagate(t, &step);
            self.x += d;
            self.p += cov;
            if self.batch_phase {
                self.iod.push_maneuver(t, &b, dv_rtn, var, &self.phi_run);
            }
        } else {
            self.t = self.t.max(t);
            self.iod.push_maneuver(t, &b, dv_rtn, var, &self.phi_run);
        }
        Ok(())
    }

    /// One row at time `t` (s): propagate, and use the line of sight `los_j2000` (unit, J2000) if
    /// there is one and it passes the gate. The chaser geometry is that of time `t`.
    pub fn update(&mut self, t: f64, g: &ChaserGeometry, los_j2000: Option<&Vec3>) -> Result<Estimate> {
        let los_rtn = match los_j2000 {
            Some(l) => {
                let n = l.norm();
                if !(finite3(l) && (n - 1.0).abs() < 1e-3) {
                    return Err(input_err("los_j2000", "not a finite unit vector"));
                }
                Some(g.dcm_rtn_from_j2000 * (l / n))
            }
            None => None,
        };
        self.check_time(t)?;
        let step = self.advance(t, g);
        if !self.initialised {
            self.t = self.t.max(t);
            let Some(m) = los_rtn else {
                return Ok(Estimate::empty(Status::Initialising));
            };
            self.iod.push_measurement(t, &m, g, &self.phi_run);
            if let Some(sol) = self.iod.attempt(t, g, &self.phi_run, &self.cfg, false).filter(|s| s.accepted) {
                self.x = sol.x;
                self.p = sol.p;
                self.p_init = sol.p;
                self.initialised = true;
                self.batch_phase = true;
                let mut e = self.estimate(g, Status::Ok);
                e.measurement_used = true;
                return Ok(e);
            }
            return Ok(Estimate::empty(Status::Initialising));
        }
        self.propagate(t, &step);
        let mut status = Status::Ok;
        let mut used = false;
        let mut nis = f64::NAN;
        if let Some(m) = los_rtn {
            let x0 = self.x;
            let p0 = self.p;
            match self.los_update(&m, g) {
                Some((accepted, d2)) => {
                    nis = d2;
                    used = accepted;
                    if accepted {
                        self.rejections = 0;
                    } else {
                        self.rejections += 1;
                        if self.rejections >= self.cfg.max_consecutive_rejections {
                            self.p *= self.cfg.rejection_inflation;
                            // bounded: never beyond the inflated start covariance (repeated
                            // inflations grew it to 1e30 m^2 where nothing could pass the gate)
                            if self.p.trace() > self.p_init.trace() * self.cfg.rejection_inflation {
                                self.p = self.p_init * self.cfg.rejection_inflation;
                            }
                            self.rejections = 0;
                            status = Status::Reset;
                        }
                    }
                }
                None => {
                    self.x = x0;
                    self.p = p0;
                }
            }
            if !self.healthy() {
                self.x = if self.x.iter().all(|v| v.is_finite()) { self.x } else { x0 };
                self.p = self.p_init;
                status = Status::Reset;
                used = false;
            }
        }
        if self.batch_phase {
            if let Some(m) = los_rtn {
                self.iod.push_measurement(t, &m, g, &self.phi_run);
                // Locked out: the rejected lines of sight may be the good ones. The batch, with
                // its own outlier cut over all of them, decides at once.
                let locked = self.cfg.lockout_rejections > 0
                    && self.rejections >= self.cfg.lockout_rejections;
                if let Some(sol) = self.iod.attempt(t, g, &self.phi_run, &self.cfg, locked) {
                    self.x = sol.x;
                    self.p = sol.p;
                    self.batch_phase = !(sol.accepted && self.cfg.batch_until_accepted);
                    if locked {
                        self.rejections = 0;
                        status = Status::Reset;
                    }
                }
            }
        }
        if !self.healthy() {
            self.p = self.p_init;
            status = Status::Reset;
        }
        let mut e = self.estimate(g, status);
        e.measurement_used = used;
        e.nis = nis;
        Ok(e)
    }

    fn healthy(&self) -> bool {
        self.x.iter().all(|v| v.is_finite())
            && self.p.iter().all(|v| v.is_finite())
            && (0..6).all(|k| self.p[(k, k)] > 0.0)
    }

    /// Gated iterated-EKF update; `None` when the geometry is degenerate (target on the chaser).
    fn los_update(&mut self, m: &Vec3, g: &ChaserGeometry) -> Option<(bool, f64)> {
        let (x_pred, _) = roe_to_position(&self.x, g);
        let rho = x_pred.norm();
        if !(rho > 1.0) {
            return None;
        }
        let u0 = x_pred / rho;
        let (e1, e2) = tangent_basis(&u0);
        let dm = u0.dot(m);
        if !(dm > 0.0) {
            return Some((false, f64::INFINITY)); // behind the chaser's prediction: a wrong target
        }
        let z = Vector2::new(e1.dot(m), e2.dot(m)) / dm;
        let sig = self.cfg.sigma_los_rad();
        let r = Matrix2::identity() * (sig * sig);
        let xp = self.x;
        let pp = self.p;
        let mut xi = xp;
        let mut k_last = Matrix6x2::zeros();
        let mut h_last = Matrix2x6::zeros();
        let mut d2 = f64::NAN;
        for it in 0..self.cfg.update_iterations {
            let (hx, h) = gnomonic(&xi, g, &u0, &e1, &e2)?;
            let s = h * pp * h.transpose() + r;
            let s_inv = s.try_inverse()?;
            if it == 0 {
                let nu = z - hx;
                d2 = (nu.transpose() * s_inv * nu)[(0, 0)];
                if !(d2 <= self.cfg.gate_chi2) {
                    return Some((false, d2));
                }
            }
            let k = pp * h.transpose() * s_inv;
            xi = xp + k * (z - hx - h * (xp - xi));
            k_last = k;
            h_last = h;
        }
        let ikh = Mat6::identity() - k_last * h_last;
        let p = ikh * pp * ikh.transpose() + k_last * r * k_last.transpose();
        self.x = xi;
        self.p = 0.5 * (p + p.transpose());
        Some((true, d2))
    }

    fn estimate(&self, g: &ChaserGeometry, status: Status) -> Estimate {
        let (r, v) = roe_to_rtn(&self.x, g);
        let (_, j) = roe_to_position(&self.x, g);
        let pr = j * self.p * j.transpose();
        let range = r.norm();
        let uhat = if range > 0.0 { r / range } else { Vec3::x() };
        let var_range = (uhat.transpose() * pr * uhat)[(0, 0)];
        let mut e = Estimate::empty(status);
        e.has_estimate = true;
        for k in 0..3 {
            e.r_rtn[k] = r[k];
            e.v_rtn[k] = v[k];
            e.sigma_r_rtn[k] = pr[(k, k)].max(0.0).sqrt();
        }
        for k in 0..6 {
            e.roe[k] = self.x[k];
            e.sigma_roe[k] = self.p[(k, k)].max(0.0).sqrt();
        }
        e.range_m = range;
        e.sigma_range_m = var_range.max(0.0).sqrt();
        e
    }
}

/// Two unit vectors completing `u` to a right-handed orthonormal triad.
pub(crate) fn tangent_basis(u: &Vec3) -> (Vec3, Vec3) {
    let a = if u[0].abs() < 0.6 { Vec3::x() } else if u[1].abs() < 0.6 { Vec3::y() } else { Vec3::z() };
    let e1 = a.cross(u).normalize();
    (e1, u.cross(&e1))
}

/// Gnomonic coordinates of the predicted line of sight of `x` on the plane normal to `u0` and
/// their Jacobian (2 x 6) with respect to the ROE.
pub(crate) fn gnomonic(x: &Vec6, g: &ChaserGeometry, u0: &Vec3, e1: &Vec3, e2: &Vec3)
    -> Option<(Vector2<f64>, Matrix2x6<f64>)> {
    let (p, j) = roe_to_position(x, g);
    let rho = p.norm();
    if !(rho > 1.0) {
        return None;
    }
    let u = p / rho;
    let c = u0.dot(&u);
    if !(c > 0.05) {
        return None;
    }
    let h = Vector2::new(e1.dot(&u) / c, e2.dot(&u) / c);
    let du = (Mat3::identity() - u * u.transpose()) / rho;
    let mut dh = nalgebra::Matrix2x3::zeros();
    for (row, e) in [e1, e2].into_iter().enumerate() {
        let grad = (e * c - u0 * e.dot(&u)) / (c * c);
        dh.set_row(row, &grad.transpose());
    }
    Some((h, dh * du * j))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::roe::MU_EARTH;

    /// A deterministic normal deviate generator for the tests (xorshift + Box-Muller).
    pub(crate) struct Noise(pub(crate) u64);
    impl Noise {
        pub(crate) fn normal(&mut self) -> f64 {
            let mut u = || {
                self.0 ^= self.0 << 13;
                self.0 ^= self.0 >> 7;
                self.0 ^= self.0 << 17;
                ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (a, b) = (u(), u());
            (-2.0 * a.ln()).sqrt() * (2.0 * core::f64::consts::PI * b).cos()
        }
    }

    pub(crate) fn geometry_at(t: f64) -> ChaserGeometry {
        let a = 7128137.0f64;
        let n = (MU_EARTH / a.powi(3)).sqrt();
        let inc = 98.4f64.to_radians();
        let u = 0.3 + n * t;
        let v = (MU_EARTH / a).sqrt();
        let (su, cu) = u.sin_cos();
        let (si, ci) = inc.sin_cos();
        let r = a * Vec3::new(cu, su * ci, su * si);
        let vv = v * Vec3::new(-su, cu * ci, cu * si);
        ChaserGeometry::new(&r, &vv, a).unwrap()
    }

    /// Lines of sight of a target moving by the filter's own model (the numerical J2 state
    /// transition), with maneuvers, 20 arcsec.
    pub(crate) fn run(prior: bool, maneuvers: bool, seed: u64, hours: f64) -> (NavFilter, Vec<(f64, Estimate, Vec3)>) {
        run_with(NavConfig::default(), prior, maneuvers, seed, hours, 0)
    }

    /// As [`run`], with `bad_first` lines of sight at the start 6.8 deg off (all the same way:
    /// the a-priori camera mount of paper mode before star identification converges).
    pub(crate) fn run_with(cfg: NavConfig, prior: bool, maneuvers: bool, seed: u64, hours: f64,
                           bad_first: usize) -> (NavFilter, Vec<(f64, Estimate, Vec3)>) {
        let mut f = NavFilter::new(cfg.clone()).unwrap();
        let mut truth = Vec6::new(0.0, 30000.0, 0.0, 300.0, 0.0, 400.0);
        let mut noise = Noise(seed.wrapping_mul(0x9E3779B97F4A7C15) | 1);
        let dt = 30.0;
        let steps = (hours * 3600.0 / dt) as usize;
        let man_times = [7200.0, 7200.0 + 2900.0, 30000.0, 32900.0];
        let man_dv = [0.01, -0.012, 0.015, -0.01];
        let mut next_man = 0;
        if prior {
            let g = geometry_at(0.0);
            let (r, v) = roe_to_rtn(&truth, &g);
            f.set_prior(0.0, &g, &(r * 1.2), &(v * 1.2), &(r.norm() * Vec3::new(0.05, 0.4, 0.05)),
                        &Vec3::new(0.1, 0.1, 0.1)).unwrap();
        }
        let mut out = Vec::new();
        let mut t_prev = 0.0;
        for k in 0..steps {
            let t = k as f64 * dt;
            while maneuvers && next_man < man_times.len() && man_times[next_man] <= t {
                let tm = man_times[next_man];
                let g = geometry_at(tm);
                truth = stm_numerical(&geometry_at(t_prev), &g, tm - t_prev).unwrap() * truth;
                t_prev = tm;
                let dv = Vec3::new(0.0, man_dv[next_man], 0.0);
                let dv_exec = dv * (1.0 + 0.03 * noise.normal());
                truth += impulse_matrix(g.u_rad, g.n_rad_s) * dv_exec;
                f.maneuver(tm, &g, &dv).unwrap();
                next_man += 1;
            }
            let g = geometry_at(t);
            truth = stm_numerical(&geometry_at(t_prev), &g, t - t_prev).unwrap() * truth;
            t_prev = t;
            let (p, _) = roe_to_position(&truth, &g);
            let u = p.normalize();
            let (e1, e2) = tangent_basis(&u);
            let s = 20.0 * ARCSEC;
            let off = if k < bad_first { 6.8f64.to_radians().tan() } else { 0.0 };
            let m = (u + e1 * (off + s * noise.normal()) + e2 * s * noise.normal()).normalize();
            let m_j2000 = g.dcm_rtn_from_j2000.transpose() * m;
            let e = f.update(t, &g, Some(&m_j2000)).unwrap();
            out.push((t, e, p));
        }
        (f, out)
    }

    #[test]
    fn filter_with_prior_and_maneuvers_converges_consistently() {
        let (_, out) = run(true, true, 3, 24.0);
        let half = &out[out.len() / 2..];
        let mut errs: Vec<f64> = half.iter().map(|(_, e, p)| (e.range_m - p.norm()).abs() / p.norm()).collect();
        errs.sort_by(f64::total_cmp);
        assert!(errs[errs.len() / 2] < 0.03, "median range error {}", errs[errs.len() / 2]);
        let within = out.iter().filter(|(_, e, p)| (0..3).all(|k| (e.r_rtn[k] - p[k]).abs() <= 3.0 * e.sigma_r_rtn[k])).count();
        assert!(within as f64 >= 0.9 * out.len() as f64, "{within} of {}", out.len());
    }

    #[test]
    fn filter_without_prior_initialises_from_the_batch_with_maneuvers() {
        let (f, out) = run(false, true, 5, 24.0);
        assert!(f.is_initialised());
        let first = out.iter().position(|(_, e, _)| e.has_estimate).unwrap();
        assert!(out[..first].iter().all(|(_, e, _)| e.status == Status::Initialising));
        let (_, e, p) = out.last().unwrap();
        assert!((e.range_m - p.norm()).abs() / p.norm() < 0.03, "{} vs {}", e.range_m, p.norm());
    }

    #[test]
    fn gate_rejects_a_false_target_half_a_degree_off() {
        let (mut f, out) = run(true, false, 7, 3.0);
        let (t, _, p) = out.last().unwrap();
        let t = t + 30.0;
        let g = geometry_at(t);
        let off = p.normalize() + tangent_basis(&p.normalize()).0 * 0.5f64.to_radians();
        let e = f.update(t, &g, Some(&(g.dcm_rtn_from_j2000.transpose() * off.normalize()))).unwrap();
        assert!(!e.measurement_used && e.nis > 100.0);
    }

    /// The longest run of good lines of sight (after the first `bad_first`) the filter rejected.
    fn longest_rejected_run(out: &[(f64, Estimate, Vec3)], bad_first: usize) -> usize {
        let (mut run, mut longest) = (0, 0);
        for (_, e, _) in &out[bad_first..] {
            run = if e.measurement_used { 0 } else { run + 1 };
            longest = longest.max(run);
        }
        longest
    }

    #[test]
    fn filter_locked_out_by_lines_of_sight_seven_degrees_off_reruns_the_batch_at_once() {
        // The prior's covariance lets the first bad line of sight in (2.4 sigma), the others
        // follow, and then every good one is rejected: the lockout reruns the batch at once.
        let bad = 12;
        let cfg = NavConfig::default();
        let (_, out) = run_with(cfg.clone(), true, true, 11, 6.0, bad);
        let longest = longest_rejected_run(&out, bad);
        assert!(longest <= cfg.lockout_rejections, "{longest} good lines of sight in a row rejected");
        assert!(out[bad..].iter().any(|(_, e, _)| e.status == Status::Reset));
        let (_, e, p) = out.last().unwrap();
        let err = (e.range_m - p.norm()).abs() / p.norm();
        assert!(err < 0.05, "range error {err}");
        // Without it the filter waits for the batch's next interval (600 s, 20 rows).
        let (_, out) = run_with(NavConfig { lockout_rejections: 0, ..cfg }, true, true, 11, 6.0, bad);
        assert!(longest_rejected_run(&out, bad) > 10);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let mut f = NavFilter::new(NavConfig::default()).unwrap();
        let g = geometry_at(0.0);
        assert!(f.update(0.0, &g, Some(&Vec3::new(2.0, 0.0, 0.0))).is_err());
        assert!(f.update(f64::NAN, &g, None).is_err());
        f.update(10.0, &g, None).unwrap();
        assert!(f.update(5.0, &g, None).is_err());
        let z = Vec3::zeros();
        assert!(f.set_prior(20.0, &g, &Vec3::new(0.0, f64::INFINITY, 0.0), &z, &Vec3::repeat(1.0), &Vec3::repeat(1.0)).is_err());
        let bad = NavConfig { sigma_los_arcsec: -1.0, ..NavConfig::default() };
        assert!(matches!(NavFilter::new(bad), Err(crate::Error::Config { field: "sigma_los_arcsec", .. })));
    }
}
