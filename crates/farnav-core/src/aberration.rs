//! Aberration correction (paper 2.5, eq. 18-24).
//!
//! OWNER: stages.
//!
//! The correction quaternion `q_aberration` relates the attitude fitted to the *apparent* star
//! field (what the camera sees, shifted by annual and orbital aberration) to the true camera
//! attitude: `q_cam_from_j2000_true = q_aberration * q_cam_from_j2000_apparent`, and conversely
//! catalog stars are predicted in the image with `q_aberration.inverse() * q_cam_from_j2000_true`.
//!
//! Why the paper's eq. 24 quaternion composes this way (Hamilton convention, `q * r` active):
//! to first order a star of geometric direction `u` is seen at `u' = u + v/c - (u.v/c) u`
//! (towards the observer velocity `v`). Near the boresight `b` this is the small rotation of
//! rotation vector `theta_j2000 = b x v / c`, so the camera sees
//! `r_cam = q_true * R(theta_j2000) * u`, and the attitude fitted to catalog directions is
//! `q_apparent = q_true * R(theta_j2000) = R(theta_cam) * q_true` with
//! `theta_cam = z x v_cam / c`. Hence `q_true = R(-theta_cam) * q_apparent`, and
//! `-theta_cam = v_cam x z / c = r_cor_cam / c` with `r_cor` of eq. 22-23. A rotation vector
//! `phi` has the quaternion `(sin(|phi|/2) phi/|phi|, cos(|phi|/2)) ~ (phi / 2, 1)`, which is eq. 24:
//! `q_vec = r_cor_cam / (2c)`, `q_w = sqrt(1 - |q_vec|^2)`. So the paper's sign is the one this
//! composition needs, and it is used as published.
//!
//! What is left after the correction is the differential aberration across the field (a scale
//! and shear of order `|v|/c` times the squared field angle), far below a pixel.

use crate::{Quat, Vec3};
use nalgebra::Quaternion;

/// Speed of light, m/s.
pub const C_MPS: f64 = 299_792_458.0;
/// Mean orbital speed of the Earth used by eq. 19, m/s.
pub const EARTH_MEAN_SPEED_MPS: f64 = 29_782.0;
/// Angle `Phi_0` of eq. 19 at t_E = 0, radians.
pub const PHI0_AT_J2000_RAD: f64 = 1.75337;
/// Rate of `Phi_0` of eq. 19, radians per second.
pub const PHI0_RATE_RAD_S: f64 = 1.99106e-7;
/// Obliquity of the ecliptic `beta` of eq. 19, degrees.
pub const OBLIQUITY_DEG: f64 = 23.439096;

/// Which aberration terms are corrected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AberrationConfig {
    /// Apply any correction at all. Default `true`. When `false`, `q_aberration` is identity.
    pub enabled: bool,
    /// Include the annual term (eq. 19). Default `true`.
    pub annual: bool,
    /// Include the orbital term from the telemetry velocity (eq. 18). Default `true`.
    pub orbital: bool,
}

impl Default for AberrationConfig {
    fn default() -> Self {
        Self { enabled: true, annual: true, orbital: true }
    }
}

/// Earth's velocity about the Sun in J2000 from eq. 19, m/s; `t_j2000_s` is TT seconds since
/// J2000.0 (the paper's t_E).
///
/// `v (-sin Phi0, cos Phi0 cos beta, cos Phi0 sin beta)` with `Phi0 = 1.75337 + 1.99106e-7 t_E`
/// (the Earth's mean heliocentric longitude) and `beta = 23.439096 deg`: a circular orbit in the
/// ecliptic at the mean speed 29.782 km/s (within ~1.7 % of the true speed and ~1 deg of the true
/// direction).
pub fn annual_velocity_j2000(t_j2000_s: f64) -> Vec3 {
    let phi0 = PHI0_AT_J2000_RAD + PHI0_RATE_RAD_S * t_j2000_s;
    let beta = OBLIQUITY_DEG.to_radians();
    let (s, c) = phi0.sin_cos();
    EARTH_MEAN_SPEED_MPS * Vec3::new(-s, c * beta.cos(), c * beta.sin())
}

/// Observer velocity of eq. 18 (m/s, J2000) according to `config`.
///
/// The sum of the annual term (if `annual`) and the orbital velocity (if `orbital` and given);
/// zero when `enabled` is false. A non-finite time drops the annual term and a non-finite orbital
/// velocity the orbital one (the pipeline rejects such inputs before; this keeps the function
/// total).
pub fn observer_velocity_j2000(
    config: &AberrationConfig,
    t_j2000_s: f64,
    v_orbital_j2000: Option<&Vec3>,
) -> Vec3 {
    let mut v = Vec3::zeros();
    if !config.enabled {
        return v;
    }
    if config.annual && t_j2000_s.is_finite() {
        v += annual_velocity_j2000(t_j2000_s);
    }
    if config.orbital {
        if let Some(vo) = v_orbital_j2000 {
            if vo.iter().all(|x| x.is_finite()) {
                v += vo;
            }
        }
    }
    v
}

/// Correction quaternion of eq. 20-24 for the camera attitude `q_cam_from_j2000` and observer
/// velocity `v_j2000_mps`; see the module doc for how it composes.
///
/// Either the true or the apparent attitude may be passed: they differ by ~1e-4 rad, which
/// changes the result at the 1e-8 level. A non-finite velocity, or one not below `2c`, gives the
/// identity.
pub fn correction_quaternion(q_cam_from_j2000: &Quat, v_j2000_mps: &Vec3) -> Quat {
    // eq. 20, 21: boresight in J2000.
    let r_bore_j2000 = q_cam_from_j2000.inverse_transform_vector(&Vec3::z());
    // eq. 22: correction vector in J2000; eq. 23: back to the camera frame.
    let r_cor_j2000 = v_j2000_mps.cross(&r_bore_j2000);
    let r_cor_cam = q_cam_from_j2000.transform_vector(&r_cor_j2000);
    // eq. 24.
    let q_vec = r_cor_cam / (2.0 * C_MPS);
    let s2 = q_vec.norm_squared();
    if !(s2.is_finite() && s2 < 1.0) {
        return Quat::identity();
    }
    let w = (1.0 - s2).sqrt();
    Quat::new_unchecked(Quaternion::new(w, q_vec.x, q_vec.y, q_vec.z))
}

/// The frame's `q_aberration` from the configuration: identity when `config.enabled` is false,
/// else eq. 24 for the velocity of eq. 18.
pub fn aberration_quaternion(
    config: &AberrationConfig,
    q_cam_from_j2000: &Quat,
    t_j2000_s: f64,
    v_orbital_j2000: Option<&Vec3>,
) -> Quat {
    if !config.enabled {
        return Quat::identity();
    }
    correction_quaternion(q_cam_from_j2000, &observer_velocity_j2000(config, t_j2000_s, v_orbital_j2000))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attitude::q_method;

    /// First-order stellar aberration, independent of the module: u' = u + v/c - (u.v/c) u.
    fn aberrate(u: &Vec3, v: &Vec3) -> Vec3 {
        let w = v / C_MPS;
        (u + w - u.dot(&w) * u).normalize()
    }

    fn angle(a: &Vec3, b: &Vec3) -> f64 {
        a.cross(b).norm().atan2(a.dot(b))
    }

    #[test]
    fn test_annual_velocity_has_mean_speed_and_lies_in_the_ecliptic() {
        let beta = 23.439096_f64.to_radians();
        let ecliptic_pole = Vec3::new(0.0, -beta.sin(), beta.cos());
        for k in 0..50 {
            let t = -3e8 + k as f64 * 2.345e7;
            let v = annual_velocity_j2000(t);
            assert!((v.norm() - 29_782.0).abs() < 1e-9);
            assert!(v.dot(&ecliptic_pole).abs() < 1e-9);
        }
        // One revolution in 2 pi / 1.99106e-7 s, about 365.26 days.
        let period = 2.0 * core::f64::consts::PI / 1.99106e-7;
        assert!((period / 86400.0 - 365.26).abs() < 0.05);
        let a = annual_velocity_j2000(1e7);
        assert!((annual_velocity_j2000(1e7 + period) - a).norm() < 1e-6);
    }

    #[test]
    fn test_annual_velocity_agrees_with_erfa_epv00() {
        // (t_j2000_s, Earth barycentric velocity in m/s, BCRS ~ J2000) from pyerfa:
        //   t = farnav.spec.parse_utc(utc); pvh, pvb = erfa.epv00(2451545.0, t / 86400.0)
        //   v = pvb[1] * 149597870700.0 / 86400.0
        let cases: [(&str, f64, [f64; 3]); 4] = [
            (
                "2012-04-25T12:18:54Z",
                388628400.184,
                [16843.62683445207, -22354.87066784357, -9690.346227510889],
            ),
            (
                "2020-03-20T03:50:00Z",
                637948269.184,
                [-649.9364843304588, -27445.942558809573, -11896.43153665022],
            ),
            ("2000-01-01T12:00:00Z", 64.184, [-29784.877457488157, -5030.110403561992, -2180.7987875471176]),
            (
                "2025-07-04T00:00:00Z",
                804859269.184,
                [28668.847761282097, 5560.062585737405, 2410.7130009453717],
            ),
        ];
        for (utc, t, v_erfa) in cases {
            let v_erfa = Vec3::from(v_erfa);
            let v = annual_velocity_j2000(t);
            // Eq. 19 is a circular mean orbit: direction within the eccentricity (~0.017 rad).
            let a = angle(&v, &v_erfa);
            assert!(a < 0.02, "{utc}: direction off by {a} rad");
            assert!((v.norm() / v_erfa.norm() - 1.0).abs() < 0.02, "{utc}");
        }
        // March equinox 2020: the Earth moves towards RA ~270 deg, Dec ~ -23.4 deg (the J2000 frame
        // and the eccentric orbit put erfa's apex at RA 268.64 deg; eq. 19 is within 1 deg of it).
        let v = annual_velocity_j2000(637948269.184);
        let ra = v.y.atan2(v.x).to_degrees().rem_euclid(360.0);
        let dec = (v.z / v.norm()).asin().to_degrees();
        assert!((ra - 268.64).abs() < 1.0 && (dec + 23.43).abs() < 0.5, "ra {ra} dec {dec}");
    }

    #[test]
    fn test_observer_velocity_sums_terms_per_config() {
        let t = 4e8;
        let vo = Vec3::new(7000.0, -1000.0, 500.0);
        let annual = annual_velocity_j2000(t);
        let all = AberrationConfig::default();
        assert_eq!(observer_velocity_j2000(&all, t, Some(&vo)), annual + vo);
        assert_eq!(observer_velocity_j2000(&all, t, None), annual);
        let only_orbital = AberrationConfig { annual: false, ..all };
        assert_eq!(observer_velocity_j2000(&only_orbital, t, Some(&vo)), vo);
        let only_annual = AberrationConfig { orbital: false, ..all };
        assert_eq!(observer_velocity_j2000(&only_annual, t, Some(&vo)), annual);
        let off = AberrationConfig { enabled: false, ..all };
        assert_eq!(observer_velocity_j2000(&off, t, Some(&vo)), Vec3::zeros());
        let bad = Vec3::new(f64::NAN, 0.0, 0.0);
        assert_eq!(observer_velocity_j2000(&all, t, Some(&bad)), annual);
        assert_eq!(observer_velocity_j2000(&all, f64::NAN, Some(&vo)), vo);
    }

    #[test]
    fn test_correction_quaternion_is_eq_24_for_a_simple_geometry() {
        // Camera aligned with J2000, v = 30 km/s along +x: r_cor = v x z = (0, -v, 0).
        let v = Vec3::new(30_000.0, 0.0, 0.0);
        let q = correction_quaternion(&Quat::identity(), &v);
        let c = q.quaternion().coords; // (x, y, z, w)
        let qy = -30_000.0 / (2.0 * C_MPS);
        assert!(c[0].abs() < 1e-20 && c[2].abs() < 1e-20);
        assert!((c[1] - qy).abs() < 1e-18);
        assert!((c[3] - (1.0 - qy * qy).sqrt()).abs() < 1e-15);
        // Velocity along the boresight: no rotation.
        let q = correction_quaternion(&Quat::identity(), &Vec3::new(0.0, 0.0, 30_000.0));
        assert!(q.angle() < 1e-15);
    }

    #[test]
    fn test_correction_removes_first_order_aberration_instead_of_doubling_it() {
        let q_true = Quat::from_euler_angles(0.4, -1.1, 2.5);
        let bore = q_true.inverse_transform_vector(&Vec3::z());
        // 30 km/s perpendicular to the boresight.
        let perp = bore.cross(&Vec3::new(0.3, 0.9, -0.2)).normalize();
        let v = perp * 30_000.0;
        // Catalog directions within 4 deg of the boresight.
        let e1 = perp;
        let e2 = bore.cross(&e1);
        let mut u = Vec::new();
        for i in 0..9 {
            for j in 0..9 {
                let (a, b) =
                    ((i as f64 - 4.0) * 1.0_f64.to_radians(), (j as f64 - 4.0) * 0.7_f64.to_radians());
                u.push((bore + e1 * a + e2 * b).normalize());
            }
        }
        let observed: Vec<Vec3> = u.iter().map(|ui| q_true * aberrate(ui, &v)).collect();
        let q_ab = correction_quaternion(&q_true, &v);

        // Prediction with the documented composition lands on the aberrated stars.
        let q_apparent = q_ab.inverse() * q_true;
        for (ui, obs) in u.iter().zip(&observed) {
            let shift = angle(ui, &aberrate(ui, &v));
            assert!(shift > 0.9e-4, "shift {shift}"); // ~20 arcsec
            let err_corrected = angle(&(q_apparent * ui), obs);
            let err_uncorrected = angle(&(q_true * ui), obs);
            let err_doubled = angle(&(q_ab * q_true * ui), obs);
            assert!(err_corrected < 0.01 * shift, "{err_corrected} vs shift {shift}");
            assert!((err_uncorrected / shift - 1.0).abs() < 0.01);
            assert!((err_doubled / shift - 2.0).abs() < 0.02);
        }

        // And the attitude fitted to the apparent field, corrected, is the true attitude.
        let q_fit = q_method(&observed, &u, None).unwrap();
        let shift = v.norm() / C_MPS;
        assert!((q_fit.angle_to(&q_true) / shift - 1.0).abs() < 0.01);
        let q_corrected = correction_quaternion(&q_fit, &v) * q_fit;
        assert!(q_corrected.angle_to(&q_true) < 0.01 * shift, "{}", q_corrected.angle_to(&q_true));
    }

    #[test]
    fn test_disabled_or_invalid_gives_identity() {
        let q = Quat::from_euler_angles(0.1, 0.2, 0.3);
        let off = AberrationConfig { enabled: false, ..AberrationConfig::default() };
        let vo = Vec3::new(7000.0, 0.0, 0.0);
        assert_eq!(aberration_quaternion(&off, &q, 4e8, Some(&vo)), Quat::identity());
        assert_eq!(correction_quaternion(&q, &Vec3::zeros()), Quat::identity());
        assert_eq!(correction_quaternion(&q, &Vec3::new(f64::NAN, 0.0, 0.0)), Quat::identity());
        assert_eq!(correction_quaternion(&q, &Vec3::new(3.0 * C_MPS, 0.0, 0.0)), Quat::identity());
        // Enabled: annual plus orbital, magnitude |v_perp| / c at most.
        let on = aberration_quaternion(&AberrationConfig::default(), &q, 4e8, Some(&vo));
        let v = observer_velocity_j2000(&AberrationConfig::default(), 4e8, Some(&vo));
        assert!(on.angle() > 0.0 && on.angle() <= v.norm() / C_MPS * (1.0 + 1e-9));
        assert_eq!(on, correction_quaternion(&q, &v));
    }
}
