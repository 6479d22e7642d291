//! Mount filter start-up on a synthetic sequence (see `common`) with the a-priori mount 0.05 deg
//! (180 arcsec, about 2 px: no acquisition reset) off the true one.
//!
//! Paper mode blends every measurement with lambda = 0.9 from the first frame, so the mount error
//! decays as 0.9^n (eq. 16): 180 arcsec needs about 28 updates to get under 10 arcsec. Robust mode
//! takes the first measurement outright and averages the next ones (the start-up schedule), so
//! the error is at the measurement noise from the first frame with stars.

mod common;

use common::{angle_arcsec, simulate, Scenario};
use farnav_core::{Capacities, FrameInput, FrameProcessor, ImageView, PipelineConfig};

/// Mount error after each frame, arcsec, and whether the frame updated the mount.
fn mount_errors(config: PipelineConfig, seq: &common::Sequence) -> Vec<(f64, bool)> {
    let (w, h) = (seq.camera.width as usize, seq.camera.height as usize);
    let mut fp =
        FrameProcessor::new(config, seq.camera.clone(), seq.catalog.clone(), seq.q_cam_from_body_prior, Capacities::default()).unwrap();
    let mut out = Vec::with_capacity(seq.frames.len());
    for f in &seq.frames {
        let image = ImageView::new(&f.image, w, h, w).unwrap();
        let input = FrameInput { image, t_j2000_s: f.t_j2000_s, q_body_from_j2000: f.q_body_from_j2000, v_j2000_mps: Some(f.v_orbital) };
        let r = fp.process_frame(&input).unwrap();
        out.push((angle_arcsec(&r.q_cam_from_body, &seq.q_cam_from_body_true), r.attitude_updated));
        assert!(!fp.attitude_stats().reset, "a 2 px prior error must not trigger the acquisition reset");
    }
    out
}

#[test]
fn test_robust_mount_is_at_the_noise_from_the_first_update_paper_decays_as_lambda_to_the_n() {
    let sc = Scenario { n_frames: 8, prior_error_deg: 0.05, ..Scenario::default() };
    let seq = simulate(&sc);
    let prior = angle_arcsec(&seq.q_cam_from_body_prior, &seq.q_cam_from_body_true);
    assert!((prior - 180.0).abs() < 1.0, "{prior}");
    let robust = mount_errors(PipelineConfig::robust(), &seq);
    let paper = mount_errors(PipelineConfig::paper(), &seq);
    eprintln!("robust {robust:?}\npaper {paper:?}");
    assert!(robust.iter().all(|&(_, u)| u) && paper.iter().all(|&(_, u)| u), "every frame has stars");
    // Robust: under 10 arcsec from the first frame on.
    for (k, &(e, _)) in robust.iter().enumerate() {
        assert!(e < 10.0, "robust frame {k}: {e} arcsec");
    }
    // Paper: eq. 16 from the prior, 180 * 0.9^(k+1) after frame k, to within the measurement
    // noise.
    for (k, &(e, _)) in paper.iter().enumerate() {
        let expected = prior * 0.9f64.powi(k as i32 + 1);
        assert!((e - expected).abs() < 10.0, "paper frame {k}: {e} vs {expected} arcsec");
    }
}
