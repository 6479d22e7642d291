//! What one frame puts out: the [`FrameResult`] with its status, the target report and the
//! per-cluster table ([`ClusterTable`], struct of arrays sized at construction), and the last box
//! of [`super::FrameProcessor::process_frame`] that fills it without allocating.

use super::FrameProcessor;
use crate::detect::DetectStats;
use crate::starid::StarIdStats;
use crate::track::TrackStats;
use crate::{Quat, Vec3};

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
    /// The result before the first frame: empty, its table sized for `max_clusters` rows.
    pub(super) fn new(max_clusters: usize, q_cam_from_body: Quat) -> Self {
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

/// What the stages of a frame hand to its result, besides the clusters and their marks that the
/// processor holds.
pub(super) struct FrameSummary {
    /// The reported target (step 7).
    pub target: Option<TargetReport>,
    /// The cluster the target selector chose (step 5), reported as the target only with a report.
    pub target_cluster: Option<u32>,
    /// Camera attitude of the frame, aberration corrected.
    pub q_cam_from_j2000: Quat,
    /// Mount estimate after this frame's update.
    pub q_cam_from_body: Quat,
    /// Aberration correction quaternion of eq. 24.
    pub q_aberration: Quat,
    /// The mount filter was updated.
    pub attitude_updated: bool,
    /// Detector statistics.
    pub detect: DetectStats,
    /// Star identification statistics.
    pub starid: StarIdStats,
    /// Tracking statistics.
    pub track: TrackStats,
}

impl FrameProcessor {
    /// The result of the frame: the per-cluster table column by column (each column one bounded
    /// copy loop), each cluster's class, the counts, the status and the summary.
    pub(super) fn write_result(&mut self, s: FrameSummary) {
        let n = self.clusters.len();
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
        let target_j = if s.target.is_some() { s.target_cluster.map(|j| j as usize) } else { None };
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
        } else if s.target.is_some() {
            FrameStatus::Target
        } else {
            FrameStatus::NoTarget
        };
        r.target = s.target;
        r.q_cam_from_j2000 = s.q_cam_from_j2000;
        r.q_cam_from_body = s.q_cam_from_body;
        r.q_aberration = s.q_aberration;
        r.attitude_updated = s.attitude_updated;
        r.n_clusters = n as u32;
        r.n_stars = n_stars;
        r.n_hotspots = n_hot;
        r.detect = s.detect;
        r.starid = s.starid;
        r.track = s.track;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_cluster_table_capacity() {
        let t = ClusterTable::with_capacity(8);
        assert!(t.is_empty());
        assert!(t.x.capacity() >= 8 && t.class.capacity() >= 8 && t.track_id.capacity() >= 8);
    }
}
