//! Star identification (paper 2.1, eq. 4): predict catalog stars in the image and mark the
//! clusters they fall on. In: the frame's clusters, the catalog, the camera and the apparent
//! attitude; out: a [`StarMatch`] per identified cluster and the frame's [`StarIdStats`]. Buffers
//! are sized by [`StarIdentifier::new`]: identification never allocates and never panics on input.
//!
//! OWNER: identification.
//!
//! One file per sub-stage: `prediction` (eq. 4: the catalog stars of the field projected, the
//! region pre-test, the brightness order), `matching` (nearest matching, one-to-one, greedy by
//! distance; the clusters indexed by x), `consensus` (robust mode: offset votes, verification,
//! rotation fit, the fast-path shift bound).
//!
//! Prediction (eq. 4): catalog stars within the camera's half-diagonal field of view around the
//! boresight (a [`StarCatalog::query_cone`]) are rotated into the camera frame with the apparent
//! attitude, `r_cam = q_cam_from_j2000_apparent * r_j2000`; those with `z > 0`, inside the image
//! and not fainter than `mag_limit` are projected with the camera model h.
//!
//! Paper mode ([`StarIdMethod::Nearest`]) matches each predicted star to the nearest cluster
//! within `match_radius_px`, one-to-one. Conflicts are resolved greedily by distance: every star
//! proposes its two nearest clusters within the radius, the proposals are sorted by distance and
//! accepted when neither the star nor the cluster is taken yet. (Greedy equals the optimal
//! assignment whenever the radius discs of the stars do not overlap on a shared cluster, which is
//! the normal case for a 3 px radius.)
//!
//! Robust mode ([`StarIdMethod::Consensus`]) first finds the small rotation that makes the most
//! predicted stars land on clusters, tolerant to a prior attitude off by up to
//! `max_prior_error_deg`, then refines with a tight radius; it only accepts a solution whose
//! matches are geometrically consistent:
//! 1. fast path: nearest matching with `refine_radius_px`; if at least `min_consensus` of the
//!    brightest `max_anchor_stars` predicted stars and half of the reference count (the smaller of
//!    those stars and the usable clusters) are matched, the prior is good and this is the answer
//!    (steady state: the same matches as Nearest with the tight radius);
//! 2. voting: the brightest `max_anchor_clusters` usable clusters (not skipped, not saturated,
//!    partial or touching exact zeros) and the brightest `max_anchor_stars` stars predicted over the
//!    image enlarged by the prior error vote for their pixel offset `cluster - star` in a coarse
//!    2-D histogram of [`VOTE_BIN_PX`] bins (a fixed-size hash table sized at construction; only
//!    offsets the prior error can explain vote). Bins are scored by the votes of their 3 x 3
//!    neighbourhood, so an offset on a bin edge or smeared by a small roll still scores fully;
//! 3. verification of the best [`MAX_CANDIDATES`] offsets: every predicted star is shifted by the
//!    candidate offset and matched within 4 px; a small 3-D rotation of the camera frame is fitted
//!    to the matched pairs by linearised least squares (unprojected cluster directions against
//!    predicted star directions; this is the 2-D similarity "offset + rotation about the boresight"
//!    done exactly through the camera model, so the non-uniform shift of a 1 deg tilt across the
//!    field and the roll are both absorbed), the stars are re-predicted, re-matched within
//!    `max(2 refine_radius_px, 3 px)`, refitted, and finally matched within `refine_radius_px`;
//! 4. the candidate with the most final matches wins if it has at least `min_consensus` matches
//!    and a residual RMS of at most [`MAX_CONSENSUS_RMS_FRACTION`] `* refine_radius_px`;
//!    otherwise identification falls back to Nearest with the prior and `match_radius_px`, with
//!    `consensus_used = false`.
//!
//! The work per frame is bounded by `max_anchor_clusters * max_anchor_stars` votes, a fixed number
//! of candidates, and the predicted-star and cluster capacities given at construction; nothing is
//! allocated by [`StarIdentifier::identify`].

use crate::camera::CameraModel;
use crate::catalog::StarCatalog;
use crate::detect::Cluster;
use crate::{Quat, Vec2, Vec3};

mod consensus;
#[cfg(test)]
mod fixtures;
mod matching;
mod prediction;

use consensus::{Consensus, VoteCell};
use matching::X_BUCKETS;
use prediction::Candidate;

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

/// Largest `max_anchor_clusters` and `max_anchor_stars` accepted (bounds the vote table).
pub const MAX_ANCHORS: u32 = 256;
/// Bin size of the offset histogram, pixels.
pub const VOTE_BIN_PX: f64 = 2.0;
/// Offsets (histogram peaks) verified per frame.
pub const MAX_CANDIDATES: usize = 4;
/// Consensus solutions need a residual RMS of at most this fraction of `refine_radius_px`.
pub const MAX_CONSENSUS_RMS_FRACTION: f64 = 0.6;

impl StarIdConfig {
    /// Check every field; the error names the field (prefixed `starid.`).
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |field: &'static str, reason: &str| Err(crate::Error::Config { field, reason: reason.to_string() });
        if !self.mag_limit.is_finite() {
            return bad("starid.mag_limit", "must be finite");
        }
        if !(self.match_radius_px.is_finite() && self.match_radius_px > 0.0) {
            return bad("starid.match_radius_px", "must be finite and > 0");
        }
        if !(self.max_prior_error_deg.is_finite() && (0.0..=10.0).contains(&self.max_prior_error_deg)) {
            return bad("starid.max_prior_error_deg", "must be in [0, 10] degrees");
        }
        if !(self.refine_radius_px.is_finite() && self.refine_radius_px > 0.0) {
            return bad("starid.refine_radius_px", "must be finite and > 0");
        }
        if self.min_consensus < 2 {
            return bad("starid.min_consensus", "must be at least 2 (a rotation needs two stars)");
        }
        if self.max_anchor_clusters == 0 || self.max_anchor_clusters > MAX_ANCHORS {
            return bad("starid.max_anchor_clusters", "must be in [1, 256]");
        }
        if self.max_anchor_stars == 0 || self.max_anchor_stars > MAX_ANCHORS {
            return bad("starid.max_anchor_stars", "must be in [1, 256]");
        }
        Ok(())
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
    /// The consensus offset, pixels (x, y), zero when unused: the displacement of the
    /// principal point's star under the fitted correction.
    pub offset_px: [f64; 2],
    /// More predicted stars than capacity; the faintest were dropped.
    pub overflow: bool,
}

/// A catalog star predicted in the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictedStar {
    /// Catalog index.
    pub star: u32,
    /// Magnitude.
    pub mag: f64,
    /// Camera-frame unit direction under the prior apparent attitude.
    pub r_cam: Vec3,
    /// Predicted pixel x under the prior apparent attitude.
    pub x_prior: f64,
    /// Predicted pixel y under the prior apparent attitude.
    pub y_prior: f64,
    /// Predicted pixel x under the current correction.
    pub x: f64,
    /// Predicted pixel y.
    pub y: f64,
    /// Inside the image under the current correction.
    pub in_image: bool,
    /// Inside the field enlarged by the prior error (consensus search region).
    pub in_region: bool,
}

/// Star identifier with buffers sized at construction.
#[derive(Debug, Clone)]
pub struct StarIdentifier {
    config: StarIdConfig,
    max_stars: usize,
    max_clusters: usize,
    /// Stars of the cone that land in the search region, in the cone's order; its capacity (larger
    /// than `max_stars`, so that the faintest are cut) is the cone query's.
    cand: Vec<Candidate>,
    /// Indices into `cand` in brightness-rank order.
    order: Vec<u32>,
    /// Predicted stars, brightest first.
    pred: Vec<PredictedStar>,
    /// Integer sort keys (rank, index into `cand`), when the rank bit set is not sized.
    sort_keys: Vec<u64>,
    /// Usable cluster indices (not skipped, finite) sorted by x.
    xorder: Vec<u32>,
    /// x of `xorder`.
    xs: Vec<f64>,
    /// Integer sort keys of `xorder`.
    xkeys: Vec<u128>,
    /// The clusters' x range cut into [`X_BUCKETS`] equal spans: the first index of `xs` in each
    /// span, then `xs.len()`; a window's start is found from its span instead of a binary search.
    xbucket: Vec<u32>,
    /// x of the first span's start and spans per pixel.
    xbucket_x0: f64,
    xbucket_scale: f64,
    /// Cluster may anchor the consensus and enter rotation fits.
    good: Vec<bool>,
    /// Cluster is not skipped and has a finite centre.
    usable: Vec<bool>,
    /// Unit camera directions of the clusters (consensus only).
    u_cam: Vec<Vec3>,
    /// Proposals as [`Proposal::key`]s: sorting them sorts by (distance, star, cluster).
    proposals: Vec<u128>,
    /// Proposals of the stars that share a proposed cluster with another star.
    contested: Vec<u128>,
    /// Proposals per cluster (saturating).
    cluster_props: Vec<u8>,
    star_taken: Vec<bool>,
    cluster_taken: Vec<bool>,
    /// Accepted (pred index, cluster index) pairs of the last matching.
    pairs: Vec<(u32, u32)>,
    /// Pairs of the contested stars.
    contested_pairs: Vec<(u32, u32)>,
    /// Best solution's pairs.
    best_pairs: Vec<(u32, u32)>,
    anchor_clusters: Vec<u32>,
    votes: Vec<VoteCell>,
    vote_used: Vec<u32>,
    candidates: Vec<(u32, f64, f64)>,
    /// Correction of the last frame: `q_cam_from_j2000_apparent_corrected = last_correction *
    /// q_cam_from_j2000_apparent` (identity when no consensus correction was applied).
    last_correction: Quat,
    /// Camera whose [`CameraModel::half_diagonal_fov_rad`] is cached in `fov_half_rad` (it
    /// unprojects points around the image border: done once per camera, not once per frame).
    fov_camera: Option<CameraModel>,
    fov_half_rad: f64,
    /// Half-angle of the last prediction's cone, radians: every predicted star lies within it
    /// of the boresight.
    cone_half_rad: f64,
    /// Catalogs of up to this many stars ([`StarIdentifier::reserve_catalog`]) have their
    /// predictions put in rank order by [`radix_rank_order`] (0: they are sorted).
    radix_stars: usize,
    /// Scratch of [`radix_rank_order`], sized like `order`.
    order_tmp: Vec<u32>,
}

impl StarIdentifier {
    /// Identifier predicting at most `max_stars` catalog stars per frame and matching at most
    /// `max_clusters` clusters.
    pub fn new(config: StarIdConfig, max_stars: usize, max_clusters: usize) -> crate::Result<Self> {
        config.validate()?;
        if max_stars == 0 || max_stars > 1 << 20 {
            return Err(crate::Error::Config { field: "capacities.max_stars", reason: "must be in [1, 2^20]".into() });
        }
        if max_clusters == 0 || max_clusters > 1 << 20 {
            return Err(crate::Error::Config { field: "capacities.max_clusters", reason: "must be in [1, 2^20]".into() });
        }
        let query_cap = 4 * max_stars + 64;
        // Room for every vote of the brightest anchors, and for the all-cluster pass in fields
        // of up to ~4x as many clusters (only offsets within the prior error vote).
        let max_votes = 4 * (config.max_anchor_clusters as usize) * (config.max_anchor_stars as usize);
        let table = (2 * max_votes).next_power_of_two().max(64);
        Ok(Self {
            config,
            max_stars,
            max_clusters,
            cand: Vec::with_capacity(query_cap),
            order: Vec::with_capacity(query_cap),
            pred: Vec::with_capacity(query_cap),
            sort_keys: Vec::with_capacity(query_cap),
            xorder: Vec::with_capacity(max_clusters),
            xs: Vec::with_capacity(max_clusters),
            xkeys: Vec::with_capacity(max_clusters),
            xbucket: Vec::with_capacity(X_BUCKETS + 1),
            xbucket_x0: 0.0,
            xbucket_scale: 0.0,
            good: Vec::with_capacity(max_clusters),
            usable: Vec::with_capacity(max_clusters),
            u_cam: Vec::with_capacity(max_clusters),
            proposals: Vec::with_capacity(2 * query_cap),
            contested: Vec::with_capacity(2 * query_cap),
            cluster_props: Vec::with_capacity(max_clusters),
            star_taken: Vec::with_capacity(query_cap),
            cluster_taken: Vec::with_capacity(max_clusters),
            pairs: Vec::with_capacity(max_clusters.min(query_cap)),
            contested_pairs: Vec::with_capacity(max_clusters.min(query_cap)),
            best_pairs: Vec::with_capacity(max_clusters.min(query_cap)),
            anchor_clusters: Vec::with_capacity(max_clusters),
            votes: vec![VoteCell::EMPTY; table],
            vote_used: Vec::with_capacity(max_votes),
            candidates: Vec::with_capacity(MAX_CANDIDATES),
            last_correction: Quat::identity(),
            fov_camera: None,
            fov_half_rad: f64::NAN,
            cone_half_rad: f64::NAN,
            radix_stars: 0,
            order_tmp: Vec::with_capacity(query_cap),
        })
    }

    /// Size the identifier for catalogs of up to `n_stars` stars: their predictions are then
    /// ordered by brightness rank with a radix sort on the ranks instead of a comparison sort
    /// (the same order). Call at configuration time. Larger catalogs keep the sort.
    pub fn reserve_catalog(&mut self, n_stars: usize) {
        self.radix_stars = n_stars;
    }

    /// Predict the stars with the *apparent* camera attitude `q_cam_from_j2000_apparent` and mark
    /// clusters; clears and fills `out` (sized at construction). `skip[j]` excludes cluster j
    /// (e.g. a known hot pixel).
    ///
    /// `out` is filled up to its capacity only (give it at least `max_clusters`); a shorter `skip`
    /// means the missing clusters are not skipped; clusters beyond `max_clusters` are ignored.
    pub fn identify(
        &mut self,
        clusters: &[Cluster],
        skip: &[bool],
        catalog: &StarCatalog,
        camera: &CameraModel,
        q_cam_from_j2000_apparent: &Quat,
        out: &mut Vec<StarMatch>,
    ) -> StarIdStats {
        self.identify_with_dirs(clusters, skip, catalog, camera, q_cam_from_j2000_apparent, &[], &[], out)
    }

    /// [`StarIdentifier::identify`] with the clusters' directions already computed:
    /// `dirs[j] == camera.unproject_with_status(centre of cluster j)` (the pipeline unprojects
    /// each cluster once per frame for all stages). Missing entries are computed. `x_order`: the
    /// clusters with a finite centre sorted by (x, index), as [`crate::track::clusters_by_x`]
    /// gives them (shared with the tracker), or empty to sort them here.
    #[allow(clippy::too_many_arguments)]
    pub fn identify_with_dirs(
        &mut self,
        clusters: &[Cluster],
        skip: &[bool],
        catalog: &StarCatalog,
        camera: &CameraModel,
        q_cam_from_j2000_apparent: &Quat,
        dirs: &[(Vec3, bool)],
        x_order: &[u32],
        out: &mut Vec<StarMatch>,
    ) -> StarIdStats {
        out.clear();
        self.last_correction = Quat::identity();
        let mut stats = StarIdStats::default();
        let clusters = &clusters[..clusters.len().min(self.max_clusters)];
        let consensus = self.config.method == StarIdMethod::Consensus;
        let margin_rad = if consensus { self.config.max_prior_error_deg.to_radians() } else { 0.0 };
        stats.overflow = self.predict(catalog, camera, q_cam_from_j2000_apparent, margin_rad);
        self.index_clusters(clusters, skip, x_order);

        if consensus {
            self.unproject_clusters(clusters, camera, dirs);
            match self.consensus(clusters, camera) {
                Consensus::Prior => {}
                Consensus::Corrected(sol) => {
                    self.apply_correction(camera, &sol.q_corr);
                    core::mem::swap(&mut self.pairs, &mut self.best_pairs);
                    self.last_correction = sol.q_corr;
                    stats.consensus_used = true;
                    let c = Vec2::new(camera.cx, camera.cy);
                    if let Some(p) = camera.project(&(sol.q_corr * Vec3::z())) {
                        stats.offset_px = [p.x - c.x, p.y - c.y];
                    }
                }
                Consensus::Failed => {
                    self.apply_correction(camera, &Quat::identity());
                    self.match_nearest(clusters, self.config.match_radius_px, false);
                }
            }
        } else {
            self.match_nearest(clusters, self.config.match_radius_px, false);
        }

        stats.n_predicted = self.pred.iter().filter(|p| p.in_image).count() as u32;
        for &(pi, cj) in &self.pairs {
            if out.len() == out.capacity() {
                stats.overflow = true;
                break;
            }
            let p = &self.pred[pi as usize];
            out.push(StarMatch { cluster: cj, star: p.star, x_pred: p.x, y_pred: p.y });
        }
        stats.n_matched = out.len() as u32;
        stats
    }

    /// The configuration.
    pub fn config(&self) -> &StarIdConfig {
        &self.config
    }

    /// Rotation of the camera frame found by the consensus step of the last frame:
    /// `last_correction() * q_cam_from_j2000_apparent` is the attitude the matches fit (identity
    /// when no correction was applied).
    pub fn last_correction(&self) -> Quat {
        self.last_correction
    }

    /// Stars predicted on the last frame (inside the image, or inside the enlarged search region
    /// in consensus mode), brightest first, with their final predicted pixels.
    pub fn predicted(&self) -> &[PredictedStar] {
        &self.pred
    }

}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_config_validation_names_the_field() {
        let bad = StarIdConfig { refine_radius_px: 0.0, ..Default::default() };
        match StarIdentifier::new(bad, 16, 16) {
            Err(crate::Error::Config { field, .. }) => assert_eq!(field, "starid.refine_radius_px"),
            other => panic!("{other:?}"),
        }
        let bad = StarIdConfig { min_consensus: 1, ..Default::default() };
        assert!(matches!(bad.validate(), Err(crate::Error::Config { field: "starid.min_consensus", .. })));
        assert!(StarIdentifier::new(StarIdConfig::default(), 0, 16).is_err());
    }
}
