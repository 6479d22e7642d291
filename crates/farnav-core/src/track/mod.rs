//! Tracking (paper 2.2, eq. 5-10): link the clusters of consecutive frames by optimal
//! assignment, keep each cluster's average velocity, and find hot spots. In: one [`TrackFrame`]
//! per frame; out: a [`ClusterTrack`] per cluster and the frame's [`TrackStats`]. Buffers are
//! sized by [`Tracker::new`]: an update never allocates and never panics on input.
//!
//! OWNER: tracking.
//!
//! One file per sub-stage; [`Tracker::update_with_dirs`] is the driver that calls them per frame
//! (propagation, PSF learning, assignment, noise learning, then per cluster velocity, shape and
//! hot spots):
//! - `link`: eq. 5-6 propagation of the previous centres, eq. 7-9 predictions, gated costs and
//!   the optimal assignment (per connected component, dense fallback; the solver is
//!   [`crate::lap`]), the common star offset and the fast-mover pass;
//! - `columns`: the current clusters sorted by x (radix sort) and bucketed, for the gated costs;
//! - `psf`: the PSF and the centroid noise learned from identified stars, the shape of a cluster,
//!   the k-nearest reference queries;
//! - `rings`: the rings of learned references and their incrementally sorted lists;
//! - `velocity`: eq. 10 average velocity, the robust motion model, "moves like a star";
//! - `hotspots`: the hot-pixel map, the hot-pixel evidence and the hot-spot rules;
//! - `sim` (tests only): synthetic multi-frame scenes for the tracking and target tests.
//!
//! Star clusters are propagated with the attitude change (eq. 5, 6); others stay at their previous
//! position (eq. 7, paper) or follow their own motion model (robust). Costs are eq. 9 with the
//! gates `dp_max_px` and `ds_max`; gated pairs can never link. Hot spots are flagged either by the
//! paper's rule (N > N_min and |v| < v_min) or, in robust mode, by evidence that the cluster does
//! not move with the camera: zero pixel motion while the attitude moves, a PSF sharper than the
//! optics, persistence; a static cluster whose sub-pixel centroid jitters with the attitude is
//! never flagged. Flagged pixels persist in a hot-pixel map, seeded from the user's list.
//!
//! Robust linking ([`LinkMethod::MotionModel`]) predicts every previous cluster under two
//! hypotheses and links on the nearer one: its own constant velocity in image coordinates, and
//! its own constant velocity relative to a fixed inertial direction (camera rotation removed, so
//! that uncatalogued stars and objects seen through a slew are followed). A common offset of the
//! star predictions (attitude or mount error) is measured from the linked stars and removed in a
//! second assignment. Optionally, unlinked non-star clusters get a second chance with the wider
//! gate `dp_fast_px` for fast movers.
//!
//! Two properties of the camera are learned online from identified stars, so that no threshold
//! depends on one renderer: the PSF (second moments `mxx + myy` against peak height; a cluster
//! is [`Shape::Sharp`] when much narrower than stars of comparable peak, [`Shape::PsfLike`] when
//! as wide), and the frame-to-frame noise of a star's position against its weighted size
//! (centroid, attitude and propagation errors together). An unidentified track whose motion
//! relative to where a star would have gone is within a few times that noise moves like a star
//! ([`ClusterTrack::inertial_static`]): an uncatalogued star or background object.
//!
//! Hot-pixel evidence ([`HotspotMethod::Evidence`]) accumulates only over consecutive static
//! frames (image displacement <= `static_tol_px`): a sharp cluster scores 2 per frame, one that
//! is neither sharp nor PSF-like scores 1 when the stars move or the attitude jitters, a PSF-like
//! one scores nothing; any motion resets the score. A static cluster whose centroid follows the
//! attitude jitter therefore moves, and is never flagged. A static cluster not yet flagged and
//! not PSF-like is [`ClusterTrack::hot_suspect`].

use crate::camera::CameraModel;
use crate::detect::Cluster;
use crate::lap::LapSolver;
use crate::{Quat, Vec2, Vec3};

mod columns;
mod hotspots;
mod link;
mod psf;
mod rings;
#[cfg(test)]
pub(crate) mod sim;
mod velocity;

pub use columns::clusters_by_x;
pub use link::similarity;
pub(crate) use psf::median;

use hotspots::HotEntry;
use link::{EDGES_PER_CLUSTER, NO_COMP};
use psf::{NOISE_RING, PSF_RING};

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

/// How previous clusters are predicted into the current frame for linking.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LinkMethod {
    /// Eq. 7: stars propagated with the attitude change, all others at their previous centre.
    Paper,
    /// Robust: per-track constant velocity in image and in rotation-compensated coordinates,
    /// star-offset refinement and a fast-mover pass (see module doc).
    MotionModel,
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
    /// Link prediction. Default `MotionModel` (the paper mode uses `Paper`).
    pub link: LinkMethod,
    /// Relative size gate: a pair is also allowed when Delta s <= `ds_rel_max * max(s_i, s_j)`,
    /// so bright clusters are not cut by the absolute gate; 0 disables (paper). Default 0.7.
    pub ds_rel_max: f64,
    /// Gate of the fast-mover pass for clusters left unlinked, pixels; 0 (or <= `dp_max_px`)
    /// disables it. Only with `LinkMethod::MotionModel`. Off by default: the target's image motion
    /// is slow in every pointing mode, and linking fast crossers only makes intruders
    /// candidates. Default 0.0.
    pub dp_fast_px: f64,
    /// A frame-to-frame image displacement at or below this is "static", pixels. Default 0.05.
    pub static_tol_px: f64,
    /// Evidence score at which a static cluster is flagged hot (`Evidence`): +2 per static
    /// frame when sharper than the PSF, +1 when neither sharp nor PSF-like while the stars
    /// move or the attitude jitters; any motion resets it, a PSF-like shape zeroes it. Default 4.0.
    pub hot_evidence: f64,
    /// Sharp when `mxx + myy` is below this fraction of the stars' at similar peak. Default 0.3.
    pub sharp_ratio: f64,
    /// PSF-like when `mxx + myy` is at least this fraction of the stars'. Default 0.6.
    pub psf_ratio: f64,
    /// An unidentified track whose smoothed displacement relative to where a star would have
    /// gone stays below this moves like a star, pixels per frame. The tolerance is raised to
    /// 5x the median link residual of identified stars of comparable flux (learned online, so
    /// a faint object's centroid noise is not taken for motion). Default 0.5.
    pub inertial_tol_px: f64,
    /// Attitude jitter, as the change of the predicted star displacement between consecutive
    /// frames, above which a static cluster is evidence of a hot pixel, pixels. Default 0.15.
    pub jitter_min_px: f64,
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
            link: LinkMethod::MotionModel,
            ds_rel_max: 0.7,
            dp_fast_px: 0.0,
            static_tol_px: 0.05,
            hot_evidence: 4.0,
            sharp_ratio: 0.3,
            psf_ratio: 0.6,
            inertial_tol_px: 0.5,
            jitter_min_px: 0.15,
        }
    }
}

impl TrackConfig {
    /// The paper's tracker: eq. 7 linking, absolute gates only, velocity hot-spot rule.
    pub fn paper() -> Self {
        Self {
            hotspot_method: HotspotMethod::Velocity,
            link: LinkMethod::Paper,
            ds_rel_max: 0.0,
            dp_fast_px: 0.0,
            ..Self::default()
        }
    }

    /// Check every field; the error names the field.
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |field: &'static str, reason: &str| {
            Err(crate::Error::Config { field, reason: reason.to_string() })
        };
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        if !nonneg(self.w_p) {
            return bad("track.w_p", "must be finite and >= 0");
        }
        if !nonneg(self.w_s) {
            return bad("track.w_s", "must be finite and >= 0");
        }
        if !(self.w_p + self.w_s > 0.0) {
            return bad("track.w_p", "w_p + w_s must be > 0");
        }
        if !(self.dp_max_px.is_finite() && self.dp_max_px > 0.0) {
            return bad("track.dp_max_px", "must be finite and > 0");
        }
        if !(self.ds_max.is_finite() && self.ds_max > 0.0) {
            return bad("track.ds_max", "must be finite and > 0");
        }
        if !nonneg(self.v_min_px_s) {
            return bad("track.v_min_px_s", "must be finite and >= 0");
        }
        if !nonneg(self.hot_radius_px) {
            return bad("track.hot_radius_px", "must be finite and >= 0");
        }
        if !nonneg(self.ds_rel_max) {
            return bad("track.ds_rel_max", "must be finite and >= 0");
        }
        if !nonneg(self.dp_fast_px) {
            return bad("track.dp_fast_px", "must be finite and >= 0");
        }
        if !nonneg(self.static_tol_px) {
            return bad("track.static_tol_px", "must be finite and >= 0");
        }
        if !(self.hot_evidence.is_finite() && self.hot_evidence > 0.0) {
            return bad("track.hot_evidence", "must be finite and > 0");
        }
        if !(self.sharp_ratio.is_finite() && self.sharp_ratio > 0.0 && self.sharp_ratio < 1.0) {
            return bad("track.sharp_ratio", "must be in (0, 1)");
        }
        if !(self.psf_ratio.is_finite() && self.psf_ratio >= self.sharp_ratio && self.psf_ratio <= 1.0) {
            return bad("track.psf_ratio", "must be in [sharp_ratio, 1]");
        }
        if !nonneg(self.inertial_tol_px) {
            return bad("track.inertial_tol_px", "must be finite and >= 0");
        }
        if !nonneg(self.jitter_min_px) {
            return bad("track.jitter_min_px", "must be finite and >= 0");
        }
        Ok(())
    }
}

/// Shape of a cluster against the learned PSF of the optics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Shape {
    /// No reference (too few identified stars of comparable peak yet), or a star itself.
    #[default]
    Unknown,
    /// Much narrower than the PSF (a single pixel always is): hot pixel or cosmic ray.
    Sharp,
    /// Between sharp and PSF-like.
    Intermediate,
    /// As wide as stars of comparable peak: a real object seen through the optics.
    PsfLike,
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
    /// Recent image-frame velocity of the motion model (filtered), pixels per second.
    pub motion_px_s: [f64; 2],
    /// Recent velocity relative to a fixed inertial direction (camera rotation removed),
    /// pixels per second.
    pub motion_inertial_px_s: [f64; 2],
    /// Smoothed distance between the cluster and its motion-model prediction, pixels (0 until
    /// the track has been predicted once).
    pub resid_px: f64,
    /// Consecutive linked frames with image displacement <= `static_tol_px`.
    pub static_run: u32,
    /// Linked frames with image displacement > `static_tol_px`.
    pub moved_frames: u32,
    /// Static now without a PSF-like shape, or carrying hot-pixel evidence: not hot yet, but
    /// not to be trusted as a target either.
    pub hot_suspect: bool,
    /// Moves like a star (an uncatalogued star or background object): its displacement relative
    /// to a fixed inertial direction stays within the tolerance.
    pub inertial_static: bool,
    /// Shape against the learned PSF.
    pub shape: Shape,
    /// Expected frame-to-frame residual of a star of this cluster's weighted size, learned from
    /// identified stars (centroid and attitude noise), pixels; 0 when not known yet, when the
    /// cluster is not linked, and for identified stars (not computed: only the tests of
    /// unidentified clusters use it).
    pub noise_px: f64,
    /// Weighted size below the median of recently identified stars (or no stars yet): single-link
    /// motion of so faint a cluster (often alternating detections of neighbouring faint sources
    /// near the threshold) is not to be trusted.
    pub faint: bool,
    /// The linked previous cluster was identified as a star.
    pub prev_star: bool,
    /// Weighted size of the linked previous cluster (0 if unlinked).
    pub prev_size: f64,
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
    /// The hot-pixel map is full: an entry could not be stored.
    pub hot_overflow: bool,
    /// Entries in the hot-pixel map after this frame.
    pub n_hot_map: u32,
    /// Common offset removed from the star predictions (robust), pixels (x, y).
    pub star_offset_px: [f64; 2],
    /// Median distance of linked stars from their (offset-corrected) prediction, pixels.
    pub star_resid_px: f64,
}

/// Internal per-cluster state, aligned with a frame's clusters.
#[derive(Debug, Clone, Copy, Default)]
struct State {
    x: f64,
    y: f64,
    /// Unit camera direction of (x, y) and whether the inverse accepted it
    /// ([`CameraModel::unproject_with_status`]), reused for the next frame's eq. 5-6.
    u: Vec3,
    u_ok: bool,
    s: f64,
    star: bool,
    star_id: Option<u32>,
    has_vel: bool,
    v_img: [f64; 2],
    v_in: [f64; 2],
    /// The last link's image displacement less its star-predicted displacement (jitter test).
    has_da: bool,
    da: [f64; 2],
    has_resid: bool,
    resid: f64,
    n_in: u32,
    inertial_avg: f64,
    hot_score: f64,
    hot_latched: bool,
    /// What the next frame needs of this cluster's [`ClusterTrack`], kept here so that linking
    /// reads one array of the previous frame, not two.
    track_id: u32,
    n_linked: u32,
    velocity_px_s: [f64; 2],
    static_run: u32,
    moved_frames: u32,
    inertial_static: bool,
    hot: bool,
}

/// Frame-to-frame tracker with buffers sized at construction.
#[derive(Debug, Clone)]
pub struct Tracker {
    config: TrackConfig,
    max_clusters: usize,
    max_hot: usize,
    prev: Vec<State>,
    cur: Vec<State>,
    tracks: Vec<ClusterTrack>,
    has_prev: bool,
    prev_q: Quat,
    prev_t: f64,
    /// Camera of the previous frame: its directions in `prev` are reused while it stays the same.
    prev_camera: Option<CameraModel>,
    /// Directions of the current clusters when `update` computes them itself.
    dirs: Vec<(Vec3, bool)>,
    /// Previous centres propagated as fixed inertial directions (eq. 5-6), NaN when not
    /// projectable; without the star offset.
    prop: Vec<[f64; 2]>,
    /// Up to two predictions per previous cluster, and how many are valid.
    hyp: Vec<[[f64; 2]; 2]>,
    n_hyp: Vec<u8>,
    cost: Vec<f64>,
    lap: LapSolver,
    row_to_col: Vec<Option<u32>>,
    col_to_row: Vec<Option<u32>>,
    fast_rows: Vec<u32>,
    fast_cols: Vec<u32>,
    fast_out: Vec<Option<u32>>,
    scratch_x: Vec<f64>,
    scratch_y: Vec<f64>,
    hot: Vec<HotEntry>,
    /// The finite entries of `hot`, sorted by x: [`Tracker::is_hot`] looks only at those near
    /// the query's x.
    hot_by_x: Vec<[f64; 2]>,
    /// Changes of the hot-pixel map so far.
    hot_gen: u64,
    /// [`Tracker::is_hot`] of the centres last given to [`Tracker::mark_hot`] (with them), while
    /// the map is at change `hot_marked_gen`: the per-cluster test of an update reuses it.
    hot_marked: Vec<(f64, f64, bool)>,
    hot_marked_gen: u64,
    psf: Vec<[f64; 2]>,
    psf_next: usize,
    noise: Vec<[f64; 2]>,
    noise_next: usize,
    next_id: u32,
    star_offset: [f64; 2],
    /// Gated linking (see [`Tracker::link`]): current clusters with a finite centre, sorted by
    /// (x, index), their centres in that order, and the integer sort keys.
    col_by_x: Vec<u32>,
    col_xy: Vec<[f64; 2]>,
    col_keys: Vec<u128>,
    col_keys_tmp: Vec<u128>,
    /// Buckets of equal width over the x range of `col_xy`: entry `b` is the first column whose
    /// bucket is `b` or later (see [`Tracker::sort_columns`]); `col_x0`, `col_inv_bw` map an x to
    /// its bucket, `col_nb` is the last bucket.
    col_bucket: Vec<u32>,
    col_x0: f64,
    col_inv_bw: f64,
    col_nb: usize,
    /// Per current cluster, the last previous cluster that examined it (no pair twice).
    col_stamp: Vec<u32>,
    /// Allowed (finite-cost) pairs, row by row: row `i` owns `edge_start[i]..edge_start[i + 1]`.
    edge_start: Vec<u32>,
    edge_col: Vec<u32>,
    edge_cost: Vec<f64>,
    /// Union-find over rows `0..m` and columns `m..m + n` of the gated graph (set each frame
    /// only for the nodes outside 1 x 1 components).
    uf_parent: Vec<u32>,
    /// Component of a node's root, then of each row and column; local index within it (same
    /// nodes).
    comp_of: Vec<u32>,
    local_of: Vec<u32>,
    /// Rows and columns per component, then their start offsets into `comp_rows` / `comp_cols`.
    comp_n_rows: Vec<u32>,
    comp_n_cols: Vec<u32>,
    comp_rows: Vec<u32>,
    comp_cols: Vec<u32>,
    sub_out: Vec<Option<u32>>,
    /// Pairs per column, and the rows (ascending) and columns (first pair first) outside the
    /// 1 x 1 components (see [`Tracker::solve_sparse`]).
    col_deg: Vec<u32>,
    act_rows: Vec<u32>,
    act_cols: Vec<u32>,
    /// `(ln peak, ring index)` of the PSF ring and `(ln size, ring index)` of the noise ring,
    /// sorted, for the nearest-reference queries; valid while the flag is set.
    psf_sorted: Vec<(f64, u16)>,
    psf_sorted_ok: bool,
    noise_sorted: Vec<(f64, u16)>,
    noise_sorted_ok: bool,
    /// Integer sort keys of a ring (see `sort_ring`).
    sort_keys: Vec<u64>,
    /// The next sorted list of a ring while it is merged (see `resort_ring`).
    ring_scratch: Vec<(f64, u16)>,
    /// `ln` of each current cluster's weighted size.
    ln_size: Vec<f64>,
}

/// Length of `(x, y)`: `sqrt(x^2 + y^2)`, within rounding of `hypot` for the pixel-scale values
/// of the tracker (a fraction of the cost of the libm call; overflow only beyond 1e154 px, where
/// every use gates the pair anyway).
#[inline]
fn norm2(x: f64, y: f64) -> f64 {
    (x * x + y * y).sqrt()
}

#[inline]
fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    norm2(a[0] - b[0], a[1] - b[1])
}

#[inline]
fn finite2(a: [f64; 2]) -> bool {
    a[0].is_finite() && a[1].is_finite()
}

/// Whether cluster `j` was identified as a star (a missing entry is not).
#[inline]
fn is_star(star: &[Option<u32>], j: usize) -> bool {
    star.get(j).copied().flatten().is_some()
}

/// What the per-cluster update of a frame needs of the frame-level steps.
#[derive(Debug, Clone, Copy)]
struct FrameCtx {
    /// Time since the previous frame, seconds.
    dt: f64,
    /// Common offset of the star predictions (robust), pixels.
    off: [f64; 2],
    /// Median residual of the linked stars, pixels.
    star_resid: f64,
    /// Median ln weighted size of recently identified stars (infinite without enough).
    ln_s_median: f64,
}

impl Tracker {
    /// Tracker for at most `max_clusters` clusters per frame and `max_hot` hot-map entries.
    pub fn new(config: TrackConfig, max_clusters: usize, max_hot: usize) -> crate::Result<Self> {
        config.validate()?;
        if max_clusters == 0 {
            return Err(crate::Error::Config { field: "max_clusters", reason: "must be >= 1".into() });
        }
        let m2 = max_clusters.checked_mul(max_clusters).ok_or(crate::Error::Config {
            field: "max_clusters",
            reason: "too large for the cost matrix".into(),
        })?;
        if max_clusters > (u32::MAX / 4) as usize {
            return Err(crate::Error::Config { field: "max_clusters", reason: "too large for u32 indices".into() });
        }
        let edge_cap = max_clusters.saturating_mul(EDGES_PER_CLUSTER).min(m2);
        Ok(Self {
            config,
            max_clusters,
            max_hot,
            prev: Vec::with_capacity(max_clusters),
            cur: Vec::with_capacity(max_clusters),
            tracks: Vec::with_capacity(max_clusters),
            has_prev: false,
            prev_q: Quat::identity(),
            prev_t: f64::NAN,
            prev_camera: None,
            dirs: Vec::with_capacity(max_clusters),
            prop: Vec::with_capacity(max_clusters),
            hyp: Vec::with_capacity(max_clusters),
            n_hyp: Vec::with_capacity(max_clusters),
            cost: vec![f64::INFINITY; m2],
            lap: LapSolver::new(max_clusters, max_clusters),
            row_to_col: vec![None; max_clusters],
            col_to_row: vec![None; max_clusters],
            fast_rows: Vec::with_capacity(max_clusters),
            fast_cols: Vec::with_capacity(max_clusters),
            fast_out: vec![None; max_clusters],
            scratch_x: Vec::with_capacity(max_clusters.max(PSF_RING)),
            scratch_y: Vec::with_capacity(max_clusters.max(PSF_RING)),
            hot: Vec::with_capacity(max_hot),
            hot_by_x: Vec::with_capacity(max_hot),
            hot_gen: 0,
            hot_marked: Vec::with_capacity(max_clusters),
            hot_marked_gen: u64::MAX,
            psf: Vec::with_capacity(PSF_RING),
            psf_next: 0,
            noise: Vec::with_capacity(NOISE_RING),
            noise_next: 0,
            next_id: 1,
            star_offset: [0.0, 0.0],
            col_by_x: Vec::with_capacity(max_clusters),
            col_xy: Vec::with_capacity(max_clusters),
            col_keys: Vec::with_capacity(max_clusters),
            col_keys_tmp: Vec::with_capacity(max_clusters),
            col_bucket: vec![0; max_clusters + 1],
            col_x0: 0.0,
            col_inv_bw: 0.0,
            col_nb: 0,
            col_stamp: vec![u32::MAX; max_clusters],
            edge_start: Vec::with_capacity(max_clusters + 1),
            edge_col: Vec::with_capacity(edge_cap),
            edge_cost: Vec::with_capacity(edge_cap),
            uf_parent: vec![0; 2 * max_clusters],
            comp_of: vec![NO_COMP; 2 * max_clusters],
            local_of: vec![0; 2 * max_clusters],
            comp_n_rows: Vec::with_capacity(max_clusters + 1),
            comp_n_cols: Vec::with_capacity(max_clusters + 1),
            comp_rows: vec![0; max_clusters],
            comp_cols: vec![0; max_clusters],
            sub_out: vec![None; max_clusters],
            col_deg: vec![0; max_clusters],
            act_rows: Vec::with_capacity(max_clusters),
            act_cols: Vec::with_capacity(max_clusters),
            psf_sorted: Vec::with_capacity(PSF_RING),
            psf_sorted_ok: false,
            noise_sorted: Vec::with_capacity(NOISE_RING),
            noise_sorted_ok: false,
            sort_keys: Vec::with_capacity(PSF_RING.max(NOISE_RING)),
            ring_scratch: Vec::with_capacity(PSF_RING.max(NOISE_RING)),
            ln_size: Vec::with_capacity(max_clusters),
        })
    }

    /// Link this frame to the previous one and update velocities and hot spots.
    pub fn update(&mut self, frame: &TrackFrame<'_>) -> TrackStats {
        let mut dirs = core::mem::take(&mut self.dirs);
        dirs.clear();
        for c in frame.clusters.iter().take(self.max_clusters) {
            dirs.push(frame.camera.unproject_with_status(&Vec2::new(c.x, c.y)));
        }
        let stats = self.update_with_dirs(frame, &dirs, &[]);
        self.dirs = dirs;
        stats
    }

    /// [`Tracker::update`] with the clusters' directions already computed:
    /// `dirs[j] == frame.camera.unproject_with_status(centre of cluster j)` (the pipeline
    /// unprojects each cluster once per frame for all stages). Missing entries are computed.
    /// `x_order`: the clusters with a finite centre sorted by (x, index), as [`clusters_by_x`]
    /// gives them (shared with star identification), or empty to sort them here.
    pub fn update_with_dirs(&mut self, frame: &TrackFrame<'_>, dirs: &[(Vec3, bool)], x_order: &[u32]) -> TrackStats {
        let mut stats = TrackStats::default();
        let clusters_all = frame.clusters;
        let n = clusters_all.len().min(self.max_clusters);
        if n < clusters_all.len() {
            stats.overflow = true;
        }
        let clusters = &clusters_all[..n];
        let star = frame.star;
        let cam = frame.camera;
        let q = frame.q_cam_from_j2000;
        let q_ok = q.coords.iter().all(|v| v.is_finite());
        let dt = frame.t_j2000_s - self.prev_t;
        let m = if self.has_prev && q_ok && dt.is_finite() && dt > 0.0 { self.prev.len() } else { 0 };

        // Eq. 5-6: previous centres as fixed inertial directions, seen with this frame's attitude.
        self.propagate(cam, q, m);
        self.learn_psf(clusters, star, n);
        // ln of each weighted size, once per frame (noise ring, faint test, reference noise).
        self.ln_size.clear();
        self.ln_size.extend(clusters.iter().map(|c| c.weighted_size.ln()));
        // Eq. 7-9: the assignment, both ways.
        self.associate(clusters, star, x_order, m, n, dt, &mut stats);
        stats.star_offset_px = self.star_offset;
        let star_resid = self.learn_noise(clusters, star, n);
        stats.star_resid_px = star_resid;
        let ln_s_median = self.ln_size_median();
        // Eq. 10-11 and the hot spots, per cluster.
        let ctx = FrameCtx { dt, off: self.star_offset, star_resid, ln_s_median };
        self.update_clusters(clusters, star, dirs, cam, &ctx, &mut stats);

        stats.n_hot_map = self.hot.len() as u32;
        self.end_frame(frame, q_ok);
        stats
    }

    /// The state and track of every current cluster into `cur` and `tracks`.
    #[inline]
    fn update_clusters(&mut self, clusters: &[Cluster], star: &[Option<u32>], dirs: &[(Vec3, bool)], cam: &CameraModel, ctx: &FrameCtx, stats: &mut TrackStats) {
        self.cur.clear();
        self.tracks.clear();
        let cfg = self.config.clone();
        for (j, c) in clusters.iter().enumerate() {
            let (s, t) = self.track_cluster(j, c, star, dirs, cam, &cfg, ctx, stats);
            self.cur.push(s);
            self.tracks.push(t);
        }
    }

    /// State and track of current cluster `j`: continued from its linked previous cluster, or a
    /// new track; then its hot flag.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn track_cluster(
        &mut self,
        j: usize,
        c: &Cluster,
        star: &[Option<u32>],
        dirs: &[(Vec3, bool)],
        cam: &CameraModel,
        cfg: &TrackConfig,
        ctx: &FrameCtx,
        stats: &mut TrackStats,
    ) -> (State, ClusterTrack) {
        let st_j = is_star(star, j);
        let shape = if st_j { Shape::Unknown } else { self.shape_of(c) };
        let star_id = star.get(j).copied().flatten();
        let (u, u_ok) = match dirs.get(j) {
            Some(&d) => d,
            None => cam.unproject_with_status(&Vec2::new(c.x, c.y)),
        };
        let mut s = State { x: c.x, y: c.y, u, u_ok, s: c.weighted_size, star: st_j, star_id, ..State::default() };
        let faint = !(c.weighted_size > 0.0 && self.ln_size[j] >= ctx.ln_s_median);
        let mut t = ClusterTrack { shape, faint, ..ClusterTrack::default() };
        let mut moving_now = false;
        match self.col_to_row[j] {
            Some(i) => {
                moving_now = self.continue_track(i, j, c, st_j, cfg, ctx, &mut s, &mut t, stats);
            }
            None => {
                t.track_id = self.next_id;
                self.next_id = self.next_id.checked_add(1).unwrap_or(1);
            }
        }
        t.hot = self.hot_flag(j, c, cfg, s.hot_latched, moving_now);
        if t.hot {
            t.hot_suspect = false;
            stats.n_hot += 1;
        }
        (s.track_id, s.n_linked, s.velocity_px_s) = (t.track_id, t.n_linked, t.velocity_px_s);
        (s.static_run, s.moved_frames) = (t.static_run, t.moved_frames);
        (s.inertial_static, s.hot) = (t.inertial_static, t.hot);
        (s, t)
    }

    /// Current cluster `j` linked to previous cluster `i`: eq. 10-11, the motion model, "moves
    /// like a star" and the hot-pixel evidence into `s` and `t`. Returns whether the track is
    /// moving now (then it is never hot, robust).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn continue_track(
        &mut self,
        i: u32,
        j: usize,
        c: &Cluster,
        st_j: bool,
        cfg: &TrackConfig,
        ctx: &FrameCtx,
        s: &mut State,
        t: &mut ClusterTrack,
        stats: &mut TrackStats,
    ) -> bool {
        let iu = i as usize;
        let p = self.prev[iu];
        t.track_id = p.track_id;
        t.prev = Some(i);
        let cj = [c.x, c.y];
        let d = [c.x - p.x, c.y - p.y];
        // Eq. 10: running average of the image velocity over the N linked frames.
        (t.n_linked, t.velocity_px_s) = velocity::running_mean(&p, d, ctx.dt);
        // Eq. 11.
        let dn = norm2(d[0], d[1]);
        t.dp_px = dn;
        let pr = self.prop[iu];
        let off = ctx.off;
        let star_at = if finite2(pr) { [pr[0] + off[0], pr[1] + off[1]] } else { [p.x, p.y] };
        let a = [star_at[0] - p.x, star_at[1] - p.y];
        let dpi = dist(cj, star_at);
        t.dp_inertial_px = dpi;

        velocity::update_motion(&p, cj, star_at, d, ctx.dt, s, t);
        self.moves_like_a_star(j, c, st_j, &p, dpi, cfg, ctx.star_resid, s, t);
        t.prev_star = p.star;
        t.prev_size = p.s;

        let (is_static, moving_now) = hotspots::hot_evidence(&p, t.shape, dn, d, a, cfg, s, t);
        self.apply_hot_rule(c, st_j, is_static, cfg, s, t, stats);
        t.hot_suspect = (is_static && t.shape != Shape::PsfLike) || s.hot_score > 0.0;
        stats.n_linked += 1;
        moving_now
    }

    /// Keep what the next frame needs: this frame's states become the previous ones, with its
    /// attitude, time and camera (no previous frame after a bad attitude or time).
    #[inline]
    fn end_frame(&mut self, frame: &TrackFrame<'_>, q_ok: bool) {
        core::mem::swap(&mut self.prev, &mut self.cur);
        // `tracks` describes the frame just processed; what the next frame needs of it is in
        // `prev`.
        if q_ok && frame.t_j2000_s.is_finite() {
            self.has_prev = true;
            self.prev_q = *frame.q_cam_from_j2000;
            self.prev_t = frame.t_j2000_s;
            if self.prev_camera.as_ref() != Some(frame.camera) {
                self.prev_camera = Some(frame.camera.clone());
            }
        } else {
            self.has_prev = false;
        }
    }

    /// Track state per cluster of the last frame given to `update` (aligned with its clusters;
    /// shorter only if that frame had more clusters than the capacity).
    pub fn tracks(&self) -> &[ClusterTrack] {
        &self.tracks
    }

    /// Forget all history except the hot-pixel map (and the learned PSF).
    pub fn reset(&mut self) {
        self.prev.clear();
        self.cur.clear();
        self.tracks.clear();
        self.has_prev = false;
        self.prev_t = f64::NAN;
        self.star_offset = [0.0, 0.0];
    }

    /// The configuration.
    pub fn config(&self) -> &TrackConfig {
        &self.config
    }
}

#[cfg(test)]
mod tests {
    use super::sim::*;
    use super::*;

    #[test]
    fn test_update_survives_bad_input() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut tr = Tracker::new(TrackConfig::default(), 2, 2).unwrap();
        // More clusters than capacity, a short star slice, non-finite values, time going back.
        let mut c = [psf_cluster(1.0, 1.0, 1.0), psf_cluster(f64::NAN, 3.0, 1.0), psf_cluster(5.0, 5.0, f64::INFINITY)];
        let st = tr.update(&track_frame(&c, &[], &q, 0.0, &cam));
        assert!(st.overflow);
        assert_eq!(tr.tracks().len(), 2);
        c[0].x = 1.2;
        tr.update(&track_frame(&c, &[None], &q, -5.0, &cam));
        assert!(tr.tracks().iter().all(|t| t.prev.is_none()));
        tr.update(&track_frame(&c, &[None], &q, 10.0, &cam));
        tr.update(&track_frame(&c, &[None], &q, f64::NAN, &cam));
        assert!(Tracker::new(TrackConfig { dp_max_px: -1.0, ..TrackConfig::default() }, 4, 4).is_err());
        assert!(Tracker::new(TrackConfig::default(), 0, 4).is_err());
    }
}
