//! End-to-end runs of the pipeline on synthetic sequences (see `common`): robust and paper
//! compositions, input errors, empty frames, reset.

mod common;

use common::{angle_arcsec, simulate, Scenario, Sequence};
use farnav_core::pipeline::{ClusterClass, FrameStatus};
use farnav_core::{Capacities, Error, FrameInput, FrameProcessor, ImageView, PipelineConfig, Quat, Vec3};
use std::sync::OnceLock;

/// What one frame gave, against the truth.
#[derive(Debug, Clone)]
struct FrameOutcome {
    status: FrameStatus,
    /// Distance of the reported target from the true one, pixels (None when not reported).
    target_err_px: Option<f64>,
    /// Angle between reported and true line of sight, arcsec.
    los_err_arcsec: Option<f64>,
    mount_err_arcsec: f64,
    attitude_err_arcsec: f64,
    n_clusters: u32,
    n_stars: u32,
    n_hotspots: u32,
    attitude_updated: bool,
    hot_pixels_as_target: bool,
}

fn sequence_robust() -> &'static Sequence {
    static SEQ: OnceLock<Sequence> = OnceLock::new();
    SEQ.get_or_init(|| simulate(&Scenario::default()))
}

fn processor(seq: &Sequence, config: PipelineConfig, q_prior: Quat) -> FrameProcessor {
    FrameProcessor::new(config, seq.camera.clone(), seq.catalog.clone(), q_prior, Capacities::default()).expect("valid setup")
}

fn run(seq: &Sequence, fp: &mut FrameProcessor) -> Vec<FrameOutcome> {
    let (w, h) = (seq.camera.width as usize, seq.camera.height as usize);
    let mut out = Vec::new();
    for f in &seq.frames {
        let image = ImageView::new(&f.image, w, h, w).unwrap();
        let input = FrameInput { image, t_j2000_s: f.t_j2000_s, q_body_from_j2000: f.q_body_from_j2000, v_j2000_mps: Some(f.v_orbital) };
        let r = fp.process_frame(&input).expect("valid frame");
        let (target_err_px, los_err_arcsec) = match &r.target {
            Some(t) => (
                Some(((t.x_px - f.target_xy[0]).powi(2) + (t.y_px - f.target_xy[1]).powi(2)).sqrt()),
                Some(t.los_j2000.angle(&f.target_los_j2000).to_degrees() * 3600.0),
            ),
            None => (None, None),
        };
        let hot_pixels_as_target = r.target.as_ref().is_some_and(|t| {
            seq.scenario.hot_pixels.iter().any(|hp| (t.x_px - hp[0] as f64).abs() < 2.0 && (t.y_px - hp[1] as f64).abs() < 2.0)
        });
        out.push(FrameOutcome {
            status: r.status,
            target_err_px,
            los_err_arcsec,
            mount_err_arcsec: angle_arcsec(&r.q_cam_from_body, &seq.q_cam_from_body_true),
            attitude_err_arcsec: angle_arcsec(&r.q_cam_from_j2000, &f.q_cam_from_j2000),
            n_clusters: r.n_clusters,
            n_stars: r.n_stars,
            n_hotspots: r.n_hotspots,
            attitude_updated: r.attitude_updated,
            hot_pixels_as_target,
        });
    }
    out
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn report(name: &str, o: &[FrameOutcome]) {
    let found = o.iter().filter(|f| f.target_err_px.is_some()).count();
    let within1 = o.iter().filter(|f| f.target_err_px.is_some_and(|e| e <= 1.0)).count();
    let los: Vec<f64> = o.iter().filter_map(|f| f.los_err_arcsec).collect();
    let px: Vec<f64> = o.iter().filter_map(|f| f.target_err_px).collect();
    eprintln!(
        "{name}: {} frames, target reported {found}, within 1 px {within1}; median target error {:.3} px, median LOS error {:.1} arcsec, max LOS error {:.1} arcsec",
        o.len(),
        median(px),
        median(los.clone()),
        los.iter().copied().fold(0.0, f64::max)
    );
    for (k, f) in o.iter().enumerate() {
        eprintln!(
            "  frame {k:2}: {:?} err {:>7} px los {:>7} arcsec mount {:8.1} arcsec att {:8.1} arcsec clusters {:3} stars {:3} hot {} upd {}",
            f.status,
            f.target_err_px.map_or("-".to_string(), |e| format!("{e:.3}")),
            f.los_err_arcsec.map_or("-".to_string(), |e| format!("{e:.1}")),
            f.mount_err_arcsec,
            f.attitude_err_arcsec,
            f.n_clusters,
            f.n_stars,
            f.n_hotspots,
            f.attitude_updated as u8
        );
    }
}

#[test]
fn test_robust_mode_finds_target_and_converges_mount_from_03_deg_error() {
    let seq = sequence_robust();
    let mut fp = processor(seq, PipelineConfig::robust(), seq.q_cam_from_body_prior);
    let prior_err = angle_arcsec(&seq.q_cam_from_body_prior, &seq.q_cam_from_body_true);
    assert!((prior_err - 1080.0).abs() < 1.0, "the prior is 0.3 deg off ({prior_err} arcsec)");
    let o = run(seq, &mut fp);
    report("robust", &o);

    let after = &o[5..];
    let hits = after.iter().filter(|f| f.target_err_px.is_some_and(|e| e <= 1.0)).count();
    assert!(hits as f64 >= 0.95 * after.len() as f64, "target within 1 px in {hits} of {} frames", after.len());
    assert!(o.iter().all(|f| !f.hot_pixels_as_target), "a hot pixel is never the target");
    assert!(o[0].attitude_updated, "the mount is acquired on the first frame with stars");
    for (k, f) in o.iter().enumerate().skip(10) {
        assert!(f.mount_err_arcsec < 10.0, "frame {k}: mount error {:.1} arcsec", f.mount_err_arcsec);
    }
    // With the mount converged, the LOS error is the centroid error (~0.1 px ~ 9 arcsec) at most.
    let los_late: Vec<f64> = o[10..].iter().filter_map(|f| f.los_err_arcsec).collect();
    assert!(median(los_late) < 15.0);
    assert!(o.iter().all(|f| f.n_stars >= 20), "stars are identified on every frame");
}

#[test]
fn test_robust_mode_absorbs_a_one_degree_mount_error_within_ten_frames() {
    // A tilt (41 px at the principal point) and a roll about the boresight (8 px in the corners,
    // 2 px at the principal point from a small tilt).
    for (name, tilt, roll) in [("robust, 1 deg tilt prior", 1.0, 0.0), ("robust, 1 deg roll + 0.05 deg tilt prior", 0.05, 1.0)] {
        let sc = Scenario { n_frames: 14, prior_error_deg: tilt, prior_roll_deg: roll, seed: 99, ..Scenario::default() };
        let seq = simulate(&sc);
        let mut fp = processor(&seq, PipelineConfig::robust(), seq.q_cam_from_body_prior);
        let o = run(&seq, &mut fp);
        report(name, &o);
        for (k, f) in o.iter().enumerate().skip(10) {
            assert!(f.mount_err_arcsec < 10.0, "{name}, frame {k}: mount error {:.1} arcsec", f.mount_err_arcsec);
        }
        let hits = o[5..].iter().filter(|f| f.target_err_px.is_some_and(|e| e <= 1.0)).count();
        assert!(hits + 1 >= o.len() - 5, "{name}: {hits} hits");
    }
}

#[test]
fn test_aberration_correction_removes_the_mount_bias() {
    // Without the correction of eq. 18-24, the mount absorbs the aberration: a bias of about
    // |v x boresight| / c (~14 arcsec here); with it, the mount is within a few arcsec.
    let seq = sequence_robust();
    let last = seq.frames.last().unwrap();
    let v = common::annual_velocity(last.t_j2000_s) + last.v_orbital;
    let boresight = last.q_cam_from_j2000.inverse() * Vec3::z();
    let expected_bias = (v.cross(&boresight).norm() / common::C).to_degrees() * 3600.0;
    let mut off = PipelineConfig::robust();
    off.aberration.enabled = false;
    let mut fp_off = processor(seq, off, seq.q_cam_from_body_prior);
    let o_off = run(seq, &mut fp_off);
    let mut fp_on = processor(seq, PipelineConfig::robust(), seq.q_cam_from_body_prior);
    let o_on = run(seq, &mut fp_on);
    let bias_off = median(o_off[10..].iter().map(|f| f.mount_err_arcsec).collect());
    let bias_on = median(o_on[10..].iter().map(|f| f.mount_err_arcsec).collect());
    let los_off = median(o_off[10..].iter().filter_map(|f| f.los_err_arcsec).collect());
    let los_on = median(o_on[10..].iter().filter_map(|f| f.los_err_arcsec).collect());
    eprintln!(
        "aberration: expected bias {expected_bias:.1} arcsec; median mount error off {bias_off:.1}, on {bias_on:.1}; \
         median LOS error off {los_off:.1}, on {los_on:.1} arcsec"
    );
    assert!((bias_off - expected_bias).abs() < 0.3 * expected_bias, "{bias_off} vs {expected_bias}");
    assert!(bias_on < 0.25 * expected_bias);
    assert!(los_on < los_off);
}

#[test]
fn test_paper_mode_runs_and_reports() {
    let seq = sequence_robust();
    // As published: nearest-neighbour marking within 3 px cannot absorb a 0.3 deg (12 px) prior
    // error, so the paper's pipeline is given a prior within its reach (0.02 deg ~ 0.8 px) too.
    for (name, q_prior) in [
        ("paper, 0.3 deg prior", seq.q_cam_from_body_prior),
        (
            "paper, 0.02 deg prior",
            Quat::from_axis_angle(&Vec3::x_axis(), 0.02f64.to_radians()) * seq.q_cam_from_body_true,
        ),
    ] {
        let mut fp = processor(seq, PipelineConfig::paper(), q_prior);
        fp.set_hotspots(&[[120.0, 410.0], [640.0, 130.0]]);
        let o = run(seq, &mut fp);
        report(name, &o);
        assert!(o.iter().all(|f| f.status != FrameStatus::Empty && f.n_clusters > 20));
        assert!(o.iter().all(|f| !f.hot_pixels_as_target), "user-listed hot pixels are never the target");
        // Paper mode's target (eq. 11-13, displacements between two frames): reported on every
        // frame after the first, at the true target within half a pixel, never on the first.
        assert_eq!(o[0].status, FrameStatus::NoTarget, "{name}: eq. 11-13 need a previous frame");
        for (k, f) in o.iter().enumerate().skip(1) {
            assert_eq!(f.status, FrameStatus::Target, "{name}, frame {k}");
            let e = f.target_err_px.expect("a target report");
            assert!(e < 0.5, "{name}, frame {k}: target {e:.3} px from the truth");
        }
        let los = |f: &FrameOutcome| f.los_err_arcsec.unwrap();
        if name.contains("0.02") {
            assert!(o.iter().filter(|f| f.attitude_updated).count() > o.len() / 2);
            assert!(o.last().unwrap().mount_err_arcsec < 72.0, "the mount improves on its 72 arcsec prior");
            // The line of sight follows the mount estimate down to a few arcsec.
            assert!(o[o.len() - 5..].iter().all(|f| los(f) < 10.0), "{name}: final LOS errors");
            assert!(o.iter().skip(1).all(|f| (los(f) - f.mount_err_arcsec).abs() < 5.0));
        } else {
            // Nearest-neighbour marking cannot absorb 0.3 deg: no star, no attitude update, and the
            // line of sight carries the prior's 1080 arcsec error.
            assert!(o.iter().all(|f| f.n_stars == 0 && !f.attitude_updated), "{name}");
            assert!(o.iter().skip(1).all(|f| (los(f) - 1080.0).abs() < 5.0), "{name}");
        }
    }
}

#[test]
fn test_hot_pixels_are_classified_and_never_stars() {
    let seq = sequence_robust();
    let mut fp = processor(seq, PipelineConfig::robust(), seq.q_cam_from_body_prior);
    let (w, h) = (seq.camera.width as usize, seq.camera.height as usize);
    let mut last_classes = Vec::new();
    for f in &seq.frames {
        let image = ImageView::new(&f.image, w, h, w).unwrap();
        let input = FrameInput { image, t_j2000_s: f.t_j2000_s, q_body_from_j2000: f.q_body_from_j2000, v_j2000_mps: None };
        let r = fp.process_frame(&input).unwrap();
        let t = &r.clusters;
        assert_eq!(t.x.len(), r.n_clusters as usize);
        assert_eq!(t.class.iter().filter(|c| **c == ClusterClass::Star).count(), r.n_stars as usize);
        assert_eq!(t.class.iter().filter(|c| **c == ClusterClass::Hotspot).count(), r.n_hotspots as usize);
        assert!(t.class.iter().zip(&t.hip).all(|(c, hip)| (*c == ClusterClass::Star) == (*hip != 0) || *c == ClusterClass::Target));
        last_classes.clear();
        for hp in &seq.scenario.hot_pixels {
            let j = (0..t.x.len()).find(|&j| (t.x[j] - hp[0] as f64).abs() < 0.5 && (t.y[j] - hp[1] as f64).abs() < 0.5);
            last_classes.push(j.map(|j| t.class[j]));
        }
    }
    eprintln!("hot pixel classes on the last frame: {last_classes:?}");
    assert!(last_classes.iter().all(|c| *c == Some(ClusterClass::Hotspot)), "{last_classes:?}");

    // reset() forgets tracks but keeps the hot-pixel map: hot on the very first frame after it.
    fp.reset();
    let f = &seq.frames[0];
    let image = ImageView::new(&f.image, w, h, w).unwrap();
    let input = FrameInput { image, t_j2000_s: f.t_j2000_s, q_body_from_j2000: f.q_body_from_j2000, v_j2000_mps: None };
    let r = fp.process_frame(&input).unwrap();
    let t = &r.clusters;
    for hp in &seq.scenario.hot_pixels {
        let j = (0..t.x.len()).find(|&j| (t.x[j] - hp[0] as f64).abs() < 0.5 && (t.y[j] - hp[1] as f64).abs() < 0.5);
        assert_eq!(j.map(|j| t.class[j]), Some(ClusterClass::Hotspot), "hot pixel {hp:?} after reset");
    }
}

#[test]
fn test_input_errors_are_reported_not_panics() {
    let seq = sequence_robust();
    let mut fp = processor(seq, PipelineConfig::robust(), seq.q_cam_from_body_prior);
    let (w, h) = (seq.camera.width as usize, seq.camera.height as usize);
    let f0 = &seq.frames[0];
    let f1 = &seq.frames[1];
    let ok = |t: f64| FrameInput {
        image: ImageView::new(&f0.image, w, h, w).unwrap(),
        t_j2000_s: t,
        q_body_from_j2000: f0.q_body_from_j2000,
        v_j2000_mps: Some(f0.v_orbital),
    };
    // Wrong size.
    let small = ImageView::new(&f0.image, w - 1, h, w).unwrap();
    match fp.process_frame(&FrameInput { image: small, ..ok(f0.t_j2000_s) }) {
        Err(Error::Image(farnav_core::detect::ImageError::SizeMismatch { width, expected_width, .. })) => {
            assert_eq!((width, expected_width), (w - 1, w));
        }
        other => panic!("{other:?}"),
    }
    // Bad time, quaternion, velocity.
    for t in [f64::NAN, f64::INFINITY] {
        assert!(matches!(fp.process_frame(&ok(t)), Err(Error::Input { field: "t_j2000_s", .. })));
    }
    let nan_q = Quat::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
    assert!(matches!(
        fp.process_frame(&FrameInput { q_body_from_j2000: nan_q, ..ok(f0.t_j2000_s) }),
        Err(Error::Input { field: "q_body_from_j2000", .. })
    ));
    assert!(matches!(
        fp.process_frame(&FrameInput { v_j2000_mps: Some(Vec3::new(0.0, f64::NAN, 0.0)), ..ok(f0.t_j2000_s) }),
        Err(Error::Input { field: "v_j2000_mps", .. })
    ));
    // The rejected frames changed nothing: the first valid frame is accepted.
    assert!(fp.process_frame(&ok(f0.t_j2000_s)).is_ok());
    // Time going backwards or standing still.
    for t in [f0.t_j2000_s, f0.t_j2000_s - 1.0] {
        match fp.process_frame(&ok(t)) {
            Err(Error::Input { field: "t_j2000_s", reason }) => assert!(reason.contains("increase")),
            other => panic!("{other:?}"),
        }
    }
    let next = FrameInput {
        image: ImageView::new(&f1.image, w, h, w).unwrap(),
        t_j2000_s: f1.t_j2000_s,
        q_body_from_j2000: f1.q_body_from_j2000,
        v_j2000_mps: None,
    };
    assert!(fp.process_frame(&next).is_ok());
    // After reset the time order restarts, and the mount is back to the prior.
    fp.reset();
    assert!(angle_arcsec(&fp.q_cam_from_body(), &seq.q_cam_from_body_prior) < 1e-6);
    assert!(fp.process_frame(&ok(f0.t_j2000_s)).is_ok());
}

#[test]
fn test_empty_frames_give_status_empty() {
    let seq = sequence_robust();
    let (w, h) = (seq.camera.width as usize, seq.camera.height as usize);
    // Noise only (bounded noise: never 6 sigma), exact zeros (an ROI product with no window), and
    // a perfectly flat frame.
    let mut rng = common::Lcg(5);
    let noise: Vec<u16> = (0..w * h).map(|_| (200.0 + 6.0 * rng.normal_fast()).round() as u16).collect();
    let zeros = vec![0u16; w * h];
    let flat = vec![300u16; w * h];
    for config in [PipelineConfig::robust(), PipelineConfig::paper()] {
        let mut fp = processor(seq, config, seq.q_cam_from_body_prior);
        for (k, img) in [&noise, &zeros, &flat].into_iter().enumerate() {
            let f = &seq.frames[k];
            let input = FrameInput {
                image: ImageView::new(img, w, h, w).unwrap(),
                t_j2000_s: f.t_j2000_s,
                q_body_from_j2000: f.q_body_from_j2000,
                v_j2000_mps: None,
            };
            let r = fp.process_frame(&input).expect("an empty frame is not an error");
            assert_eq!(r.status, FrameStatus::Empty, "image {k}");
            assert!(r.target.is_none() && r.n_clusters == 0 && r.n_stars == 0 && !r.attitude_updated);
            assert!(angle_arcsec(&r.q_cam_from_body, &seq.q_cam_from_body_prior) < 1e-6, "no stars, no mount update");
        }
    }
}
