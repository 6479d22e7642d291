//! Prediction (paper 2.1, eq. 4): the catalog stars of the field rotated into the camera frame
//! with the apparent attitude and projected with the camera model h, brightest first; a
//! division-free pre-test drops most stars outside the search region before projecting, and a
//! radix sort on the brightness ranks orders them. In: catalog, camera, attitude; out: `pred`.
//! Never allocates (the cone query's buffer is sized at construction, an overflow lowers the
//! magnitude limit and is reported); the plain references are the exact region test and a
//! comparison sort, which the tests compare against.

use super::{PredictedStar, StarIdentifier, VOTE_BIN_PX};
use crate::camera::CameraModel;
use crate::catalog::{CellStar, StarCatalog};
use crate::{Quat, Vec2, Vec3};
use nalgebra::Matrix3;

/// Lowered magnitude limits tried when the cone query overflows its buffer.
const MAG_RETRIES: usize = 8;

/// A star of the cone projected into the search region, before the brightness ordering.
#[derive(Debug, Clone, Copy)]
pub(super) struct Candidate {
    /// The prediction, at its prior pixel.
    pred: PredictedStar,
    /// Brightness rank.
    rank: u32,
}

impl StarIdentifier {
    /// Eq. 4: rotate the catalog stars of the field into the camera frame and project them.
    /// Returns true when the capacity cut some stars.
    pub(super) fn predict(&mut self, catalog: &StarCatalog, camera: &CameraModel, q: &Quat, margin_rad: f64) -> bool {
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

    /// Re-predict every star with `q_corr * r_cam`.
    pub(super) fn apply_correction(&mut self, camera: &CameraModel, q_corr: &Quat) {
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
    pub(super) fn apply_offset(&mut self, dx: f64, dy: f64) {
        for p in self.pred.iter_mut() {
            p.x = p.x_prior + dx;
            p.y = p.y_prior + dy;
        }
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
    use super::super::fixtures::*;
    use super::super::{StarIdConfig, StarIdMethod};
    use super::*;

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
}
