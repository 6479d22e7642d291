//! Test-only helpers shared by the detector's sub-stage tests: Gaussian stars integrated over
//! pixels, synthetic 752 x 580 frames, one-call detection.

use super::{Cluster, DetectCapacity, DetectConfig, DetectStats, Detector, ImageView, Pixel, ThresholdMode};
use crate::testutil::Rng;

/// erf by Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7).
fn erf(x: f64) -> f64 {
    let s = x.signum();
    let x = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let y = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t
            + 0.254_829_592)
            * t
            * (-x * x).exp();
    s * y
}

/// Fraction of a unit Gaussian of sigma `s` centred at `c` falling in pixel `[p - 0.5, p + 0.5]`.
fn pixel_fraction(p: f64, c: f64, s: f64) -> f64 {
    let k = 1.0 / (s * core::f64::consts::SQRT_2);
    0.5 * (erf((p + 0.5 - c) * k) - erf((p - 0.5 - c) * k))
}

/// Add a pixel-integrated Gaussian star of total `flux` (raw units) to a float frame.
pub(super) fn add_star(img: &mut [f64], w: usize, h: usize, x0: f64, y0: f64, sigma: f64, flux: f64) {
    let r = (6.0 * sigma).ceil() as i64;
    for y in (y0.round() as i64 - r).max(0)..=(y0.round() as i64 + r).min(h as i64 - 1) {
        let fy = pixel_fraction(y as f64, y0, sigma);
        for x in (x0.round() as i64 - r).max(0)..=(x0.round() as i64 + r).min(w as i64 - 1) {
            img[y as usize * w + x as usize] += flux * fy * pixel_fraction(x as f64, x0, sigma);
        }
    }
}

/// A float frame as u16, rounded and clipped to `[0, max]`.
pub(super) fn to_u16(img: &[f64], max: f64) -> Vec<u16> {
    img.iter().map(|&v| v.round().clamp(0.0, max) as u16).collect()
}

/// Clusters and stats of a `w x h` frame (row pitch `w`) by a new detector of default capacities.
pub(super) fn run<T: Pixel>(
    cfg: DetectConfig,
    img: &[T],
    w: usize,
    h: usize,
    sat: f64,
) -> (Vec<Cluster>, DetectStats) {
    let cap = DetectCapacity::default();
    let mut det = Detector::new(cfg, w, h, sat, cap).unwrap();
    let mut out = Vec::with_capacity(cap.max_clusters);
    let view = ImageView::new(img, w, h, w).unwrap();
    let stats = det.detect(&view, &mut out).unwrap();
    (out, stats)
}

/// `Fixed` thresholds `i1`, `i2` (intensity), with or without background subtraction.
pub(super) fn fixed(i1: f64, i2: f64, subtract: bool) -> DetectConfig {
    DetectConfig {
        threshold: ThresholdMode::Fixed,
        i1,
        i2,
        subtract_background: subtract,
        ..DetectConfig::default()
    }
}

/// 752 x 580 u16 frame: level `bg(x, y)`, Gaussian noise `noise`, and stars.
pub(super) fn frame(rng: &mut Rng, bg: impl Fn(f64, f64) -> f64, noise: f64, stars: &[(f64, f64, f64)]) -> Vec<f64> {
    let (w, h) = (752, 580);
    let mut img = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            img[y * w + x] = bg(x as f64, y as f64) + noise * rng.normal();
        }
    }
    for &(x, y, flux) in stars {
        add_star(&mut img, w, h, x, y, 1.0, flux);
    }
    img
}
