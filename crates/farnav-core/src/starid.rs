//! Star identification (paper 2.1, eq. 4): predict catalog stars in the image and mark the
//! clusters they fall on.
//!
//! OWNER: identification.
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
use crate::catalog::{CellStar, StarCatalog};
use crate::detect::{flags as dflags, Cluster};
use crate::{total_order_bits, Quat, Vec2, Vec3};
use nalgebra::Matrix3;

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

/// The fast path needs the rotation fitted to the tight matches to move every predicted star by
/// less than this fraction of `refine_radius_px`.
const FAST_PATH_SHIFT_FRACTION: f64 = 0.5;
/// Radius of the first, offset-only matching of a candidate, pixels.
const CANDIDATE_RADIUS_PX: f64 = 4.0;
/// Gauss-Newton iterations of each rotation fit.
const FIT_ITERATIONS: usize = 3;
/// Damping of each rotation-fit step, in units of the normal matrix (squared radians per star):
/// about the weight of one star 20 px from the boresight on the roll axis.
const FIT_DAMPING: f64 = 1e-4;
/// Lowered magnitude limits tried when the cone query overflows its buffer.
const MAG_RETRIES: usize = 8;
/// Spans of the clusters' x range in the window index of the matching.
const X_BUCKETS: usize = 128;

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

/// A star of the cone projected into the search region, before the brightness ordering.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    /// The prediction, at its prior pixel.
    pred: PredictedStar,
    /// Brightness rank.
    rank: u32,
}

/// A proposed star-cluster pair of the greedy matching.
#[derive(Debug, Clone, Copy)]
struct Proposal {
    pred: u32,
    cluster: u32,
}

impl Proposal {
    /// (squared distance in `total_cmp` order, star, cluster) as one integer whose unsigned
    /// order is that order: the distance bits above the two 32-bit indices.
    #[inline]
    fn key(d2: f64, pred: u32, cluster: u32) -> u128 {
        (total_order_bits(d2) as u128) << 64 | (pred as u128) << 32 | cluster as u128
    }

    #[inline]
    fn from_key(key: u128) -> Self {
        Self { pred: (key >> 32) as u32, cluster: key as u32 }
    }
}

/// One cell of the offset vote table.
#[derive(Debug, Clone, Copy)]
struct VoteCell {
    key: u64,
    count: u32,
    sum_dx: f64,
    sum_dy: f64,
}

const EMPTY_KEY: u64 = u64::MAX;

impl VoteCell {
    const EMPTY: VoteCell = VoteCell { key: EMPTY_KEY, count: 0, sum_dx: 0.0, sum_dy: 0.0 };
}

#[inline]
fn bin_key(bx: i32, by: i32) -> u64 {
    ((bx as u32 as u64) << 32) | (by as u32 as u64)
}

#[inline]
fn hash_key(key: u64, mask: usize) -> usize {
    (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 17) as usize & mask
}

/// Outcome of the consensus search.
#[derive(Debug, Clone, Copy)]
enum Consensus {
    /// The prior explains the stars (fast path).
    Prior,
    /// A correction explains them better.
    Corrected(Solution),
    /// No consistent solution.
    Failed,
}

/// A candidate correction and how well it explains the stars.
#[derive(Debug, Clone, Copy)]
struct Solution {
    q_corr: Quat,
    n_matched: usize,
    rms_px: f64,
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

    /// Eq. 4: rotate the catalog stars of the field into the camera frame and project them.
    /// Returns true when the capacity cut some stars.
    fn predict(&mut self, catalog: &StarCatalog, camera: &CameraModel, q: &Quat, margin_rad: f64) -> bool {
        self.pred.clear();
        let axis_j2000 = q.inverse() * Vec3::z();
        if self.fov_camera.as_ref() != Some(camera) {
            self.fov_half_rad = camera.half_diagonal_fov_rad();
            self.fov_camera = Some(camera.clone());
        }
        let half_angle = self.fov_half_rad + margin_rad;
        self.cone_half_rad = half_angle;
        let margin_px = margin_px(camera, margin_rad);
        let pre = RegionPretest::new(camera, half_angle, margin_px);
        // The attitude as a rotation matrix: one product per star instead of the quaternion's.
        let rot = q.to_rotation_matrix().into_inner();
        // Each star of the cone is projected while its record is being read (the records of a
        // field are a few contiguous runs); only those landing in the region are kept and then
        // put in brightness-rank order, i.e. by (magnitude, catalog index).
        let mut mag_limit = self.config.mag_limit;
        let mut overflow = false;
        let cap = self.cand.capacity();
        for _ in 0..MAG_RETRIES {
            self.cand.clear();
            let cand = &mut self.cand;
            let stats = catalog.for_each_in_cone(&axis_j2000, half_angle, mag_limit, cap, |_, s| {
                if let Some((r_cam, p, in_image)) = project_star(camera, &rot, s, margin_px, &pre) {
                    if cand.len() < cand.capacity() {
                        let pred = PredictedStar { star: s.star, mag: s.mag, r_cam, x_prior: p.x, y_prior: p.y, x: p.x, y: p.y, in_image, in_region: true };
                        cand.push(Candidate { pred, rank: s.rank });
                    }
                }
            });
            if !stats.overflow {
                break;
            }
            overflow = true;
            mag_limit -= 0.5;
        }
        self.order_candidates(catalog.len());
        for o in 0..self.order.len() {
            let Some(c) = self.cand.get(self.order[o] as usize) else { continue };
            if self.pred.len() == self.pred.capacity() {
                break;
            }
            self.pred.push(c.pred);
        }
        if self.pred.len() > self.max_stars {
            self.pred.truncate(self.max_stars);
            overflow = true;
        }
        overflow
    }

    /// Fill `order` with the indices of `cand` by brightness rank (ranks below `n_stars`).
    fn order_candidates(&mut self, n_stars: usize) {
        self.order.clear();
        if n_stars <= self.radix_stars {
            radix_rank_order(&self.cand, &mut self.order, &mut self.order_tmp);
        } else {
            // (rank, index) as integer keys.
            self.sort_keys.clear();
            for (i, c) in self.cand.iter().enumerate() {
                self.sort_keys.push((c.rank as u64) << 32 | i as u64);
            }
            self.sort_keys.sort_unstable();
            for &key in &self.sort_keys {
                self.order.push(key as u32);
            }
        }
    }

    /// Sort the usable clusters by x and mark the anchor-quality ones. `x_order`, when not empty
    /// and holding valid indices: the clusters with a finite centre sorted by (x, index) (see
    /// [`StarIdentifier::identify_with_dirs`]), filtered here instead of sorted again.
    fn index_clusters(&mut self, clusters: &[Cluster], skip: &[bool], x_order: &[u32]) {
        self.xorder.clear();
        let shared = !x_order.is_empty() && x_order.len() <= clusters.len() && x_order.iter().all(|&j| (j as usize) < clusters.len());
        // Sized first and written in place (clusters are capped at the capacity): no per-item
        // capacity checks.
        self.good.clear();
        self.good.resize(clusters.len(), false);
        self.usable.clear();
        self.usable.resize(clusters.len(), false);
        let bad = dflags::SATURATED | dflags::PARTIAL | dflags::ZERO_BORDER;
        for (j, ((c, good), usable)) in clusters.iter().zip(self.good.iter_mut()).zip(self.usable.iter_mut()).enumerate() {
            *usable = !skip.get(j).copied().unwrap_or(false) && c.x.is_finite() && c.y.is_finite();
            *good = *usable && c.flags & bad == 0 && c.weighted_size.is_finite();
        }
        self.xs.clear();
        if shared {
            // The spans from the ends of `x_order` (any monotonic span map gives the same lower
            // bounds), so that they are filled in the same pass.
            let end_x = |k: Option<&u32>| k.map_or(f64::NAN, |&j| clusters[j as usize].x);
            self.start_x_buckets(end_x(x_order.first()), end_x(x_order.last()));
            self.xorder.resize(x_order.len(), 0);
            self.xs.resize(x_order.len(), 0.0);
            let mut n = 0usize;
            for &j in x_order {
                if !self.usable[j as usize] {
                    continue;
                }
                let x = clusters[j as usize].x;
                let b = self.x_bucket(x);
                while self.xbucket.len() <= b {
                    self.xbucket.push(n as u32);
                }
                // n < x_order.len(): each entry is written once at most.
                self.xorder[n] = j;
                self.xs[n] = x;
                n += 1;
            }
            self.xorder.truncate(n);
            self.xs.truncate(n);
            self.finish_x_buckets();
            return;
        }
        for (j, &usable) in self.usable.iter().enumerate() {
            if usable {
                self.xorder.push(j as u32);
            }
        }
        // (x, index) order as integer keys: the index below the order bits of x.
        self.xkeys.clear();
        for &j in &self.xorder {
            self.xkeys.push((total_order_bits(clusters[j as usize].x) as u128) << 32 | j as u128);
        }
        self.xkeys.sort_unstable();
        self.xorder.clear();
        for &key in &self.xkeys {
            let j = (key & 0xffff_ffff) as u32;
            self.xorder.push(j);
            self.xs.push(clusters[j as usize].x);
        }
        let (x0, x1) = (self.xs.first().copied().unwrap_or(f64::NAN), self.xs.last().copied().unwrap_or(f64::NAN));
        self.start_x_buckets(x0, x1);
        for k in 0..self.xs.len() {
            let b = self.x_bucket(self.xs[k]);
            while self.xbucket.len() <= b {
                self.xbucket.push(k as u32);
            }
        }
        self.finish_x_buckets();
    }

    /// Span of x in the window index: monotonic in x, so every index before the first of
    /// `x`'s span holds a smaller x.
    #[inline]
    fn x_bucket(&self, x: f64) -> usize {
        // A saturating cast: NaN and values below the range go to 0, above it to the last.
        (((x - self.xbucket_x0) * self.xbucket_scale) as i32).clamp(0, X_BUCKETS as i32 - 1) as usize
    }

    /// Empty `xbucket`, with spans cutting `[x0, x1]` (all x in the first span unless it is a
    /// finite, non-empty range).
    fn start_x_buckets(&mut self, x0: f64, x1: f64) {
        self.xbucket.clear();
        let span = x1 - x0;
        let ok = span > 0.0 && span.is_finite();
        self.xbucket_x0 = if ok { x0 } else { 0.0 };
        self.xbucket_scale = if ok { X_BUCKETS as f64 / span } else { 0.0 };
    }

    /// Close the remaining spans at `xs.len()`.
    fn finish_x_buckets(&mut self) {
        while self.xbucket.len() <= X_BUCKETS {
            self.xbucket.push(self.xs.len() as u32);
        }
    }

    /// First index of `xs` with `xs[k] >= x` (`xs.partition_point(|&v| v < x)`).
    #[inline]
    fn x_lower_bound(&self, x: f64) -> usize {
        let mut k = self.xbucket.get(self.x_bucket(x)).map_or(0, |&k| k as usize);
        while k < self.xs.len() && self.xs[k] < x {
            k += 1;
        }
        k
    }

    /// Greedy one-to-one matching of the predicted stars (inside the image, or inside the search
    /// region when `region`) to the nearest usable clusters within `radius_px`; fills `pairs`.
    ///
    /// The greedy pass only couples stars that propose a common cluster: a star whose clusters
    /// nobody else proposes gets its nearest one whatever the order (unless `pairs` fills up,
    /// which is checked first). So only the proposals of contested stars are sorted and passed
    /// through greedily, and their pairs merged in star order with the others.
    fn match_nearest(&mut self, clusters: &[Cluster], radius_px: f64, region: bool) -> usize {
        self.proposals.clear();
        self.cluster_props.clear();
        self.cluster_props.resize(clusters.len(), 0);
        let r2 = radius_px * radius_px;
        let mut n_proposing = 0usize;
        for (pi, p) in self.pred.iter().enumerate() {
            if !(if region { p.in_region } else { p.in_image }) {
                continue;
            }
            // The two nearest clusters within the radius.
            let mut best = [(f64::INFINITY, u32::MAX); 2];
            for k in self.x_lower_bound(p.x - radius_px)..self.xs.len() {
                if self.xs[k] > p.x + radius_px {
                    break;
                }
                let j = self.xorder[k];
                let c = &clusters[j as usize];
                let d2 = (c.x - p.x) * (c.x - p.x) + (c.y - p.y) * (c.y - p.y);
                if d2 <= r2 {
                    if d2 < best[0].0 {
                        best[1] = best[0];
                        best[0] = (d2, j);
                    } else if d2 < best[1].0 {
                        best[1] = (d2, j);
                    }
                }
            }
            let n0 = self.proposals.len();
            for &(d2, j) in &best {
                if j != u32::MAX && self.proposals.len() < self.proposals.capacity() {
                    self.proposals.push(Proposal::key(d2, pi as u32, j));
                    let count = &mut self.cluster_props[j as usize];
                    *count = count.saturating_add(1);
                }
            }
            n_proposing += usize::from(self.proposals.len() > n0);
        }
        self.pairs.clear();
        if n_proposing > self.pairs.capacity() {
            // Which stars get a pair depends on the global greedy order.
            self.proposals.sort_unstable();
            greedy(&self.proposals, self.pred.len(), clusters.len(), &mut self.star_taken, &mut self.cluster_taken, &mut self.pairs);
            self.pairs.sort_unstable();
            return self.pairs.len();
        }
        // The proposals are in star order, a star's one or two adjacent.
        self.contested.clear();
        let mut k = 0;
        while k < self.proposals.len() {
            let pred = Proposal::from_key(self.proposals[k]).pred;
            let mut end = k + 1;
            while end < self.proposals.len() && Proposal::from_key(self.proposals[end]).pred == pred {
                end += 1;
            }
            let group = &self.proposals[k..end];
            if group.iter().all(|&key| self.cluster_props[Proposal::from_key(key).cluster as usize] == 1) {
                if let Some(&key) = group.iter().min() {
                    let prop = Proposal::from_key(key);
                    self.pairs.push((prop.pred, prop.cluster));
                }
            } else {
                self.contested.extend_from_slice(group);
            }
            k = end;
        }
        if self.contested.is_empty() {
            return self.pairs.len();
        }
        self.contested.sort_unstable();
        greedy(&self.contested, self.pred.len(), clusters.len(), &mut self.star_taken, &mut self.cluster_taken, &mut self.contested_pairs);
        self.contested_pairs.sort_unstable();
        // Merge the two star-ordered lists from the back, in place.
        let (na, nb) = (self.pairs.len(), self.contested_pairs.len());
        self.pairs.resize(na + nb, (0, 0));
        let (mut i, mut j) = (na, nb);
        for w in (0..na + nb).rev() {
            if j == 0 {
                break;
            }
            if i > 0 && self.pairs[i - 1] > self.contested_pairs[j - 1] {
                self.pairs[w] = self.pairs[i - 1];
                i -= 1;
            } else {
                self.pairs[w] = self.contested_pairs[j - 1];
                j -= 1;
            }
        }
        self.pairs.len()
    }

    /// (brightest predicted stars in the image considered, how many of them are in `pairs`).
    fn bright_matched(&self) -> (usize, usize) {
        let k = self.config.max_anchor_stars as usize;
        let mut n = 0;
        let mut last = 0usize;
        for (pi, p) in self.pred.iter().enumerate() {
            if p.in_image {
                n += 1;
                if n == k {
                    last = pi;
                    break;
                }
            }
            last = pi;
        }
        let matched = self.pairs.iter().filter(|&&(pi, _)| (pi as usize) <= last && self.pred[pi as usize].in_image).count();
        (n, matched)
    }

    /// Re-predict every star with `q_corr * r_cam`.
    fn apply_correction(&mut self, camera: &CameraModel, q_corr: &Quat) {
        for p in self.pred.iter_mut() {
            let r = q_corr * p.r_cam;
            match camera.project(&r).filter(|_| r.z > 1e-6) {
                Some(px) if px.x.is_finite() && px.y.is_finite() => {
                    p.x = px.x;
                    p.y = px.y;
                    p.in_image = camera.in_image(&px, 0.0);
                }
                _ => {
                    p.in_image = false;
                }
            }
        }
    }

    /// Shift every predicted star by a pixel offset from its prior position.
    fn apply_offset(&mut self, dx: f64, dy: f64) {
        for p in self.pred.iter_mut() {
            p.x = p.x_prior + dx;
            p.y = p.y_prior + dy;
        }
    }

    /// Unit camera directions of all clusters, for the rotation fits (from `dirs` where given).
    fn unproject_clusters(&mut self, clusters: &[Cluster], camera: &CameraModel, dirs: &[(Vec3, bool)]) {
        self.u_cam.clear();
        for (j, c) in clusters.iter().enumerate() {
            let u = if !(c.x.is_finite() && c.y.is_finite()) {
                Vec3::z()
            } else if let Some(d) = dirs.get(j) {
                d.0
            } else {
                camera.unproject(&Vec2::new(c.x, c.y))
            };
            self.u_cam.push(if u.iter().all(|v| v.is_finite()) { u } else { Vec3::z() });
        }
    }

    /// Steps 1-4 of the module doc. On `Prior`, `pairs` holds the tight nearest matches; on
    /// `Corrected`, `best_pairs` holds the matches of the solution.
    fn consensus(&mut self, clusters: &[Cluster], camera: &CameraModel) -> Consensus {
        // 1. Fast path: most bright stars within the tight radius, and the rotation fitted to
        // them moves no predicted star by a measurable amount.
        let n_tight = self.match_nearest(clusters, self.config.refine_radius_px, false);
        let (n_bright, n_bright_matched) = self.bright_matched();
        let n_good = self.good.iter().filter(|&&g| g).count();
        let n_ref = n_bright.min(n_good);
        let enough = n_bright_matched >= self.config.min_consensus as usize && 2 * n_bright_matched >= n_ref;
        let mut best: Option<Solution> = None;
        self.best_pairs.clear();
        if n_tight >= 3 {
            if let Some(q_fit) = self.fit_rotation(&Quat::identity()) {
                let limit = FAST_PATH_SHIFT_FRACTION * self.config.refine_radius_px;
                // The bound from the fit's angle alone decides most frames without projecting
                // every star again.
                if enough && (shift_bound_px(camera, self.cone_half_rad, &q_fit) < limit || self.max_shift_px(camera, &q_fit) < limit) {
                    return Consensus::Prior;
                }
                // The tight matches say the prior is off: refine from their fit first.
                self.verify(clusters, camera, q_fit, &mut best);
                if best.as_ref().is_some_and(|b| 2 * b.n_matched >= n_ref && b.n_matched >= n_tight) {
                    return best.map_or(Consensus::Failed, Consensus::Corrected);
                }
            }
        }

        // 2-3. Vote with the brightest anchors, then with every usable cluster if that fails.
        for pass in 0..2 {
            self.vote(clusters, camera, pass == 1);
            for ci in 0..self.candidates.len() {
                let (_, dx, dy) = self.candidates[ci];
                self.apply_offset(dx, dy);
                self.match_nearest(clusters, CANDIDATE_RADIUS_PX, true);
                let Some(q0) = self.fit_rotation(&Quat::identity()) else { continue };
                self.verify(clusters, camera, q0, &mut best);
            }
            if best.is_some() {
                break;
            }
        }
        best.map_or(Consensus::Failed, Consensus::Corrected)
    }

    /// Largest pixel displacement of the in-image predicted stars under `q_corr`.
    fn max_shift_px(&self, camera: &CameraModel, q_corr: &Quat) -> f64 {
        // Only compared with a threshold: the matrix product's rounding is as good as the
        // quaternion's, and the square root is monotonic, so it is taken once.
        let rot = q_corr.to_rotation_matrix().into_inner();
        let mut worst2: f64 = 0.0;
        for p in self.pred.iter().filter(|p| p.in_image) {
            if let Some(px) = camera.project(&(rot * p.r_cam)) {
                worst2 = worst2.max((px.x - p.x_prior).powi(2) + (px.y - p.y_prior).powi(2));
            } else {
                return f64::INFINITY;
            }
        }
        worst2.sqrt()
    }

    /// Step 3 from a starting correction `q0`: re-predict, match within
    /// `max(2 refine_radius_px, 3 px)`, refit, match within `refine_radius_px`; keeps the result
    /// in `best` (and its pairs in `best_pairs`) when it passes step 4 and beats `best`.
    fn verify(&mut self, clusters: &[Cluster], camera: &CameraModel, q0: Quat, best: &mut Option<Solution>) {
        self.apply_correction(camera, &q0);
        self.match_nearest(clusters, (2.0 * self.config.refine_radius_px).max(3.0), false);
        let Some(q_corr) = self.fit_rotation(&q0) else { return };
        self.apply_correction(camera, &q_corr);
        let n = self.match_nearest(clusters, self.config.refine_radius_px, false);
        let rms = self.rms_px(clusters);
        let ok = n >= self.config.min_consensus as usize && rms <= MAX_CONSENSUS_RMS_FRACTION * self.config.refine_radius_px;
        let better = match best {
            None => true,
            Some(b) => n > b.n_matched || (n == b.n_matched && rms < b.rms_px),
        };
        if ok && better {
            *best = Some(Solution { q_corr, n_matched: n, rms_px: rms });
            self.best_pairs.clear();
            self.best_pairs.extend_from_slice(&self.pairs);
        }
    }

    /// Step 2: offset votes of anchor clusters against the brightest predicted stars into the
    /// hash histogram; fills `candidates` with the best peaks (votes, mean dx, mean dy). `all`
    /// uses every usable cluster instead of the brightest `max_anchor_clusters` (for fields where
    /// bright non-star clusters crowd out the stars); votes beyond the table's capacity are
    /// dropped.
    fn vote(&mut self, clusters: &[Cluster], camera: &CameraModel, all: bool) {
        let margin_rad = self.config.max_prior_error_deg.to_radians();
        // Offsets the prior error can cause: tilt (f * err) plus roll at the corners (rho * err).
        let half_diag_px = 0.5 * ((camera.width as f64).powi(2) + (camera.height as f64).powi(2)).sqrt();
        let bound_px = margin_rad * (camera.fx.abs().max(camera.fy.abs()) + half_diag_px) * 1.1 + 2.0 * VOTE_BIN_PX;

        self.anchor_clusters.clear();
        for (j, &g) in self.good.iter().enumerate() {
            if g {
                self.anchor_clusters.push(j as u32);
            }
        }
        if !all {
            self.anchor_clusters.sort_unstable_by(|&a, &b| {
                clusters[b as usize].weighted_size.total_cmp(&clusters[a as usize].weighted_size).then(a.cmp(&b))
            });
            self.anchor_clusters.truncate(self.config.max_anchor_clusters as usize);
        }
        let mask = self.votes.len() - 1;
        for &slot in &self.vote_used {
            self.votes[slot as usize] = VoteCell::EMPTY;
        }
        self.vote_used.clear();
        let n_anchor_stars = (self.config.max_anchor_stars as usize).min(self.pred.len());
        'clusters: for &j in &self.anchor_clusters {
            let c = &clusters[j as usize];
            for p in &self.pred[..n_anchor_stars] {
                let (dx, dy) = (c.x - p.x_prior, c.y - p.y_prior);
                if dx * dx + dy * dy > bound_px * bound_px {
                    continue;
                }
                let key = bin_key((dx / VOTE_BIN_PX).floor() as i32, (dy / VOTE_BIN_PX).floor() as i32);
                let mut h = hash_key(key, mask);
                // At most half of the cells are used: the probe always ends.
                for _ in 0..self.votes.len() {
                    let cell = &mut self.votes[h];
                    if cell.key == EMPTY_KEY {
                        if self.vote_used.len() == self.vote_used.capacity() {
                            break 'clusters;
                        }
                        cell.key = key;
                        self.vote_used.push(h as u32);
                    }
                    if cell.key == key {
                        cell.count += 1;
                        cell.sum_dx += dx;
                        cell.sum_dy += dy;
                        break;
                    }
                    h = (h + 1) & mask;
                }
            }
        }

        // Best bins by their 3 x 3 neighbourhood, peaks at least 3 bins apart.
        let mut cand_bins: [(i32, i32, u32); MAX_CANDIDATES] = [(0, 0, 0); MAX_CANDIDATES];
        let mut n_cand = 0usize;
        for ui in 0..self.vote_used.len() {
            let cell = self.votes[self.vote_used[ui] as usize];
            let (bx, by) = ((cell.key >> 32) as u32 as i32, cell.key as u32 as i32);
            let (score, _, _) = self.neighbourhood(bx, by);
            if score < self.config.min_consensus {
                continue;
            }
            let near = cand_bins[..n_cand].iter().position(|cb| (cb.0 - bx).abs() <= 2 && (cb.1 - by).abs() <= 2);
            let slot = match near {
                Some(k) => (score > cand_bins[k].2).then_some(k),
                None if n_cand < MAX_CANDIDATES => {
                    n_cand += 1;
                    Some(n_cand - 1)
                }
                None => (score > cand_bins[n_cand - 1].2).then_some(n_cand - 1),
            };
            if let Some(k) = slot {
                cand_bins[k] = (bx, by, score);
                cand_bins[..n_cand].sort_unstable_by(|a, b| b.2.cmp(&a.2).then((a.0, a.1).cmp(&(b.0, b.1))));
            }
        }
        self.candidates.clear();
        for cb in &cand_bins[..n_cand] {
            let (score, sx, sy) = self.neighbourhood(cb.0, cb.1);
            if score > 0 {
                self.candidates.push((score, sx / score as f64, sy / score as f64));
            }
        }
    }

    /// Votes and offset sums of the 3 x 3 bins around (bx, by).
    fn neighbourhood(&self, bx: i32, by: i32) -> (u32, f64, f64) {
        let mask = self.votes.len() - 1;
        let (mut n, mut sx, mut sy) = (0u32, 0.0, 0.0);
        for ddx in -1..=1 {
            for ddy in -1..=1 {
                let key = bin_key(bx.wrapping_add(ddx), by.wrapping_add(ddy));
                let mut h = hash_key(key, mask);
                for _ in 0..self.votes.len() {
                    let cell = &self.votes[h];
                    if cell.key == key {
                        n += cell.count;
                        sx += cell.sum_dx;
                        sy += cell.sum_dy;
                        break;
                    }
                    if cell.key == EMPTY_KEY {
                        break;
                    }
                    h = (h + 1) & mask;
                }
            }
        }
        (n, sx, sy)
    }

    /// Small rotation `q_corr` (camera frame) with `u_j ~ q_corr * r_i` over `pairs`, by
    /// Gauss-Newton from `q_start`: with `r' = q * r`, the linearised least squares of
    /// `|u - (r' + d x r')|^2` gives `sum(I - r' r'^T) d = sum(r' x u)`. A small damping
    /// [`FIT_DAMPING`] on each step keeps the roll about the boresight near its start when the
    /// matched stars are too close together to determine it (Levenberg-Marquardt style; with
    /// stars spread over the field its effect vanishes within the iterations). Uses the
    /// anchor-quality clusters when at least two are matched, else all. `None` when degenerate.
    fn fit_rotation(&self, q_start: &Quat) -> Option<Quat> {
        let n_good = self.pairs.iter().filter(|&&(_, cj)| self.good[cj as usize]).count();
        let use_all = n_good < 2;
        if self.pairs.len() < 2 {
            return None;
        }
        // With r' = D r (D: the rotation fitted so far), the sums of every iteration follow from
        // moments of the pairs taken once: sum r' r'^T = D S D^T with S = sum r r^T, and
        // (sum r' x u)_i = eps_ijk (D M)_jk with M = sum r u^T. One pass over the pairs instead of
        // one per iteration.
        let rot0 = q_start.to_rotation_matrix().into_inner();
        // The identity rotates exactly; skip its products.
        let start_identity = *q_start == Quat::identity();
        let (mut sxx, mut sxy, mut sxz, mut syy, mut syz, mut szz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        let mut m = Matrix3::<f64>::zeros();
        let mut count = 0.0;
        for &(pi, cj) in &self.pairs {
            if !use_all && !self.good[cj as usize] {
                continue;
            }
            let r_cam = self.pred[pi as usize].r_cam;
            let r = if start_identity { r_cam } else { rot0 * r_cam };
            let u = &self.u_cam[cj as usize];
            sxx += r.x * r.x;
            sxy += r.x * r.y;
            sxz += r.x * r.z;
            syy += r.y * r.y;
            syz += r.y * r.z;
            szz += r.z * r.z;
            count += 1.0;
            m += r * u.transpose();
        }
        let s = Matrix3::new(sxx, sxy, sxz, sxy, syy, syz, sxz, syz, szz);
        let d0 = count + FIT_DAMPING;
        let mut q = *q_start;
        let mut dq = Quat::identity();
        for _ in 0..FIT_ITERATIONS {
            // Normal equations: a = sum (I - r' r'^T) + damping I, b = sum r' x u.
            let rd = dq.to_rotation_matrix().into_inner();
            let sr = rd * s * rd.transpose();
            let n = rd * m;
            let b = Vec3::new(n[(1, 2)] - n[(2, 1)], n[(2, 0)] - n[(0, 2)], n[(0, 1)] - n[(1, 0)]);
            let a = Matrix3::new(
                d0 - sr[(0, 0)],
                -sr[(0, 1)],
                -sr[(0, 2)],
                -sr[(0, 1)],
                d0 - sr[(1, 1)],
                -sr[(1, 2)],
                -sr[(0, 2)],
                -sr[(1, 2)],
                d0 - sr[(2, 2)],
            );
            let det = a.determinant();
            if !(det.is_finite() && det > 1e-12) {
                return None;
            }
            let d = a.try_inverse()? * b;
            if !d.iter().all(|v| v.is_finite()) {
                return None;
            }
            let step = Quat::from_scaled_axis(d);
            dq = step * dq;
            q = step * q;
        }
        Some(q)
    }

    /// RMS distance of the current pairs, pixels.
    fn rms_px(&self, clusters: &[Cluster]) -> f64 {
        if self.pairs.is_empty() {
            return f64::INFINITY;
        }
        let mut s = 0.0;
        for &(pi, cj) in &self.pairs {
            let p = &self.pred[pi as usize];
            let c = &clusters[cj as usize];
            s += (c.x - p.x).powi(2) + (c.y - p.y).powi(2);
        }
        (s / self.pairs.len() as f64).sqrt()
    }
}


/// Greedy one-to-one pass over `proposals` sorted by key (distance first): a proposal is accepted
/// when neither its star nor its cluster is taken yet, while `pairs` (cleared first) has room.
fn greedy(
    proposals: &[u128],
    n_stars: usize,
    n_clusters: usize,
    star_taken: &mut Vec<bool>,
    cluster_taken: &mut Vec<bool>,
    pairs: &mut Vec<(u32, u32)>,
) {
    star_taken.clear();
    star_taken.resize(n_stars, false);
    cluster_taken.clear();
    cluster_taken.resize(n_clusters, false);
    pairs.clear();
    for &key in proposals {
        let prop = Proposal::from_key(key);
        let (pi, cj) = (prop.pred as usize, prop.cluster as usize);
        if pairs.len() == pairs.capacity() {
            break;
        }
        let (Some(st), Some(ct)) = (star_taken.get(pi), cluster_taken.get(cj)) else { continue };
        if *st || *ct {
            continue;
        }
        star_taken[pi] = true;
        cluster_taken[cj] = true;
        pairs.push((prop.pred, prop.cluster));
    }
}

/// Indices of `cand` (as many as `order` and `tmp` hold) by (rank, index) into `order`, by a
/// least-significant-digit radix sort on the ranks: 8-bit digits, only as many as the largest
/// rank has. For a few hundred stars its two passes cost far less than a comparison sort or a
/// per-catalog bit set (whose words need a software popcount each on baseline x86-64).
fn radix_rank_order(cand: &[Candidate], order: &mut Vec<u32>, tmp: &mut Vec<u32>) {
    let n = cand.len().min(order.capacity()).min(tmp.capacity());
    let cand = &cand[..n];
    order.clear();
    let bits = 32 - cand.iter().fold(0u32, |m, c| m | c.rank).leading_zeros();
    let passes = bits.div_ceil(8);
    if passes == 0 {
        order.extend(0..n as u32);
        return;
    }
    // Digits of equal width (8 bits at most): fewer buckets to sum in the last pass.
    let width = bits.div_ceil(passes);
    let digit_mask = (1u32 << width) - 1;
    order.resize(n, 0);
    tmp.clear();
    tmp.resize(n, 0);
    let mut count = [0u32; 256];
    for p in 0..passes {
        let shift = width * p;
        let count = &mut count[..=digit_mask as usize];
        count.fill(0);
        for c in cand {
            count[((c.rank >> shift) & digit_mask) as usize] += 1;
        }
        // Stable scatter by this digit, from the start of each digit's bucket; the first pass
        // reads the stars in index order.
        let mut start = 0;
        for slot in count.iter_mut() {
            (*slot, start) = (start, start + *slot);
        }
        let mut put = |i: u32, rank: u32| {
            let slot = &mut count[((rank >> shift) & digit_mask) as usize];
            if let Some(t) = tmp.get_mut(*slot as usize) {
                *t = i;
            }
            *slot += 1;
        };
        if p == 0 {
            for (i, c) in cand.iter().enumerate() {
                put(i as u32, c.rank);
            }
        } else {
            for &i in order.iter() {
                if let Some(c) = cand.get(i as usize) {
                    put(i, c.rank);
                }
            }
        }
        core::mem::swap(order, tmp);
    }
}

/// A test on the undistorted position of a star of the cone, before the distortion and without
/// a division, that rejects only stars the region test of [`project_star`] rejects too.
///
/// A star within `half_angle` of the boresight has `|X / Z| <= tan(half_angle)` (likewise Y), so
/// its ideal offsets are bounded and so is the distortion's displacement at them (each
/// coefficient's term by its absolute value). A star whose ideal offset lies farther than that
/// displacement outside the region cannot land in it. Bounds widen by a slack far above rounding.
struct RegionPretest {
    fx: f64,
    fy: f64,
    /// Ideal offsets from the principal point outside these cannot reach the region.
    x_lo: f64,
    x_hi: f64,
    y_lo: f64,
    y_hi: f64,
}

impl RegionPretest {
    fn new(camera: &CameraModel, half_angle: f64, margin_px: f64) -> Self {
        // Beyond ~86 deg the bound is useless: NaN bounds never reject.
        let angle = half_angle + 1e-6;
        let t = if angle > 0.0 && angle < 1.5 { angle.tan() } else { f64::NAN };
        let (fx, fy) = (camera.fx, camera.fy);
        let (xm, ym) = (fx.abs() * t, fy.abs() * t);
        let r2 = xm * xm + ym * ym;
        let [k1, k2, k3] = camera.radial.map(f64::abs);
        let [p1, p2] = camera.tangential.map(f64::abs);
        let kd = r2 * (k1 + r2 * (k2 + r2 * k3));
        let dx = xm * kd + 2.0 * p1 * xm * ym + p2 * (r2 + 2.0 * xm * xm);
        let dy = ym * kd + p1 * (r2 + 2.0 * ym * ym) + 2.0 * p2 * xm * ym;
        let m = margin_px.max(0.0);
        let slack = 1e-3 + 1e-9 * (xm + ym + dx + dy);
        let (w, h) = (camera.width as f64, camera.height as f64);
        Self {
            fx,
            fy,
            x_lo: -0.5 - m - camera.cx - dx - slack,
            x_hi: w - 0.5 + m - camera.cx + dx + slack,
            y_lo: -0.5 - m - camera.cy - dy - slack,
            y_hi: h - 0.5 + m - camera.cy + dy + slack,
        }
    }

    /// False only if `r` (with `r.z > 0`) cannot land in the region; `xu < lo` is tested as
    /// `fx X < lo Z`.
    #[inline]
    fn may_land(&self, r: &Vec3) -> bool {
        let (xu, yu) = (self.fx * r.x, self.fy * r.y);
        !(xu < self.x_lo * r.z || xu > self.x_hi * r.z || yu < self.y_lo * r.z || yu > self.y_hi * r.z)
    }
}

/// Eq. 4 for catalog star `s` (`rot`: the camera attitude as a rotation matrix): its camera-frame
/// direction, prior pixel and whether that is in the image, when it lands in the image or in the
/// search region (`margin_px > 0`). `pre` discards most stars that land outside before
/// projecting them.
#[inline]
fn project_star(camera: &CameraModel, rot: &Matrix3<f64>, s: &CellStar, margin_px: f64, pre: &RegionPretest) -> Option<(Vec3, Vec2, bool)> {
    let r_cam = rot * s.los;
    if !(r_cam.z > 1e-6) || !pre.may_land(&r_cam) {
        return None;
    }
    let p = camera.project(&r_cam)?;
    if !(p.x.is_finite() && p.y.is_finite()) {
        return None;
    }
    let in_image = camera.in_image(&p, 0.0);
    (in_image || (margin_px > 0.0 && in_rect(camera, &p, margin_px))).then_some((r_cam, p, in_image))
}

/// Upper bound of [`StarIdentifier::max_shift_px`] from the angle theta of `q_corr` alone,
/// pixels (infinite when it cannot bound). Every predicted star lies within `cone_half_rad` of
/// the boresight, so the arc to its rotated direction (at most theta long) stays within
/// `cone_half_rad + theta`; along it a unit step on the sphere moves the ideal offsets by at most
/// `f / Z^2` (gnomonic projection), and the distortion's Jacobian stretches that by at most
/// `|k| + 2 |dk/dr2| r2` plus its tangential part's Frobenius norm at the largest radius. Slacks
/// far above rounding.
fn shift_bound_px(camera: &CameraModel, cone_half_rad: f64, q_corr: &Quat) -> f64 {
    // theta = 2 atan(|v| / |w|) <= 2 |v| / |w|.
    let theta = 2.0 * q_corr.imag().norm() / q_corr.w.abs() * (1.0 + 1e-9);
    let angle = cone_half_rad + theta + 1e-6;
    if !(angle > 0.0 && angle < 1.5) {
        return f64::INFINITY;
    }
    let t = angle.tan();
    let f = camera.fx.abs().max(camera.fy.abs());
    let r2 = (f * t) * (f * t);
    let [k1, k2, k3] = camera.radial.map(f64::abs);
    let [p1, p2] = camera.tangential.map(f64::abs);
    let k = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    let dk = k1 + r2 * (2.0 * k2 + r2 * 3.0 * k3);
    let stretch = k + 2.0 * dk * r2 + 12.0 * (p1 + p2) * r2.sqrt();
    theta * f * (1.0 + t * t) * stretch * (1.0 + 1e-6) + 1e-6
}

/// Pixel margin of the consensus search region for a prior error of `margin_rad`.
fn margin_px(camera: &CameraModel, margin_rad: f64) -> f64 {
    if margin_rad > 0.0 {
        margin_rad * camera.fx.abs().max(camera.fy.abs()) + 2.0 * VOTE_BIN_PX
    } else {
        0.0
    }
}

/// True if `p` is within `margin_px` outside the image's outer pixel edges (or inside).
fn in_rect(camera: &CameraModel, p: &Vec2, margin_px: f64) -> bool {
    p.x >= -0.5 - margin_px
        && p.x <= camera.width as f64 - 0.5 + margin_px
        && p.y >= -0.5 - margin_px
        && p.y <= camera.height as f64 - 0.5 + margin_px
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic generator for tests (64-bit LCG, top 53 bits).
    struct Lcg(u64);
    impl Lcg {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn gauss(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (2.0 * core::f64::consts::PI * u2).cos()
        }
    }

    /// Uniform sky to magnitude 7.5, ~90 stars in the VBS field.
    fn random_catalog(seed: u64) -> StarCatalog {
        let mut rng = Lcg(seed);
        let n = 15_000;
        let mut ra = Vec::with_capacity(n);
        let mut dec = Vec::with_capacity(n);
        let mut mag = Vec::with_capacity(n);
        for _ in 0..n {
            ra.push(rng.uniform() * 2.0 * core::f64::consts::PI);
            dec.push((2.0 * rng.uniform() - 1.0).asin());
            mag.push(7.5 + rng.uniform().max(1e-12).log10() / 0.45);
        }
        let id: Vec<u32> = (0..n as u32).map(|i| 1000 + i).collect();
        StarCatalog::new(&ra, &dec, &mag, &id).unwrap()
    }

    /// A detected frame: clusters of the visible stars (some missing), spurious clusters, and the
    /// true catalog index of each cluster.
    struct Frame {
        clusters: Vec<Cluster>,
        truth: Vec<Option<u32>>,
    }

    fn make_frame(cat: &StarCatalog, cam: &CameraModel, q_true: &Quat, seed: u64, missing: f64, n_spurious: usize) -> Frame {
        let mut rng = Lcg(seed);
        let mut clusters = Vec::new();
        let mut truth = Vec::new();
        let axis = q_true.inverse() * Vec3::z();
        let mut idx = Vec::with_capacity(4096);
        assert!(cat.query_cone(&axis, 0.3, 7.5, &mut idx));
        for &i in &idx {
            let r = q_true * cat.los_j2000(i);
            let Some(p) = cam.project(&r) else { continue };
            if !cam.in_image(&p, 0.0) || rng.uniform() < missing {
                continue;
            }
            let size = 10f64.powf(-0.4 * (cat.mag(i) - 6.0));
            clusters.push(Cluster {
                x: p.x + 0.1 * rng.gauss(),
                y: p.y + 0.1 * rng.gauss(),
                weighted_size: size,
                n_pixels: 9,
                peak: 0.3,
                ..Default::default()
            });
            truth.push(Some(i));
        }
        for _ in 0..n_spurious {
            clusters.push(Cluster {
                x: rng.uniform() * (cam.width as f64 - 1.0),
                y: rng.uniform() * (cam.height as f64 - 1.0),
                weighted_size: 0.05 + 3.0 * rng.uniform(),
                n_pixels: 4,
                peak: 0.2,
                ..Default::default()
            });
            truth.push(None);
        }
        Frame { clusters, truth }
    }

    fn q_true() -> Quat {
        Quat::from_euler_angles(0.4, -1.1, 2.3)
    }

    /// Prior = error * truth: `tilt_deg` about the camera axis (cos 30, sin 30, 0), then
    /// `roll_deg` about the boresight.
    fn prior(q: &Quat, tilt_deg: f64, roll_deg: f64) -> Quat {
        let axis = nalgebra::Unit::new_normalize(Vec3::new(30f64.to_radians().cos(), 30f64.to_radians().sin(), 0.0));
        let e = Quat::from_axis_angle(&Vec3::z_axis(), roll_deg.to_radians()) * Quat::from_axis_angle(&axis, tilt_deg.to_radians());
        e * q
    }

    /// (correct, wrong, stars with a cluster).
    fn score(frame: &Frame, out: &[StarMatch]) -> (usize, usize, usize) {
        let mut correct = 0;
        let mut wrong = 0;
        for m in out {
            if frame.truth[m.cluster as usize] == Some(m.star) {
                correct += 1;
            } else {
                wrong += 1;
            }
        }
        (correct, wrong, frame.truth.iter().filter(|t| t.is_some()).count())
    }

    fn run(method: StarIdMethod, tilt_deg: f64, roll_deg: f64, seed: u64) -> (usize, usize, usize, StarIdStats) {
        let cat = random_catalog(17);
        let cam = CameraModel::vbs();
        let q = q_true();
        let frame = make_frame(&cat, &cam, &q, seed, 0.1, 20);
        let config = StarIdConfig { method, ..Default::default() };
        let mut id = StarIdentifier::new(config, 1024, 1024).unwrap();
        let mut out = Vec::with_capacity(1024);
        let skip = vec![false; frame.clusters.len()];
        let stats = id.identify(&frame.clusters, &skip, &cat, &cam, &prior(&q, tilt_deg, roll_deg), &mut out);
        let (c, w, n) = score(&frame, &out);
        (c, w, n, stats)
    }

    /// The VBS camera with distortion `trial` of 12 kinds: barrel and pincushion, higher orders
    /// and tangential terms of either sign.
    fn distorted_camera(trial: usize) -> CameraModel {
        let mut cam = CameraModel::vbs();
        cam.radial = [[2.6e-8, -3e-7, 1e-7, 0.0][trial % 4], [0.0, 1e-13, -2e-13][trial % 3], [0.0, 1e-19][trial % 2]];
        cam.tangential = [[0.0, 2e-5, -3e-5][trial % 3], [0.0, -1e-5][trial % 2]];
        cam
    }

    #[test]
    fn test_region_pretest_never_rejects_a_star_the_exact_test_keeps() {
        let mut rng = Lcg(77);
        let mut rejected = 0usize;
        for trial in 0..24 {
            let mut cam = distorted_camera(trial);
            cam.cx = 396.0 + 40.0 * (rng.uniform() - 0.5);
            let margin_rad = [0.0, 1.2f64.to_radians(), 3f64.to_radians()][trial % 3];
            let half_angle = cam.half_diagonal_fov_rad() + margin_rad;
            let margin = margin_px(&cam, margin_rad);
            let pre = RegionPretest::new(&cam, half_angle, margin);
            let (s_t, c_t) = half_angle.sin_cos();
            for _ in 0..20_000 {
                // Uniform in the cone about the boresight (camera frame = J2000 here).
                let z = 1.0 - rng.uniform() * (1.0 - c_t);
                let phi = 2.0 * core::f64::consts::PI * rng.uniform();
                let rho = (1.0 - z * z).max(0.0).sqrt().min(s_t);
                let los = Vec3::new(rho * phi.cos(), rho * phi.sin(), z);
                let star = CellStar { los, mag: 5.0, star: 0, rank: 0 };
                let exact = project_star(&cam, &Matrix3::identity(), &star, margin, &RegionPretest { fx: f64::NAN, fy: f64::NAN, ..pre });
                if !pre.may_land(&los) {
                    rejected += 1;
                    assert!(exact.is_none(), "trial {trial}: pre-test rejected {los:?} landing at {exact:?}");
                }
            }
        }
        assert!(rejected > 10_000, "the pre-test should reject the cone's corners: {rejected}");
    }

    #[test]
    fn test_shift_bound_is_never_below_the_projected_shift() {
        let mut rng = Lcg(91);
        let mut decided = 0usize;
        for trial in 0..24 {
            let mut cam = distorted_camera(trial);
            cam.fy = cam.fx * [1.0, 0.9, 1.1][trial % 3];
            let half_angle = cam.half_diagonal_fov_rad() + [0.0, 1f64.to_radians(), 3f64.to_radians()][trial % 3];
            let (s_t, c_t) = half_angle.sin_cos();
            let mut id = StarIdentifier::new(StarIdConfig::default(), 4096, 16).unwrap();
            // Every star of the cone counts as in the image: the bound covers the whole cone.
            for i in 0..2000 {
                let z = 1.0 - rng.uniform() * (1.0 - c_t);
                let phi = 2.0 * core::f64::consts::PI * rng.uniform();
                let rho = (1.0 - z * z).max(0.0).sqrt().min(s_t);
                let r_cam = Vec3::new(rho * phi.cos(), rho * phi.sin(), z);
                let p = cam.project(&r_cam).unwrap();
                id.pred.push(PredictedStar { star: i, mag: 5.0, r_cam, x_prior: p.x, y_prior: p.y, x: p.x, y: p.y, in_image: true, in_region: true });
            }
            for _ in 0..200 {
                let axis = nalgebra::Unit::new_normalize(Vec3::new(rng.gauss(), rng.gauss(), [rng.gauss(), 0.0, 10.0][trial % 3]));
                let angle = 10f64.powf(-7.0 + 5.0 * rng.uniform());
                let q = Quat::from_axis_angle(&axis, angle);
                let (bound, exact) = (shift_bound_px(&cam, half_angle, &q), id.max_shift_px(&cam, &q));
                assert!(exact <= bound, "trial {trial}: angle {angle}, shift {exact} above the bound {bound}");
                decided += usize::from(bound < 0.75);
            }
            assert_eq!(shift_bound_px(&cam, half_angle, &Quat::identity()), 1e-6);
        }
        assert!(decided > 2000, "the bound should decide small corrections: {decided}");
        let cam = CameraModel::vbs();
        assert_eq!(shift_bound_px(&cam, 1.4, &Quat::from_scaled_axis(Vec3::new(0.2, 0.0, 0.0))), f64::INFINITY);
        assert_eq!(shift_bound_px(&cam, f64::NAN, &Quat::identity()), f64::INFINITY);
    }

    #[test]
    fn test_consensus_identifies_stars_with_prior_errors_up_to_one_degree() {
        for (k, &(tilt, roll)) in [(0.0, 0.0), (0.3, 0.0), (1.0, 0.2), (0.0, 1.0), (0.8, -0.5)].iter().enumerate() {
            let (correct, wrong, n, stats) = run(StarIdMethod::Consensus, tilt, roll, 100 + k as u64);
            assert!(n > 40, "a field with enough stars ({n})");
            assert_eq!(wrong, 0, "tilt {tilt} roll {roll}: {stats:?}");
            assert!(correct as f64 >= 0.9 * n as f64, "tilt {tilt} roll {roll}: {correct} of {n}, {stats:?}");
            assert_eq!(stats.n_matched as usize, correct);
            // 1 deg ~ 41 px on the VBS camera: the offset says how far the prior was.
            let off = (stats.offset_px[0].powi(2) + stats.offset_px[1].powi(2)).sqrt();
            assert!((off - tilt * 41.0).abs() < 2.5, "offset {off} px for {tilt} deg");
            assert_eq!(stats.consensus_used, tilt > 0.0 || roll > 0.0, "fast path only when the prior is good");
        }
    }

    #[test]
    fn test_nearest_fails_with_one_degree_prior_error() {
        let (correct, _wrong, n, _) = run(StarIdMethod::Nearest, 1.0, 0.2, 101);
        assert!((correct as f64) < 0.1 * n as f64, "{correct} of {n}");
        let (correct, wrong, n, _) = run(StarIdMethod::Nearest, 0.0, 0.0, 101);
        assert_eq!(wrong, 0);
        assert!(correct as f64 >= 0.95 * n as f64, "{correct} of {n}");
    }

    #[test]
    fn test_consensus_steady_state_equals_nearest_with_tight_radius() {
        let cat = random_catalog(17);
        let cam = CameraModel::vbs();
        let q = q_true();
        let frame = make_frame(&cat, &cam, &q, 7, 0.1, 20);
        let skip = vec![false; frame.clusters.len()];
        let mut out_c = Vec::with_capacity(1024);
        let mut out_n = Vec::with_capacity(1024);
        let mut cons = StarIdentifier::new(StarIdConfig::default(), 1024, 1024).unwrap();
        let nearest_cfg = StarIdConfig { method: StarIdMethod::Nearest, match_radius_px: 1.5, ..Default::default() };
        let mut near = StarIdentifier::new(nearest_cfg, 1024, 1024).unwrap();
        // A prior 0.5 px off is still steady state.
        let qp = prior(&q, 0.5 / 41.0, 0.0);
        let sc = cons.identify(&frame.clusters, &skip, &cat, &cam, &qp, &mut out_c);
        let sn = near.identify(&frame.clusters, &skip, &cat, &cam, &qp, &mut out_n);
        assert!(!sc.consensus_used);
        assert_eq!(sc.offset_px, [0.0, 0.0]);
        assert_eq!(out_c, out_n);
        assert_eq!(sc.n_predicted, sn.n_predicted);
        assert_eq!(cons.last_correction(), Quat::identity());
    }

    #[test]
    fn test_consensus_rejects_a_field_without_stars() {
        let cat = random_catalog(17);
        let cam = CameraModel::vbs();
        let mut rng = Lcg(3);
        let clusters: Vec<Cluster> = (0..60)
            .map(|_| Cluster {
                x: rng.uniform() * 751.0,
                y: rng.uniform() * 579.0,
                weighted_size: rng.uniform(),
                n_pixels: 5,
                ..Default::default()
            })
            .collect();
        let mut id = StarIdentifier::new(StarIdConfig::default(), 1024, 1024).unwrap();
        let mut out = Vec::with_capacity(1024);
        let stats = id.identify(&clusters, &[], &cat, &cam, &q_true(), &mut out);
        assert!(!stats.consensus_used, "{stats:?}");
        assert!(stats.n_predicted > 40);
        // Only chance coincidences within the 3 px fallback radius remain.
        assert!(out.len() <= 3, "{}", out.len());
    }

    #[test]
    fn test_skipped_and_saturated_clusters() {
        let cat = random_catalog(17);
        let cam = CameraModel::vbs();
        let q = q_true();
        let mut frame = make_frame(&cat, &cam, &q, 9, 0.0, 0);
        let n = frame.clusters.len();
        let mut skip = vec![false; n];
        skip[0] = true;
        // Saturated clusters cannot anchor, but are still marked as stars.
        for c in frame.clusters.iter_mut().step_by(3) {
            c.flags |= dflags::SATURATED;
        }
        let mut id = StarIdentifier::new(StarIdConfig::default(), 1024, 1024).unwrap();
        let mut out = Vec::with_capacity(1024);
        let stats = id.identify(&frame.clusters, &skip, &cat, &cam, &prior(&q, 0.6, 0.1), &mut out);
        assert!(stats.consensus_used);
        assert!(out.iter().all(|m| m.cluster != 0), "a skipped cluster is never a star");
        assert!(out.iter().any(|m| frame.clusters[m.cluster as usize].flags & dflags::SATURATED != 0));
        let (correct, wrong, _) = score(&frame, &out);
        assert_eq!(wrong, 0);
        assert!(correct as f64 >= 0.9 * (n - 1) as f64);
    }

    #[test]
    fn test_matching_equals_greedy_over_all_proposals() {
        // Stars whose clusters no other star proposes are paired directly and only the rest go
        // through the greedy pass; the result must be the greedy pass over every proposal, also
        // with radii wide enough for many stars to share clusters.
        let cat = random_catalog(31);
        let cam = CameraModel::vbs();
        let q = q_true();
        let frame = make_frame(&cat, &cam, &q, 9, 0.1, 300);
        let skip = vec![false; frame.clusters.len()];
        let mut id = StarIdentifier::new(StarIdConfig::default(), 1024, 1024).unwrap();
        let mut out = Vec::with_capacity(1024);
        id.identify(&frame.clusters, &skip, &cat, &cam, &q, &mut out);
        let mut shared = 0;
        for (radius, region) in [(1.5, true), (6.0, false), (25.0, true), (40.0, false)] {
            let n = id.match_nearest(&frame.clusters, radius, region);
            let mut props = Vec::new();
            let mut proposers = vec![0u32; frame.clusters.len()];
            for (pi, p) in id.pred.iter().enumerate() {
                if !(if region { p.in_region } else { p.in_image }) {
                    continue;
                }
                let mut near: Vec<(f64, u32)> = id
                    .xorder
                    .iter()
                    .map(|&j| {
                        let c = &frame.clusters[j as usize];
                        ((c.x - p.x) * (c.x - p.x) + (c.y - p.y) * (c.y - p.y), j)
                    })
                    .filter(|&(d2, _)| d2 <= radius * radius)
                    .collect();
                near.sort_by(|a, b| a.0.total_cmp(&b.0));
                for &(d2, j) in near.iter().take(2) {
                    props.push(Proposal::key(d2, pi as u32, j));
                    proposers[j as usize] += 1;
                }
            }
            shared += proposers.iter().filter(|&&k| k > 1).count();
            props.sort_unstable();
            let (mut st, mut ct, mut want) = (Vec::new(), Vec::new(), Vec::with_capacity(1024));
            greedy(&props, id.pred.len(), frame.clusters.len(), &mut st, &mut ct, &mut want);
            want.sort_unstable();
            assert_eq!(&id.pairs[..n], &want[..], "radius {radius} region {region}");
        }
        assert!(shared > 20, "the wide radii make stars share clusters ({shared})");
    }

    #[test]
    fn test_rank_ordered_prediction_equals_sorted_prediction() {
        // Reserved for the catalog, the predictions come from the rank bit set; otherwise they
        // are sorted: the same stars in the same order, the same matches, on repeated frames.
        let cat = random_catalog(23);
        let cam = CameraModel::vbs();
        let q = q_true();
        let frame = make_frame(&cat, &cam, &q, 5, 0.1, 20);
        let skip = vec![false; frame.clusters.len()];
        for method in [StarIdMethod::Nearest, StarIdMethod::Consensus] {
            for max_stars in [1024, 12] {
                let config = StarIdConfig { method, ..Default::default() };
                let mut sorted = StarIdentifier::new(config.clone(), max_stars, 1024).unwrap();
                let mut ranked = StarIdentifier::new(config, max_stars, 1024).unwrap();
                ranked.reserve_catalog(cat.len());
                for tilt in [0.0, 0.5, 0.05] {
                    let (mut a, mut b) = (Vec::with_capacity(1024), Vec::with_capacity(1024));
                    let qp = prior(&q, tilt, 0.1);
                    let sa = sorted.identify(&frame.clusters, &skip, &cat, &cam, &qp, &mut a);
                    let sb = ranked.identify(&frame.clusters, &skip, &cat, &cam, &qp, &mut b);
                    assert_eq!(sa, sb);
                    assert_eq!(a, b);
                    let stars = |id: &StarIdentifier| id.predicted().iter().map(|p| (p.star, p.in_image, p.in_region)).collect::<Vec<_>>();
                    assert_eq!(stars(&sorted), stars(&ranked));
                    assert!(!sorted.predicted().is_empty());
                }
            }
        }
    }

    #[test]
    fn test_radix_rank_order_equals_sort_by_rank_and_index() {
        let mut seed: u64 = 0x2545_f491_4f6c_dd1d;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for (n, max_rank) in [(0, 0u32), (1, 0), (5, 0), (7, 1), (300, 255), (300, 256), (250, 23_000), (600, 40), (400, 1 << 20), (300, u32::MAX)] {
            let cand: Vec<Candidate> = (0..n)
                .map(|_| Candidate { pred: PredictedStar { star: 0, mag: 0.0, r_cam: Vec3::zeros(), x_prior: 0.0, y_prior: 0.0, x: 0.0, y: 0.0, in_image: false, in_region: true }, rank: (next() % (max_rank as u64 + 1)) as u32 })
                .collect();
            for cap in [n, n / 2] {
                let (mut order, mut tmp) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
                radix_rank_order(&cand, &mut order, &mut tmp);
                let mut keys: Vec<(u32, u32)> = (0..cap as u32).map(|i| (cand[i as usize].rank, i)).collect();
                keys.sort_unstable();
                assert_eq!(order, keys.iter().map(|k| k.1).collect::<Vec<_>>(), "n {n} max {max_rank} cap {cap}");
                assert_eq!(order.capacity(), cap);
            }
        }
    }

    #[test]
    fn test_shared_x_order_gives_the_same_identification() {
        let cat = random_catalog(29);
        let cam = CameraModel::vbs();
        let q = q_true();
        let mut frame = make_frame(&cat, &cam, &q, 8, 0.1, 25);
        frame.clusters[3].x = f64::NAN;
        let skip: Vec<bool> = (0..frame.clusters.len()).map(|j| j % 11 == 4).collect();
        let (mut keys, mut tmp, mut order) = (Vec::with_capacity(1024), Vec::with_capacity(1024), Vec::with_capacity(1024));
        crate::track::clusters_by_x(&frame.clusters, &mut keys, &mut tmp, &mut order);
        assert_eq!(order.len(), frame.clusters.len() - 1);
        let config = StarIdConfig::default();
        let mut a_id = StarIdentifier::new(config.clone(), 1024, 1024).unwrap();
        let mut b_id = StarIdentifier::new(config, 1024, 1024).unwrap();
        let (mut a, mut b) = (Vec::with_capacity(1024), Vec::with_capacity(1024));
        let qp = prior(&q, 0.4, 0.2);
        let sa = a_id.identify(&frame.clusters, &skip, &cat, &cam, &qp, &mut a);
        let sb = b_id.identify_with_dirs(&frame.clusters, &skip, &cat, &cam, &qp, &[], &order, &mut b);
        assert_eq!(sa, sb);
        assert_eq!(a, b);
        assert!(a.len() > 10);
        // An order with a bad index is ignored.
        let sc = b_id.identify_with_dirs(&frame.clusters, &skip, &cat, &cam, &qp, &[], &[1, 100_000], &mut b);
        assert_eq!(sa, sc);
        assert_eq!(a, b);
    }

    #[test]
    fn test_prediction_respects_capacity_magnitude_and_image() {
        let cat = random_catalog(17);
        let cam = CameraModel::vbs();
        let q = q_true();
        let cfg = StarIdConfig { method: StarIdMethod::Nearest, mag_limit: 6.5, ..Default::default() };
        let mut id = StarIdentifier::new(cfg.clone(), 1024, 64).unwrap();
        let mut out = Vec::with_capacity(64);
        let stats = id.identify(&[], &[], &cat, &cam, &q, &mut out);
        // Brute force over the whole catalog.
        let want = (0..cat.len() as u32)
            .filter(|&i| {
                let r = q * cat.los_j2000(i);
                cat.mag(i) <= 6.5 && r.z > 0.0 && cam.project(&r).is_some_and(|p| cam.in_image(&p, 0.0))
            })
            .count();
        assert_eq!(stats.n_predicted as usize, want);
        assert!(!stats.overflow);
        assert!(out.is_empty());
        assert!(id.predicted().windows(2).all(|w| w[0].mag <= w[1].mag), "brightest first");
        let mut small = StarIdentifier::new(cfg, 10, 64).unwrap();
        let stats = small.identify(&[], &[], &cat, &cam, &q, &mut out);
        assert!(stats.overflow);
        assert_eq!(stats.n_predicted, 10);
        let faintest_kept = small.predicted().iter().map(|p| p.mag).fold(f64::MIN, f64::max);
        assert!(id.predicted()[10..].iter().all(|p| p.mag >= faintest_kept), "the faintest are dropped");
    }

    #[test]
    fn test_nearest_is_one_to_one_closest_first() {
        // Two stars 2 px apart and one cluster between them, closer to the second.
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let dirs = [cam.unproject(&Vec2::new(300.0, 200.0)), cam.unproject(&Vec2::new(302.0, 200.0))];
        let ra: Vec<f64> = dirs.iter().map(|d| d.y.atan2(d.x)).collect();
        let dec: Vec<f64> = dirs.iter().map(|d| d.z.asin()).collect();
        let cat = StarCatalog::new(&ra, &dec, &[5.0, 5.5], &[1, 2]).unwrap();
        let clusters = [
            Cluster { x: 301.3, y: 200.0, weighted_size: 1.0, ..Default::default() },
            Cluster { x: 298.0, y: 200.0, weighted_size: 1.0, ..Default::default() },
        ];
        let cfg = StarIdConfig { method: StarIdMethod::Nearest, ..Default::default() };
        let mut id = StarIdentifier::new(cfg, 16, 16).unwrap();
        let mut out = Vec::with_capacity(16);
        id.identify(&clusters, &[], &cat, &cam, &q, &mut out);
        assert_eq!(out.len(), 2);
        let m0 = out.iter().find(|m| m.cluster == 0).unwrap();
        let m1 = out.iter().find(|m| m.cluster == 1).unwrap();
        assert_eq!(cat.id(m0.star), 2, "the closer star takes the shared cluster");
        assert_eq!(cat.id(m1.star), 1, "the other star falls back to its second choice");
        assert!((m0.x_pred - 302.0).abs() < 1e-6 && (m0.y_pred - 200.0).abs() < 1e-6);
    }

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

    #[test]
    fn test_consensus_survives_bright_clutter_and_missing_stars() {
        // Harsh fields: 30 % of the stars missing, fluxes scattered by x0.5-1.5, and 60 spurious
        // clusters mostly brighter than the stars (they crowd the brightest anchors), random prior
        // errors up to 1.2 deg tilt and +-1 deg roll.
        let cat = random_catalog(23);
        let cam = CameraModel::vbs();
        let mut rng = Lcg(77);
        let mut id = StarIdentifier::new(StarIdConfig::default(), 1024, 1024).unwrap();
        let mut out = Vec::with_capacity(1024);
        let (mut wrong_total, mut missing_total) = (0, 0);
        for trial in 0..40 {
            let q = Quat::from_euler_angles(rng.uniform() * 6.0, rng.uniform() * 3.0, rng.uniform() * 6.0);
            let mut frame = make_frame(&cat, &cam, &q, 1000 + trial, 0.3, 0);
            missing_total += (frame.clusters.len() as f64 / 0.7 * 0.3) as usize;
            for c in frame.clusters.iter_mut() {
                c.weighted_size *= 0.5 + rng.uniform();
            }
            for _ in 0..60 {
                frame.clusters.push(Cluster {
                    x: rng.uniform() * 751.0,
                    y: rng.uniform() * 579.0,
                    weighted_size: 5.0 * rng.uniform(),
                    n_pixels: 4,
                    ..Default::default()
                });
                frame.truth.push(None);
            }
            let (tilt, roll, dir) = (1.2 * rng.uniform(), 2.0 * rng.uniform() - 1.0, 360.0 * rng.uniform());
            let axis = nalgebra::Unit::new_normalize(Vec3::new(dir.to_radians().cos(), dir.to_radians().sin(), 0.0));
            let qp = Quat::from_axis_angle(&Vec3::z_axis(), roll.to_radians()) * Quat::from_axis_angle(&axis, tilt.to_radians()) * q;
            let stats = id.identify(&frame.clusters, &[], &cat, &cam, &qp, &mut out);
            let (correct, wrong, n) = score(&frame, &out);
            assert!(correct as f64 >= 0.9 * n as f64, "trial {trial} tilt {tilt:.2} roll {roll:.2}: {correct}/{n} {stats:?}");
            wrong_total += wrong;
        }
        // A wrong match needs a spurious cluster within 1.5 px of a star whose own cluster is
        // missing: expected count ~ missing stars * 60 * pi 1.5^2 / (752 * 580).
        let chance = missing_total as f64 * 60.0 * core::f64::consts::PI * 2.25 / (752.0 * 580.0);
        assert!((wrong_total as f64) <= 3.0 * chance + 2.0, "{wrong_total} wrong, chance {chance:.1}");
    }
}
