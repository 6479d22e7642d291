//! Synthetic far-range sequences for the golden tests, built without the code under test (the
//! projection below is the sequence format's camera model written out again, the aberration is
//! first-order stellar aberration, the annual velocity the paper's eq. 19).
//!
//! A random uniform sky to magnitude 7.5, the VBS camera, a camera attitude rotating at
//! `rate_deg_per_frame`, stars as pixel-integrated Gaussians on a pedestal with deterministic
//! LCG noise, a target drifting slowly in the image (target pointing), and two hot pixels.

#![allow(dead_code)]

use farnav_core::{CameraModel, Quat, StarCatalog, Vec2, Vec3};

/// Deterministic generator (64-bit LCG, top 53 bits).
#[derive(Debug, Clone)]
pub struct Lcg(pub u64);

impl Lcg {
    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Approximately standard normal (Irwin-Hall of 4 uniforms, unit variance).
    pub fn normal_fast(&mut self) -> f64 {
        (self.uniform() + self.uniform() + self.uniform() + self.uniform() - 2.0) * 3f64.sqrt()
    }
}

/// Speed of light, m/s.
pub const C: f64 = 299_792_458.0;

/// erf with |error| < 1.5e-7 (Abramowitz and Stegun 7.1.26).
pub fn erf(x: f64) -> f64 {
    let s = x.signum();
    let x = x.abs();
    let t = 1.0 / (1.0 + 0.3275911 * x);
    let y = 1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t * (-x * x).exp();
    s * y
}

/// The spec's camera model written out (VBS intrinsics), independent of `CameraModel::project`.
pub fn project_vbs(d: &Vec3) -> Option<Vec2> {
    if d.z <= 0.0 {
        return None;
    }
    let fx = 20.187 / 8.6e-3;
    let fy = 20.187 / 8.3e-3;
    let xu = fx * d.x / d.z;
    let yu = fy * d.y / d.z;
    let r2 = xu * xu + yu * yu;
    let k = 1.0 + 2.6e-8 * r2;
    Some(Vec2::new(396.0 + xu * k, 289.0 + yu * k))
}

/// Earth velocity of the paper's eq. 19, m/s, J2000.
pub fn annual_velocity(t_j2000_s: f64) -> Vec3 {
    let v = 29_782.0;
    let phi = 1.75337 + 1.99106e-7 * t_j2000_s;
    let beta = 23.439096f64.to_radians();
    Vec3::new(-v * phi.sin(), v * phi.cos() * beta.cos(), v * phi.cos() * beta.sin())
}

/// Apparent direction of a star of geometric direction `u` for an observer moving at `v` (m/s),
/// to first order in v/c.
pub fn aberrate(u: &Vec3, v: &Vec3) -> Vec3 {
    (u + v / C).normalize()
}

/// Scenario parameters.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub n_frames: usize,
    pub dt_s: f64,
    pub t0_j2000_s: f64,
    /// Camera rotation per frame, degrees (about a fixed inertial axis).
    pub rate_deg_per_frame: f64,
    /// Error of the a-priori mount: tilt, degrees.
    pub prior_error_deg: f64,
    /// Error of the a-priori mount: roll about the boresight, degrees.
    pub prior_roll_deg: f64,
    /// Orbital velocity, J2000, m/s.
    pub v_orbital: Vec3,
    /// Target start pixel and drift per frame, pixels.
    pub target_xy0: [f64; 2],
    pub target_drift: [f64; 2],
    pub target_flux: f64,
    pub hot_pixels: [[usize; 2]; 2],
    pub hot_value: u16,
    pub background: f64,
    pub noise_sigma: f64,
    pub psf_sigma: f64,
    /// Counts of a magnitude-0 star.
    pub flux_mag0: f64,
    pub seed: u64,
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            n_frames: 30,
            dt_s: 4.0,
            t0_j2000_s: 388_713_600.0, // 2012-04-25
            rate_deg_per_frame: 0.1,
            prior_error_deg: 0.3,
            prior_roll_deg: 0.0,
            v_orbital: Vec3::new(-3_200.0, 6_100.0, 3_300.0),
            target_xy0: [310.0, 240.0],
            target_drift: [0.45, 0.25],
            target_flux: 4_000.0,
            hot_pixels: [[120, 410], [640, 130]],
            hot_value: 3_500,
            background: 200.0,
            noise_sigma: 6.0,
            psf_sigma: 0.8,
            flux_mag0: 160_000.0,
            seed: 2024,
        }
    }
}

/// One rendered frame with its truth.
#[derive(Debug, Clone)]
pub struct SimFrame {
    pub image: Vec<u16>,
    pub t_j2000_s: f64,
    pub q_body_from_j2000: Quat,
    pub v_orbital: Vec3,
    /// True camera attitude.
    pub q_cam_from_j2000: Quat,
    pub target_xy: [f64; 2],
    pub target_los_j2000: Vec3,
}

/// A whole sequence.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub catalog: StarCatalog,
    pub camera: CameraModel,
    pub q_cam_from_body_true: Quat,
    pub q_cam_from_body_prior: Quat,
    pub frames: Vec<SimFrame>,
    pub scenario: Scenario,
}

/// Random sky: RA, Dec uniform on the sphere; N(<m) ~ 10^(0.45 m) up to 7.5.
pub fn random_catalog(seed: u64, n: usize) -> StarCatalog {
    let mut rng = Lcg(seed);
    let mut ra = Vec::with_capacity(n);
    let mut dec = Vec::with_capacity(n);
    let mut mag = Vec::with_capacity(n);
    for _ in 0..n {
        ra.push(rng.uniform() * 2.0 * std::f64::consts::PI);
        dec.push((2.0 * rng.uniform() - 1.0).asin());
        mag.push(7.5 + rng.uniform().max(1e-12).log10() / 0.45);
    }
    let id: Vec<u32> = (0..n as u32).map(|i| 100_000 + i).collect();
    StarCatalog::new(&ra, &dec, &mag, &id).expect("valid catalog")
}

/// Unit direction of a distorted VBS pixel (fixed-point inverse of `project_vbs`).
pub fn unproject_vbs(p: &[f64; 2]) -> Vec3 {
    let fx = 20.187 / 8.6e-3;
    let fy = 20.187 / 8.3e-3;
    let (xd, yd) = (p[0] - 396.0, p[1] - 289.0);
    let (mut xu, mut yu) = (xd, yd);
    for _ in 0..50 {
        let k = 1.0 + 2.6e-8 * (xu * xu + yu * yu);
        xu = xd / k;
        yu = yd / k;
    }
    Vec3::new(xu / fx, yu / fy, 1.0).normalize()
}

fn add_gaussian(img: &mut [f64], w: usize, h: usize, x0: f64, y0: f64, flux: f64, sigma: f64) {
    let r = (4.0 * sigma).ceil() as i64 + 1;
    let (cx, cy) = (x0.round() as i64, y0.round() as i64);
    let s = std::f64::consts::SQRT_2 * sigma;
    for y in (cy - r)..=(cy + r) {
        if y < 0 || y >= h as i64 {
            continue;
        }
        let fy = 0.5 * (erf((y as f64 + 0.5 - y0) / s) - erf((y as f64 - 0.5 - y0) / s));
        for x in (cx - r)..=(cx + r) {
            if x < 0 || x >= w as i64 {
                continue;
            }
            let fx = 0.5 * (erf((x as f64 + 0.5 - x0) / s) - erf((x as f64 - 0.5 - x0) / s));
            img[y as usize * w + x as usize] += flux * fx * fy;
        }
    }
}

/// Build the sequence of `sc`.
pub fn simulate(sc: &Scenario) -> Sequence {
    let catalog = random_catalog(sc.seed, 15_000);
    let camera = CameraModel::vbs();
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut rng = Lcg(sc.seed ^ 0x5eed);

    let q_cam_from_body_true = Quat::from_euler_angles(0.02, -0.015, 0.03);
    let tilt_axis = nalgebra::Unit::new_normalize(Vec3::new(0.6, -0.8, 0.0));
    let q_err = Quat::from_axis_angle(&Vec3::z_axis(), sc.prior_roll_deg.to_radians())
        * Quat::from_axis_angle(&tilt_axis, sc.prior_error_deg.to_radians());
    let q_cam_from_body_prior = q_err * q_cam_from_body_true;

    let q_cam0 = Quat::from_euler_angles(0.7, -0.4, 1.9);
    let spin_axis = nalgebra::Unit::new_normalize(Vec3::new(0.3, 1.0, -0.2));

    let mut frames = Vec::with_capacity(sc.n_frames);
    let mut idx = Vec::with_capacity(8192);
    for k in 0..sc.n_frames {
        let t = sc.t0_j2000_s + k as f64 * sc.dt_s;
        // The camera turns about an inertial axis (right-multiplied: a rotation of J2000).
        let q_cam = q_cam0 * Quat::from_axis_angle(&spin_axis, (sc.rate_deg_per_frame * k as f64).to_radians());
        let q_body = q_cam_from_body_true.inverse() * q_cam;
        let v_obs = annual_velocity(t) + sc.v_orbital;

        let mut img = vec![sc.background; w * h];
        let boresight = q_cam.inverse() * Vec3::z();
        assert!(catalog.query_cone(&boresight, 0.25, 9.0, &mut idx));
        for &i in &idx {
            let u = aberrate(&catalog.los_j2000(i), &v_obs);
            let Some(p) = project_vbs(&(q_cam * u)) else { continue };
            if p.x < -5.0 || p.y < -5.0 || p.x > w as f64 + 5.0 || p.y > h as f64 + 5.0 {
                continue;
            }
            let flux = sc.flux_mag0 * 10f64.powf(-0.4 * catalog.mag(i));
            add_gaussian(&mut img, w, h, p.x, p.y, flux, sc.psf_sigma);
        }
        let target_xy = [sc.target_xy0[0] + sc.target_drift[0] * k as f64, sc.target_xy0[1] + sc.target_drift[1] * k as f64];
        let target_los_j2000 = q_cam.inverse() * unproject_vbs(&target_xy);
        add_gaussian(&mut img, w, h, target_xy[0], target_xy[1], sc.target_flux, 1.1 * sc.psf_sigma);

        let mut image = Vec::with_capacity(w * h);
        for v in &img {
            let n = v + sc.noise_sigma * rng.normal_fast();
            image.push(n.round().clamp(0.0, 4095.0) as u16);
        }
        for hp in &sc.hot_pixels {
            image[hp[1] * w + hp[0]] = sc.hot_value;
        }
        frames.push(SimFrame {
            image,
            t_j2000_s: t,
            q_body_from_j2000: q_body,
            v_orbital: sc.v_orbital,
            q_cam_from_j2000: q_cam,
            target_xy,
            target_los_j2000,
        });
    }
    Sequence { catalog, camera, q_cam_from_body_true, q_cam_from_body_prior, frames, scenario: sc.clone() }
}

/// Rotation angle between two attitudes, arcsec.
pub fn angle_arcsec(a: &Quat, b: &Quat) -> f64 {
    (a * b.inverse()).angle().to_degrees() * 3600.0
}
