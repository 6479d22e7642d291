//! Synthetic multi-frame scenes for the tracking and target tests (paper 2.2-2.3 scenarios):
//! catalog stars seen through a commanded attitude with jitter and telemetry noise, a target,
//! hot pixels, intruders, cosmic rays, as the clusters and star marks a frame would give.
//! Deterministic (a hand-written LCG). Tests only.

use super::TrackFrame;
use crate::camera::CameraModel;
use crate::detect::Cluster;
use crate::{Quat, Vec2, Vec3};

/// A tracker's input of one frame.
pub fn track_frame<'a>(c: &'a [Cluster], star: &'a [Option<u32>], q: &'a Quat, t: f64, cam: &'a CameraModel) -> TrackFrame<'a> {
    TrackFrame { clusters: c, star, q_cam_from_j2000: q, t_j2000_s: t, camera: cam }
}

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
