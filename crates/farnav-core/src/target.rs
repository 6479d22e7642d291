//! Target detection (paper 2.3, eq. 11-13) and the robust, track-based target.
//!
//! OWNER: tracking.
//!
//! Paper: among linked clusters that are neither stars nor hot spots, the one whose displacement
//! Delta p_i differs most from the average displacement of all linked clusters.
//! Robust: the target is a track with a motion model in camera-rotation-compensated image
//! coordinates, confirmed over several frames, coasted through short gaps, given a confidence,
//! and not reported when the evidence is weak; a star-marked cluster on the target's predicted
//! position that is brighter than its star explains is taken as a star-target merge.

use crate::camera::CameraModel;
use crate::detect::Cluster;
use crate::track::ClusterTrack;
use crate::Quat;

/// Bit flags of a target report (also written to results.csv as `target_flags`).
pub mod flags {
    /// The target cluster touches exact-zero pixels (ROI window edge): possibly truncated.
    pub const TRUNCATED: u32 = 1 << 0;
    /// The target cluster is saturated.
    pub const SATURATED: u32 = 1 << 1;
    /// The target cluster touches the image border.
    pub const IMAGE_BORDER: u32 = 1 << 2;
    /// The target is merged with a catalog star.
    pub const MERGED_STAR: u32 = 1 << 3;
    /// No cluster this frame: the position is predicted (coasted).
    pub const COASTED: u32 = 1 << 4;
}

/// Target method.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TargetMethod {
    /// Eq. 11-13, every frame on its own.
    Paper,
    /// Track-based target with confirmation, coasting and confidence.
    Track,
}

/// Target configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetConfig {
    /// Method. Default `Track`.
    pub method: TargetMethod,
    /// Frames a candidate track must persist before it is reported. Default 3.
    pub confirm_frames: u32,
    /// Frames a confirmed target may be coasted without a cluster. Default 3.
    pub coast_frames: u32,
    /// Report coasted (predicted) positions. Default `false`.
    pub report_coasted: bool,
    /// Gate around the predicted target position, pixels. Default 6.0.
    pub gate_px: f64,
    /// Reports below this confidence are withheld, [0, 1]. Default 0.5.
    pub min_confidence: f64,
}

impl Default for TargetConfig {
    fn default() -> Self {
        Self {
            method: TargetMethod::Track,
            confirm_frames: 3,
            coast_frames: 3,
            report_coasted: false,
            gate_px: 6.0,
            min_confidence: 0.5,
        }
    }
}

/// One frame's input to the target selector.
#[derive(Debug, Clone, Copy)]
pub struct TargetFrame<'a> {
    /// Clusters of this frame.
    pub clusters: &'a [Cluster],
    /// Catalog index per cluster when identified as a star.
    pub star: &'a [Option<u32>],
    /// Magnitude of the matched star per cluster (NaN when not a star), for merge evidence.
    pub star_mag: &'a [f64],
    /// Tracking state per cluster.
    pub tracks: &'a [ClusterTrack],
    /// Apparent camera attitude of this frame.
    pub q_cam_from_j2000: &'a Quat,
    /// TT seconds since J2000.0.
    pub t_j2000_s: f64,
    /// Camera model.
    pub camera: &'a CameraModel,
}

/// The chosen target of a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetChoice {
    /// Cluster index, `None` when coasted.
    pub cluster: Option<u32>,
    /// Target centre x, pixels.
    pub x_px: f64,
    /// Target centre y, pixels.
    pub y_px: f64,
    /// Confidence in [0, 1].
    pub confidence: f64,
    /// Bit set of [`flags`].
    pub flags: u32,
}

/// Target selector with state carried over frames.
#[derive(Debug, Clone)]
pub struct TargetSelector {
    config: TargetConfig,
    // candidate tracks, motion model...
}

impl TargetSelector {
    /// Selector for at most `max_clusters` clusters per frame.
    pub fn new(config: TargetConfig, max_clusters: usize) -> crate::Result<Self> {
        todo!()
    }
    /// Choose this frame's target, or none.
    pub fn select(&mut self, frame: &TargetFrame<'_>) -> Option<TargetChoice> {
        todo!()
    }
    /// Forget the target history.
    pub fn reset(&mut self) {
        todo!()
    }
    /// The configuration.
    pub fn config(&self) -> &TargetConfig {
        &self.config
    }
}
