//! Velocities (paper 2.2, eq. 10) and the robust motion model: the running mean of a track's
//! image velocity over its N links, the smoothed image and inertial (camera rotation removed)
//! velocities that predict it into the next frame, and the "moves like a star" test against
//! the learned centroid noise. In: a linked pair (previous state, current cluster); out: the
//! track's velocities and flags. Pure arithmetic on the pair: no allocation, no panic.

use super::psf::NOISE_TOL;
use super::{dist, ClusterTrack, State, TrackConfig, Tracker};
use crate::detect::Cluster;

/// Smoothing gain of the motion-model velocities.
const VEL_GAIN: f64 = 0.5;
/// Smoothing gain of the residual and inertial-displacement averages.
const AVG_GAIN: f64 = 0.5;

/// Eq. 10: the number of links and the running average of the image velocity of a track after
/// one more link, displacement `d` in `dt`, pixels per second.
#[inline]
pub(super) fn running_mean(p: &State, d: [f64; 2], dt: f64) -> (u32, [f64; 2]) {
    let nprev = p.n_linked as f64;
    let v = [
        (nprev * p.velocity_px_s[0] + d[0] / dt) / (nprev + 1.0),
        (nprev * p.velocity_px_s[1] + d[1] / dt) / (nprev + 1.0),
    ];
    (p.n_linked.saturating_add(1), v)
}

/// Motion model of a track linked from `p` to the centre `cj`: the residual of the prediction
/// made before this frame (smoothed), then the image and inertial velocities updated with this
/// link (`d`: image displacement, `star_at`: where a star at `p` went), into `s` and `t`.
#[inline]
pub(super) fn update_motion(p: &State, cj: [f64; 2], star_at: [f64; 2], d: [f64; 2], dt: f64, s: &mut State, t: &mut ClusterTrack) {
    if p.has_vel {
        let pi = [p.x + p.v_img[0] * dt, p.y + p.v_img[1] * dt];
        let pn = [star_at[0] + p.v_in[0] * dt, star_at[1] + p.v_in[1] * dt];
        let r = dist(cj, pi).min(dist(cj, pn));
        s.resid = if p.has_resid { (1.0 - AVG_GAIN) * p.resid + AVG_GAIN * r } else { r };
        s.has_resid = true;
    }
    let inst_img = [d[0] / dt, d[1] / dt];
    let inst_in = [(cj[0] - star_at[0]) / dt, (cj[1] - star_at[1]) / dt];
    if p.has_vel {
        for k in 0..2 {
            s.v_img[k] = p.v_img[k] + VEL_GAIN * (inst_img[k] - p.v_img[k]);
            s.v_in[k] = p.v_in[k] + VEL_GAIN * (inst_in[k] - p.v_in[k]);
        }
    } else {
        s.v_img = inst_img;
        s.v_in = inst_in;
    }
    s.has_vel = true;
    t.motion_px_s = s.v_img;
    t.motion_inertial_px_s = s.v_in;
    t.resid_px = if s.has_resid { s.resid } else { 0.0 };
}

impl Tracker {
    /// Moves like a star? The smoothed displacement `dpi` relative to where a star at `p` would
    /// have gone against the tolerance, raised to the learned noise of the cluster's size (or a
    /// few times the stars' median residual `star_resid`), into `s` and `t`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(super) fn moves_like_a_star(&self, j: usize, c: &Cluster, st_j: bool, p: &State, dpi: f64, cfg: &TrackConfig, star_resid: f64, s: &mut State, t: &mut ClusterTrack) {
        s.n_in = p.n_in.saturating_add(1);
        s.inertial_avg = if p.n_in == 0 { dpi } else { (1.0 - AVG_GAIN) * p.inertial_avg + AVG_GAIN * dpi };
        // An identified star is never `inertial_static` (nor a target candidate):
        // its reference noise is not needed.
        let noise = if st_j { None } else { self.noise_ref_ln(c.weighted_size, self.ln_size[j]) };
        t.noise_px = noise.unwrap_or(0.0);
        let noise_tol = match noise {
            Some(r) => NOISE_TOL * r,
            None => 3.0 * star_resid,
        };
        t.inertial_static = !st_j && s.inertial_avg < cfg.inertial_tol_px.max(noise_tol);
    }
}

#[cfg(test)]
mod tests {
    use super::super::sim::*;
    use super::super::{TrackConfig, Tracker};
    use crate::camera::CameraModel;
    use crate::Quat;

    #[test]
    fn test_track_velocity_eq10_is_running_mean() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut tr = Tracker::new(TrackConfig::paper(), 8, 8).unwrap();
        let steps = [(1.0, 0.5, 30.0), (2.0, -1.0, 20.0), (0.5, 0.5, 40.0), (-1.0, 3.0, 30.0), (1.5, 0.0, 25.0)];
        let (mut x, mut y, mut t) = (300.0, 300.0, 0.0);
        let s = [None];
        tr.update(&track_frame(&[psf_cluster(x, y, 5.0)], &s, &q, t, &cam));
        let mut inst = Vec::new();
        for (k, (dx, dy, dt)) in steps.iter().enumerate() {
            x += dx;
            y += dy;
            t += dt;
            inst.push([dx / dt, dy / dt]);
            tr.update(&track_frame(&[psf_cluster(x, y, 5.0)], &s, &q, t, &cam));
            let tk = tr.tracks()[0];
            assert_eq!(tk.n_linked as usize, k + 1);
            // Eq. 10 unrolled: the arithmetic mean of the per-link velocities.
            let mean_x = inst.iter().map(|v| v[0]).sum::<f64>() / inst.len() as f64;
            let mean_y = inst.iter().map(|v| v[1]).sum::<f64>() / inst.len() as f64;
            assert!((tk.velocity_px_s[0] - mean_x).abs() < 1e-12);
            assert!((tk.velocity_px_s[1] - mean_y).abs() < 1e-12);
            assert!((tk.dp_px - dx.hypot(*dy)).abs() < 1e-12);
        }
    }

    #[test]
    fn test_robust_marks_uncatalogued_star_inertially_static() {
        // Orbit-fixed pointing: an unidentified star moves with the star field, the target not.
        let frames = render(&Scene {
            n_frames: 8,
            target: Some(Box::new(|k| Some([380.0 + 1.5 * k as f64, 290.0]))),
            unidentified_frac: 0.3,
            ..Scene::default()
        });
        let cam = CameraModel::vbs();
        let mut tr = Tracker::new(TrackConfig::default(), 512, 64).unwrap();
        let mut n_checked = 0;
        for f in frames.iter() {
            tr.update(&track_frame(&f.clusters, &f.star, &f.q_meas, f.t, &cam));
            let t = tr.tracks();
            let ti = f.target.unwrap();
            if t[ti].n_linked >= 1 {
                assert!(!t[ti].inertial_static);
                assert!(t[ti].dp_inertial_px > 50.0);
            }
            for (j, tj) in t.iter().enumerate() {
                if f.star[j].is_none() && j != ti && tj.n_linked >= 1 && !f.hot.contains(&j) && f.clusters[j].n_pixels > 3 {
                    assert!(tj.inertial_static, "unidentified star {j} at {:?}", (f.clusters[j].x, f.clusters[j].y));
                    n_checked += 1;
                }
            }
        }
        assert!(n_checked > 10, "only {n_checked} unidentified star links checked");
    }
}
