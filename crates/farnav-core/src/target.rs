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
//!
//! Robust in detail:
//! - A cluster is a *candidate* when it is not a star, not hot, not hot-suspect (static without
//!   the optics' PSF), not sharper than the PSF, does not move like a star, and follows its own
//!   motion model; its candidate age counts the consecutive frames it has been one.
//! - Acquisition: a candidate of age >= `confirm_frames`. On that frame only if it is PSF-like,
//!   at least as bright as the median identified star and moving relative to the stars by 20x
//!   its learned noise; otherwise one frame later, after its motion model predicted it within
//!   3x its noise. Ranked by age, residual and a preference for the slower image motion (the
//!   target's apparent motion is slow next to crossing objects in every pointing mode); the
//!   margin over the runner-up enters the confidence. After a target followed for 10 frames or
//!   more was lost, a candidate must also agree with its extrapolated position and image speed,
//!   or else persist `reacquire_frames` (an intruder crossing during an eclipse is not taken).
//! - Recovery: such a lost target is taken back on its first frame back, before any link, when a
//!   PSF-like, not faint candidate within a factor 2 of its weighted size lies within `gate_px`
//!   of its extrapolated position: the evidence is then that of the track before the loss (its
//!   age enters the confidence).
//! - Following: the confirmed target keeps its track (continuity beats a new, brighter object);
//!   when the track breaks, the nearest acceptable cluster within `gate_px` of the prediction
//!   (constant velocity in image and in rotation-compensated coordinates) continues it. Without
//!   one it is coasted for `coast_frames` frames (reported only with `report_coasted`), then lost.
//! - Star merge: a star-marked cluster near the prediction and brighter than its catalog
//!   magnitude explains (against the median flux scale of the frame's other stars), or a
//!   cluster continuing a star's track that gained the target's flux, is the target merged with
//!   the star. It is reported at the motion model's position (the merged centre is pulled toward
//!   the star) with [`flags::MERGED_STAR`], and does not update the motion model.
//! - Confidence: `a / (a + confirm/2)` of the track age `a`, times `1 / (1 + (r / (gate/2))^2)`
//!   of the distance `r` to the prediction, times the acquisition margin (relaxed to 1 over
//!   `2 * confirm_frames` frames), times 0.8 when merged, 0.9 when truncated, 0.6 per coasted
//!   frame. Reports below `min_confidence` are withheld, and so are clusters cut by the image
//!   border within [`BORDER_MARGIN_PX`] of its edge (their true centre may be outside).

use crate::camera::CameraModel;
use crate::detect::{flags as dflags, Cluster};
use crate::track::{median, ClusterTrack, Shape};
use crate::{Quat, Vec2};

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
    /// Frames a candidate track must persist before it is reported (its first report is on its
    /// `confirm_frames`-th frame). Default 2: one link already shows it moving, not hot and not
    /// star-like, and each further frame of delay costs hit rate (1 of 300 frames is 0.33 %).
    pub confirm_frames: u32,
    /// Frames a confirmed target may be coasted without a cluster. Default 3.
    pub coast_frames: u32,
    /// Report coasted (predicted) positions. Default `false`.
    pub report_coasted: bool,
    /// Gate around the predicted target position, pixels. Default 6.0.
    pub gate_px: f64,
    /// Reports below this confidence are withheld, [0, 1]. Default 0.5.
    pub min_confidence: f64,
    /// After the target was lost, a candidate that disagrees with its extrapolated position or
    /// image speed must persist this many frames before it is taken as the target. Default 50.
    pub reacquire_frames: u32,
}

impl Default for TargetConfig {
    fn default() -> Self {
        Self {
            method: TargetMethod::Track,
            confirm_frames: 2,
            coast_frames: 3,
            report_coasted: false,
            gate_px: 6.0,
            min_confidence: 0.5,
            reacquire_frames: 50,
        }
    }
}

impl TargetConfig {
    /// The paper's rule (eq. 11-13), every frame on its own.
    pub fn paper() -> Self {
        Self { method: TargetMethod::Paper, ..Self::default() }
    }

    /// Check every field; the error names the field.
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |field: &'static str, reason: &str| {
            Err(crate::Error::Config { field, reason: reason.to_string() })
        };
        if self.confirm_frames == 0 {
            return bad("target.confirm_frames", "must be >= 1");
        }
        if !(self.gate_px.is_finite() && self.gate_px > 0.0) {
            return bad("target.gate_px", "must be finite and > 0");
        }
        if !(self.min_confidence.is_finite() && (0.0..=1.0).contains(&self.min_confidence)) {
            return bad("target.min_confidence", "must be in [0, 1]");
        }
        if self.reacquire_frames < self.confirm_frames {
            return bad("target.reacquire_frames", "must be >= confirm_frames");
        }

        Ok(())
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

/// Confidence lost per coasted frame (multiplicative).
const COAST_DECAY: f64 = 0.6;
/// Confidence factor of a star-merged measurement (its centre is pulled toward the star).
const MERGED_FACTOR: f64 = 0.8;
/// Confidence factor of a truncated cluster (its centre is biased).
const TRUNCATED_FACTOR: f64 = 0.9;
/// Largest brightness ratio between the target and a cluster continuing it off its track.
const BRIGHTNESS_RATIO: f64 = 4.0;
/// Smoothing gain of the target's velocities.
const VEL_GAIN: f64 = 0.5;
/// Smoothing gain of the innovation residuals and the brightness.
const AVG_GAIN: f64 = 0.3;
/// Fewest clean identified stars for the photometric merge test.
const MERGE_MIN_STARS: usize = 3;
/// Excess flux of a merged cluster, as a fraction of the target's own weighted size.
const MERGE_MIN_EXCESS: f64 = 0.3;
/// Smallest log flux excess over the star's expected flux for a merge.
const MERGE_MIN_LOG_EXCESS: f64 = 0.3;
/// Image speed tolerance of re-acquisition: |v - v_lost| <= max(this, |v_lost|), px per frame.
const REACQ_SPEED_TOL_PX: f64 = 1.5;
/// Quick confirmation (on the `confirm_frames`-th frame) needs a PSF-like cluster, at least as
/// bright as the median identified star, whose motion relative to the stars exceeds this many
/// times its learned noise; otherwise one more frame must verify the motion model.
const QUICK_SNR: f64 = 20.0;
/// Largest motion-model residual of a slowly confirmed candidate, in units of its noise (and at
/// least `SLOW_RESID_MIN_PX`).
const SLOW_RESID_NOISE: f64 = 3.0;
/// Floor of the slow-confirmation residual, pixels.
const SLOW_RESID_MIN_PX: f64 = 1.0;
/// A cluster linked from a star and this much brighter than the target, near the prediction, is
/// the target merged with that star even when star identification did not mark it.
const MERGE_BRIGHT_RATIO: f64 = 1.5;
/// Frames a target must have been followed for its loss to constrain re-acquisition: a track
/// confirmed briefly and lost says little about what the target looks like.
const LOST_MIN_AGE: u32 = 10;
/// A target cluster cut by the image border (detect flag `IMAGE_BORDER`) whose centre lies
/// closer than this to the outer image edge is tracked but not reported: its centre is pulled
/// inward and the true one may be outside the image, pixels.
pub const BORDER_MARGIN_PX: f64 = 2.0;

/// The confirmed target's state.
#[derive(Debug, Clone, Copy)]
struct Tgt {
    track_id: u32,
    /// Last position (measured, or predicted when coasted or merged), pixels.
    p: [f64; 2],
    q: Quat,
    t: f64,
    v_img: [f64; 2],
    v_in: [f64; 2],
    res_img: f64,
    res_in: f64,
    s: f64,
    age: u32,
    since_acq: u32,
    margin_acq: f64,
    misses: u32,
    conf: f64,
    dt_frame: f64,
    /// Cluster measured last frame, and whether it was a star merge.
    last_cluster: Option<u32>,
    last_merged: bool,
}

/// What is remembered of a lost target, for re-acquisition.
#[derive(Debug, Clone, Copy)]
struct Lost {
    p: [f64; 2],
    q: Quat,
    t: f64,
    v_img: [f64; 2],
    v_in: [f64; 2],
    dt_frame: f64,
    /// Weighted size (eq. 2) and track age when it was lost.
    s: f64,
    age: u32,
}

/// Where the followed target is expected in this frame.
#[derive(Debug, Clone, Copy)]
struct Predicted {
    /// Time since the target's last position, s.
    dt_t: f64,
    /// Position predicted with the image-plane velocity, pixels.
    p_img: [f64; 2],
    /// The last position carried to this frame's attitude, pixels.
    pr: [f64; 2],
    /// Position predicted with the inertial velocity, pixels.
    p_in: [f64; 2],
    /// The prediction of the two with the smaller residual, pixels.
    p_best: [f64; 2],
}

/// Target selector with state carried over frames.
#[derive(Debug, Clone)]
pub struct TargetSelector {
    config: TargetConfig,
    max_clusters: usize,
    age: Vec<u32>,
    prev_age: Vec<u32>,
    target: Option<Tgt>,
    lost: Option<Lost>,
    scratch: Vec<f64>,
    has_prev: bool,
    prev_t: f64,
}

#[inline]
fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = (a[0] - b[0]).hypot(a[1] - b[1]);
    if d.is_nan() {
        f64::INFINITY
    } else {
        d
    }
}

/// True when `dist([c.x, c.y], p) > gate` is certain from one coordinate: `hypot` is never
/// below either absolute difference (the margin covers a libm that rounds it down). Skips the
/// `hypot` of clusters far from the prediction.
#[inline]
fn beyond(c: &Cluster, p: [f64; 2], gate: f64) -> bool {
    let w = gate + 1e-6 * gate.max(1.0);
    (c.x - p[0]).abs() > w || (c.y - p[1]).abs() > w
}

#[inline]
fn norm(v: [f64; 2]) -> f64 {
    v[0].hypot(v[1])
}

/// A pixel seen at attitude `q_from` as a fixed inertial direction, projected at `q_to`
/// (eq. 5-6); NaN when not projectable.
fn propagate(cam: &CameraModel, q_from: &Quat, q_to: &Quat, p: [f64; 2]) -> [f64; 2] {
    cam.unproject_checked(&Vec2::new(p[0], p[1]))
        .and_then(|r| cam.project(&(q_to * q_from.inverse() * r)))
        .map(|v| [v.x, v.y])
        .unwrap_or([f64::NAN; 2])
}

/// Report flags from a cluster's detection flags.
pub fn cluster_flags(c: &Cluster) -> u32 {
    let mut f = 0;
    if c.flags & dflags::ZERO_BORDER != 0 {
        f |= flags::TRUNCATED;
    }
    if c.flags & dflags::SATURATED != 0 {
        f |= flags::SATURATED;
    }
    if c.flags & dflags::IMAGE_BORDER != 0 {
        f |= flags::IMAGE_BORDER;
    }
    f
}

/// Confidence from track age: `a / (a + confirm / 2)`.
fn conf_age(age: u32, confirm: u32) -> f64 {
    let a = age as f64;
    a / (a + 0.5 * confirm as f64)
}

/// Confidence from a distance to the motion model: `1 / (1 + (r / (gate / 2))^2)`.
fn conf_fit(r: f64, gate: f64) -> f64 {
    let x = r / (0.5 * gate);
    if x.is_finite() {
        1.0 / (1.0 + x * x)
    } else {
        0.0
    }
}

impl TargetSelector {
    /// Selector for at most `max_clusters` clusters per frame.
    pub fn new(config: TargetConfig, max_clusters: usize) -> crate::Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            max_clusters,
            age: Vec::with_capacity(max_clusters),
            prev_age: Vec::with_capacity(max_clusters),
            target: None,
            lost: None,
            scratch: Vec::with_capacity(max_clusters),
            has_prev: false,
            prev_t: f64::NAN,
        })
    }

    /// Choose this frame's target, or none.
    pub fn select(&mut self, frame: &TargetFrame<'_>) -> Option<TargetChoice> {
        let n = frame.clusters.len().min(frame.tracks.len()).min(self.max_clusters);
        if self.config.method == TargetMethod::Paper {
            return paper_select(frame, n);
        }
        let dt = if self.has_prev { frame.t_j2000_s - self.prev_t } else { f64::NAN };

        self.age.clear();
        for j in 0..n {
            let a = if self.is_candidate(frame, j) {
                let before = frame.tracks[j]
                    .prev
                    .and_then(|i| self.prev_age.get(i as usize).copied())
                    .unwrap_or(0);
                before.saturating_add(1)
            } else {
                0
            };
            self.age.push(a);
        }

        let mut out = None;
        if self.target.is_some() {
            out = self.follow(frame, n, dt);
        }
        if self.target.is_none() {
            out = self.acquire(frame, n, dt);
        }

        core::mem::swap(&mut self.age, &mut self.prev_age);
        self.has_prev = frame.t_j2000_s.is_finite();
        self.prev_t = frame.t_j2000_s;
        let margin = BORDER_MARGIN_PX;
        out.filter(|c| c.confidence >= self.config.min_confidence)
            .filter(|c| c.flags & flags::IMAGE_BORDER == 0 || frame.camera.in_image(&Vec2::new(c.x_px, c.y_px), margin))
    }

    /// Candidate test of cluster `j` (see module doc).
    fn is_candidate(&self, frame: &TargetFrame<'_>, j: usize) -> bool {
        let tr = &frame.tracks[j];
        let star = frame.star.get(j).copied().flatten().is_some();
        !star
            && !tr.hot
            && !tr.hot_suspect
            && !tr.inertial_static
            && tr.shape != Shape::Sharp
            && (tr.prev.is_none() || tr.resid_px <= self.config.gate_px)
    }

    /// Follow the confirmed target into this frame: measure, or coast, or lose it.
    fn follow(&mut self, frame: &TargetFrame<'_>, n: usize, dt: f64) -> Option<TargetChoice> {
        let mut tgt = self.target?;
        let q = frame.q_cam_from_j2000;
        let dt_t = frame.t_j2000_s - tgt.t;
        if !(dt_t.is_finite() && dt_t > 0.0) {
            self.target = None;
            return None;
        }
        if dt.is_finite() && dt > 0.0 {
            tgt.dt_frame = dt;
        }
        let p_img = [tgt.p[0] + tgt.v_img[0] * dt_t, tgt.p[1] + tgt.v_img[1] * dt_t];
        let pr = propagate(frame.camera, &tgt.q, q, tgt.p);
        let p_in = [pr[0] + tgt.v_in[0] * dt_t, pr[1] + tgt.v_in[1] * dt_t];
        let gate = self.config.gate_px * (1.0 + 0.5 * tgt.misses as f64);
        let best = self.follow_candidate(frame, n, &tgt, [p_img, p_in], gate);
        let p_best = if tgt.res_in <= tgt.res_img && pr[0].is_finite() && pr[1].is_finite() { p_in } else { p_img };
        let predicted = Predicted { dt_t, p_img, pr, p_in, p_best };
        match best {
            Some((j, _, d, merged)) => Some(self.follow_measured(frame, tgt, &predicted, j, d, merged)),
            None => self.follow_coast(frame, tgt, p_best),
        }
    }

    /// The cluster that continues the followed target `tgt` within `gate` pixels of either
    /// prediction (image-plane and inertial velocity, `p`): `(j, key, distance, merged)` with the
    /// smallest key, a merge with a star or the target's own track counting at half distance.
    fn follow_candidate(
        &mut self,
        frame: &TargetFrame<'_>,
        n: usize,
        tgt: &Tgt,
        p: [[f64; 2]; 2],
        gate: f64,
    ) -> Option<(usize, f64, f64, bool)> {
        let [p_img, p_in] = p;
        let mut best: Option<(usize, f64, f64, bool)> = None; // (j, key, distance, merged)
        for j in 0..n {
            let tr = &frame.tracks[j];
            let c = &frame.clusters[j];
            if tr.hot || (beyond(c, p_img, gate) && beyond(c, p_in, gate)) {
                continue;
            }
            let d = dist([c.x, c.y], p_img).min(dist([c.x, c.y], p_in));
            if !(d <= gate) {
                continue;
            }
            let same = tr.track_id == tgt.track_id && tr.track_id != 0;
            let mut merged = false;
            if frame.star.get(j).copied().flatten().is_some() {
                if !self.merge_evidence(frame, n, j, tgt) {
                    continue;
                }
                merged = true;
            } else if tgt.misses == 0 && tr.prev_star && tgt.s > 0.0 && c.weighted_size >= MERGE_BRIGHT_RATIO * tgt.s && {
                // Continues a star's track and carries the target's light on top of the star's:
                // it gained the target's flux, or it continues last frame's merged cluster.
                let gained = c.weighted_size - tr.prev_size >= 0.5 * tgt.s;
                let continues = tgt.last_merged && tr.prev.is_some() && tr.prev == tgt.last_cluster;
                gained || continues
            } {
                merged = true;
            } else {
                if tr.inertial_static || tr.shape == Shape::Sharp {
                    continue;
                }
                if !same {
                    if tr.prev.is_some() {
                        if tr.hot_suspect {
                            continue;
                        }
                    } else if tgt.misses > 0 && tr.shape != Shape::PsfLike {
                        // After a gap a fresh cluster must at least look like a real object.
                        continue;
                    }
                    let s = c.weighted_size;
                    if tgt.s > 0.0 && !(s > 0.0 && (s / tgt.s).ln().abs() <= BRIGHTNESS_RATIO.ln()) {
                        continue;
                    }
                }
            }
            // A merged centre is pulled toward the star: compare it with a looser key.
            let key = if merged || same { 0.5 * d } else { d };
            if best.map(|b| key < b.1).unwrap_or(true) {
                best = Some((j, key, d, merged));
            }
        }
        best
    }

    /// The followed target measured by cluster `j` at distance `d` from the prediction: update
    /// its motion model (not from a centre merged with a star), and report it.
    fn follow_measured(&mut self, frame: &TargetFrame<'_>, mut tgt: Tgt, at: &Predicted, j: usize, d: f64, merged: bool) -> TargetChoice {
        let cfg = &self.config;
        let Predicted { dt_t, p_img, pr, p_in, p_best } = *at;
        let c = &frame.clusters[j];
        let cj = [c.x, c.y];
        if merged {
            // The centre is pulled toward the star: keep the motion model's position.
            tgt.p = p_best;
        } else {
            let inst_img = [(cj[0] - tgt.p[0]) / dt_t, (cj[1] - tgt.p[1]) / dt_t];
            let inst_in = [(cj[0] - pr[0]) / dt_t, (cj[1] - pr[1]) / dt_t];
            for k in 0..2 {
                tgt.v_img[k] += VEL_GAIN * (inst_img[k] - tgt.v_img[k]);
                if inst_in[k].is_finite() {
                    tgt.v_in[k] += VEL_GAIN * (inst_in[k] - tgt.v_in[k]);
                }
            }
            tgt.res_img += AVG_GAIN * (dist(cj, p_img).min(1e3) - tgt.res_img);
            tgt.res_in += AVG_GAIN * (dist(cj, p_in).min(1e3) - tgt.res_in);
            if c.weighted_size > 0.0 {
                tgt.s += AVG_GAIN * (c.weighted_size - tgt.s);
            }
            tgt.p = cj;
            tgt.track_id = frame.tracks[j].track_id;
        }
        tgt.q = *frame.q_cam_from_j2000;
        tgt.t = frame.t_j2000_s;
        tgt.last_cluster = Some(j as u32);
        tgt.last_merged = merged;
        tgt.age = tgt.age.saturating_add(1);
        tgt.since_acq = tgt.since_acq.saturating_add(1);
        tgt.misses = 0;
        let mut fl = cluster_flags(c);
        let (mut conf, x, y) = if merged {
            // The merged centre is biased toward the star: report the motion model's
            // position, which the merged frames did not update.
            fl |= flags::MERGED_STAR;
            (conf_age(tgt.age, cfg.confirm_frames) * MERGED_FACTOR * self.margin_factor(&tgt), p_best[0], p_best[1])
        } else {
            (conf_age(tgt.age, cfg.confirm_frames) * conf_fit(d, cfg.gate_px) * self.margin_factor(&tgt), c.x, c.y)
        };
        if fl & flags::TRUNCATED != 0 {
            conf *= TRUNCATED_FACTOR;
        }
        tgt.conf = conf;
        self.target = Some(tgt);
        TargetChoice { cluster: Some(j as u32), x_px: x, y_px: y, confidence: conf.clamp(0.0, 1.0), flags: fl }
    }

    /// No cluster continues the followed target: coast it at the predicted position `p_best`
    /// (reported only with `report_coasted`), or lose it after `coast_frames` misses or when the
    /// prediction leaves the image, remembering it for re-acquisition.
    fn follow_coast(&mut self, frame: &TargetFrame<'_>, mut tgt: Tgt, p_best: [f64; 2]) -> Option<TargetChoice> {
        let q = frame.q_cam_from_j2000;
        tgt.misses = tgt.misses.saturating_add(1);
        tgt.last_cluster = None;
        tgt.last_merged = false;
        let inside = frame.camera.in_image(&Vec2::new(p_best[0], p_best[1]), 0.0);
        if tgt.misses > self.config.coast_frames || !inside {
            if tgt.age >= LOST_MIN_AGE {
                self.lost = Some(Lost {
                    p: p_best,
                    q: *q,
                    t: frame.t_j2000_s,
                    v_img: tgt.v_img,
                    v_in: tgt.v_in,
                    dt_frame: tgt.dt_frame,
                    s: tgt.s,
                    age: tgt.age,
                });
            }
            self.target = None;
            return None;
        }
        tgt.p = p_best;
        tgt.q = *q;
        tgt.t = frame.t_j2000_s;
        tgt.conf *= COAST_DECAY;
        self.target = Some(tgt);
        if self.config.report_coasted {
            Some(TargetChoice {
                cluster: None,
                x_px: p_best[0],
                y_px: p_best[1],
                confidence: tgt.conf.clamp(0.0, 1.0),
                flags: flags::COASTED,
            })
        } else {
            None
        }
    }

    /// The acquisition margin, relaxed to 1 over `2 * confirm_frames` frames of continuity.
    fn margin_factor(&self, tgt: &Tgt) -> f64 {
        let relax = (tgt.since_acq as f64 / (2.0 * self.config.confirm_frames as f64)).min(1.0);
        let m = tgt.margin_acq + (1.0 - tgt.margin_acq) * relax;
        0.5 + 0.5 * m.clamp(0.0, 1.0)
    }

    /// Whether star-marked cluster `j` is brighter than its catalog star explains: the target
    /// merged with the star. Flux scale from the median `s / 10^(-0.4 mag)` of the frame's other
    /// clean identified stars; without enough of them, only the target's own continuing track
    /// with the target's brightness counts.
    fn merge_evidence(&mut self, frame: &TargetFrame<'_>, n: usize, j: usize, tgt: &Tgt) -> bool {
        let c = &frame.clusters[j];
        let s = c.weighted_size;
        if !(s > 0.0) {
            return false;
        }
        let bad = dflags::SATURATED | dflags::ZERO_BORDER | dflags::IMAGE_BORDER | dflags::PARTIAL;
        let ln10_04 = 0.4 * core::f64::consts::LN_10;
        self.scratch.clear();
        for k in 0..n {
            if k == j || frame.star.get(k).copied().flatten().is_none() {
                continue;
            }
            let ck = &frame.clusters[k];
            let mag = frame.star_mag.get(k).copied().unwrap_or(f64::NAN);
            if ck.flags & bad != 0 || !mag.is_finite() || !(ck.weighted_size > 0.0) {
                continue;
            }
            if self.scratch.len() < self.scratch.capacity() {
                // ln of the flux scale: s = scale * 10^(-0.4 mag).
                self.scratch.push(ck.weighted_size.ln() + ln10_04 * mag);
            }
        }
        let mag_j = frame.star_mag.get(j).copied().unwrap_or(f64::NAN);
        if self.scratch.len() >= MERGE_MIN_STARS && mag_j.is_finite() {
            let l = median(&mut self.scratch);
            for v in self.scratch.iter_mut() {
                *v = (*v - l).abs();
            }
            let scatter = 1.4826 * median(&mut self.scratch);
            let expected = (l - ln10_04 * mag_j).exp();
            let log_excess = (s / expected).ln();
            log_excess > MERGE_MIN_LOG_EXCESS.max(3.0 * scatter) && s - expected >= MERGE_MIN_EXCESS * tgt.s
        } else {
            frame.tracks[j].track_id == tgt.track_id && s >= 0.7 * tgt.s
        }
    }

    /// Whether candidate `j` agrees with the lost target's extrapolated position and speed.
    fn agrees_with_lost(&self, frame: &TargetFrame<'_>, j: usize, lost: &Lost) -> bool {
        let c = &frame.clusters[j];
        let gap = frame.t_j2000_s - lost.t;
        if !(gap.is_finite() && gap >= 0.0) {
            return false;
        }
        let dtf = if lost.dt_frame > 0.0 { lost.dt_frame } else { 1.0 };
        let frames = gap / dtf;
        let speed_lost = norm(lost.v_img) * dtf;
        let speed = norm(frame.tracks[j].motion_px_s) * dtf;
        if !((speed - speed_lost).abs() <= REACQ_SPEED_TOL_PX.max(speed_lost)) {
            return false;
        }
        let p_img = [lost.p[0] + lost.v_img[0] * gap, lost.p[1] + lost.v_img[1] * gap];
        let pr = propagate(frame.camera, &lost.q, frame.q_cam_from_j2000, lost.p);
        let p_in = [pr[0] + lost.v_in[0] * gap, pr[1] + lost.v_in[1] * gap];
        let d = dist([c.x, c.y], p_img).min(dist([c.x, c.y], p_in));
        let gate = self.config.gate_px * (1.0 + 0.5 * frames) + 0.5 * speed_lost * frames;
        d <= gate
    }

    /// Acquire a new target among confirmed candidates.
    fn acquire(&mut self, frame: &TargetFrame<'_>, n: usize, dt: f64) -> Option<TargetChoice> {
        let dtf = if dt.is_finite() && dt > 0.0 { dt } else { 1.0 };
        if let Some(l) = self.lost {
            if let Some((j, d)) = self.first_sight(frame, n, &l) {
                // The evidence is that of the track before the loss, checked by where and how
                // bright the target is back.
                let quality = conf_age(l.age, self.config.confirm_frames) * conf_fit(d, self.config.gate_px);
                return Some(self.take(frame, j, l.age, quality, 1.0, dtf));
            }
        }
        let cfg = &self.config;
        // Eligibility and the slowest eligible image speed.
        let eligible = |j: usize| -> Option<f64> {
            let a = *self.age.get(j)?;
            if a < cfg.confirm_frames {
                return None;
            }
            let tr = &frame.tracks[j];
            let quick = tr.shape == Shape::PsfLike
                && !tr.faint
                && tr.noise_px > 0.0
                && tr.dp_inertial_px >= QUICK_SNR * tr.noise_px;
            if !quick {
                // Verify the motion model once: one more frame, and a tight residual.
                let tol = SLOW_RESID_MIN_PX.max(SLOW_RESID_NOISE * tr.noise_px);
                if a < cfg.confirm_frames + 1 || tr.n_linked < 2 || tr.resid_px > tol {
                    return None;
                }
            }
            let sig = match &self.lost {
                Some(l) if self.agrees_with_lost(frame, j, l) => 1.0,
                Some(_) if a >= cfg.reacquire_frames => 0.5,
                Some(_) => return None,
                None => 1.0,
            };
            Some(sig)
        };
        let mut v_slow = f64::INFINITY;
        for j in 0..n {
            if eligible(j).is_some() {
                v_slow = v_slow.min(norm(frame.tracks[j].motion_px_s) * dtf);
            }
        }
        if !v_slow.is_finite() {
            return None;
        }
        let mut best: Option<(usize, f64, f64)> = None; // (j, rank, quality)
        let mut second = 0.0f64;
        for j in 0..n {
            let Some(sig) = eligible(j) else { continue };
            let tr = &frame.tracks[j];
            let quality = conf_age(self.age[j], cfg.confirm_frames) * conf_fit(tr.resid_px, cfg.gate_px);
            let speed = norm(tr.motion_px_s) * dtf;
            let rank = quality * sig * (1.0 + v_slow) / (1.0 + speed);
            match best {
                Some((_, r, _)) if rank <= r => second = second.max(rank),
                _ => {
                    if let Some((_, r, _)) = best {
                        second = second.max(r);
                    }
                    best = Some((j, rank, quality));
                }
            }
        }
        let (j, rank, quality) = best?;
        let margin = if rank > 0.0 { (1.0 - second / rank).clamp(0.0, 1.0) } else { 0.0 };
        let age = self.age[j];
        Some(self.take(frame, j, age, quality, margin, dtf))
    }

    /// Recovery on the first frame back: a candidate not yet confirmed, PSF-like and not faint,
    /// within a factor 2 of the lost target's weighted size and within `gate_px` of its
    /// extrapolated position (image or rotation-compensated), the nearest; with its distance.
    fn first_sight(&self, frame: &TargetFrame<'_>, n: usize, lost: &Lost) -> Option<(usize, f64)> {
        let gap = frame.t_j2000_s - lost.t;
        if !(gap.is_finite() && gap > 0.0 && lost.s > 0.0) {
            return None;
        }
        let p_img = [lost.p[0] + lost.v_img[0] * gap, lost.p[1] + lost.v_img[1] * gap];
        let pr = propagate(frame.camera, &lost.q, frame.q_cam_from_j2000, lost.p);
        let p_in = [pr[0] + lost.v_in[0] * gap, pr[1] + lost.v_in[1] * gap];
        let mut best: Option<(usize, f64)> = None;
        for j in 0..n {
            let a = self.age.get(j).copied().unwrap_or(0);
            let tr = &frame.tracks[j];
            let c = &frame.clusters[j];
            if a == 0 || a >= self.config.confirm_frames || tr.shape != Shape::PsfLike || tr.faint {
                continue;
            }
            let ratio = c.weighted_size / lost.s;
            if !(0.5..=2.0).contains(&ratio) {
                continue;
            }
            let d = dist([c.x, c.y], p_img).min(dist([c.x, c.y], p_in));
            if d <= self.config.gate_px && best.is_none_or(|b| d < b.1) {
                best = Some((j, d));
            }
        }
        best
    }

    /// Make cluster `j` the confirmed target with track age `age`, acquisition `quality` and
    /// `margin` over the runner-up; its report.
    fn take(&mut self, frame: &TargetFrame<'_>, j: usize, age: u32, quality: f64, margin: f64, dtf: f64) -> TargetChoice {
        let c = &frame.clusters[j];
        let tr = &frame.tracks[j];
        let tgt = Tgt {
            track_id: tr.track_id,
            p: [c.x, c.y],
            q: *frame.q_cam_from_j2000,
            t: frame.t_j2000_s,
            v_img: tr.motion_px_s,
            v_in: tr.motion_inertial_px_s,
            res_img: tr.resid_px,
            res_in: tr.resid_px,
            s: c.weighted_size.max(0.0),
            age,
            since_acq: 0,
            margin_acq: margin,
            misses: 0,
            conf: 0.0,
            dt_frame: dtf,
            last_cluster: Some(j as u32),
            last_merged: false,
        };
        let mut conf = quality * self.margin_factor(&tgt);
        let fl = cluster_flags(c);
        if fl & flags::TRUNCATED != 0 {
            conf *= TRUNCATED_FACTOR;
        }
        self.target = Some(Tgt { conf, ..tgt });
        self.lost = None;
        TargetChoice { cluster: Some(j as u32), x_px: c.x, y_px: c.y, confidence: conf.clamp(0.0, 1.0), flags: fl }
    }

    /// Forget the target history.
    pub fn reset(&mut self) {
        self.age.clear();
        self.prev_age.clear();
        self.target = None;
        self.lost = None;
        self.has_prev = false;
        self.prev_t = f64::NAN;
    }

    /// The configuration.
    pub fn config(&self) -> &TargetConfig {
        &self.config
    }
}

/// Eq. 11-13: among linked clusters, the non-star, non-hot one whose displacement differs most
/// from the average displacement of all linked clusters. Confidence 1 (the paper has none).
fn paper_select(frame: &TargetFrame<'_>, n: usize) -> Option<TargetChoice> {
    // Eq. 12: average of Delta p_i (eq. 11) over I_linked.
    let mut sum = 0.0;
    let mut count = 0usize;
    for tr in frame.tracks.iter().take(n) {
        if tr.prev.is_some() {
            sum += tr.dp_px;
            count += 1;
        }
    }
    if count == 0 {
        return None;
    }
    let avg = sum / count as f64;
    // Eq. 13 over I_cand.
    let mut best: Option<(usize, f64)> = None;
    for j in 0..n {
        let tr = &frame.tracks[j];
        if tr.prev.is_none() || tr.hot || frame.star.get(j).copied().flatten().is_some() {
            continue;
        }
        let dev = (tr.dp_px - avg).abs();
        if best.map(|b| dev > b.1).unwrap_or(true) {
            best = Some((j, dev));
        }
    }
    let (j, _) = best?;
    let c = &frame.clusters[j];
    Some(TargetChoice { cluster: Some(j as u32), x_px: c.x, y_px: c.y, confidence: 1.0, flags: cluster_flags(c) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::sim::*;
    use crate::track::{HotspotMethod, TrackConfig, TrackFrame, Tracker};

    /// Per-frame outcome of a run over a rendered scene.
    struct Run {
        choices: Vec<Option<TargetChoice>>,
        tracks: Vec<Vec<ClusterTrack>>,
        tracker: Tracker,
    }

    fn run(frames: &[Frame], tc: TrackConfig, gc: TargetConfig) -> Run {
        let cam = CameraModel::vbs();
        let mut tracker = Tracker::new(tc, 512, 256).unwrap();
        let mut sel = TargetSelector::new(gc, 512).unwrap();
        let mut choices = Vec::new();
        let mut tracks = Vec::new();
        for f in frames {
            tracker.update(&TrackFrame { clusters: &f.clusters, star: &f.star, q_cam_from_j2000: &f.q_meas, t_j2000_s: f.t, camera: &cam });
            let ch = sel.select(&TargetFrame {
                clusters: &f.clusters,
                star: &f.star,
                star_mag: &f.star_mag,
                tracks: tracker.tracks(),
                q_cam_from_j2000: &f.q_meas,
                t_j2000_s: f.t,
                camera: &cam,
            });
            choices.push(ch);
            tracks.push(tracker.tracks().to_vec());
        }
        Run { choices, tracks, tracker }
    }

    fn paper(frames: &[Frame]) -> Run {
        run(frames, TrackConfig::paper(), TargetConfig::paper())
    }

    fn robust(frames: &[Frame]) -> Run {
        run(frames, TrackConfig::default(), TargetConfig::default())
    }

    /// A report within 3 px of the true target (the evaluator's hit).
    fn is_hit(f: &Frame, c: &Option<TargetChoice>) -> bool {
        match (c, f.target_px) {
            (Some(c), Some(t)) => (c.x_px - t[0]).hypot(c.y_px - t[1]) <= 3.0,
            _ => false,
        }
    }

    /// (hits, false reports) over the frames in `range`.
    fn score(frames: &[Frame], r: &Run, range: core::ops::Range<usize>) -> (usize, usize) {
        let mut hits = 0;
        let mut false_ = 0;
        for k in range {
            if is_hit(&frames[k], &r.choices[k]) {
                hits += 1;
            } else if r.choices[k].is_some() {
                false_ += 1;
            }
        }
        (hits, false_)
    }

    fn ellipse(k: usize) -> Option<[f64; 2]> {
        let a = 2.0 * core::f64::consts::PI * k as f64 / 190.0;
        Some([380.0 + 60.0 * a.sin(), 290.0 + 30.0 * a.cos()])
    }

    fn three_hot() -> Vec<([f64; 2], u32, f64)> {
        vec![([120.0, 100.0], 1, 0.0), ([600.0, 450.0], 1, 0.0), ([300.0, 500.0], 2, 0.25)]
    }

    #[test]
    fn test_paper_target_is_max_deviation_from_average_eq11_13() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let clusters: Vec<Cluster> = (0..6).map(|k| psf_cluster(50.0 + 100.0 * k as f64, 200.0, 5.0)).collect();
        // Delta p: stars 10, 10; candidates 9 and 2; a hot spot 0; one unlinked.
        let dp = [10.0, 10.0, 9.0, 2.0, 0.0, 0.0];
        let tracks: Vec<ClusterTrack> = (0..6)
            .map(|k| ClusterTrack { track_id: k + 1, prev: if k < 5 { Some(k) } else { None }, dp_px: dp[k as usize], hot: k == 4, ..ClusterTrack::default() })
            .collect();
        let star = [Some(0), Some(1), None, None, None, None];
        let mag = [5.0, 5.0, f64::NAN, f64::NAN, f64::NAN, f64::NAN];
        let mut sel = TargetSelector::new(TargetConfig::paper(), 16).unwrap();
        let fr = TargetFrame { clusters: &clusters, star: &star, star_mag: &mag, tracks: &tracks, q_cam_from_j2000: &q, t_j2000_s: 0.0, camera: &cam };
        // avg over the five linked = 31 / 5 = 6.2; |9 - 6.2| = 2.8 < |2 - 6.2| = 4.2.
        let c = sel.select(&fr).unwrap();
        assert_eq!(c.cluster, Some(3));
        assert_eq!(c.confidence, 1.0);
        assert_eq!((c.x_px, c.y_px), (350.0, 200.0));
        // Without the slow candidate the other one wins; without candidates there is none.
        let mut t2 = tracks.clone();
        t2[3].prev = None;
        let fr2 = TargetFrame { tracks: &t2, ..fr };
        assert_eq!(sel.select(&fr2).unwrap().cluster, Some(2));
        t2[2].hot = true;
        let fr3 = TargetFrame { tracks: &t2, ..fr };
        assert_eq!(sel.select(&fr3), None);
    }

    #[test]
    fn test_target_flags_follow_cluster_flags() {
        let mut c = psf_cluster(1.0, 1.0, 1.0);
        c.flags = dflags::ZERO_BORDER | dflags::SATURATED | dflags::IMAGE_BORDER;
        assert_eq!(cluster_flags(&c), flags::TRUNCATED | flags::SATURATED | flags::IMAGE_BORDER);
        c.flags = dflags::PARTIAL;
        assert_eq!(cluster_flags(&c), 0);
    }

    #[test]
    fn test_robust_ignores_hot_pixel_before_n_min_frames() {
        // Orbit-fixed pointing: a hot pixel has Delta p = 0, the target ~1.5 px, the stars ~74 px.
        let frames = render(&Scene { n_frames: 10, target: Some(Box::new(ellipse)), hot: three_hot(), ..Scene::default() });
        let p = paper(&frames);
        let picked_hot = (1..10).filter(|&k| p.choices[k].and_then(|c| c.cluster).map(|c| frames[k].hot.contains(&(c as usize))).unwrap_or(false)).count();
        assert!(picked_hot >= 8, "paper picked a hot pixel in {picked_hot} of 9 frames");
        let r = robust(&frames);
        let (hits, false_) = score(&frames, &r, 1..10);
        assert_eq!((hits, false_), (9, 0));
        assert!(r.choices[0].is_none(), "not reported before confirmation");
        for (k, f) in frames.iter().enumerate().skip(3) {
            for &h in f.hot.iter() {
                assert!(r.tracks[k][h].hot, "hot pixel {h} flagged by frame {k}");
            }
        }
    }

    fn target_pointing(jitter_px: f64, centroid_px: f64, target_m: f64, n_frames: usize) -> Vec<Frame> {
        render(&Scene {
            n_frames,
            jitter_px,
            centroid_px,
            target: Some(Box::new(|_| Some([396.0, 289.0]))),
            target_m,
            hot: three_hot(),
            ..Scene::default()
        })
    }

    #[test]
    fn test_robust_keeps_static_target_in_target_pointing() {
        // Jitter of the attitude moves the target's centroid; and a variant without any jitter
        // or centroid noise, where only its PSF-like shape tells it from a hot pixel.
        for (jitter, centroid) in [(0.15, 0.03), (0.0, 0.003)] {
            let frames = target_pointing(jitter, centroid, PSF_M, 40);
            let p = paper(&frames);
            let (p_hits, _) = score(&frames, &p, 14..40);
            assert!(p_hits <= 13, "jitter {jitter}: paper hits {p_hits} of 26 after N_min (target flagged hot)");
            let r = robust(&frames);
            let (hits, false_) = score(&frames, &r, 1..40);
            assert_eq!((hits, false_), (39, 0), "jitter {jitter}");
            let f = frames.last().unwrap();
            assert!(!r.tracker.is_hot(f.target_px.unwrap()[0], f.target_px.unwrap()[1]));
        }
    }

    #[test]
    fn test_robust_never_flags_static_cluster_that_jitters() {
        // The target's width is set between "sharp" and "PSF-like", so only its motion speaks:
        // its centroid follows the attitude jitter. A hot pixel of the same shape does not.
        let frames = render(&Scene {
            n_frames: 40,
            jitter_px: 0.15,
            target: Some(Box::new(|_| Some([396.0, 289.0]))),
            target_m: 0.6,
            hot: vec![([150.0, 120.0], 4, 0.6)],
            ..Scene::default()
        });
        let r = robust(&frames);
        for (k, f) in frames.iter().enumerate() {
            let t = r.tracks[k][f.target.unwrap()];
            assert_ne!(t.shape, Shape::Sharp, "frame {k}: the target taken for a sharp cluster");
            assert!(!t.hot, "frame {k}: target flagged hot");
        }
        let f = frames.last().unwrap();
        assert_eq!(r.tracks[39][f.target.unwrap()].shape, Shape::Intermediate);
        assert!(r.tracks[39][f.hot[0]].hot, "the static hot pixel of the same shape is flagged");
        let tp = f.target_px.unwrap();
        assert!(!r.tracker.is_hot(tp[0], tp[1]));
        // The paper's velocity rule flags the static target.
        let p = paper(&frames);
        assert!(p.tracks[39][f.target.unwrap()].hot);
    }

    #[test]
    fn test_robust_reports_no_target_while_absent() {
        // Orbit-fixed pointing, the target in eclipse for frames 15..45. Star identification
        // misses a star now and then; such a star, linked by propagation from the frame where it
        // was identified, is what the paper's rule picks when the target is gone.
        let frames = render(&Scene {
            n_frames: 60,
            target: Some(Box::new(|k| if (15..45).contains(&k) { None } else { ellipse(k) })),
            hot: three_hot(),
            unidentified_frac: 0.2,
            flicker: 0.1,
            cosmic_per_frame: 3,
            ..Scene::default()
        });
        let p = paper(&frames);
        let p_absent = (15..45).filter(|&k| p.choices[k].is_some()).count();
        assert!(p_absent >= 15, "paper reported {p_absent} of 30 absent frames");
        let r = robust(&frames);
        let r_absent = (15..45).filter(|&k| r.choices[k].is_some()).count();
        assert_eq!(r_absent, 0);
        assert_eq!(score(&frames, &r, 1..15), (14, 0));
        // Re-acquired on the second frame after the return: over 30 frames the ellipse leaves
        // the lost track's straight extrapolation by far more than the gate, so the first frame
        // back is not a recovery.
        assert!(r.choices[45].is_none());
        assert_eq!(score(&frames, &r, 46..60), (14, 0));
    }

    #[test]
    fn test_robust_recovers_target_on_first_frame_back() {
        // The target drifts slowly along a line and is in eclipse for frames 15..30; it comes
        // back where the lost track leads and as bright as before: reported on frame 30 itself.
        let frames = render(&Scene {
            n_frames: 45,
            target: Some(Box::new(|k| if (15..30).contains(&k) { None } else { Some([300.0 + 0.4 * k as f64, 250.0 + 0.2 * k as f64]) })),
            hot: three_hot(),
            cosmic_per_frame: 3,
            ..Scene::default()
        });
        let r = robust(&frames);
        assert_eq!(score(&frames, &r, 1..15), (14, 0));
        assert_eq!((15..30).filter(|&k| r.choices[k].is_some()).count(), 0);
        assert_eq!(score(&frames, &r, 30..45), (15, 0));
        let c = r.choices[30].unwrap();
        assert!(c.confidence >= 0.5, "confidence {}", c.confidence);
    }

    #[test]
    fn test_robust_keeps_target_when_intruder_crosses() {
        // Inertial pointing: stars static, the target drifts 3 px per frame, an intruder crosses
        // at 6 px per frame and passes 5 px from it at frame 33.
        let frames = render(&Scene {
            n_frames: 50,
            omega_rad: 0.0,
            target: Some(Box::new(|k| Some([200.0 + 3.0 * k as f64, 300.0]))),
            intruders: vec![Box::new(|k| if (15..46).contains(&k) { Some([500.0 - 6.0 * k as f64, 285.0 + 0.3 * k as f64]) } else { None })],
            hot: three_hot(),
            ..Scene::default()
        });
        let p = paper(&frames);
        let p_intruder = (16..46)
            .filter(|&k| p.choices[k].and_then(|c| c.cluster).map(|c| frames[k].intruders.contains(&(c as usize))).unwrap_or(false))
            .count();
        assert!(p_intruder >= 25, "paper picked the intruder in {p_intruder} of 30 frames");
        let r = robust(&frames);
        assert_eq!(score(&frames, &r, 1..50), (49, 0));
    }

    #[test]
    fn test_robust_does_not_take_intruder_during_eclipse() {
        // Orbit-fixed pointing: the target is in eclipse from frame 20 on; an intruder crosses
        // the field meanwhile. Nothing may be reported while the target is absent.
        let frames = render(&Scene {
            n_frames: 70,
            target: Some(Box::new(|k| if k < 20 { ellipse(k) } else { None })),
            intruders: vec![Box::new(|k| if (25..60).contains(&k) { Some([60.0 + 9.0 * (k - 25) as f64, 100.0 + 6.0 * (k - 25) as f64]) } else { None })],
            hot: three_hot(),
            ..Scene::default()
        });
        let r = robust(&frames);
        assert_eq!(score(&frames, &r, 1..20), (19, 0));
        let reported = (20..70).filter(|&k| r.choices[k].is_some()).count();
        assert_eq!(reported, 0);
    }

    #[test]
    fn test_robust_reports_star_merge_with_flag() {
        // At frame 8, before the paper flags hot pixels, so that it has another cluster to pick.
        let frames = render(&Scene { n_frames: 20, target: Some(Box::new(ellipse)), merge_at: Some(8), hot: three_hot(), unidentified_frac: 0.2, ..Scene::default() });
        let fm = &frames[8];
        let tm = fm.target.unwrap();
        assert!(fm.star[tm].is_some(), "the scene merges the target with a star at frame 8");
        let p = paper(&frames);
        assert!(!is_hit(fm, &p.choices[8]), "paper: the merged cluster is a star, another one is chosen");
        assert!(p.choices[8].is_some());
        let r = robust(&frames);
        let c = r.choices[8].expect("merged target reported");
        assert_eq!(c.cluster, Some(tm as u32));
        assert!(c.flags & flags::MERGED_STAR != 0);
        assert_eq!(score(&frames, &r, 1..20), (19, 0));
        for k in (1..20).filter(|&k| k != 8) {
            assert_eq!(r.choices[k].unwrap().flags & flags::MERGED_STAR, 0);
        }
    }

    #[test]
    fn test_robust_coasts_through_short_gap() {
        let frames = render(&Scene { n_frames: 20, target: Some(Box::new(|k| if k == 10 || k == 11 { None } else { ellipse(k) })), ..Scene::default() });
        let gc = TargetConfig { report_coasted: true, min_confidence: 0.3, ..TargetConfig::default() };
        let r = run(&frames, TrackConfig::default(), gc);
        // Both frames of the gap are coasted reports, not measurements, and the prediction stays
        // near where the target would be.
        for k in [10, 11] {
            let c = r.choices[k].filter(|c| c.flags & flags::COASTED != 0);
            let c = c.unwrap_or_else(|| panic!("frame {k}: a coasted report, got {:?}", r.choices[k]));
            assert_eq!(c.cluster, None, "frame {k}");
            let truth = ellipse(k).unwrap();
            let d = (c.x_px - truth[0]).hypot(c.y_px - truth[1]);
            assert!(d < 3.0, "frame {k}: coasted {d:.2} px from the truth");
        }
        // Confidence decays while coasting.
        assert!(r.choices[11].unwrap().confidence <= r.choices[10].unwrap().confidence);
        // The same track continues right after the gap (no new confirmation needed).
        assert!(r.choices[12].is_some() && is_hit(&frames[12], &r.choices[12]));
        // Default: coasted positions are not reported.
        let r2 = robust(&frames);
        assert!(r2.choices[10].is_none() && r2.choices[11].is_none());
        assert!(is_hit(&frames[12], &r2.choices[12]));
    }

    #[test]
    fn test_confidence_is_in_range_and_grows_with_age() {
        let frames = render(&Scene { n_frames: 20, target: Some(Box::new(ellipse)), ..Scene::default() });
        let r = robust(&frames);
        let conf: Vec<f64> = (1..20).map(|k| r.choices[k].unwrap().confidence).collect();
        assert!(conf.iter().all(|c| (0.5..=1.0).contains(c)));
        assert!(conf[18] > conf[0] + 0.2, "{conf:?}");
    }

    #[test]
    fn test_user_list_only_keeps_static_target() {
        let frames = target_pointing(0.15, 0.03, PSF_M, 30);
        let tc = TrackConfig { hotspot_method: HotspotMethod::UserListOnly, ..TrackConfig::default() };
        let r = run(&frames, tc, TargetConfig::default());
        assert_eq!(score(&frames, &r, 1..30), (29, 0));
    }

    #[test]
    fn test_robust_slow_merge_reported_at_motion_model_position() {
        // Inertial pointing, the target creeping 0.6 px per frame past a star as bright as it:
        // they merge for several frames, the centre pulled halfway toward the star.
        let frames = render(&Scene {
            n_frames: 40,
            omega_rad: 0.0,
            target: Some(Box::new(|k| Some([300.0 + 0.6 * k as f64, 250.0]))),
            merge_at: Some(20),
            merge_mag: 3.5,
            ..Scene::default()
        });
        let merged: Vec<usize> = (0..40).filter(|&k| frames[k].target.map(|t| frames[k].clusters[t].weighted_size > 45.0).unwrap_or(false)).collect();
        assert!(merged.len() >= 5, "merged frames {merged:?}");
        let marked = merged.iter().filter(|&&k| frames[k].star[frames[k].target.unwrap()].is_some()).count();
        assert!(marked >= 3);
        let p = paper(&frames);
        assert!(merged.iter().all(|&k| frames[k].star[frames[k].target.unwrap()].is_none() || !is_hit(&frames[k], &p.choices[k])));
        let r = robust(&frames);
        // 0.6 px per frame is ~10x its noise: confirmed on the third frame, not the second.
        assert!(r.choices[1].is_none());
        assert_eq!(score(&frames, &r, 2..40), (38, 0));
        for &k in merged.iter() {
            let c = r.choices[k].unwrap();
            let t = frames[k].target_px.unwrap();
            assert!((c.x_px - t[0]).hypot(c.y_px - t[1]) < 1.0, "frame {k}: {c:?} vs {t:?}");
            if frames[k].star[frames[k].target.unwrap()].is_some() {
                assert!(c.flags & flags::MERGED_STAR != 0, "frame {k}");
            }
        }
    }

    #[test]
    fn test_robust_ignores_chance_pair_of_faint_blobs() {
        // Inertial pointing. Faint noise blobs pop up for two frames, 5 px apart (a chance link
        // that "moves"); a genuinely moving faint object persists. Stars give the noise scale.
        let mut frames = render(&Scene { n_frames: 30, omega_rad: 0.0, cosmic_per_frame: 0, ..Scene::default() });
        let mut rng = Lcg(99);
        for k in 0..29 {
            let (x, y) = (40.0 + 650.0 * rng.uniform(), 40.0 + 480.0 * rng.uniform());
            for (dk, dx) in [(0usize, 0.0), (1, 5.0)] {
                let f = &mut frames[k + dk];
                f.clusters.push(cluster(x + dx, y + 1.0, 0.03, 4, 0.8, 0.5));
                f.star.push(None);
                f.star_mag.push(f64::NAN);
            }
        }
        let r = robust(&frames);
        assert!(r.choices.iter().all(|c| c.is_none()), "{:?}", r.choices.iter().flatten().collect::<Vec<_>>());
        // A faint object (4 times fainter than the faintest star) that keeps moving at 3 px
        // per frame: not significant on its second frame, so it is reported from its third.
        for (k, f) in frames.iter_mut().enumerate() {
            let x = 100.0 + 3.0 * k as f64 + 0.1 * rng.gauss();
            let y = 400.0 + 0.1 * rng.gauss();
            f.target = Some(f.clusters.len());
            f.target_px = Some([x, y]);
            f.clusters.push(cluster(x, y, 0.2, 5, 0.9, 0.4));
            f.star.push(None);
            f.star_mag.push(f64::NAN);
        }
        let r = robust(&frames);
        assert!(r.choices[0].is_none() && r.choices[1].is_none());
        assert_eq!(score(&frames, &r, 2..30), (28, 0));
    }

    #[test]
    fn test_robust_withholds_cluster_cut_by_image_border() {
        let mut frames = render(&Scene { n_frames: 10, omega_rad: 0.0, target: Some(Box::new(|k| Some([708.0 + 4.0 * k as f64, 300.0]))), ..Scene::default() });
        let r = robust(&frames);
        assert_eq!(score(&frames, &r, 1..10), (9, 0));
        // Frame 9: the target reaches the edge, its blob is cut (centre 1.2 px from the edge,
        // the true one outside).
        let f = &mut frames[9];
        let t = f.target.unwrap();
        f.clusters[t].x = 749.5 - 1.2;
        f.clusters[t].flags = dflags::IMAGE_BORDER;
        f.target_px = None;
        let r = robust(&frames);
        assert!(r.choices[9].is_none());
        // Far enough inside, a border-touching target is reported with the flag.
        let f = &mut frames[9];
        f.clusters[t].x = 746.0;
        f.target_px = Some([746.0, 300.0]);
        let r = robust(&frames);
        assert!(is_hit(&frames[9], &r.choices[9]));
        assert_eq!(r.choices[9].unwrap().flags & flags::IMAGE_BORDER, flags::IMAGE_BORDER);
    }

    /// Figures over preset-like 300-frame scenes and several seeds (run with `--ignored`).
    #[test]
    #[ignore]
    fn sweep_preset_like_scenes() {
        fn hot6() -> Vec<([f64; 2], u32, f64)> {
            vec![([120.0, 100.0], 1, 0.0), ([600.0, 450.0], 1, 0.0), ([300.0, 500.0], 2, 0.25), ([50.0, 300.0], 1, 0.0), ([700.0, 60.0], 2, 0.2), ([390.0, 280.0], 1, 0.0)]
        }
        let base = |seed: u64| Scene {
            n_frames: 300,
            n_stars: 2000,
            telemetry_px: 0.034,
            jitter_px: 0.01,
            centroid_px: 0.02,
            unidentified_frac: 0.15,
            flicker: 0.05,
            hot: hot6(),
            cosmic_per_frame: 2,
            seed,
            ..Scene::default()
        };
        type Mk = Box<dyn Fn(u64) -> Scene>;
        let scenes: Vec<(&str, Mk)> = vec![
            ("narrow PSF, 30 hot", Box::new(move |seed| Scene {
                target: Some(Box::new(|k| { let a = k as f64 * 0.033; Some([380.0 + 40.0 * a.sin(), 290.0 + 25.0 * a.cos()]) })),
                psf_m: 0.45,
                target_m: 0.5,
                hot: (0..30).map(|i| ([20.0 + 23.0 * i as f64, 30.0 + 17.0 * i as f64], 1 + (i % 3 == 0) as u32, if i % 3 == 0 { 0.12 } else { 0.0 })).collect(),
                ..base(seed)
            })),
            ("wide PSF, noisy", Box::new(move |seed| Scene {
                target: Some(Box::new(|_| Some([396.0, 289.0]))),
                psf_m: 4.0,
                target_m: 4.5,
                centroid_px: 0.1,
                telemetry_px: 0.3,
                jitter_px: 0.3,
                ..base(seed)
            })),
            ("tp perfect attitude", Box::new(move |seed| Scene {
                target: Some(Box::new(|_| Some([396.0, 289.0]))),
                centroid_px: 0.005,
                telemetry_px: 0.0,
                jitter_px: 0.0,
                ..base(seed)
            })),
            ("orbit-fixed slow", Box::new(move |seed| Scene { target: Some(Box::new(|k| { let a = k as f64 * 0.033; Some([380.0 + 40.0 * a.sin(), 290.0 + 25.0 * a.cos()]) })), ..base(seed) })),
            ("orbit-fixed fast", Box::new(move |seed| Scene { target: Some(Box::new(|k| { let a = k as f64 * 0.033; Some([380.0 + 120.0 * a.sin(), 290.0 + 90.0 * a.cos()]) })), merge_at: Some(150), ..base(seed) })),
            ("target pointing", Box::new(move |seed| Scene { target: Some(Box::new(|k| Some([396.0 + 0.002 * k as f64, 289.0]))), ..base(seed) })),
            ("inertial 2 s", Box::new(move |seed| Scene { omega_rad: 0.0, n_stars: 60, dt_s: 2.0, target: Some(Box::new(|k| { let x = -60.0 + 5.0 * k as f64; if x > -2.0 && x < 754.0 { Some([x, 250.0 + 0.3 * k as f64]) } else { None } })), merge_at: Some(80), ..base(seed) })),
            ("eclipse + intruders", Box::new(move |seed| Scene {
                target: Some(Box::new(|k| { if (100..170).contains(&k) { return None; } let a = k as f64 * 0.033; Some([380.0 + 60.0 * a.sin(), 290.0 + 40.0 * a.cos()]) })),
                intruders: vec![
                    Box::new(|k| if (20..60).contains(&k) { Some([60.0 + 13.5 * (k - 20) as f64, 120.0 + 3.6 * (k - 20) as f64]) } else { None }),
                    Box::new(|k| if (110..150).contains(&k) { Some([100.0 + 5.0 * (k - 110) as f64, 400.0 - 2.0 * (k - 110) as f64]) } else { None }),
                    Box::new(|k| if (200..225).contains(&k) { Some([700.0 - 18.0 * (k - 200) as f64, 500.0 - 12.0 * (k - 200) as f64]) } else { None }),
                ],
                ..base(seed)
            })),
        ];
        for (name, mk) in scenes.iter() {
            for mode in ["paper", "robust"] {
                let (mut vis, mut hits, mut rep, mut false_, mut absent, mut absent_quiet) = (0, 0, 0, 0, 0, 0);
                for seed in 1..=4u64 {
                    let frames = render(&mk(seed));
                    let r = if mode == "paper" { paper(&frames) } else { robust(&frames) };
                    for (k, f) in frames.iter().enumerate() {
                        let h = is_hit(f, &r.choices[k]);
                        if f.target_px.is_some() {
                            vis += 1;
                            hits += h as u32;
                        } else {
                            absent += 1;
                            absent_quiet += r.choices[k].is_none() as u32;
                        }
                        if r.choices[k].is_some() {
                            rep += 1;
                            false_ += (!h) as u32;
                        }
                    }
                }
                eprintln!(
                    "{name:22} {mode:6} hit {:6.2}% of {vis}  false {:5.2}% of {rep}  absent quiet {:6.2}% of {absent}",
                    100.0 * hits as f64 / vis.max(1) as f64,
                    100.0 * false_ as f64 / rep.max(1) as f64,
                    100.0 * absent_quiet as f64 / absent.max(1) as f64
                );
            }
        }
    }
}
