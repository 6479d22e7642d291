//! Sparse-star mount filter of the cold start: the camera mount from one to three stars a frame.
//!
//! Beside the pipeline, not inside it: the ground segment's cold start (`farnav.lost_in_space`)
//! runs it after each [`crate::FrameProcessor::process_frame`] of a frame with telemetry
//! attitude. In: the telemetry attitude, the core's mount before and after the frame, its
//! aberration quaternion and its clusters (centre, catalog id, class), plus the target centre.
//! Out: the reported mount `M`, the camera attitude `q_cam = M * q_tel`, the target's line of
//! sight from it and the 1-sigma mount uncertainty. Never: allocation per frame, file I/O,
//! panics on input, unbounded loops.
//!
//! The filter is in information form over the small rotation `theta` (camera frame) of
//! `M <- exp(theta) M`: each identified star gives two constraints (`u - p = theta x p`), a
//! random-walk drift is added per star frame, and a star farther from its prediction than the
//! gate is a wrong identification and is left out. The core's own mount step is taken when its
//! fit had `core_trust_stars` stars or more. On frames where clusters are seen but no star is
//! identified, the offsets from the brightest predicted stars to the unexplained clusters vote,
//! over the last `vote_frames` such frames, for a mount shift (a 2-D histogram of 2 px bins,
//! smoothed over neighbour bins, its peak refined by the median of the offsets near it).
//!
//! The plain reference is the Python `farnav.lost_in_space.ReferenceMountFilter`;
//! `tests/test_sparse_mount.py` holds the two equal to 1e-9 rad over simulated sequences.

use crate::{CameraModel, Error, Quat, Vec2, Vec3};
use nalgebra::Matrix3;

/// One arcsecond, radians.
pub const ARCSEC_RAD: f64 = core::f64::consts::PI / (180.0 * 3600.0);
/// Width of a vote histogram bin, pixels.
pub const VOTE_BIN_PX: f64 = 2.0;
/// Fewest vote frames before the histogram is searched for a shift.
pub const VOTE_FRAMES_MIN: usize = 3;
/// Half-width (bins) of the window about the vote peak outside which no bin may hold half its
/// votes.
const VOTE_PEAK_HALF_WINDOW: usize = 3;
/// A refined vote shift smaller than this is no shift, pixels.
const VOTE_SHIFT_MIN_PX: f64 = 1.0;
/// A predicted star votes only with a camera direction this far in front (cos of 60 deg).
const VOTE_MIN_COS_BORESIGHT: f64 = 0.5;
/// Most Jacobi iterations of the 3x3 covariance eigen-decomposition.
const EIGEN_MAX_ITERATIONS: usize = 100;
/// Largest accepted `vote_radius_px` (the histogram has `vote_radius_px + 1` bins a side).
const MAX_VOTE_RADIUS_PX: f64 = 1000.0;
/// Largest accepted `vote_frames` and `vote_stars`.
const MAX_VOTE_COUNT: u32 = 1024;

/// Parameters of the sparse-star mount filter; the Python `ColdStartConfig` mirrors them (same
/// names, TOML table `[cold_start]`).
#[derive(Debug, Clone, PartialEq)]
pub struct SparseMountConfig {
    /// Centroid noise of an identified star, pixels. Default 0.3.
    pub centroid_sigma_px: f64,
    /// A-priori 1-sigma uncertainty of the camera.toml mount, degrees. Default 0.5.
    pub mount_sigma0_deg: f64,
    /// Random walk of the mount per frame with stars (thermal drift), arcsec. Default 0.2.
    pub mount_drift_arcsec: f64,
    /// An identified star farther than this from its prediction (and than three sigma of the
    /// mount) does not update the filter, pixels. Default 3.0.
    pub gate_px: f64,
    /// Fewest identified stars for the core's own mount step to be taken. Default 8.
    pub core_trust_stars: u32,
    /// Frames in a row with clusters but no star identified after which the mount is to be
    /// checked again by lost-in-space ([`SparseMountFilter::verified`] turns false). Default 3.
    pub check_frames: u32,
    /// Frames of candidate offsets that vote for a mount shift. Default 12.
    pub vote_frames: u32,
    /// Largest offset between a predicted star and a cluster that votes, pixels. Default 60.
    pub vote_radius_px: f64,
    /// Predicted stars a frame that vote, the brightest in the field. Default 6.
    pub vote_stars: u32,
    /// Fewest votes for a shift to be taken. Default 8.
    pub vote_min: u32,
    /// Fewest frames those votes come from. Default 4.
    pub vote_min_frames: u32,
}

impl Default for SparseMountConfig {
    fn default() -> Self {
        Self {
            centroid_sigma_px: 0.3,
            mount_sigma0_deg: 0.5,
            mount_drift_arcsec: 0.2,
            gate_px: 3.0,
            core_trust_stars: 8,
            check_frames: 3,
            vote_frames: 12,
            vote_radius_px: 60.0,
            vote_stars: 6,
            vote_min: 8,
            vote_min_frames: 4,
        }
    }
}

impl SparseMountConfig {
    /// Check every field; the error names it (`cold_start.FIELD`).
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |field: &'static str, reason: &str| Err(Error::Config { field, reason: reason.to_string() });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.centroid_sigma_px) {
            return bad("cold_start.centroid_sigma_px", "must be finite and > 0");
        }
        if !positive(self.mount_sigma0_deg) {
            return bad("cold_start.mount_sigma0_deg", "must be finite and > 0");
        }
        if !(self.mount_drift_arcsec.is_finite() && self.mount_drift_arcsec >= 0.0) {
            return bad("cold_start.mount_drift_arcsec", "must be finite and >= 0");
        }
        if !(self.gate_px.is_finite() && self.gate_px >= 0.0) {
            return bad("cold_start.gate_px", "must be finite and >= 0");
        }
        if !(positive(self.vote_radius_px) && self.vote_radius_px <= MAX_VOTE_RADIUS_PX) {
            return bad("cold_start.vote_radius_px", "must be in (0, 1000]");
        }
        if !(1..=MAX_VOTE_COUNT).contains(&self.vote_frames) {
            return bad("cold_start.vote_frames", "must be in [1, 1024]");
        }
        if !(1..=MAX_VOTE_COUNT).contains(&self.vote_stars) {
            return bad("cold_start.vote_stars", "must be in [1, 1024]");
        }
        if self.check_frames == 0 {
            return bad("cold_start.check_frames", "must be at least 1");
        }
        Ok(())
    }
}

/// One cluster of a frame as the filter sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sighting {
    /// Centre x, distorted pixels.
    pub x_px: f64,
    /// Centre y, distorted pixels.
    pub y_px: f64,
    /// Catalog id (HIP) of the star the core identified it as, 0 when none.
    pub hip: u32,
    /// Neither star, nor target, nor hot spot (the clusters that vote).
    pub free: bool,
}

/// What the core did on a frame, as the filter needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoreFrame {
    /// The telemetry attitude of the frame, q_body_from_j2000.
    pub q_body_from_j2000: Quat,
    /// The core's aberration correction of the frame (eq. 24).
    pub q_aberration: Quat,
    /// The core's mount before the frame.
    pub core_mount_before: Quat,
    /// The core's mount after the frame.
    pub core_mount_after: Quat,
    /// The core's q-method ran and its mount filter was updated.
    pub attitude_updated: bool,
    /// Stars the core identified.
    pub n_stars: u32,
    /// The target centre, distorted pixels, when the core reported one.
    pub target_px: Option<Vec2>,
}

/// The values the cold start reports for a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MountReport {
    /// Camera attitude `M * q_tel`.
    pub q_cam_from_j2000: Quat,
    /// The target's unit line of sight in J2000 through `q_cam_from_j2000`, when a target.
    pub los_j2000: Option<Vec3>,
    /// The mount `M`, q_cam_from_body.
    pub q_cam_from_body: Quat,
    /// 1-sigma mount uncertainty along its worst axis, arcsec.
    pub mount_sigma_arcsec: f64,
    /// The frame had more clusters than the filter's capacity; the rest were not seen.
    pub cluster_overflow: bool,
}

/// A catalog star of the filter: its id, J2000 direction and magnitude.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Star {
    hip: u32,
    los: Vec3,
    mag: f64,
}

/// The last `vote_frames` frames of vote offsets, a ring of fixed slots.
#[derive(Debug, Clone)]
struct VoteRing {
    /// Offsets of slot `s` are `offsets[s * slot_cap .. s * slot_cap + len[s]]`.
    offsets: Vec<[f64; 2]>,
    len: Vec<usize>,
    slot_cap: usize,
    /// Frames held (at most `len.len()`), and the slot of the next frame.
    count: usize,
    next: usize,
}

impl VoteRing {
    fn new(frames: usize, slot_cap: usize) -> Self {
        Self { offsets: vec![[0.0; 2]; frames * slot_cap], len: vec![0; frames], slot_cap, count: 0, next: 0 }
    }

    fn clear(&mut self) {
        self.count = 0;
        self.next = 0;
    }

    /// The slot of a new frame, emptied (the oldest one when full); `push` then fills it.
    fn begin_frame(&mut self) -> usize {
        let s = self.next;
        self.len[s] = 0;
        self.next = (s + 1) % self.len.len();
        self.count = (self.count + 1).min(self.len.len());
        s
    }

    fn push(&mut self, slot: usize, off: [f64; 2]) -> bool {
        let n = self.len[slot];
        if n >= self.slot_cap {
            return false;
        }
        self.offsets[slot * self.slot_cap + n] = off;
        self.len[slot] = n + 1;
        true
    }

    /// The offsets of each held frame, oldest first.
    fn frames(&self) -> impl Iterator<Item = &[[f64; 2]]> + '_ {
        let k = self.len.len();
        let first = (self.next + k - self.count) % k;
        (0..self.count).map(move |i| {
            let s = (first + i) % k;
            &self.offsets[s * self.slot_cap..s * self.slot_cap + self.len[s]]
        })
    }
}

/// The vote histogram and its scratch, sized once from `vote_radius_px`.
#[derive(Debug, Clone)]
struct VoteGrid {
    /// Bin edges along either axis, as numpy's `arange(-r, r + bin, bin)`.
    edges: Vec<f64>,
    /// Smoothed votes summed over frames, and frames with a vote, row-major (x bin, y bin).
    hist: Vec<f64>,
    frames: Vec<f64>,
    /// One frame's counts, and the counts smoothed along x.
    count: Vec<f64>,
    along_x: Vec<f64>,
    /// Offsets near the peak, per axis, for the median.
    near_x: Vec<f64>,
    near_y: Vec<f64>,
}

impl VoteGrid {
    fn new(radius_px: f64, max_offsets: usize) -> Self {
        let start = -radius_px;
        let stop = radius_px + VOTE_BIN_PX;
        // numpy.arange: ceil((stop - start) / step) values start, start + step, start + i delta.
        let n = ((stop - start) / VOTE_BIN_PX).ceil().max(2.0) as usize;
        let delta = (start + VOTE_BIN_PX) - start;
        let edges: Vec<f64> = (0..n)
            .map(|i| match i {
                0 => start,
                1 => start + VOTE_BIN_PX,
                _ => start + i as f64 * delta,
            })
            .collect();
        let nb = n - 1;
        Self {
            edges,
            hist: vec![0.0; nb * nb],
            frames: vec![0.0; nb * nb],
            count: vec![0.0; nb * nb],
            along_x: vec![0.0; nb * nb],
            near_x: Vec::with_capacity(max_offsets),
            near_y: Vec::with_capacity(max_offsets),
        }
    }

    fn bins(&self) -> usize {
        self.edges.len() - 1
    }

    /// The bin of `v` as numpy's histogram: `[e_k, e_k+1)`, the last bin closed; None outside.
    fn bin(&self, v: f64) -> Option<usize> {
        let e = &self.edges;
        if !(v >= e[0] && v <= e[e.len() - 1]) {
            return None;
        }
        let k = e.partition_point(|&x| x <= v);
        Some((k - 1).min(self.bins() - 1))
    }

    /// Add one frame's offsets: counts, smoothed over the 3 x 3 neighbour bins.
    fn add_frame(&mut self, offsets: &[[f64; 2]]) {
        let nb = self.bins();
        self.count.iter_mut().for_each(|c| *c = 0.0);
        for o in offsets {
            if let (Some(i), Some(j)) = (self.bin(o[0]), self.bin(o[1])) {
                self.count[i * nb + j] += 1.0;
            }
        }
        for i in 0..nb {
            for j in 0..nb {
                let mut s = self.count[i * nb + j];
                if i > 0 {
                    s += self.count[(i - 1) * nb + j];
                }
                if i + 1 < nb {
                    s += self.count[(i + 1) * nb + j];
                }
                self.along_x[i * nb + j] = s;
            }
        }
        for i in 0..nb {
            for j in 0..nb {
                let row = &self.along_x[i * nb..(i + 1) * nb];
                let mut s = row[j];
                if j > 0 {
                    s += row[j - 1];
                }
                if j + 1 < nb {
                    s += row[j + 1];
                }
                self.hist[i * nb + j] += s;
                if s > 0.0 {
                    self.frames[i * nb + j] += 1.0;
                }
            }
        }
    }

    /// The peak bin `(i, j)` of the summed histogram if it has enough votes from enough frames
    /// and stands out (no bin outside its 7 x 7 window with half its votes).
    fn peak(&self, vote_min: f64, vote_min_frames: f64) -> Option<(usize, usize)> {
        let nb = self.bins();
        let mut best = 0;
        for k in 1..self.hist.len() {
            if self.hist[k] > self.hist[best] {
                best = k;
            }
        }
        let (i, j) = (best / nb, best % nb);
        let top = self.hist[best];
        if top < vote_min || self.frames[best] < vote_min_frames {
            return None;
        }
        let w = VOTE_PEAK_HALF_WINDOW;
        let (i0, i1, j0, j1) = (i.saturating_sub(w), i + w + 1, j.saturating_sub(w), j + w + 1);
        for a in 0..nb {
            for b in 0..nb {
                let inside = a >= i0 && a < i1 && b >= j0 && b < j1;
                if !inside && self.hist[a * nb + b] > 0.5 * top {
                    return None;
                }
            }
        }
        Some((i, j))
    }
}

/// Median of `v` as numpy's (the mean of the two middle values of an even count); sorts `v`.
fn median(v: &mut [f64]) -> f64 {
    v.sort_unstable_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// The sparse-star mount filter (module doc): configured once, then [`Self::step`] per frame
/// with telemetry attitude.
#[derive(Debug, Clone)]
pub struct SparseMountFilter {
    config: SparseMountConfig,
    camera: CameraModel,
    /// Catalog stars in catalog order, and their indices sorted by id (stable).
    stars: Vec<Star>,
    by_hip: Vec<u32>,
    mount: Quat,
    info: Matrix3<f64>,
    verified: bool,
    n_dark: u32,
    /// The frame's clusters (capacity `max_clusters`).
    sightings: Vec<Sighting>,
    /// Identified stars of the frame: measured and J2000 directions, then predicted ones.
    u: Vec<Vec3>,
    r: Vec<Vec3>,
    /// The brightest predicted stars of a dark frame: (magnitude, catalog index, pixel).
    predicted: Vec<(f64, usize, Vec2)>,
    votes: VoteRing,
    grid: VoteGrid,
}

impl SparseMountFilter {
    /// A filter with the a-priori mount `q_cam_from_body_prior` and its uncertainty
    /// `mount_sigma0_deg`, for `camera` and a catalog of `hip` ids, unit J2000 directions
    /// `los_j2000` and magnitudes `mag` (the stars the core identifies against); frames of up to
    /// `max_clusters` clusters.
    pub fn new(
        config: SparseMountConfig,
        camera: CameraModel,
        hip: &[u32],
        los_j2000: &[Vec3],
        mag: &[f64],
        q_cam_from_body_prior: Quat,
        max_clusters: usize,
    ) -> crate::Result<Self> {
        config.validate()?;
        if hip.len() != los_j2000.len() || hip.len() != mag.len() {
            return Err(Error::Config { field: "catalog", reason: format!("{} ids, {} directions and {} magnitudes", hip.len(), los_j2000.len(), mag.len()) });
        }
        if let Some(i) = (0..hip.len()).find(|&i| !(mag[i].is_finite() && los_j2000[i].iter().all(|v| v.is_finite()))) {
            return Err(Error::Config { field: "catalog", reason: format!("star {i}: direction or magnitude not finite") });
        }
        if max_clusters == 0 || max_clusters > 1 << 24 {
            return Err(Error::Config { field: "capacities.max_clusters", reason: "must be in [1, 2**24]".into() });
        }
        let stars: Vec<Star> = (0..hip.len()).map(|i| Star { hip: hip[i], los: los_j2000[i], mag: mag[i] }).collect();
        let mut by_hip: Vec<u32> = (0..stars.len() as u32).collect();
        by_hip.sort_by_key(|&i| stars[i as usize].hip);
        let slot_cap = max_clusters * config.vote_stars as usize;
        let vote_frames = config.vote_frames as usize;
        let grid = VoteGrid::new(config.vote_radius_px, slot_cap * vote_frames);
        let mut f = Self {
            camera,
            stars,
            by_hip,
            mount: q_cam_from_body_prior,
            info: Matrix3::identity(),
            verified: false,
            n_dark: 0,
            sightings: Vec::with_capacity(max_clusters),
            u: Vec::with_capacity(max_clusters),
            r: Vec::with_capacity(max_clusters),
            predicted: Vec::with_capacity(config.vote_stars as usize + 1),
            votes: VoteRing::new(vote_frames, slot_cap),
            grid,
            config,
        };
        f.info = Matrix3::identity() / f.config.mount_sigma0_deg.to_radians().powi(2);
        Ok(f)
    }

    /// The parameters the filter was configured with.
    pub fn config(&self) -> &SparseMountConfig {
        &self.config
    }

    /// The mount `M`, q_cam_from_body.
    pub fn mount(&self) -> Quat {
        self.mount
    }

    /// The filter's information matrix of the mount rotation, 1/rad^2.
    pub fn information(&self) -> Matrix3<f64> {
        self.info
    }

    /// The mount is confirmed by stars (or lost-in-space) since the last check became due.
    pub fn verified(&self) -> bool {
        self.verified
    }

    /// Mark the mount confirmed (lost-in-space agreed with it) or due for a check.
    pub fn set_verified(&mut self, v: bool) {
        self.verified = v;
    }

    /// Frames in a row with clusters but no identified star.
    pub fn dark_frames(&self) -> u32 {
        self.n_dark
    }

    /// Replace the mount (a lost-in-space solution) with 1-sigma uncertainty `sigma_rad` on
    /// each axis; forgets the votes.
    pub fn set_mount(&mut self, q_cam_from_body: Quat, sigma_rad: f64) -> crate::Result<()> {
        if !(sigma_rad.is_finite() && sigma_rad > 0.0) {
            return Err(Error::Input { field: "sigma_rad", reason: format!("must be finite and > 0, got {sigma_rad}") });
        }
        self.mount = q_cam_from_body;
        self.info = Matrix3::identity() / (sigma_rad * sigma_rad);
        self.votes.clear();
        Ok(())
    }

    /// The attitude to give the core so that its prior camera attitude is `M * q_tel` whatever
    /// its own mount `core_mount` holds: `core_mount^-1 * M * q_tel`.
    pub fn core_attitude(&self, core_mount: &Quat, q_body_from_j2000: &Quat) -> Quat {
        core_mount.inverse() * self.mount * q_body_from_j2000
    }

    /// 1-sigma uncertainty of the mount along its worst axis, arcsec.
    pub fn mount_sigma_arcsec(&self) -> f64 {
        let Some(cov) = self.info.try_inverse() else {
            return f64::INFINITY;
        };
        let cov = (cov + cov.transpose()) * 0.5;
        let worst = match cov.try_symmetric_eigen(f64::EPSILON, EIGEN_MAX_ITERATIONS) {
            Some(e) => e.eigenvalues.max(),
            None => cov.trace(), // an upper bound of the largest eigenvalue
        };
        worst.max(0.0).sqrt() / ARCSEC_RAD
    }

    /// Learn from the core's result on a frame with telemetry attitude; `clusters` are the
    /// frame's clusters in the core's order (those past the capacity are not seen, and flagged).
    pub fn step(&mut self, frame: &CoreFrame, clusters: impl IntoIterator<Item = Sighting>) -> MountReport {
        self.sightings.clear();
        let mut overflow = false;
        for s in clusters {
            if self.sightings.len() == self.sightings.capacity() {
                overflow = true;
                break;
            }
            self.sightings.push(s);
        }
        if frame.attitude_updated && frame.n_stars >= self.config.core_trust_stars {
            self.mount = frame.core_mount_after * frame.core_mount_before.inverse() * self.mount;
        }
        let q_tel = frame.q_body_from_j2000;
        if self.sightings.iter().any(|s| s.hip > 0) {
            self.n_dark = 0;
            self.verified = true;
            self.star_update(&frame.q_aberration, &q_tel);
        } else {
            self.dark_frame(&frame.q_aberration, &q_tel);
        }
        let q_cam = self.mount * q_tel;
        let los_j2000 = frame.target_px.map(|p| q_cam.inverse() * self.camera.unproject(&p));
        MountReport {
            q_cam_from_j2000: q_cam,
            los_j2000,
            q_cam_from_body: self.mount,
            mount_sigma_arcsec: self.mount_sigma_arcsec(),
            cluster_overflow: overflow,
        }
    }

    /// The catalog index of id `hip` (the first of equal ids), if any.
    fn star_of(&self, hip: u32) -> Option<usize> {
        let k = self.by_hip.partition_point(|&i| self.stars[i as usize].hip < hip);
        let i = *self.by_hip.get(k)? as usize;
        (self.stars[i].hip == hip).then_some(i)
    }

    /// One information-form update from the frame's identified stars.
    fn star_update(&mut self, q_ab: &Quat, q_tel: &Quat) {
        self.u.clear();
        self.r.clear();
        for k in 0..self.sightings.len() {
            let s = self.sightings[k];
            if s.hip == 0 {
                continue;
            }
            if let Some(i) = self.star_of(s.hip) {
                self.u.push(self.camera.unproject(&Vec2::new(s.x_px, s.y_px)));
                self.r.push(self.stars[i].los);
            }
        }
        if self.u.is_empty() {
            return;
        }
        let drift = (self.config.mount_drift_arcsec * ARCSEC_RAD).powi(2);
        if let Some(cov) = self.info.try_inverse() {
            if let Some(info) = (cov + Matrix3::identity() * drift).try_inverse() {
                self.info = info;
            }
        }
        let q_app = q_ab.inverse() * self.mount * q_tel;
        let gate = (self.config.gate_px / self.camera.fx).max(3.0 * self.mount_sigma_arcsec() * ARCSEC_RAD);
        let w = 1.0 / (self.config.centroid_sigma_px / self.camera.fx).powi(2);
        let mut ppt = Matrix3::zeros();
        let mut cross = Vec3::zeros();
        let mut n = 0usize;
        for k in 0..self.u.len() {
            let p = q_app * self.r[k];
            let u = self.u[k];
            if !((u - p).norm() <= gate) {
                continue;
            }
            ppt += p * p.transpose();
            cross += p.cross(&u);
            n += 1;
        }
        if n == 0 {
            return;
        }
        let h = (Matrix3::identity() * n as f64 - ppt) * w;
        let g = cross * w;
        let Some(theta) = (self.info + h).lu().solve(&g) else {
            return;
        };
        if !theta.iter().all(|v| v.is_finite()) {
            return;
        }
        self.info += h;
        self.mount = Quat::from_scaled_axis(theta) * self.mount;
    }

    /// A frame with clusters but no star identified: count it, and let the offsets from its
    /// brightest predicted stars to its unexplained clusters vote for a mount shift.
    fn dark_frame(&mut self, q_ab: &Quat, q_tel: &Quat) {
        if !self.sightings.iter().any(|s| s.free) {
            return;
        }
        self.n_dark += 1;
        if self.n_dark >= self.config.check_frames {
            self.verified = false;
        }
        let q_app = q_ab.inverse() * self.mount * q_tel;
        let r = self.config.vote_radius_px;
        let k_max = self.config.vote_stars as usize;
        self.predicted.clear();
        for (i, star) in self.stars.iter().enumerate() {
            let d = q_app * star.los;
            if !(d.z > VOTE_MIN_COS_BORESIGHT) {
                continue;
            }
            let Some(px) = self.camera.project(&d) else { continue };
            if !self.camera.in_image(&px, -r) {
                continue;
            }
            // The brightest k_max, ties in catalog order (a stable sort by magnitude).
            let at = self.predicted.partition_point(|p| p.0 <= star.mag);
            if at < k_max {
                if self.predicted.len() == k_max {
                    self.predicted.pop();
                }
                self.predicted.insert(at, (star.mag, i, px));
            }
        }
        if self.predicted.is_empty() {
            return;
        }
        let slot = self.votes.begin_frame();
        for s in self.sightings.iter().filter(|s| s.free) {
            for &(_, _, p) in &self.predicted {
                let off = [s.x_px - p.x, s.y_px - p.y];
                if off[0].hypot(off[1]) <= r {
                    self.votes.push(slot, off);
                }
            }
        }
        self.try_votes();
    }

    /// Take the mount shift the votes agree on, if they do.
    fn try_votes(&mut self) {
        if self.votes.count < VOTE_FRAMES_MIN {
            return;
        }
        let grid = &mut self.grid;
        grid.hist.iter_mut().for_each(|v| *v = 0.0);
        grid.frames.iter_mut().for_each(|v| *v = 0.0);
        for off in self.votes.frames() {
            grid.add_frame(off);
        }
        let Some((i, j)) = grid.peak(self.config.vote_min as f64, self.config.vote_min_frames as f64) else {
            return;
        };
        let mut dx = 0.5 * (grid.edges[i] + grid.edges[i + 1]);
        let mut dy = 0.5 * (grid.edges[j] + grid.edges[j + 1]);
        grid.near_x.clear();
        grid.near_y.clear();
        for off in self.votes.frames().flatten() {
            if (off[0] - dx).hypot(off[1] - dy) <= 1.5 * VOTE_BIN_PX && grid.near_x.len() < grid.near_x.capacity() {
                grid.near_x.push(off[0]);
                grid.near_y.push(off[1]);
            }
        }
        if grid.near_x.len() >= self.config.vote_min as usize {
            dx = median(&mut grid.near_x);
            dy = median(&mut grid.near_y);
        }
        if dx.hypot(dy) < VOTE_SHIFT_MIN_PX {
            return;
        }
        let c = Vec2::new(self.camera.cx, self.camera.cy);
        let a = self.camera.unproject(&c);
        let b = self.camera.unproject(&(c + Vec2::new(dx, dy)));
        let Some(rot) = Quat::rotation_between(&a, &b) else {
            return;
        };
        self.mount = rot * self.mount;
        self.info = Matrix3::identity() / (2.0 * VOTE_BIN_PX / self.camera.fx).powi(2);
        self.votes.clear();
        self.n_dark = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A field of stars about the boresight of the identity attitude, 1 deg apart.
    fn field() -> (Vec<u32>, Vec<Vec3>, Vec<f64>) {
        let mut hip = Vec::new();
        let mut los = Vec::new();
        let mut mag = Vec::new();
        for (k, (a, b)) in [(-3.0, -2.0), (2.5, 1.0), (0.5, -3.5), (-1.0, 3.0), (3.5, 3.5), (-3.5, 0.5)].iter().enumerate() {
            hip.push(100 + k as u32);
            los.push(Vec3::new(f64::to_radians(*a), f64::to_radians(*b), 1.0).normalize());
            mag.push(3.0 + k as f64 * 0.5);
        }
        (hip, los, mag)
    }

    fn filter(config: SparseMountConfig) -> SparseMountFilter {
        let (hip, los, mag) = field();
        SparseMountFilter::new(config, CameraModel::vbs(), &hip, &los, &mag, Quat::identity(), 64).unwrap()
    }

    fn frame() -> CoreFrame {
        let q = Quat::identity();
        CoreFrame { q_body_from_j2000: q, q_aberration: q, core_mount_before: q, core_mount_after: q, attitude_updated: false, n_stars: 0, target_px: None }
    }

    #[test]
    fn test_bad_config_names_the_field() {
        let c = SparseMountConfig { vote_radius_px: f64::NAN, ..Default::default() };
        assert!(matches!(c.validate(), Err(Error::Config { field: "cold_start.vote_radius_px", .. })));
        let c = SparseMountConfig { check_frames: 0, ..Default::default() };
        assert!(matches!(c.validate(), Err(Error::Config { field: "cold_start.check_frames", .. })));
        assert!(SparseMountConfig::default().validate().is_ok());
    }

    #[test]
    fn test_vote_bins_are_numpy_histogram_bins() {
        let g = VoteGrid::new(60.0, 1);
        assert_eq!(g.edges.len(), 61);
        assert_eq!((g.edges[0], g.edges[60]), (-60.0, 60.0));
        assert_eq!(g.bin(-60.0), Some(0));
        assert_eq!(g.bin(-58.0), Some(1)); // left-closed
        assert_eq!(g.bin(59.999), Some(59));
        assert_eq!(g.bin(60.0), Some(59)); // the last bin is closed
        assert_eq!(g.bin(60.001), None);
        assert_eq!(g.bin(f64::NAN), None);
        // A radius that is not a multiple of the bin: the last edge passes it, as numpy's arange.
        let g = VoteGrid::new(59.5, 1);
        assert_eq!(g.edges.len(), 61);
        assert_eq!(g.edges[60], 60.5);
    }

    #[test]
    fn test_dark_frames_vote_for_the_shift_of_every_star() {
        let mut f = filter(SparseMountConfig::default());
        let cam = CameraModel::vbs();
        let (_, los, _) = field();
        let shift = Vec2::new(17.0, -9.0);
        let mut last = f.mount();
        for k in 0..6 {
            let seen = los.iter().filter_map(|d| cam.project(d)).map(|p| p + shift);
            let sightings = seen.map(|p| Sighting { x_px: p.x, y_px: p.y, hip: 0, free: true });
            let report = f.step(&frame(), sightings);
            assert!(!report.cluster_overflow);
            last = f.mount();
            if k < 2 {
                assert_eq!(last, Quat::identity(), "no shift before three vote frames");
            }
        }
        // Where the mount now puts the first star: within a pixel of where it was seen.
        let p = cam.project(&(last * los[0])).unwrap();
        let seen = cam.project(&los[0]).unwrap() + shift;
        assert!((p - seen).norm() < 1.0, "{p} vs {seen}");
        // The shift's uncertainty: two bins, on each axis.
        let sigma = 2.0 * VOTE_BIN_PX / cam.fx / ARCSEC_RAD;
        assert!((f.mount_sigma_arcsec() - sigma).abs() < 1e-6 * sigma);
    }

    #[test]
    fn test_one_star_moves_the_mount_to_explain_it() {
        let mut f = filter(SparseMountConfig::default());
        let cam = CameraModel::vbs();
        let (hip, los, _) = field();
        let truth = Quat::from_scaled_axis(Vec3::new(1e-4, -2e-4, 3e-4));
        let p = cam.project(&(truth * los[1])).unwrap();
        let sightings = [Sighting { x_px: p.x, y_px: p.y, hip: hip[1], free: false }];
        let report = f.step(&frame(), sightings);
        let now = cam.project(&(report.q_cam_from_body * los[1])).unwrap();
        assert!((now - p).norm() < 0.01, "{now} vs {p}");
        // Two constraints: the axis along the star keeps its a-priori sigma (plus the drift).
        assert!(report.mount_sigma_arcsec > 0.5 * 3600.0);
        assert!(f.verified() && f.dark_frames() == 0);
        // An unknown id is no star: nothing moves, and the frame is not dark (it has a star id).
        let before = f.mount();
        f.step(&frame(), [Sighting { x_px: 10.0, y_px: 10.0, hip: 7, free: false }]);
        assert_eq!(f.mount(), before);
    }

    #[test]
    fn test_core_step_only_with_enough_stars() {
        let mut f = filter(SparseMountConfig::default());
        let step = Quat::from_scaled_axis(Vec3::new(0.0, 0.0, 1e-3));
        let mut fr = CoreFrame { core_mount_after: step, attitude_updated: true, n_stars: 7, ..frame() };
        f.step(&fr, []);
        assert_eq!(f.mount(), Quat::identity());
        fr.n_stars = 8;
        f.step(&fr, []);
        assert!((f.mount().angle_to(&step)).abs() < 1e-15);
    }

    #[test]
    fn test_a_full_frame_is_flagged_not_grown() {
        let (hip, los, mag) = field();
        let mut f = SparseMountFilter::new(SparseMountConfig::default(), CameraModel::vbs(), &hip, &los, &mag, Quat::identity(), 2).unwrap();
        let s = Sighting { x_px: 1.0, y_px: 1.0, hip: 0, free: true };
        assert!(f.step(&frame(), [s, s, s]).cluster_overflow);
        assert!(!f.step(&frame(), [s, s]).cluster_overflow);
    }
}
