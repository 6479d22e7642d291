//! Criterion micro-benchmarks per stage, for profiling (owner: performance).
//!
//! Figures of merit come from the Python harness (`farnav bench`), which measures ratios against
//! peers in one run; these benches say where the time of one frame goes. Everything is built
//! here, deterministically: a synthetic sky (uniform directions, a magnitude distribution growing
//! by 10^(0.5 m) as a real sky roughly does), the VBS camera, and 752 x 580 frames rendered with
//! a Gaussian PSF, a noisy pedestal, hot pixels and a moving target, under a slowly turning
//! attitude.
//!
//! Run: `cargo bench -p farnav-core --bench stages` (all), or with a filter such as
//! `cargo bench -p farnav-core --bench stages -- detect`. For instruction counts:
//! `valgrind --tool=callgrind target/release/deps/stages-* --bench --profile-time 5 detect`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use farnav_core::attitude::q_method;
use farnav_core::catalog::StarCatalog;
use farnav_core::detect::{Cluster, DetectCapacity, DetectConfig, Detector, ImageView};
use farnav_core::lap::LapSolver;
use farnav_core::pipeline::{Capacities, FrameInput, FrameProcessor, PipelineConfig};
use farnav_core::starid::{StarIdConfig, StarIdentifier, StarMatch};
use farnav_core::track::{TrackConfig, TrackFrame, Tracker};
use farnav_core::{CameraModel, Quat, Vec2, Vec3};
use nalgebra::Unit;

/// xorshift64*: a small deterministic generator (no dependency, same stream everywhere).
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Approximately standard normal (sum of 4 uniforms, rescaled): enough for pixel noise.
    fn normal(&mut self) -> f64 {
        let s: f64 = (0..4).map(|_| self.uniform()).sum();
        (s - 2.0) * (3.0f64).sqrt()
    }
}

const WIDTH: usize = 752;
const HEIGHT: usize = 580;
const SATURATION: f64 = 4095.0;
const N_FRAMES: usize = 24;
const CADENCE_S: f64 = 30.0;
const T0_J2000_S: f64 = 388_000_000.0; // 2012-04 (ARGON)

/// A synthetic catalog: `n` stars uniform on the sphere, magnitudes with density ~ 10^(0.5 m)
/// between 1 and `mag_max`.
fn synthetic_catalog(
    n: usize,
    mag_max: f64,
    seed: u64,
) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<u32>) {
    let mut rng = Rng::new(seed);
    let (mut ra, mut dec, mut mag, mut id) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (lo, hi) = (10f64.powf(0.5 * 1.0), 10f64.powf(0.5 * mag_max));
    for i in 0..n {
        ra.push(rng.uniform() * std::f64::consts::TAU);
        dec.push((2.0 * rng.uniform() - 1.0).asin());
        // Inverse CDF of a density proportional to 10^(0.5 m).
        mag.push(2.0 * (lo + rng.uniform() * (hi - lo)).log10());
        id.push(i as u32 + 1);
    }
    (ra, dec, mag, id)
}

/// Everything a frame sequence needs besides the processors.
struct Scene {
    camera: CameraModel,
    catalog: StarCatalog,
    frames: Vec<Vec<u16>>,
    q_cam_from_j2000: Vec<Quat>,
}

/// Peak in DN of a star of magnitude `mag` (a mag 6 star at about 25 sigma).
fn star_peak_dn(mag: f64) -> f64 {
    60.0 * 10f64.powf(-0.4 * (mag - 6.0))
}

fn add_gaussian(img: &mut [f64], x0: f64, y0: f64, peak: f64, sigma: f64) {
    let r = (4.0 * sigma).ceil() as i64;
    let (xc, yc) = (x0.round() as i64, y0.round() as i64);
    for y in (yc - r).max(0)..=(yc + r).min(HEIGHT as i64 - 1) {
        for x in (xc - r).max(0)..=(xc + r).min(WIDTH as i64 - 1) {
            let d2 = (x as f64 - x0).powi(2) + (y as f64 - y0).powi(2);
            img[y as usize * WIDTH + x as usize] += peak * (-d2 / (2.0 * sigma * sigma)).exp();
        }
    }
}

fn build_scene() -> Scene {
    let camera = CameraModel::vbs();
    // ~120 000 stars to Hp 9 over the sky, as Hipparcos has; ~150 clusters land in the field.
    let (ra, dec, mag, id) = synthetic_catalog(120_000, 9.0, 42);
    let catalog = StarCatalog::new(&ra, &dec, &mag, &id).expect("synthetic catalog is valid");
    let mut rng = Rng::new(7);
    let axis = Unit::new_normalize(Vec3::new(0.3, -0.5, 0.8));
    let q_start = Quat::from_axis_angle(&axis, 1.1);
    let turn_axis = Unit::new_normalize(Vec3::new(0.0, 1.0, 0.2));
    let hot: Vec<(usize, usize, f64)> = (0..6)
        .map(|_| {
            let x = (rng.uniform() * (WIDTH - 2) as f64) as usize + 1;
            let y = (rng.uniform() * (HEIGHT - 2) as f64) as usize + 1;
            (x, y, 800.0 + 2000.0 * rng.uniform())
        })
        .collect();
    let mut frames = Vec::with_capacity(N_FRAMES);
    let mut quats = Vec::with_capacity(N_FRAMES);
    for k in 0..N_FRAMES {
        // 0.01 deg per frame: about 0.4 px of star motion, the ARGON inertial-pointing case.
        let q = Quat::from_axis_angle(&turn_axis, (0.01f64 * k as f64).to_radians()) * q_start;
        let mut img = vec![0.0f64; WIDTH * HEIGHT];
        let boresight = q.inverse() * Vec3::z();
        for i in 0..catalog.len() as u32 {
            let r = catalog.los_j2000(i);
            if r.dot(&boresight) < 0.94 {
                continue; // > 20 deg off axis: outside the field
            }
            if let Some(p) = camera.project(&(q * r)) {
                if p.x > -5.0 && p.x < WIDTH as f64 + 5.0 && p.y > -5.0 && p.y < HEIGHT as f64 + 5.0
                {
                    add_gaussian(&mut img, p.x, p.y, star_peak_dn(catalog.mag(i)), 0.9);
                }
            }
        }
        // The target drifts 1.5 px per frame across the stars.
        add_gaussian(
            &mut img,
            200.0 + 1.5 * k as f64,
            300.0 + 0.7 * k as f64,
            1500.0,
            1.3,
        );
        let mut pixels = Vec::with_capacity(WIDTH * HEIGHT);
        for v in &img {
            let dn = 30.0 + v + 2.5 * rng.normal();
            pixels.push(dn.round().clamp(0.0, SATURATION) as u16);
        }
        for &(x, y, level) in &hot {
            pixels[y * WIDTH + x] = level as u16;
        }
        // One cosmic ray per frame: a short streak.
        let (cx, cy) = (
            (rng.uniform() * 700.0) as usize + 20,
            (rng.uniform() * 540.0) as usize + 20,
        );
        for d in 0..4 {
            pixels[(cy + d / 2) * WIDTH + cx + d] = 1800;
        }
        frames.push(pixels);
        quats.push(q);
    }
    Scene {
        camera,
        catalog,
        frames,
        q_cam_from_j2000: quats,
    }
}

fn view(frame: &[u16]) -> ImageView<'_, u16> {
    ImageView::new(frame, WIDTH, HEIGHT, WIDTH).expect("frame matches its shape")
}

fn detect_all(scene: &Scene) -> Vec<Vec<Cluster>> {
    let mut det = Detector::new(
        DetectConfig::default(),
        WIDTH,
        HEIGHT,
        SATURATION,
        DetectCapacity::default(),
    )
    .expect("default detector");
    scene
        .frames
        .iter()
        .map(|f| {
            let mut out = Vec::with_capacity(DetectCapacity::default().max_clusters);
            det.detect(&view(f), &mut out)
                .expect("frame fits the detector");
            out
        })
        .collect()
}

fn bench_detect(c: &mut Criterion, scene: &Scene) {
    let mut g = c.benchmark_group("detect");
    g.throughput(Throughput::Elements((WIDTH * HEIGHT) as u64));
    for (name, cfg) in [
        ("auto_local", DetectConfig::default()),
        (
            "auto_global",
            DetectConfig {
                background: farnav_core::detect::BackgroundMode::Global,
                ..DetectConfig::default()
            },
        ),
        (
            "fixed",
            DetectConfig {
                threshold: farnav_core::detect::ThresholdMode::Fixed,
                i1: 45.5 / SATURATION,
                i2: 53.5 / SATURATION,
                ..DetectConfig::default()
            },
        ),
    ] {
        let cap = DetectCapacity::default();
        let mut det = Detector::new(cfg, WIDTH, HEIGHT, SATURATION, cap).expect("detector");
        let mut out = Vec::with_capacity(cap.max_clusters);
        let mut k = 0usize;
        g.bench_function(BenchmarkId::new("752x580", name), |b| {
            b.iter(|| {
                k = (k + 1) % scene.frames.len();
                let stats = det
                    .detect(&view(&scene.frames[k]), &mut out)
                    .expect("detect");
                black_box((stats, out.len()))
            })
        });
    }
    // The floor the harness compares with: one pass over the pixels.
    let mut k = 0usize;
    g.bench_function("752x580/memory_pass_floor", |b| {
        b.iter(|| {
            k = (k + 1) % scene.frames.len();
            black_box(scene.frames[k].iter().filter(|&&v| v > 45).count())
        })
    });
    g.finish();
}

fn bench_starid(c: &mut Criterion, scene: &Scene, clusters: &[Vec<Cluster>]) {
    let mut g = c.benchmark_group("starid");
    for (name, cfg) in [
        ("consensus", StarIdConfig::default()),
        (
            "nearest",
            StarIdConfig {
                method: farnav_core::starid::StarIdMethod::Nearest,
                ..StarIdConfig::default()
            },
        ),
    ] {
        let mut id = StarIdentifier::new(cfg, 1024, 1024).expect("identifier");
        let mut out: Vec<StarMatch> = Vec::with_capacity(1024);
        let skip = vec![false; 1024];
        let mut k = 0usize;
        g.bench_function(BenchmarkId::new("752x580", name), |b| {
            b.iter(|| {
                k = (k + 1) % scene.frames.len();
                let s = id.identify(
                    &clusters[k],
                    &skip,
                    &scene.catalog,
                    &scene.camera,
                    &scene.q_cam_from_j2000[k],
                    &mut out,
                );
                black_box((s, out.len()))
            })
        });
    }
    // A prior off by 0.5 deg: the consensus search has to find the offset.
    let mut id = StarIdentifier::new(StarIdConfig::default(), 1024, 1024).expect("identifier");
    let mut out: Vec<StarMatch> = Vec::with_capacity(1024);
    let skip = vec![false; 1024];
    let off = Quat::from_axis_angle(&Vec3::x_axis(), 0.5f64.to_radians());
    let mut k = 0usize;
    g.bench_function("752x580/consensus_prior_off_0.5deg", |b| {
        b.iter(|| {
            k = (k + 1) % scene.frames.len();
            let q = off * scene.q_cam_from_j2000[k];
            black_box(id.identify(
                &clusters[k],
                &skip,
                &scene.catalog,
                &scene.camera,
                &q,
                &mut out,
            ))
        })
    });
    let mut ids = Vec::with_capacity(4096);
    let axis = scene.q_cam_from_j2000[0].inverse() * Vec3::z();
    for (name, mag) in [("cone_hp6", 6.0), ("cone_hp9", 9.0)] {
        g.bench_function(BenchmarkId::new("catalog", name), |b| {
            b.iter(|| {
                black_box(scene.catalog.query_cone(
                    &axis,
                    scene.camera.half_diagonal_fov_rad(),
                    mag,
                    &mut ids,
                ))
            })
        });
    }
    g.finish();
}

fn star_lists(scene: &Scene, clusters: &[Vec<Cluster>]) -> Vec<Vec<Option<u32>>> {
    let mut id = StarIdentifier::new(StarIdConfig::default(), 1024, 1024).expect("identifier");
    let mut out: Vec<StarMatch> = Vec::with_capacity(1024);
    let skip = vec![false; 1024];
    clusters
        .iter()
        .enumerate()
        .map(|(k, cl)| {
            id.identify(
                cl,
                &skip,
                &scene.catalog,
                &scene.camera,
                &scene.q_cam_from_j2000[k],
                &mut out,
            );
            let mut star = vec![None; cl.len()];
            for m in &out {
                if let Some(s) = star.get_mut(m.cluster as usize) {
                    *s = Some(m.star);
                }
            }
            star
        })
        .collect()
}

fn bench_track(c: &mut Criterion, scene: &Scene, clusters: &[Vec<Cluster>]) {
    let stars = star_lists(scene, clusters);
    let mut g = c.benchmark_group("track");
    let mut tracker = Tracker::new(TrackConfig::default(), 1024, 4096).expect("tracker");
    // Time moves forward on every call; frames run in ping-pong order: the scene stays continuous.
    let order: Vec<usize> = (0..N_FRAMES).chain((1..N_FRAMES - 1).rev()).collect();
    let mut k = 0usize;
    g.bench_function("752x580/update", |b| {
        b.iter(|| {
            let i = order[k % order.len()];
            let frame = TrackFrame {
                clusters: &clusters[i],
                star: &stars[i],
                q_cam_from_j2000: &scene.q_cam_from_j2000[i],
                t_j2000_s: T0_J2000_S + CADENCE_S * k as f64,
                camera: &scene.camera,
            };
            k += 1;
            black_box(tracker.update(&frame))
        })
    });
    g.finish();
}

fn bench_q_method(c: &mut Criterion) {
    let mut rng = Rng::new(3);
    let q = Quat::from_axis_angle(&Unit::new_normalize(Vec3::new(1.0, 2.0, 3.0)), 0.7);
    let mut g = c.benchmark_group("q_method");
    for n in [10usize, 40, 150] {
        let r_j2000: Vec<Vec3> = (0..n)
            .map(|_| Vec3::new(rng.normal() * 0.1, rng.normal() * 0.1, 1.0).normalize())
            .collect();
        let r_cam: Vec<Vec3> = r_j2000
            .iter()
            .map(|r| (q * r + Vec3::new(rng.normal(), rng.normal(), 0.0) * 2e-5).normalize())
            .collect();
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| black_box(q_method(black_box(&r_cam), black_box(&r_j2000), None)))
        });
    }
    g.finish();
}

fn bench_lap(c: &mut Criterion) {
    // Two sets of cluster positions a small shift apart, eq. 9 costs gated at 8 px: the
    // frame-to-frame problem of the tracker, dense and with forbidden pairs.
    let mut g = c.benchmark_group("lap");
    for n in [50usize, 150, 400] {
        let mut rng = Rng::new(n as u64);
        let prev: Vec<Vec2> = (0..n)
            .map(|_| Vec2::new(rng.uniform() * WIDTH as f64, rng.uniform() * HEIGHT as f64))
            .collect();
        let cur: Vec<Vec2> = prev
            .iter()
            .map(|p| p + Vec2::new(0.4 + 0.3 * rng.normal(), 0.1 + 0.3 * rng.normal()))
            .collect();
        let mut cost = vec![f64::INFINITY; n * n];
        for (i, p) in prev.iter().enumerate() {
            for (j, q) in cur.iter().enumerate() {
                let d = (p - q).norm();
                if d < 8.0 {
                    cost[i * n + j] = d;
                }
            }
        }
        let mut solver = LapSolver::new(n, n);
        let mut row_to_col = vec![None; n];
        g.bench_with_input(BenchmarkId::new("gated", n), &n, |b, _| {
            b.iter(|| black_box(solver.solve(black_box(&cost), n, n, &mut row_to_col)))
        });
    }
    g.finish();
}

fn bench_process_frame(c: &mut Criterion, scene: &Scene) {
    let mut g = c.benchmark_group("process_frame");
    g.throughput(Throughput::Elements((WIDTH * HEIGHT) as u64));
    let order: Vec<usize> = (0..N_FRAMES).chain((1..N_FRAMES - 1).rev()).collect();
    let v = Vec3::new(-5000.0, 4000.0, 3000.0); // LEO-like orbital velocity, m/s
    for (name, cfg) in [
        ("robust", PipelineConfig::robust()),
        ("paper", PipelineConfig::paper()),
    ] {
        let mut fp = FrameProcessor::new(
            cfg,
            scene.camera.clone(),
            scene.catalog.clone(),
            Quat::identity(),
            Capacities::default(),
        )
        .expect("processor");
        let mut k = 0usize;
        g.bench_function(BenchmarkId::new("752x580", name), |b| {
            b.iter(|| {
                let i = order[k % order.len()];
                let input = FrameInput {
                    image: view(&scene.frames[i]),
                    t_j2000_s: T0_J2000_S + CADENCE_S * k as f64,
                    q_body_from_j2000: scene.q_cam_from_j2000[i],
                    v_j2000_mps: Some(v),
                };
                k += 1;
                let r = fp.process_frame(&input).expect("valid frame");
                black_box(r.n_clusters)
            })
        });
    }
    g.finish();
}

fn stages(c: &mut Criterion) {
    let scene = build_scene();
    let clusters = detect_all(&scene);
    let n: Vec<usize> = clusters.iter().map(Vec::len).collect();
    eprintln!(
        "synthetic scene: {} frames {}x{}, clusters per frame {}..{}",
        N_FRAMES,
        WIDTH,
        HEIGHT,
        n.iter().min().copied().unwrap_or(0),
        n.iter().max().copied().unwrap_or(0)
    );
    bench_detect(c, &scene);
    bench_starid(c, &scene, &clusters);
    bench_track(c, &scene, &clusters);
    bench_q_method(c);
    bench_lap(c);
    bench_process_frame(c, &scene);
}

fn config() -> Criterion {
    // Shared 2-core machine: short, many-sample runs; medians are what criterion reports.
    Criterion::default()
        .sample_size(60)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
}

criterion_group! {
    name = benches;
    config = config();
    targets = stages
}
criterion_main!(benches);
