//! One focused test for each equation of the paper (Benninghoff et al., sections 2.1-2.5) that
//! the module tests do not pin down on its own, through the crate's public API only.
//!
//! Expected values come from the paper's formulas written out here: the spec's camera model
//! typed again (`h_ref`), rotation matrices from Rodrigues' formula (`rodrigues`) rather than
//! from the quaternions under test, and small cases whose answer is computed by hand in the test.
//! `docs/equations.md` maps every equation to the tests that cover it.

use farnav_core::aberration::{self, AberrationConfig, C_MPS};
use farnav_core::attitude::MountFilter;
use farnav_core::camera::CameraModel;
use farnav_core::catalog::{radec_to_unit, StarCatalog};
use farnav_core::detect::{BackgroundMode, Cluster, DetectCapacity, DetectConfig, Detector, ImageView, ThresholdMode};
use farnav_core::starid::{StarIdConfig, StarIdMethod, StarIdentifier};
use farnav_core::target::{TargetConfig, TargetFrame, TargetSelector};
use farnav_core::track::{similarity, ClusterTrack, TrackConfig, TrackFrame, Tracker};
use farnav_core::{quat_to_xyzw, Quat, Vec2, Vec3};
use nalgebra::{Matrix3, Unit};

// ---- independent helpers -----------------------------------------------------------------------

/// Active rotation matrix of `angle` about `axis` (Rodrigues): `R = cos I + sin [k]x + (1 - cos) k k^T`.
fn rodrigues(axis: &Vec3, angle: f64) -> Matrix3<f64> {
    let k = axis.normalize();
    let kx = Matrix3::new(0.0, -k.z, k.y, k.z, 0.0, -k.x, -k.y, k.x, 0.0);
    Matrix3::identity() * angle.cos() + kx * angle.sin() + k * k.transpose() * (1.0 - angle.cos())
}

/// The same rotation as a quaternion (nalgebra's constructor, the convention under test).
fn quat(axis: &Vec3, angle: f64) -> Quat {
    Quat::from_axis_angle(&Unit::new_normalize(*axis), angle)
}

/// The spec's camera model h written out again: pinhole, then pixel-unit radial and tangential
/// distortion about the principal point.
fn h_ref(cam: &CameraModel, r: &Vec3) -> Vec2 {
    let (xu, yu) = (cam.fx * r.x / r.z, cam.fy * r.y / r.z);
    let r2 = xu * xu + yu * yu;
    let [k1, k2, k3] = cam.radial;
    let [p1, p2] = cam.tangential;
    let k = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
    let xd = xu * k + 2.0 * p1 * xu * yu + p2 * (r2 + 2.0 * xu * xu);
    let yd = yu * k + p1 * (r2 + 2.0 * yu * yu) + 2.0 * p2 * xu * yu;
    Vec2::new(cam.cx + xd, cam.cy + yd)
}

fn cluster(x: f64, y: f64, s: f64) -> Cluster {
    Cluster { x, y, weighted_size: s, n_pixels: 9, peak: 0.3, mxx: 1.0, myy: 1.0, ..Default::default() }
}

fn track_frame<'a>(c: &'a [Cluster], star: &'a [Option<u32>], q: &'a Quat, t: f64, cam: &'a CameraModel) -> TrackFrame<'a> {
    TrackFrame { clusters: c, star, q_cam_from_j2000: q, t_j2000_s: t, camera: cam }
}

fn xyzw(q: &Quat) -> [f64; 4] {
    quat_to_xyzw(q)
}

/// Eq. 19 written out: `v (-sin Phi0, cos Phi0 cos beta, cos Phi0 sin beta)`.
fn annual_ref(t: f64) -> Vec3 {
    let phi0 = 1.75337 + 1.99106e-7 * t;
    let beta = 23.439096 * core::f64::consts::PI / 180.0;
    Vec3::new(-phi0.sin(), phi0.cos() * beta.cos(), phi0.cos() * beta.sin()) * 29_782.0
}

// ---- 2.1: eq. 1-2, eq. 3, the prediction rule ----------------------------------------------

/// A 10 x 8 u16 frame of level 5 with hand-placed pixels (saturation 100, so I = value / 100).
fn small_frame(pixels: &[(usize, usize, u16)]) -> Vec<u16> {
    let (w, h) = (10, 8);
    let mut img = vec![5u16; w * h];
    for &(x, y, v) in pixels {
        img[y * w + x] = v;
    }
    img
}

#[test]
fn test_eq1_eq2_hysteresis_centroid_and_weighted_size_by_hand() {
    // I1 = 0.1, I2 = 0.4: a cluster is 8-connected pixels with I > I1, one of them I > I2.
    // Cluster A: (2,2) 0.5, (3,2) 0.3, (2,3) 0.2, (4,1) 0.25 (diagonal to (3,2)); (3,3) is exactly
    // I1 and not part of it. B: (7,5) 0.41 alone. C: (4,4) 0.15 has no pixel above I2. D: (7,1)
    // is exactly I2, so not above it.
    let img = small_frame(&[(2, 2, 50), (3, 2, 30), (2, 3, 20), (4, 1, 25), (3, 3, 10), (7, 5, 41), (4, 4, 15), (7, 1, 40)]);
    let cfg = DetectConfig { threshold: ThresholdMode::Fixed, i1: 0.1, i2: 0.4, subtract_background: false, ..Default::default() };
    let mut det = Detector::new(cfg, 10, 8, 100.0, DetectCapacity::default()).unwrap();
    let mut out = Vec::with_capacity(1024);
    det.detect(&ImageView::new(&img, 10, 8, 10).unwrap(), &mut out).unwrap();
    assert_eq!(out.len(), 2, "{out:?}");
    let a = out.iter().find(|c| c.n_pixels == 4).expect("cluster A");
    let b = out.iter().find(|c| c.n_pixels == 1).expect("cluster B");
    // eq. 2: s = sum I.
    let s = 0.5 + 0.3 + 0.2 + 0.25;
    assert!((a.weighted_size - s).abs() < 1e-12, "{}", a.weighted_size);
    // eq. 1: c = sum I p / sum I.
    let cx = (0.5 * 2.0 + 0.3 * 3.0 + 0.2 * 2.0 + 0.25 * 4.0) / s;
    let cy = (0.5 * 2.0 + 0.3 * 2.0 + 0.2 * 3.0 + 0.25 * 1.0) / s;
    assert!((a.x - cx).abs() < 1e-12 && (a.y - cy).abs() < 1e-12, "({}, {}) vs ({cx}, {cy})", a.x, a.y);
    assert!((b.x - 7.0).abs() < 1e-12 && (b.y - 5.0).abs() < 1e-12 && (b.weighted_size - 0.41).abs() < 1e-12);

    // farnav's deviation: with background subtraction the weights are I - B (B at the cluster).
    let cfg = DetectConfig {
        threshold: ThresholdMode::Fixed,
        i1: 0.1,
        i2: 0.4,
        background: BackgroundMode::Global,
        subtract_background: true,
        ..Default::default()
    };
    let mut det = Detector::new(cfg, 10, 8, 100.0, DetectCapacity::default()).unwrap();
    det.detect(&ImageView::new(&img, 10, 8, 10).unwrap(), &mut out).unwrap();
    let a = out.iter().find(|c| c.n_pixels == 4).expect("cluster A");
    let bg = a.background;
    assert!((bg - 0.05).abs() < 0.01, "B = {bg}");
    let w = [(0.5 - bg, 2.0, 2.0), (0.3 - bg, 3.0, 2.0), (0.2 - bg, 2.0, 3.0), (0.25 - bg, 4.0, 1.0)];
    let s: f64 = w.iter().map(|p| p.0).sum();
    let cx = w.iter().map(|p| p.0 * p.1).sum::<f64>() / s;
    let cy = w.iter().map(|p| p.0 * p.2).sum::<f64>() / s;
    assert!((a.weighted_size - s).abs() < 1e-12);
    assert!((a.x - cx).abs() < 1e-12 && (a.y - cy).abs() < 1e-12);
}

#[test]
fn test_eq3_standard_convention_not_the_printed_sin_cos_swap() {
    for &(ra_deg, dec_deg) in &[(0.0, 0.0), (90.0, 0.0), (30.0, 45.0), (200.0, -60.0), (359.0, 89.0), (123.4, -5.6)] {
        let (a, d) = (f64::to_radians(ra_deg), f64::to_radians(dec_deg));
        let want = Vec3::new(d.cos() * a.cos(), d.cos() * a.sin(), d.sin());
        assert!((radec_to_unit(a, d) - want).norm() < 1e-15, "({ra_deg}, {dec_deg})");
        // The catalog stores the same direction; and RA is the longitude from +x towards +y.
        let cat = StarCatalog::new(&[a], &[d], &[5.0], &[7]).unwrap();
        let r = cat.los_j2000(0);
        assert!((r - want).norm() < 1e-15);
        let d = (r.y.atan2(r.x).to_degrees() - ra_deg).rem_euclid(360.0);
        assert!(d.min(360.0 - d) < 1e-9, "RA is the longitude from +x towards +y");
    }
    // The formula as printed, (sin a cos d, cos a cos d, sin d), would put RA 0 on +y.
    assert!((radec_to_unit(0.0, 0.0) - Vec3::x()).norm() < 1e-15);
}

#[test]
fn test_rule_2_1_only_stars_in_front_inside_the_image_and_not_too_faint_are_marked() {
    let cam = CameraModel::vbs();
    // A non-trivial camera attitude; its matrix from Rodrigues, stars placed in J2000 with it.
    let (axis, angle) = (Vec3::new(0.2, -0.7, 0.4), 2.1);
    let dcm = rodrigues(&axis, angle);
    let q = quat(&axis, angle);
    let to_radec = |r_cam: &Vec3| {
        let r = dcm.transpose() * r_cam.normalize();
        (r.y.atan2(r.x), r.z.clamp(-1.0, 1.0).asin())
    };
    // A pixel just outside the left image edge (-0.5): solve the radial distortion by fixed point.
    let (xd, yd) = (-1.5 - cam.cx, 200.0 - cam.cy);
    let (mut xu, mut yu) = (xd, yd);
    for _ in 0..50 {
        let k = 1.0 + cam.radial[0] * (xu * xu + yu * yu);
        xu = xd / k;
        yu = yd / k;
    }
    let r_outside = Vec3::new(xu / cam.fx, yu / cam.fy, 1.0);
    let stars: [(&str, Vec3, f64); 5] = [
        ("bright, in view", Vec3::new(0.02, 0.01, 1.0), 5.0),
        ("at the magnitude limit", Vec3::new(-0.04, 0.03, 1.0), 7.5),
        ("fainter than the limit", Vec3::new(0.05, -0.05, 1.0), 7.51),
        ("behind the camera", -Vec3::new(-0.06, -0.02, 1.0), 4.0),
        ("just outside the image", r_outside, 4.0),
    ];
    let mut ra = Vec::new();
    let mut dec = Vec::new();
    let mut clusters = Vec::new();
    for (k, (_, r_cam, _)) in stars.iter().enumerate() {
        let (a, d) = to_radec(r_cam);
        ra.push(a);
        dec.push(d);
        // A cluster where a camera model without the z > 0 test would put the star (x/z, y/z
        // are the same for r and -r), and inside the image next to the star beyond its edge.
        let front = if r_cam.z > 0.0 { *r_cam } else { -r_cam };
        let p = h_ref(&cam, &front);
        let p = if k == 4 { Vec2::new(0.3, p.y) } else { p + Vec2::new(0.4, -0.3) };
        clusters.push(cluster(p.x, p.y, 1.0));
    }
    assert!((h_ref(&cam, &r_outside).x + 1.5).abs() < 1e-6, "the fifth star is 1 px beyond the edge");
    let mags: Vec<f64> = stars.iter().map(|s| s.2).collect();
    let ids: Vec<u32> = (1..=5).collect();
    let cat = StarCatalog::new(&ra, &dec, &mags, &ids).unwrap();
    let cfg = StarIdConfig { method: StarIdMethod::Nearest, mag_limit: 7.5, match_radius_px: 3.0, ..Default::default() };
    let mut id = StarIdentifier::new(cfg, 64, 64).unwrap();
    let mut out = Vec::with_capacity(64);
    let stats = id.identify(&clusters, &[], &cat, &cam, &q, &mut out);
    let mut marked: Vec<u32> = out.iter().map(|m| m.cluster).collect();
    marked.sort_unstable();
    assert_eq!(marked, vec![0, 1], "only the first two are marked: {out:?}");
    for m in &out {
        assert_eq!(cat.id(m.star), m.cluster + 1, "each cluster is its own star");
        // eq. 4 + h: the predicted pixel is h(R r_j2000), R from Rodrigues, h written out.
        let p = h_ref(&cam, &(dcm * cat.los_j2000(m.star)));
        assert!((m.x_pred - p.x).abs() < 1e-9 && (m.y_pred - p.y).abs() < 1e-9);
    }
    assert_eq!(stats.n_predicted, 2, "predicted: in front, inside the image and mag <= 7.5");
}

// ---- 2.2: eq. 5-10 and the hot-spot rule ---------------------------------------------------

#[test]
fn test_eq5_eq6_star_propagated_through_body_rotation_and_mount_eq7_others_at_previous_centre() {
    let cam = CameraModel::vbs();
    // R_SC^cam, R_J2000^SC(t) and R_J2000^SC(t + dt) from Rodrigues; the tracker gets the
    // camera attitudes as quaternions built from the same axes and angles.
    let (m_axis, m_ang) = (Vec3::new(0.3, -0.5, 0.8), 0.7);
    let (b_axis, b_ang) = (Vec3::new(-0.2, 0.9, 0.1), 1.9);
    let (d_axis, d_ang) = (Vec3::new(0.4, 0.1, -0.3), 40.0 / cam.fx);
    let m = rodrigues(&m_axis, m_ang);
    let b0 = rodrigues(&b_axis, b_ang);
    let b1 = rodrigues(&d_axis, d_ang) * b0;
    let q0 = quat(&m_axis, m_ang) * quat(&b_axis, b_ang);
    let q1 = quat(&m_axis, m_ang) * quat(&d_axis, d_ang) * quat(&b_axis, b_ang);

    let star_cam0 = Vec3::new(0.03, -0.02, 1.0).normalize();
    let other_cam0 = Vec3::new(-0.05, 0.04, 1.0).normalize();
    let c_prev = h_ref(&cam, &star_cam0);
    let o_prev = h_ref(&cam, &other_cam0);
    // eq. 5a: r_J2000 = R_SC^J2000(t) R_cam^SC r_cam(t); eq. 5b: r_cam(t + dt) = R_SC^cam R_J2000^SC(t + dt) r_J2000.
    let propagate = |r_cam0: &Vec3| m * b1 * (b0.transpose() * (m.transpose() * r_cam0));
    let c_prop = h_ref(&cam, &propagate(&star_cam0)); // eq. 6
    let o_prop = h_ref(&cam, &propagate(&other_cam0));
    let shift = (c_prop - c_prev).norm();
    assert!(shift > 20.0 && shift < 200.0, "the attitude change moves the image by {shift} px (gate 8 px)");

    let mut tr = Tracker::new(TrackConfig::paper(), 16, 16).unwrap();
    let prev = [cluster(c_prev.x, c_prev.y, 3.0), cluster(o_prev.x, o_prev.y, 3.0)];
    tr.update(&track_frame(&prev, &[Some(0), None], &q0, 100.0, &cam));
    let star_now = c_prop + Vec2::new(0.3, -0.4);
    let other_now = o_prev + Vec2::new(0.6, 0.8);
    let decoy = c_prev + Vec2::new(0.5, 0.0);
    let cur = [cluster(star_now.x, star_now.y, 3.0), cluster(other_now.x, other_now.y, 3.0), cluster(decoy.x, decoy.y, 3.0)];
    tr.update(&track_frame(&cur, &[Some(0), None, None], &q1, 130.0, &cam));
    let t = tr.tracks();
    // eq. 7, star: Delta p = |c_j - c_prop| = 0.5 px, and it links.
    assert_eq!(t[0].prev, Some(0));
    assert!((t[0].dp_inertial_px - 0.5).abs() < 1e-6, "|c_j - c_prop| = {}", t[0].dp_inertial_px);
    // eq. 7, not a star: Delta p = |c_j - c_prev| = 1 px, although its propagated position is far.
    assert_eq!(t[1].prev, Some(1));
    assert!((t[1].dp_px - 1.0).abs() < 1e-9);
    assert!((t[1].dp_inertial_px - (other_now - o_prop).norm()).abs() < 1e-6);
    assert!(t[1].dp_inertial_px > 8.0);
    // The decoy at the star's previous centre stays unlinked.
    assert_eq!(t[2].prev, None);
    // eq. 11 for the star: the raw image displacement.
    assert!((t[0].dp_px - (star_now - c_prev).norm()).abs() < 1e-9);
}

#[test]
fn test_eq8_size_deviation_is_absolute_and_gated_at_ds_max() {
    let cam = CameraModel::vbs();
    let q = Quat::identity();
    let cfg = TrackConfig::paper();
    assert_eq!((cfg.ds_max, cfg.ds_rel_max), (5.0, 0.0));
    let mut tr = Tracker::new(cfg, 16, 16).unwrap();
    let at = [(100.0, 100.0), (300.0, 100.0), (500.0, 100.0), (100.0, 400.0), (600.0, 400.0)];
    let prev: Vec<Cluster> = at.iter().map(|p| cluster(p.0, p.1, 10.0)).collect();
    tr.update(&track_frame(&prev, &[None; 5], &q, 0.0, &cam));
    // Delta s = |s_j - s_i|: 5.01 above and below are both gated, 4.99 above and below both link.
    let sizes = [15.01, 4.99, 14.99, 5.01];
    let mut cur: Vec<Cluster> = at[..4].iter().zip(sizes).map(|(p, s)| cluster(p.0 + 1.0, p.1, s)).collect();
    // And at equal position deviation the cluster of nearer size wins: |13 - 10| > |10.5 - 10|.
    cur.push(cluster(601.0, 400.0, 13.0));
    cur.push(cluster(599.0, 400.0, 10.5));
    tr.update(&track_frame(&cur, &[None; 6], &q, 30.0, &cam));
    let links: Vec<Option<u32>> = tr.tracks().iter().map(|t| t.prev).collect();
    assert_eq!(links, vec![None, None, Some(2), Some(3), None, Some(4)]);
}

#[test]
fn test_eq9_weights_trade_position_against_size() {
    let cam = CameraModel::vbs();
    let q = Quat::identity();
    // Previous cluster at (200, 200) with s = 10; candidate A at 2 px with the same size, B at
    // the same place with Delta s = 1.5.
    let mu = |w_p: f64, w_s: f64, dp: f64, ds: f64| (w_p * dp + w_s * ds) / (w_p + w_s);
    for (w_p, w_s) in [(1.0, 0.5), (1.0, 2.0), (3.0, 1.0), (0.2, 1.0)] {
        let (mu_a, mu_b) = (mu(w_p, w_s, 2.0, 0.0), mu(w_p, w_s, 0.0, 1.5));
        assert!((similarity(2.0, 0.0, w_p, w_s, 8.0, 5.0) - mu_a).abs() < 1e-12);
        assert!((similarity(0.0, 1.5, w_p, w_s, 8.0, 5.0) - mu_b).abs() < 1e-12);
        let want = if mu_a < mu_b { 0 } else { 1 };
        let mut tr = Tracker::new(TrackConfig { w_p, w_s, ..TrackConfig::paper() }, 8, 8).unwrap();
        tr.update(&track_frame(&[cluster(200.0, 200.0, 10.0)], &[None], &q, 0.0, &cam));
        let cur = [cluster(202.0, 200.0, 10.0), cluster(200.0, 200.0, 11.5)];
        tr.update(&track_frame(&cur, &[None, None], &q, 30.0, &cam));
        let linked: Vec<usize> = (0..2).filter(|&j| tr.tracks()[j].prev == Some(0)).collect();
        assert_eq!(linked, vec![want], "w_p {w_p}, w_s {w_s}: mu_A {mu_a}, mu_B {mu_b}");
    }
}

#[test]
fn test_eq10_velocity_weights_the_history_by_n_and_restarts_with_a_new_track() {
    let cam = CameraModel::vbs();
    let q = Quat::identity();
    let mut tr = Tracker::new(TrackConfig::paper(), 8, 8).unwrap();
    // (x, y, t) and the expected (N, v) after each frame, by hand from eq. 10:
    // v1 = 3/1; v2 = (1 * 3 + 0) / 2; v3 = (2 * 1.5 + 6/2) / 3; v4 = (3 * (2, 0) + (0, 1.2/0.4)) / 4.
    let steps: [(f64, f64, f64, u32, [f64; 2]); 5] = [
        (300.0, 300.0, 0.0, 0, [0.0, 0.0]),
        (303.0, 300.0, 1.0, 1, [3.0, 0.0]),
        (303.0, 300.0, 2.0, 2, [1.5, 0.0]),
        (309.0, 300.0, 4.0, 3, [2.0, 0.0]),
        (309.0, 301.2, 4.4, 4, [1.5, 0.75]),
    ];
    let mut id = 0;
    for (k, &(x, y, t, n, v)) in steps.iter().enumerate() {
        tr.update(&track_frame(&[cluster(x, y, 5.0)], &[None], &q, t, &cam));
        let tk: ClusterTrack = tr.tracks()[0];
        assert_eq!(tk.n_linked, n, "frame {k}");
        assert!((tk.velocity_px_s[0] - v[0]).abs() < 1e-12 && (tk.velocity_px_s[1] - v[1]).abs() < 1e-12, "frame {k}: {:?}", tk.velocity_px_s);
        if k == 0 {
            id = tk.track_id;
        }
        assert_eq!(tk.track_id, id);
    }
    // A jump beyond the gate breaks the track: N starts again from 0 and eq. 10 from the new link.
    tr.update(&track_frame(&[cluster(330.0, 301.2, 5.0)], &[None], &q, 5.0, &cam));
    let tk = tr.tracks()[0];
    assert_eq!((tk.n_linked, tk.prev, tk.velocity_px_s), (0, None, [0.0, 0.0]));
    assert_ne!(tk.track_id, id);
    tr.update(&track_frame(&[cluster(331.0, 301.2, 5.0)], &[None], &q, 7.0, &cam));
    let tk = tr.tracks()[0];
    assert_eq!(tk.n_linked, 1);
    assert!((tk.velocity_px_s[0] - 0.5).abs() < 1e-12 && tk.velocity_px_s[1].abs() < 1e-12);
}

#[test]
fn test_hotspot_rule_needs_n_above_n_min_and_speed_below_v_min() {
    let cam = CameraModel::vbs();
    let q = Quat::identity();
    let cfg = TrackConfig { n_min: 3, v_min_px_s: 0.001, ..TrackConfig::paper() };
    let mut tr = Tracker::new(cfg, 8, 8).unwrap();
    let dt = 30.0;
    // Static; 0.027 px a frame (0.0009 px/s < v_min); 0.033 px a frame (0.0011 px/s > v_min).
    let per_frame = [0.0, 0.027, 0.033];
    for k in 0..8u32 {
        let c: Vec<Cluster> = per_frame.iter().enumerate().map(|(i, d)| cluster(100.0 + 200.0 * i as f64 + d * k as f64, 300.0, 5.0)).collect();
        tr.update(&track_frame(&c, &[None; 3], &q, dt * k as f64, &cam));
        let t = tr.tracks();
        for (i, d) in per_frame.iter().enumerate() {
            assert_eq!(t[i].n_linked, k);
            let speed = d / dt;
            let want = k > 3 && speed < 0.001;
            assert_eq!(t[i].hot, want, "frame {k}, cluster {i}: N = {k}, |v| = {speed} px/s");
        }
    }
}

// ---- 2.3: eq. 11-13 through the tracker ----------------------------------------------------

#[test]
fn test_eq11_to_eq13_target_from_raw_displacements_of_all_linked_clusters() {
    let cam = CameraModel::vbs();
    // The camera turns about its own y axis by ~3 px between the frames.
    let turn = rodrigues(&Vec3::y(), 3.0 / cam.fx);
    let q0 = quat(&Vec3::new(0.1, 0.8, -0.3), 0.9);
    let q1 = quat(&Vec3::y(), 3.0 / cam.fx) * q0;
    let dirs = [Vec3::new(0.05, 0.02, 1.0), Vec3::new(-0.07, 0.04, 1.0), Vec3::new(0.01, -0.09, 1.0), Vec3::new(-0.03, -0.05, 1.0), Vec3::new(0.09, 0.06, 1.0)];
    let uncatalogued = Vec3::new(-0.1, 0.0, 1.0);
    // Without hot spots the slow target (target pointing) deviates most from the average; three
    // static hot spots pull the average of eq. 12 (taken over all linked clusters) below the
    // midpoint of the two candidates, and eq. 13 then picks the object moving with the stars.
    for (n_hot, want) in [(0usize, 6usize), (3, 5)] {
        let mut prev = Vec::new();
        let mut cur = Vec::new();
        let mut jitter = 0.01;
        for d in dirs.iter().chain([&uncatalogued]) {
            let p0 = h_ref(&cam, &d.normalize());
            let p1 = h_ref(&cam, &(turn * d.normalize())) + Vec2::new(jitter, -jitter);
            jitter += 0.01;
            prev.push(cluster(p0.x, p0.y, 4.0));
            cur.push(cluster(p1.x, p1.y, 4.0));
        }
        prev.push(cluster(300.0, 200.0, 6.0));
        cur.push(cluster(300.6, 200.8, 6.0));
        let hot: Vec<[f64; 2]> = (0..n_hot).map(|k| [500.0 + 60.0 * k as f64, 450.0]).collect();
        for h in &hot {
            prev.push(cluster(h[0], h[1], 2.0));
            cur.push(cluster(h[0], h[1], 2.0));
        }
        let n = cur.len();
        let star: Vec<Option<u32>> = (0..n).map(|k| if k < 5 { Some(k as u32) } else { None }).collect();
        let star_mag: Vec<f64> = (0..n).map(|k| if k < 5 { 5.0 } else { f64::NAN }).collect();

        let mut tr = Tracker::new(TrackConfig::paper(), 16, 16).unwrap();
        tr.set_user_hotspots(&hot);
        tr.update(&track_frame(&prev, &star, &q0, 0.0, &cam));
        tr.update(&track_frame(&cur, &star, &q1, 10.0, &cam));
        let tracks = tr.tracks();
        assert!(tracks.iter().enumerate().all(|(j, t)| t.prev == Some(j as u32)), "all link");
        assert!(tracks[7..].iter().all(|t| t.hot) && !tracks[5].hot && !tracks[6].hot);
        // eq. 11 by hand: the raw displacement |c_i - c_prev(i)|.
        let dp: Vec<f64> = prev.iter().zip(&cur).map(|(a, b)| (b.x - a.x).hypot(b.y - a.y)).collect();
        for j in 0..n {
            assert!((tracks[j].dp_px - dp[j]).abs() < 1e-12, "cluster {j}");
        }
        // eq. 12 over I_linked (stars and hot spots included), eq. 13 over I_cand = {5, 6}.
        let pick = |avg: f64| if (dp[5] - avg).abs() > (dp[6] - avg).abs() { 5 } else { 6 };
        let avg = dp.iter().sum::<f64>() / n as f64;
        assert_eq!(pick(avg), want, "dp {dp:?}, avg {avg}");
        if n_hot > 0 {
            // The test discriminates: an average without the hot spots picks the other one.
            assert_ne!(pick(dp[..7].iter().sum::<f64>() / 7.0), want);
        }
        let mut sel = TargetSelector::new(TargetConfig::paper(), 16).unwrap();
        let choice = sel
            .select(&TargetFrame { clusters: &cur, star: &star, star_mag: &star_mag, tracks, q_cam_from_j2000: &q1, t_j2000_s: 10.0, camera: &cam })
            .expect("a target");
        assert_eq!(choice.cluster, Some(want as u32), "{n_hot} hot spots");
        assert_eq!((choice.x_px, choice.y_px), (cur[want].x, cur[want].y));
    }
}

// ---- 2.4: eq. 16 ---------------------------------------------------------------------------

#[test]
fn test_eq16a_eq16b_blend_with_lambda_on_the_previous_estimate_then_normalise() {
    let prev = quat(&Vec3::new(0.2, -0.1, 1.0), 0.3);
    let new = quat(&Vec3::new(-0.5, 0.7, 0.2), 0.9);
    for lambda in [0.9, 0.7, 0.2] {
        let (p, n) = (xyzw(&prev), xyzw(&new));
        // Same hemisphere here (p . n > 0), so eq. 16a applies as printed.
        assert!(p.iter().zip(&n).map(|(a, b)| a * b).sum::<f64>() > 0.0);
        let q0: Vec<f64> = p.iter().zip(&n).map(|(a, b)| lambda * a + (1.0 - lambda) * b).collect();
        let norm = q0.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(1.0 - norm > 1e-3, "|q0| = {norm}: eq. 16b matters");
        for given in [new, Quat::new_unchecked(-new.into_inner())] {
            let mut f = MountFilter::new(prev, lambda);
            f.update(&given);
            let got = xyzw(f.q_cam_from_body());
            for k in 0..4 {
                assert!((got[k] - q0[k] / norm).abs() < 1e-15, "lambda {lambda}, component {k}: {got:?}");
            }
        }
        // lambda weights the previous estimate: 0.9 stays near it.
        let mut f = MountFilter::new(prev, lambda);
        f.update(&new);
        let (to_prev, to_new) = (f.q_cam_from_body().angle_to(&prev), f.q_cam_from_body().angle_to(&new));
        assert_eq!(to_prev < to_new, lambda > 0.5, "lambda {lambda}");
    }
}

// ---- 2.5: eq. 18-24 ------------------------------------------------------------------------

#[test]
fn test_eq18_observer_velocity_is_annual_plus_orbital_per_switch() {
    let v_orb = Vec3::new(-4200.0, 5100.0, 3300.0);
    for t in [0.0, 3.886e8, -1.2e8, 8.05e8] {
        let annual = annual_ref(t);
        let on = AberrationConfig::default();
        let cases = [
            (on, Some(v_orb), annual + v_orb),
            (on, None, annual),
            (AberrationConfig { annual: false, ..on }, Some(v_orb), v_orb),
            (AberrationConfig { orbital: false, ..on }, Some(v_orb), annual),
            (AberrationConfig { enabled: false, ..on }, Some(v_orb), Vec3::zeros()),
        ];
        for (cfg, vo, want) in cases {
            let got = aberration::observer_velocity_j2000(&cfg, t, vo.as_ref());
            assert!((got - want).norm() < 1e-8, "t {t}, {cfg:?}: {got} vs {want}");
        }
    }
}

#[test]
fn test_eq19_annual_velocity_closed_form() {
    // t_E = 0: Phi0 = 1.75337 rad.
    let v = aberration::annual_velocity_j2000(0.0);
    let b = 23.439096f64.to_radians();
    let want = Vec3::new(-29_782.0 * 1.75337f64.sin(), 29_782.0 * 1.75337f64.cos() * b.cos(), 29_782.0 * 1.75337f64.cos() * b.sin());
    assert!((v - want).norm() < 1e-9, "{v} vs {want}");
    for t in [-6.3e8, 1e5, 3.886e8, 8.05e8, 3.15e9] {
        assert!((aberration::annual_velocity_j2000(t) - annual_ref(t)).norm() < 1e-7 * 29_782.0, "t {t}");
    }
}

#[test]
fn test_eq20_eq21_velocity_along_the_boresight_gives_no_correction() {
    for (k, axis) in [Vec3::new(1.0, 2.0, 3.0), Vec3::new(-0.3, 0.1, 0.5), Vec3::new(0.0, -1.0, 0.2)].iter().enumerate() {
        let angle = 0.7 + k as f64;
        // eq. 20, 21: r_bore^J2000 = R_cam^J2000 (0, 0, 1).
        let bore = rodrigues(axis, angle).transpose() * Vec3::z();
        let q = quat(axis, angle);
        for speed in [3.0e4, -7.5e3] {
            let qa = aberration::correction_quaternion(&q, &(bore * speed));
            assert!(qa.angle() < 1e-15, "v along the boresight: {}", qa.angle());
        }
        // Perpendicular to it: the largest correction, angle |v| / c.
        let perp = bore.cross(&Vec3::new(0.3, -0.2, 0.9)).normalize();
        let qa = aberration::correction_quaternion(&q, &(perp * 3.0e4));
        assert!((qa.angle() / (3.0e4 / C_MPS) - 1.0).abs() < 1e-9);
    }
}

#[test]
fn test_eq22_eq23_correction_vector_is_v_cross_boresight_in_camera_components() {
    let (axis, angle) = (Vec3::new(0.6, -0.2, 0.4), 2.4);
    let dcm = rodrigues(&axis, angle); // R_J2000^cam
    let q = quat(&axis, angle);
    let v = Vec3::new(12_000.0, -25_000.0, 8_000.0);
    let bore = dcm.transpose() * Vec3::z(); // eq. 21
    let r_cor_j2000 = v.cross(&bore); // eq. 22
    let r_cor_cam = dcm * r_cor_j2000; // eq. 23
    // The same in closed form: (R v) x z = (v_cam.y, -v_cam.x, 0).
    let v_cam = dcm * v;
    assert!((r_cor_cam - Vec3::new(v_cam.y, -v_cam.x, 0.0)).norm() < 1e-9);
    let got = xyzw(&aberration::correction_quaternion(&q, &v));
    let want = r_cor_cam / (2.0 * C_MPS);
    for k in 0..3 {
        assert!((got[k] - want[k]).abs() < 1e-17, "component {k}: {} vs {}", got[k], want[k]);
    }
    // The discriminating alternatives: J2000 components (no eq. 23), or bore x v (sign of eq. 22).
    let j2000 = r_cor_j2000 / (2.0 * C_MPS);
    assert!((0..3).map(|k| (got[k] - j2000[k]).abs()).fold(0.0, f64::max) > 1e-5);
    assert!((0..3).map(|k| (got[k] + want[k]).abs()).fold(0.0, f64::max) > 1e-5);
}

#[test]
fn test_eq24_vector_part_over_2c_and_scalar_part_completing_the_unit_norm() {
    // A large speed, so that q_w differs visibly from 1: |q_vec| ~ 0.017, 1 - q_w ~ 1.4e-4.
    let q = quat(&Vec3::new(0.1, 0.2, -0.9), 1.3);
    let dcm = rodrigues(&Vec3::new(0.1, 0.2, -0.9), 1.3);
    let v = Vec3::new(6.0e6, -7.0e6, 4.0e6);
    let r_cor_cam = dcm * v.cross(&(dcm.transpose() * Vec3::z()));
    let qv = r_cor_cam / (2.0 * C_MPS);
    let got = xyzw(&aberration::correction_quaternion(&q, &v));
    assert!(qv.norm() > 0.01);
    for k in 0..3 {
        assert!((got[k] - qv[k]).abs() < 1e-15);
    }
    let qw = (1.0 - qv.x * qv.x - qv.y * qv.y - qv.z * qv.z).sqrt();
    assert!((got[3] - qw).abs() < 1e-15 && 1.0 - qw > 1e-4);
}

#[test]
fn test_aberration_switch_selects_identity_annual_orbital_or_both() {
    let (axis, angle) = (Vec3::new(-0.4, 0.3, 0.2), 1.1);
    let dcm = rodrigues(&axis, angle);
    let q = quat(&axis, angle);
    let t = 3.886e8;
    let v_orb = Vec3::new(-4200.0, 5100.0, 3300.0);
    let eq24 = |v: Vec3| {
        let qv = dcm * v.cross(&(dcm.transpose() * Vec3::z())) / (2.0 * C_MPS);
        [qv.x, qv.y, qv.z, (1.0 - qv.norm_squared()).sqrt()]
    };
    let on = AberrationConfig::default();
    let cases = [
        (AberrationConfig { enabled: false, ..on }, Some(v_orb), [0.0, 0.0, 0.0, 1.0]),
        (on, Some(v_orb), eq24(annual_ref(t) + v_orb)),
        (on, None, eq24(annual_ref(t))),
        (AberrationConfig { annual: false, ..on }, Some(v_orb), eq24(v_orb)),
        (AberrationConfig { orbital: false, ..on }, Some(v_orb), eq24(annual_ref(t))),
    ];
    for (cfg, vo, want) in cases {
        let got = xyzw(&aberration::aberration_quaternion(&cfg, &q, t, vo.as_ref()));
        for k in 0..4 {
            assert!((got[k] - want[k]).abs() < 1e-15, "{cfg:?}: {got:?} vs {want:?}");
        }
    }
}
