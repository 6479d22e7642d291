//! The far range workflow of the paper's Fig. 1, one frame at a time.
//!
//! OWNER: identification.
//!
//! `FrameProcessor::new` sizes every buffer; `process_frame` does not allocate. Per frame:
//! 0. check the input (image size against the camera, time finite and strictly increasing,
//!    finite attitude and velocity); a rejected frame leaves the state unchanged;
//! 1. detect clusters ([`crate::detect`]);
//! 2. aberration correction quaternion for this frame ([`crate::aberration`]);
//! 3. predict catalog stars with the apparent camera attitude and mark clusters, skipping those on
//!    the hot-pixel map ([`crate::starid`]);
//! 4. link to the previous frame, update velocities and hot spots ([`crate::track`]);
//! 5. choose the target ([`crate::target`]);
//! 6. if enough stars: q-method, mount of eq. 15, filter of eq. 16 ([`crate::attitude`]);
//! 7. line of sight of eq. 17 with the aberration-corrected camera attitude.
//!
//! `Mode::Paper` and `Mode::Robust` are two compositions of the same stages, selected by the
//! per-stage methods in [`PipelineConfig`]; see [`PipelineConfig::paper`] and
//! [`PipelineConfig::robust`]. `mode` itself selects two behaviours of the attitude step that only
//! make sense with consensus identification: in `Robust`, a star whose residual after the q-method
//! exceeds `max_residual_px` is dropped and the fit repeated (at most [`MAX_OUTLIER_ROUNDS`]
//! times), and when the correction found by consensus identification moves the principal point
//! or an image corner by more than [`ACQUISITION_OFFSET_PX`] the mount filter is reset to the new
//! mount instead of blended (acquisition), so that a 1 deg mount error, tilt or roll, is absorbed
//! on the first frame with stars. Two more robust-mode behaviours: the mount filter starts with
//! the start-up schedule of [`MountFilter::with_startup`] (first measurement outright, then the
//! running mean until eq. 16's lambda applies) with each measurement weighted by its number of
//! stars ([`MOUNT_WEIGHT_N_REF`]), and the reported centre of a target cluster cut
//! by an ROI window edge or the image border is estimated from its intact side
//! ([`crate::truncation`]); the tracker and the target selector keep the eq. 1 centroid, so a
//! report from the selector's motion model (merged with a star, coasted) gets the offset the
//! last correction measured while the target stays reported.
//!
//! Attitudes and aberration (see [`crate::aberration`]): the a-priori true camera attitude of a
//! frame is `q_cam_from_j2000 = q_cam_from_body * q_body_from_j2000` (filtered mount, telemetry);
//! stars are predicted with the apparent attitude `q_aberration^-1 * q_cam_from_j2000`; the
//! q-method fits the apparent attitude, `q_aberration * q_apparent` is the true one, whose mount
//! (eq. 15) enters the filter (eq. 16). The tracker and the target selector get the apparent
//! attitude corrected by the consensus step when it applied one (so their frame-to-frame
//! attitude change is the real one even while the mount estimate is being acquired). The frame's
//! reported attitude, used for the line of sight of eq. 17, is the filtered mount after this
//! frame's update composed with the telemetry attitude.
//!
//! [`FrameProcessor::process_frame`] reads as Fig. 1: one private method per box, called in the
//! order above. The boxes that are not a call into their stage's module live apart: the attitude
//! step in `attitude_step.rs`, the target report and its line of sight in `line_of_sight.rs`, the
//! result table in `result.rs`; the configuration in `config.rs`.

mod attitude_step;
mod config;
mod line_of_sight;
mod result;

pub use attitude_step::{AttitudeStats, ACQUISITION_OFFSET_PX, MAX_OUTLIER_ROUNDS, MIN_FIT_PIXELS, MOUNT_WEIGHT_N_REF};
pub use config::{AttitudeConfig, Capacities, Mode, PipelineConfig};
pub use result::{ClusterClass, ClusterTable, FrameResult, FrameStatus, TargetReport};

use crate::aberration;
use crate::attitude::MountFilter;
use crate::camera::CameraModel;
use crate::catalog::StarCatalog;
use crate::detect::{Cluster, DetectCapacity, DetectStats, Detector, ImageError, ImageView, Pixel};
use crate::starid::{StarIdStats, StarIdentifier, StarMatch};
use crate::target::{TargetChoice, TargetFrame, TargetSelector};
use crate::track::{TrackFrame, TrackStats, Tracker};
use crate::truncation::{Fallback, TruncationFix};
use crate::{Error, Quat, Vec2, Vec3};
use attitude_step::new_mount_filter;
use result::FrameSummary;

/// One frame in.
#[derive(Debug, Clone, Copy)]
pub struct FrameInput<'a, T: Pixel> {
    /// The image, borrowed.
    pub image: ImageView<'a, T>,
    /// Exposure mid-time, TT seconds since J2000.0; strictly increasing.
    pub t_j2000_s: f64,
    /// Spacecraft attitude from the attitude system.
    pub q_body_from_j2000: Quat,
    /// Spacecraft orbital velocity in J2000, m/s, if known.
    pub v_j2000_mps: Option<Vec3>,
}

/// The pipeline with its state carried over frames.
#[derive(Debug)]
pub struct FrameProcessor {
    config: PipelineConfig,
    camera: CameraModel,
    catalog: StarCatalog,
    q_cam_from_body_prior: Quat,
    detector: Detector,
    identifier: StarIdentifier,
    tracker: Tracker,
    selector: TargetSelector,
    mount: MountFilter,
    /// Time of the last accepted frame.
    last_t_j2000_s: Option<f64>,
    clusters: Vec<Cluster>,
    /// Unit camera direction of each cluster's centre and whether the inverse accepted it
    /// ([`CameraModel::unproject_with_status`], computed in lockstep batches by
    /// [`CameraModel::unproject_all_with_status`]): one unprojection per cluster and frame,
    /// shared by identification, tracking and the attitude fit.
    dirs: Vec<(Vec3, bool)>,
    /// Clusters with a finite centre sorted by (x, index), the sort keys and the radix sort's
    /// second buffer ([`crate::track::clusters_by_x`]): sorted once per frame for star identification and the
    /// tracker.
    x_order: Vec<u32>,
    x_keys: Vec<u128>,
    x_keys_tmp: Vec<u128>,
    skip: Vec<bool>,
    matches: Vec<StarMatch>,
    star_of: Vec<Option<u32>>,
    star_mag: Vec<f64>,
    /// Catalog id of each cluster's star, 0 when none.
    star_hip: Vec<u32>,
    /// J2000 direction of each match's star (same order as `matches`).
    match_los: Vec<Vec3>,
    /// Matches entering the q-method (indices into `matches`).
    fit_idx: Vec<u32>,
    r_cam: Vec<Vec3>,
    r_j2000: Vec<Vec3>,
    residual_px: Vec<f64>,
    attitude_stats: AttitudeStats,
    /// What the truncation correction did on the last frame (`None`: not attempted).
    truncation: Option<Result<TruncationFix, Fallback>>,
    /// Corrected minus eq. 1 centre of the last measured target report, while the target keeps
    /// being reported (applied to reports from the selector's motion model).
    truncation_offset: Option<[f64; 2]>,
    result: FrameResult,
}

impl FrameProcessor {
    /// Configure once: validate, size every buffer.
    pub fn new(
        config: PipelineConfig,
        camera: CameraModel,
        catalog: StarCatalog,
        q_cam_from_body_prior: Quat,
        capacities: Capacities,
    ) -> crate::Result<Self> {
        config.validate()?;
        capacities.validate()?;
        let q_prior = checked_quat(&q_cam_from_body_prior)
            .ok_or_else(|| Error::Config { field: "q_cam_from_body_prior", reason: "not a finite unit quaternion".into() })?;
        let n = capacities.max_clusters;
        let detector = Detector::new(
            config.detect.clone(),
            camera.width as usize,
            camera.height as usize,
            camera.saturation,
            DetectCapacity { max_clusters: n, max_runs: capacities.max_runs },
        )?;
        let mut identifier = StarIdentifier::new(config.starid.clone(), capacities.max_stars, n)?;
        identifier.reserve_catalog(catalog.len());
        let tracker = Tracker::new(config.track.clone(), n, capacities.max_hot)?;
        let selector = TargetSelector::new(config.target.clone(), n)?;
        let mount = new_mount_filter(config.mode, q_prior, config.attitude.lambda);
        Ok(Self {
            config,
            camera,
            catalog,
            q_cam_from_body_prior: q_prior,
            detector,
            identifier,
            tracker,
            selector,
            mount,
            last_t_j2000_s: None,
            clusters: Vec::with_capacity(n),
            dirs: Vec::with_capacity(n),
            x_order: Vec::with_capacity(n),
            x_keys: Vec::with_capacity(n),
            x_keys_tmp: Vec::with_capacity(n),
            skip: Vec::with_capacity(n),
            matches: Vec::with_capacity(n),
            star_of: Vec::with_capacity(n),
            star_mag: Vec::with_capacity(n),
            star_hip: Vec::with_capacity(n),
            match_los: Vec::with_capacity(n),
            fit_idx: Vec::with_capacity(n),
            r_cam: Vec::with_capacity(n),
            r_j2000: Vec::with_capacity(n),
            residual_px: Vec::with_capacity(n),
            attitude_stats: AttitudeStats::default(),
            truncation: None,
            truncation_offset: None,
            result: FrameResult::new(n, q_prior),
        })
    }

    /// Seed the hot-pixel map with known hot pixels (the spec's `hotspots.csv`), pixels.
    pub fn set_hotspots(&mut self, xy_px: &[[f64; 2]]) {
        self.tracker.set_user_hotspots(xy_px);
    }

    /// Process one frame. Errors only for invalid input (wrong image size, non-finite or
    /// non-increasing time, bad quaternion or velocity); a frame where nothing is found is an
    /// `Ok` result with a status.
    ///
    /// A frame rejected with an error leaves the state unchanged.
    pub fn process_frame<T: Pixel>(&mut self, input: &FrameInput<'_, T>) -> crate::Result<&FrameResult> {
        // 0. Input checks, before any state changes.
        let (t, q_body) = self.check_input(input)?;

        // 1. Clusters (eq. 1-2).
        let detect = self.detect_clusters(&input.image)?;
        self.last_t_j2000_s = Some(t);

        // 2. Aberration (eq. 18-24) for the a-priori true attitude, and the apparent attitude.
        let (q_ab, q_apparent) = self.apparent_attitude(t, &q_body, input.v_j2000_mps.as_ref());

        // 3. Stars (eq. 3-4), skipping clusters on the hot-pixel map.
        self.mark_hot_spots();
        let starid = self.identify_stars(&q_apparent);
        let q_apparent_best = self.identifier.last_correction() * q_apparent;
        self.gather_matched_stars();

        // 4. Tracking (eq. 5-10) and hot spots.
        let track = self.track_clusters(t, &q_apparent_best);

        // 5. Target (eq. 11-13 or track based).
        let choice = self.select_target(t, &q_apparent_best);
        let target_cluster = choice.and_then(|c| c.cluster);

        // 6. Camera attitude (eq. 14-16).
        let attitude_updated = self.update_attitude(&q_body, &q_ab, &starid, target_cluster);

        // 7. Line of sight (eq. 17) with the filtered mount, from the truncation-corrected centre
        // in robust mode.
        let q_cam_from_body = *self.mount.q_cam_from_body();
        let q_cam = q_cam_from_body * q_body;
        let target = self.report_target(&input.image, choice, &q_cam);

        self.write_result(FrameSummary {
            target,
            target_cluster,
            q_cam_from_j2000: q_cam,
            q_cam_from_body,
            q_aberration: q_ab,
            attitude_updated,
            detect,
            starid,
            track,
        });
        Ok(&self.result)
    }

    /// Step 0: the frame's time and normalised attitude, or the error naming the input that is
    /// wrong (image size against the camera, time not finite or not after the last frame's,
    /// attitude not a finite unit quaternion, velocity not finite).
    fn check_input<T: Pixel>(&self, input: &FrameInput<'_, T>) -> crate::Result<(f64, Quat)> {
        let (w, h) = (input.image.width(), input.image.height());
        if w != self.camera.width as usize || h != self.camera.height as usize {
            return Err(Error::Image(ImageError::SizeMismatch {
                width: w,
                height: h,
                expected_width: self.camera.width as usize,
                expected_height: self.camera.height as usize,
            }));
        }
        let t = input.t_j2000_s;
        if !t.is_finite() {
            return Err(Error::Input { field: "t_j2000_s", reason: format!("not finite ({t})") });
        }
        if let Some(last) = self.last_t_j2000_s {
            if !(t > last) {
                return Err(Error::Input {
                    field: "t_j2000_s",
                    reason: format!("time must increase strictly: {t} s after {last} s"),
                });
            }
        }
        let q_body = checked_quat(&input.q_body_from_j2000).ok_or_else(|| Error::Input {
            field: "q_body_from_j2000",
            reason: "not a finite unit quaternion".into(),
        })?;
        if let Some(v) = &input.v_j2000_mps {
            if !v.iter().all(|x| x.is_finite()) {
                return Err(Error::Input { field: "v_j2000_mps", reason: "not finite".into() });
            }
        }
        Ok((t, q_body))
    }

    /// Step 1: the clusters of the image (eq. 1-2, [`crate::detect`]) into `clusters`.
    fn detect_clusters<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> crate::Result<DetectStats> {
        self.detector.detect(image, &mut self.clusters).map_err(Error::Image)
    }

    /// Step 2: the aberration correction quaternion (eq. 18-24) for the a-priori true camera
    /// attitude (filtered mount and telemetry), and the apparent attitude the stars are predicted
    /// with: `(q_aberration, q_apparent)`.
    fn apparent_attitude(&self, t: f64, q_body: &Quat, v_j2000_mps: Option<&Vec3>) -> (Quat, Quat) {
        let q_cam_prior = *self.mount.q_cam_from_body() * q_body;
        let q_ab = aberration::aberration_quaternion(&self.config.aberration, &q_cam_prior, t, v_j2000_mps);
        let q_apparent = q_ab.inverse() * q_cam_prior;
        (q_ab, q_apparent)
    }

    /// Step 3, hot spots: mark the clusters on the tracker's hot-pixel map (`skip`), which star
    /// identification passes over.
    fn mark_hot_spots(&mut self) {
        self.skip.clear();
        self.tracker.mark_hot(&self.clusters, &mut self.skip);
    }

    /// Step 3, stars (eq. 3-4, [`crate::starid`]): each cluster's camera direction (`dirs`), the
    /// clusters in x order (`x_order`), then the catalog stars predicted with the apparent
    /// attitude and matched to clusters (`matches`).
    fn identify_stars(&mut self, q_apparent: &Quat) -> StarIdStats {
        self.dirs.clear();
        self.camera.unproject_all_with_status(self.clusters.iter().map(|c| Vec2::new(c.x, c.y)), &mut self.dirs);
        crate::track::clusters_by_x(&self.clusters, &mut self.x_keys, &mut self.x_keys_tmp, &mut self.x_order);
        self.identifier.identify_with_dirs(
            &self.clusters,
            &self.skip,
            &self.catalog,
            &self.camera,
            q_apparent,
            &self.dirs,
            &self.x_order,
            &mut self.matches,
        )
    }

    /// Step 3, what later stages read of the matched stars: each cluster's star, magnitude and
    /// catalog id, and each match's J2000 direction.
    fn gather_matched_stars(&mut self) {
        let n = self.clusters.len();
        self.star_of.clear();
        self.star_of.resize(n, None);
        self.star_mag.clear();
        self.star_mag.resize(n, f64::NAN);
        self.star_hip.clear();
        self.star_hip.resize(n, 0);
        self.match_los.clear();
        // Everything later stages read of the matched stars, gathered in one pass: the catalog
        // reads are scattered and cache-cold after detection, and independent here, so their
        // misses overlap instead of stalling the result table and the attitude fit one by one.
        for m in &self.matches {
            let (los, mag, hip) = (self.catalog.los_j2000(m.star), self.catalog.mag(m.star), self.catalog.id(m.star));
            if self.match_los.len() < self.match_los.capacity() {
                self.match_los.push(los);
            }
            if let Some(slot) = self.star_of.get_mut(m.cluster as usize) {
                *slot = Some(m.star);
                self.star_mag[m.cluster as usize] = mag;
                self.star_hip[m.cluster as usize] = hip;
            }
        }
    }

    /// Step 4: link the clusters to the previous frame's, update velocities and hot spots
    /// (eq. 5-10, [`crate::track`]) under the apparent attitude corrected by consensus.
    fn track_clusters(&mut self, t: f64, q_apparent: &Quat) -> TrackStats {
        self.tracker.update_with_dirs(
            &TrackFrame { clusters: &self.clusters, star: &self.star_of, q_cam_from_j2000: q_apparent, t_j2000_s: t, camera: &self.camera },
            &self.dirs,
            &self.x_order,
        )
    }

    /// Step 5: the target by motion segmentation (eq. 11-13 or track based, [`crate::target`]).
    fn select_target(&mut self, t: f64, q_apparent: &Quat) -> Option<TargetChoice> {
        self.selector.select(&TargetFrame {
            clusters: &self.clusters,
            star: &self.star_of,
            star_mag: &self.star_mag,
            tracks: self.tracker.tracks(),
            q_cam_from_j2000: q_apparent,
            t_j2000_s: t,
            camera: &self.camera,
        })
    }

    /// Forget the history (tracks, target, mount back to the prior); keeps the hot-pixel map.
    ///
    /// The time order check restarts too: the next frame may have any time.
    pub fn reset(&mut self) {
        self.tracker.reset();
        self.selector.reset();
        self.mount = new_mount_filter(self.config.mode, self.q_cam_from_body_prior, self.config.attitude.lambda);
        self.truncation = None;
        self.truncation_offset = None;
        self.last_t_j2000_s = None;
        self.attitude_stats = AttitudeStats::default();
    }

    /// The configuration.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Current mount estimate.
    pub fn q_cam_from_body(&self) -> Quat {
        *self.mount.q_cam_from_body()
    }

    /// The result of the last processed frame.
    pub fn result(&self) -> &FrameResult {
        &self.result
    }

    /// What the attitude step did on the last frame.
    pub fn attitude_stats(&self) -> AttitudeStats {
        self.attitude_stats
    }

    /// What the truncation correction of the reported target did on the last frame: `None` when
    /// it was not tried (paper mode, no target, target not cut, merged or coasted), else the
    /// corrected centre or why the eq. 1 centroid was kept.
    pub fn last_truncation(&self) -> Option<Result<TruncationFix, Fallback>> {
        self.truncation
    }

    /// Star matches of the last frame.
    pub fn star_matches(&self) -> &[StarMatch] {
        &self.matches
    }

    /// The camera model.
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// The star catalog.
    pub fn catalog(&self) -> &StarCatalog {
        &self.catalog
    }
}

/// The quaternion normalised, or `None` if it is not finite or far from unit norm.
fn checked_quat(q: &Quat) -> Option<Quat> {
    let c = q.quaternion().coords;
    if !c.iter().all(|v| v.is_finite()) {
        return None;
    }
    let norm = c.norm();
    // The rule of `quat_from_xyzw` and of the sequence readers.
    if !(norm > crate::QUAT_NORM_MIN && norm < crate::QUAT_NORM_MAX) {
        return None;
    }
    Some(Quat::from_quaternion(*q.quaternion()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_checked_quat_normalises_and_rejects() {
        let raw = nalgebra::Quaternion::new(1.01, 0.0, 0.0, 0.0);
        let q = checked_quat(&Quat::new_unchecked(raw)).unwrap();
        assert!((q.quaternion().norm() - 1.0).abs() < 1e-15);
        assert!(checked_quat(&Quat::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0))).is_none());
        assert!(checked_quat(&Quat::new_unchecked(nalgebra::Quaternion::new(0.0, 0.0, 0.0, 0.0))).is_none());
    }
}
