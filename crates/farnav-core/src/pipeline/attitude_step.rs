//! Step 6 of [`super::FrameProcessor::process_frame`], the camera attitude (paper 2.4): the
//! matched stars a fit may use, the q-method of eq. 14 (with outlier rounds in robust mode), the
//! true attitude through the aberration correction, the mount of eq. 15 and the filter of
//! eq. 16, reset instead of blended when a consensus correction shows the prior was far off.
//! Works in the processor's buffers: allocates nothing.

use super::{FrameProcessor, Mode};
use crate::attitude::{self, MountFilter};
use crate::camera::CameraModel;
use crate::detect::flags as dflags;
use crate::starid::StarIdStats;
use crate::{Quat, Vec2};

/// Robust mode: fewest pixels of a star cluster used in the attitude fit (smaller centroids are
/// quantised to the pixel grid).
pub const MIN_FIT_PIXELS: u32 = 3;

/// Robust mode: a consensus correction moving the image by more than this (pixels, at the
/// principal point or a corner) resets the mount filter to the new measurement instead of
/// blending it (acquisition of a prior that was far off).
pub const ACQUISITION_OFFSET_PX: f64 = 5.0;
/// Robust mode: rounds of dropping stars above `max_residual_px` and refitting.
pub const MAX_OUTLIER_ROUNDS: usize = 2;
/// Robust mode: a mount measurement from `n` stars enters the start-up schedule of the mount
/// filter with the weight `n / (n + MOUNT_WEIGHT_N_REF)`. The variance of a measurement is
/// about `s^2 / n + f^2`, with `s` the error a single star contributes (centroid noise, ~0.1 px
/// or 9 arcsec on the VBS) and `f` the floor no number of stars removes (attitude telemetry noise,
/// a few arcsec), so its inverse is proportional to `n / (n + s^2 / f^2)`: 10 stars count half as
/// much as 150, 4 stars a third.
pub const MOUNT_WEIGHT_N_REF: f64 = 10.0;

/// What the attitude step of the last frame did (diagnostics).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AttitudeStats {
    /// Matched stars usable for the q-method (not saturated, truncated, on the image border,
    /// partial, hot or the target).
    pub n_usable: u32,
    /// Stars in the final fit (after outlier rounds).
    pub n_fit: u32,
    /// RMS reprojection residual of the final fit, pixels (NaN when no fit).
    pub rms_px: f64,
    /// The fit was rejected by the residual check.
    pub rejected: bool,
    /// The mount filter was reset to the measurement (acquisition) instead of blended.
    pub reset: bool,
}

impl FrameProcessor {
    /// Step 6: q-method on the usable matches (eq. 14), true attitude through the aberration
    /// correction, mount of eq. 15, residual check, filter of eq. 16 (or reset on acquisition).
    pub(super) fn update_attitude(&mut self, q_body: &Quat, q_ab: &Quat, starid: &StarIdStats, target: Option<u32>) -> bool {
        self.attitude_stats = AttitudeStats { rms_px: f64::NAN, ..AttitudeStats::default() };
        if !self.config.attitude.estimate {
            return false;
        }
        self.select_fit_stars(target);
        let Some((q_apparent_meas, rms)) = self.fit_with_outlier_rounds() else { return false };
        if !(rms <= self.config.attitude.max_residual_px) {
            self.attitude_stats.rejected = true;
            return false;
        }
        let q_true = q_ab * q_apparent_meas;
        let mount_new = attitude::mount_from_attitudes(&q_true, q_body);
        self.update_mount(&mount_new, starid);
        true
    }

    /// The matches the q-method may use (indices into `matches`, in `fit_idx`): not the target,
    /// not hot, not a biased centroid, and in robust mode not a centroid of one or two pixels.
    fn select_fit_stars(&mut self, target: Option<u32>) {
        // Centroids of saturated, truncated (ROI edge or image border) and partial clusters are
        // biased: they identify stars but do not measure the attitude.
        let bad = dflags::SATURATED | dflags::ZERO_BORDER | dflags::IMAGE_BORDER | dflags::PARTIAL;
        // A centroid of one or two pixels sits on the pixel grid (up to 0.5 px off): with the few
        // faint stars of short exposures such clusters alone can pull the mount by a pixel.
        let min_pixels = if self.config.mode == Mode::Robust { MIN_FIT_PIXELS } else { 1 };
        self.fit_idx.clear();
        let tracks = self.tracker.tracks();
        for (k, m) in self.matches.iter().enumerate() {
            let j = m.cluster as usize;
            let Some(c) = self.clusters.get(j) else { continue };
            let hot = tracks.get(j).is_some_and(|t| t.hot);
            if c.flags & bad != 0 || c.n_pixels < min_pixels || hot || target == Some(m.cluster) {
                continue;
            }
            self.fit_idx.push(k as u32);
        }
        self.attitude_stats.n_usable = self.fit_idx.len() as u32;
    }

    /// The q-method on the stars of `fit_idx` (eq. 14 with unit weights, as in the paper: the
    /// apparent attitude) and its RMS residual, pixels; in robust mode the stars above
    /// `max_residual_px` are dropped and the fit repeated, at most [`MAX_OUTLIER_ROUNDS`] times.
    /// `None` when too few stars remain, the solver fails, or the last round still had outliers.
    fn fit_with_outlier_rounds(&mut self) -> Option<(Quat, f64)> {
        let n_min = self.config.attitude.n_min as usize;
        let max_residual_px = self.config.attitude.max_residual_px;
        let rounds = if self.config.mode == Mode::Robust { MAX_OUTLIER_ROUNDS } else { 0 };
        let mut q_meas = None;
        for round in 0..=rounds {
            if self.fit_idx.len() < n_min {
                break;
            }
            self.gather_fit_directions();
            // eq. 14 with unit weights, as in the paper: the apparent attitude.
            let Ok(q) = attitude::q_method(&self.r_cam, &self.r_j2000, None) else { break };
            let rms = self.fit_residuals(&q);
            self.attitude_stats.n_fit = self.fit_idx.len() as u32;
            self.attitude_stats.rms_px = rms;
            q_meas = Some((q, rms));
            let worst = self.residual_px.iter().copied().fold(0.0, f64::max);
            if round == rounds || worst <= max_residual_px {
                break;
            }
            // Drop the stars the fit does not explain and refit.
            self.drop_outliers(max_residual_px);
            q_meas = None;
        }
        q_meas
    }

    /// Camera (`r_cam`) and J2000 (`r_j2000`) directions of the stars of `fit_idx`.
    fn gather_fit_directions(&mut self) {
        self.r_cam.clear();
        self.r_j2000.clear();
        for &k in &self.fit_idx {
            let m = &self.matches[k as usize];
            let c = &self.clusters[m.cluster as usize];
            self.r_cam.push(self.dirs.get(m.cluster as usize).map_or_else(|| self.camera.unproject(&Vec2::new(c.x, c.y)), |d| d.0));
            self.r_j2000.push(self.match_los.get(k as usize).copied().unwrap_or_else(|| self.catalog.los_j2000(m.star)));
        }
    }

    /// Reprojection residual of each star of `fit_idx` under the apparent attitude `q`, pixels
    /// (into `residual_px`, infinite when a star does not project), and their RMS.
    fn fit_residuals(&mut self, q: &Quat) -> f64 {
        self.residual_px.clear();
        let mut sum2 = 0.0;
        for (i, &k) in self.fit_idx.iter().enumerate() {
            let c = &self.clusters[self.matches[k as usize].cluster as usize];
            let d = match self.camera.project(&(q * self.r_j2000[i])) {
                Some(p) => ((p.x - c.x).powi(2) + (p.y - c.y).powi(2)).sqrt(),
                None => f64::INFINITY,
            };
            self.residual_px.push(d);
            sum2 += d * d;
        }
        (sum2 / self.fit_idx.len() as f64).sqrt()
    }

    /// Keep the stars of `fit_idx` whose residual is at most `max_residual_px`, in order.
    fn drop_outliers(&mut self, max_residual_px: f64) {
        let mut keep = 0;
        for i in 0..self.fit_idx.len() {
            if self.residual_px[i] <= max_residual_px {
                self.fit_idx[keep] = self.fit_idx[i];
                keep += 1;
            }
        }
        self.fit_idx.truncate(keep);
    }

    /// Eq. 16 with this frame's mount measurement, or, in robust mode when the consensus
    /// correction moved the image by more than [`ACQUISITION_OFFSET_PX`], the filter reset to it.
    fn update_mount(&mut self, mount_new: &Quat, starid: &StarIdStats) {
        if self.config.mode == Mode::Robust
            && starid.consensus_used
            && correction_shift_px(&self.camera, &self.identifier.last_correction()) > ACQUISITION_OFFSET_PX
        {
            self.mount.reset_to(mount_new);
            self.attitude_stats.reset = true;
        } else {
            self.mount.update_weighted(mount_new, self.mount_weight());
        }
    }

    /// Weight of this frame's mount measurement in the filter: `n / (n + MOUNT_WEIGHT_N_REF)` for
    /// the `n` stars of the final fit in robust mode, 1 in paper mode (eq. 16 as published).
    fn mount_weight(&self) -> f64 {
        match self.config.mode {
            Mode::Paper => 1.0,
            Mode::Robust => {
                let n = self.attitude_stats.n_fit as f64;
                n / (n + MOUNT_WEIGHT_N_REF)
            }
        }
    }
}

/// The mount filter of a mode: eq. 16 with a fixed lambda in paper mode, with the start-up
/// schedule in robust mode.
pub(super) fn new_mount_filter(mode: Mode, q_prior: Quat, lambda: f64) -> MountFilter {
    match mode {
        Mode::Paper => MountFilter::new(q_prior, lambda),
        Mode::Robust => MountFilter::with_startup(q_prior, lambda),
    }
}

/// Largest image displacement caused by the camera-frame correction `q_corr`, over the principal
/// point and the four image corners, pixels. Unlike the offset at the principal point this also
/// sees a pure roll about the boresight.
fn correction_shift_px(camera: &CameraModel, q_corr: &Quat) -> f64 {
    let (w, h) = (camera.width as f64 - 0.5, camera.height as f64 - 0.5);
    let mut worst: f64 = 0.0;
    for p in [Vec2::new(camera.cx, camera.cy), Vec2::new(-0.5, -0.5), Vec2::new(w, -0.5), Vec2::new(-0.5, h), Vec2::new(w, h)] {
        match camera.project(&(q_corr * camera.unproject(&p))) {
            Some(q) => worst = worst.max((q - p).norm()),
            None => return f64::INFINITY,
        }
    }
    worst
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::StarCatalog;
    use crate::pipeline::{Capacities, PipelineConfig};

    fn processor(config: PipelineConfig) -> FrameProcessor {
        let catalog = StarCatalog::new(&[0.1, 0.2], &[0.3, 0.4], &[3.0, 4.0], &[1, 2]).unwrap();
        FrameProcessor::new(config, CameraModel::vbs(), catalog, Quat::identity(), Capacities::default()).unwrap()
    }

    #[test]
    fn test_mount_weight_follows_the_star_count_in_robust_mode_only() {
        let mut fp = processor(PipelineConfig::robust());
        assert!(fp.mount.has_startup());
        for (n, expected) in [(4u32, 4.0 / 14.0), (10, 0.5), (150, 150.0 / 160.0)] {
            fp.attitude_stats.n_fit = n;
            assert!((fp.mount_weight() - expected).abs() < 1e-15, "{n}");
        }
        let mut fp = processor(PipelineConfig::paper());
        assert!(!fp.mount.has_startup());
        fp.attitude_stats.n_fit = 4;
        assert_eq!(fp.mount_weight(), 1.0);
        // reset() keeps the mode's filter.
        fp.reset();
        assert!(!fp.mount.has_startup());
        let mut fp = processor(PipelineConfig::robust());
        fp.reset();
        assert!(fp.mount.has_startup() && fp.mount.n_updates() == 0);
    }
}
