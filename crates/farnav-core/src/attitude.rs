//! Camera attitude and line of sight (paper 2.4, eq. 14-17).
//!
//! OWNER: stages.

use crate::{Quat, Vec3};

/// Attitude solver errors.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// Fewer vector pairs than needed (2 non-parallel pairs at least).
    TooFewVectors { got: usize, need: usize },
    /// The vectors do not determine an attitude (all parallel, zero weights, non-finite).
    Degenerate,
    /// The 4x4 eigen solver did not converge within its iteration bound.
    NoConvergence { iterations: usize },
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::TooFewVectors { got, need } => write!(f, "{got} vector pairs, need {need}"),
            Error::Degenerate => write!(f, "vector pairs do not determine an attitude"),
            Error::NoConvergence { iterations } => write!(f, "no convergence in {iterations} iterations"),
        }
    }
}

/// Davenport q-method (eq. 14): the rotation `q_cam_from_j2000` minimising
/// `sum w_i |r_cam_i - A r_j2000_i|^2`. `weights = None` means all 1 (as in the paper).
/// Solves the 4x4 symmetric eigenproblem with a bounded Jacobi iteration; no allocation.
pub fn q_method(r_cam: &[Vec3], r_j2000: &[Vec3], weights: Option<&[f64]>) -> Result<Quat, Error> {
    todo!()
}

/// Mount of eq. 15: `q_cam_from_body = q_cam_from_j2000 * q_body_from_j2000^-1`.
pub fn mount_from_attitudes(q_cam_from_j2000: &Quat, q_body_from_j2000: &Quat) -> Quat {
    todo!()
}

/// Line of sight of eq. 17: unit J2000 direction of a camera-frame direction.
pub fn los_j2000(q_cam_from_j2000: &Quat, r_cam: &Vec3) -> Vec3 {
    todo!()
}

/// The quaternion filter of eq. 16 on the mount `q_cam_from_body`.
///
/// `lambda` is the weight of the previous estimate: `q0 = lambda q_prev + (1 - lambda) q_new`,
/// then normalised. The paper's text calls for a "small" lambda for robustness to noise, which
/// contradicts its own formula (small lambda follows each noisy measurement); here lambda is the
/// weight of the past, and the default 0.9 smooths. The new measurement is first moved to the
/// hemisphere of the previous one (`q` and `-q` are the same rotation).
#[derive(Debug, Clone, PartialEq)]
pub struct MountFilter {
    /// Weight of the previous estimate, in [0, 1). Default 0.9.
    pub lambda: f64,
    q_cam_from_body: Quat,
    n_updates: u64,
}

impl MountFilter {
    /// Start from the a-priori mount.
    pub fn new(q_cam_from_body_prior: Quat, lambda: f64) -> Self {
        todo!()
    }
    /// Blend in a new mount measurement (eq. 16a, 16b) with hemisphere alignment.
    pub fn update(&mut self, q_cam_from_body_new: &Quat) {
        todo!()
    }
    /// Replace the estimate outright (e.g. after a consensus acquisition).
    pub fn reset_to(&mut self, q_cam_from_body: &Quat) {
        todo!()
    }
    /// Current mount estimate.
    pub fn q_cam_from_body(&self) -> &Quat {
        &self.q_cam_from_body
    }
    /// Number of updates so far.
    pub fn n_updates(&self) -> u64 {
        self.n_updates
    }
}
