//! Consensus (paper 2.1, robust mode; steps 1-4 of the stage doc): the small rotation of the
//! camera frame that makes the most predicted stars land on clusters, found by offset votes in a
//! hash histogram, verified by matching, and fitted by Gauss-Newton on the matched directions;
//! the fast path keeps the prior when the tight matches say it is good. In: predicted stars,
//! indexed clusters; out: the correction and its pairs, or the prior, or a failure. Work and
//! memory are bounded at construction: no allocation, no panic.

use super::{StarIdentifier, MAX_CANDIDATES, MAX_CONSENSUS_RMS_FRACTION, VOTE_BIN_PX};
use crate::camera::CameraModel;
use crate::detect::Cluster;
use crate::{Quat, Vec2, Vec3};
use nalgebra::Matrix3;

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

/// One cell of the offset vote table.
#[derive(Debug, Clone, Copy)]
pub(super) struct VoteCell {
    key: u64,
    count: u32,
    sum_dx: f64,
    sum_dy: f64,
}

const EMPTY_KEY: u64 = u64::MAX;

impl VoteCell {
    pub(super) const EMPTY: VoteCell = VoteCell { key: EMPTY_KEY, count: 0, sum_dx: 0.0, sum_dy: 0.0 };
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
pub(super) enum Consensus {
    /// The prior explains the stars (fast path).
    Prior,
    /// A correction explains them better.
    Corrected(Solution),
    /// No consistent solution.
    Failed,
}

/// A candidate correction and how well it explains the stars.
#[derive(Debug, Clone, Copy)]
pub(super) struct Solution {
    pub(super) q_corr: Quat,
    n_matched: usize,
    rms_px: f64,
}

impl StarIdentifier {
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

    /// Unit camera directions of all clusters, for the rotation fits (from `dirs` where given).
    pub(super) fn unproject_clusters(&mut self, clusters: &[Cluster], camera: &CameraModel, dirs: &[(Vec3, bool)]) {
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
    pub(super) fn consensus(&mut self, clusters: &[Cluster], camera: &CameraModel) -> Consensus {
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
        let bound_px = vote_bound_px(camera, self.config.max_prior_error_deg.to_radians());
        self.select_anchors(clusters, all);
        self.cast_votes(clusters, bound_px);
        self.pick_candidates();
    }

    /// The anchor clusters: every good one, or (not `all`) the brightest `max_anchor_clusters`.
    #[inline]
    fn select_anchors(&mut self, clusters: &[Cluster], all: bool) {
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
    }

    /// Offset votes `cluster - star` (within `bound_px`) of every anchor cluster against the
    /// brightest predicted stars into the hash histogram (emptied first); stops when the table
    /// is full.
    #[inline]
    fn cast_votes(&mut self, clusters: &[Cluster], bound_px: f64) {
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
    }

    /// The best [`MAX_CANDIDATES`] bins by the votes of their 3 x 3 neighbourhood, peaks at
    /// least 3 bins apart, into `candidates` (votes, mean dx, mean dy).
    #[inline]
    fn pick_candidates(&mut self) {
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

/// Largest offset the prior error `margin_rad` can cause, pixels: tilt (f * err) plus roll at
/// the corners (rho * err), with a margin of two bins.
#[inline]
fn vote_bound_px(camera: &CameraModel, margin_rad: f64) -> f64 {
    let half_diag_px = 0.5 * ((camera.width as f64).powi(2) + (camera.height as f64).powi(2)).sqrt();
    margin_rad * (camera.fx.abs().max(camera.fy.abs()) + half_diag_px) * 1.1 + 2.0 * VOTE_BIN_PX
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

#[cfg(test)]
mod tests {
    use super::super::fixtures::*;
    use super::super::{PredictedStar, StarIdConfig, StarIdMethod, StarIdentifier};
    use super::*;
    use crate::detect::flags as dflags;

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
