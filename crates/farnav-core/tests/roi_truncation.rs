//! ROI truncation: a large target whose ROI window keeps only its top rows. The eq. 1 centroid
//! of what the window kept lies more than a pixel above the object's centre; robust mode reports
//! the truncation-aware centre (within 0.3 px), paper mode keeps eq. 1 (the paper's documented
//! bias), and the corrected path does not allocate.
//!
//! The frames are rendered here, without the code under test: a pixel-integrated elliptical
//! Gaussian (equal angular widths, so `sigma_y = sigma_x fy / fx` on the VBS' 8.6 x 8.3 um
//! pixels) or a full-phase Lambert sphere (supersampled, `R_y = R_x fy / fx`) on a noisy
//! pedestal, then an ROI product like the VBS': one window 24 px wide starting 12 rows above the
//! target's brightest pixel and keeping 14 rows, every other pixel exactly 0. The camera turns
//! at the orbital rate (orbit-fixed attitude) and the target drifts slowly in the image.

mod common;

use common::{erf, Lcg};
use farnav_core::pipeline::FrameStatus;
use farnav_core::target::flags;
use farnav_core::truncation::Fallback;
use farnav_core::{CameraModel, Capacities, FrameInput, FrameProcessor, ImageView, PipelineConfig, Quat, StarCatalog};
use std::sync::atomic::Ordering;

#[path = "common/counting_alloc.rs"]
mod counting_alloc;

use counting_alloc::{Counting, ALLOCATIONS, COUNTING};

#[global_allocator]
static GLOBAL: Counting = Counting;

const BACKGROUND: f64 = 100.0;
const NOISE: f64 = 3.0;
const WINDOW_WIDTH: usize = 24;
const WINDOW_ROWS: usize = 14;
const N_FRAMES: usize = 16;

#[derive(Debug, Clone, Copy)]
enum Shape {
    /// Gaussian of this x sigma, pixels.
    Gaussian(f64),
    /// Lambert sphere at full phase (radiance proportional to the cosine of incidence,
    /// `sqrt(1 - rho^2)` across the disc, a hard limb) of this x radius, pixels.
    Sphere(f64),
}

struct Frame {
    image: Vec<u16>,
    t_j2000_s: f64,
    q_body_from_j2000: Quat,
    truth: [f64; 2],
}

/// Flux of the unit-total object in pixel (x, y) for a centre (x0, y0).
fn pixel_flux(shape: Shape, x: usize, y: usize, x0: f64, y0: f64, aspect: f64) -> f64 {
    match shape {
        Shape::Gaussian(sx) => {
            let sy = sx * aspect;
            let (kx, ky) = (std::f64::consts::SQRT_2 * sx, std::f64::consts::SQRT_2 * sy);
            let fx = 0.5 * (erf((x as f64 + 0.5 - x0) / kx) - erf((x as f64 - 0.5 - x0) / kx));
            let fy = 0.5 * (erf((y as f64 + 0.5 - y0) / ky) - erf((y as f64 - 0.5 - y0) / ky));
            fx * fy
        }
        Shape::Sphere(rx) => {
            let ry = rx * aspect;
            const SUB: usize = 8;
            let mut sum = 0.0;
            for i in 0..SUB {
                for j in 0..SUB {
                    let u = x as f64 - 0.5 + (i as f64 + 0.5) / SUB as f64 - x0;
                    let v = y as f64 - 0.5 + (j as f64 + 0.5) / SUB as f64 - y0;
                    let rho2 = (u / rx).powi(2) + (v / ry).powi(2);
                    if rho2 < 1.0 {
                        sum += (1.0 - rho2).sqrt();
                    }
                }
            }
            // The integral of sqrt(1 - rho^2) over the ellipse is 2/3 pi rx ry.
            sum / (SUB * SUB) as f64 / (2.0 / 3.0 * std::f64::consts::PI * rx * ry)
        }
    }
}

/// `N_FRAMES` ROI frames of a target drifting across the VBS image, 30 s apart.
fn render(camera: &CameraModel, shape: Shape, total: f64, seed: u64) -> Vec<Frame> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let aspect = camera.fy / camera.fx;
    let mut rng = Lcg(seed);
    let mut frames = Vec::with_capacity(N_FRAMES);
    for k in 0..N_FRAMES {
        let x0 = 360.0 + 0.37 * k as f64;
        let y0 = 250.0 + 0.23 * k as f64;
        let (cx, cy) = (x0.round() as usize, y0.round() as usize);
        let mut full = vec![0.0f64; w * h];
        for y in cy - 12..=cy + 12 {
            for x in cx - 12..=cx + 12 {
                full[y * w + x] = total * pixel_flux(shape, x, y, x0, y0, aspect);
            }
        }
        // The window is placed on the brightest pixel of the noisy frame, as on board.
        let mut image = vec![0u16; w * h];
        let mut noisy = vec![0.0f64; w * h];
        let (mut best, mut best_v) = (0usize, f64::MIN);
        for (i, v) in full.iter().enumerate() {
            let n = (BACKGROUND + v + NOISE * rng.normal_fast()).round().clamp(1.0, 4095.0);
            noisy[i] = n;
            if n > best_v {
                best_v = n;
                best = i;
            }
        }
        let (px, py) = (best % w, best / w);
        let (wx0, wy0) = (px - WINDOW_WIDTH / 2, py - WINDOW_WIDTH / 2);
        for y in wy0..wy0 + WINDOW_ROWS {
            for x in wx0..wx0 + WINDOW_WIDTH {
                image[y * w + x] = noisy[y * w + x] as u16;
            }
        }
        // Orbit-fixed attitude: the camera turns at the orbital rate (1.8 deg per 30 s frame)
        // while the target stays near the image centre, as at close range.
        let q_body_from_j2000 = Quat::from_axis_angle(&nalgebra::Vector3::x_axis(), (1.8 * k as f64).to_radians());
        frames.push(Frame { image, t_j2000_s: 388_713_600.0 + 30.0 * k as f64, q_body_from_j2000, truth: [x0, y0] });
    }
    frames
}

/// A catalog with no star near the field (the ROI frames hold none).
fn empty_sky() -> StarCatalog {
    StarCatalog::new(&[3.0, 3.1, 3.2], &[-1.2, -1.25, -1.3], &[3.0, 4.0, 5.0], &[1, 2, 3]).unwrap()
}

/// Run a mode; per frame the reported minus true centre (None when no report), the target flags
/// and the truncation outcome, and the allocations made by `process_frame` after frame 3.
#[allow(clippy::type_complexity)]
fn run(config: PipelineConfig, camera: &CameraModel, frames: &[Frame]) -> (Vec<Option<([f64; 2], u32, Option<Result<farnav_core::truncation::TruncationFix, Fallback>>)>>, usize) {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut fp = FrameProcessor::new(config, camera.clone(), empty_sky(), Quat::identity(), Capacities::default()).unwrap();
    let mut out = Vec::with_capacity(frames.len());
    let mut allocations = 0;
    for (k, f) in frames.iter().enumerate() {
        let image = ImageView::new(&f.image, w, h, w).unwrap();
        let input = FrameInput { image, t_j2000_s: f.t_j2000_s, q_body_from_j2000: f.q_body_from_j2000, v_j2000_mps: None };
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        COUNTING.with(|c| c.set(k >= 3));
        let r = fp.process_frame(&input).map(|r| (r.status, r.target));
        COUNTING.with(|c| c.set(false));
        allocations += ALLOCATIONS.load(Ordering::Relaxed) - before;
        let (status, target) = r.unwrap();
        out.push(match (status, target) {
            (FrameStatus::Target, Some(t)) => Some(([t.x_px - f.truth[0], t.y_px - f.truth[1]], t.flags, fp.last_truncation())),
            _ => None,
        });
    }
    (out, allocations)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn check(shape: Shape, total: f64, seed: u64, max_robust_err_px: f64) {
    let camera = CameraModel::vbs();
    let frames = render(&camera, shape, total, seed);
    let (paper, _) = run(PipelineConfig::paper(), &camera, &frames);
    let (robust, allocations) = run(PipelineConfig::robust(), &camera, &frames);
    let reported = |r: &[Option<([f64; 2], u32, _)>]| r.iter().flatten().map(|(e, f, t)| (*e, *f, *t)).collect::<Vec<_>>();
    let (paper, robust) = (reported(&paper), reported(&robust));
    assert!(paper.len() >= N_FRAMES - 3 && robust.len() >= N_FRAMES - 3, "{shape:?}: {} / {} reports", paper.len(), robust.len());
    // The window cuts the bottom of the object: every report is flagged truncated.
    assert!(robust.iter().chain(paper.iter()).all(|(_, f, _)| f & flags::TRUNCATED != 0), "{shape:?}");
    // Paper: eq. 1, more than a pixel above the centre in every frame; x unbiased.
    let paper_dy: Vec<f64> = paper.iter().map(|(e, _, _)| e[1]).collect();
    assert!(paper_dy.iter().all(|&d| d < -1.0), "{shape:?} paper y errors {paper_dy:?}");
    assert!(paper.iter().all(|(e, _, _)| e[0].abs() < 0.2), "{shape:?}");
    assert!(paper.iter().all(|(_, _, t)| t.is_none()), "paper mode does not correct");
    // Robust: the corrected centre in every frame, within max_robust_err_px in y; x unchanged.
    for (e, _, t) in &robust {
        assert!(matches!(t, Some(Ok(_))), "{shape:?}: {t:?}");
        assert!(e[1].abs() < max_robust_err_px && e[0].abs() < 0.2, "{shape:?}: error {e:?}");
    }
    let robust_dy: Vec<f64> = robust.iter().map(|(e, _, _)| e[1]).collect();
    eprintln!(
        "{shape:?}: median y error paper {:+.3} px, robust {:+.3} px",
        median(paper_dy.clone()),
        median(robust_dy.clone())
    );
    assert!(median(robust_dy.iter().map(|d| d.abs()).collect()) < 0.5 * max_robust_err_px);
    assert_eq!(allocations, 0, "process_frame allocated in the truncation path");
}

#[test]
fn test_truncated_gaussian_target_is_recentred_in_robust_mode() {
    // sigma 2.7 px (a 1.5 m sphere at 700 m through the VBS PSF): about 13 px across.
    check(Shape::Gaussian(2.7), 80_000.0, 7, 0.3);
}

#[test]
fn test_truncated_sphere_target_is_recentred_in_robust_mode() {
    // A hard-limbed sphere of radius 6 px, unblurred: once cut, its column sums are not the full
    // ones scaled (unlike a Gaussian's), and its half maxima sit near the limb.
    check(Shape::Sphere(6.0), 120_000.0, 8, 0.3);
}
