//! Tracking (paper 2.2, eq. 5-10): link the clusters of consecutive frames by optimal
//! assignment, keep each cluster's average velocity, and find hot spots.
//!
//! OWNER: tracking.
//!
//! Star clusters are propagated with the attitude change (eq. 5, 6); others stay at their previous
//! position (eq. 7, paper) or follow their own motion model (robust). Costs are eq. 9 with the
//! gates `dp_max_px` and `ds_max`; gated pairs can never link. Hot spots are flagged either by the
//! paper's rule (N > N_min and |v| < v_min) or, in robust mode, by evidence that the cluster does
//! not move with the camera: zero pixel motion while the attitude moves, a PSF sharper than the
//! optics, persistence; a static cluster whose sub-pixel centroid jitters with the attitude is
//! never flagged. Flagged pixels persist in a hot-pixel map, seeded from the user's list.

use crate::camera::CameraModel;
use crate::detect::Cluster;
use crate::Quat;

/// How hot spots are recognised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HotspotMethod {
    /// Paper: N > `n_min` and |v| < `v_min_px_s`.
    Velocity,
    /// Robust: evidence of not moving with the camera (see module doc).
    Evidence,
    /// Only the user's list (for target pointing, as the paper recommends).
    UserListOnly,
}

/// Tracking configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackConfig {
    /// Weight of the position deviation in eq. 9 (omega_p). Default 1.0.
    pub w_p: f64,
    /// Weight of the size deviation in eq. 9 (omega_s), per intensity unit. Default 0.5.
    pub w_s: f64,
    /// Position gate Delta p_max, pixels. Default 8.0.
    pub dp_max_px: f64,
    /// Size gate Delta s_max, intensity units of weighted size. Default 5.0.
    pub ds_max: f64,
    /// History needed before the hot-spot rule applies (N > n_min), frames. Default 10.
    pub n_min: u32,
    /// Velocity tolerance of the hot-spot rule, pixels per second. Default 0.001.
    pub v_min_px_s: f64,
    /// Hot-spot method. Default `Evidence`.
    pub hotspot_method: HotspotMethod,
    /// Radius around a hot-pixel map entry within which a cluster is a hot spot, pixels. Default 1.5.
    pub hot_radius_px: f64,
}

impl Default for TrackConfig {
    fn default() -> Self {
        Self {
            w_p: 1.0,
            w_s: 0.5,
            dp_max_px: 8.0,
            ds_max: 5.0,
            n_min: 10,
            v_min_px_s: 0.001,
            hotspot_method: HotspotMethod::Evidence,
            hot_radius_px: 1.5,
        }
    }
}

/// Tracking state of one cluster of the current frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ClusterTrack {
    /// Track id, unique over the sequence, >= 1.
    pub track_id: u32,
    /// Index of the linked cluster of the previous frame, if linked.
    pub prev: Option<u32>,
    /// N: number of previous frames this cluster can be tracked back.
    pub n_linked: u32,
    /// Average velocity of eq. 10, pixels per second (x, y).
    pub velocity_px_s: [f64; 2],
    /// Delta p_i of eq. 11: raw image displacement from the linked cluster, pixels (0 if unlinked).
    pub dp_px: f64,
    /// Displacement relative to where a star would have gone (attitude-compensated), pixels.
    pub dp_inertial_px: f64,
    /// Marked as a hot spot.
    pub hot: bool,
}

/// One frame's input to the tracker.
#[derive(Debug, Clone, Copy)]
pub struct TrackFrame<'a> {
    /// Clusters of this frame.
    pub clusters: &'a [Cluster],
    /// Catalog index of the star each cluster was identified as, per cluster.
    pub star: &'a [Option<u32>],
    /// Apparent camera attitude of this frame (the one stars are predicted with).
    pub q_cam_from_j2000: &'a Quat,
    /// TT seconds since J2000.0.
    pub t_j2000_s: f64,
    /// Camera model.
    pub camera: &'a CameraModel,
}

/// What tracking did on a frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrackStats {
    /// Clusters linked to the previous frame.
    pub n_linked: u32,
    /// Clusters marked hot.
    pub n_hot: u32,
    /// The assignment problem had to be cut to capacity.
    pub overflow: bool,
}

/// Frame-to-frame tracker with buffers sized at construction.
#[derive(Debug, Clone)]
pub struct Tracker {
    config: TrackConfig,
    // previous clusters, tracks, cost matrix, LapSolver, hot-pixel map...
}

impl Tracker {
    /// Tracker for at most `max_clusters` clusters per frame and `max_hot` hot-map entries.
    pub fn new(config: TrackConfig, max_clusters: usize, max_hot: usize) -> crate::Result<Self> {
        todo!()
    }
    /// Seed the persistent hot-pixel map with the user's list (pixels).
    pub fn set_user_hotspots(&mut self, xy_px: &[[f64; 2]]) {
        todo!()
    }
    /// Whether a pixel position is in the hot-pixel map.
    pub fn is_hot(&self, x_px: f64, y_px: f64) -> bool {
        todo!()
    }
    /// Link this frame to the previous one and update velocities and hot spots.
    pub fn update(&mut self, frame: &TrackFrame<'_>) -> TrackStats {
        todo!()
    }
    /// Track state per cluster of the last frame given to `update`.
    pub fn tracks(&self) -> &[ClusterTrack] {
        todo!()
    }
    /// Forget all history except the hot-pixel map.
    pub fn reset(&mut self) {
        todo!()
    }
    /// The configuration.
    pub fn config(&self) -> &TrackConfig {
        &self.config
    }
}
