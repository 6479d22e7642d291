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
use crate::detect::{flags as dflags, Cluster};
use crate::lap::LapSolver;
use crate::{total_order_bits, Quat, Vec2, Vec3};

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

/// Ring of (ln peak, mxx + myy) of identified stars: the learned PSF.
const PSF_RING: usize = 256;
/// Nearest reference stars (in ln peak) whose median moment is the reference.
const PSF_K: usize = 7;
/// Fewest reference stars for a shape statement.
const PSF_MIN_REF: usize = 3;
/// Reference moments below this (undersampled optics) make no shape statement, pixels^2.
const PSF_MIN_MOMENT: f64 = 0.2;
/// Reference stars may be at most this much brighter (peak ratio) than the query; fainter ones
/// are always allowed because their thresholded moments are smaller (conservative for "sharp").
const PSF_MAX_BRIGHTER: f64 = 4.0;
/// Ring of (ln weighted size, link residual) of identified stars: the learned centroid noise.
const NOISE_RING: usize = 256;
/// Nearest reference stars (in ln weighted size) for the centroid noise.
const NOISE_K: usize = 9;
/// "Moves like a star" tolerance in units of the reference median link residual.
const NOISE_TOL: f64 = 5.0;
/// Longest ring of nearest-reference queries ([`knn_select`]).
const KNN_MAX: usize = if PSF_RING > NOISE_RING { PSF_RING } else { NOISE_RING };
/// Displacement of a fixed inertial direction that counts as "the stars move", pixels.
const STARS_MOVE_PX: f64 = 0.5;
/// Residual offset of star predictions that triggers the second assignment, pixels.
const OFFSET_MIN_PX: f64 = 0.25;
/// Fewest star-to-star links to measure an offset.
const OFFSET_MIN_STARS: usize = 3;
/// Smoothing gain of the motion-model velocities.
const VEL_GAIN: f64 = 0.5;
/// Smoothing gain of the residual and inertial-displacement averages.
const AVG_GAIN: f64 = 0.5;
/// Capacity of the gated pair list per cluster of capacity; a frame with more allowed pairs
/// falls back to the dense cost matrix (same result, slower).
const EDGES_PER_CLUSTER: usize = 32;
/// No component yet.
const NO_COMP: u32 = u32::MAX;

/// One entry of the hot-pixel map.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HotEntry {
    x: f64,
    y: f64,
    user: bool,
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

/// Eq. 9 with the gates: `(w_p dp + w_s ds) / (w_p + w_s)`, or infinity when
/// `dp > dp_gate` or `ds > ds_gate` (the pair can never be linked). Non-finite inputs are gated.
pub fn similarity(dp: f64, ds: f64, w_p: f64, w_s: f64, dp_gate: f64, ds_gate: f64) -> f64 {
    if !(dp.is_finite() && ds.is_finite()) || dp > dp_gate || ds > ds_gate {
        return f64::INFINITY;
    }
    let mu = (w_p * dp + w_s * ds) / (w_p + w_s);
    if mu.is_finite() {
        mu
    } else {
        f64::INFINITY
    }
}

/// Eq. 7-9 cost of linking a previous cluster of weighted size `s`, predicted at the first `nh`
/// of `h`, to the current cluster `c`: the nearer prediction, the absolute or relative size gate.
#[inline]
fn pair_cost(cfg: &TrackConfig, s: f64, h: &[[f64; 2]; 2], nh: usize, c: &Cluster) -> f64 {
    let cj = [c.x, c.y];
    let mut dp = f64::INFINITY;
    for hk in h.iter().take(nh) {
        dp = dp.min(dist(cj, *hk));
    }
    let ds = (c.weighted_size - s).abs();
    let ds_gate = cfg.ds_max.max(cfg.ds_rel_max * c.weighted_size.abs().max(s.abs()));
    similarity(dp, ds, cfg.w_p, cfg.w_s, cfg.dp_max_px, ds_gate)
}


/// Sort key of a ring entry: (value in `total_cmp` order, ring index) as one integer.
#[inline]
fn ring_key(v: f64, k: usize) -> u128 {
    ((total_order_bits(v) as u128) << 16) | (k & 0xffff) as u128
}

/// Short sort key of a ring entry: the top 48 of the 64 order bits of `ring_key`, then the
/// 16-bit index, in one `u64` (a sort of these is several times cheaper than one of `u128`).
#[inline]
fn short_key(v: f64, k: usize) -> u64 {
    (total_order_bits(v) & !0xffff) | (k & 0xffff) as u64
}

/// Sort short keys of entries of `ring` into the order of their full keys (`ring_key`).
///
/// Sorted short keys are in full order except within a run of equal top bits, which they order
/// by index instead of by the value's low bits: each such run (adjacent, and rare: values
/// within a relative 1e-11) is then sorted by the full key.
fn sort_short_keys(ring: &[[f64; 2]], keys: &mut [u64]) {
    keys.sort_unstable();
    let full = |c: u64| {
        let k = (c & 0xffff) as usize;
        ring_key(ring.get(k).map_or(f64::NAN, |e| e[0]), k)
    };
    let mut t = 1;
    while t < keys.len() {
        if keys[t - 1] >> 16 != keys[t] >> 16 {
            t += 1;
            continue;
        }
        let g0 = t - 1;
        let mut g1 = t + 1;
        while g1 < keys.len() && keys[g1] >> 16 == keys[g0] >> 16 {
            g1 += 1;
        }
        keys[g0..g1].sort_unstable_by_key(|&c| full(c));
        t = g1;
    }
}

/// [`sort_ring`] after `count` entries were written at ring positions `next0, next0 + 1, ...`
/// (modulo `cap`, the ring's capacity) into a ring whose sorted list `out` was valid before
/// (`out_ok`, and `out` as long as the ring was then, `prev_len`). The same list as a full sort:
/// the unwritten entries keep their keys and their order, so the new list is the merge of the
/// old one without the written positions and the sorted keys of the written ones. Falls back
/// to the full sort when the old list is not valid or every position was written.
#[allow(clippy::too_many_arguments)]
fn resort_ring(
    ring: &[[f64; 2]],
    cap: usize,
    next0: usize,
    count: usize,
    prev_len: usize,
    out_ok: bool,
    keys: &mut Vec<u64>,
    out: &mut Vec<(f64, u16)>,
    scratch: &mut Vec<(f64, u16)>,
) {
    let fits = ring.len() <= cap && cap <= 1 << 16 && keys.capacity() >= cap && scratch.capacity() >= ring.len();
    if !out_ok || out.len() != prev_len || count >= cap || !fits {
        sort_ring(ring, keys, out);
        return;
    }
    if count == 0 {
        return;
    }
    keys.clear();
    // `(next0 + t) % cap` by one conditional subtraction (t < count < cap): no division per entry.
    let n0 = next0 % cap;
    for t in 0..count {
        let k = if n0 + t >= cap { n0 + t - cap } else { n0 + t };
        if let Some(e) = ring.get(k) {
            keys.push(short_key(e[0], k));
        }
    }
    sort_short_keys(ring, keys);
    // Full key of the a-th new entry; past the end one above every key (they use 80 bits).
    let new_key = |a: usize| {
        keys.get(a).map_or(u128::MAX, |&c| {
            let j = (c & 0xffff) as usize;
            ring_key(ring.get(j).map_or(f64::NAN, |e| e[0]), j)
        })
    };
    scratch.clear();
    let (mut a, mut nk) = (0usize, new_key(0));
    for &(v, k) in out.iter() {
        // Position `k` was written when its distance after `next0` around the ring is below
        // `count`.
        let k = k as usize;
        let d = if k >= next0 { k - next0 } else { k + cap - next0 };
        if d < count {
            continue;
        }
        let key = ring_key(v, k);
        while nk <= key {
            let j = (keys[a] & 0xffff) as usize;
            scratch.push((ring[j][0], j as u16));
            a += 1;
            nk = new_key(a);
        }
        scratch.push((v, k as u16));
    }
    for &c in keys.get(a..).unwrap_or(&[]) {
        let j = (c & 0xffff) as usize;
        scratch.push((ring[j][0], j as u16));
    }
    core::mem::swap(out, scratch);
}

/// The ring's first coordinates with their ring index, sorted (value, then index).
///
/// The order is that of `f64::total_cmp` then the index, sorted as plain integers: the bits of
/// the value mapped so that unsigned order is `total_cmp` order, above the 16-bit index (short
/// keys, see [`sort_short_keys`]).
fn sort_ring(ring: &[[f64; 2]], keys: &mut Vec<u64>, out: &mut Vec<(f64, u16)>) {
    keys.clear();
    for (k, e) in ring.iter().enumerate().take(keys.capacity().min(1 << 16)) {
        keys.push(short_key(e[0], k));
    }
    sort_short_keys(ring, keys);
    out.clear();
    for &key in keys.iter() {
        let k = (key & 0xffff) as usize;
        if let (Some(e), true) = (ring.get(k), out.len() < out.capacity()) {
            out.push((e[0], k as u16));
        }
    }
}

/// Keep `(d, value())` among the `K` nearest so far (`best_d` ascending, `best_v` alongside):
/// an entry is taken only when strictly nearer than the `K`-th, so ties keep the earlier one.
/// `value` is evaluated only for an entry taken.
#[inline]
fn keep_nearest<const K: usize>(best_d: &mut [f64; K], best_v: &mut [f64; K], d: f64, value: impl FnOnce() -> f64) {
    if K == 0 || !(d < best_d[K - 1]) {
        return;
    }
    let mut k = K - 1;
    while k > 0 && best_d[k - 1] > d {
        best_d[k] = best_d[k - 1];
        best_v[k] = best_v[k - 1];
        k -= 1;
    }
    best_d[k] = d;
    best_v[k] = value();
}

/// The range of every entry of `sorted` (value-sorted, finite query `q`) whose distance
/// `|v - q|` is at most `dk`, that of the `k`-th nearest (the farthest when fewer; -inf when
/// none), and `dk`: every entry left out is strictly farther than `k` in it. `|v - q|` as
/// computed is monotone on either side of `q`, so the set is one contiguous range of `sorted`.
fn knn_range(sorted: &[(f64, u16)], q: f64, k: usize) -> (usize, usize, f64) {
    let d = |e: &(f64, u16)| (e.0 - q).abs();
    let pos = sorted.partition_point(|e| e.0 < q);
    let (mut lo, mut hi) = (pos, pos);
    let mut dk = f64::NEG_INFINITY;
    for _ in 0..k {
        let dl = if lo > 0 { d(&sorted[lo - 1]) } else { f64::INFINITY };
        let dr = if hi < sorted.len() { d(&sorted[hi]) } else { f64::INFINITY };
        if lo > 0 && (hi >= sorted.len() || dl <= dr) {
            lo -= 1;
            dk = dk.max(dl);
        } else if hi < sorted.len() {
            hi += 1;
            dk = dk.max(dr);
        } else {
            break;
        }
    }
    while lo > 0 && d(&sorted[lo - 1]) <= dk {
        lo -= 1;
    }
    while hi < sorted.len() && d(&sorted[hi]) <= dk {
        hi += 1;
    }
    (lo, hi, dk)
}

/// Ring indices of the `k` entries of `sorted` (value-sorted, finite query `q`) nearest to `q`,
/// ties in distance broken by the lower ring index (all entries when fewer): the set a scan of
/// the ring in index order keeps, taking an entry only when strictly nearer than the `k`-th kept.
/// Into `out` (at least `k` long), in no particular order; returns the count.
///
/// Of the range of [`knn_range`], every entry nearer than `dk` is in the set, and those at
/// exactly `dk` fill it up in index order: no sort of the candidates nor insertion by distance.
/// `sorted` is at most [`KNN_MAX`] long (a ring's sorted list).
fn knn_select(sorted: &[(f64, u16)], q: f64, k: usize, out: &mut [u16]) -> usize {
    let (lo, hi, dk) = knn_range(sorted, q, k);
    let nearer = |e: &(f64, u16)| (e.0 - q).abs() < dk;
    let range = sorted.get(lo..hi).unwrap_or(&[]);
    let mut n = 0;
    let mut n_tie = 0;
    for e in range {
        if nearer(e) {
            if let Some(slot) = out.get_mut(n) {
                *slot = e.1;
                n += 1;
            }
        } else {
            n_tie += 1;
        }
    }
    let need = k.saturating_sub(n);
    if n_tie <= need {
        for e in range.iter().filter(|e| !nearer(e)) {
            if let Some(slot) = out.get_mut(n) {
                *slot = e.1;
                n += 1;
            }
        }
        return n;
    }
    // More entries at `dk` than places: the lowest ring indices.
    let mut ties = [0u16; KNN_MAX];
    let mut nt = 0;
    for e in range.iter().filter(|e| !nearer(e)) {
        if let Some(slot) = ties.get_mut(nt) {
            *slot = e.1;
            nt += 1;
        }
    }
    ties[..nt].sort_unstable();
    for &t in ties[..nt].iter().take(need) {
        if let Some(slot) = out.get_mut(n) {
            *slot = t;
            n += 1;
        }
    }
    n
}

/// Bucket of `x` in the column index of [`Tracker::sort_columns`]: `(x - x0) * inv` rounded
/// down, within `0..=nb` (the cast saturates, NaN gives 0).
#[inline]
fn col_bucket_of(x: f64, x0: f64, inv: f64, nb: usize) -> usize {
    (((x - x0) * inv) as usize).min(nb)
}

/// Indices of the clusters with a finite centre, sorted by (x, index), into `out` (cleared; at
/// most the capacity of `keys`, `tmp` and `out`, which should hold every cluster). The keys are
/// integers: the bits of x mapped so that unsigned order is `total_cmp` order, above the index;
/// `tmp` is the radix sort's second buffer.
///
/// A comparison sort of a frame's ~160 keys mispredicts about every other comparison; here a
/// stable two-pass radix sort on a 16-bit prefix of the key's offset from the smallest (monotone
/// in the key, and spread over the frame's range) leaves the keys in order up to runs of equal
/// prefixes, which an insertion pass then sorts with a predictable branch per key.
pub fn clusters_by_x(clusters: &[Cluster], keys: &mut Vec<u128>, tmp: &mut Vec<u128>, out: &mut Vec<u32>) {
    keys.clear();
    let cap = keys.capacity().min(tmp.capacity()).min(out.capacity());
    for (j, c) in clusters.iter().enumerate() {
        if c.x.is_finite() && c.y.is_finite() && keys.len() < cap {
            keys.push(((total_order_bits(c.x) as u128) << 32) | j as u128);
        }
    }
    let n = keys.len();
    let x_of = |k: u128| (k >> 32) as u64;
    let lo = keys.iter().map(|&k| x_of(k)).min().unwrap_or(0);
    let hi = keys.iter().map(|&k| x_of(k)).max().unwrap_or(0);
    let shift = (64 - (hi - lo).leading_zeros()).saturating_sub(16);
    let prefix = |k: u128| ((x_of(k) - lo) >> shift) as usize;
    let mut hist = [[0u32; 256]; 2];
    for &k in keys.iter() {
        let p = prefix(k);
        hist[0][p & 0xff] += 1;
        hist[1][(p >> 8) & 0xff] += 1;
    }
    tmp.clear();
    tmp.resize(n, 0);
    let (mut src, mut dst) = (keys, tmp);
    for (b, h) in hist.iter().enumerate() {
        let digit = |k: u128| (prefix(k) >> (8 * b)) & 0xff;
        if src.first().is_none_or(|&k| h[digit(k)] as usize == n) {
            continue;
        }
        let mut pos = [0u32; 256];
        let mut acc = 0;
        for (p, &c) in pos.iter_mut().zip(h.iter()) {
            *p = acc;
            acc += c;
        }
        for &k in src.iter() {
            let p = &mut pos[digit(k)];
            if let Some(slot) = dst.get_mut(*p as usize) {
                *slot = k;
            }
            *p += 1;
        }
        core::mem::swap(&mut src, &mut dst);
    }
    for i in 1..n {
        let k = src[i];
        let mut m = i;
        while m > 0 && src[m - 1] > k {
            src[m] = src[m - 1];
            m -= 1;
        }
        src[m] = k;
    }
    out.clear();
    out.extend(src.iter().map(|&k| (k & 0xffff_ffff) as u32));
}

/// Median of the first `n` values of `buf` (reordered); NaN when empty.
pub(crate) fn median(buf: &mut [f64]) -> f64 {
    let n = buf.len();
    if n == 0 {
        return f64::NAN;
    }
    let mid = n / 2;
    buf.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let hi = buf[mid];
    if n % 2 == 1 {
        hi
    } else {
        let lo = buf[..mid].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lo + hi)
    }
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

    /// Seed the persistent hot-pixel map with the user's list (pixels). Replaces the entries of
    /// an earlier user list and keeps the learned ones; non-finite entries are skipped. Entries
    /// beyond the map's capacity are dropped (see [`Tracker::hot_map_len`]).
    pub fn set_user_hotspots(&mut self, xy_px: &[[f64; 2]]) {
        self.hot.retain(|e| !e.user);
        for p in xy_px {
            if !finite2(*p) {
                continue;
            }
            if self.hot.len() >= self.max_hot {
                break;
            }
            self.hot.push(HotEntry { x: p[0], y: p[1], user: true });
        }
        self.hot_by_x.clear();
        self.hot_by_x.extend(self.hot.iter().filter(|e| e.x.is_finite() && e.y.is_finite()).map(|e| [e.x, e.y]));
        self.hot_by_x.sort_unstable_by(|a, b| a[0].total_cmp(&b[0]));
        self.hot_gen = self.hot_gen.wrapping_add(1);
    }

    /// Entries in the hot-pixel map (user and learned).
    pub fn hot_map_len(&self) -> usize {
        self.hot.len()
    }

    /// Whether a pixel position is in the hot-pixel map.
    pub fn is_hot(&self, x_px: f64, y_px: f64) -> bool {
        if !(x_px.is_finite() && y_px.is_finite()) {
            return false;
        }
        let r = self.config.hot_radius_px;
        // Squared distances against the squared radius: no square root per entry.
        let r2 = r * r;
        // Only entries with x within `reach` of `x_px` are tested. Every entry outside has
        // |dx| > 1.005 r and |dx| > 1e-7 after rounding, so dx^2 > r2: it fails the test anyway.
        let reach = 1.01 * r + 1e-6 * (1.0 + x_px.abs());
        let (lo, hi) = (x_px - reach, x_px + reach);
        let a = self.hot_by_x.partition_point(|e| e[0] < lo);
        for e in self.hot_by_x.get(a..).unwrap_or(&[]) {
            if e[0] > hi {
                break;
            }
            let (dx, dy) = (e[0] - x_px, e[1] - y_px);
            if dx * dx + dy * dy <= r2 {
                return true;
            }
        }
        false
    }

    /// Add a learned entry unless one is already within the radius; false when the map is full.
    fn add_hot(&mut self, x: f64, y: f64) -> bool {
        if self.is_hot(x, y) {
            return true;
        }
        if self.hot.len() >= self.max_hot {
            return false;
        }
        self.hot.push(HotEntry { x, y, user: false });
        if x.is_finite() && y.is_finite() && self.hot_by_x.len() < self.hot_by_x.capacity() {
            let at = self.hot_by_x.partition_point(|e| e[0] < x);
            self.hot_by_x.insert(at, [x, y]);
        }
        self.hot_gen = self.hot_gen.wrapping_add(1);
        true
    }

    /// [`Tracker::is_hot`] of each cluster's centre appended to `out`. Remembered with the
    /// centres: an update of these clusters before the map changes again tests them once only.
    pub(crate) fn mark_hot(&mut self, clusters: &[Cluster], out: &mut Vec<bool>) {
        self.hot_marked.clear();
        for c in clusters {
            let hot = self.is_hot(c.x, c.y);
            out.push(hot);
            if self.hot_marked.len() < self.hot_marked.capacity() {
                self.hot_marked.push((c.x, c.y, hot));
            }
        }
        self.hot_marked_gen = self.hot_gen;
    }

    /// [`Tracker::is_hot`] of cluster `j` of the frame, from [`Tracker::mark_hot`] when it tested
    /// this centre against the map as it is now.
    #[inline]
    fn is_hot_cluster(&self, j: usize, c: &Cluster) -> bool {
        match self.hot_marked.get(j) {
            Some(&(x, y, hot)) if self.hot_marked_gen == self.hot_gen && x.to_bits() == c.x.to_bits() && y.to_bits() == c.y.to_bits() => hot,
            _ => self.is_hot(c.x, c.y),
        }
    }

    /// Shape of a non-star cluster against the learned PSF. Without a reference a single-pixel
    /// cluster counts as sharp; with undersampled optics (tiny star moments) nothing is said.
    fn shape_of(&self, c: &Cluster) -> Shape {
        let single = c.n_pixels <= 1;
        let m = if single { 0.0 } else { c.mxx + c.myy };
        let p = c.peak - c.background;
        if !(m.is_finite() && p.is_finite() && p > 0.0) {
            return if single { Shape::Sharp } else { Shape::Unknown };
        }
        let lp = p.ln();
        let lmax = lp + PSF_MAX_BRIGHTER.ln();
        // K nearest reference stars in ln peak among those not much brighter.
        let mut best_d = [f64::INFINITY; PSF_K];
        let mut best_m = [0.0f64; PSF_K];
        let sorted = self.psf_sorted_ok && self.psf_sorted.len() == self.psf.len();
        if sorted {
            // The median needs only the set of the K nearest (see knn_select).
            let lim = self.psf_sorted.partition_point(|e| e.0 <= lmax);
            let mut sel = [0u16; PSF_K];
            let n = knn_select(&self.psf_sorted[..lim], lp, PSF_K, &mut sel);
            for (slot, &k) in best_m.iter_mut().zip(&sel[..n]) {
                *slot = self.psf.get(k as usize).map_or(f64::NAN, |e| e[1]);
            }
            return self.shape_from_refs(m, single, &mut best_m[..n]);
        }
        let mut visit = |e: &[f64; 2]| {
            if e[0] > lmax {
                return;
            }
            keep_nearest(&mut best_d, &mut best_m, (e[0] - lp).abs(), || e[1]);
        };
        self.psf.iter().for_each(&mut visit);
        let n = best_d.iter().filter(|d| d.is_finite()).count();
        self.shape_from_refs(m, single, &mut best_m[..n])
    }

    /// The shape of [`Tracker::shape_of`] for moment `m` against the moments of the nearest
    /// reference stars (reordered).
    fn shape_from_refs(&self, m: f64, single: bool, refs: &mut [f64]) -> Shape {
        if refs.len() < PSF_MIN_REF {
            return if single { Shape::Sharp } else { Shape::Unknown };
        }
        let m_ref = median(refs);
        if !(m_ref >= PSF_MIN_MOMENT) {
            return Shape::Unknown;
        }
        if m < self.config.sharp_ratio * m_ref {
            Shape::Sharp
        } else if m >= self.config.psf_ratio * m_ref {
            Shape::PsfLike
        } else {
            Shape::Intermediate
        }
    }

    /// Learn the PSF from this frame's identified, clean stars.
    fn learn_psf(&mut self, clusters: &[Cluster], star: &[Option<u32>], n: usize) {
        let bad = dflags::SATURATED | dflags::ZERO_BORDER | dflags::IMAGE_BORDER | dflags::PARTIAL;
        let (next0, len0) = (self.psf_next, self.psf.len());
        let mut count = 0usize;
        for (j, c) in clusters.iter().enumerate().take(n) {
            if star.get(j).copied().flatten().is_none() || c.flags & bad != 0 {
                continue;
            }
            let m = c.mxx + c.myy;
            let p = c.peak - c.background;
            if !(m.is_finite() && m >= 0.0 && p.is_finite() && p > 0.0) {
                continue;
            }
            let e = [p.ln(), m];
            if self.psf.len() < PSF_RING {
                self.psf.push(e);
            } else if let Some(slot) = self.psf.get_mut(self.psf_next) {
                *slot = e;
            }
            self.psf_next = (self.psf_next + 1) % PSF_RING;
            count += 1;
        }
        resort_ring(&self.psf, PSF_RING, next0, count, len0, self.psf_sorted_ok, &mut self.sort_keys, &mut self.psf_sorted, &mut self.ring_scratch);
        self.psf_sorted_ok = true;
    }

    /// Expected link residual of a star-like object of weighted size `s` (median of the nearest
    /// identified stars in ln size; a fainter object's residual scaled up by the size ratio, as
    /// centroid noise grows like 1 / flux against a noise floor). `None` without references.
    #[cfg(test)]
    fn noise_ref(&self, s: f64) -> Option<f64> {
        self.noise_ref_ln(s, s.ln())
    }

    /// The reference noise of weighted size `s` with `ls == s.ln()` already computed.
    fn noise_ref_ln(&self, s: f64, ls: f64) -> Option<f64> {
        if !(s > 0.0 && s.is_finite()) {
            return None;
        }
        let mut best_d = [f64::INFINITY; NOISE_K];
        let mut best_r = [0.0f64; NOISE_K];
        // exp of a non-positive (or NaN) difference is at most 1 (exp is faithfully rounded,
        // exp(0) = 1), so `max(1.0)` gives 1 there: no call.
        let scaled = |e: &[f64; 2]| {
            let x = e[0] - ls;
            e[1] * if x > 0.0 { x.exp().max(1.0) } else { 1.0 }
        };
        let sorted = self.noise_sorted_ok && self.noise_sorted.len() == self.noise.len();
        let n = if sorted {
            // The median needs only the set of the K nearest (see knn_select).
            let mut sel = [0u16; NOISE_K];
            let n = knn_select(&self.noise_sorted, ls, NOISE_K, &mut sel);
            for (slot, &k) in best_r.iter_mut().zip(&sel[..n]) {
                *slot = self.noise.get(k as usize).map_or(f64::NAN, scaled);
            }
            n
        } else {
            self.noise.iter().for_each(|e| keep_nearest(&mut best_d, &mut best_r, (e[0] - ls).abs(), || scaled(e)));
            best_d.iter().filter(|d| d.is_finite()).count()
        };
        if n < PSF_MIN_REF {
            return None;
        }
        let r = median(&mut best_r[..n]);
        if r.is_finite() {
            Some(r)
        } else {
            None
        }
    }

    /// Predictions of every previous cluster for linking, with the star offset applied.
    fn build_hypotheses(&mut self, dt: f64) {
        self.hyp.clear();
        self.n_hyp.clear();
        let off = self.star_offset;
        for (i, p) in self.prev.iter().enumerate() {
            let prop = self.prop.get(i).copied().unwrap_or([f64::NAN; 2]);
            let prop_o = [prop[0] + off[0], prop[1] + off[1]];
            let mut h = [[f64::NAN; 2]; 2];
            let mut n = 0u8;
            match self.config.link {
                LinkMethod::Paper => {
                    // Eq. 7: c_prop for stars, c_prev otherwise.
                    let c = if p.star { prop } else { [p.x, p.y] };
                    if finite2(c) {
                        h[0] = c;
                        n = 1;
                    }
                }
                LinkMethod::MotionModel => {
                    if p.star && (!p.has_vel || p.inertial_static) {
                        if finite2(prop_o) {
                            h[0] = prop_o;
                            n = 1;
                        }
                    } else {
                        let (vi, vn) = if p.has_vel { (p.v_img, p.v_in) } else { ([0.0; 2], [0.0; 2]) };
                        let a = [p.x + vi[0] * dt, p.y + vi[1] * dt];
                        let b = [prop_o[0] + vn[0] * dt, prop_o[1] + vn[1] * dt];
                        if finite2(a) {
                            h[n as usize] = a;
                            n += 1;
                        }
                        if finite2(b) {
                            h[n as usize] = b;
                            n += 1;
                        }
                    }
                }
            }
            self.hyp.push(h);
            self.n_hyp.push(n);
        }
    }

    /// Eq. 7-9 costs of all (previous, current) pairs into `cost` (row-major m x n): the dense
    /// form, used when the gated pairs overflow their list.
    fn fill_costs(&mut self, clusters: &[Cluster], n: usize) {
        let m = self.prev.len();
        let cfg = &self.config;
        for i in 0..m {
            let (s, h, nh) = (self.prev[i].s, self.hyp[i], self.n_hyp[i] as usize);
            let row = &mut self.cost[i * n..(i + 1) * n];
            for (slot, c) in row.iter_mut().zip(clusters.iter()) {
                *slot = pair_cost(cfg, s, &h, nh, c);
            }
        }
    }

    /// The first `n` clusters with a finite centre into `col_by_x`, sorted by (x, index), and
    /// their centres into `col_xy`: once per frame for both linking passes ([`clusters_by_x`], or
    /// the caller's `x_order` when it holds valid indices). Then the bucket index of the x range
    /// (about one column per bucket), so that [`Tracker::fill_sparse`] finds the first column
    /// at or beyond an x without a binary search.
    fn sort_columns(&mut self, clusters: &[Cluster], n: usize, x_order: &[u32]) {
        if x_order.is_empty() || x_order.len() > n || x_order.iter().any(|&j| j as usize >= n) {
            let clusters = &clusters[..n.min(self.col_keys.capacity())];
            clusters_by_x(clusters, &mut self.col_keys, &mut self.col_keys_tmp, &mut self.col_by_x);
        } else {
            self.col_by_x.clear();
            self.col_by_x.extend_from_slice(&x_order[..x_order.len().min(self.col_by_x.capacity())]);
        }
        self.col_xy.clear();
        for &j in &self.col_by_x {
            let c = &clusters[j as usize];
            self.col_xy.push([c.x, c.y]);
        }
        let len = self.col_xy.len();
        let nb = len.min(self.col_bucket.len().saturating_sub(1));
        let (x0, x1) = match (self.col_xy.first(), self.col_xy.last()) {
            (Some(a), Some(b)) => (a[0], b[0]),
            _ => (0.0, 0.0),
        };
        let inv = nb as f64 / (x1 - x0);
        // A zero or non-finite width puts every column into bucket 0: a plain scan, still exact.
        let inv = if inv.is_finite() && inv > 0.0 { inv } else { 0.0 };
        (self.col_x0, self.col_inv_bw, self.col_nb) = (x0, inv, nb);
        // `bucket` is monotone in x (each rounding step is), so every column before
        // `col_bucket[bucket(x)]` lies below x: the lookup never skips a column at or beyond x.
        let mut b = 0usize;
        for (k, p) in self.col_xy.iter().enumerate() {
            let bk = col_bucket_of(p[0], x0, inv, nb);
            while b <= bk {
                self.col_bucket[b] = k as u32;
                b += 1;
            }
        }
        while b <= nb {
            self.col_bucket[b] = len as u32;
            b += 1;
        }
    }

    /// The pairs of finite eq. 9 cost, row by row, into `edge_*`: for each hypothesis only the
    /// current clusters within `dp_max_px` in x (from the bucket of its lower bound, then a
    /// short scan to the first column at or beyond it, as a binary search in the x-sorted list
    /// would find) and in y are examined, every pair outside can only be gated. The cost of a
    /// pair examined is [`pair_cost`], as in the dense matrix. False when the list is full.
    ///
    /// Needs the columns of [`Tracker::sort_columns`] for these clusters.
    fn fill_sparse(&mut self, clusters: &[Cluster], n: usize) -> bool {
        let m = self.prev.len();
        self.col_stamp[..n].fill(u32::MAX);
        self.edge_start.clear();
        self.edge_col.clear();
        self.edge_cost.clear();
        self.edge_start.push(0);
        let cfg = &self.config;
        let gate = cfg.dp_max_px;
        // Any pair with |dx| or |dy| beyond the gate has hypot > gate; the margin covers rounding.
        let w = gate + 1e-6 * gate.max(1.0);
        let (xy, by_x) = (&self.col_xy[..], &self.col_by_x[..]);
        let len = xy.len().min(by_x.len());
        let (x0, inv, nb) = (self.col_x0, self.col_inv_bw, self.col_nb);
        for i in 0..m {
            let (s, h, nh) = (self.prev[i].s, self.hyp[i], (self.n_hyp[i] as usize).min(2));
            for hk in h.iter().take(nh) {
                let (lo_x, hi_x) = (hk[0] - w, hk[0] + w);
                let b = col_bucket_of(lo_x, x0, inv, nb);
                let mut k = self.col_bucket.get(b).map_or(0, |&v| v as usize);
                while k < len && xy[k][0] < lo_x {
                    k += 1;
                }
                while k < len {
                    let p = xy[k];
                    if p[0] > hi_x {
                        break;
                    }
                    k += 1;
                    if (p[1] - hk[1]).abs() > w {
                        continue;
                    }
                    let j = by_x[k - 1];
                    let stamp = &mut self.col_stamp[j as usize];
                    if *stamp == i as u32 {
                        continue;
                    }
                    *stamp = i as u32;
                    let cost = pair_cost(cfg, s, &h, nh, &clusters[j as usize]);
                    if cost.is_finite() {
                        if self.edge_col.len() >= self.edge_col.capacity() {
                            return false;
                        }
                        self.edge_col.push(j);
                        self.edge_cost.push(cost);
                    }
                }
            }
            self.edge_start.push(self.edge_col.len() as u32);
        }
        true
    }

    /// Root of a node of the union-find, with path halving; bounded by the number of nodes.
    fn uf_find(&mut self, mut a: usize, n_nodes: usize) -> usize {
        for _ in 0..n_nodes {
            let p = self.uf_parent[a] as usize;
            if p == a {
                break;
            }
            let gp = self.uf_parent[p];
            self.uf_parent[a] = gp;
            a = gp as usize;
        }
        a
    }

    /// Optimal assignment of the gated pairs in `edge_*`, one connected component of the
    /// bipartite graph of allowed pairs at a time, into `row_to_col`; false on a solver error
    /// (every row left unlinked, as the dense solve does).
    ///
    /// Exactly the dense solve: the solver maximises the number of allowed pairs, then
    /// minimises their total cost. A matching of allowed pairs is the disjoint union of one
    /// matching per component (every allowed pair joins two nodes of the same component, and
    /// components share no node), its count and cost are the sums of theirs, and the choice in
    /// one component constrains no other. So a matching is optimal for the whole graph exactly
    /// when each of its parts is optimal for its component, and solving each component (its
    /// dense sub-matrix, gated entries infinite) gives the optimum of the dense problem (the
    /// same one when it is unique). A 1 x 1 component is its single pair.
    fn solve_sparse(&mut self, m: usize, n: usize) -> bool {
        for r in self.row_to_col.iter_mut().take(m) {
            *r = None;
        }
        // A row with a single pair, to a column no other row reaches, is a 1 x 1 component (most
        // of them in a star field): linked here. Only the other rows and their columns, whole
        // components of their own, go through the union-find and the numbering.
        self.col_deg[..n].fill(0);
        for &j in &self.edge_col {
            self.col_deg[j as usize] += 1;
        }
        self.act_rows.clear();
        for i in 0..m {
            let (a, b) = (self.edge_start[i] as usize, self.edge_start[i + 1] as usize);
            if b == a {
                continue;
            }
            if b == a + 1 && self.col_deg[self.edge_col[a] as usize] == 1 {
                self.row_to_col[i] = Some(self.edge_col[a]);
                continue;
            }
            self.act_rows.push(i as u32);
        }
        if self.act_rows.is_empty() {
            return true;
        }
        let n_nodes = m + n;
        // Only the nodes of these rows are set up, and only they are read below.
        for &i in &self.act_rows {
            let i = i as usize;
            self.uf_parent[i] = i as u32;
            self.comp_of[i] = NO_COMP;
            for e in self.edge_start[i] as usize..self.edge_start[i + 1] as usize {
                let node = m + self.edge_col[e] as usize;
                self.uf_parent[node] = node as u32;
                self.comp_of[node] = NO_COMP;
            }
        }
        for r in 0..self.act_rows.len() {
            let i = self.act_rows[r] as usize;
            let (a, b) = (self.edge_start[i] as usize, self.edge_start[i + 1] as usize);
            for e in a..b {
                let j = self.edge_col[e] as usize;
                let ra = self.uf_find(i, n_nodes);
                let rb = self.uf_find(m + j, n_nodes);
                if ra != rb {
                    self.uf_parent[rb] = ra as u32;
                }
            }
        }
        // Number the components by their roots, then each row and column within its component
        // (rows in index order, columns in the order their pairs come).
        self.comp_n_rows.clear();
        self.comp_n_cols.clear();
        for r in 0..self.act_rows.len() {
            let i = self.act_rows[r] as usize;
            // Every union hangs a column's root under a row's root, so the root of a component
            // is one of its rows; it holds the component's number (its own, too).
            let r = self.uf_find(i, n_nodes);
            if self.comp_of[r] == NO_COMP {
                self.comp_of[r] = self.comp_n_rows.len() as u32;
                self.comp_n_rows.push(0);
                self.comp_n_cols.push(0);
            }
            let c = self.comp_of[r];
            self.comp_of[i] = c;
            self.local_of[i] = self.comp_n_rows[c as usize];
            self.comp_n_rows[c as usize] += 1;
        }
        self.act_cols.clear();
        for &i in &self.act_rows {
            let i = i as usize;
            let (a, b) = (self.edge_start[i] as usize, self.edge_start[i + 1] as usize);
            let c = self.comp_of[i];
            for e in a..b {
                let node = m + self.edge_col[e] as usize;
                if self.comp_of[node] == NO_COMP {
                    self.comp_of[node] = c;
                    self.local_of[node] = self.comp_n_cols[c as usize];
                    self.comp_n_cols[c as usize] += 1;
                    self.act_cols.push(self.edge_col[e]);
                }
            }
        }
        // Counts to start offsets, then the rows and columns of each component in place.
        let n_comp = self.comp_n_rows.len();
        let (mut acc_r, mut acc_c) = (0u32, 0u32);
        for k in 0..n_comp {
            let (nr, nc) = (self.comp_n_rows[k], self.comp_n_cols[k]);
            self.comp_n_rows[k] = acc_r;
            self.comp_n_cols[k] = acc_c;
            acc_r += nr;
            acc_c += nc;
        }
        self.comp_n_rows.push(acc_r);
        self.comp_n_cols.push(acc_c);
        for &i in &self.act_rows {
            let i = i as usize;
            let c = self.comp_of[i] as usize;
            let slot = (self.comp_n_rows[c] + self.local_of[i]) as usize;
            self.comp_rows[slot] = i as u32;
        }
        for &j in &self.act_cols {
            let node = m + j as usize;
            let c = self.comp_of[node] as usize;
            let slot = (self.comp_n_cols[c] + self.local_of[node]) as usize;
            self.comp_cols[slot] = j;
        }
        for k in 0..n_comp {
            let (r0, r1) = (self.comp_n_rows[k] as usize, self.comp_n_rows[k + 1] as usize);
            let (c0, c1) = (self.comp_n_cols[k] as usize, self.comp_n_cols[k + 1] as usize);
            let (rc, cc) = (r1 - r0, c1 - c0);
            if rc == 1 && cc == 1 {
                let i = self.comp_rows[r0] as usize;
                self.row_to_col[i] = Some(self.comp_cols[c0]);
                continue;
            }
            let sub = &mut self.cost[..rc * cc];
            sub.fill(f64::INFINITY);
            for &i in &self.comp_rows[r0..r1] {
                let i = i as usize;
                let lr = self.local_of[i] as usize;
                let (a, b) = (self.edge_start[i] as usize, self.edge_start[i + 1] as usize);
                for e in a..b {
                    let lc = self.local_of[m + self.edge_col[e] as usize] as usize;
                    sub[lr * cc + lc] = self.edge_cost[e];
                }
            }
            if self.lap.solve(&self.cost[..rc * cc], rc, cc, &mut self.sub_out[..rc]).is_err() {
                for r in self.row_to_col.iter_mut().take(m) {
                    *r = None;
                }
                return false;
            }
            for a in 0..rc {
                if let Some(b) = self.sub_out[a] {
                    let i = self.comp_rows[r0 + a] as usize;
                    self.row_to_col[i] = Some(self.comp_cols[c0 + b as usize]);
                }
            }
        }
        true
    }

    /// Eq. 7-9 costs and the optimal assignment of the previous frame's `m` clusters to the `n`
    /// current ones into `row_to_col`: gated pairs and per-component solves, or the dense
    /// matrix when the pair list overflows; false on a solver error.
    fn link(&mut self, clusters: &[Cluster], m: usize, n: usize) -> bool {
        if self.fill_sparse(clusters, n) {
            self.solve_sparse(m, n)
        } else {
            self.fill_costs(clusters, n);
            self.solve(m, n)
        }
    }

    /// Solve the assignment of `m x n` costs into `row_to_col`; false on a solver error.
    fn solve(&mut self, m: usize, n: usize) -> bool {
        let ok = self
            .lap
            .solve(&self.cost[..m * n], m, n, &mut self.row_to_col[..m])
            .is_ok();
        if !ok {
            for r in self.row_to_col.iter_mut().take(m) {
                *r = None;
            }
        }
        ok
    }

    /// Median offset of linked stars from their predictions (no offset); count of pairs.
    fn measure_star_offset(&mut self, clusters: &[Cluster], star: &[Option<u32>], m: usize) -> usize {
        self.scratch_x.clear();
        self.scratch_y.clear();
        for i in 0..m {
            let Some(j) = self.row_to_col[i] else { continue };
            let j = j as usize;
            let (Some(p), Some(c)) = (self.prev.get(i), clusters.get(j)) else { continue };
            if !p.star || star.get(j).copied().flatten().is_none() {
                continue;
            }
            let pr = self.prop[i];
            if !finite2(pr) || self.scratch_x.len() >= self.scratch_x.capacity() {
                continue;
            }
            self.scratch_x.push(c.x - pr[0]);
            self.scratch_y.push(c.y - pr[1]);
        }
        let k = self.scratch_x.len();
        if k >= OFFSET_MIN_STARS {
            self.star_offset = [median(&mut self.scratch_x), median(&mut self.scratch_y)];
        }
        k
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
        let is_star = |j: usize| star.get(j).copied().flatten().is_some();
        let cam = frame.camera;
        let q = frame.q_cam_from_j2000;
        let q_ok = q.coords.iter().all(|v| v.is_finite());
        let dt = frame.t_j2000_s - self.prev_t;
        let m = if self.has_prev && q_ok && dt.is_finite() && dt > 0.0 { self.prev.len() } else { 0 };
        let robust = self.config.link == LinkMethod::MotionModel;

        // Eq. 5-6: previous centres as fixed inertial directions, seen with this frame's attitude.
        let q_rel = if m > 0 { q * self.prev_q.inverse() } else { Quat::identity() };
        // The previous frame unprojected its centres already; only another camera redoes it.
        let same_camera = self.prev_camera.as_ref() == Some(cam);
        self.prop.clear();
        for p in self.prev.iter().take(m) {
            let r = if same_camera {
                p.u_ok.then_some(p.u)
            } else {
                cam.unproject_checked(&Vec2::new(p.x, p.y))
            };
            let pr = r.and_then(|r| cam.project(&(q_rel * r))).map(|v| [v.x, v.y]).unwrap_or([f64::NAN; 2]);
            self.prop.push(pr);
        }

        self.learn_psf(clusters, star, n);
        // ln of each weighted size, once per frame (noise ring, faint test, reference noise).
        self.ln_size.clear();
        self.ln_size.extend(clusters.iter().map(|c| c.weighted_size.ln()));

        // Assignment (rows: previous clusters, columns: current clusters). Only the first m rows
        // and n columns are read: clearing the whole capacity costs cache lines every frame.
        for r in self.row_to_col.iter_mut().take(m) {
            *r = None;
        }
        self.star_offset = [0.0, 0.0];
        if m > 0 && n > 0 {
            self.sort_columns(clusters, n, x_order);
            self.build_hypotheses(dt);
            if !self.link(clusters, m, n) {
                stats.overflow = true;
            }
            if robust {
                let star_pairs = self.measure_star_offset(clusters, star, m);
                if star_pairs >= OFFSET_MIN_STARS && norm2(self.star_offset[0], self.star_offset[1]) > OFFSET_MIN_PX {
                    self.build_hypotheses(dt);
                    if !self.link(clusters, m, n) {
                        stats.overflow = true;
                    }
                } else if star_pairs < OFFSET_MIN_STARS {
                    self.star_offset = [0.0, 0.0];
                }
                if self.config.dp_fast_px > self.config.dp_max_px {
                    self.fast_pass(clusters, star, m, n);
                }
            }
        }
        for c in self.col_to_row.iter_mut().take(n) {
            *c = None;
        }
        for i in 0..m {
            if let Some(j) = self.row_to_col[i] {
                if let Some(slot) = self.col_to_row.get_mut(j as usize) {
                    *slot = Some(i as u32);
                }
            }
        }
        let off = self.star_offset;
        stats.star_offset_px = off;

        // Residuals of linked stars around their corrected prediction: the noise floor of
        // "moves like a star", per frame and, for the same star in both frames, learned
        // against flux.
        self.scratch_x.clear();
        let bad = dflags::SATURATED | dflags::ZERO_BORDER | dflags::IMAGE_BORDER | dflags::PARTIAL;
        let (next0, len0) = (self.noise_next, self.noise.len());
        let mut count = 0usize;
        for (j, c) in clusters.iter().enumerate().take(n) {
            let Some(i) = self.col_to_row[j] else { continue };
            let i = i as usize;
            if !(self.prev[i].star && is_star(j)) {
                continue;
            }
            let pr = self.prop[i];
            if !finite2(pr) {
                continue;
            }
            let r = dist([c.x, c.y], [pr[0] + off[0], pr[1] + off[1]]);
            if self.scratch_x.len() < self.scratch_x.capacity() {
                self.scratch_x.push(r);
            }
            let same = self.prev[i].star_id.is_some() && self.prev[i].star_id == star.get(j).copied().flatten();
            if same && c.flags & bad == 0 && c.weighted_size > 0.0 && r.is_finite() {
                let e = [self.ln_size[j], r];
                if self.noise.len() < NOISE_RING {
                    self.noise.push(e);
                } else if let Some(slot) = self.noise.get_mut(self.noise_next) {
                    *slot = e;
                }
                self.noise_next = (self.noise_next + 1) % NOISE_RING;
                count += 1;
            }
        }
        resort_ring(&self.noise, NOISE_RING, next0, count, len0, self.noise_sorted_ok, &mut self.sort_keys, &mut self.noise_sorted, &mut self.ring_scratch);
        self.noise_sorted_ok = true;
        let star_resid = if self.scratch_x.is_empty() { 0.0 } else { median(&mut self.scratch_x) };
        stats.star_resid_px = star_resid;
        // Median ln weighted size of recently identified stars: below it a cluster is "faint".
        // The ring's values are in `noise_sorted`, in order (no NaN: logarithms of positive
        // sizes), so the median is read there, as `median` of them would compute it.
        let ln_s_median = if self.noise.len() >= PSF_MIN_REF && self.noise_sorted.len() == self.noise.len() {
            let (v, mid) = (&self.noise_sorted, self.noise_sorted.len() / 2);
            if v.len() % 2 == 1 {
                v[mid].0
            } else {
                0.5 * (v[mid - 1].0 + v[mid].0)
            }
        } else if self.noise.len() >= PSF_MIN_REF {
            self.scratch_y.clear();
            self.scratch_y.extend(self.noise.iter().map(|e| e[0]).take(self.scratch_y.capacity()));
            median(&mut self.scratch_y)
        } else {
            f64::INFINITY
        };

        // Per-cluster state.
        self.cur.clear();
        self.tracks.clear();
        let cfg = self.config.clone();
        for (j, c) in clusters.iter().enumerate().take(n) {
            let cj = [c.x, c.y];
            let st_j = is_star(j);
            let shape = if st_j { Shape::Unknown } else { self.shape_of(c) };
            let star_id = star.get(j).copied().flatten();
            let (u, u_ok) = match dirs.get(j) {
                Some(&d) => d,
                None => cam.unproject_with_status(&Vec2::new(c.x, c.y)),
            };
            let mut s = State { x: c.x, y: c.y, u, u_ok, s: c.weighted_size, star: st_j, star_id, ..State::default() };
            let faint = !(c.weighted_size > 0.0 && self.ln_size[j] >= ln_s_median);
            let mut t = ClusterTrack { shape, faint, ..ClusterTrack::default() };
            let mut moving_now = false;
            match self.col_to_row[j] {
                Some(i) => {
                    let iu = i as usize;
                    let p = self.prev[iu];
                    t.track_id = p.track_id;
                    t.prev = Some(i);
                    // Eq. 10: running average of the image velocity over the N linked frames.
                    let d = [c.x - p.x, c.y - p.y];
                    let nprev = p.n_linked as f64;
                    t.n_linked = p.n_linked.saturating_add(1);
                    t.velocity_px_s = [
                        (nprev * p.velocity_px_s[0] + d[0] / dt) / (nprev + 1.0),
                        (nprev * p.velocity_px_s[1] + d[1] / dt) / (nprev + 1.0),
                    ];
                    // Eq. 11.
                    let dn = norm2(d[0], d[1]);
                    t.dp_px = dn;
                    let pr = self.prop[iu];
                    let star_at = if finite2(pr) { [pr[0] + off[0], pr[1] + off[1]] } else { [p.x, p.y] };
                    let a = [star_at[0] - p.x, star_at[1] - p.y];
                    let dpi = dist(cj, star_at);
                    t.dp_inertial_px = dpi;

                    // Motion model: residual of the prediction made before this frame, then update.
                    if p.has_vel {
                        let pi = [p.x + p.v_img[0] * dt, p.y + p.v_img[1] * dt];
                        let pn = [star_at[0] + p.v_in[0] * dt, star_at[1] + p.v_in[1] * dt];
                        let r = dist(cj, pi).min(dist(cj, pn));
                        s.resid = if p.has_resid { (1.0 - AVG_GAIN) * p.resid + AVG_GAIN * r } else { r };
                        s.has_resid = true;
                    }
                    let inst_img = [d[0] / dt, d[1] / dt];
                    let inst_in = [(c.x - star_at[0]) / dt, (c.y - star_at[1]) / dt];
                    if p.has_vel {
                        for k in 0..2 {
                            s.v_img[k] = p.v_img[k] + VEL_GAIN * (inst_img[k] - p.v_img[k]);
                            s.v_in[k] = p.v_in[k] + VEL_GAIN * (inst_in[k] - p.v_in[k]);
                        }
                    } else {
                        s.v_img = inst_img;
                        s.v_in = inst_in;
                    }
                    s.has_vel = true;
                    t.motion_px_s = s.v_img;
                    t.motion_inertial_px_s = s.v_in;
                    t.resid_px = if s.has_resid { s.resid } else { 0.0 };

                    // Moves like a star?
                    s.n_in = p.n_in.saturating_add(1);
                    s.inertial_avg = if p.n_in == 0 { dpi } else { (1.0 - AVG_GAIN) * p.inertial_avg + AVG_GAIN * dpi };
                    // An identified star is never `inertial_static` (nor a target candidate):
                    // its reference noise is not needed.
                    let noise = if st_j { None } else { self.noise_ref_ln(c.weighted_size, self.ln_size[j]) };
                    t.noise_px = noise.unwrap_or(0.0);
                    let noise_tol = match noise {
                        Some(r) => NOISE_TOL * r,
                        None => 3.0 * star_resid,
                    };
                    t.inertial_static = !st_j && s.inertial_avg < cfg.inertial_tol_px.max(noise_tol);
                    t.prev_star = p.star;
                    t.prev_size = p.s;

                    // Hot-pixel evidence.
                    let is_static = dn <= cfg.static_tol_px;
                    s.hot_latched = p.hot_latched;
                    if is_static {
                        t.static_run = p.static_run.saturating_add(1);
                        t.moved_frames = p.moved_frames;
                        let jitter = if p.has_da {
                            let r = [(d[0] - a[0]) - p.da[0], (d[1] - a[1]) - p.da[1]];
                            norm2(r[0], r[1])
                        } else {
                            0.0
                        };
                        let stars_move = norm2(a[0], a[1]) >= STARS_MOVE_PX;
                        s.hot_score = match shape {
                            Shape::Sharp => p.hot_score + 2.0,
                            Shape::PsfLike => 0.0,
                            Shape::Intermediate if stars_move || jitter >= cfg.jitter_min_px => p.hot_score + 1.0,
                            _ => p.hot_score,
                        };
                    } else {
                        t.static_run = 0;
                        t.moved_frames = p.moved_frames.saturating_add(1);
                        s.hot_score = 0.0;
                        moving_now = dn > 4.0 * cfg.static_tol_px && t.moved_frames >= 2;
                        if moving_now {
                            s.hot_latched = false;
                        }
                    }
                    s.has_da = true;
                    s.da = [d[0] - a[0], d[1] - a[1]];

                    match cfg.hotspot_method {
                        HotspotMethod::Velocity => {
                            let v = norm2(t.velocity_px_s[0], t.velocity_px_s[1]);
                            if t.n_linked > cfg.n_min && v < cfg.v_min_px_s {
                                s.hot_latched = true;
                                if !self.add_hot(c.x, c.y) {
                                    stats.hot_overflow = true;
                                }
                            }
                        }
                        HotspotMethod::Evidence => {
                            if !st_j && is_static && t.static_run >= 2 && s.hot_score >= cfg.hot_evidence {
                                s.hot_latched = true;
                                if !self.add_hot(c.x, c.y) {
                                    stats.hot_overflow = true;
                                }
                            }
                        }
                        HotspotMethod::UserListOnly => {}
                    }
                    t.hot_suspect = (is_static && shape != Shape::PsfLike) || s.hot_score > 0.0;
                    stats.n_linked += 1;
                }
                None => {
                    t.track_id = self.next_id;
                    self.next_id = self.next_id.checked_add(1).unwrap_or(1);
                }
            }
            let on_map = self.is_hot_cluster(j, c);
            t.hot = match cfg.link {
                // A moving track passing over a map entry is not a hot pixel (robust only).
                LinkMethod::MotionModel => (on_map || s.hot_latched) && !moving_now,
                LinkMethod::Paper => on_map || s.hot_latched,
            };
            if cfg.hotspot_method == HotspotMethod::UserListOnly {
                t.hot = on_map && !(robust && moving_now);
            }
            if t.hot {
                t.hot_suspect = false;
                stats.n_hot += 1;
            }
            (s.track_id, s.n_linked, s.velocity_px_s) = (t.track_id, t.n_linked, t.velocity_px_s);
            (s.static_run, s.moved_frames) = (t.static_run, t.moved_frames);
            (s.inertial_static, s.hot) = (t.inertial_static, t.hot);
            self.cur.push(s);
            self.tracks.push(t);
        }

        stats.n_hot_map = self.hot.len() as u32;
        core::mem::swap(&mut self.prev, &mut self.cur);
        // `tracks` describes the frame just processed; what the next frame needs of it is in
        // `prev`.
        if q_ok && frame.t_j2000_s.is_finite() {
            self.has_prev = true;
            self.prev_q = *q;
            self.prev_t = frame.t_j2000_s;
            if self.prev_camera.as_ref() != Some(cam) {
                self.prev_camera = Some(cam.clone());
            }
        } else {
            self.has_prev = false;
        }
        stats
    }

    /// Second chance for unlinked non-star clusters: previous centre, wide gate `dp_fast_px`.
    fn fast_pass(&mut self, clusters: &[Cluster], star: &[Option<u32>], m: usize, n: usize) {
        for c in self.col_to_row.iter_mut().take(n) {
            *c = None;
        }
        for i in 0..m {
            if let Some(j) = self.row_to_col[i] {
                if let Some(slot) = self.col_to_row.get_mut(j as usize) {
                    *slot = Some(i as u32);
                }
            }
        }
        self.fast_rows.clear();
        self.fast_cols.clear();
        for i in 0..m {
            let p = &self.prev[i];
            if self.row_to_col[i].is_none() && !p.star && !(p.hot || p.inertial_static) {
                self.fast_rows.push(i as u32);
            }
        }
        for j in 0..n {
            if self.col_to_row[j].is_none() && star.get(j).copied().flatten().is_none() {
                self.fast_cols.push(j as u32);
            }
        }
        let (fm, fn_) = (self.fast_rows.len(), self.fast_cols.len());
        if fm == 0 || fn_ == 0 {
            return;
        }
        let cfg = &self.config;
        for (a, &i) in self.fast_rows.iter().enumerate() {
            let p = self.prev[i as usize];
            for (b, &j) in self.fast_cols.iter().enumerate() {
                let c = &clusters[j as usize];
                let dp = dist([c.x, c.y], [p.x, p.y]);
                let ds = (c.weighted_size - p.s).abs();
                let ds_gate = cfg.ds_max.max(cfg.ds_rel_max * c.weighted_size.abs().max(p.s.abs()));
                self.cost[a * fn_ + b] = similarity(dp, ds, cfg.w_p, cfg.w_s, cfg.dp_fast_px, ds_gate);
            }
        }
        if self.lap.solve(&self.cost[..fm * fn_], fm, fn_, &mut self.fast_out[..fm]).is_err() {
            return;
        }
        for a in 0..fm {
            if let Some(b) = self.fast_out[a] {
                let i = self.fast_rows[a] as usize;
                if let Some(&j) = self.fast_cols.get(b as usize) {
                    self.row_to_col[i] = Some(j);
                }
            }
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

/// Synthetic multi-frame scenes for the tracking and target tests: catalog stars seen through a
/// commanded attitude with jitter and telemetry noise, a target, hot pixels, intruders, cosmic
/// rays. Deterministic (a hand-written LCG).
#[cfg(test)]
pub(crate) mod sim {
    use super::*;
    use crate::Vec3;

    /// 64-bit linear congruential generator (Knuth's MMIX constants).
    pub struct Lcg(pub u64);

    impl Lcg {
        /// Uniform in [0, 1).
        pub fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        /// Standard normal (Box-Muller).
        pub fn gauss(&mut self) -> f64 {
            let u1 = self.uniform().max(1e-300);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (2.0 * core::f64::consts::PI * u2).cos()
        }
    }

    /// Background level of every synthetic cluster, intensity.
    pub const BG: f64 = 0.02;
    /// Peak-to-flux ratio of a PSF-sampled cluster.
    pub const PSF_PEAK: f64 = 0.18;
    /// `mxx + myy` of a PSF-sampled cluster (sigma ~0.85 px after thresholding), px^2.
    pub const PSF_M: f64 = 1.3;

    /// A cluster with the given centre, weighted size, pixel count, `mxx + myy` and peak ratio.
    pub fn cluster(x: f64, y: f64, s: f64, n_pixels: u32, m: f64, peak_ratio: f64) -> Cluster {
        Cluster {
            x,
            y,
            weighted_size: s,
            n_pixels,
            peak: BG + peak_ratio * s,
            mxx: 0.5 * m,
            myy: 0.5 * m,
            mxy: 0.0,
            bbox: [0; 4],
            background: BG,
            flags: 0,
        }
    }

    /// A star- or target-like (PSF-sampled) cluster.
    pub fn psf_cluster(x: f64, y: f64, s: f64) -> Cluster {
        cluster(x, y, s, 12, PSF_M, PSF_PEAK)
    }

    /// Camera attitude turned by `angle` about the camera y axis (image x motion).
    pub fn rot_y(angle: f64) -> Quat {
        Quat::from_axis_angle(&Vec3::y_axis(), angle)
    }

    /// A moving object given by its image position under the commanded attitude per frame.
    pub type Path = Box<dyn Fn(usize) -> Option<[f64; 2]>>;

    /// Scene parameters.
    pub struct Scene {
        pub n_frames: usize,
        pub dt_s: f64,
        /// Commanded rotation per frame about camera y, rad (0: inertial pointing).
        pub omega_rad: f64,
        /// True attitude jitter per axis (white), pixels.
        pub jitter_px: f64,
        /// Attitude telemetry noise per axis (white), pixels.
        pub telemetry_px: f64,
        /// Centroid noise of PSF clusters, pixels.
        pub centroid_px: f64,
        pub n_stars: usize,
        pub unidentified_frac: f64,
        /// Chance per frame that star identification misses a catalogued star.
        pub flicker: f64,
        pub target: Option<Path>,
        pub target_s: f64,
        pub target_m: f64,
        /// `mxx + myy` of stars and intruders (the optics' PSF), px^2.
        pub psf_m: f64,
        /// Hot pixels: position, pixel count, `mxx + myy`.
        pub hot: Vec<([f64; 2], u32, f64)>,
        pub intruders: Vec<Path>,
        pub cosmic_per_frame: usize,
        /// A catalog star passes through the target at this frame (0.8 px aside in x).
        pub merge_at: Option<usize>,
        /// Magnitude of that star (weighted size 20 at mag 4).
        pub merge_mag: f64,
        pub seed: u64,
    }

    impl Default for Scene {
        fn default() -> Self {
            Self {
                n_frames: 30,
                dt_s: 30.0,
                omega_rad: 1.8f64.to_radians(),
                jitter_px: 0.0,
                telemetry_px: 0.03,
                centroid_px: 0.03,
                n_stars: 160,
                unidentified_frac: 0.1,
                flicker: 0.0,
                target: None,
                target_s: 30.0,
                target_m: PSF_M,
                psf_m: PSF_M,
                hot: Vec::new(),
                intruders: Vec::new(),
                cosmic_per_frame: 1,
                merge_at: None,
                merge_mag: 5.0,
                seed: 1,
            }
        }
    }

    /// One rendered frame.
    pub struct Frame {
        pub clusters: Vec<Cluster>,
        pub star: Vec<Option<u32>>,
        pub star_mag: Vec<f64>,
        pub q_meas: Quat,
        pub t: f64,
        /// Index of the target's cluster, and its true position.
        pub target: Option<usize>,
        pub target_px: Option<[f64; 2]>,
        /// Indices of the hot-pixel clusters.
        pub hot: Vec<usize>,
        /// Indices of intruder clusters.
        pub intruders: Vec<usize>,
    }

    /// Render the scene with the VBS camera.
    pub fn render(sc: &Scene) -> Vec<Frame> {
        let cam = CameraModel::vbs();
        let mut rng = Lcg(sc.seed);
        // Stars in a band swept by the boresight: longitude about camera y, latitude out of it.
        let span = sc.omega_rad * sc.n_frames as f64;
        let mut stars = Vec::new();
        for k in 0..sc.n_stars {
            let lon = -0.2 + (span + 0.4) * rng.uniform();
            let lat = (rng.uniform() - 0.5) * 0.28;
            let r = Vec3::new(lon.sin() * lat.cos(), lat.sin(), lon.cos() * lat.cos());
            let mag = 3.0 + 4.5 * rng.uniform();
            let ident = rng.uniform() >= sc.unidentified_frac;
            stars.push((r, mag, ident, k as u32));
        }
        let q_cmd = |k: usize| rot_y(-sc.omega_rad * k as f64);
        let small = |rng: &mut Lcg, px: f64| {
            let a = px / cam.fx;
            Quat::from_scaled_axis(Vec3::new(a * rng.gauss(), a * rng.gauss(), 0.0))
        };
        let to_true = |q_true: &Quat, qc: &Quat, p: [f64; 2]| -> Option<[f64; 2]> {
            let r = qc.inverse() * cam.unproject(&Vec2::new(p[0], p[1]));
            let v = cam.project(&(q_true * r))?;
            if cam.in_image(&v, 3.0) {
                Some([v.x, v.y])
            } else {
                None
            }
        };
        // The merge star: on the target's direction at `merge_at`, 0.8 px aside.
        if let (Some(km), Some(path)) = (sc.merge_at, sc.target.as_ref()) {
            if let Some(p) = path(km) {
                let r = q_cmd(km).inverse() * cam.unproject(&Vec2::new(p[0] + 0.8, p[1]));
                stars.push((r, sc.merge_mag, true, sc.n_stars as u32));
            }
        }
        let mut frames = Vec::new();
        for k in 0..sc.n_frames {
            let qc = q_cmd(k);
            let q_true = small(&mut rng, sc.jitter_px) * qc;
            let q_meas = small(&mut rng, sc.telemetry_px) * q_true;
            let mut f = Frame {
                clusters: Vec::new(),
                star: Vec::new(),
                star_mag: Vec::new(),
                q_meas,
                t: 1.0e8 + sc.dt_s * k as f64,
                target: None,
                target_px: None,
                hot: Vec::new(),
                intruders: Vec::new(),
            };
            let target_px = sc.target.as_ref().and_then(|p| p(k)).and_then(|p| to_true(&q_true, &qc, p));
            let mut merged_into: Option<usize> = None;
            for (r, mag, ident, id) in stars.iter() {
                let Some(v) = cam.project(&(q_true * r)) else { continue };
                if !cam.in_image(&v, 3.0) {
                    continue;
                }
                let s = 20.0 * 10f64.powf(-0.4 * (mag - 4.0));
                let (x, y) = (v.x + sc.centroid_px * rng.gauss(), v.y + sc.centroid_px * rng.gauss());
                if let Some(tp) = target_px {
                    if (x - tp[0]).hypot(y - tp[1]) < 2.5 && merged_into.is_none() {
                        // Star and target merge into one cluster; star identification marks it
                        // when its centre is within a 1.5 px match radius of the star.
                        let st = sc.target_s;
                        let c = psf_cluster((st * tp[0] + s * x) / (st + s), (st * tp[1] + s * y) / (st + s), st + s);
                        let marked = *ident && (c.x - x).hypot(c.y - y) <= 1.5;
                        merged_into = Some(f.clusters.len());
                        f.clusters.push(c);
                        f.star.push(if marked { Some(*id) } else { None });
                        f.star_mag.push(if marked { *mag } else { f64::NAN });
                        continue;
                    }
                }
                f.clusters.push(cluster(x, y, s * (1.0 + 0.03 * rng.gauss()), 12, sc.psf_m, PSF_PEAK));
                let found = *ident && rng.uniform() >= sc.flicker;
                f.star.push(if found { Some(*id) } else { None });
                f.star_mag.push(if found { *mag } else { f64::NAN });
            }
            if let Some(tp) = target_px {
                f.target_px = Some(tp);
                if let Some(j) = merged_into {
                    f.target = Some(j);
                } else {
                    let mut c = psf_cluster(
                        tp[0] + sc.centroid_px * rng.gauss(),
                        tp[1] + sc.centroid_px * rng.gauss(),
                        sc.target_s * (1.0 + 0.03 * rng.gauss()),
                    );
                    c.mxx = 0.5 * sc.target_m;
                    c.myy = 0.5 * sc.target_m;
                    f.target = Some(f.clusters.len());
                    f.clusters.push(c);
                    f.star.push(None);
                    f.star_mag.push(f64::NAN);
                }
            }
            for (p, npx, m) in sc.hot.iter() {
                f.hot.push(f.clusters.len());
                let mut c = cluster(p[0] + 0.002 * rng.gauss(), p[1] + 0.002 * rng.gauss(), 0.5, *npx, *m, 1.0 / *npx as f64);
                c.weighted_size = 0.5 * (1.0 + 0.02 * rng.gauss());
                f.clusters.push(c);
                f.star.push(None);
                f.star_mag.push(f64::NAN);
            }
            for path in sc.intruders.iter() {
                if let Some(p) = path(k).and_then(|p| to_true(&q_true, &qc, p)) {
                    f.intruders.push(f.clusters.len());
                    f.clusters.push(cluster(p[0] + sc.centroid_px * rng.gauss(), p[1] + sc.centroid_px * rng.gauss(), 20.0, 12, sc.psf_m, PSF_PEAK));
                    f.star.push(None);
                    f.star_mag.push(f64::NAN);
                }
            }
            for _ in 0..sc.cosmic_per_frame {
                let x = 5.0 + 740.0 * rng.uniform();
                let y = 5.0 + 570.0 * rng.uniform();
                f.clusters.push(cluster(x, y, 1.5, 3, 0.67, 0.5));
                f.star.push(None);
                f.star_mag.push(f64::NAN);
            }
            frames.push(f);
        }
        frames
    }
}

#[cfg(test)]
mod tests {
    use super::sim::*;
    use super::*;
    use crate::Vec3;

    fn frame<'a>(c: &'a [Cluster], star: &'a [Option<u32>], q: &'a Quat, t: f64, cam: &'a CameraModel) -> TrackFrame<'a> {
        TrackFrame { clusters: c, star, q_cam_from_j2000: q, t_j2000_s: t, camera: cam }
    }

    /// Independent pinhole-plus-distortion projection of a camera-frame direction (spec model).
    fn project_ref(cam: &CameraModel, r: &Vec3) -> [f64; 2] {
        let (xu, yu) = (cam.fx * r.x / r.z, cam.fy * r.y / r.z);
        let r2 = xu * xu + yu * yu;
        let k = 1.0 + cam.radial[0] * r2;
        [cam.cx + xu * k, cam.cy + yu * k]
    }

    #[test]
    fn test_clusters_by_x_equals_a_sort_of_the_keys() {
        let mut s: u64 = 0x2545_f491_4f6c_dd1d;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        let special = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.0, -0.0, -3.5, 751.5, 1e-300, 396.0];
        for round in 0..200 {
            let n = [0, 1, 2, 7, 160, 300][round % 6];
            let clusters: Vec<Cluster> = (0..n)
                .map(|_| {
                    let r = next();
                    let x = match r % 8 {
                        0 => special[(r >> 8) as usize % special.len()],
                        // Ties in x, and keys differing in one low byte only.
                        1 => 100.0 + ((r >> 8) % 4) as f64,
                        2 => f64::from_bits(0x4079_0000_0000_0000 | ((r >> 8) & 0xff)),
                        _ => -1.0 + 754.0 * ((r >> 11) as f64 / (1u64 << 53) as f64),
                    };
                    let y = if r % 29 == 0 { f64::NAN } else { 1.0 };
                    Cluster { x, y, ..Cluster::default() }
                })
                .collect();
            // A capacity below the count exercises the cut.
            for cap in [n.max(1), (n / 2).max(1)] {
                // Reference: the first `cap` finite clusters, sorted by (x total order, index).
                let mut want: Vec<(u64, usize)> = (0..n)
                    .filter(|&j| clusters[j].x.is_finite() && clusters[j].y.is_finite())
                    .take(cap)
                    .map(|j| (total_order_bits(clusters[j].x), j))
                    .collect();
                want.sort_unstable();
                let want: Vec<u32> = want.into_iter().map(|(_, j)| j as u32).collect();
                let (mut k2, mut t2, mut o2) = (Vec::with_capacity(cap), Vec::with_capacity(cap), Vec::with_capacity(cap));
                clusters_by_x(&clusters, &mut k2, &mut t2, &mut o2);
                assert_eq!(o2, want, "round {round} cap {cap}");
                assert!(k2.capacity() == cap && t2.capacity() == cap && o2.capacity() == cap);
            }
        }
    }

    #[test]
    fn test_similarity_eq9_values_and_gates() {
        // (1 * 3 + 0.5 * 2) / 1.5
        assert!((similarity(3.0, 2.0, 1.0, 0.5, 8.0, 5.0) - 4.0 / 1.5).abs() < 1e-12);
        assert!((similarity(0.0, 0.0, 1.0, 0.5, 8.0, 5.0)).abs() < 1e-12);
        assert!((similarity(2.0, 4.0, 2.0, 1.0, 8.0, 5.0) - 8.0 / 3.0).abs() < 1e-12);
        assert_eq!(similarity(8.01, 0.0, 1.0, 0.5, 8.0, 5.0), f64::INFINITY);
        assert_eq!(similarity(1.0, 5.01, 1.0, 0.5, 8.0, 5.0), f64::INFINITY);
        assert_eq!(similarity(f64::NAN, 0.0, 1.0, 0.5, 8.0, 5.0), f64::INFINITY);
        // On the gate is still allowed (the paper: infinity only when above).
        assert!(similarity(8.0, 5.0, 1.0, 0.5, 8.0, 5.0).is_finite());
    }

    #[test]
    fn test_track_links_star_after_attitude_change() {
        let cam = CameraModel::vbs();
        // Eq. 5-7: stars propagated with a ~50 px attitude change; a decoy non-star cluster sits
        // where each star was before, so linking at the previous centre would pick the decoy.
        let dirs = [Vec3::new(0.02, 0.01, 1.0), Vec3::new(-0.05, 0.03, 1.0), Vec3::new(0.07, -0.04, 1.0), Vec3::new(-0.01, -0.06, 1.0)];
        let q1 = rot_y(0.1) * Quat::from_axis_angle(&Vec3::x_axis(), 0.2);
        let angle = (50.0 / cam.fx).atan();
        let q2 = rot_y(-angle) * q1;
        let mut tr = Tracker::new(TrackConfig::paper(), 64, 16).unwrap();
        let r_j2000: Vec<Vec3> = dirs.iter().map(|d| q1.inverse() * d.normalize()).collect();
        let px = |q: &Quat| -> Vec<[f64; 2]> { r_j2000.iter().map(|r| project_ref(&cam, &(q * r))).collect() };
        let p1 = px(&q1);
        let p2 = px(&q2);
        let c1: Vec<Cluster> = p1.iter().map(|p| psf_cluster(p[0], p[1], 10.0)).collect();
        let s1: Vec<Option<u32>> = (0..4).map(|k| Some(k as u32)).collect();
        tr.update(&frame(&c1, &s1, &q1, 0.0, &cam));
        // Current frame: stars in reverse order, then decoys at the old positions.
        let mut c2: Vec<Cluster> = p2.iter().rev().map(|p| psf_cluster(p[0], p[1], 10.0)).collect();
        c2.extend(p1.iter().map(|p| psf_cluster(p[0] + 0.3, p[1], 10.0)));
        let s2: Vec<Option<u32>> = (0..8).map(|k| if k < 4 { Some(3 - k as u32) } else { None }).collect();
        let st = tr.update(&frame(&c2, &s2, &q2, 30.0, &cam));
        let t = tr.tracks();
        assert_eq!(t.len(), 8);
        for (j, tj) in t.iter().enumerate().take(4) {
            assert_eq!(tj.prev, Some(3 - j as u32), "star {j} linked to its own previous cluster");
            assert!(tj.dp_inertial_px < 1e-3, "propagation error {}", tj.dp_inertial_px);
            assert!((tj.dp_px - 50.0).abs() < 3.0, "image displacement {}", tj.dp_px);
            assert_eq!(tj.n_linked, 1);
        }
        for (j, tj) in t.iter().enumerate().skip(4) {
            assert_eq!(tj.prev, None, "decoy {j} must stay unlinked");
        }
        assert_eq!(st.n_linked, 4);
        // Track ids carry over.
        assert!(t[0].track_id >= 1 && t[0].track_id <= 4);
    }

    /// Random previous states (crowded, some stars, some with a velocity), their predictions and
    /// current clusters; sparse per-component linking against the dense matrix and solve.
    fn sparse_vs_dense(cfg: TrackConfig, cap: usize, m: usize, n: usize, span: f64, rng: &mut Lcg) -> (Vec<Option<u32>>, Vec<Option<u32>>, bool) {
        let mut tr = Tracker::new(cfg, cap, 4).unwrap();
        tr.prev.clear();
        tr.prop.clear();
        for _ in 0..m {
            let (x, y) = (300.0 + span * rng.uniform(), 200.0 + span * rng.uniform());
            let has_vel = rng.uniform() < 0.5;
            tr.prev.push(State {
                x,
                y,
                s: 2.0 + 10.0 * rng.uniform(),
                star: rng.uniform() < 0.5,
                has_vel,
                v_img: [0.05 * (rng.uniform() - 0.5), 0.05 * (rng.uniform() - 0.5)],
                v_in: [0.05 * (rng.uniform() - 0.5), 0.05 * (rng.uniform() - 0.5)],
                ..State::default()
            });
            tr.prop.push([x + 6.0 * (rng.uniform() - 0.5), y + 6.0 * (rng.uniform() - 0.5)]);
            let inertial_static = rng.uniform() < 0.2;
            if let Some(p) = tr.prev.last_mut() {
                p.inertial_static = inertial_static;
            }
        }
        tr.star_offset = [0.3, -0.2];
        let cur: Vec<Cluster> = (0..n)
            .map(|_| psf_cluster(300.0 + span * rng.uniform(), 200.0 + span * rng.uniform(), 2.0 + 10.0 * rng.uniform()))
            .collect();
        tr.build_hypotheses(30.0);
        tr.sort_columns(&cur, n, &[]);
        let sparse_ok = tr.fill_sparse(&cur, n);
        let mut sparse = vec![None; m];
        if sparse_ok {
            assert!(tr.solve_sparse(m, n));
            sparse.copy_from_slice(&tr.row_to_col[..m]);
        }
        // `link` (sparse or its dense fallback) must equal the dense solve in every case.
        assert!(tr.link(&cur, m, n));
        let linked: Vec<Option<u32>> = tr.row_to_col[..m].to_vec();
        tr.fill_costs(&cur, n);
        assert!(tr.solve(m, n));
        let dense: Vec<Option<u32>> = tr.row_to_col[..m].to_vec();
        assert_eq!(linked, dense);
        (sparse, dense, sparse_ok)
    }

    #[test]
    fn test_track_sparse_component_linking_equals_dense_solve() {
        let mut rng = Lcg(11);
        let mut n_links = 0;
        for trial in 0..300 {
            let cfg = if trial % 2 == 0 { TrackConfig::paper() } else { TrackConfig::default() };
            let m = 1 + (rng.uniform() * 40.0) as usize;
            let n = 1 + (rng.uniform() * 40.0) as usize;
            // From sparse (mostly 1 x 1 components) to crowded (a few large ones).
            let span = 10.0 + 190.0 * rng.uniform();
            let (sparse, dense, ok) = sparse_vs_dense(cfg, 48, m, n, span, &mut rng);
            assert!(ok, "trial {trial}: the pair list cannot overflow at 48 x 48");
            assert_eq!(sparse, dense, "trial {trial}: m {m} n {n} span {span}");
            n_links += dense.iter().filter(|r| r.is_some()).count();
        }
        assert!(n_links > 1000, "only {n_links} links checked");
    }

    #[test]
    fn test_track_pair_list_overflow_falls_back_to_dense() {
        // 64 x 64 clusters within 6 px: 4096 allowed pairs against a list of 32 x 64.
        let mut rng = Lcg(5);
        let (_, dense, ok) = sparse_vs_dense(TrackConfig::paper(), 64, 64, 64, 6.0, &mut rng);
        assert!(!ok);
        assert!(dense.iter().filter(|r| r.is_some()).count() > 30);
    }

    #[test]
    fn test_nearest_reference_queries_match_full_ring_scan() {
        // Rings with many exact ties (quantised values): the sorted candidate scan must keep the
        // same K nearest as the scan of the whole ring, whatever the tie order.
        let mut rng = Lcg(17);
        for trial in 0..60 {
            let mut tr = Tracker::new(TrackConfig::default(), 8, 4).unwrap();
            let len = [2usize, 5, 9, 40, 256][trial % 5];
            let q = if trial % 3 == 0 { 0.25 } else { 1e-3 };
            for _ in 0..len {
                let v = (6.0 * rng.uniform() / q).round() * q;
                tr.psf.push([v, 0.1 + 2.0 * rng.uniform()]);
                tr.noise.push([v - 3.0, 0.01 + rng.uniform()]);
            }
            sort_ring(&tr.psf, &mut tr.sort_keys, &mut tr.psf_sorted);
            sort_ring(&tr.noise, &mut tr.sort_keys, &mut tr.noise_sorted);
            for _ in 0..40 {
                let ln_v = 7.0 * rng.uniform() - 0.5;
                let mut c = psf_cluster(10.0, 10.0, 3.0);
                c.peak = c.background + ln_v.exp();
                c.mxx = 2.0 * rng.uniform();
                c.myy = 0.0;
                let s = (ln_v - 3.0).exp();
                tr.psf_sorted_ok = true;
                tr.noise_sorted_ok = true;
                let fast = (tr.shape_of(&c), tr.noise_ref(s));
                tr.psf_sorted_ok = false;
                tr.noise_sorted_ok = false;
                let full = (tr.shape_of(&c), tr.noise_ref(s));
                assert_eq!(fast, full, "trial {trial} len {len} query {ln_v}");
            }
        }
    }

    #[test]
    fn test_knn_select_equals_nearest_by_distance_then_index() {
        // Quantised values (many exact distance ties, on one side and across the query) and
        // short lists: the set is the first k of a sort by (distance, ring index).
        let mut rng = Lcg(23);
        for trial in 0..400 {
            let len = [0usize, 1, 3, 7, 9, 12, 40, 256][trial % 8];
            let step = [0.25, 1e-3, 1.0][trial % 3];
            let mut ring: Vec<[f64; 2]> = (0..len).map(|_| [(4.0 * rng.uniform() / step).round() * step, 0.0]).collect();
            if trial % 5 == 0 {
                ring.iter_mut().for_each(|e| e[0] = 1.0);
            }
            let (mut keys, mut sorted) = (Vec::with_capacity(256), Vec::with_capacity(256));
            sort_ring(&ring, &mut keys, &mut sorted);
            for _ in 0..20 {
                let q = if rng.uniform() < 0.3 { (4.0 * rng.uniform() / step).round() * step + 0.5 * step } else { 4.0 * rng.uniform() };
                for k in [1, PSF_K, NOISE_K] {
                    let mut out = [0u16; NOISE_K];
                    let n = knn_select(&sorted, q, k, &mut out);
                    let mut got: Vec<u16> = out[..n].to_vec();
                    got.sort_unstable();
                    let mut all: Vec<(f64, u16)> = ring.iter().enumerate().map(|(i, e)| ((e[0] - q).abs(), i as u16)).collect();
                    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    let mut want: Vec<u16> = all.iter().take(k).map(|e| e.1).collect();
                    want.sort_unstable();
                    assert_eq!(got, want, "trial {trial} len {len} q {q} k {k}");
                }
            }
        }
    }

    #[test]
    fn test_median_equals_full_sort() {
        // Short (K nearest references) and long (per-frame residuals) lengths against a full
        // sort, with ties.
        let mut rng = Lcg(41);
        for trial in 0..400 {
            let n = 1 + trial % 40;
            let v: Vec<f64> = (0..n).map(|_| if rng.uniform() < 0.4 { (3.0 * rng.uniform()).round() } else { rng.gauss() }).collect();
            let mut sorted = v.clone();
            sorted.sort_by(|a, b| a.total_cmp(b));
            let expect = if n % 2 == 1 { sorted[n / 2] } else { 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]) };
            let mut buf = v.clone();
            assert_eq!(median(&mut buf).to_bits(), expect.to_bits(), "trial {trial} n {n}");
        }
        assert!(median(&mut []).is_nan());
    }

    #[test]
    fn test_hot_lookup_by_x_equals_full_scan() {
        // Random map entries (user and learned, some on a radius boundary) against the plain
        // test over every entry, for several radii including zero.
        let mut rng = Lcg(47);
        for (trial, r) in [0.0, 0.5, 1.5, 3.0, 40.0].into_iter().enumerate() {
            let mut tr = Tracker::new(TrackConfig { hot_radius_px: r, ..TrackConfig::default() }, 8, 64).unwrap();
            let user: Vec<[f64; 2]> = (0..20).map(|_| [(100.0 * rng.uniform()).round(), (100.0 * rng.uniform()).round()]).collect();
            tr.set_user_hotspots(&user);
            for _ in 0..30 {
                assert!(tr.add_hot(100.0 * rng.uniform(), 100.0 * rng.uniform()));
            }
            let entries: Vec<[f64; 2]> = tr.hot.iter().map(|e| [e.x, e.y]).collect();
            for k in 0..2000 {
                let (x, y) = if k % 4 == 0 {
                    let e = entries[k / 4 % entries.len()];
                    (e[0] + r, e[1])
                } else {
                    (100.0 * rng.uniform(), 100.0 * rng.uniform())
                };
                let full = entries.iter().any(|e| (e[0] - x) * (e[0] - x) + (e[1] - y) * (e[1] - y) <= r * r);
                assert_eq!(tr.is_hot(x, y), full, "trial {trial} query {x} {y}");
            }
        }
    }

    #[test]
    fn test_hot_tests_marked_before_the_update_equal_fresh_ones() {
        // Hot pixels learned over the frames (the map changes inside updates), a user list
        // replaced between marking and updating, and marks of other clusters: the tracks and
        // statistics are those of a tracker that tests every cluster itself.
        let hot = vec![([200.0, 150.0], 1, 0.0), ([500.0, 400.0], 2, 0.25), ([620.0, 90.0], 1, 0.0)];
        let frames = render(&Scene { n_frames: 24, hot, ..Scene::default() });
        let cam = CameraModel::vbs();
        let mut plain = Tracker::new(TrackConfig::default(), 512, 64).unwrap();
        let mut marked = Tracker::new(TrackConfig::default(), 512, 64).unwrap();
        let mut learned = 0;
        for (k, f) in frames.iter().enumerate() {
            let mut flags = Vec::new();
            let other = &frames[(k + 1) % frames.len()].clusters;
            marked.mark_hot(if k % 5 == 3 { other } else { &f.clusters }, &mut flags);
            if k % 7 == 4 {
                let user = [[f.clusters[0].x, f.clusters[0].y]];
                marked.set_user_hotspots(&user);
                plain.set_user_hotspots(&user);
            }
            let len0 = plain.hot_map_len();
            let a = plain.update(&frame(&f.clusters, &f.star, &f.q_meas, f.t, &cam));
            let b = marked.update(&frame(&f.clusters, &f.star, &f.q_meas, f.t, &cam));
            learned += plain.hot_map_len() - len0.min(plain.hot_map_len());
            assert_eq!(a, b, "frame {k}");
            assert_eq!(plain.tracks(), marked.tracks(), "frame {k}");
        }
        assert!(learned > 0, "no hot pixel learned during an update");
    }

    #[test]
    fn test_incremental_ring_sort_equals_full_sort() {
        // Rings filling up and wrapping, with ties, batches of every size: the merged list is
        // the full sort.
        let mut rng = Lcg(29);
        let cap = 16;
        let (mut keys, mut scratch) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
        let (mut out, mut full) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
        let mut ring: Vec<[f64; 2]> = Vec::with_capacity(cap);
        let mut next = 0usize;
        let mut ok = false;
        for step in 0..400 {
            let (next0, len0) = (next, ring.len());
            let count = [0usize, 1, 3, 7, 15, 16, 20][step % 7];
            for _ in 0..count {
                let v = if rng.uniform() < 0.3 { (4.0 * rng.uniform()).round() } else { rng.gauss() };
                let v = if rng.uniform() < 0.05 { -0.0 } else { v };
                // Values equal in all but the low 16 bits: the short keys' runs.
                let v = if rng.uniform() < 0.15 { f64::from_bits(1.5f64.to_bits() ^ (65536.0 * rng.uniform()) as u64) } else { v };
                if ring.len() < cap {
                    ring.push([v, 0.0]);
                } else {
                    ring[next] = [v, 0.0];
                }
                next = (next + 1) % cap;
            }
            resort_ring(&ring, cap, next0, count, len0, ok, &mut keys, &mut out, &mut scratch);
            ok = step % 37 != 36;
            sort_ring(&ring, &mut keys, &mut full);
            let bits = |v: &Vec<(f64, u16)>| v.iter().map(|e| (e.0.to_bits(), e.1)).collect::<Vec<_>>();
            assert_eq!(bits(&out), bits(&full), "step {step}");
            let mut reference: Vec<(f64, u16)> = ring.iter().enumerate().map(|(k, e)| (e[0], k as u16)).collect();
            reference.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            assert_eq!(bits(&full), bits(&reference), "step {step}: full sort");
        }
    }

    #[test]
    fn test_track_gates_make_pairs_unlinkable() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut tr = Tracker::new(TrackConfig::paper(), 16, 16).unwrap();
        let c1 = [psf_cluster(100.0, 100.0, 3.0), psf_cluster(300.0, 300.0, 3.0), psf_cluster(500.0, 200.0, 3.0)];
        let s = [None, None, None];
        tr.update(&frame(&c1, &s, &q, 0.0, &cam));
        // Just beyond dp_max (8 px); same position but Delta s beyond ds_max (5); within both.
        let c2 = [psf_cluster(108.1, 100.0, 3.0), psf_cluster(300.0, 300.0, 8.2), psf_cluster(507.0, 200.0, 7.9)];
        tr.update(&frame(&c2, &s, &q, 30.0, &cam));
        let t = tr.tracks();
        assert_eq!(t[0].prev, None);
        assert_eq!(t[1].prev, None);
        assert_eq!(t[2].prev, Some(2));
    }

    /// Eq. 7-9 cost computed here from scratch (paper mode, identity attitude: c_prop = c_prev).
    fn paper_cost(a: &Cluster, b: &Cluster) -> f64 {
        let dp = ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt();
        let ds = (a.weighted_size - b.weighted_size).abs();
        if dp > 8.0 || ds > 5.0 {
            f64::INFINITY
        } else {
            (dp + 0.5 * ds) / 1.5
        }
    }

    #[test]
    fn test_track_assignment_is_optimal_against_brute_force() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut rng = Lcg(7);
        for trial in 0..20 {
            let mut tr = Tracker::new(TrackConfig::paper(), 16, 16).unwrap();
            // Crowded: 5 previous and 6 current clusters within a few pixels of each other.
            let prev: Vec<Cluster> = (0..5)
                .map(|_| psf_cluster(200.0 + 12.0 * rng.uniform(), 200.0 + 12.0 * rng.uniform(), 2.0 + 6.0 * rng.uniform()))
                .collect();
            let cur: Vec<Cluster> = (0..6)
                .map(|_| psf_cluster(200.0 + 12.0 * rng.uniform(), 200.0 + 12.0 * rng.uniform(), 2.0 + 6.0 * rng.uniform()))
                .collect();
            let sp = vec![None; 5];
            let sc = vec![None; 6];
            tr.update(&frame(&prev, &sp, &q, 0.0, &cam));
            tr.update(&frame(&cur, &sc, &q, 30.0, &cam));
            // Brute force: every injective map prev -> cur or unassigned; most links first, then
            // the least total cost.
            let mut best = (0usize, f64::INFINITY);
            let mut assign = [usize::MAX; 5];
        #[allow(clippy::too_many_arguments)]
        fn rec(i: usize, used: u32, n_links: usize, cost: f64, prev: &[Cluster], cur: &[Cluster], assign: &mut [usize; 5], best: &mut (usize, f64), best_assign: &mut [usize; 5]) {
                if i == prev.len() {
                    if n_links > best.0 || (n_links == best.0 && cost < best.1 - 1e-12) {
                        *best = (n_links, cost);
                        *best_assign = *assign;
                    }
                    return;
                }
                assign[i] = usize::MAX;
                rec(i + 1, used, n_links, cost, prev, cur, assign, best, best_assign);
                for j in 0..cur.len() {
                    let c = paper_cost(&prev[i], &cur[j]);
                    if used & (1 << j) == 0 && c.is_finite() {
                        assign[i] = j;
                        rec(i + 1, used | (1 << j), n_links + 1, cost + c, prev, cur, assign, best, best_assign);
                    }
                }
                assign[i] = usize::MAX;
            }
            let mut best_assign = [usize::MAX; 5];
            rec(0, 0, 0, 0.0, &prev, &cur, &mut assign, &mut best, &mut best_assign);
            let t = tr.tracks();
            let mut n_links = 0;
            let mut total = 0.0;
            for (j, tj) in t.iter().enumerate() {
                if let Some(i) = tj.prev {
                    n_links += 1;
                    total += paper_cost(&prev[i as usize], &cur[j]);
                }
            }
            assert_eq!(n_links, best.0, "trial {trial}: number of links");
            assert!((total - best.1).abs() < 1e-9, "trial {trial}: cost {total} vs brute force {}", best.1);
        }
    }

    #[test]
    fn test_track_velocity_eq10_is_running_mean() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut tr = Tracker::new(TrackConfig::paper(), 8, 8).unwrap();
        let steps = [(1.0, 0.5, 30.0), (2.0, -1.0, 20.0), (0.5, 0.5, 40.0), (-1.0, 3.0, 30.0), (1.5, 0.0, 25.0)];
        let (mut x, mut y, mut t) = (300.0, 300.0, 0.0);
        let s = [None];
        tr.update(&frame(&[psf_cluster(x, y, 5.0)], &s, &q, t, &cam));
        let mut inst = Vec::new();
        for (k, (dx, dy, dt)) in steps.iter().enumerate() {
            x += dx;
            y += dy;
            t += dt;
            inst.push([dx / dt, dy / dt]);
            tr.update(&frame(&[psf_cluster(x, y, 5.0)], &s, &q, t, &cam));
            let tk = tr.tracks()[0];
            assert_eq!(tk.n_linked as usize, k + 1);
            // Eq. 10 unrolled: the arithmetic mean of the per-link velocities.
            let mean_x = inst.iter().map(|v| v[0]).sum::<f64>() / inst.len() as f64;
            let mean_y = inst.iter().map(|v| v[1]).sum::<f64>() / inst.len() as f64;
            assert!((tk.velocity_px_s[0] - mean_x).abs() < 1e-12);
            assert!((tk.velocity_px_s[1] - mean_y).abs() < 1e-12);
            assert!((tk.dp_px - dx.hypot(*dy)).abs() < 1e-12);
        }
    }

    #[test]
    fn test_paper_hotspot_rule_after_n_min_frames() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let cfg = TrackConfig::paper();
        let n_min = cfg.n_min;
        let mut tr = Tracker::new(cfg, 8, 8).unwrap();
        let s = [None, None];
        for k in 0..(n_min + 4) {
            // A static cluster, and one moving 1 px per 30 s frame (0.033 px/s > v_min).
            let c = [psf_cluster(100.0, 100.0, 5.0), psf_cluster(400.0 + k as f64, 300.0, 5.0)];
            tr.update(&frame(&c, &s, &q, 30.0 * k as f64, &cam));
            let t = tr.tracks();
            assert_eq!(t[0].n_linked, k);
            assert_eq!(t[0].hot, k > n_min, "frame {k}: N = {} vs N_min = {n_min}", t[0].n_linked);
            assert!(!t[1].hot);
        }
        assert!(tr.is_hot(100.0, 100.0) && tr.is_hot(101.0, 100.5));
        assert!(!tr.is_hot(102.0, 100.0));
        // The map persists: after a reset a new cluster there is hot at once.
        tr.reset();
        tr.update(&frame(&[psf_cluster(100.4, 99.8, 5.0)], &[None], &q, 1000.0, &cam));
        assert!(tr.tracks()[0].hot);
        assert_eq!(tr.tracks()[0].n_linked, 0);
    }

    #[test]
    fn test_user_hotspot_list_marks_clusters() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        for cfg in [TrackConfig::paper(), TrackConfig::default(), TrackConfig { hotspot_method: HotspotMethod::UserListOnly, ..TrackConfig::default() }] {
            let mut tr = Tracker::new(cfg, 8, 4).unwrap();
            tr.set_user_hotspots(&[[50.0, 60.0], [f64::NAN, 1.0], [700.0, 500.0]]);
            assert_eq!(tr.hot_map_len(), 2);
            let c = [psf_cluster(51.0, 60.5, 5.0), psf_cluster(53.0, 60.0, 5.0), psf_cluster(700.0, 500.0, 5.0)];
            tr.update(&frame(&c, &[None, None, None], &q, 0.0, &cam));
            let t = tr.tracks();
            assert!(t[0].hot && !t[1].hot && t[2].hot);
            // A new list replaces the old user entries.
            tr.set_user_hotspots(&[[53.0, 60.0]]);
            assert!(!tr.is_hot(50.0, 60.0) && tr.is_hot(53.0, 60.0));
        }
    }

    #[test]
    fn test_hot_map_capacity_is_reported_not_grown() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut tr = Tracker::new(TrackConfig::paper(), 8, 1).unwrap();
        tr.set_user_hotspots(&[[10.0, 10.0], [20.0, 20.0]]);
        assert_eq!(tr.hot_map_len(), 1);
        let mut overflow = false;
        for k in 0..14 {
            let st = tr.update(&frame(&[psf_cluster(300.0, 300.0, 5.0)], &[None], &q, 30.0 * k as f64, &cam));
            overflow |= st.hot_overflow;
        }
        assert!(overflow);
        assert_eq!(tr.hot_map_len(), 1);
        // Still hot through its own track even though the map is full.
        assert!(tr.tracks()[0].hot);
    }

    #[test]
    fn test_robust_link_measures_common_star_offset() {
        // The attitude given for the second frame is off by ~6 px (e.g. a mount update): the
        // stars are still linked, the offset is measured and removed from dp_inertial.
        let cam = CameraModel::vbs();
        let mut rng = Lcg(3);
        let q1 = rot_y(0.3);
        let q2_true = rot_y(-1.8f64.to_radians()) * q1;
        let q2_told = Quat::from_axis_angle(&Vec3::x_axis(), 6.0 / cam.fx) * q2_true;
        let dirs: Vec<Vec3> = (0..12)
            .map(|_| q1.inverse() * Vec3::new(0.12 * (rng.uniform() - 0.5), 0.1 * (rng.uniform() - 0.5), 1.0).normalize())
            .collect();
        let mk = |q: &Quat| -> Vec<Cluster> {
            dirs.iter().filter_map(|r| cam.project(&(q * r))).map(|p| psf_cluster(p.x, p.y, 8.0)).collect()
        };
        let c1 = mk(&q1);
        let c2 = mk(&q2_true);
        let s: Vec<Option<u32>> = (0..c1.len() as u32).map(Some).collect();
        assert_eq!(c1.len(), c2.len());
        let mut tr = Tracker::new(TrackConfig::default(), 32, 8).unwrap();
        tr.update(&frame(&c1, &s, &q1, 0.0, &cam));
        let st = tr.update(&frame(&c2, &s, &q2_told, 30.0, &cam));
        assert_eq!(st.n_linked as usize, c2.len());
        let off = st.star_offset_px[0].hypot(st.star_offset_px[1]);
        assert!((off - 6.0).abs() < 0.3, "offset {off}");
        for (j, t) in tr.tracks().iter().enumerate() {
            assert_eq!(t.prev, Some(j as u32));
            assert!(t.dp_inertial_px < 0.3, "dp_inertial {}", t.dp_inertial_px);
        }
    }

    #[test]
    fn test_robust_fast_pass_links_fast_mover_paper_does_not() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut robust = Tracker::new(TrackConfig { dp_fast_px: 24.0, ..TrackConfig::default() }, 8, 8).unwrap();
        let mut paper = Tracker::new(TrackConfig::paper(), 8, 8).unwrap();
        let mut linked = [0, 0];
        for k in 0..6 {
            let c = [psf_cluster(100.0 + 15.0 * k as f64, 200.0 + 5.0 * k as f64, 10.0)];
            robust.update(&frame(&c, &[None], &q, 30.0 * k as f64, &cam));
            paper.update(&frame(&c, &[None], &q, 30.0 * k as f64, &cam));
            linked[0] += robust.tracks()[0].prev.is_some() as u32;
            linked[1] += paper.tracks()[0].prev.is_some() as u32;
        }
        assert_eq!(linked, [5, 0]);
        let t = robust.tracks()[0];
        // The motion model has the velocity (15, 5) px per 30 s.
        assert!((t.motion_px_s[0] - 0.5).abs() < 1e-9 && (t.motion_px_s[1] - 5.0 / 30.0).abs() < 1e-9);
        assert!(t.resid_px < 1e-9);
    }

    #[test]
    fn test_robust_marks_uncatalogued_star_inertially_static() {
        // Orbit-fixed pointing: an unidentified star moves with the star field, the target not.
        let frames = render(&Scene {
            n_frames: 8,
            target: Some(Box::new(|k| Some([380.0 + 1.5 * k as f64, 290.0]))),
            unidentified_frac: 0.3,
            ..Scene::default()
        });
        let cam = CameraModel::vbs();
        let mut tr = Tracker::new(TrackConfig::default(), 512, 64).unwrap();
        let mut n_checked = 0;
        for f in frames.iter() {
            tr.update(&frame(&f.clusters, &f.star, &f.q_meas, f.t, &cam));
            let t = tr.tracks();
            let ti = f.target.unwrap();
            if t[ti].n_linked >= 1 {
                assert!(!t[ti].inertial_static);
                assert!(t[ti].dp_inertial_px > 50.0);
            }
            for (j, tj) in t.iter().enumerate() {
                if f.star[j].is_none() && j != ti && tj.n_linked >= 1 && !f.hot.contains(&j) && f.clusters[j].n_pixels > 3 {
                    assert!(tj.inertial_static, "unidentified star {j} at {:?}", (f.clusters[j].x, f.clusters[j].y));
                    n_checked += 1;
                }
            }
        }
        assert!(n_checked > 10, "only {n_checked} unidentified star links checked");
    }

    #[test]
    fn test_robust_psf_learned_from_stars_classifies_shapes() {
        let frames = render(&Scene { n_frames: 3, hot: vec![([200.0, 150.0], 1, 0.0), ([500.0, 400.0], 2, 0.25)], ..Scene::default() });
        let cam = CameraModel::vbs();
        let mut tr = Tracker::new(TrackConfig::default(), 512, 64).unwrap();
        for f in frames.iter() {
            tr.update(&frame(&f.clusters, &f.star, &f.q_meas, f.t, &cam));
        }
        let f = frames.last().unwrap();
        let t = tr.tracks();
        assert_eq!(t[f.hot[0]].shape, Shape::Sharp);
        // A 2-px pair: mxx + myy = 0.25 against the stars' 1.3.
        assert_eq!(t[f.hot[1]].shape, Shape::Sharp);
        // A PSF-sized cluster with the stars' width is PSF-like.
        let c = psf_cluster(300.0, 300.0, 3.0);
        assert_eq!(tr.shape_of(&c), Shape::PsfLike);
        let mut c2 = c;
        c2.mxx = 0.3;
        c2.myy = 0.3;
        assert_eq!(tr.shape_of(&c2), Shape::Intermediate);
    }

    #[test]
    fn test_update_survives_bad_input() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut tr = Tracker::new(TrackConfig::default(), 2, 2).unwrap();
        // More clusters than capacity, a short star slice, non-finite values, time going back.
        let mut c = [psf_cluster(1.0, 1.0, 1.0), psf_cluster(f64::NAN, 3.0, 1.0), psf_cluster(5.0, 5.0, f64::INFINITY)];
        let st = tr.update(&frame(&c, &[], &q, 0.0, &cam));
        assert!(st.overflow);
        assert_eq!(tr.tracks().len(), 2);
        c[0].x = 1.2;
        tr.update(&frame(&c, &[None], &q, -5.0, &cam));
        assert!(tr.tracks().iter().all(|t| t.prev.is_none()));
        tr.update(&frame(&c, &[None], &q, 10.0, &cam));
        tr.update(&frame(&c, &[None], &q, f64::NAN, &cam));
        assert!(Tracker::new(TrackConfig { dp_max_px: -1.0, ..TrackConfig::default() }, 4, 4).is_err());
        assert!(Tracker::new(TrackConfig::default(), 0, 4).is_err());
    }
}
