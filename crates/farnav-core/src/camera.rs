//! Camera model h (paper 2.1) of the sequence format: pinhole with pixel-unit radial and
//! tangential distortion, and its iterative inverse.
//!
//! OWNER: stages. Skeleton signatures are the contract other modules use; keep them.
//!
//! Forward model (spec "Camera model"), for a camera-frame direction `(X, Y, Z)` with `Z > 0`:
//! ideal offsets `xu = fx X / Z`, `yu = fy Y / Z` from the principal point, `r2 = xu^2 + yu^2`,
//! `k = 1 + k1 r2 + k2 r2^2 + k3 r2^3`,
//! `xd = xu k + 2 p1 xu yu + p2 (r2 + 2 xu^2)`, `yd = yu k + p1 (r2 + 2 yu^2) + 2 p2 xu yu`,
//! pixel `(cx + xd, cy + yd)`. The inverse solves `d(xu, yu) = (xd, yd)` by Newton's method on
//! the 2x2 Jacobian with a bounded number of iterations.

use crate::{Vec2, Vec3};

/// Camera model errors.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// A parameter is not finite or out of range.
    InvalidParameter { name: &'static str, value: f64 },
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::InvalidParameter { name, value } => write!(f, "invalid {name} = {value}"),
        }
    }
}

/// Most Newton iterations of the inverse distortion; a handful suffice for any realistic lens.
pub const UNPROJECT_MAX_ITERATIONS: usize = 30;
/// Pixels whose inverses run in lockstep in [`CameraModel::unproject_all_with_status`].
pub const UNPROJECT_LANES: usize = 4;
/// Newton stops once the step is below this, pixels.
const UNPROJECT_STEP_TOL_PX: f64 = 1e-10;
/// Modes of [`CameraModel::undistort_lanes_of`]: k1 only, radial only, all terms.
const LANES_K1: u8 = 0;
const LANES_RADIAL: u8 = 1;
const LANES_FULL: u8 = 2;
/// Round-trip accuracy the model must reach over the image to be accepted by [`CameraModel::new`], pixels.
pub const ROUND_TRIP_TOL_PX: f64 = 1e-3;
/// Samples per image edge used to validate the inverse and bound the field of view.
const EDGE_SAMPLES: usize = 16;

/// All ones when `c`, else zero.
#[inline(always)]
fn mask(c: bool) -> u64 {
    (c as u64).wrapping_neg()
}

/// `a` where `m` is all ones, `b` where it is zero.
#[inline(always)]
fn select(m: u64, a: f64, b: f64) -> f64 {
    f64::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
}

/// Intrinsics of the spec's camera model (all distortion coefficients in pixel units).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// Image columns, pixels.
    pub width: u32,
    /// Image rows, pixels.
    pub height: u32,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Focal length along x, pixels (`focal_length_mm / pixel_size_x_mm`).
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Radial coefficients k1, k2, k3 on r^2, r^4, r^6, r in pixels.
    pub radial: [f64; 3],
    /// Tangential coefficients p1, p2, offsets in pixels.
    pub tangential: [f64; 2],
    /// Pixel value of full scale; intensity I = value / saturation, clipped to [0, 1].
    pub saturation: f64,
}

fn check(name: &'static str, value: f64, ok: bool) -> Result<(), Error> {
    if value.is_finite() && ok {
        Ok(())
    } else {
        Err(Error::InvalidParameter { name, value })
    }
}

impl CameraModel {
    /// Build from the spec's camera.toml quantities, validating every field.
    ///
    /// Besides ranges (positive sizes, finite values, `saturation > 0`), the distortion must be
    /// invertible over the image: the iterative inverse must round-trip every sampled point of
    /// the image border and interior to [`ROUND_TRIP_TOL_PX`]; otherwise the offending
    /// coefficient family (`radial` or `tangential`) is reported.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        width: u32,
        height: u32,
        principal_point: [f64; 2],
        focal_length_mm: f64,
        pixel_size_um: [f64; 2],
        radial: [f64; 3],
        tangential: [f64; 2],
        saturation: f64,
    ) -> Result<Self, Error> {
        check("width", width as f64, width > 0)?;
        check("height", height as f64, height > 0)?;
        check("principal_point[0]", principal_point[0], true)?;
        check("principal_point[1]", principal_point[1], true)?;
        check("focal_length_mm", focal_length_mm, focal_length_mm > 0.0)?;
        check("pixel_size_um[0]", pixel_size_um[0], pixel_size_um[0] > 0.0)?;
        check("pixel_size_um[1]", pixel_size_um[1], pixel_size_um[1] > 0.0)?;
        check("radial[0]", radial[0], true)?;
        check("radial[1]", radial[1], true)?;
        check("radial[2]", radial[2], true)?;
        check("tangential[0]", tangential[0], true)?;
        check("tangential[1]", tangential[1], true)?;
        check("saturation", saturation, saturation > 0.0)?;
        let fx = focal_length_mm / (pixel_size_um[0] * 1e-3);
        let fy = focal_length_mm / (pixel_size_um[1] * 1e-3);
        check("focal_length_mm / pixel_size_um[0]", fx, fx > 0.0)?;
        check("focal_length_mm / pixel_size_um[1]", fy, fy > 0.0)?;
        let cam = Self {
            width,
            height,
            cx: principal_point[0],
            cy: principal_point[1],
            fx,
            fy,
            radial,
            tangential,
            saturation,
        };
        if !(cam.max_round_trip_error_px() < ROUND_TRIP_TOL_PX) {
            // Blame the family that is non-zero, radial first as it dominates real lenses; the
            // value reported is that family's first coefficient.
            let (name, value) = if tangential != [0.0, 0.0] && radial == [0.0, 0.0, 0.0] {
                ("tangential", tangential[0])
            } else {
                ("radial", radial[0])
            };
            return Err(Error::InvalidParameter { name, value });
        }
        Ok(cam)
    }

    /// The VBS far range camera of the paper's Tab. 1, 12-bit (saturation 4095).
    pub fn vbs() -> Self {
        let fx = 20.187 / 8.6e-3;
        let fy = 20.187 / 8.3e-3;
        Self {
            width: 752,
            height: 580,
            cx: 396.0,
            cy: 289.0,
            fx,
            fy,
            radial: [2.6e-8, 0.0, 0.0],
            tangential: [0.0, 0.0],
            saturation: 4095.0,
        }
    }

    /// Distorted offsets from the principal point of ideal offsets `(xu, yu)`, pixels.
    #[inline]
    pub fn distort(&self, xu: f64, yu: f64) -> (f64, f64) {
        let [k1, k2, k3] = self.radial;
        let [p1, p2] = self.tangential;
        let r2 = xu * xu + yu * yu;
        let k = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = xu * k + 2.0 * p1 * xu * yu + p2 * (r2 + 2.0 * xu * xu);
        let yd = yu * k + p1 * (r2 + 2.0 * yu * yu) + 2.0 * p2 * xu * yu;
        (xd, yd)
    }

    /// Distorted offsets and the Jacobian `[[dxd/dxu, dxd/dyu], [dyd/dxu, dyd/dyu]]`.
    #[inline]
    fn distort_with_jacobian(&self, xu: f64, yu: f64) -> ((f64, f64), [[f64; 2]; 2]) {
        let [k1, k2, k3] = self.radial;
        let [p1, p2] = self.tangential;
        let r2 = xu * xu + yu * yu;
        let k = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let dk = k1 + r2 * (2.0 * k2 + r2 * 3.0 * k3); // dk / d(r2)
        let xd = xu * k + 2.0 * p1 * xu * yu + p2 * (r2 + 2.0 * xu * xu);
        let yd = yu * k + p1 * (r2 + 2.0 * yu * yu) + 2.0 * p2 * xu * yu;
        let cross = 2.0 * dk * xu * yu + 2.0 * p1 * xu + 2.0 * p2 * yu;
        let j = [
            [k + 2.0 * dk * xu * xu + 2.0 * p1 * yu + 6.0 * p2 * xu, cross],
            [cross, k + 2.0 * dk * yu * yu + 6.0 * p1 * yu + 2.0 * p2 * xu],
        ];
        ((xd, yd), j)
    }

    /// Distorted pixel of a camera-frame direction; `None` when `dir_cam.z <= 0`.
    pub fn project(&self, dir_cam: &Vec3) -> Option<Vec2> {
        let z = dir_cam.z;
        if !(z > 0.0) {
            return None;
        }
        let xu = self.fx * dir_cam.x / z;
        let yu = self.fy * dir_cam.y / z;
        let (xd, yd) = self.distort(xu, yu);
        let p = Vec2::new(self.cx + xd, self.cy + yd);
        if p.x.is_finite() && p.y.is_finite() {
            Some(p)
        } else {
            None
        }
    }

    /// Ideal (undistorted) offsets from the principal point of a distorted pixel, and whether
    /// Newton converged. Bounded by [`UNPROJECT_MAX_ITERATIONS`].
    fn undistort(&self, pixel: &Vec2) -> ((f64, f64), bool) {
        let xd = pixel.x - self.cx;
        let yd = pixel.y - self.cy;
        let (mut xu, mut yu) = (xd, yd);
        if !(xd.is_finite() && yd.is_finite()) {
            return ((f64::NAN, f64::NAN), false);
        }
        for _ in 0..UNPROJECT_MAX_ITERATIONS {
            let ((ex, ey), j) = self.distort_with_jacobian(xu, yu);
            let (rx, ry) = (ex - xd, ey - yd);
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            let (sx, sy) = if det.abs() > 1e-12 && det.is_finite() {
                ((j[1][1] * rx - j[0][1] * ry) / det, (j[0][0] * ry - j[1][0] * rx) / det)
            } else {
                // Singular Jacobian: fall back to a fixed-point step.
                (rx, ry)
            };
            xu -= sx;
            yu -= sy;
            if !(xu.is_finite() && yu.is_finite()) {
                return ((xu, yu), false);
            }
            if sx.abs() < UNPROJECT_STEP_TOL_PX && sy.abs() < UNPROJECT_STEP_TOL_PX {
                return ((xu, yu), true);
            }
        }
        let (ex, ey) = self.distort(xu, yu);
        let ok = (ex - xd).abs() < ROUND_TRIP_TOL_PX * 1e-3 && (ey - yd).abs() < ROUND_TRIP_TOL_PX * 1e-3;
        ((xu, yu), ok)
    }

    /// Unit camera-frame direction of a distorted pixel (iterative inverse, bounded iterations,
    /// round trip < 1e-3 px over the image). A non-finite pixel gives a non-finite vector; use
    /// [`CameraModel::unproject_checked`] to detect that.
    pub fn unproject(&self, pixel: &Vec2) -> Vec3 {
        self.unproject_with_status(pixel).0
    }

    /// Like [`CameraModel::unproject`], but `None` if the pixel is not finite or the inverse did
    /// not converge.
    pub fn unproject_checked(&self, pixel: &Vec2) -> Option<Vec3> {
        match self.unproject_with_status(pixel) {
            (v, true) => Some(v),
            _ => None,
        }
    }

    /// Both answers of one inverse: the direction of [`CameraModel::unproject`] and whether
    /// [`CameraModel::unproject_checked`] accepts it (`unproject_checked(p) == Some(v)` exactly
    /// when the flag is set). For stages that share one unprojection per cluster and frame.
    pub fn unproject_with_status(&self, pixel: &Vec2) -> (Vec3, bool) {
        let ((xu, yu), ok) = self.undistort(pixel);
        let v = Vec3::new(xu / self.fx, yu / self.fy, 1.0);
        let n = v.norm();
        (v / n, ok && n.is_finite())
    }

    /// [`CameraModel::unproject_with_status`] of each pixel, appended to `out` up to its
    /// capacity (never reallocates); returns how many were appended. Bit for bit the same
    /// answers: [`UNPROJECT_LANES`] pixels run Newton in lockstep, each lane frozen once it stops,
    /// so that their independent dependency chains overlap instead of running one after another.
    pub fn unproject_all_with_status(&self, pixels: impl IntoIterator<Item = Vec2>, out: &mut Vec<(Vec3, bool)>) -> usize {
        let room = out.capacity() - out.len();
        let mut it = pixels.into_iter().take(room);
        let mut n = 0;
        // Bounded: `room / UNPROJECT_LANES + 1` chunks at most.
        loop {
            let mut px = [Vec2::zeros(); UNPROJECT_LANES];
            let mut m = 0;
            while m < UNPROJECT_LANES {
                match it.next() {
                    Some(p) => px[m] = p,
                    None => break,
                }
                m += 1;
            }
            if m == 0 {
                return n;
            }
            // Unused lanes repeat the first pixel; their results are dropped.
            for l in m..UNPROJECT_LANES {
                px[l] = px[0];
            }
            let (xu, yu, ok) = self.undistort_lanes(&px);
            for l in 0..m {
                let v = Vec3::new(xu[l] / self.fx, yu[l] / self.fy, 1.0);
                let norm = v.norm();
                out.push((v / norm, ok[l] && norm.is_finite()));
            }
            n += m;
            if m < UNPROJECT_LANES {
                return n;
            }
        }
    }

    /// [`CameraModel::undistort`] of [`UNPROJECT_LANES`] pixels at once, the same operations per
    /// lane: every lane computes each iteration, a stopped lane discards it.
    fn undistort_lanes(&self, px: &[Vec2; UNPROJECT_LANES]) -> ([f64; UNPROJECT_LANES], [f64; UNPROJECT_LANES], [bool; UNPROJECT_LANES]) {
        let [k1, k2, k3] = self.radial;
        let short = if self.tangential != [0.0, 0.0] {
            None
        } else if k2 == 0.0 && k3 == 0.0 && k1 != 0.0 && k1.is_finite() {
            self.undistort_lanes_of::<LANES_K1>(px)
        } else {
            self.undistort_lanes_of::<LANES_RADIAL>(px)
        };
        let nan = ([f64::NAN; UNPROJECT_LANES], [f64::NAN; UNPROJECT_LANES], [false; UNPROJECT_LANES]);
        short.or_else(|| self.undistort_lanes_of::<LANES_FULL>(px)).unwrap_or(nan)
    }

    /// [`CameraModel::undistort_lanes`]. Below [`LANES_FULL`] the tangential terms, all zero, are
    /// left out: each is then a signed zero, which does not change a sum of nonzero terms (and
    /// the zero terms here are only zero when the whole sum is). [`LANES_K1`] (k2, k3 zero, k1
    /// nonzero) also drops the higher radial terms, which are signed zeros too, so that
    /// `k == 1 + r2 k1` and `dk == k1` exactly. Both hold while `r2` (times 3) is finite: a
    /// zero times an infinite term is NaN. Below [`LANES_FULL`], `None` when a running lane
    /// reaches an `r2` where that may fail; never `None` in [`LANES_FULL`].
    #[inline(never)]
    fn undistort_lanes_of<const MODE: u8>(
        &self,
        px: &[Vec2; UNPROJECT_LANES],
    ) -> Option<([f64; UNPROJECT_LANES], [f64; UNPROJECT_LANES], [bool; UNPROJECT_LANES])> {
        const L: usize = UNPROJECT_LANES;
        let mut xd = [0.0; L];
        let mut yd = [0.0; L];
        let mut xu = [0.0; L];
        let mut yu = [0.0; L];
        let mut ok = [false; L];
        let mut done = [false; L];
        for l in 0..L {
            xd[l] = px[l].x - self.cx;
            yd[l] = px[l].y - self.cy;
            if xd[l].is_finite() && yd[l].is_finite() {
                xu[l] = xd[l];
                yu[l] = yd[l];
            } else {
                (xu[l], yu[l], done[l]) = (f64::NAN, f64::NAN, true);
            }
        }
        // Lane state as all-ones / all-zero words and every step one loop over the lanes: the
        // lanes then share vector instructions, and a stopped lane's discarded iteration is a
        // bitwise select instead of a branch.
        let mut done_m: [u64; L] = core::array::from_fn(|l| mask(done[l]));
        let mut ok_m = [0u64; L];
        let (k1, k2, k3) = (self.radial[0], self.radial[1], self.radial[2]);
        let k1x2 = 2.0 * k1;
        let mut wild = 0u64;
        let (mut j00, mut j01, mut j10, mut j11) = ([0.0; L], [0.0; L], [0.0; L], [0.0; L]);
        let (mut ex, mut ey) = ([0.0; L], [0.0; L]);
        for _ in 0..UNPROJECT_MAX_ITERATIONS {
            if done_m.iter().all(|&d| d != 0) {
                break;
            }
            if MODE == LANES_FULL {
                for l in 0..L {
                    let ((x, y), j) = self.distort_with_jacobian(xu[l], yu[l]);
                    (ex[l], ey[l], j00[l], j01[l], j10[l], j11[l]) = (x, y, j[0][0], j[0][1], j[1][0], j[1][1]);
                }
            } else {
                let r2: [f64; L] = core::array::from_fn(|l| xu[l] * xu[l] + yu[l] * yu[l]);
                for l in 0..L {
                    wild |= !done_m[l] & !mask(r2[l] < 1e300);
                }
                let (k, dk2): ([f64; L], [f64; L]) = if MODE == LANES_K1 {
                    (core::array::from_fn(|l| 1.0 + r2[l] * k1), [k1x2; L])
                } else {
                    (
                        core::array::from_fn(|l| 1.0 + r2[l] * (k1 + r2[l] * (k2 + r2[l] * k3))),
                        core::array::from_fn(|l| 2.0 * (k1 + r2[l] * (2.0 * k2 + r2[l] * 3.0 * k3))),
                    )
                };
                for l in 0..L {
                    let t = dk2[l] * xu[l];
                    j00[l] = k[l] + t * xu[l];
                    j01[l] = t * yu[l];
                    j10[l] = j01[l];
                    j11[l] = k[l] + dk2[l] * yu[l] * yu[l];
                    ex[l] = xu[l] * k[l];
                    ey[l] = yu[l] * k[l];
                }
            }
            for l in 0..L {
                let (rx, ry) = (ex[l] - xd[l], ey[l] - yd[l]);
                let det = j00[l] * j11[l] - j01[l] * j10[l];
                let nx = (j11[l] * rx - j01[l] * ry) / det;
                let ny = (j00[l] * ry - j10[l] * rx) / det;
                // Singular Jacobian: fall back to a fixed-point step.
                let newton = mask(det.abs() > 1e-12) & mask(det.is_finite());
                let (sx, sy) = (select(newton, nx, rx), select(newton, ny, ry));
                let (x1, y1) = (xu[l] - sx, yu[l] - sy);
                let stop_bad = !(mask(x1.is_finite()) & mask(y1.is_finite()));
                let stop_ok = mask(sx.abs() < UNPROJECT_STEP_TOL_PX) & mask(sy.abs() < UNPROJECT_STEP_TOL_PX);
                let keep = done_m[l];
                xu[l] = select(keep, xu[l], x1);
                yu[l] = select(keep, yu[l], y1);
                ok_m[l] = (keep & ok_m[l]) | (!keep & !stop_bad & stop_ok);
                done_m[l] = keep | stop_bad | stop_ok;
            }
        }
        let wild = wild != 0;
        for l in 0..L {
            ok[l] = ok_m[l] != 0;
            done[l] = done_m[l] != 0;
        }
        for l in 0..L {
            if !done[l] {
                let (ex, ey) = self.distort(xu[l], yu[l]);
                ok[l] = (ex - xd[l]).abs() < ROUND_TRIP_TOL_PX * 1e-3 && (ey - yd[l]).abs() < ROUND_TRIP_TOL_PX * 1e-3;
            }
        }
        if wild {
            None
        } else {
            Some((xu, yu, ok))
        }
    }

    /// True if `pixel` lies on the image at least `margin_px` inside its outer pixel edges.
    /// The outer edges are at -0.5 and `width - 0.5` (pixel centres at integers).
    pub fn in_image(&self, pixel: &Vec2, margin_px: f64) -> bool {
        let lo = -0.5 + margin_px;
        pixel.x >= lo
            && pixel.y >= lo
            && pixel.x <= self.width as f64 - 0.5 - margin_px
            && pixel.y <= self.height as f64 - 0.5 - margin_px
    }

    /// Points on the outer image border (edges at -0.5 and size - 0.5), `EDGE_SAMPLES` per edge
    /// including the corners, passed to `f`.
    fn for_each_border_point(&self, mut f: impl FnMut(Vec2)) {
        let x0 = -0.5;
        let y0 = -0.5;
        let x1 = self.width as f64 - 0.5;
        let y1 = self.height as f64 - 0.5;
        for i in 0..=EDGE_SAMPLES {
            let t = i as f64 / EDGE_SAMPLES as f64;
            let x = x0 + t * (x1 - x0);
            let y = y0 + t * (y1 - y0);
            f(Vec2::new(x, y0));
            f(Vec2::new(x, y1));
            f(Vec2::new(x0, y));
            f(Vec2::new(x1, y));
        }
    }

    /// Largest round-trip error `|project(unproject(p)) - p|` over the border and a coarse
    /// interior grid, pixels (infinite if any point fails).
    pub fn max_round_trip_error_px(&self) -> f64 {
        let mut worst: f64 = 0.0;
        let mut visit = |p: Vec2| {
            let e = match self.unproject_checked(&p).and_then(|d| self.project(&d)) {
                Some(q) => (q - p).norm(),
                None => f64::INFINITY,
            };
            worst = if e.is_nan() { f64::INFINITY } else { worst.max(e) };
        };
        self.for_each_border_point(&mut visit);
        let (w, h) = (self.width as f64, self.height as f64);
        for i in 0..=EDGE_SAMPLES {
            for j in 0..=EDGE_SAMPLES {
                let x = -0.5 + w * i as f64 / EDGE_SAMPLES as f64;
                let y = -0.5 + h * j as f64 / EDGE_SAMPLES as f64;
                visit(Vec2::new(x, y));
            }
        }
        worst
    }

    /// Half-angle of a cone around the boresight that contains the whole image, radians.
    ///
    /// The largest boresight angle over samples of the outer image border (corners included),
    /// plus one pixel's angle so that the border between samples is covered too.
    pub fn half_diagonal_fov_rad(&self) -> f64 {
        let mut worst: f64 = 0.0;
        self.for_each_border_point(|p| {
            let d = self.unproject(&p);
            let a = d.z.clamp(-1.0, 1.0).acos();
            if a.is_finite() {
                worst = worst.max(a);
            }
        });
        worst + (1.0 / self.fx.min(self.fy)).atan()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vbs_new() -> CameraModel {
        CameraModel::new(752, 580, [396.0, 289.0], 20.187, [8.6, 8.3], [2.6e-8, 0.0, 0.0], [0.0, 0.0], 4095.0)
            .unwrap()
    }

    fn angle(a: &Vec3, b: &Vec3) -> f64 {
        a.cross(b).norm().atan2(a.dot(b))
    }

    #[test]
    fn test_vbs_matches_new_with_table_1_values() {
        assert_eq!(CameraModel::vbs(), vbs_new());
        let c = CameraModel::vbs();
        assert!((c.fx - 2_347.325_581_395).abs() < 1e-6);
        assert!((c.fy - 2_432.168_674_699).abs() < 1e-6);
    }

    #[test]
    fn test_vbs_field_of_view_is_18_2_by_13_6_deg() {
        let c = CameraModel::vbs();
        let (w, h) = (c.width as f64, c.height as f64);
        let fov_x = angle(&c.unproject(&Vec2::new(-0.5, c.cy)), &c.unproject(&Vec2::new(w - 0.5, c.cy)));
        let fov_y = angle(&c.unproject(&Vec2::new(c.cx, -0.5)), &c.unproject(&Vec2::new(c.cx, h - 0.5)));
        // The paper's 18.2 x 13.6 deg is the pinhole field (sensor size over focal length); the
        // pincushion distortion (k1 > 0) pulls the edges in by a few hundredths of a degree.
        let pin_x = 2.0 * (752.0 * 8.6e-3 / 2.0 / 20.187_f64).atan();
        let pin_y = 2.0 * (580.0 * 8.3e-3 / 2.0 / 20.187_f64).atan();
        assert!((pin_x.to_degrees() - 18.2).abs() < 0.05 && (pin_y.to_degrees() - 13.6).abs() < 0.05);
        assert!((fov_x.to_degrees() - 18.2).abs() < 0.1, "fov_x {}", fov_x.to_degrees());
        assert!((fov_y.to_degrees() - 13.6).abs() < 0.1, "fov_y {}", fov_y.to_degrees());
        assert!(fov_x < pin_x && fov_y < pin_y);
        // About 0.024 deg a pixel at the centre.
        let p = angle(&c.unproject(&Vec2::new(c.cx, c.cy)), &c.unproject(&Vec2::new(c.cx + 1.0, c.cy)));
        assert!((p.to_degrees() - 0.0244).abs() < 0.0005);
    }

    #[test]
    fn test_vbs_corner_radial_distortion_is_about_3_px() {
        let c = CameraModel::vbs();
        // Closed form of the spec: ideal corner offset r, distorted r (1 + k1 r^2).
        let corner = Vec2::new(-0.5, -0.5);
        let d = c.unproject(&corner);
        let ideal = Vec2::new(c.cx + c.fx * d.x / d.z, c.cy + c.fy * d.y / d.z);
        let shift = (ideal - corner).norm();
        assert!(shift > 2.5 && shift < 3.5, "corner distortion {shift} px");
        // Distorted radius of the ideal one is r (1 + k1 r^2).
        let r_ideal = (ideal - Vec2::new(c.cx, c.cy)).norm();
        let r_dist = (corner - Vec2::new(c.cx, c.cy)).norm();
        assert!((r_ideal * (1.0 + 2.6e-8 * r_ideal * r_ideal) - r_dist).abs() < 1e-6);
    }

    #[test]
    fn test_project_matches_spec_formula() {
        let c = CameraModel { tangential: [3e-6, -2e-6], ..CameraModel::vbs() };
        let dir = Vec3::new(0.05, -0.03, 1.0).normalize();
        let p = c.project(&dir).unwrap();
        let xu = c.fx * dir.x / dir.z;
        let yu = c.fy * dir.y / dir.z;
        let r2 = xu * xu + yu * yu;
        let k = 1.0 + 2.6e-8 * r2;
        let xd = xu * k + 2.0 * 3e-6 * xu * yu + -2e-6 * (r2 + 2.0 * xu * xu);
        let yd = yu * k + 3e-6 * (r2 + 2.0 * yu * yu) + 2.0 * -2e-6 * xu * yu;
        assert!((p.x - (396.0 + xd)).abs() < 1e-9);
        assert!((p.y - (289.0 + yd)).abs() < 1e-9);
    }

    fn assert_round_trip_on_grid(c: &CameraModel) {
        let mut worst: f64 = 0.0;
        let n = 40;
        for i in 0..=n {
            for j in 0..=n {
                let p = Vec2::new(
                    -0.5 + c.width as f64 * i as f64 / n as f64,
                    -0.5 + c.height as f64 * j as f64 / n as f64,
                );
                let d = c.unproject(&p);
                assert!((d.norm() - 1.0).abs() < 1e-12);
                let q = c.project(&d).unwrap();
                worst = worst.max((q - p).norm());
            }
        }
        assert!(worst < 1e-6, "worst round trip {worst} px");
    }

    #[test]
    fn test_unproject_round_trips_over_whole_image_including_corners() {
        assert_round_trip_on_grid(&CameraModel::vbs());
    }

    #[test]
    fn test_unproject_round_trips_with_tangential_and_higher_radial_terms() {
        let c = CameraModel::new(
            752,
            580,
            [380.0, 300.0],
            20.187,
            [8.6, 8.3],
            [-4e-8, 1e-14, -2e-20],
            [5e-6, -4e-6],
            4095.0,
        )
        .unwrap();
        // The terms are not negligible: several pixels at the corners.
        let d = c.unproject(&Vec2::new(-0.5, -0.5));
        let ideal = Vec2::new(c.cx + c.fx * d.x / d.z, c.cy + c.fy * d.y / d.z);
        assert!((ideal - Vec2::new(-0.5, -0.5)).norm() > 3.0);
        assert_round_trip_on_grid(&c);
    }

    #[test]
    fn test_project_rejects_directions_behind_the_camera() {
        let c = CameraModel::vbs();
        assert!(c.project(&Vec3::new(0.1, 0.0, 0.0)).is_none());
        assert!(c.project(&Vec3::new(0.1, 0.0, -1.0)).is_none());
        assert!(c.project(&Vec3::new(f64::NAN, 0.0, 1.0)).is_none());
        assert!(c.project(&Vec3::new(0.0, 0.0, f64::NAN)).is_none());
        assert_eq!(c.project(&Vec3::new(0.0, 0.0, 2.0)), Some(Vec2::new(396.0, 289.0)));
    }

    #[test]
    fn test_unproject_with_status_agrees_with_unproject_and_checked() {
        let c = CameraModel { tangential: [3e-6, -2e-6], ..CameraModel::vbs() };
        for p in [Vec2::new(-0.5, -0.5), Vec2::new(396.0, 289.0), Vec2::new(751.5, 12.25), Vec2::new(f64::NAN, 3.0)] {
            let (v, ok) = c.unproject_with_status(&p);
            let u = c.unproject(&p);
            assert!(v == u || (v.iter().any(|x| x.is_nan()) && u.iter().any(|x| x.is_nan())));
            assert_eq!(c.unproject_checked(&p), if ok { Some(v) } else { None });
        }
    }

    #[test]
    fn test_unproject_all_is_unproject_with_status_bit_for_bit() {
        let strong = CameraModel::new(752, 580, [380.0, 300.0], 20.187, [8.6, 8.3], [-4e-8, 1e-14, -2e-20], [5e-6, -4e-6], 4095.0)
            .unwrap();
        // Folds over near the corners: some pixels do not converge.
        let folded = CameraModel { radial: [-5e-6, 0.0, 0.0], ..CameraModel::vbs() };
        let mut pixels = vec![Vec2::new(f64::NAN, 3.0), Vec2::new(396.0, 289.0), Vec2::new(f64::INFINITY, 1.0), Vec2::new(-0.5, 579.5)];
        // Offsets whose r^2 overflows (or nearly): the k1-only terms are not exact there.
        pixels.extend([Vec2::new(1e160, 3.0), Vec2::new(3.0, -1e155), Vec2::new(1e150, 1e150), Vec2::new(-1e100, 7.0)]);
        // On the principal axes (zero offsets) and near them.
        for v in [-0.5, 12.25, 288.0, 289.0, 289.0 + 1e-12, 380.0, 396.0, 396.0 - 1e-13, 579.5] {
            pixels.extend([Vec2::new(396.0, v), Vec2::new(380.0, v), Vec2::new(v, 289.0), Vec2::new(v, 300.0)]);
        }
        let mut s: u64 = 0x9e37_79b9_7f4a_7c15;
        for _ in 0..997 {
            s = s.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            let (a, b) = ((s >> 11) as f64 / (1u64 << 53) as f64, (s & 0xffff_ffff) as f64 / 4_294_967_296.0);
            pixels.push(Vec2::new(-40.0 + 832.0 * a, -40.0 + 660.0 * b));
        }
        let radial_only = CameraModel { radial: [-4e-8, 1e-14, -2e-20], tangential: [-0.0, 0.0], ..strong.clone() };
        let mut n_failed = 0;
        for c in [CameraModel::vbs(), strong, radial_only, folded] {
            for n in [0, 1, 3, 4, 5, pixels.len()] {
                let mut out = Vec::with_capacity(n);
                assert_eq!(c.unproject_all_with_status(pixels[..n].iter().copied(), &mut out), n);
                for (p, (v, ok)) in pixels.iter().zip(&out) {
                    let (u, ok1) = c.unproject_with_status(p);
                    assert_eq!(*ok, ok1, "{p:?}");
                    n_failed += usize::from(!ok1 && p.iter().all(|x| x.is_finite()));
                    for k in 0..3 {
                        assert!(v[k].to_bits() == u[k].to_bits() || (v[k].is_nan() && u[k].is_nan()), "{p:?}");
                    }
                }
            }
        }
        assert!(n_failed > 0, "the folded camera has pixels the inverse cannot reach");
        // Capped by the capacity, appended after what is there.
        let mut out = Vec::with_capacity(6);
        out.push((Vec3::zeros(), false));
        assert_eq!(CameraModel::vbs().unproject_all_with_status(pixels.iter().copied(), &mut out), 5);
        assert_eq!((out.len(), out.capacity()), (6, 6));
    }

    #[test]
    fn test_unproject_checked_rejects_non_finite_pixels() {
        let c = CameraModel::vbs();
        assert!(c.unproject_checked(&Vec2::new(f64::NAN, 3.0)).is_none());
        assert!(c.unproject_checked(&Vec2::new(f64::INFINITY, 3.0)).is_none());
        assert!(c.unproject_checked(&Vec2::new(10.0, 3.0)).is_some());
    }

    #[test]
    fn test_invalid_parameters_are_rejected_by_name() {
        let ok = |w, h, pp: [f64; 2], f, ps: [f64; 2], rad: [f64; 3], tan: [f64; 2], sat| {
            CameraModel::new(w, h, pp, f, ps, rad, tan, sat)
        };
        let base = ([396.0, 289.0], 20.187, [8.6, 8.3], [2.6e-8, 0.0, 0.0], [0.0, 0.0], 4095.0);
        let name_of = |r: Result<CameraModel, Error>| match r {
            Err(Error::InvalidParameter { name, .. }) => name,
            Ok(_) => "ok",
        };
        assert_eq!(name_of(ok(0, 580, base.0, base.1, base.2, base.3, base.4, base.5)), "width");
        assert_eq!(name_of(ok(752, 0, base.0, base.1, base.2, base.3, base.4, base.5)), "height");
        assert_eq!(
            name_of(ok(752, 580, [f64::NAN, 1.0], base.1, base.2, base.3, base.4, base.5)),
            "principal_point[0]"
        );
        assert_eq!(name_of(ok(752, 580, base.0, 0.0, base.2, base.3, base.4, base.5)), "focal_length_mm");
        assert_eq!(name_of(ok(752, 580, base.0, -1.0, base.2, base.3, base.4, base.5)), "focal_length_mm");
        assert_eq!(
            name_of(ok(752, 580, base.0, base.1, [0.0, 8.3], base.3, base.4, base.5)),
            "pixel_size_um[0]"
        );
        assert_eq!(
            name_of(ok(752, 580, base.0, base.1, [8.6, f64::INFINITY], base.3, base.4, base.5)),
            "pixel_size_um[1]"
        );
        assert_eq!(
            name_of(ok(752, 580, base.0, base.1, base.2, [f64::NAN, 0.0, 0.0], base.4, base.5)),
            "radial[0]"
        );
        assert_eq!(
            name_of(ok(752, 580, base.0, base.1, base.2, base.3, [0.0, f64::NAN], base.5)),
            "tangential[1]"
        );
        assert_eq!(name_of(ok(752, 580, base.0, base.1, base.2, base.3, base.4, 0.0)), "saturation");
        // Distortion so strong the image folds over: the inverse cannot reach the corners.
        assert_eq!(
            name_of(ok(752, 580, base.0, base.1, base.2, [-5e-6, 0.0, 0.0], base.4, base.5)),
            "radial"
        );
        assert_eq!(name_of(ok(752, 580, base.0, base.1, base.2, base.3, base.4, base.5)), "ok");
    }

    #[test]
    fn test_in_image_uses_outer_pixel_edges_and_margin() {
        let c = CameraModel::vbs();
        assert!(c.in_image(&Vec2::new(-0.5, -0.5), 0.0));
        assert!(c.in_image(&Vec2::new(751.5, 579.5), 0.0));
        assert!(!c.in_image(&Vec2::new(751.6, 100.0), 0.0));
        assert!(!c.in_image(&Vec2::new(100.0, -0.6), 0.0));
        assert!(!c.in_image(&Vec2::new(2.0, 100.0), 3.0));
        assert!(c.in_image(&Vec2::new(2.5, 100.0), 3.0));
        assert!(!c.in_image(&Vec2::new(f64::NAN, 100.0), 0.0));
    }

    #[test]
    fn test_half_diagonal_fov_bounds_every_corner() {
        for c in [
            CameraModel::vbs(),
            CameraModel { cx: 100.0, cy: 500.0, tangential: [4e-6, 3e-6], ..CameraModel::vbs() },
        ] {
            let half = c.half_diagonal_fov_rad();
            let (w, h) = (c.width as f64, c.height as f64);
            let mut worst: f64 = 0.0;
            for p in [(-0.5, -0.5), (w - 0.5, -0.5), (-0.5, h - 0.5), (w - 0.5, h - 0.5)] {
                let a = angle(&c.unproject(&Vec2::new(p.0, p.1)), &Vec3::z());
                worst = worst.max(a);
                assert!(a <= half, "corner {p:?} at {a} beyond {half}");
            }
            // Not wastefully large: within about a pixel of the farthest corner.
            assert!(half - worst < 2.0 / c.fx.min(c.fy));
        }
        // VBS: the farthest corner, its ideal radius solved independently by bisection of
        // r (1 + k1 r^2) = r_d (radial-only distortion keeps the direction).
        let c = CameraModel::vbs();
        let mut expected: f64 = 0.0;
        for (dx, dy) in [(396.5_f64, 289.5_f64), (355.5, 289.5), (396.5, 290.5), (355.5, 290.5)] {
            let rd = dx.hypot(dy);
            let (mut lo, mut hi) = (0.0, rd);
            for _ in 0..200 {
                let mid = 0.5 * (lo + hi);
                if mid * (1.0 + 2.6e-8 * mid * mid) < rd {
                    lo = mid
                } else {
                    hi = mid
                }
            }
            let s = lo / rd;
            expected = expected.max(((s * dx / c.fx).powi(2) + (s * dy / c.fy).powi(2)).sqrt().atan());
        }
        let d = c.half_diagonal_fov_rad();
        let pixel = (1.0 / c.fx.min(c.fy)).atan();
        assert!((d - (expected + pixel)).abs() < 1e-9, "{d} vs {expected}");
    }
}
