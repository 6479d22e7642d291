//! Test scenes of star identification (paper 2.1, eq. 4 cases): a random uniform sky, frames of
//! detected clusters under a true attitude with missing stars and spurious clusters, priors off by
//! a tilt and a roll, and the score of a result against the truth. Tests only.

use super::{StarIdConfig, StarIdMethod, StarIdStats, StarIdentifier, StarMatch};
use crate::camera::CameraModel;
use crate::catalog::StarCatalog;
use crate::detect::Cluster;
use crate::{Quat, Vec3};

/// Deterministic generator for tests (64-bit LCG, top 53 bits).
pub(super) struct Lcg(pub(super) u64);
impl Lcg {
    pub(super) fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    pub(super) fn gauss(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * core::f64::consts::PI * u2).cos()
    }
}

/// Uniform sky to magnitude 7.5, ~90 stars in the VBS field.
pub(super) fn random_catalog(seed: u64) -> StarCatalog {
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
pub(super) struct Frame {
    pub(super) clusters: Vec<Cluster>,
    pub(super) truth: Vec<Option<u32>>,
}

pub(super) fn make_frame(cat: &StarCatalog, cam: &CameraModel, q_true: &Quat, seed: u64, missing: f64, n_spurious: usize) -> Frame {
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

pub(super) fn q_true() -> Quat {
    Quat::from_euler_angles(0.4, -1.1, 2.3)
}

/// Prior = error * truth: `tilt_deg` about the camera axis (cos 30, sin 30, 0), then
/// `roll_deg` about the boresight.
pub(super) fn prior(q: &Quat, tilt_deg: f64, roll_deg: f64) -> Quat {
    let axis = nalgebra::Unit::new_normalize(Vec3::new(30f64.to_radians().cos(), 30f64.to_radians().sin(), 0.0));
    let e = Quat::from_axis_angle(&Vec3::z_axis(), roll_deg.to_radians()) * Quat::from_axis_angle(&axis, tilt_deg.to_radians());
    e * q
}

/// (correct, wrong, stars with a cluster).
pub(super) fn score(frame: &Frame, out: &[StarMatch]) -> (usize, usize, usize) {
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

pub(super) fn run(method: StarIdMethod, tilt_deg: f64, roll_deg: f64, seed: u64) -> (usize, usize, usize, StarIdStats) {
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
pub(super) fn distorted_camera(trial: usize) -> CameraModel {
    let mut cam = CameraModel::vbs();
    cam.radial = [[2.6e-8, -3e-7, 1e-7, 0.0][trial % 4], [0.0, 1e-13, -2e-13][trial % 3], [0.0, 1e-19][trial % 2]];
    cam.tangential = [[0.0, 2e-5, -3e-5][trial % 3], [0.0, -1e-5][trial % 2]];
    cam
}
