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
//! A saturated object cut on more than one side (the VBS window of a bloomed target: its bottom
//! rows and its spill on both sides in x) has no intact axis, but its plateau gives the peak
//! height: the isophote at half the plateau's height above the background, `B + (S - B) / 2`
//! with `S` the saturation, is a circle about the centre for a round object (an ellipse of axis
//! ratio `fy / fx` in pixels, made a circle by dividing y by it). Each row and column of the box,
//! walked in from either end, gives one point of it where the first pixel at or above that level
//! has an outer neighbour that was kept (not an exact zero, not beyond the image) and lies below
//! it, linearly interpolated between the two; a cut side gives none, so only measured crossings
//! enter: the intact top arc gives y, as the top half-maximum crossing does above, and the left
//! and right arcs inside the kept columns give x (for a single row, the midpoint of its two
//! crossings). A least-squares circle through the points (algebraic fit, refitted without the
//! farthest point while it lies beyond [`PLATEAU_OUTLIER_PX`], at most [`MAX_PLATEAU_OUTLIERS`]
//! times) gives the centre and the half width. It falls back
//! when the box holds fewer than [`MIN_PLATEAU_PIXELS`] saturated pixels (the half level is then
//! unknown: [`Fallback::BothAxesCut`] or [`Fallback::BothSidesCut`] as before), when fewer than
//! [`MIN_PLATEAU_POINTS`] crossings or fewer than [`MIN_PLATEAU_SECTORS`] sectors of 45 degrees
//! about the centre hold one (too short an arc to fix the centre), when their rms distance from
//! the circle exceeds [`MAX_PLATEAU_RMS_PX`] (not round), when the centre lies outside the box
//! beyond [`MAX_CENTRE_BEYOND_CUT_PX`] of a cut side (or at all across an intact one), or when
//! it moves away from a single cut side of an axis by more than [`MAX_BACKWARD_PX`].
//!
//! Any doubt falls back to the eq. 1 centroid ([`Fallback`]): both axes cut or both sides of one
//! axis cut without a plateau (or without enough of its isophote, above), no half-maximum
//! crossing inside the profile, the profile's peak beyond the cut (the
//! maximum sample on the cut row and the parabola through the last three samples peaking more
//! than [`MAX_PEAK_BEYOND_CUT_PX`] beyond it: then the peak height, and with it the half-maximum
//! level, is unknown), a larger cluster than [`MAX_PROFILE_PX`], or a result that moves the
//! centre away from the cut or far from the profile's peak.
//!
//! Two visits of the bounding box (at most `MAX_PROFILE_PX^2` pixels each) and two of the bands,
//! or for the plateau fit one visit to count saturated pixels and one walk in from each end of
//! each row and column, once per frame for the reported target only; fixed-size stack arrays,
//! no allocation.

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

/// Fewest saturated pixels in the box that make a plateau, whose level is then known even where
/// the window cuts it.
pub const MIN_PLATEAU_PIXELS: usize = 3;
/// Fewest half-level crossings the plateau fit needs.
pub const MIN_PLATEAU_POINTS: usize = 8;
/// Fewest 45-degree sectors about the fitted centre (of 8) that must hold a crossing: the kept
/// arc must span at least about 90 degrees for its centre to be measured.
pub const MIN_PLATEAU_SECTORS: usize = 3;
/// The crossing farthest from the fit is dropped, and the circle refitted, while it lies more
/// than this from it (a cosmic ray, a star in the window), pixels: 5-10 times the scatter of the
/// crossings of a bloomed target's steep edge.
pub const PLATEAU_OUTLIER_PX: f64 = 0.5;
/// Most crossings dropped as outliers ([`PLATEAU_OUTLIER_PX`]).
pub const MAX_PLATEAU_OUTLIERS: usize = 4;
/// Largest rms distance of the kept crossings from the fitted circle, pixels.
pub const MAX_PLATEAU_RMS_PX: f64 = 0.25;
/// Largest distance of the plateau fit's centre beyond a cut edge of the box, pixels (within an
/// intact edge it must lie inside the box).
pub const MAX_CENTRE_BEYOND_CUT_PX: f64 = 2.0;
/// Room for the half-level crossings: one a side per row and per column of the box.
const MAX_CROSSINGS: usize = 4 * MAX_PROFILE_PX;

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
    /// The estimate contradicts the geometry (see [`MAX_BACKWARD_PX`], [`MAX_PEAK_OFFSET_PX`],
    /// [`MAX_PLATEAU_RMS_PX`], [`MAX_CENTRE_BEYOND_CUT_PX`]).
    Implausible,
    /// A saturated object cut on more than one side keeps too few half-level crossings, or too
    /// short an arc of them, to fit its centre ([`MIN_PLATEAU_POINTS`], [`MIN_PLATEAU_SECTORS`]).
    FewCrossings,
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
    if let Some(reason) = multi_side_cut(cut) {
        return plateau_centre(image, cluster, &b, cut, saturation, fy_over_fx, reason);
    }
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
/// (or the image border) lie beyond it. `Err` when no side is cut ([`multi_side_cut`] sorts out
/// cuts on more than one side).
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
    if cut == 0 {
        return Err(Fallback::NotCut);
    }
    Ok(cut)
}

/// `Some(reason)` when the cut leaves no intact axis (sides of both axes cut) or no intact side
/// of one axis (both sides cut): the single-side correction cannot measure the centre.
fn multi_side_cut(cut: u8) -> Option<Fallback> {
    let cut_x = cut & (sides::LEFT | sides::RIGHT);
    let cut_y = cut & (sides::TOP | sides::BOTTOM);
    if cut_x != 0 && cut_y != 0 {
        Some(Fallback::BothAxesCut)
    } else if cut_x == sides::LEFT | sides::RIGHT || cut_y == sides::TOP | sides::BOTTOM {
        Some(Fallback::BothSidesCut)
    } else {
        None
    }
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

/// The centre of a saturated object cut on more than one side, from its isophote at half the
/// plateau's height above the background (see the module doc). `reason` is returned when the box
/// holds no plateau: the peak height, and with it the half level, is then unknown.
fn plateau_centre<T: Pixel>(
    image: &ImageView<'_, T>,
    cluster: &Cluster,
    b: &Bbox,
    cut: u8,
    saturation: f64,
    fy_over_fx: f64,
    reason: Fallback,
) -> Result<TruncationFix, Fallback> {
    let mut n_sat = 0usize;
    for y in b.y0..=b.y1 {
        n_sat += image.row(y)[b.x0..=b.x1].iter().filter(|v| v.to_f32() as f64 >= saturation).count();
    }
    if n_sat < MIN_PLATEAU_PIXELS || !(saturation > b.bg) {
        return Err(reason);
    }
    let level = b.bg + 0.5 * (saturation - b.bg);
    let mut pts = [(0.0f64, 0.0f64); MAX_CROSSINGS];
    let n = level_crossings(image, b, level, fy_over_fx, &mut pts);
    if n < MIN_PLATEAU_POINTS {
        return Err(Fallback::FewCrossings);
    }
    let pts = &pts[..n];
    let mut keep = [true; MAX_CROSSINGS];
    let mut fit = fit_circle(pts, &keep[..n]).ok_or(Fallback::Implausible)?;
    for _ in 0..MAX_PLATEAU_OUTLIERS {
        let mut worst = (0usize, 0.0f64);
        for (k, p) in pts.iter().enumerate().filter(|&(k, _)| keep[k]) {
            let d = circle_residual(fit, *p).abs();
            if d > worst.1 {
                worst = (k, d);
            }
        }
        if worst.1 <= PLATEAU_OUTLIER_PX {
            break;
        }
        keep[worst.0] = false;
        fit = fit_circle(pts, &keep[..n]).ok_or(Fallback::Implausible)?;
    }
    let (xc, yc, r) = fit;
    let (mut used, mut ss, mut sectors) = (0usize, 0.0f64, 0u8);
    for (p, _) in pts.iter().zip(&keep[..n]).filter(|(_, &k)| k) {
        used += 1;
        ss += circle_residual((xc, yc, r), *p).powi(2);
        let angle = (p.1 - yc).atan2(p.0 - xc) + std::f64::consts::PI;
        sectors |= 1 << ((angle / std::f64::consts::FRAC_PI_4) as usize).min(7);
    }
    if used < MIN_PLATEAU_POINTS || (sectors.count_ones() as usize) < MIN_PLATEAU_SECTORS {
        return Err(Fallback::FewCrossings);
    }
    let (x_px, y_px) = (b.x0 as f64 + xc, b.y0 as f64 + yc * fy_over_fx);
    let allow = |side: u8| if cut & side != 0 { MAX_CENTRE_BEYOND_CUT_PX } else { 0.0 };
    let inside = x_px >= b.x0 as f64 - allow(sides::LEFT)
        && x_px <= b.x1 as f64 + allow(sides::RIGHT)
        && y_px >= b.y0 as f64 - allow(sides::TOP)
        && y_px <= b.y1 as f64 + allow(sides::BOTTOM);
    // A cut on one side of an axis only moves the eq. 1 centroid away from it.
    let backward = |lo: u8, hi: u8, raw: f64, fixed: f64| match cut & (lo | hi) {
        c if c == hi => raw - fixed,
        c if c == lo => fixed - raw,
        _ => 0.0,
    };
    let back_x = backward(sides::LEFT, sides::RIGHT, cluster.x, x_px);
    let back_y = backward(sides::TOP, sides::BOTTOM, cluster.y, y_px);
    let rms = (ss / used as f64).sqrt();
    if !(x_px.is_finite() && y_px.is_finite() && r >= 1.0 && rms <= MAX_PLATEAU_RMS_PX && inside)
        || back_x > MAX_BACKWARD_PX
        || back_y > MAX_BACKWARD_PX
    {
        return Err(Fallback::Implausible);
    }
    Ok(TruncationFix { x_px, y_px, cut, half_width_px: r })
}

/// The crossings of the level `level` (raw) in the box: in each row and each column, walking in
/// from either end of the box to the first pixel at or above the level whose next pixel inward
/// is too (the edge of the plateau's isophote, not a lone bright pixel), the linear
/// interpolation between it and its outer neighbour, kept only where that neighbour is a kept
/// pixel below the level (not an exact zero of the ROI product, not beyond the image). Points
/// `(x, y / fy_over_fx)` relative to the box's first column and row, so that a round object's
/// isophote is a circle; returns their number.
fn level_crossings<T: Pixel>(image: &ImageView<'_, T>, b: &Bbox, level: f64, fy_over_fx: f64, out: &mut [(f64, f64); MAX_CROSSINGS]) -> usize {
    let (w, h) = (image.width() as isize, image.height() as isize);
    let value = |x: isize, y: isize| -> Option<f64> {
        if x < 0 || y < 0 || x >= w || y >= h {
            return None;
        }
        let v = image.row(y as usize)[x as usize];
        (!v.is_zero()).then(|| v.to_f32() as f64)
    };
    let (x0, y0, x1, y1) = (b.x0 as isize, b.y0 as isize, b.x1 as isize, b.y1 as isize);
    let mut n = 0usize;
    // One line (a row when `along_x`) walked in from `start` by `step` over `len` pixels.
    let mut walk = |fixed: isize, start: isize, step: isize, len: isize, along_x: bool| {
        let at = |i: isize| if along_x { value(i, fixed) } else { value(fixed, i) };
        // The first of two pixels in a row at or above the level: a lone hot pixel or cosmic
        // ray in the wing is walked past.
        let high = |i: isize| at(i).is_some_and(|v| v >= level);
        let Some(j) = (0..len).map(|k| start + k * step).find(|&i| high(i) && high(i + step)) else { return };
        let (Some(vj), Some(vo)) = (at(j), at(j - step)) else { return };
        if !(vo < level) || n >= out.len() {
            return;
        }
        let pos = j as f64 - step as f64 * (vj - level) / (vj - vo);
        out[n] = if along_x { (pos - x0 as f64, (fixed - y0) as f64 / fy_over_fx) } else { ((fixed - x0) as f64, (pos - y0 as f64) / fy_over_fx) };
        n += 1;
    };
    for y in y0..=y1 {
        walk(y, x0, 1, x1 - x0 + 1, true);
        walk(y, x1, -1, x1 - x0 + 1, true);
    }
    for x in x0..=x1 {
        walk(x, y0, 1, y1 - y0 + 1, false);
        walk(x, y1, -1, y1 - y0 + 1, false);
    }
    n
}

/// Least-squares circle `(xc, yc, r)` through the points with `keep` set (the algebraic fit:
/// `x^2 + y^2 + D x + E y + F = 0`, linear in `D, E, F`), about the points' mean for conditioning;
/// `None` when fewer than 3 points or the system is singular.
fn fit_circle(pts: &[(f64, f64)], keep: &[bool]) -> Option<(f64, f64, f64)> {
    let used = || pts.iter().zip(keep).filter(|(_, &k)| k).map(|(p, _)| *p);
    let m = used().count();
    if m < 3 {
        return None;
    }
    let (mx, my) = used().fold((0.0, 0.0), |a, p| (a.0 + p.0, a.1 + p.1));
    let (mx, my) = (mx / m as f64, my / m as f64);
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut rhs = nalgebra::Vector3::<f64>::zeros();
    for (px, py) in used() {
        let v = nalgebra::Vector3::new(px - mx, py - my, 1.0);
        let z = v[0] * v[0] + v[1] * v[1];
        a += v * v.transpose();
        rhs -= v * z;
    }
    let s = a.lu().solve(&rhs)?;
    let (cx, cy) = (-0.5 * s[0], -0.5 * s[1]);
    let r2 = cx * cx + cy * cy - s[2];
    (r2 > 0.0 && r2.is_finite()).then(|| (mx + cx, my + cy, r2.sqrt()))
}

/// Signed distance of a point from a circle `(xc, yc, r)`, outward positive.
fn circle_residual(c: (f64, f64, f64), p: (f64, f64)) -> f64 {
    (p.0 - c.0).hypot(p.1 - c.1) - c.2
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

    /// A bloomed target: a Gaussian `peak` times the saturation at its centre, flat at 4095
    /// where it saturates, in the VBS window (11 columns centred on the first saturated pixel in
    /// readout order, 10 rows from 5 above it).
    fn bloomed_in_window(x0: f64, y0: f64, sigma: f64, ratio: f64, peak: f64) -> Vec<u16> {
        let full = gaussian_image(W, H, x0, y0, sigma, sigma * ratio, peak * 4095.0 * 2.0 * std::f64::consts::PI * sigma * sigma * ratio, BG);
        let first = full.iter().position(|&v| v >= 4095.0).unwrap();
        let (px, py) = (first % W, first / W);
        window(&full, W, px - 5, px + 6, py - 5, py + 5)
    }

    #[test]
    fn test_bloomed_target_cut_on_both_x_sides_and_the_bottom_is_recentred_from_its_plateau() {
        let ratio = 8.6 / 8.3;
        let mut both_x = 0;
        for k in 0..12 {
            let (x0, y0) = (30.0 + 0.09 * k as f64, 22.0 + 0.11 * k as f64);
            let img = bloomed_in_window(x0, y0, 2.2, ratio, 8.0 + k as f64);
            let (c, fix) = fix_of(&img, ratio);
            assert!(c.y - y0 < -1.0, "k={k}: raw bias {}", c.y - y0);
            let fix = fix.unwrap_or_else(|e| panic!("k={k}: {e:?}"));
            assert_eq!(fix.cut & (sides::RIGHT | sides::BOTTOM), sides::RIGHT | sides::BOTTOM, "k={k}");
            both_x += (fix.cut & sides::LEFT != 0) as usize;
            assert!((fix.y_px - y0).abs() < 0.3, "k={k}: y {} vs {y0} (raw {})", fix.y_px, c.y);
            assert!((fix.x_px - x0).abs() < 0.3, "k={k}: x {} vs {x0} (raw {})", fix.x_px, c.x);
        }
        assert!(both_x >= 6, "{both_x}");
    }

    #[test]
    fn test_bloomed_target_fit_ignores_a_cosmic_ray_and_a_hot_pixel_in_its_wing() {
        let ratio = 8.6 / 8.3;
        let (x0, y0) = (30.4, 22.3);
        let mut img = bloomed_in_window(x0, y0, 2.2, ratio, 12.0);
        let clean = fix_of(&img, ratio).1.unwrap();
        // A hit above the half level in the second kept column of a row near the centre: that
        // row's left crossing moves out by a pixel or more, and the column gets a crossing.
        let (c0, r) = (img.iter().position(|&v| v != 0).unwrap() % W, y0.round() as usize - 1);
        assert!(img[r * W + c0 + 1] < 2000);
        img[r * W + c0 + 1] = 4000;
        let (c, fix) = fix_of(&img, ratio);
        let fix = fix.unwrap();
        assert!(c.y - y0 < -1.0);
        assert!((fix.x_px - clean.x_px).abs() < 0.1 && (fix.y_px - clean.y_px).abs() < 0.1, "{fix:?} vs {clean:?}");
        assert!((fix.x_px - x0).abs() < 0.3 && (fix.y_px - y0).abs() < 0.3, "{fix:?}");
        // A hot pixel above the half level two rows over the plateau's top, in its centre
        // column: walked past, the column's crossing is the plateau's.
        let top = img.iter().position(|&v| v >= 4095).unwrap();
        img[top - 2 * W] = 2300;
        let fix = fix_of(&img, ratio).1.unwrap();
        assert!((fix.x_px - clean.x_px).abs() < 0.1 && (fix.y_px - clean.y_px).abs() < 0.1, "{fix:?} vs {clean:?}");
    }

    #[test]
    fn test_bloomed_target_falls_back_where_its_centre_is_not_measured() {
        let ratio = 8.6 / 8.3;
        // Not saturated: the peak height, and with it the half level, is unknown.
        let full = gaussian_image(W, H, 30.0, 22.0, 2.5, 2.5, 50_000.0, BG);
        let img = window(&full, W, 26, 35, 17, 24);
        assert!(matches!(fix_of(&img, 1.0).1, Err(Fallback::BothAxesCut | Fallback::BothSidesCut)));
        // So bright that the window keeps only the plateau's top arc: too short to fit.
        let img = bloomed_in_window(30.0, 22.0, 2.2, ratio, 400.0);
        assert!(matches!(fix_of(&img, ratio).1, Err(Fallback::FewCrossings | Fallback::Implausible)), "{:?}", fix_of(&img, ratio).1);
        // A window of a few rows: the plateau's top row alone.
        let full = gaussian_image(W, H, 30.0, 22.0, 2.2, 2.2, 10.0 * 4095.0 * 2.0 * std::f64::consts::PI * 2.2 * 2.2, BG);
        let img = window(&full, W, 25, 36, 16, 19);
        assert!(fix_of(&img, 1.0).1.is_err());
        // An object that is not round (twice as wide as tall): the fit misses its crossings.
        let full = gaussian_image(W, H, 30.0, 22.0, 4.4, 2.2, 10.0 * 4095.0 * 2.0 * std::f64::consts::PI * 4.4 * 2.2, BG);
        let img = window(&full, W, 24, 35, 13, 23);
        let fix = fix_of(&img, 1.0).1;
        assert!(fix.is_err() || fix.is_ok_and(|f| (f.y_px - 22.0).abs() < 0.3 && (f.x_px - 30.0).abs() < 0.3), "{fix:?}");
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
