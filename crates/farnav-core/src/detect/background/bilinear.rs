//! B and sigma between the cell centres of the background mesh (paper 2.1, the background at a
//! cluster and at a threshold tile): linear interpolation positions on each axis, extrapolated up
//! to the image edge, and the bilinear lookup. In: a pixel position; out: (B, sigma), raw units.
//! Never allocates, never panics (a non-finite position takes the first cell of its axis).

use crate::detect::Detector;

/// Linear interpolation position on a sorted axis of centres: (i0, i1, t) with
/// `value = v[i0] (1 - t) + v[i1] t`. Beyond the outermost centres (at most half a cell, to the
/// image edge) the end pair is extrapolated linearly, so that a gradient holds up to the border.
pub(in crate::detect) fn axis_position(centres: &[f64], x: f64) -> (usize, usize, f64) {
    let n = centres.len();
    if n <= 1 || !x.is_finite() {
        return (0, 0, 0.0);
    }
    let i = centres.partition_point(|&c| c <= x).saturating_sub(1).min(n - 2);
    let span = centres[i + 1] - centres[i];
    let t = if span > 0.0 { (x - centres[i]) / span } else { 0.0 };
    (i, i + 1, t.clamp(-1.0, 2.0))
}

impl Detector {
    /// (B, sigma) at a pixel position in the last frame, raw units: the global values without a
    /// mesh, else bilinear between the cell centres.
    pub(in crate::detect) fn background_raw_at(&self, x: f64, y: f64) -> (f64, f64) {
        if !self.local {
            return (self.bg, self.sigma);
        }
        self.mesh_bilinear(axis_position(&self.cell_cx, x), axis_position(&self.cell_cy, y))
    }

    /// B of [`Detector::background_raw_at`] alone (the clusters need no sigma).
    pub(in crate::detect) fn background_level_raw_at(&self, x: f64, y: f64) -> f64 {
        if !self.local {
            return self.bg;
        }
        let ((i0, i1, tx), (j0, j1, ty)) = (axis_position(&self.cell_cx, x), axis_position(&self.cell_cy, y));
        let n = self.n_mx;
        let at = |i: usize, j: usize| self.cell_bg.get(j * n + i).copied().unwrap_or(0.0);
        let top = at(i0, j0) * (1.0 - tx) + at(i1, j0) * tx;
        let bottom = at(i0, j1) * (1.0 - tx) + at(i1, j1) * tx;
        top * (1.0 - ty) + bottom * ty
    }

    /// Bilinear (B, sigma) between cell centres at interpolation positions from [`axis_position`].
    #[inline]
    pub(in crate::detect) fn mesh_bilinear(
        &self,
        (i0, i1, tx): (usize, usize, f64),
        (j0, j1, ty): (usize, usize, f64),
    ) -> (f64, f64) {
        let n = self.n_mx;
        let at = |v: &[f64], i: usize, j: usize| v.get(j * n + i).copied().unwrap_or(0.0);
        let bil = |v: &[f64]| {
            let top = at(v, i0, j0) * (1.0 - tx) + at(v, i1, j0) * tx;
            let bottom = at(v, i0, j1) * (1.0 - tx) + at(v, i1, j1) * tx;
            top * (1.0 - ty) + bottom * ty
        };
        (bil(&self.cell_bg), bil(&self.cell_sigma))
    }
}
