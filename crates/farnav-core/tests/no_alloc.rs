//! `FrameProcessor::process_frame` does not allocate in steady state: a counting global allocator
//! (this test binary only) counts the allocations made by the test thread while frames 3..20 of
//! a synthetic sequence are processed, in both compositions.

mod common;

use farnav_core::{Capacities, FrameInput, FrameProcessor, ImageView, PipelineConfig};
use std::sync::atomic::Ordering;

#[path = "common/counting_alloc.rs"]
mod counting_alloc;

use counting_alloc::{Counting, ALLOCATIONS, COUNTING};

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn test_process_frame_does_not_allocate_in_steady_state() {
    // The counter sees an allocation of this thread.
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTING.with(|c| c.set(true));
    let v: Vec<u8> = std::hint::black_box(Vec::with_capacity(64));
    COUNTING.with(|c| c.set(false));
    drop(v);
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed) - before, 1, "the counting allocator works");

    let sc = common::Scenario { n_frames: 21, ..common::Scenario::default() };
    let seq = common::simulate(&sc);
    let (w, h) = (seq.camera.width as usize, seq.camera.height as usize);
    for config in [PipelineConfig::robust(), PipelineConfig::paper()] {
        let name = format!("{:?}", config.mode);
        let mut fp = FrameProcessor::new(config, seq.camera.clone(), seq.catalog.clone(), seq.q_cam_from_body_prior, Capacities::default())
            .unwrap();
        fp.set_hotspots(&[[120.0, 410.0]]);
        let mut per_frame = Vec::with_capacity(seq.frames.len());
        for (k, f) in seq.frames.iter().enumerate() {
            let image = ImageView::new(&f.image, w, h, w).unwrap();
            let input = FrameInput { image, t_j2000_s: f.t_j2000_s, q_body_from_j2000: f.q_body_from_j2000, v_j2000_mps: Some(f.v_orbital) };
            let before = ALLOCATIONS.load(Ordering::Relaxed);
            COUNTING.with(|c| c.set(true));
            let n_clusters = fp.process_frame(&input).map(|r| r.n_clusters);
            COUNTING.with(|c| c.set(false));
            let n = ALLOCATIONS.load(Ordering::Relaxed) - before;
            assert!(n_clusters.unwrap() > 0);
            per_frame.push((k, n));
        }
        eprintln!("{name}: allocations per frame {per_frame:?}");
        let steady: usize = per_frame[3..=20].iter().map(|&(_, n)| n).sum();
        assert_eq!(steady, 0, "{name}: allocations in frames 3..20: {per_frame:?}");
    }
}

#[test]
fn test_sparse_mount_step_does_not_allocate() {
    use farnav_core::sparse_mount::{CoreFrame, Sighting, SparseMountConfig, SparseMountFilter};
    use farnav_core::Vec2;

    let sc = common::Scenario { n_frames: 14, ..common::Scenario::default() };
    let seq = common::simulate(&sc);
    let (w, h) = (seq.camera.width as usize, seq.camera.height as usize);
    let cat = &seq.catalog;
    let ids: Vec<u32> = (0..cat.len() as u32).map(|i| cat.id(i)).collect();
    let los: Vec<_> = (0..cat.len() as u32).map(|i| cat.los_j2000(i)).collect();
    let mag: Vec<f64> = (0..cat.len() as u32).map(|i| cat.mag(i)).collect();
    let caps = Capacities::default();
    let mut fp = FrameProcessor::new(PipelineConfig::robust(), seq.camera.clone(), seq.catalog.clone(), seq.q_cam_from_body_prior, caps).unwrap();
    let mut filter = SparseMountFilter::new(SparseMountConfig::default(), seq.camera.clone(), &ids, &los, &mag, seq.q_cam_from_body_prior, caps.max_clusters).unwrap();
    let mut per_frame = Vec::with_capacity(seq.frames.len());
    for (k, f) in seq.frames.iter().enumerate() {
        let image = ImageView::new(&f.image, w, h, w).unwrap();
        let input = FrameInput { image, t_j2000_s: f.t_j2000_s, q_body_from_j2000: f.q_body_from_j2000, v_j2000_mps: Some(f.v_orbital) };
        let before_mount = fp.q_cam_from_body();
        let r = fp.process_frame(&input).unwrap();
        let frame = CoreFrame {
            q_body_from_j2000: f.q_body_from_j2000,
            q_aberration: r.q_aberration,
            core_mount_before: before_mount,
            core_mount_after: r.q_cam_from_body,
            attitude_updated: r.attitude_updated,
            n_stars: r.n_stars,
            target_px: r.target.map(|t| Vec2::new(t.x_px, t.y_px)),
        };
        let c = &r.clusters;
        // Every other frame with its star ids hidden: a dark frame, whose clusters vote.
        let dark = k % 2 == 1;
        let sightings = (0..c.x.len()).map(|j| Sighting { x_px: c.x[j], y_px: c.y[j], hip: if dark { 0 } else { c.hip[j] }, free: dark || c.hip[j] == 0 });
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        COUNTING.with(|c| c.set(true));
        let report = filter.step(&frame, sightings);
        COUNTING.with(|c| c.set(false));
        assert!(report.mount_sigma_arcsec.is_finite());
        per_frame.push(ALLOCATIONS.load(Ordering::Relaxed) - before);
    }
    assert!(per_frame.iter().all(|&n| n == 0), "allocations per step: {per_frame:?}");
}
