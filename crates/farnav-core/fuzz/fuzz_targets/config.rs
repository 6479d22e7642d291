//! Configuration and camera validation over arbitrary values: `PipelineConfig::validate`,
//! `Capacities::validate`, `CameraModel::new` and `FrameProcessor::new` return `Ok` or a typed
//! error, and a camera that validates projects and unprojects to finite values or `None`.

#![no_main]

use arbitrary::{Arbitrary, Unstructured};
use farnav_core::{Capacities, CameraModel, FrameProcessor, PipelineConfig, Quat, StarCatalog, Vec2, Vec3};
use libfuzzer_sys::fuzz_target;

fn one(u: &mut Unstructured<'_>) -> arbitrary::Result<()> {
    let f = |u: &mut Unstructured<'_>| f64::arbitrary(u);
    let mut c = if bool::arbitrary(u)? { PipelineConfig::paper() } else { PipelineConfig::robust() };
    c.detect.i1 = f(u)?;
    c.detect.i2 = f(u)?;
    c.detect.k_low = f(u)?;
    c.detect.k_high = f(u)?;
    c.detect.mesh_px = u32::arbitrary(u)?;
    c.detect.sample_step = u32::arbitrary(u)?;
    c.detect.min_pixels = u32::arbitrary(u)?;
    c.starid.mag_limit = f(u)?;
    c.starid.match_radius_px = f(u)?;
    c.starid.max_prior_error_deg = f(u)?;
    c.starid.refine_radius_px = f(u)?;
    c.starid.min_consensus = u32::arbitrary(u)?;
    c.starid.max_anchor_clusters = u32::arbitrary(u)?;
    c.starid.max_anchor_stars = u32::arbitrary(u)?;
    c.track.w_p = f(u)?;
    c.track.w_s = f(u)?;
    c.track.dp_max_px = f(u)?;
    c.track.ds_max = f(u)?;
    c.track.n_min = u32::arbitrary(u)?;
    c.track.v_min_px_s = f(u)?;
    c.track.hot_radius_px = f(u)?;
    c.track.ds_rel_max = f(u)?;
    c.track.dp_fast_px = f(u)?;
    c.track.static_tol_px = f(u)?;
    c.track.hot_evidence = f(u)?;
    c.track.sharp_ratio = f(u)?;
    c.track.psf_ratio = f(u)?;
    c.track.inertial_tol_px = f(u)?;
    c.track.jitter_min_px = f(u)?;
    c.target.confirm_frames = u32::arbitrary(u)?;
    c.target.coast_frames = u32::arbitrary(u)?;
    c.target.gate_px = f(u)?;
    c.target.min_confidence = f(u)?;
    c.target.reacquire_frames = u32::arbitrary(u)?;
    c.attitude.n_min = u32::arbitrary(u)?;
    c.attitude.lambda = f(u)?;
    c.attitude.max_residual_px = f(u)?;
    let _ = c.validate();
    let caps = Capacities {
        max_clusters: u.int_in_range(0..=1 << 12)?,
        max_runs: u.int_in_range(0..=1 << 12)?,
        max_stars: u.int_in_range(0..=1 << 12)?,
        max_hot: u.int_in_range(0..=1 << 12)?,
    };
    let _ = caps.validate();
    // Camera sizes stay small enough that FrameProcessor::new's buffers are cheap to allocate.
    let cam = CameraModel::new(
        u.int_in_range(0..=2048)?,
        u.int_in_range(0..=2048)?,
        [f(u)?, f(u)?],
        f(u)?,
        [f(u)?, f(u)?],
        [f(u)?, f(u)?, f(u)?],
        [f(u)?, f(u)?],
        f(u)?,
    );
    let Ok(cam) = cam else { return Ok(()) };
    for _ in 0..8 {
        let d = Vec3::new(f(u)?, f(u)?, f(u)?);
        if let Some(p) = cam.project(&d) {
            assert!(p.iter().all(|v| v.is_finite()), "project gave a non-finite pixel {p:?} for {d:?}");
        }
        let p = Vec2::new(f(u)?, f(u)?);
        if let Some(r) = cam.unproject_checked(&p) {
            assert!(r.iter().all(|v| v.is_finite()), "unproject gave {r:?} for {p:?}");
        }
    }
    let q = Quat::new_unchecked(nalgebra::Quaternion::new(f(u)?, f(u)?, f(u)?, f(u)?));
    let catalog = StarCatalog::new(&[0.1], &[0.2], &[3.0], &[1]).expect("one star");
    let _ = FrameProcessor::new(c, cam, catalog, q, caps);
    Ok(())
}

fuzz_target!(|data: &[u8]| {
    let _ = one(&mut Unstructured::new(data));
});
