//! Star identification (paper 2.1, eq. 4): predict catalog stars in the image and mark the
//! clusters they fall on.
//!
//! OWNER: identification.
//!
//! Paper mode matches each predicted star to the nearest cluster within `match_radius_px`,
//! one-to-one. Robust mode first finds the pixel offset / small rotation that makes the most
//! predicted stars land on clusters (consensus voting over pairs, tolerant to a prior attitude
//! off by up to `max_prior_error_deg`), then refines with a tight radius; it only accepts a
//! solution whose matches are geometrically consistent.

use crate::camera::CameraModel;
use crate::catalog::StarCatalog;
use crate::detect::Cluster;
use crate::Quat;

/// Star identification method.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StarIdMethod {
    /// Nearest neighbour within `match_radius_px` around each predicted star (the paper).
    Nearest,
    /// Consensus voting, then tight refinement (robust mode).
    Consensus,
}

/// Star identification configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct StarIdConfig {
    /// Method. Default `Consensus` (robust mode); the paper mode uses `Nearest`.
    pub method: StarIdMethod,
    /// Faintest catalog magnitude predicted in the image (Hp). Default 7.5.
    pub mag_limit: f64,
    /// Match radius of the nearest-neighbour step, pixels. Default 3.0.
    pub match_radius_px: f64,
    /// Largest a-priori attitude error the consensus search tolerates, degrees. Default 1.2.
    pub max_prior_error_deg: f64,
    /// Tight radius of the refinement after consensus, pixels. Default 1.5.
    pub refine_radius_px: f64,
    /// Fewest consistent matches for a consensus solution to be accepted. Default 4.
    pub min_consensus: u32,
    /// Clusters used as consensus anchors (brightest first). Default 40.
    pub max_anchor_clusters: u32,
    /// Catalog stars used as consensus anchors (brightest first). Default 40.
    pub max_anchor_stars: u32,
}

impl Default for StarIdConfig {
    fn default() -> Self {
        Self {
            method: StarIdMethod::Consensus,
            mag_limit: 7.5,
            match_radius_px: 3.0,
            max_prior_error_deg: 1.2,
            refine_radius_px: 1.5,
            min_consensus: 4,
            max_anchor_clusters: 40,
            max_anchor_stars: 40,
        }
    }
}

/// A cluster identified as a catalog star.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StarMatch {
    /// Index into the frame's cluster list.
    pub cluster: u32,
    /// Catalog index (not the HIP number; see [`StarCatalog::id`]).
    pub star: u32,
    /// Predicted pixel of the star (after any consensus offset), x.
    pub x_pred: f64,
    /// Predicted pixel, y.
    pub y_pred: f64,
}

/// What identification did on a frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StarIdStats {
    /// Catalog stars predicted inside the image.
    pub n_predicted: u32,
    /// Clusters marked as stars.
    pub n_matched: u32,
    /// The consensus step found and applied an offset (robust mode).
    pub consensus_used: bool,
    /// The consensus offset, pixels (x, y), zero when unused.
    pub offset_px: [f64; 2],
    /// More predicted stars than capacity; the faintest were dropped.
    pub overflow: bool,
}

/// Star identifier with buffers sized at construction.
#[derive(Debug, Clone)]
pub struct StarIdentifier {
    config: StarIdConfig,
    // predicted stars, votes, ...
}

impl StarIdentifier {
    /// Identifier predicting at most `max_stars` catalog stars per frame and matching at most
    /// `max_clusters` clusters.
    pub fn new(config: StarIdConfig, max_stars: usize, max_clusters: usize) -> crate::Result<Self> {
        todo!()
    }

    /// Predict the stars with the *apparent* camera attitude `q_cam_from_j2000_apparent` and mark
    /// clusters; clears and fills `out` (sized at construction). `skip[j]` excludes cluster j
    /// (e.g. a known hot pixel).
    pub fn identify(
        &mut self,
        clusters: &[Cluster],
        skip: &[bool],
        catalog: &StarCatalog,
        camera: &CameraModel,
        q_cam_from_j2000_apparent: &Quat,
        out: &mut Vec<StarMatch>,
    ) -> StarIdStats {
        todo!()
    }

    /// The configuration.
    pub fn config(&self) -> &StarIdConfig {
        &self.config
    }
}
