//! `FrameProcessor::process_frame` over arbitrary frames: image sizes (matching the camera or
//! not), strides, pixel types, pixel values (NaN, inf, negative floats), times (repeated,
//! decreasing, non-finite, extreme), quaternions of any norm and velocities, with a fuzzed
//! composition and capacities small enough to overflow. Only typed errors may come out; a
//! result's numbers are finite where they are set.

#![no_main]

use arbitrary::{Arbitrary, Result, Unstructured};
use farnav_core::pipeline::{FrameInput, FrameResult};
use farnav_core::{Capacities, CameraModel, FrameProcessor, ImageView, PipelineConfig, Pixel, Quat, StarCatalog, Vec3};
use libfuzzer_sys::fuzz_target;

/// A float that is often ordinary and sometimes one of the values that break arithmetic.
fn float(u: &mut Unstructured<'_>, lo: f64, hi: f64) -> Result<f64> {
    Ok(match u.int_in_range(0u8..=15)? {
        0 => f64::NAN,
        1 => f64::INFINITY,
        2 => f64::NEG_INFINITY,
        3 => 0.0,
        4 => f64::MAX,
        5 => -f64::MAX,
        6 => f64::MIN_POSITIVE,
        7 => f64::arbitrary(u)?,
        _ => lo + (hi - lo) * (u32::arbitrary(u)? as f64 / u32::MAX as f64),
    })
}

fn config(u: &mut Unstructured<'_>) -> Result<PipelineConfig> {
    let mut c = if bool::arbitrary(u)? { PipelineConfig::paper() } else { PipelineConfig::robust() };
    if bool::arbitrary(u)? {
        // Mix stage methods of both compositions.
        let other = if c.mode == farnav_core::Mode::Paper { PipelineConfig::robust() } else { PipelineConfig::paper() };
        if bool::arbitrary(u)? {
            c.starid.method = other.starid.method;
        }
        if bool::arbitrary(u)? {
            c.target.method = other.target.method;
        }
        if bool::arbitrary(u)? {
            c.track.hotspot_method = other.track.hotspot_method;
        }
        if bool::arbitrary(u)? {
            c.detect.background = other.detect.background;
        }
    }
    if bool::arbitrary(u)? {
        c.detect.i1 = float(u, 0.0, 1.0)?;
        c.detect.i2 = float(u, 0.0, 1.0)?;
        c.detect.k_low = float(u, 0.0, 10.0)?;
        c.detect.k_high = float(u, 0.0, 20.0)?;
        c.detect.mesh_px = u.int_in_range(0..=80)?;
        c.detect.sample_step = u.int_in_range(0..=8)?;
        c.detect.min_pixels = u.int_in_range(0..=5)?;
        c.detect.subtract_background = bool::arbitrary(u)?;
    }
    if bool::arbitrary(u)? {
        c.starid.mag_limit = float(u, -2.0, 12.0)?;
        c.starid.match_radius_px = float(u, 0.0, 20.0)?;
        c.starid.max_prior_error_deg = float(u, 0.0, 10.0)?;
        c.starid.min_consensus = u.int_in_range(0..=10)?;
    }
    if bool::arbitrary(u)? {
        c.track.w_p = float(u, 0.0, 2.0)?;
        c.track.w_s = float(u, 0.0, 2.0)?;
        c.track.dp_max_px = float(u, 0.0, 50.0)?;
        c.track.ds_max = float(u, 0.0, 10.0)?;
        c.track.n_min = u.int_in_range(0..=10)?;
        c.track.v_min_px_s = float(u, 0.0, 5.0)?;
        c.track.hot_radius_px = float(u, 0.0, 5.0)?;
    }
    if bool::arbitrary(u)? {
        c.target.confirm_frames = u.int_in_range(0..=5)?;
        c.target.coast_frames = u.int_in_range(0..=5)?;
        c.target.gate_px = float(u, 0.0, 50.0)?;
        c.target.min_confidence = float(u, 0.0, 1.0)?;
    }
    if bool::arbitrary(u)? {
        c.attitude.n_min = u.int_in_range(0..=12)?;
        c.attitude.lambda = float(u, 0.0, 1.0)?;
        c.attitude.max_residual_px = float(u, 0.0, 5.0)?;
        c.attitude.estimate = bool::arbitrary(u)?;
    }
    c.aberration.enabled = bool::arbitrary(u)?;
    Ok(c)
}

fn quat(u: &mut Unstructured<'_>) -> Result<Quat> {
    let q = [float(u, -1.0, 1.0)?, float(u, -1.0, 1.0)?, float(u, -1.0, 1.0)?, float(u, -1.0, 1.0)?];
    // Any norm reaches the core: the unchecked constructor is what a careless caller would use.
    Ok(Quat::new_unchecked(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2])))
}

fn check_result(r: &FrameResult) {
    if let Some(t) = &r.target {
        assert!(t.x_px.is_finite() && t.y_px.is_finite(), "target centre not finite: {t:?}");
        assert!(t.los_j2000.iter().all(|v| v.is_finite()), "los not finite: {t:?}");
        assert!((t.los_j2000.norm() - 1.0).abs() < 1e-9, "los not unit: {t:?}");
        assert!(t.confidence.is_finite() && (0.0..=1.0).contains(&t.confidence), "confidence: {t:?}");
    }
    for q in [&r.q_cam_from_j2000, &r.q_cam_from_body, &r.q_aberration] {
        assert!(q.quaternion().coords.iter().all(|v| v.is_finite()), "quaternion not finite: {q:?}");
    }
    assert!(r.clusters.len() <= r.n_clusters as usize);
    assert!(r.clusters.x.iter().chain(&r.clusters.y).all(|v| v.is_finite()), "cluster centre not finite: {:?} {:?}", r.clusters, r.detect);
}

fn pixels<T: Pixel>(u: &mut Unstructured<'_>, n: usize, gen: impl Fn(&mut Unstructured<'_>) -> Result<T>) -> Result<Vec<T>> {
    let mut v = Vec::with_capacity(n);
    let bright = gen(u)?;
    for _ in 0..n {
        // Mostly a flat background with a few arbitrary pixels, so clusters are common.
        v.push(if u.ratio(1u8, 4u8)? { gen(u)? } else { bright });
    }
    Ok(v)
}

fn run<T: Pixel>(u: &mut Unstructured<'_>, p: &mut FrameProcessor, w: usize, h: usize, gen: impl Fn(&mut Unstructured<'_>) -> Result<T> + Copy) -> Result<()> {
    let n_frames = u.int_in_range(1..=4)?;
    let mut t = float(u, -1e9, 1e9)?;
    for _ in 0..n_frames {
        let (fw, fh) = if u.ratio(1u8, 6u8)? { (u.int_in_range(0..=40)?, u.int_in_range(0..=40)?) } else { (w, h) };
        let stride = fw + u.int_in_range(0..=3)?;
        let len = if fh == 0 { 0 } else { (fh - 1) * stride + fw };
        let short = if u.ratio(1u8, 10u8)? { u.int_in_range(0..=len)? } else { 0 };
        let data = pixels(u, len - short, gen)?;
        let Ok(image) = ImageView::new(&data, fw, fh, stride) else { continue };
        t = match u.int_in_range(0u8..=7)? {
            0 => t,
            1 => t - 1.0,
            2 => float(u, -1e12, 1e12)?,
            _ => t + 0.5 + 10.0 * (u8::arbitrary(u)? as f64 / 255.0),
        };
        let v = if bool::arbitrary(u)? { Some(Vec3::new(float(u, -1e4, 1e4)?, float(u, -1e4, 1e4)?, float(u, -1e4, 1e4)?)) } else { None };
        let input = FrameInput { image, t_j2000_s: t, q_body_from_j2000: quat(u)?, v_j2000_mps: v };
        if let Ok(r) = p.process_frame(&input) {
            check_result(r);
        }
        if u.ratio(1u8, 20u8)? {
            p.reset();
        }
    }
    Ok(())
}

fn one(u: &mut Unstructured<'_>) -> Result<()> {
    let w = u.int_in_range(1..=48)?;
    let h = u.int_in_range(1..=48)?;
    let f_px = float(u, 5.0, 500.0)?;
    let camera = match CameraModel::new(
        w as u32,
        h as u32,
        [float(u, 0.0, w as f64)?, float(u, 0.0, h as f64)?],
        f_px * 0.01,
        [10.0, 10.0],
        [float(u, -1e-5, 1e-5)?, 0.0, 0.0],
        [0.0, 0.0],
        float(u, 1.0, 65535.0)?,
    ) {
        Ok(c) => c,
        Err(_) => return Ok(()),
    };
    let n_stars = u.int_in_range(0..=60)?;
    let (mut ra, mut dec, mut mag, mut id) = (vec![], vec![], vec![], vec![]);
    for k in 0..n_stars {
        ra.push(float(u, 0.0, 6.283)?);
        dec.push(float(u, -1.57, 1.57)?);
        mag.push(float(u, -1.0, 8.0)?);
        id.push(k as u32 + 1);
    }
    let Ok(catalog) = StarCatalog::new(&ra, &dec, &mag, &id) else { return Ok(()) };
    let caps = Capacities {
        max_clusters: u.int_in_range(0..=64)?,
        max_runs: u.int_in_range(0..=512)?,
        max_stars: u.int_in_range(0..=64)?,
        max_hot: u.int_in_range(0..=16)?,
    };
    let cfg = config(u)?;
    let Ok(mut p) = FrameProcessor::new(cfg, camera, catalog, quat(u)?, caps) else { return Ok(()) };
    if bool::arbitrary(u)? {
        let n = u.int_in_range(0..=40)?;
        let mut hot = Vec::with_capacity(n);
        for _ in 0..n {
            hot.push([float(u, 0.0, w as f64)?, float(u, 0.0, h as f64)?]);
        }
        p.set_hotspots(&hot);
    }
    match u.int_in_range(0u8..=2)? {
        0 => run::<u8>(u, &mut p, w, h, |u| u8::arbitrary(u)),
        1 => run::<u16>(u, &mut p, w, h, |u| u16::arbitrary(u)),
        _ => run::<f32>(u, &mut p, w, h, |u| Ok(float(u, -10.0, 70000.0)? as f32)),
    }
}

fuzz_target!(|data: &[u8]| {
    let mut u = Unstructured::new(data);
    let _ = one(&mut u);
});
