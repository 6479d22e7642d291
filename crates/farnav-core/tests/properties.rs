//! Property tests on stable (proptest), bounded to a few seconds for CI: whatever the frames,
//! times, attitudes, velocities, configuration and camera values, the core does not panic,
//! reports bad input as a typed [`Error`], and every number it returns is finite or absent.
//! The open-ended search is the cargo-fuzz targets in `crates/farnav-core/fuzz`.

use farnav_core::pipeline::FrameResult;
use farnav_core::{quat_from_xyzw, Capacities, CameraModel, Error, FrameInput, FrameProcessor, ImageView, PipelineConfig, Quat, StarCatalog, Vec2, Vec3};
use proptest::prelude::*;

const W: usize = 40;
const H: usize = 32;

/// Ordinary values most of the time, and the ones that break arithmetic.
fn wild(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => lo..hi,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(0.0),
        1 => Just(f64::MAX),
        1 => any::<f64>(),
    ]
}

fn camera() -> CameraModel {
    CameraModel::new(W as u32, H as u32, [W as f64 / 2.0, H as f64 / 2.0], 0.5, [10.0, 10.0], [0.0; 3], [0.0; 2], 4095.0).unwrap()
}

fn catalog() -> StarCatalog {
    // A few stars around the boresight of the identity attitude (+z), more elsewhere.
    let (mut ra, mut dec, mut mag, mut id) = (vec![], vec![], vec![], vec![]);
    for k in 0..60u32 {
        let a = k as f64 * 0.7;
        ra.push(a % std::f64::consts::TAU);
        dec.push(if k < 20 { 1.45 + 0.1 * (a.sin()) } else { (a * 1.3).sin() * 1.4 });
        mag.push(2.0 + (k % 6) as f64);
        id.push(k + 1);
    }
    StarCatalog::with_cells_per_face(&ra, &dec, &mag, &id, 8).unwrap()
}

fn check(r: &FrameResult) -> Result<(), TestCaseError> {
    if let Some(t) = &r.target {
        prop_assert!(t.x_px.is_finite() && t.y_px.is_finite());
        prop_assert!(t.los_j2000.iter().all(|v| v.is_finite()));
        prop_assert!((t.los_j2000.norm() - 1.0).abs() < 1e-9);
        prop_assert!((0.0..=1.0).contains(&t.confidence));
    }
    for q in [&r.q_cam_from_j2000, &r.q_cam_from_body, &r.q_aberration] {
        prop_assert!(q.quaternion().coords.iter().all(|v| v.is_finite()));
        prop_assert!((q.quaternion().norm() - 1.0).abs() < 1e-9);
    }
    prop_assert!(r.clusters.len() <= r.n_clusters as usize);
    prop_assert!(r.clusters.x.iter().chain(&r.clusters.y).all(|v| v.is_finite()));
    prop_assert!(r.n_stars + r.n_hotspots <= r.n_clusters);
    Ok(())
}

/// One frame's inputs: pixels (a flat background with bright spots and wild values), time step,
/// quaternion, velocity.
#[derive(Debug, Clone)]
struct Frame {
    spots: Vec<(usize, f32)>,
    wild_pixels: Vec<(usize, f32)>,
    dt_s: f64,
    q: [f64; 4],
    v: Option<[f64; 3]>,
    size: Option<(usize, usize)>,
}

fn frame() -> impl Strategy<Value = Frame> {
    (
        prop::collection::vec((0..W * H, 500.0f32..4095.0), 0..30),
        prop::collection::vec((0..W * H, prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(-1.0f32), any::<f32>()]), 0..4),
        prop_oneof![8 => 0.1f64..20.0, 1 => Just(0.0), 1 => Just(-1.0), 1 => wild(-1e12, 1e12)],
        prop_oneof![
            6 => (-0.05f64..0.05, -0.05f64..0.05, -0.05f64..0.05).prop_map(|(x, y, z)| [x, y, z, 1.0]),
            1 => [wild(-1.0, 1.0), wild(-1.0, 1.0), wild(-1.0, 1.0), wild(-1.0, 1.0)],
        ],
        prop::option::of([wild(-1e4, 1e4), wild(-1e4, 1e4), wild(-1e4, 1e4)]),
        prop_oneof![10 => Just(None), 1 => (1usize..50, 1usize..50).prop_map(Some)],
    )
        .prop_map(|(spots, wild_pixels, dt_s, q, v, size)| Frame { spots, wild_pixels, dt_s, q, v, size })
}

fn config() -> impl Strategy<Value = PipelineConfig> {
    any::<bool>().prop_map(|paper| {
        if paper {
            PipelineConfig::paper()
        } else {
            PipelineConfig::robust()
        }
    })
}

fn capacities() -> impl Strategy<Value = Capacities> {
    (1usize..64, 1usize..600, 1usize..64, 1usize..16).prop_map(|(c, r, s, h)| Capacities { max_clusters: c, max_runs: r, max_stars: s, max_hot: h })
}

fn run_u16(fp: &mut FrameProcessor, frames: &[Frame]) -> Result<(), TestCaseError> {
    let mut t = 4.0e8;
    for f in frames {
        let (w, h) = f.size.unwrap_or((W, H));
        let mut img = vec![120u16; w * h];
        for &(i, v) in &f.spots {
            if let Some(p) = img.get_mut(i) {
                *p = v as u16;
            }
        }
        t += f.dt_s;
        let q = Quat::new_unchecked(nalgebra::Quaternion::new(f.q[3], f.q[0], f.q[1], f.q[2]));
        let input = FrameInput { image: ImageView::new(&img, w, h, w).unwrap(), t_j2000_s: t, q_body_from_j2000: q, v_j2000_mps: f.v.map(Vec3::from) };
        match fp.process_frame(&input) {
            Ok(r) => check(r)?,
            Err(Error::Image(_) | Error::Input { .. }) => {}
            Err(e) => prop_assert!(false, "unexpected error kind for frame input: {e}"),
        }
    }
    Ok(())
}

fn run_f32(fp: &mut FrameProcessor, frames: &[Frame]) -> Result<(), TestCaseError> {
    let mut t = -4.0e8;
    for f in frames {
        let (w, h) = f.size.unwrap_or((W, H));
        let mut img = vec![120.0f32; w * h];
        for &(i, v) in f.spots.iter().chain(&f.wild_pixels) {
            if let Some(p) = img.get_mut(i) {
                *p = v;
            }
        }
        t += f.dt_s;
        let q = Quat::new_unchecked(nalgebra::Quaternion::new(f.q[3], f.q[0], f.q[1], f.q[2]));
        let input = FrameInput { image: ImageView::new(&img, w, h, w).unwrap(), t_j2000_s: t, q_body_from_j2000: q, v_j2000_mps: f.v.map(Vec3::from) };
        match fp.process_frame(&input) {
            Ok(r) => check(r)?,
            Err(Error::Image(_) | Error::Input { .. }) => {}
            Err(e) => prop_assert!(false, "unexpected error kind for frame input: {e}"),
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn prop_process_frame_never_panics_and_outputs_are_finite(
        cfg in config(), caps in capacities(), frames in prop::collection::vec(frame(), 1..6), float_pixels in any::<bool>(),
    ) {
        let mut fp = FrameProcessor::new(cfg, camera(), catalog(), Quat::identity(), caps).unwrap();
        fp.set_hotspots(&[[3.0, 4.0], [f64::NAN, 1.0], [1e300, -1e300]]);
        if float_pixels { run_f32(&mut fp, &frames)?; } else { run_u16(&mut fp, &frames)?; }
    }

}

proptest! {
    // Two processors side by side over several frames: the dearest property, fewer cases.
    #![proptest_config(ProptestConfig { cases: 12, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn prop_rejected_frame_leaves_the_state_unchanged(frames in prop::collection::vec(frame(), 2..5)) {
        // A processor that also sees a bad frame between the good ones gives the same results.
        let good: Vec<Frame> = frames.into_iter().map(|mut f| { f.size = None; f.q = [0.0, 0.0, 0.0, 1.0]; f.dt_s = 1.0; f.v = None; f }).collect();
        let caps = Capacities { max_clusters: 64, max_runs: 2048, max_stars: 64, max_hot: 16 };
        let mut a = FrameProcessor::new(PipelineConfig::robust(), camera(), catalog(), Quat::identity(), caps).unwrap();
        let mut b = FrameProcessor::new(PipelineConfig::robust(), camera(), catalog(), Quat::identity(), caps).unwrap();
        let mut t = 0.0;
        for f in &good {
            t += f.dt_s;
            let mut img = vec![120u16; W * H];
            for &(i, v) in &f.spots { img[i] = v as u16; }
            let q = Quat::identity();
            let ra = a.process_frame(&FrameInput { image: ImageView::new(&img, W, H, W).unwrap(), t_j2000_s: t, q_body_from_j2000: q, v_j2000_mps: None }).unwrap().clone();
            let small = vec![0u16; 4];
            let wrong_size = b.process_frame(&FrameInput { image: ImageView::new(&small, 2, 2, 2).unwrap(), t_j2000_s: t, q_body_from_j2000: q, v_j2000_mps: None }).is_err();
            prop_assert!(wrong_size);
            let nan_time = b.process_frame(&FrameInput { image: ImageView::new(&img, W, H, W).unwrap(), t_j2000_s: f64::NAN, q_body_from_j2000: q, v_j2000_mps: None }).is_err();
            prop_assert!(nan_time);
            let rb = b.process_frame(&FrameInput { image: ImageView::new(&img, W, H, W).unwrap(), t_j2000_s: t, q_body_from_j2000: q, v_j2000_mps: None }).unwrap();
            prop_assert_eq!(ra.status, rb.status);
            prop_assert_eq!(ra.n_clusters, rb.n_clusters);
            prop_assert_eq!(ra.target.map(|t| (t.x_px.to_bits(), t.y_px.to_bits())), rb.target.map(|t| (t.x_px.to_bits(), t.y_px.to_bits())));
        }
    }

    #[test]
    fn prop_camera_validation_is_typed_and_a_valid_camera_is_finite(
        w in 0u32..3000, h in 0u32..3000, cx in wild(-100.0, 3000.0), cy in wild(-100.0, 3000.0),
        f in wild(-1.0, 100.0), px in wild(-1.0, 20.0), py in wild(-1.0, 20.0),
        k1 in wild(-1e-6, 1e-6), k2 in wild(-1e-12, 1e-12), p1 in wild(-1e-5, 1e-5), sat in wild(-1.0, 70000.0),
        dirs in prop::collection::vec((wild(-1.0, 1.0), wild(-1.0, 1.0), wild(-1.0, 1.0)), 4),
        pixels in prop::collection::vec((wild(-100.0, 3000.0), wild(-100.0, 3000.0)), 4),
    ) {
        if let Ok(cam) = CameraModel::new(w, h, [cx, cy], f, [px, py], [k1, k2, 0.0], [p1, 0.0], sat) {
            for (x, y, z) in dirs {
                if let Some(p) = cam.project(&Vec3::new(x, y, z)) {
                    prop_assert!(p.iter().all(|v| v.is_finite()));
                }
            }
            for (x, y) in pixels {
                if let Some(r) = cam.unproject_checked(&Vec2::new(x, y)) {
                    prop_assert!(r.iter().all(|v| v.is_finite()));
                }
            }
        }
    }

    #[test]
    fn prop_config_validation_is_typed(
        i1 in wild(-1.0, 2.0), i2 in wild(-1.0, 2.0), k_low in wild(-1.0, 10.0), mesh in 0u32..100,
        dp in wild(-1.0, 50.0), n_min in 0u32..20, lambda in wild(-1.0, 2.0), radius in wild(-1.0, 20.0),
        caps in (0usize..100, 0usize..100, 0usize..100, 0usize..100),
    ) {
        let mut c = PipelineConfig::robust();
        c.detect.i1 = i1;
        c.detect.i2 = i2;
        c.detect.k_low = k_low;
        c.detect.mesh_px = mesh;
        c.track.dp_max_px = dp;
        c.attitude.n_min = n_min;
        c.attitude.lambda = lambda;
        c.starid.match_radius_px = radius;
        let caps = Capacities { max_clusters: caps.0, max_runs: caps.1, max_stars: caps.2, max_hot: caps.3 };
        let valid = c.validate().is_ok() && caps.validate().is_ok();
        match FrameProcessor::new(c, camera(), catalog(), Quat::identity(), caps) {
            Ok(_) => prop_assert!(valid),
            Err(Error::Config { .. }) => prop_assert!(!valid),
            Err(e) => prop_assert!(false, "a config problem reported as {e}"),
        }
    }

    #[test]
    fn prop_quaternion_norm_rule(q in [wild(-2.0, 2.0), wild(-2.0, 2.0), wild(-2.0, 2.0), wild(-2.0, 2.0)]) {
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        match quat_from_xyzw(q) {
            Some(u) => {
                prop_assert!(n.is_finite() && n > farnav_core::QUAT_NORM_MIN && n < farnav_core::QUAT_NORM_MAX);
                prop_assert!((u.quaternion().norm() - 1.0).abs() < 1e-12);
            }
            None => prop_assert!(!(n.is_finite() && n > farnav_core::QUAT_NORM_MIN && n < farnav_core::QUAT_NORM_MAX)),
        }
    }
}
