//! Camera attitude and line of sight (paper 2.4, eq. 14-17).
//!
//! OWNER: stages.
//!
//! The q-method (eq. 14) follows Davenport: with the attitude profile matrix
//! `B = sum w_i r_cam_i r_j2000_i^T`, `S = B + B^T`, `sigma = tr B` and
//! `z = (B23 - B32, B31 - B13, B12 - B21)`, the Davenport matrix
//! `K = [[S - sigma I, z], [z^T, sigma]]` has as eigenvector of its largest eigenvalue the
//! quaternion `(q_vec, q_4)` of Shuster's convention, whose attitude matrix
//! `A = (q4^2 - |q|^2) I + 2 q q^T - 2 q4 [q x]` maps `r_j2000` onto `r_cam`. Shuster's `A(q)` is
//! the Hamilton (active) rotation of the conjugate quaternion, so
//! `q_cam_from_j2000 = (w = q4, v = -q_vec)` in nalgebra's Hamilton convention, where
//! `q_cam_from_j2000 * r_j2000 == r_cam`.
//!
//! The 4x4 eigenproblem is solved with a hand-written cyclic Jacobi iteration (bounded sweeps, no
//! allocation), as flight code would.

use crate::{Quat, Vec3};
use nalgebra::{Matrix3, Matrix4, Quaternion, Vector4};

/// Attitude solver errors.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// Fewer vector pairs than needed (2 non-parallel pairs at least).
    TooFewVectors { got: usize, need: usize },
    /// The vectors do not determine an attitude (all parallel, zero weights, non-finite).
    Degenerate,
    /// The 4x4 eigen solver did not converge within its iteration bound.
    NoConvergence { iterations: usize },
    /// The input slices have different lengths.
    LengthMismatch { r_cam: usize, r_j2000: usize, weights: usize },
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::TooFewVectors { got, need } => write!(f, "{got} vector pairs, need {need}"),
            Error::Degenerate => write!(f, "vector pairs do not determine an attitude"),
            Error::NoConvergence { iterations } => write!(f, "no convergence in {iterations} iterations"),
            Error::LengthMismatch { r_cam, r_j2000, weights } => {
                write!(f, "{r_cam} camera vectors, {r_j2000} J2000 vectors and {weights} weights")
            }
        }
    }
}

/// Most Jacobi sweeps (each sweep visits the 6 off-diagonal pairs); 4x4 needs about 5.
pub const JACOBI_MAX_SWEEPS: usize = 50;
/// Smallest relative gap between the two largest eigenvalues of K, as a fraction of the total
/// weight, below which the attitude is undetermined (two stars closer than ~1 urad, or parallel).
const MIN_RELATIVE_EIGEN_GAP: f64 = 1e-12;

/// Eigen-decomposition of a symmetric 4x4 matrix by cyclic Jacobi rotations.
///
/// Returns `(eigenvalues, eigenvectors)` with eigenvector `k` in column `k`, unsorted; fails with
/// [`Error::NoConvergence`] if the off-diagonal part is not below `1e-15` of the matrix norm
/// within `max_sweeps`, and [`Error::Degenerate`] on non-finite input. Only the upper triangle is
/// assumed symmetric to the lower one; the matrix is symmetrised first.
pub fn symmetric_eigen_4x4(
    m: &Matrix4<f64>,
    max_sweeps: usize,
) -> Result<(Vector4<f64>, Matrix4<f64>), Error> {
    if !m.iter().all(|v| v.is_finite()) {
        return Err(Error::Degenerate);
    }
    let mut a = (m + m.transpose()) * 0.5;
    let mut v = Matrix4::<f64>::identity();
    let scale = a.norm();
    if scale == 0.0 {
        return Ok((Vector4::zeros(), v));
    }
    let tol = 1e-15 * scale;
    for sweep in 0..max_sweeps {
        let mut off = 0.0;
        for p in 0..4 {
            for q in (p + 1)..4 {
                off += a[(p, q)] * a[(p, q)];
            }
        }
        if off.sqrt() <= tol {
            return Ok((a.diagonal(), v));
        }
        for p in 0..4 {
            for q in (p + 1)..4 {
                let apq = a[(p, q)];
                if apq.abs() <= f64::MIN_POSITIVE {
                    continue;
                }
                // Rotation angle phi in the (p, q) plane that zeroes a_pq:
                // cot(2 phi) = (a_qq - a_pp) / (2 a_pq); t = tan(phi), the smaller root.
                let theta = (a[(q, q)] - a[(p, p)]) / (2.0 * apq);
                let t = if theta.is_finite() {
                    theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt())
                } else {
                    0.0
                };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                let mut j = Matrix4::<f64>::identity();
                j[(p, p)] = c;
                j[(q, q)] = c;
                j[(p, q)] = s;
                j[(q, p)] = -s;
                a = j.transpose() * a * j;
                a[(p, q)] = 0.0;
                a[(q, p)] = 0.0;
                v *= j;
            }
        }
        if sweep + 1 == max_sweeps {
            break;
        }
    }
    let mut off = 0.0;
    for p in 0..4 {
        for q in (p + 1)..4 {
            off += a[(p, q)] * a[(p, q)];
        }
    }
    if off.sqrt() <= tol {
        Ok((a.diagonal(), v))
    } else {
        Err(Error::NoConvergence { iterations: max_sweeps })
    }
}

/// Davenport matrix K of the attitude profile matrix `B = sum w r_cam r_j2000^T` (eq. 14).
pub fn davenport_matrix(b: &Matrix3<f64>) -> Matrix4<f64> {
    let s = b + b.transpose();
    let sigma = b.trace();
    let z = Vec3::new(b[(1, 2)] - b[(2, 1)], b[(2, 0)] - b[(0, 2)], b[(0, 1)] - b[(1, 0)]);
    let mut k = Matrix4::<f64>::zeros();
    for r in 0..3 {
        for c in 0..3 {
            k[(r, c)] = s[(r, c)] - if r == c { sigma } else { 0.0 };
        }
        k[(r, 3)] = z[r];
        k[(3, r)] = z[r];
    }
    k[(3, 3)] = sigma;
    k
}

/// Davenport q-method (eq. 14): the rotation `q_cam_from_j2000` minimising
/// `sum w_i |r_cam_i - A r_j2000_i|^2`. `weights = None` means all 1 (as in the paper).
/// Solves the 4x4 symmetric eigenproblem with a bounded Jacobi iteration; no allocation.
///
/// Vectors are normalised first (a zero vector is [`Error::Degenerate`]); weights must be finite
/// and non-negative, and at least two pairs need a positive weight. The result has `w >= 0`.
pub fn q_method(r_cam: &[Vec3], r_j2000: &[Vec3], weights: Option<&[f64]>) -> Result<Quat, Error> {
    let n = r_cam.len();
    let n_w = weights.map_or(n, |w| w.len());
    if r_j2000.len() != n || n_w != n {
        return Err(Error::LengthMismatch { r_cam: n, r_j2000: r_j2000.len(), weights: n_w });
    }
    let mut b = Matrix3::<f64>::zeros();
    let mut total_weight = 0.0;
    let mut n_used = 0;
    for (i, (rc, rj)) in r_cam.iter().zip(r_j2000.iter()).enumerate() {
        let w = match weights {
            Some(ws) => ws.get(i).copied().unwrap_or(f64::NAN),
            None => 1.0,
        };
        if !(w.is_finite() && w >= 0.0) {
            return Err(Error::Degenerate);
        }
        let (nc, nj) = (rc.norm(), rj.norm());
        if !(nc.is_finite() && nj.is_finite() && nc > 0.0 && nj > 0.0) {
            return Err(Error::Degenerate);
        }
        if w == 0.0 {
            continue;
        }
        b += (rc / nc) * (rj / nj).transpose() * w;
        total_weight += w;
        n_used += 1;
    }
    if n_used < 2 {
        return Err(Error::TooFewVectors { got: n_used, need: 2 });
    }
    if !(total_weight.is_finite() && total_weight > 0.0) {
        return Err(Error::Degenerate);
    }
    // Scale B to unit total weight so the eigen tolerances are independent of the weights.
    let k = davenport_matrix(&(b / total_weight));
    let (values, vectors) = symmetric_eigen_4x4(&k, JACOBI_MAX_SWEEPS)?;
    let mut best = 0;
    for i in 1..4 {
        if values[i] > values[best] {
            best = i;
        }
    }
    let mut second = f64::NEG_INFINITY;
    for i in 0..4 {
        if i != best && values[i] > second {
            second = values[i];
        }
    }
    // Parallel vectors leave the rotation about them free: a double largest eigenvalue.
    if !(values[best] - second > MIN_RELATIVE_EIGEN_GAP) {
        return Err(Error::Degenerate);
    }
    let e = vectors.column(best);
    // Shuster's (q_vec, q4) -> Hamilton: conjugate.
    let mut q = Quaternion::new(e[3], -e[0], -e[1], -e[2]);
    if q.w < 0.0 {
        q = -q;
    }
    let norm = q.norm();
    if !(norm.is_finite() && norm > 0.5) {
        return Err(Error::Degenerate);
    }
    Ok(Quat::new_unchecked(q / norm))
}

/// Mount of eq. 15: `q_cam_from_body = q_cam_from_j2000 * q_body_from_j2000^-1`.
pub fn mount_from_attitudes(q_cam_from_j2000: &Quat, q_body_from_j2000: &Quat) -> Quat {
    q_cam_from_j2000 * q_body_from_j2000.inverse()
}

/// Line of sight of eq. 17: unit J2000 direction of a camera-frame direction,
/// `q_cam_from_j2000^-1 * r_cam` normalised (a zero vector stays zero).
pub fn los_j2000(q_cam_from_j2000: &Quat, r_cam: &Vec3) -> Vec3 {
    let v = q_cam_from_j2000.inverse_transform_vector(r_cam);
    let n = v.norm();
    if n > 0.0 {
        v / n
    } else {
        v
    }
}

/// Default weight of the previous mount estimate in eq. 16.
pub const DEFAULT_LAMBDA: f64 = 0.9;

/// The quaternion filter of eq. 16 on the mount `q_cam_from_body`.
///
/// `lambda` is the weight of the previous estimate: `q0 = lambda q_prev + (1 - lambda) q_new`,
/// then normalised. The paper's text calls for a "small" lambda for robustness to noise, which
/// contradicts its own formula (small lambda follows each noisy measurement); here lambda is the
/// weight of the past, and the default 0.9 smooths. The new measurement is first moved to the
/// hemisphere of the previous one (`q` and `-q` are the same rotation).
///
/// Start-up schedule ([`MountFilter::with_startup`], robust mode): with a fixed lambda the
/// estimate leaves the prior only as `lambda^n` (0.05 deg = 180 arcsec needs about 30 updates
/// to get under 10 arcsec at 0.9). With the schedule the weight of the past in the k-th update
/// (k = 0, 1, ...) is `lambda_k = min(lambda, k / (k + 1))`: the first measurement is taken
/// outright, then the estimate is the running mean of the measurements (the least-squares
/// estimate of a constant mount from equal-quality measurements, up to the nlerp's
/// second-order difference from the mean of small rotations), and once `k / (k + 1)` reaches
/// lambda the fading memory of eq. 16. A measurement may carry a weight `w` in (0, 1]
/// ([`MountFilter::update_weighted`]); the schedule is then kept on the accumulated weight `W` of
/// the past, capped at `lambda / (1 - lambda)`: `lambda_k = W / (W + w)`, `W <- min(W + w, cap)`,
/// which with all weights 1 is exactly `min(lambda, k / (k + 1))`, and in steady state gives a
/// measurement the gain `w / (cap + w)` instead of `1 - lambda`.
///
/// A non-finite `lambda` acts as [`DEFAULT_LAMBDA`]; values outside [0, 1] are clamped (1 freezes
/// the estimate without the schedule, and makes the schedule a running mean forever). A
/// non-finite measurement is ignored and not counted.
#[derive(Debug, Clone, PartialEq)]
pub struct MountFilter {
    /// Weight of the previous estimate, in [0, 1). Default 0.9.
    pub lambda: f64,
    q_cam_from_body: Quat,
    n_updates: u64,
    /// Start-up schedule on (see the type's doc).
    startup: bool,
    /// Accumulated measurement weight of the estimate (start-up schedule); 0 for the prior.
    past_weight: f64,
}

impl MountFilter {
    /// Start from the a-priori mount; eq. 16 with a fixed lambda from the first update (the paper).
    pub fn new(q_cam_from_body_prior: Quat, lambda: f64) -> Self {
        Self { lambda, q_cam_from_body: q_cam_from_body_prior, n_updates: 0, startup: false, past_weight: 0.0 }
    }

    /// Start from the a-priori mount with the start-up schedule (see the type's doc): the first
    /// measurement replaces the prior, the next ones are averaged until eq. 16's lambda applies.
    pub fn with_startup(q_cam_from_body_prior: Quat, lambda: f64) -> Self {
        Self { startup: true, ..Self::new(q_cam_from_body_prior, lambda) }
    }

    /// The start-up schedule is on.
    pub fn has_startup(&self) -> bool {
        self.startup
    }

    /// The lambda actually used (see the type's doc).
    pub fn effective_lambda(&self) -> f64 {
        if self.lambda.is_finite() {
            self.lambda.clamp(0.0, 1.0)
        } else {
            DEFAULT_LAMBDA
        }
    }

    /// Cap of the accumulated weight of the past, `lambda / (1 - lambda)` (infinite at 1).
    fn weight_cap(&self) -> f64 {
        let l = self.effective_lambda();
        if l < 1.0 {
            l / (1.0 - l)
        } else {
            f64::INFINITY
        }
    }

    /// The weight of the past the next update of weight `w` will use: `lambda` without the
    /// start-up schedule, `W / (W + w)` with it (`min(lambda, k / (k + 1))` for unit weights).
    pub fn next_lambda(&self, w: f64) -> f64 {
        if !self.startup {
            return self.effective_lambda();
        }
        let w = sanitise_weight(w);
        let past = self.past_weight.min(self.weight_cap());
        past / (past + w)
    }

    /// Blend in a new mount measurement (eq. 16a, 16b) with hemisphere alignment; unit weight.
    pub fn update(&mut self, q_cam_from_body_new: &Quat) {
        self.update_weighted(q_cam_from_body_new, 1.0);
    }

    /// [`MountFilter::update`] with a measurement weight `w` in (0, 1] (clamped; non-finite or
    /// not positive acts as 1). The weight only matters with the start-up schedule.
    pub fn update_weighted(&mut self, q_cam_from_body_new: &Quat, w: f64) {
        let prev = self.q_cam_from_body.into_inner();
        let mut new = q_cam_from_body_new.into_inner();
        if !new.coords.iter().all(|v| v.is_finite()) {
            return;
        }
        if prev.coords.dot(&new.coords) < 0.0 {
            new = -new;
        }
        let w = sanitise_weight(w);
        let lambda = self.next_lambda(w);
        // eq. 16a; after the alignment |q0| >= 1/sqrt(2), so the normalisation of eq. 16b is safe.
        let q0 = prev * lambda + new * (1.0 - lambda);
        let n = q0.norm();
        if n.is_finite() && n > 0.0 {
            self.q_cam_from_body = Quat::new_unchecked(q0 / n);
            self.n_updates += 1;
            self.past_weight = (self.past_weight + w).min(self.weight_cap());
        }
    }

    /// Replace the estimate outright (e.g. after a consensus acquisition). With the start-up
    /// schedule the new estimate counts as one unit-weight measurement, so the next update
    /// averages with it equally. Not counted in [`MountFilter::n_updates`].
    pub fn reset_to(&mut self, q_cam_from_body: &Quat) {
        self.q_cam_from_body = *q_cam_from_body;
        self.past_weight = 1.0f64.min(self.weight_cap());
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

/// A measurement weight in (0, 1]: non-finite or not positive is 1.
fn sanitise_weight(w: f64) -> f64 {
    if w.is_finite() && w > 0.0 {
        w.min(1.0)
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Unit;

    use crate::testutil::Rng;

    trait RngExt {
        fn unit(&mut self) -> Vec3;
        fn rotation(&mut self) -> Quat;
    }
    impl RngExt for Rng {
        fn unit(&mut self) -> Vec3 {
            Vec3::new(self.normal(), self.normal(), self.normal()).normalize()
        }
        fn rotation(&mut self) -> Quat {
            let q = Quaternion::new(self.normal(), self.normal(), self.normal(), self.normal());
            Quat::from_quaternion(q)
        }
    }

    fn angle_between(a: &Quat, b: &Quat) -> f64 {
        a.angle_to(b)
    }

    fn cost(q: &Quat, r_cam: &[Vec3], r_j: &[Vec3]) -> f64 {
        r_cam.iter().zip(r_j).map(|(c, j)| (c - q * j).norm_squared()).sum()
    }

    #[test]
    fn test_jacobi_diagonalises_random_symmetric_matrices() {
        let mut rng = Rng(1);
        for _ in 0..200 {
            let mut m = Matrix4::<f64>::zeros();
            for r in 0..4 {
                for c in r..4 {
                    let x = rng.normal() * 10.0;
                    m[(r, c)] = x;
                    m[(c, r)] = x;
                }
            }
            let (vals, vecs) = symmetric_eigen_4x4(&m, JACOBI_MAX_SWEEPS).unwrap();
            // A V = V diag(lambda) with V orthonormal is a complete certificate.
            let resid = m * vecs - vecs * Matrix4::from_diagonal(&vals);
            assert!(resid.norm() < 1e-12 * m.norm(), "{}", resid.norm());
            assert!((vecs.transpose() * vecs - Matrix4::identity()).norm() < 1e-13);
            assert!((vals.sum() - m.trace()).abs() < 1e-12 * m.norm());
        }
        // Already diagonal and zero.
        let d = Matrix4::from_diagonal(&Vector4::new(1.0, -2.0, 3.0, 0.5));
        let (vals, _) = symmetric_eigen_4x4(&d, 1).unwrap();
        assert_eq!(vals, Vector4::new(1.0, -2.0, 3.0, 0.5));
        assert!(symmetric_eigen_4x4(&Matrix4::zeros(), 1).is_ok());
    }

    #[test]
    fn test_jacobi_reports_no_convergence_when_sweeps_run_out() {
        let mut m = Matrix4::<f64>::from_element(1.0);
        m[(0, 1)] = 3.0;
        m[(1, 0)] = 3.0;
        m[(2, 3)] = -2.0;
        m[(3, 2)] = -2.0;
        assert_eq!(symmetric_eigen_4x4(&m, 0), Err(Error::NoConvergence { iterations: 0 }));
        assert!(symmetric_eigen_4x4(&m, JACOBI_MAX_SWEEPS).is_ok());
        m[(0, 0)] = f64::NAN;
        assert_eq!(symmetric_eigen_4x4(&m, JACOBI_MAX_SWEEPS), Err(Error::Degenerate));
    }

    #[test]
    fn test_q_method_convention_on_a_known_rotation() {
        // q_cam_from_j2000 = +90 deg about z (scipy: Rotation.from_rotvec([0, 0, pi/2])):
        // J2000 x -> camera y, J2000 y -> camera -x.
        let r_j = [Vec3::x(), Vec3::y(), Vec3::z()];
        let r_c = [Vec3::y(), -Vec3::x(), Vec3::z()];
        let q = q_method(&r_c, &r_j, None).unwrap();
        let expected = Quat::from_axis_angle(&Vec3::z_axis(), core::f64::consts::FRAC_PI_2);
        assert!(angle_between(&q, &expected) < 1e-12);
        // xyzw = (0, 0, sin 45, cos 45) with w >= 0.
        let c = q.quaternion().coords;
        assert!((c[2] - core::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12 && c[3] > 0.0);
        assert!((q * Vec3::x() - Vec3::y()).norm() < 1e-12);
    }

    #[test]
    fn test_q_method_recovers_random_rotations_exactly_from_noise_free_vectors() {
        let mut rng = Rng(2);
        for trial in 0..200 {
            let q_true = rng.rotation();
            let n = 2 + trial % 12;
            let r_j: Vec<Vec3> = (0..n).map(|_| rng.unit()).collect();
            let r_c: Vec<Vec3> = r_j.iter().map(|v| q_true * v).collect();
            let q = q_method(&r_c, &r_j, None).unwrap();
            assert!(angle_between(&q, &q_true) < 1e-12, "trial {trial}: {}", angle_between(&q, &q_true));
        }
    }

    #[test]
    fn test_q_method_noisy_solution_beats_the_noise_and_minimises_eq_14() {
        let mut rng = Rng(3);
        let noise = 1e-4; // rad per axis
        let n = 50;
        let mut worst: f64 = 0.0;
        for _ in 0..20 {
            let q_true = rng.rotation();
            let r_j: Vec<Vec3> = (0..n).map(|_| rng.unit()).collect();
            let r_c: Vec<Vec3> = r_j
                .iter()
                .map(|v| {
                    let p = q_true * v + Vec3::new(rng.normal(), rng.normal(), rng.normal()) * noise;
                    p.normalize()
                })
                .collect();
            let q = q_method(&r_c, &r_j, None).unwrap();
            worst = worst.max(angle_between(&q, &q_true));
            // Optimality: no small rotation of the solution lowers the cost of eq. 14.
            let j0 = cost(&q, &r_c, &r_j);
            for _ in 0..20 {
                let axis = Unit::new_normalize(rng.unit());
                let dq = Quat::from_axis_angle(&axis, 1e-5);
                assert!(cost(&(dq * q), &r_c, &r_j) >= j0 - 1e-15);
            }
            assert!(j0 <= cost(&q_true, &r_c, &r_j) + 1e-15);
        }
        assert!(worst < noise, "worst attitude error {worst} rad vs noise {noise}");
    }

    #[test]
    fn test_q_method_weights_change_the_solution_as_expected() {
        let q_true = Quat::from_euler_angles(0.3, -0.2, 1.1);
        let r_j = [Vec3::new(1.0, 0.2, 0.1).normalize(), Vec3::new(-0.3, 1.0, 0.4).normalize(), Vec3::z()];
        let mut r_c: Vec<Vec3> = r_j.iter().map(|v| q_true * v).collect();
        // The third observation is an outlier, 0.01 rad off.
        r_c[2] = (r_c[2] + Vec3::new(0.01, 0.0, 0.0)).normalize();
        let equal = q_method(&r_c, &r_j, None).unwrap();
        let down = q_method(&r_c, &r_j, Some(&[1.0, 1.0, 1e-9])).unwrap();
        let zero = q_method(&r_c, &r_j, Some(&[1.0, 1.0, 0.0])).unwrap();
        assert!(angle_between(&equal, &q_true) > 1e-3);
        assert!(angle_between(&down, &q_true) < 1e-8);
        assert!(angle_between(&zero, &q_true) < 1e-12);
        // Weight 2 is the same as giving the pair twice.
        let w2 = q_method(&r_c, &r_j, Some(&[2.0, 1.0, 1.0])).unwrap();
        let dup =
            q_method(&[r_c[0], r_c[0], r_c[1], r_c[2]], &[r_j[0], r_j[0], r_j[1], r_j[2]], None).unwrap();
        assert!(angle_between(&w2, &dup) < 1e-12);
        assert!(angle_between(&w2, &equal) > 1e-4);
    }

    #[test]
    fn test_q_method_errors() {
        let a = [Vec3::x(), Vec3::y()];
        assert_eq!(q_method(&a[..1], &a[..1], None), Err(Error::TooFewVectors { got: 1, need: 2 }));
        assert_eq!(q_method(&[], &[], None), Err(Error::TooFewVectors { got: 0, need: 2 }));
        assert_eq!(q_method(&a, &a, Some(&[1.0, 0.0])), Err(Error::TooFewVectors { got: 1, need: 2 }));
        // All parallel: rotation about them undetermined.
        let p = [Vec3::x(), Vec3::x() * 2.0, -Vec3::x()];
        assert_eq!(q_method(&p, &p, None), Err(Error::Degenerate));
        assert_eq!(q_method(&[Vec3::x(), Vec3::new(f64::NAN, 0.0, 0.0)], &a, None), Err(Error::Degenerate));
        assert_eq!(q_method(&[Vec3::x(), Vec3::zeros()], &a, None), Err(Error::Degenerate));
        assert_eq!(q_method(&a, &a, Some(&[1.0, -1.0])), Err(Error::Degenerate));
        assert_eq!(q_method(&a, &a, Some(&[1.0, f64::INFINITY])), Err(Error::Degenerate));
        assert_eq!(
            q_method(&a, &a[..1], None),
            Err(Error::LengthMismatch { r_cam: 2, r_j2000: 1, weights: 2 })
        );
        assert_eq!(
            q_method(&a, &a, Some(&[1.0])),
            Err(Error::LengthMismatch { r_cam: 2, r_j2000: 2, weights: 1 })
        );
        assert!(q_method(&a, &a, None).is_ok());
    }

    #[test]
    fn test_mount_and_line_of_sight_compose_eq_15_and_17() {
        let mut rng = Rng(4);
        let q_body_from_j2000 = rng.rotation();
        let q_cam_from_body = rng.rotation();
        let q_cam_from_j2000 = q_cam_from_body * q_body_from_j2000;
        let m = mount_from_attitudes(&q_cam_from_j2000, &q_body_from_j2000);
        assert!(angle_between(&m, &q_cam_from_body) < 1e-12);
        // eq. 17 through the body frame, with matrices.
        let r_cam = Vec3::new(0.05, -0.02, 1.0);
        let via_body = q_body_from_j2000.to_rotation_matrix().transpose()
            * (q_cam_from_body.to_rotation_matrix().transpose() * r_cam.normalize());
        let los = los_j2000(&q_cam_from_j2000, &r_cam);
        assert!((los - via_body).norm() < 1e-12);
        assert!((los.norm() - 1.0).abs() < 1e-15);
        assert!((q_cam_from_j2000 * los - r_cam.normalize()).norm() < 1e-12);
        assert_eq!(los_j2000(&q_cam_from_j2000, &Vec3::zeros()), Vec3::zeros());
    }

    #[test]
    fn test_mount_filter_converges_geometrically_at_rate_lambda() {
        let prior = Quat::identity();
        let meas = Quat::from_axis_angle(&Vec3::x_axis(), 0.01);
        let lambda = 0.9;
        let mut f = MountFilter::new(prior, lambda);
        let a0 = angle_between(f.q_cam_from_body(), &meas);
        for n in 1..=60 {
            f.update(&meas);
            let a = angle_between(f.q_cam_from_body(), &meas);
            let expected = a0 * lambda.powi(n);
            assert!((a - expected).abs() < 1e-4 * expected, "n={n}: {a} vs {expected}");
        }
        assert_eq!(f.n_updates(), 60);
        // Large angle: exact nlerp recursion tan(phi_k) = lambda sin(phi) / (lambda cos(phi) + 1 - lambda)
        // for the quaternion half-angle phi.
        let meas = Quat::from_axis_angle(&Vec3::y_axis(), 2.0);
        let mut f = MountFilter::new(prior, 0.7);
        let mut phi = 1.0_f64;
        for _ in 0..10 {
            f.update(&meas);
            phi = (0.7 * phi.sin()).atan2(0.7 * phi.cos() + 0.3);
            assert!((angle_between(f.q_cam_from_body(), &meas) - 2.0 * phi).abs() < 1e-12);
        }
    }

    #[test]
    fn test_mount_filter_hemisphere_alignment() {
        let prior = Quat::from_axis_angle(&Vec3::z_axis(), 0.2);
        let meas = Quat::from_axis_angle(&Vec3::x_axis(), 0.05);
        let flipped = Quat::new_unchecked(-meas.into_inner());
        let mut a = MountFilter::new(prior, 0.5);
        let mut b = MountFilter::new(prior, 0.5);
        a.update(&meas);
        b.update(&flipped);
        assert!((a.q_cam_from_body().into_inner() - b.q_cam_from_body().into_inner()).norm() < 1e-15);
        // Without alignment the blend of q_prev and -q_new would rotate away from both.
        assert!(angle_between(a.q_cam_from_body(), &meas) < angle_between(&prior, &meas));
    }

    #[test]
    fn test_mount_filter_lambda_zero_follows_measurement_and_bad_lambda_is_sanitised() {
        let prior = Quat::identity();
        let meas = Quat::from_euler_angles(0.1, 0.2, -0.3);
        let mut f = MountFilter::new(prior, 0.0);
        f.update(&meas);
        assert!(angle_between(f.q_cam_from_body(), &meas) < 1e-15);
        let mut g = MountFilter::new(prior, f64::NAN);
        assert_eq!(g.effective_lambda(), DEFAULT_LAMBDA);
        g.update(&meas);
        let mut h = MountFilter::new(prior, DEFAULT_LAMBDA);
        h.update(&meas);
        assert_eq!(g.q_cam_from_body(), h.q_cam_from_body());
        let mut frozen = MountFilter::new(prior, 5.0);
        frozen.update(&meas);
        assert_eq!(*frozen.q_cam_from_body(), prior);
        // A non-finite measurement is ignored.
        let bad = Quat::new_unchecked(Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        let before = *h.q_cam_from_body();
        h.update(&bad);
        assert_eq!(*h.q_cam_from_body(), before);
        assert_eq!(h.n_updates(), 1);
        h.reset_to(&meas);
        assert_eq!(*h.q_cam_from_body(), meas);
    }

    /// Rotation about `axis` by `a`, blended with `b` about the same axis by nlerp with weight
    /// `lambda` of the first: the closed form of eq. 16 for coaxial rotations, rad.
    fn coaxial_blend(a: f64, b: f64, lambda: f64) -> f64 {
        2.0 * (lambda * (0.5 * a).sin() + (1.0 - lambda) * (0.5 * b).sin())
            .atan2(lambda * (0.5 * a).cos() + (1.0 - lambda) * (0.5 * b).cos())
    }

    #[test]
    fn test_mount_startup_estimate_is_the_running_mean_of_small_rotations() {
        let mut rng = Rng(11);
        let truth = Quat::from_euler_angles(0.4, -0.1, 2.0);
        let prior = Quat::from_axis_angle(&Vec3::x_axis(), 0.05f64.to_radians()) * truth;
        let mut f = MountFilter::with_startup(prior, 0.9);
        assert!(f.has_startup() && !MountFilter::new(prior, 0.9).has_startup());
        let spread = 1e-4; // rad per axis, about 20 arcsec
        let mut sum = Vec3::zeros();
        for k in 1..=9 {
            let dv = Vec3::new(rng.normal(), rng.normal(), rng.normal()) * spread;
            let meas = Quat::from_scaled_axis(dv) * truth;
            f.update(&meas);
            // The mean of the measurements' rotation vectors about the truth, computed apart.
            sum += (meas * truth.inverse()).scaled_axis();
            let mean = Quat::from_scaled_axis(sum / k as f64) * truth;
            let err = angle_between(f.q_cam_from_body(), &mean);
            assert!(err < 1e-3 * spread, "k={k}: {err} rad from the mean");
        }
        // From the 10th update on, the fading memory of eq. 16.
        assert!((f.next_lambda(1.0) - 0.9).abs() < 1e-15);
        f.update(&truth);
        assert!((f.next_lambda(1.0) - 0.9).abs() < 1e-15);
        assert_eq!(f.n_updates(), 10);
    }

    #[test]
    fn test_mount_startup_schedule_is_min_lambda_k_over_k_plus_one() {
        let mut f = MountFilter::with_startup(Quat::identity(), 0.75);
        let expected = [0.0, 0.5, 2.0 / 3.0, 0.75, 0.75, 0.75];
        for (k, &e) in expected.iter().enumerate() {
            assert!((f.next_lambda(1.0) - e).abs() < 1e-15, "k={k}: {} vs {e}", f.next_lambda(1.0));
            f.update(&Quat::identity());
        }
        // Without the schedule lambda is fixed from the first update.
        let g = MountFilter::new(Quat::identity(), 0.75);
        assert_eq!(g.next_lambda(1.0), 0.75);
    }

    #[test]
    fn test_mount_startup_converges_from_a_prior_within_ten_updates() {
        let mut rng = Rng(12);
        let truth = Quat::from_euler_angles(-0.3, 0.2, 0.9);
        let prior = Quat::from_axis_angle(&Vec3::y_axis(), 0.05f64.to_radians()) * truth;
        let arcsec = 1.0f64.to_radians() / 3600.0;
        // Noise-free: the first measurement removes the prior's 180 arcsec outright.
        let mut f = MountFilter::with_startup(prior, 0.9);
        f.update(&truth);
        assert!(angle_between(f.q_cam_from_body(), &truth) < 1e-12);
        // Noisy, 10 arcsec per axis: within 10 updates the error is at the noise of the mean,
        // where the plain filter still carries 0.9^10 of the prior error (63 arcsec).
        let mut f = MountFilter::with_startup(prior, 0.9);
        let mut plain = MountFilter::new(prior, 0.9);
        for _ in 0..10 {
            let dv = Vec3::new(rng.normal(), rng.normal(), rng.normal()) * 10.0 * arcsec;
            let meas = Quat::from_scaled_axis(dv) * truth;
            f.update(&meas);
            plain.update(&meas);
        }
        let err = angle_between(f.q_cam_from_body(), &truth) / arcsec;
        let err_plain = angle_between(plain.q_cam_from_body(), &truth) / arcsec;
        assert!(err < 15.0, "start-up: {err} arcsec");
        assert!(err_plain > 50.0, "plain: {err_plain} arcsec");
    }

    #[test]
    fn test_mount_startup_weights_and_reset() {
        let axis = Vec3::z_axis();
        let rot = |a: f64| Quat::from_axis_angle(&axis, a);
        // First measurement, any weight: outright. Then lambda = W / (W + w).
        let mut f = MountFilter::with_startup(rot(0.3), 0.9);
        f.update_weighted(&rot(0.01), 0.25);
        assert!(angle_between(f.q_cam_from_body(), &rot(0.01)) < 1e-15);
        f.update_weighted(&rot(0.02), 0.75);
        let expected = coaxial_blend(0.01, 0.02, 0.25);
        assert!((f.q_cam_from_body().angle() - expected).abs() < 1e-14);
        // In steady state (W at the cap 9 for lambda 0.9) a half-weight measurement has the
        // gain 0.5 / 9.5, a unit one 1 - lambda.
        for _ in 0..20 {
            f.update(&rot(0.0));
        }
        assert!((f.next_lambda(0.5) - 9.0 / 9.5).abs() < 1e-15);
        assert!((f.next_lambda(1.0) - 0.9).abs() < 1e-15);
        let a0 = f.q_cam_from_body().angle();
        f.update_weighted(&rot(0.01), 0.5);
        assert!((f.q_cam_from_body().angle() - coaxial_blend(a0, 0.01, 9.0 / 9.5)).abs() < 1e-14);
        // Bad weights act as 1; weights above 1 are clamped.
        assert_eq!(f.next_lambda(f64::NAN), f.next_lambda(1.0));
        assert_eq!(f.next_lambda(-2.0), f.next_lambda(1.0));
        assert_eq!(f.next_lambda(7.0), f.next_lambda(1.0));
        // reset_to replaces the estimate; the next measurement is averaged with it equally.
        let n = f.n_updates();
        f.reset_to(&rot(0.2));
        assert_eq!(*f.q_cam_from_body(), rot(0.2));
        assert_eq!(f.n_updates(), n);
        f.update(&rot(0.1));
        assert!((f.q_cam_from_body().angle() - coaxial_blend(0.2, 0.1, 0.5)).abs() < 1e-14);
        // The paper's filter keeps lambda after a reset.
        let mut g = MountFilter::new(rot(0.3), 0.9);
        g.reset_to(&rot(0.2));
        g.update(&rot(0.1));
        assert!((g.q_cam_from_body().angle() - coaxial_blend(0.2, 0.1, 0.9)).abs() < 1e-14);
        // lambda 0 follows every measurement, with or without the schedule.
        let mut z = MountFilter::with_startup(rot(0.3), 0.0);
        z.update(&rot(0.1));
        z.update(&rot(0.2));
        assert!((z.q_cam_from_body().angle() - 0.2).abs() < 1e-14);
    }
}
