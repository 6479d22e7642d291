//! Aberration correction (paper 2.5, eq. 18-24).
//!
//! OWNER: stages.
//!
//! The correction quaternion `q_aberration` relates the attitude fitted to the *apparent* star
//! field (what the camera sees, shifted by annual and orbital aberration) to the true camera
//! attitude: `q_cam_from_j2000_true = q_aberration * q_cam_from_j2000_apparent`, and conversely
//! catalog stars are predicted in the image with `q_aberration.inverse() * q_cam_from_j2000_true`.

use crate::{Quat, Vec3};

/// Speed of light, m/s.
pub const C_MPS: f64 = 299_792_458.0;
/// Mean orbital speed of the Earth used by eq. 19, m/s.
pub const EARTH_MEAN_SPEED_MPS: f64 = 29_782.0;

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
pub fn annual_velocity_j2000(t_j2000_s: f64) -> Vec3 {
    todo!()
}

/// Observer velocity of eq. 18 (m/s, J2000) according to `config`.
pub fn observer_velocity_j2000(config: &AberrationConfig, t_j2000_s: f64, v_orbital_j2000: Option<&Vec3>) -> Vec3 {
    todo!()
}

/// Correction quaternion of eq. 20-24 for the camera attitude `q_cam_from_j2000` and observer
/// velocity `v_j2000_mps`; see the module doc for how it composes.
pub fn correction_quaternion(q_cam_from_j2000: &Quat, v_j2000_mps: &Vec3) -> Quat {
    todo!()
}
