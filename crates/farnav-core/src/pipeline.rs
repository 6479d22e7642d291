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

use crate::aberration::{self, AberrationConfig};
use crate::attitude::{self, MountFilter};
use crate::camera::CameraModel;
use crate::catalog::StarCatalog;
use crate::detect::{
    flags as dflags, BackgroundMode, Cluster, DetectCapacity, DetectConfig, DetectStats, Detector, ImageError, ImageView,
    Pixel, ThresholdMode,
};
use crate::starid::{StarIdConfig, StarIdMethod, StarIdStats, StarIdentifier, StarMatch};
use crate::target::{TargetChoice, TargetConfig, TargetFrame, TargetMethod, TargetSelector};
use crate::target::flags as tflags;
use crate::track::{HotspotMethod, TrackConfig, TrackFrame, TrackStats, Tracker};
use crate::truncation::{self, Fallback, TruncationFix};
use crate::{Error, Quat, Vec2, Vec3};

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
/// Largest accepted capacity of any buffer.
const MAX_CAPACITY: usize = 1 << 24;

/// Which composition of stages runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The paper's method as published.
    Paper,
    /// farnav's robust tracker (default).
    Robust,
}

/// Camera attitude estimation settings (paper 2.4).
#[derive(Debug, Clone, PartialEq)]
pub struct AttitudeConfig {
    /// Refine the camera mount from identified stars. Default `true`.
    pub estimate: bool,
    /// Fewest identified stars for an attitude update (paper n_min = 10). Default 4 (robust).
    pub n_min: u32,
    /// Weight of the previous mount estimate in eq. 16, [0, 1). Default 0.9 (smooths). Robust
    /// mode reaches it through the start-up schedule of [`MountFilter::with_startup`], with
    /// measurements weighted by their number of stars ([`MOUNT_WEIGHT_N_REF`]).
    pub lambda: f64,
    /// Largest star residual after the fit for a solution to be accepted, pixels. Default 2.0.
    pub max_residual_px: f64,
}

impl Default for AttitudeConfig {
    fn default() -> Self {
        Self { estimate: true, n_min: 4, lambda: 0.9, max_residual_px: 2.0 }
    }
}

/// Every parameter of the pipeline. Defaults are those of [`PipelineConfig::robust`].
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineConfig {
    /// Composition. Default `Robust`.
    pub mode: Mode,
    /// Cluster detection (I1, I2 or auto).
    pub detect: DetectConfig,
    /// Star identification (magnitude limit, match radius).
    pub starid: StarIdConfig,
    /// Tracking (omega_p, omega_s, Delta p_max, Delta s_max, N_min, v_min).
    pub track: TrackConfig,
    /// Target selection.
    pub target: TargetConfig,
    /// Attitude estimation (n_min, lambda).
    pub attitude: AttitudeConfig,
    /// Aberration correction on/off.
    pub aberration: AberrationConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self::robust()
    }
}

impl PipelineConfig {
    /// The paper's method: nearest-neighbour star marking, velocity hot spots, eq. 11-13 target,
    /// n_min = 10.
    pub fn paper() -> Self {
        Self {
            mode: Mode::Paper,
            detect: DetectConfig { threshold: ThresholdMode::Auto, background: BackgroundMode::Global, ..DetectConfig::default() },
            starid: StarIdConfig { method: StarIdMethod::Nearest, match_radius_px: 3.0, ..StarIdConfig::default() },
            track: TrackConfig::paper(),
            target: TargetConfig::paper(),
            attitude: AttitudeConfig { estimate: true, n_min: 10, lambda: 0.9, ..AttitudeConfig::default() },
            aberration: AberrationConfig::default(),
        }
    }
    /// farnav's robust composition (the default).
    pub fn robust() -> Self {
        Self {
            mode: Mode::Robust,
            detect: DetectConfig { threshold: ThresholdMode::Auto, background: BackgroundMode::Local, ..DetectConfig::default() },
            starid: StarIdConfig { method: StarIdMethod::Consensus, ..StarIdConfig::default() },
            track: TrackConfig { hotspot_method: HotspotMethod::Evidence, ..TrackConfig::default() },
            target: TargetConfig { method: TargetMethod::Track, ..TargetConfig::default() },
            attitude: AttitudeConfig { n_min: 4, ..AttitudeConfig::default() },
            aberration: AberrationConfig::default(),
        }
    }
    /// Check every field; the error names the field (`"starid.match_radius_px"`).
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |field: &'static str, reason: &str| Err(Error::Config { field, reason: reason.to_string() });
        let d = &self.detect;
        if !(d.i1.is_finite() && (0.0..=1.0).contains(&d.i1)) {
            return bad("detect.i1", "must be in [0, 1]");
        }
        if !(d.i2.is_finite() && d.i2 >= d.i1 && d.i2 <= 1.0) {
            return bad("detect.i2", "must be in [i1, 1]");
        }
        if !(d.k_low.is_finite() && d.k_low > 0.0) {
            return bad("detect.k_low", "must be finite and > 0");
        }
        if !(d.k_high.is_finite() && d.k_high >= d.k_low) {
            return bad("detect.k_high", "must be finite and >= k_low");
        }
        if d.mesh_px < 4 {
            return bad("detect.mesh_px", "must be at least 4");
        }
        if d.sample_step == 0 {
            return bad("detect.sample_step", "must be at least 1");
        }
        if d.min_pixels == 0 {
            return bad("detect.min_pixels", "must be at least 1");
        }
        self.starid.validate()?;
        self.track.validate()?;
        self.target.validate()?;
        let a = &self.attitude;
        if a.n_min < 2 {
            return bad("attitude.n_min", "must be at least 2 (the q-method needs two stars)");
        }
        if !(a.lambda.is_finite() && (0.0..1.0).contains(&a.lambda)) {
            return bad("attitude.lambda", "must be in [0, 1)");
        }
        if !(a.max_residual_px.is_finite() && a.max_residual_px > 0.0) {
            return bad("attitude.max_residual_px", "must be finite and > 0");
        }
        Ok(())
    }
}

/// Buffer capacities, fixed at construction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capacities {
    /// Most clusters per frame. Default 1024.
    pub max_clusters: usize,
    /// Most runs (row segments) of cluster pixels per frame, also the most pending fill seeds
    /// and clusters before the `max_clusters` cut (see `DetectCapacity::max_runs`). Default 65536.
    pub max_runs: usize,
    /// Most catalog stars predicted per frame. Default 1024.
    pub max_stars: usize,
    /// Most entries of the hot-pixel map. Default 4096.
    pub max_hot: usize,
}

impl Default for Capacities {
    fn default() -> Self {
        Self { max_clusters: 1024, max_runs: 65536, max_stars: 1024, max_hot: 4096 }
    }
}

impl Capacities {
    /// Check every field; the error names the field (`"capacities.max_clusters"`).
    pub fn validate(&self) -> crate::Result<()> {
        let check = |field: &'static str, v: usize| {
            if v == 0 || v > MAX_CAPACITY {
                Err(Error::Config { field, reason: format!("must be in [1, {MAX_CAPACITY}], got {v}") })
            } else {
                Ok(())
            }
        };
        check("capacities.max_clusters", self.max_clusters)?;
        check("capacities.max_runs", self.max_runs)?;
        check("capacities.max_stars", self.max_stars)?;
        check("capacities.max_hot", self.max_hot)
    }
}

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

/// Class of a cluster in the result.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClusterClass {
    /// Not identified.
    #[default]
    Unknown = 0,
    /// A catalog star.
    Star = 1,
    /// The target.
    Target = 2,
    /// A hot spot.
    Hotspot = 3,
}

/// Status of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FrameStatus {
    /// A target was reported.
    #[default]
    Target,
    /// No target reported (none found, or evidence too weak).
    NoTarget,
    /// No clusters at all.
    Empty,
}

/// The target report of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetReport {
    /// Measured centre x, distorted pixels.
    pub x_px: f64,
    /// Measured centre y, distorted pixels.
    pub y_px: f64,
    /// Unit line of sight, J2000 (eq. 17).
    pub los_j2000: Vec3,
    /// Confidence in [0, 1].
    pub confidence: f64,
    /// Bit set of [`crate::target::flags`].
    pub flags: u32,
    /// Cluster index, if the report is a measured cluster.
    pub cluster: Option<u32>,
}

/// Per-cluster table of a frame, struct of arrays, sized at construction.
#[derive(Debug, Clone, Default)]
pub struct ClusterTable {
    /// Centre x, pixels.
    pub x: Vec<f64>,
    /// Centre y, pixels.
    pub y: Vec<f64>,
    /// Weighted size (eq. 2).
    pub weighted_size: Vec<f64>,
    /// Pixel count.
    pub n_pixels: Vec<u32>,
    /// Peak intensity.
    pub peak: Vec<f64>,
    /// Detection flags ([`crate::detect::flags`]).
    pub flags: Vec<u32>,
    /// Class.
    pub class: Vec<ClusterClass>,
    /// Catalog id (HIP) when a star, else 0.
    pub hip: Vec<u32>,
    /// Track id, 0 when none.
    pub track_id: Vec<u32>,
}

/// One frame out.
#[derive(Debug, Clone)]
pub struct FrameResult {
    /// Frame status.
    pub status: FrameStatus,
    /// The target, if reported.
    pub target: Option<TargetReport>,
    /// Camera attitude used for this frame (aberration corrected), always set.
    pub q_cam_from_j2000: Quat,
    /// Mount estimate used for this frame.
    pub q_cam_from_body: Quat,
    /// Aberration correction quaternion of eq. 24 (identity when off).
    pub q_aberration: Quat,
    /// The q-method ran and the mount filter was updated on this frame.
    pub attitude_updated: bool,
    /// Clusters detected.
    pub n_clusters: u32,
    /// Clusters identified as stars.
    pub n_stars: u32,
    /// Clusters marked as hot spots.
    pub n_hotspots: u32,
    /// Per-cluster table.
    pub clusters: ClusterTable,
    /// Detector statistics.
    pub detect: DetectStats,
    /// Star identification statistics.
    pub starid: StarIdStats,
    /// Tracking statistics.
    pub track: TrackStats,
}

impl ClusterTable {
    /// Empty table whose vectors hold `n` clusters without reallocating.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            weighted_size: Vec::with_capacity(n),
            n_pixels: Vec::with_capacity(n),
            peak: Vec::with_capacity(n),
            flags: Vec::with_capacity(n),
            class: Vec::with_capacity(n),
            hip: Vec::with_capacity(n),
            track_id: Vec::with_capacity(n),
        }
    }

    /// Number of clusters in the table.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True when the table has no clusters.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Rows every column holds without reallocating.
    fn capacity(&self) -> usize {
        let c = [self.x.capacity(), self.y.capacity(), self.weighted_size.capacity(), self.n_pixels.capacity(), self.peak.capacity()];
        let d = [self.flags.capacity(), self.class.capacity(), self.hip.capacity(), self.track_id.capacity()];
        c.into_iter().chain(d).min().unwrap_or(0)
    }

    fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.weighted_size.clear();
        self.n_pixels.clear();
        self.peak.clear();
        self.flags.clear();
        self.class.clear();
        self.hip.clear();
        self.track_id.clear();
    }
}

impl FrameResult {
    fn new(max_clusters: usize, q_cam_from_body: Quat) -> Self {
        Self {
            status: FrameStatus::Empty,
            target: None,
            q_cam_from_j2000: Quat::identity(),
            q_cam_from_body,
            q_aberration: Quat::identity(),
            attitude_updated: false,
            n_clusters: 0,
            n_stars: 0,
            n_hotspots: 0,
            clusters: ClusterTable::with_capacity(max_clusters),
            detect: DetectStats::default(),
            starid: StarIdStats::default(),
            track: TrackStats::default(),
        }
    }
}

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

        // 1. Clusters (eq. 1-2).
        let detect_stats = self.detector.detect(&input.image, &mut self.clusters).map_err(Error::Image)?;
        self.last_t_j2000_s = Some(t);
        let n = self.clusters.len();

        // 2. Aberration (eq. 18-24) for the a-priori true attitude.
        let q_cam_prior = *self.mount.q_cam_from_body() * q_body;
        let q_ab = aberration::aberration_quaternion(&self.config.aberration, &q_cam_prior, t, input.v_j2000_mps.as_ref());
        let q_apparent = q_ab.inverse() * q_cam_prior;

        // 3. Stars (eq. 3-4), skipping clusters on the hot-pixel map.
        self.skip.clear();
        self.tracker.mark_hot(&self.clusters, &mut self.skip);
        self.dirs.clear();
        self.camera.unproject_all_with_status(self.clusters.iter().map(|c| Vec2::new(c.x, c.y)), &mut self.dirs);
        crate::track::clusters_by_x(&self.clusters, &mut self.x_keys, &mut self.x_keys_tmp, &mut self.x_order);
        let starid_stats = self.identifier.identify_with_dirs(
            &self.clusters,
            &self.skip,
            &self.catalog,
            &self.camera,
            &q_apparent,
            &self.dirs,
            &self.x_order,
            &mut self.matches,
        );
        let q_apparent_best = self.identifier.last_correction() * q_apparent;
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

        // 4. Tracking (eq. 5-10) and hot spots.
        let track_stats = self.tracker.update_with_dirs(
            &TrackFrame {
                clusters: &self.clusters,
                star: &self.star_of,
                q_cam_from_j2000: &q_apparent_best,
                t_j2000_s: t,
                camera: &self.camera,
            },
            &self.dirs,
            &self.x_order,
        );

        // 5. Target (eq. 11-13 or track based).
        let choice = self.selector.select(&TargetFrame {
            clusters: &self.clusters,
            star: &self.star_of,
            star_mag: &self.star_mag,
            tracks: self.tracker.tracks(),
            q_cam_from_j2000: &q_apparent_best,
            t_j2000_s: t,
            camera: &self.camera,
        });
        let target_cluster = choice.and_then(|c| c.cluster);

        // 6. Camera attitude (eq. 14-16).
        let attitude_updated = self.update_attitude(&q_body, &q_ab, &starid_stats, target_cluster);

        // 7. Line of sight (eq. 17) with the filtered mount, from the truncation-corrected centre
        // in robust mode.
        let q_cam_from_body = *self.mount.q_cam_from_body();
        let q_cam = q_cam_from_body * q_body;
        self.truncation = None;
        let target = match choice {
            Some(c) if n > 0 && c.x_px.is_finite() && c.y_px.is_finite() => {
                let (x_px, y_px) = if c.flags & (tflags::MERGED_STAR | tflags::COASTED) != 0 {
                    // The selector's motion model runs on eq. 1 centroids: its position carries
                    // the truncation bias of the frames before, which the last correction measured.
                    let d = self.truncation_offset.unwrap_or([0.0, 0.0]);
                    (c.x_px + d[0], c.y_px + d[1])
                } else {
                    match self.truncation_fix(&input.image, &c) {
                        Some(Ok(fix)) if fix.x_px.is_finite() && fix.y_px.is_finite() => {
                            self.truncation_offset = Some([fix.x_px - c.x_px, fix.y_px - c.y_px]);
                            (fix.x_px, fix.y_px)
                        }
                        _ => {
                            self.truncation_offset = None;
                            (c.x_px, c.y_px)
                        }
                    }
                };
                let r_cam = self.camera.unproject(&Vec2::new(x_px, y_px));
                let los = attitude::los_j2000(&q_cam, &r_cam);
                los.iter().all(|v| v.is_finite()).then_some(TargetReport {
                    x_px,
                    y_px,
                    los_j2000: los,
                    confidence: c.confidence,
                    flags: c.flags,
                    cluster: c.cluster,
                })
            }
            _ => None,
        };
        if target.is_none() {
            self.truncation_offset = None;
        }

        // The result, column by column (each column one bounded copy loop).
        let tracks = self.tracker.tracks();
        let r = &mut self.result;
        let t = &mut r.clusters;
        t.clear();
        let rows = n.min(t.capacity());
        let cl = &self.clusters[..rows];
        t.x.extend(cl.iter().map(|c| c.x));
        t.y.extend(cl.iter().map(|c| c.y));
        t.weighted_size.extend(cl.iter().map(|c| c.weighted_size));
        t.n_pixels.extend(cl.iter().map(|c| c.n_pixels));
        t.peak.extend(cl.iter().map(|c| c.peak));
        t.flags.extend(cl.iter().map(|c| c.flags));
        t.hip.extend_from_slice(&self.star_hip[..rows]);
        t.track_id.extend((0..rows).map(|j| tracks.get(j).map_or(0, |t| t.track_id)));
        let target_j = if target.is_some() { target_cluster.map(|j| j as usize) } else { None };
        let (mut n_stars, mut n_hot) = (0u32, 0u32);
        for j in 0..n {
            let hot = self.skip[j] || tracks.get(j).is_some_and(|t| t.hot);
            let class = if target_j == Some(j) {
                ClusterClass::Target
            } else if self.star_of[j].is_some() {
                n_stars += 1;
                ClusterClass::Star
            } else if hot {
                n_hot += 1;
                ClusterClass::Hotspot
            } else {
                ClusterClass::Unknown
            };
            if j < rows {
                t.class.push(class);
            }
        }
        r.status = if n == 0 {
            FrameStatus::Empty
        } else if target.is_some() {
            FrameStatus::Target
        } else {
            FrameStatus::NoTarget
        };
        r.target = target;
        r.q_cam_from_j2000 = q_cam;
        r.q_cam_from_body = q_cam_from_body;
        r.q_aberration = q_ab;
        r.attitude_updated = attitude_updated;
        r.n_clusters = n as u32;
        r.n_stars = n_stars;
        r.n_hotspots = n_hot;
        r.detect = detect_stats;
        r.starid = starid_stats;
        r.track = track_stats;
        Ok(&self.result)
    }

    /// Robust mode: the truncation-aware centre ([`crate::truncation`]) of the chosen target when
    /// its cluster touches exact zeros or the image border and the choice is that cluster's eq. 1
    /// centroid (not a merged or coasted position); records the outcome. `None` when not tried.
    fn truncation_fix<T: Pixel>(&mut self, image: &ImageView<'_, T>, choice: &TargetChoice) -> Option<Result<TruncationFix, Fallback>> {
        if self.config.mode != Mode::Robust
            || choice.flags & (tflags::TRUNCATED | tflags::IMAGE_BORDER) == 0
            || choice.flags & (tflags::MERGED_STAR | tflags::COASTED) != 0
        {
            return None;
        }
        let c = self.clusters.get(choice.cluster? as usize)?;
        if c.x != choice.x_px || c.y != choice.y_px {
            return None;
        }
        let d = &self.config.detect;
        let threshold = match d.threshold {
            ThresholdMode::Fixed => d.i1,
            ThresholdMode::Auto => {
                let (b, sigma) = self.detector.background_at(c.x, c.y);
                b + d.k_low * sigma
            }
        };
        let out = truncation::truncation_centre(image, c, threshold, self.camera.saturation, self.camera.fy / self.camera.fx);
        self.truncation = Some(out);
        Some(out)
    }

    /// Step 6: q-method on the usable matches (eq. 14), true attitude through the aberration
    /// correction, mount of eq. 15, residual check, filter of eq. 16 (or reset on acquisition).
    fn update_attitude(&mut self, q_body: &Quat, q_ab: &Quat, starid: &StarIdStats, target: Option<u32>) -> bool {
        self.attitude_stats = AttitudeStats { rms_px: f64::NAN, ..AttitudeStats::default() };
        let cfg = &self.config.attitude;
        if !cfg.estimate {
            return false;
        }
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
        let n_min = cfg.n_min as usize;
        let rounds = if self.config.mode == Mode::Robust { MAX_OUTLIER_ROUNDS } else { 0 };
        let mut q_meas = None;
        for round in 0..=rounds {
            if self.fit_idx.len() < n_min {
                break;
            }
            self.r_cam.clear();
            self.r_j2000.clear();
            for &k in &self.fit_idx {
                let m = &self.matches[k as usize];
                let c = &self.clusters[m.cluster as usize];
                self.r_cam.push(self.dirs.get(m.cluster as usize).map_or_else(|| self.camera.unproject(&Vec2::new(c.x, c.y)), |d| d.0));
                self.r_j2000.push(self.match_los.get(k as usize).copied().unwrap_or_else(|| self.catalog.los_j2000(m.star)));
            }
            // eq. 14 with unit weights, as in the paper: the apparent attitude.
            let Ok(q) = attitude::q_method(&self.r_cam, &self.r_j2000, None) else { break };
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
            let rms = (sum2 / self.fit_idx.len() as f64).sqrt();
            self.attitude_stats.n_fit = self.fit_idx.len() as u32;
            self.attitude_stats.rms_px = rms;
            q_meas = Some((q, rms));
            let worst = self.residual_px.iter().copied().fold(0.0, f64::max);
            if round == rounds || worst <= cfg.max_residual_px {
                break;
            }
            // Drop the stars the fit does not explain and refit.
            let mut keep = 0;
            for i in 0..self.fit_idx.len() {
                if self.residual_px[i] <= cfg.max_residual_px {
                    self.fit_idx[keep] = self.fit_idx[i];
                    keep += 1;
                }
            }
            self.fit_idx.truncate(keep);
            q_meas = None;
        }
        let Some((q_apparent_meas, rms)) = q_meas else { return false };
        if !(rms <= cfg.max_residual_px) {
            self.attitude_stats.rejected = true;
            return false;
        }
        let q_true = q_ab * q_apparent_meas;
        let mount_new = attitude::mount_from_attitudes(&q_true, q_body);
        if self.config.mode == Mode::Robust
            && starid.consensus_used
            && correction_shift_px(&self.camera, &self.identifier.last_correction()) > ACQUISITION_OFFSET_PX
        {
            self.mount.reset_to(&mount_new);
            self.attitude_stats.reset = true;
        } else {
            self.mount.update_weighted(&mount_new, self.mount_weight());
        }
        true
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

/// The mount filter of a mode: eq. 16 with a fixed lambda in paper mode, with the start-up
/// schedule in robust mode.
fn new_mount_filter(mode: Mode, q_prior: Quat, lambda: f64) -> MountFilter {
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

/// The quaternion normalised, or `None` if it is not finite or far from unit norm.
fn checked_quat(q: &Quat) -> Option<Quat> {
    let c = q.quaternion().coords;
    if !c.iter().all(|v| v.is_finite()) {
        return None;
    }
    let norm = c.norm();
    if !(norm > 0.5 && norm < 2.0) {
        return None;
    }
    Some(Quat::from_quaternion(*q.quaternion()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_paper_and_robust_compositions() {
        let p = PipelineConfig::paper();
        assert_eq!(p.mode, Mode::Paper);
        assert_eq!((p.detect.threshold, p.detect.background), (ThresholdMode::Auto, BackgroundMode::Global));
        assert_eq!(p.starid.method, StarIdMethod::Nearest);
        assert_eq!(p.starid.match_radius_px, 3.0);
        assert_eq!(p.track.hotspot_method, HotspotMethod::Velocity);
        assert_eq!(p.target.method, TargetMethod::Paper);
        assert_eq!((p.attitude.n_min, p.attitude.lambda), (10, 0.9));
        assert!(p.aberration.enabled && p.aberration.annual && p.aberration.orbital);
        let r = PipelineConfig::robust();
        assert_eq!(r.mode, Mode::Robust);
        assert_eq!((r.detect.threshold, r.detect.background), (ThresholdMode::Auto, BackgroundMode::Local));
        assert_eq!(r.starid.method, StarIdMethod::Consensus);
        assert_eq!(r.track.hotspot_method, HotspotMethod::Evidence);
        assert_eq!(r.target.method, TargetMethod::Track);
        assert_eq!(r.attitude.n_min, 4);
        assert_eq!(PipelineConfig::default(), r);
        assert!(p.validate().is_ok() && r.validate().is_ok());
    }

    #[test]
    fn test_validate_names_the_bad_field() {
        let field_of = |c: PipelineConfig| match c.validate() {
            Err(Error::Config { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let mut c = PipelineConfig::robust();
        c.detect.i2 = 0.01;
        assert_eq!(field_of(c), "detect.i2");
        let mut c = PipelineConfig::robust();
        c.starid.match_radius_px = f64::NAN;
        assert_eq!(field_of(c), "starid.match_radius_px");
        let mut c = PipelineConfig::paper();
        c.track.dp_max_px = -1.0;
        assert_eq!(field_of(c), "track.dp_max_px");
        let mut c = PipelineConfig::paper();
        c.target.min_confidence = 2.0;
        assert_eq!(field_of(c), "target.min_confidence");
        let mut c = PipelineConfig::robust();
        c.attitude.lambda = 1.0;
        assert_eq!(field_of(c), "attitude.lambda");
        let mut c = PipelineConfig::robust();
        c.attitude.n_min = 1;
        assert_eq!(field_of(c), "attitude.n_min");
        let caps = Capacities { max_stars: 0, ..Capacities::default() };
        assert!(matches!(caps.validate(), Err(Error::Config { field: "capacities.max_stars", .. })));
        assert!(Capacities::default().validate().is_ok());
    }

    #[test]
    fn test_checked_quat_normalises_and_rejects() {
        let raw = nalgebra::Quaternion::new(1.01, 0.0, 0.0, 0.0);
        let q = checked_quat(&Quat::new_unchecked(raw)).unwrap();
        assert!((q.quaternion().norm() - 1.0).abs() < 1e-15);
        assert!(checked_quat(&Quat::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0))).is_none());
        assert!(checked_quat(&Quat::new_unchecked(nalgebra::Quaternion::new(0.0, 0.0, 0.0, 0.0))).is_none());
    }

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

    #[test]
    fn test_cluster_table_capacity() {
        let t = ClusterTable::with_capacity(8);
        assert!(t.is_empty());
        assert!(t.x.capacity() >= 8 && t.class.capacity() >= 8 && t.track_id.capacity() >= 8);
    }
}
