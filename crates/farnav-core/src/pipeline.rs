//! The far range workflow of the paper's Fig. 1, one frame at a time.
//!
//! OWNER: identification.
//!
//! `FrameProcessor::new` sizes every buffer; `process_frame` does not allocate. Per frame:
//! 1. detect clusters ([`crate::detect`]);
//! 2. aberration correction quaternion for this frame ([`crate::aberration`]);
//! 3. predict catalog stars with the apparent camera attitude and mark clusters ([`crate::starid`]);
//! 4. link to the previous frame, update velocities and hot spots ([`crate::track`]);
//! 5. choose the target ([`crate::target`]);
//! 6. if enough stars: q-method, mount of eq. 15, filter of eq. 16 ([`crate::attitude`]);
//! 7. line of sight of eq. 17 with the aberration-corrected camera attitude.
//!
//! `Mode::Paper` and `Mode::Robust` are two compositions of the same stages, selected by the
//! per-stage methods in [`PipelineConfig`]; see [`PipelineConfig::paper`] and
//! [`PipelineConfig::robust`].

use crate::aberration::AberrationConfig;
use crate::camera::CameraModel;
use crate::catalog::StarCatalog;
use crate::detect::{DetectConfig, DetectStats, ImageView, Pixel};
use crate::starid::{StarIdConfig, StarIdStats};
use crate::target::TargetConfig;
use crate::track::{TrackConfig, TrackStats};
use crate::{Quat, Vec3};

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
    /// Weight of the previous mount estimate in eq. 16, [0, 1). Default 0.9 (smooths).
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
        todo!()
    }
    /// farnav's robust composition (the default).
    pub fn robust() -> Self {
        todo!()
    }
    /// Check every field; the error names the field.
    pub fn validate(&self) -> crate::Result<()> {
        todo!()
    }
}

/// Buffer capacities, fixed at construction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capacities {
    /// Most clusters per frame. Default 1024.
    pub max_clusters: usize,
    /// Most above-threshold runs per frame. Default 65536.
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

/// The pipeline with its state carried over frames.
#[derive(Debug)]
pub struct FrameProcessor {
    config: PipelineConfig,
    // camera, catalog, detector, identifier, tracker, target selector, mount filter, buffers, result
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
        todo!()
    }

    /// Seed the hot-pixel map with known hot pixels (the spec's `hotspots.csv`), pixels.
    pub fn set_hotspots(&mut self, xy_px: &[[f64; 2]]) {
        todo!()
    }

    /// Process one frame. Errors only for invalid input (wrong image size, non-finite or
    /// non-increasing time, bad quaternion or velocity); a frame where nothing is found is an
    /// `Ok` result with a status.
    pub fn process_frame<T: Pixel>(&mut self, input: &FrameInput<'_, T>) -> crate::Result<&FrameResult> {
        todo!()
    }

    /// Forget the history (tracks, target, mount back to the prior); keeps the hot-pixel map.
    pub fn reset(&mut self) {
        todo!()
    }

    /// The configuration.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Current mount estimate.
    pub fn q_cam_from_body(&self) -> Quat {
        todo!()
    }
}
