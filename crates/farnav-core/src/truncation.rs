//! Truncation-aware centre of a cluster cut by the edge of an ROI window (robust mode).
//!
//! OWNER: identification.
//!
//! On-board ROI products keep windows of a fixed number of rows and set every other pixel to
//! exactly 0, so a large target can lose its bottom rows. The brightness centre of eq. 1 then
//! moves away from the cut by about a pixel (the paper shows the effect and keeps it). This
//! module estimates the centre along the cut axis from the intact side instead.
//!
//! Profiles are sums of `I - B` over the pixels above the cluster's low threshold inside its
//! bounding box. With the row sums `P(y)` and the column sums `Q(x)`, a side counts as cut when
//! the pixels directly beyond the bounding box edge are exact zeros (or beyond the image) and the
//! profile at that edge still holds at least [`MIN_CUT_FRACTION`] of its maximum. For a cut
//! along y only, two cross-section profiles through the centre, each `2 BAND_HALF_PX + 1` pixels
//! wide, measure the object:
//! - `Py(y)`, over the columns nearest the eq. 1 centre x: its half-maximum crossing on the
//!   intact side, `y_half`;
//! - `Qx(x)`, over the rows nearest the peak of `Py`: the half width at half maximum,
//!   `d_x = (x_half_right - x_half_left) / 2`;
//!
//! and the centre is `y_c = y_half + d_x fy / fx` (bottom cut; minus for a top cut). Half-maximum
//! crossings are linear interpolations between samples, the maxima refined by a parabola through
//! three samples. `fy / fx` converts the width to the other axis' pixels (non-square pixels, 8.6
//! x 8.3 um on the VBS, so a round object is 3.6 % taller than wide in pixels). Cross-sections
//! rather than the full sums because the column sums of a cut object are those of what was kept:
//! for a separable Gaussian the same shape, but for a sphere cut near its centre up to 0.2 px
//! wider at half maximum; through the centre, a round object's two cross-sections have the same
//! shape whatever the cut.
//!
//! The cut along x is handled the same way with the axes swapped.
//!
//! Assumption: the object's image is roughly symmetric about its centre, with equal angular
//! half widths along both axes (a sphere, a PSF, a blurred disc). The corrected value aims the
//! report at the object's centre, where the eq. 1 centroid of the truncated cluster aims at the
//! brightness centre of what the window kept. The centre along the intact axis is the eq. 1
//! centroid, which a cut along the other axis does not bias for a symmetric object.
//!
//! Any doubt falls back to the eq. 1 centroid ([`Fallback`]): both axes cut, both sides of one
//! axis cut, no half-maximum crossing inside the profile, the profile's peak beyond the cut (the
//! maximum sample on the cut row and the parabola through the last three samples peaking more
//! than [`MAX_PEAK_BEYOND_CUT_PX`] beyond it: then the peak height, and with it the half-maximum
//! level, is unknown), a larger cluster than [`MAX_PROFILE_PX`], or a result that moves the
//! centre away from the cut or far from the profile's peak.
//!
//! Two visits of the bounding box (at most `MAX_PROFILE_PX^2` pixels each) and two of the bands,
//! once per frame for the reported target only; fixed-size stack arrays, no allocation.

use crate::detect::{Cluster, ImageView, Pixel};

/// Longest profile, pixels: a bounding box wider or taller than this falls back to eq. 1.
pub const MAX_PROFILE_PX: usize = 64;
/// A side with exact zeros beyond it counts as cut when the profile at that edge holds at least
/// this fraction of the profile's maximum. A Gaussian cut at 5 % of its peak (2.45 sigma) has
/// its centroid moved by only 0.02 sigma, less than the noise of the half-maximum crossings.
pub const MIN_CUT_FRACTION: f64 = 0.05;
/// Half width of the cross-section bands, pixels: the profiles that measure the widths and the
/// intact side sum `2 BAND_HALF_PX + 1` rows or columns through the centre.
pub const BAND_HALF_PX: usize = 1;
/// Largest move of the corrected centre away from the cut side, pixels. A cut only moves the
/// eq. 1 centroid away from the cut, so the correction must go toward it.
pub const MAX_BACKWARD_PX: f64 = 0.5;
/// When the cut axis' profile peaks on the cut row itself, the parabola through the three
/// samples at the cut must put its vertex at most this far beyond the cut row's centre, pixels:
/// the peak then lies inside the kept pixels and its height, hence the half-maximum level, is
/// measured (for a Gaussian of sigma 2.7 px the centre comes out within 0.03 px).
pub const MAX_PEAK_BEYOND_CUT_PX: f64 = 0.5;
/// Largest distance of the corrected centre from the sub-pixel maximum of the cut axis' profile,
/// pixels: for a symmetric object the profile peaks at the centre.
pub const MAX_PEAK_OFFSET_PX: f64 = 1.5;

/// Sides of a bounding box, as bits of [`TruncationFix::cut`].
pub mod sides {
    /// Low x (first column).
    pub const LEFT: u8 = 1 << 0;
    /// High x (last column).
    pub const RIGHT: u8 = 1 << 1;
    /// Low y (first row).
    pub const TOP: u8 = 1 << 2;
    /// High y (last row).
    pub const BOTTOM: u8 = 1 << 3;
}

/// A truncation-corrected centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruncationFix {
    /// Centre x, pixels.
    pub x_px: f64,
    /// Centre y, pixels.
    pub y_px: f64,
    /// The side that was cut ([`sides`]).
    pub cut: u8,
    /// Half width at half maximum along the intact axis, that axis' pixels.
    pub half_width_px: f64,
}

/// Why the eq. 1 centroid was kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fallback {
    /// Invalid input: bounding box outside the image, non-finite threshold, saturation or scale.
    BadInput,
    /// Fewer than 3 rows or columns.
    TooSmall,
    /// More than [`MAX_PROFILE_PX`] rows or columns.
    TooLarge,
    /// No side is cut (or the cut only removes a negligible wing).
    NotCut,
    /// Sides of both axes are cut: no intact axis gives the width.
    BothAxesCut,
    /// Both sides of one axis are cut: no intact side.
    BothSidesCut,
    /// A profile has no half-maximum crossing where one is needed.
    NoHalfMaximum,
    /// The cut axis' profile peaks beyond the cut row or column (see [`MAX_PEAK_BEYOND_CUT_PX`]).
    PeakOnCut,
    /// The estimate contradicts the geometry (see [`MAX_BACKWARD_PX`], [`MAX_PEAK_OFFSET_PX`]).
    Implausible,
}

/// The centre of a cluster cut by an ROI window edge or the image border, from the intact side
/// and the width along the intact axis (see the module doc); `Err` says why the eq. 1 centroid
/// should be kept.
///
/// `threshold` is the cluster's low threshold I1 and `cluster.background` its background B, both
/// intensity [0, 1]; `saturation` converts them to raw values (`I = value / saturation`);
/// `fy_over_fx` is the ratio of the focal lengths in pixels along y and x (`CameraModel::fy /
/// CameraModel::fx`).
pub fn truncation_centre<T: Pixel>(
    image: &ImageView<'_, T>,
    cluster: &Cluster,
    threshold: f64,
    saturation: f64,
    fy_over_fx: f64,
) -> Result<TruncationFix, Fallback> {
    let b = checked_box(image, cluster, threshold, saturation, fy_over_fx)?;
    let sums = BandProfiles { image, thr: b.thr, bg: b.bg, saturation };
    let cut = cut_sides(&sums, &b)?;
    let cross = cross_sections(&sums, cluster, &b, cut, fy_over_fx);
    let (pc, pu) = (&cross.pc[..cross.nc], &cross.pu[..cross.nu]);
    let cut_high = cross.cut_high;
    let d_u = half_width(pu)?;
    let (ic, pc_peak, pc_peak_pos) = cut_axis_peak(pc, cut_high)?;
    let c_half = crossing(pc, ic, 0.5 * pc_peak, !cut_high).ok_or(Fallback::NoHalfMaximum)?;
    let d_c = d_u * cross.scale;
    let centre = if cut_high { c_half + d_c } else { c_half - d_c };
    let toward_cut = if cut_high { centre - cross.raw_c } else { cross.raw_c - centre };
    if !(centre.is_finite() && d_u > 0.0) || toward_cut < -MAX_BACKWARD_PX || (centre - pc_peak_pos).abs() > MAX_PEAK_OFFSET_PX {
        return Err(Fallback::Implausible);
    }
    let cut_y = cut & (sides::TOP | sides::BOTTOM);
    let (x_px, y_px) = if cut_y != 0 { (cluster.x, b.y0 as f64 + centre) } else { (b.x0 as f64 + centre, cluster.y) };
    Ok(TruncationFix { x_px, y_px, cut, half_width_px: d_u })
}

/// A cluster's bounding box (first and last column and row, inclusive) with its size, and its
/// low threshold and background in raw values.
struct Bbox {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
    nx: usize,
    ny: usize,
    thr: f64,
    bg: f64,
}

/// The cluster's box, checked: inside the image, finite inputs, between 3 and
/// [`MAX_PROFILE_PX`] pixels along each axis.
fn checked_box<T: Pixel>(
    image: &ImageView<'_, T>,
    cluster: &Cluster,
    threshold: f64,
    saturation: f64,
    fy_over_fx: f64,
) -> Result<Bbox, Fallback> {
    let (w, h) = (image.width(), image.height());
    let [bx0, by0, bx1, by1] = cluster.bbox.map(|v| v as usize);
    let thr = threshold * saturation;
    let bg = cluster.background * saturation;
    if bx0 > bx1 || by0 > by1 || bx1 >= w || by1 >= h {
        return Err(Fallback::BadInput);
    }
    if !(thr.is_finite() && bg.is_finite() && saturation.is_finite() && saturation > 0.0) {
        return Err(Fallback::BadInput);
    }
    if !(fy_over_fx.is_finite() && fy_over_fx > 0.0) {
        return Err(Fallback::BadInput);
    }
    let (nx, ny) = (bx1 - bx0 + 1, by1 - by0 + 1);
    if nx > MAX_PROFILE_PX || ny > MAX_PROFILE_PX {
        return Err(Fallback::TooLarge);
    }
    if nx < 3 || ny < 3 {
        return Err(Fallback::TooSmall);
    }
    if !(cluster.x.is_finite() && cluster.y.is_finite()) {
        return Err(Fallback::BadInput);
    }
    Ok(Bbox { x0: bx0, y0: by0, x1: bx1, y1: by1, nx, ny, thr, bg })
}

/// The cut side of the box ([`sides`]), from the row and column sums of `I - B` over the pixels
/// above the low threshold: a side is cut when its edge profile is significant and exact zeros
/// (or the image border) lie beyond it. `Err` when no side, sides of both axes or both sides of
/// one axis are cut.
fn cut_sides<T: Pixel>(sums: &BandProfiles<'_, '_, T>, b: &Bbox) -> Result<u8, Fallback> {
    let image = sums.image;
    let (w, h) = (image.width(), image.height());
    let (bx0, by0, bx1, by1, nx, ny, thr) = (b.x0, b.y0, b.x1, b.y1, b.nx, b.ny, b.thr);
    let mut p = [0.0f64; MAX_PROFILE_PX];
    let mut q = [0.0f64; MAX_PROFILE_PX];
    sums.sum((bx0, bx1), (by0, by1), true, &mut p);
    sums.sum((bx0, bx1), (by0, by1), false, &mut q);
    let (p, q) = (&p[..ny], &q[..nx]);
    let p_max = p.iter().copied().fold(0.0, f64::max);
    let q_max = q.iter().copied().fold(0.0, f64::max);
    if !(p_max > 0.0 && q_max > 0.0) {
        return Err(Fallback::NotCut);
    }

    let above = |x: usize, y: usize| image.row(y)[x].to_f32() as f64 > thr;
    // Zeros beyond an edge: at least half of the edge's above-threshold pixels have an exact
    // zero as their neighbour across it (an ROI window edge is a straight line of zeros).
    let zeros_beyond_row = |y_edge: usize, y_out: Option<usize>| -> bool {
        let Some(yo) = y_out.filter(|&v| v < h) else { return true };
        let (mut n, mut z) = (0usize, 0usize);
        for x in bx0..=bx1 {
            if above(x, y_edge) {
                n += 1;
                z += image.row(yo)[x].is_zero() as usize;
            }
        }
        n > 0 && 2 * z >= n
    };
    let zeros_beyond_col = |x_edge: usize, x_out: Option<usize>| -> bool {
        let Some(xo) = x_out.filter(|&v| v < w) else { return true };
        let (mut n, mut z) = (0usize, 0usize);
        for y in by0..=by1 {
            if above(x_edge, y) {
                n += 1;
                z += image.row(y)[xo].is_zero() as usize;
            }
        }
        n > 0 && 2 * z >= n
    };
    let significant = |edge: f64, max: f64| edge >= MIN_CUT_FRACTION * max;
    let mut cut = 0u8;
    if significant(q[0], q_max) && zeros_beyond_col(bx0, bx0.checked_sub(1)) {
        cut |= sides::LEFT;
    }
    if significant(q[nx - 1], q_max) && zeros_beyond_col(bx1, Some(bx1 + 1)) {
        cut |= sides::RIGHT;
    }
    if significant(p[0], p_max) && zeros_beyond_row(by0, by0.checked_sub(1)) {
        cut |= sides::TOP;
    }
    if significant(p[ny - 1], p_max) && zeros_beyond_row(by1, Some(by1 + 1)) {
        cut |= sides::BOTTOM;
    }
    let cut_x = cut & (sides::LEFT | sides::RIGHT);
    let cut_y = cut & (sides::TOP | sides::BOTTOM);
    if cut == 0 {
        return Err(Fallback::NotCut);
    }
    if cut_x != 0 && cut_y != 0 {
        return Err(Fallback::BothAxesCut);
    }
    if cut_x == sides::LEFT | sides::RIGHT || cut_y == sides::TOP | sides::BOTTOM {
        return Err(Fallback::BothSidesCut);
    }
    Ok(cut)
}

/// The two cross-section profiles of a cut cluster, box-relative.
struct CrossSections {
    /// Profile along the cut axis, `nc` samples.
    pc: [f64; MAX_PROFILE_PX],
    /// Profile along the intact axis, `nu` samples.
    pu: [f64; MAX_PROFILE_PX],
    nc: usize,
    nu: usize,
    /// The cut is on the high side (right or bottom).
    cut_high: bool,
    /// The eq. 1 centre along the cut axis, relative to the box.
    raw_c: f64,
    /// Intact-axis pixels to cut-axis pixels (`fy / fx` for a cut along y).
    scale: f64,
}

/// Cross-section profiles through the centre, BAND_HALF_PX either side: along the cut axis over
/// the columns (rows) nearest the eq. 1 centre of the intact axis, along the intact axis over the
/// rows (columns) nearest that profile's peak. For a round object both have the same shape
/// whatever the cut, where the intact axis' full sums would be those of the cut object.
fn cross_sections<T: Pixel>(profiles: &BandProfiles<'_, '_, T>, cluster: &Cluster, b: &Bbox, cut: u8, fy_over_fx: f64) -> CrossSections {
    let (bx0, by0, bx1, by1, nx, ny) = (b.x0, b.y0, b.x1, b.y1, b.nx, b.ny);
    let cut_x = cut & (sides::LEFT | sides::RIGHT);
    let cut_y = cut & (sides::TOP | sides::BOTTOM);
    let band = |c: usize, lo: usize, hi: usize| (c.saturating_sub(BAND_HALF_PX).max(lo), (c + BAND_HALF_PX).min(hi));
    let nearest = |v: f64, lo: usize, hi: usize| (v.round().max(lo as f64).min(hi as f64)) as usize;
    let mut pc = [0.0f64; MAX_PROFILE_PX];
    let mut pu = [0.0f64; MAX_PROFILE_PX];
    let (nc, nu, cut_high, raw_c, scale) = if cut_y != 0 {
        let cols = band(nearest(cluster.x, bx0, bx1), bx0, bx1);
        profiles.sum(cols, (by0, by1), true, &mut pc);
        let rows = band(by0 + argmax(&pc[..ny]), by0, by1);
        profiles.sum((bx0, bx1), rows, false, &mut pu);
        (ny, nx, cut_y == sides::BOTTOM, cluster.y - by0 as f64, fy_over_fx)
    } else {
        let rows = band(nearest(cluster.y, by0, by1), by0, by1);
        profiles.sum((bx0, bx1), rows, false, &mut pc);
        let cols = band(bx0 + argmax(&pc[..nx]), bx0, bx1);
        profiles.sum(cols, (by0, by1), true, &mut pu);
        (nx, ny, cut_x == sides::RIGHT, cluster.x - bx0 as f64, 1.0 / fy_over_fx)
    };
    CrossSections { pc, pu, nc, nu, cut_high, raw_c, scale }
}

/// Half width at half maximum of the intact axis' profile, its pixels.
fn half_width(pu: &[f64]) -> Result<f64, Fallback> {
    let iu = argmax(pu);
    let (pu_peak, _) = refined_peak(pu, iu);
    let half_u = 0.5 * pu_peak;
    let lo = crossing(pu, iu, half_u, false).ok_or(Fallback::NoHalfMaximum)?;
    let hi = crossing(pu, iu, half_u, true).ok_or(Fallback::NoHalfMaximum)?;
    Ok(0.5 * (hi - lo))
}

/// The peak of the cut axis' profile, which must be intact: `(sample index, value, sub-pixel
/// position)`.
fn cut_axis_peak(pc: &[f64], cut_high: bool) -> Result<(usize, f64, f64), Fallback> {
    let ic = argmax(pc);
    let last = pc.len() - 1;
    let edge = if cut_high { last } else { 0 };
    let (pc_peak, pc_peak_pos) = if ic != edge {
        refined_peak(pc, ic)
    } else {
        // The maximum sample is the cut row: the vertex of the parabola through the three
        // samples at the cut, if it lies within the kept pixels.
        let mid = if cut_high { last - 1 } else { 1 };
        let (value, pos) = parabola_vertex(pc, mid).ok_or(Fallback::PeakOnCut)?;
        let beyond = if cut_high { pos - edge as f64 } else { edge as f64 - pos };
        if !(beyond <= MAX_PEAK_BEYOND_CUT_PX && value >= pc[ic]) {
            return Err(Fallback::PeakOnCut);
        }
        (value, pos)
    };
    Ok((ic, pc_peak, pc_peak_pos))
}

/// Sums of `I - B` over the pixels above the threshold of a rectangle of an image, raw units.
struct BandProfiles<'a, 'b, T: Pixel> {
    image: &'b ImageView<'a, T>,
    thr: f64,
    bg: f64,
    saturation: f64,
}

impl<T: Pixel> BandProfiles<'_, '_, T> {
    /// Over columns `xs` and rows `ys` (inclusive, inside the image, at most [`MAX_PROFILE_PX`]
    /// long along the profile), one sum per row (`per_row`) or per column into `out`, indexed
    /// from the rectangle's first row or column.
    fn sum(&self, xs: (usize, usize), ys: (usize, usize), per_row: bool, out: &mut [f64; MAX_PROFILE_PX]) {
        *out = [0.0; MAX_PROFILE_PX];
        for (r, y) in (ys.0..=ys.1).enumerate() {
            let row = &self.image.row(y)[xs.0..=xs.1];
            for (c, v) in row.iter().enumerate() {
                let raw = v.to_f32() as f64;
                if !(raw > self.thr) {
                    continue;
                }
                let val = raw.min(self.saturation) - self.bg;
                if val > 0.0 {
                    if let Some(slot) = out.get_mut(if per_row { r } else { c }) {
                        *slot += val;
                    }
                }
            }
        }
    }
}

/// Index of the largest value (the first of equal ones); 0 for an empty slice.
fn argmax(p: &[f64]) -> usize {
    let mut best = 0;
    for (i, &v) in p.iter().enumerate() {
        if v > p[best] {
            best = i;
        }
    }
    best
}

/// Peak value and position of the parabola through the samples around the maximum sample `i`,
/// the vertex kept within half a sample of it (the sample itself at an end or where the samples
/// are not concave).
fn refined_peak(p: &[f64], i: usize) -> (f64, f64) {
    match parabola_vertex(p, i) {
        Some((_, pos)) => {
            let delta = (pos - i as f64).clamp(-0.5, 0.5);
            let (a, b, c) = (p[i - 1], p[i], p[i + 1]);
            (b - 0.25 * (a - c) * delta, i as f64 + delta)
        }
        None => (p[i], i as f64),
    }
}

/// Vertex (value, position) of the parabola through samples `i - 1, i, i + 1`; `None` at an end
/// or where the samples are not concave.
fn parabola_vertex(p: &[f64], i: usize) -> Option<(f64, f64)> {
    if i == 0 || i + 1 >= p.len() {
        return None;
    }
    let (a, b, c) = (p[i - 1], p[i], p[i + 1]);
    let den = a - 2.0 * b + c;
    if !(den < 0.0) {
        return None;
    }
    let delta = 0.5 * (a - c) / den;
    Some((b - 0.25 * (a - c) * delta, i as f64 + delta))
}

/// Sub-pixel position where the profile first falls below `half` walking from its maximum at
/// `i` (upward in index when `up`), by linear interpolation between the last sample at or above
/// and the first below; `None` when it does not fall below within the profile.
fn crossing(p: &[f64], i: usize, half: f64, up: bool) -> Option<f64> {
    let n = p.len();
    let mut j = i;
    for _ in 0..n {
        let next = if up { j + 1 } else { j.checked_sub(1)? };
        if next >= n {
            return None;
        }
        if p[next] < half {
            let frac = (p[j] - half) / (p[j] - p[next]);
            return Some(if up { j as f64 + frac } else { j as f64 - frac });
        }
        j = next;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// erf with |error| < 1.5e-7 (Abramowitz and Stegun 7.1.26).
    fn erf(x: f64) -> f64 {
        let s = x.signum();
        let x = x.abs();
        let t = 1.0 / (1.0 + 0.3275911 * x);
        let y = 1.0
            - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592)
                * t
                * (-x * x).exp();
        s * y
    }

    /// Pixel-integrated elliptical Gaussian on a pedestal, `w x h`, raw u16 values.
    #[allow(clippy::too_many_arguments)]
    fn gaussian_image(w: usize, h: usize, x0: f64, y0: f64, sx: f64, sy: f64, peak_sum: f64, bg: f64) -> Vec<f64> {
        let mut img = vec![bg; w * h];
        let (kx, ky) = (std::f64::consts::SQRT_2 * sx, std::f64::consts::SQRT_2 * sy);
        for y in 0..h {
            let fy = 0.5 * (erf((y as f64 + 0.5 - y0) / ky) - erf((y as f64 - 0.5 - y0) / ky));
            for x in 0..w {
                let fx = 0.5 * (erf((x as f64 + 0.5 - x0) / kx) - erf((x as f64 - 0.5 - x0) / kx));
                img[y * w + x] += peak_sum * fx * fy;
            }
        }
        img
    }

    /// Keep only rows `y0..y1` and columns `x0..x1` (an ROI window), zero elsewhere.
    fn window(img: &[f64], w: usize, x0: usize, x1: usize, y0: usize, y1: usize) -> Vec<u16> {
        img.iter()
            .enumerate()
            .map(|(k, &v)| {
                let (x, y) = (k % w, k / w);
                if (x0..x1).contains(&x) && (y0..y1).contains(&y) {
                    v.round().clamp(1.0, 4095.0) as u16
                } else {
                    0
                }
            })
            .collect()
    }

    /// The cluster the detector would report: bbox of the pixels above `thr`, eq. 1 centroid.
    fn cluster_of(img: &[u16], w: usize, h: usize, thr: f64, bg: f64) -> Cluster {
        let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
        let mut bbox = [u16::MAX, u16::MAX, 0, 0];
        for y in 0..h {
            for x in 0..w {
                let v = img[y * w + x] as f64;
                if v > thr {
                    s += v - bg;
                    sx += (v - bg) * x as f64;
                    sy += (v - bg) * y as f64;
                    bbox = [bbox[0].min(x as u16), bbox[1].min(y as u16), bbox[2].max(x as u16), bbox[3].max(y as u16)];
                }
            }
        }
        Cluster { x: sx / s, y: sy / s, bbox, background: bg / 4095.0, n_pixels: 1, ..Cluster::default() }
    }

    const W: usize = 64;
    const H: usize = 48;
    const BG: f64 = 100.0;
    const THR: f64 = 130.0;

    fn fix_of(img: &[u16], fy_over_fx: f64) -> (Cluster, Result<TruncationFix, Fallback>) {
        let c = cluster_of(img, W, H, THR, BG);
        let view = ImageView::new(img, W, H, W).unwrap();
        (c, truncation_centre(&view, &c, THR / 4095.0, 4095.0, fy_over_fx))
    }

    #[test]
    fn test_bottom_cut_gaussian_is_recentred_from_the_top_half_maximum() {
        let ratio = 8.6 / 8.3;
        for k in 0..10 {
            let (x0, y0) = (30.0 + 0.1 * k as f64, 22.0 + 0.07 * k as f64);
            let full = gaussian_image(W, H, x0, y0, 2.6, 2.6 * ratio, 60_000.0, BG);
            // Window rows up to two rows below the centre's row.
            let last = y0.floor() as usize + 2;
            let img = window(&full, W, 10, 54, 6, last + 1);
            let (c, fix) = fix_of(&img, ratio);
            let fix = fix.unwrap();
            assert_eq!(fix.cut, sides::BOTTOM);
            assert!(c.y - y0 < -0.7, "raw centroid bias {}", c.y - y0);
            assert!((fix.y_px - y0).abs() < 0.1, "k={k}: {} vs {y0}", fix.y_px);
            assert_eq!(fix.x_px, c.x);
            // HWHM of the pixel-integrated Gaussian: a bit more than 1.1774 sigma.
            assert!((fix.half_width_px - 1.1774 * 2.6).abs() < 0.1, "{}", fix.half_width_px);
        }
    }

    #[test]
    fn test_peak_on_the_cut_row_is_used_while_it_lies_inside_the_kept_pixels() {
        // The window's last row is the row nearest the centre: the maximum sample is on the cut
        // row, and the peak is still inside it for centres up to about 0.2 px beyond its centre.
        for k in 0..7 {
            let y0 = 21.6 + 0.1 * k as f64;
            let full = gaussian_image(W, H, 30.0, y0, 2.7, 2.7, 60_000.0, BG);
            let img = window(&full, W, 4, 60, 4, 23);
            let (c, fix) = fix_of(&img, 1.0);
            let fix = fix.unwrap();
            assert!(c.y - y0 < -1.4, "raw bias {}", c.y - y0);
            assert!((fix.y_px - y0).abs() < 0.05, "y0={y0}: {}", fix.y_px);
        }
        // Top cut mirrored: first kept row 22, centre 21.9.
        let full = gaussian_image(W, H, 30.0, 21.9, 2.7, 2.7, 60_000.0, BG);
        let img = window(&full, W, 4, 60, 22, 44);
        let fix = fix_of(&img, 1.0).1.unwrap();
        assert_eq!(fix.cut, sides::TOP);
        assert!((fix.y_px - 21.9).abs() < 0.05, "{}", fix.y_px);
        // Centre 0.6 px beyond the cut row's centre: the peak is cut, fall back.
        let full = gaussian_image(W, H, 30.0, 22.6, 2.7, 2.7, 60_000.0, BG);
        let img = window(&full, W, 4, 60, 4, 23);
        assert_eq!(fix_of(&img, 1.0).1, Err(Fallback::PeakOnCut));
    }

    #[test]
    fn test_top_and_side_cuts_are_mirrored() {
        let full = gaussian_image(W, H, 31.3, 23.6, 2.5, 2.5, 50_000.0, BG);
        // Top cut: rows from one above the peak row.
        let img = window(&full, W, 8, 56, 23, 44);
        let (c, fix) = fix_of(&img, 1.0);
        let fix = fix.unwrap();
        assert_eq!(fix.cut, sides::TOP);
        assert!(c.y - 23.6 > 0.8 && (fix.y_px - 23.6).abs() < 0.1, "{} {}", c.y, fix.y_px);
        // Right cut: columns up to one right of the peak column, at an ROI edge.
        let img = window(&full, W, 8, 33, 4, 44);
        let (c, fix) = fix_of(&img, 1.0);
        let fix = fix.unwrap();
        assert_eq!(fix.cut, sides::RIGHT);
        assert!(31.3 - c.x > 0.8 && (fix.x_px - 31.3).abs() < 0.1, "{} {}", c.x, fix.x_px);
        assert_eq!(fix.y_px, c.y);
    }

    #[test]
    fn test_non_square_pixels_scale_the_half_width() {
        // An object twice as tall as wide in pixels, fy / fx = 2: with the scale the centre is
        // right, without it the half width is half what it should be.
        let full = gaussian_image(W, H, 30.0, 20.0, 2.0, 4.0, 80_000.0, BG);
        let img = window(&full, W, 4, 60, 2, 23);
        let (_, scaled) = fix_of(&img, 2.0);
        let (_, unscaled) = fix_of(&img, 1.0);
        assert!((scaled.unwrap().y_px - 20.0).abs() < 0.15, "{:?}", scaled);
        // Without the scale the centre lands 2.4 px short, off the profile's peak.
        assert!(matches!(unscaled, Err(Fallback::Implausible)) || unscaled.is_ok_and(|f| f.y_px < 19.0), "{:?}", unscaled);
    }

    #[test]
    fn test_fallbacks() {
        let full = gaussian_image(W, H, 30.0, 22.0, 2.5, 2.5, 50_000.0, BG);
        // Intact object: nothing to correct.
        let img = window(&full, W, 0, W, 0, H);
        assert_eq!(fix_of(&img, 1.0).1, Err(Fallback::NotCut));
        // Cut a pixel before the centre row: the peak lies beyond the cut.
        let img = window(&full, W, 0, W, 0, 22);
        assert_eq!(fix_of(&img, 1.0).1, Err(Fallback::PeakOnCut));
        // Cut below and to the right.
        let img = window(&full, W, 0, 32, 0, 24);
        assert_eq!(fix_of(&img, 1.0).1, Err(Fallback::BothAxesCut));
        // Cut above and below.
        let img = window(&full, W, 0, W, 20, 25);
        assert_eq!(fix_of(&img, 1.0).1, Err(Fallback::BothSidesCut));
        // A faint wing cut far from the centre is not a cut.
        let img = window(&full, W, 0, W, 0, 30);
        assert_eq!(fix_of(&img, 1.0).1, Err(Fallback::NotCut));
        // Too large and too small boxes, bad scale, box outside the image.
        let img = window(&full, W, 0, W, 0, 24);
        let view = ImageView::new(&img, W, H, W).unwrap();
        let mut c = cluster_of(&img, W, H, THR, BG);
        assert!(truncation_centre(&view, &c, THR / 4095.0, 4095.0, f64::NAN) == Err(Fallback::BadInput));
        assert!(truncation_centre(&view, &c, f64::NAN, 4095.0, 1.0) == Err(Fallback::BadInput));
        let good = c;
        let wide = vec![0u16; 100 * 10];
        let wide_view = ImageView::new(&wide, 100, 10, 100).unwrap();
        c.bbox = [0, 0, MAX_PROFILE_PX as u16, 5];
        assert_eq!(truncation_centre(&wide_view, &c, THR / 4095.0, 4095.0, 1.0), Err(Fallback::TooLarge));
        c.bbox = [10, 10, 11, 20];
        assert_eq!(truncation_centre(&view, &c, THR / 4095.0, 4095.0, 1.0), Err(Fallback::TooSmall));
        c.bbox = [10, 10, W as u16, 20];
        assert_eq!(truncation_centre(&view, &c, THR / 4095.0, 4095.0, 1.0), Err(Fallback::BadInput));
        assert!(truncation_centre(&view, &good, THR / 4095.0, 4095.0, 1.0).is_ok());
    }

    #[test]
    fn test_image_border_counts_as_a_cut() {
        // The object runs off the bottom of the image: rows beyond do not exist.
        let h = 25;
        let full = gaussian_image(W, h, 30.0, 22.0, 2.5, 2.5, 50_000.0, BG);
        let img: Vec<u16> = full.iter().map(|v| v.round() as u16).collect();
        let c = cluster_of(&img, W, h, THR, BG);
        let view = ImageView::new(&img, W, h, W).unwrap();
        let fix = truncation_centre(&view, &c, THR / 4095.0, 4095.0, 1.0).unwrap();
        assert_eq!(fix.cut, sides::BOTTOM);
        assert!(c.y < 21.5 && (fix.y_px - 22.0).abs() < 0.1, "{} {}", c.y, fix.y_px);
    }

    #[test]
    fn test_profile_helpers() {
        let p = [0.0, 1.0, 4.0, 9.0, 4.0, 1.0];
        assert_eq!(argmax(&p), 3);
        // Half of 9 is 4.5: between index 3 (9) and 4 (4): 3 + 4.5/5.
        assert!((crossing(&p, 3, 4.5, true).unwrap() - 3.9).abs() < 1e-12);
        assert!((crossing(&p, 3, 4.5, false).unwrap() - 2.1).abs() < 1e-12);
        assert_eq!(crossing(&p, 3, 0.5, true), None);
        // A parabola through symmetric samples peaks at the middle sample.
        assert_eq!(refined_peak(&p, 3), (9.0, 3.0));
        let (v, x) = refined_peak(&[1.0, 3.0, 2.0], 1);
        // y = -1.5 x^2 + 3.5 x + 1 ... through (0,1), (1,3), (2,2): vertex at 7/6.
        assert!((x - 7.0 / 6.0).abs() < 1e-12 && (v - (1.0 + 3.5 * x - 1.5 * x * x)).abs() < 1e-12);
    }
}
