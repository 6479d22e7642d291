//! Pixel-integrated Gaussian stamps of point sources moving in a line during the exposure.
//!
//! Mirrors `render_stamps` + `add_stamps` of `simulate/render.py`: one batch shares the PSF
//! sigma, the number of samples along the motion (set by the batch's longest streak, at most
//! 0.5 px apart) and the stamp size; each pixel gets the PSF integrated over its area as the
//! product of `erf` differences along x and y, averaged over the samples.

use crate::SimError;

const SQRT2: f64 = std::f64::consts::SQRT_2;

/// `erf` tabulated on [-ERF_MAX, ERF_MAX] every 1 / ERF_STEPS with its derivative, for cubic
/// Hermite interpolation: within 1e-10 of `libm::erf` and several times faster, which matters at
/// about 200 evaluations per star per frame. Beyond the table erf is +-1 to 1e-17.
const ERF_MAX: f64 = 6.0;
const ERF_STEPS: f64 = 128.0;

/// Per interval between two nodes, the Hermite cubic's coefficients in powers of the fraction
/// `t` (one contiguous load, three multiply-adds).
struct ErfTable {
    cubic: Vec<[f64; 4]>,
}

impl ErfTable {
    fn new() -> Self {
        let n = (2.0 * ERF_MAX * ERF_STEPS) as usize + 1;
        let h = 1.0 / ERF_STEPS;
        let two_over_sqrt_pi = 2.0 / std::f64::consts::PI.sqrt();
        let xs: Vec<f64> = (0..n).map(|i| -ERF_MAX + i as f64 * h).collect();
        let value: Vec<f64> = xs.iter().map(|&x| libm::erf(x)).collect();
        // Derivatives scaled by the step, as the Hermite basis wants them.
        let slope: Vec<f64> = xs.iter().map(|&x| two_over_sqrt_pi * (-x * x).exp() * h).collect();
        let cubic = (0..n - 1)
            .map(|i| {
                let (p0, p1, m0, m1) = (value[i], value[i + 1], slope[i], slope[i + 1]);
                [p0, m0, 3.0 * (p1 - p0) - 2.0 * m0 - m1, 2.0 * (p0 - p1) + m0 + m1]
            })
            .collect();
        ErfTable { cubic }
    }

    #[inline]
    fn erf(&self, x: f64) -> f64 {
        let u = (x + ERF_MAX) * ERF_STEPS;
        if !(u >= 0.0) {
            return -1.0;
        }
        let i = u as usize;
        let Some(&[c0, c1, c2, c3]) = self.cubic.get(i) else {
            return 1.0;
        };
        let t = u - i as f64;
        c0 + t * (c1 + t * (c2 + t * c3))
    }
}

fn erf_table() -> &'static ErfTable {
    static TABLE: std::sync::OnceLock<ErfTable> = std::sync::OnceLock::new();
    TABLE.get_or_init(ErfTable::new)
}

/// One source of a batch: positions at the start and end of the exposure (px) and its total
/// signal (DN).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Source {
    pub x_start: f64,
    pub y_start: f64,
    pub x_end: f64,
    pub y_end: f64,
    pub total_dn: f64,
}

/// Add the stamps of a batch of sources into `image` (row-major, `width` x `height`), clipping at
/// the borders; returns each stamp's largest pixel (DN, over the whole stamp, inside the image
/// or not).
///
/// Args: `sigma_px` the Gaussian sigma; `offsets` the defocus sample offsets (x, y) in px (one
/// `(0, 0)` without defocus), as `defocus_offsets` of the reference makes them;
/// `defocus_radius_px` the pillbox radius (sets the stamp size); `max_blur_steps` the cap on the
/// samples along the motion.
#[allow(clippy::too_many_arguments)]
pub fn draw_stamps(
    image: &mut [f64],
    width: usize,
    height: usize,
    sources: &[Source],
    sigma_px: f64,
    offsets: &[(f64, f64)],
    defocus_radius_px: f64,
    max_blur_steps: usize,
) -> Result<Vec<f64>, SimError> {
    if image.len() != width * height {
        return Err(SimError::ImageSize { expected: width * height, got: image.len() });
    }
    let (w, h) = (width as i64, height as i64);
    render_stamps(sources, sigma_px, offsets, defocus_radius_px, max_blur_steps, |st: &Stamp<'_>| {
        for r in 0..st.size {
            let yy = st.y0 + r as i64;
            for c in 0..st.size {
                let xx = st.x0 + c as i64;
                if yy >= 0 && yy < h && xx >= 0 && xx < w {
                    image[(yy * w + xx) as usize] += st.values[r * st.size + c];
                }
            }
        }
    })
}

/// One source's stamp: `size` x `size` values (DN, row-major) with its top-left pixel at column
/// `x0`, row `y0` of the frame (the stamp may reach past its borders).
pub(crate) struct Stamp<'a> {
    pub x0: i64,
    pub y0: i64,
    pub size: usize,
    pub values: &'a [f64],
}

/// The stamps of [`draw_stamps`], handed to `emit` one by one in order of their rows (sources
/// that are not finite get none, and a peak of 0); each stamp's largest value, DN.
pub(crate) fn render_stamps(
    sources: &[Source],
    sigma_px: f64,
    offsets: &[(f64, f64)],
    defocus_radius_px: f64,
    max_blur_steps: usize,
    mut emit: impl FnMut(&Stamp<'_>),
) -> Result<Vec<f64>, SimError> {
    if !(sigma_px > 0.0 && sigma_px.is_finite()) {
        return Err(SimError::Parameter { what: "sigma_px", value: sigma_px });
    }
    if !(defocus_radius_px >= 0.0 && defocus_radius_px.is_finite()) {
        return Err(SimError::Parameter { what: "defocus_radius_px", value: defocus_radius_px });
    }
    if offsets.is_empty() {
        return Err(SimError::Length { what: "offsets", expected: 1, got: 0 });
    }
    let mut peaks = Vec::with_capacity(sources.len());
    if sources.is_empty() {
        return Ok(peaks);
    }
    let finite = |s: &Source| {
        s.x_start.is_finite() && s.y_start.is_finite() && s.x_end.is_finite() && s.y_end.is_finite()
    };
    let max_len = sources
        .iter()
        .filter(|s| finite(s))
        .map(|s| (s.x_end - s.x_start).hypot(s.y_end - s.y_start))
        .fold(0.0_f64, f64::max);
    let max_steps = max_blur_steps.max(1);
    let k = ((max_len / 0.5).ceil() as usize).clamp(1, max_steps);
    let half_len = 0.5 * max_len.min(0.5 * max_steps as f64);
    let half = (4.0 * sigma_px + half_len + defocus_radius_px + 1.0).ceil() as i64;
    let size = (2 * half + 1) as usize;
    let n_samples = k * offsets.len();
    let scale = 1.0 / (SQRT2 * sigma_px);

    // Per sample: the pixel fractions along x and along y (n_samples x size each).
    let mut px = vec![0.0; n_samples * size];
    let mut py = vec![0.0; n_samples * size];
    let mut ex = vec![0.0; size + 1];
    let mut ey = vec![0.0; size + 1];
    let mut stamp = vec![0.0; size * size];
    let mut values = vec![0.0; size * size];
    let table = erf_table();
    // Stamps in row order: the frame (3.5 MB at 752 x 580) does not fit in cache, and
    // neighbours in y share the rows a stamp adds into, which sources in catalog order do not.
    peaks.resize(sources.len(), 0.0);
    let mut order: Vec<usize> = (0..sources.len()).filter(|&i| finite(&sources[i])).collect();
    order.sort_by(|&a, &b| {
        let (sa, sb) = (&sources[a], &sources[b]);
        (sa.y_start + sa.y_end).total_cmp(&(sb.y_start + sb.y_end))
    });
    for &at in &order {
        let s = &sources[at];
        // numpy's rint rounds half to even.
        let cx = (0.5 * (s.x_start + s.x_end)).round_ties_even() as i64;
        let cy = (0.5 * (s.y_start + s.y_end)).round_ties_even() as i64;
        let x0 = cx - half;
        let y0 = cy - half;
        let (dx, dy) = (s.x_end - s.x_start, s.y_end - s.y_start);
        for j in 0..k {
            let f = (j as f64 + 0.5) / k as f64;
            let (bx, by) = (s.x_start + f * dx, s.y_start + f * dy);
            for (m, &(ox, oy)) in offsets.iter().enumerate() {
                let (sx, sy) = (bx + ox, by + oy);
                let idx = j * offsets.len() + m;
                for e in 0..=size {
                    let edge = e as f64 - 0.5;
                    ex[e] = table.erf((edge + (x0 as f64 - sx)) * scale);
                    ey[e] = table.erf((edge + (y0 as f64 - sy)) * scale);
                }
                let rx = &mut px[idx * size..(idx + 1) * size];
                let ry = &mut py[idx * size..(idx + 1) * size];
                for c in 0..size {
                    rx[c] = 0.5 * (ex[c + 1] - ex[c]);
                    ry[c] = 0.5 * (ey[c + 1] - ey[c]);
                }
            }
        }
        let weight = s.total_dn / n_samples as f64;
        stamp.iter_mut().for_each(|v| *v = 0.0);
        for idx in 0..n_samples {
            let rx = &px[idx * size..(idx + 1) * size];
            let ry = &py[idx * size..(idx + 1) * size];
            for (r, &yv) in ry.iter().enumerate() {
                let row = &mut stamp[r * size..(r + 1) * size];
                for (v, &xv) in row.iter_mut().zip(rx) {
                    *v += yv * xv;
                }
            }
        }
        let mut peak = f64::NEG_INFINITY;
        for (v, &st) in values.iter_mut().zip(&stamp) {
            *v = st * weight;
            peak = peak.max(*v);
        }
        emit(&Stamp { x0, y0, size, values: &values });
        peaks[at] = peak;
    }
    Ok(peaks)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(x: f64, y: f64, flux: f64) -> Source {
        Source { x_start: x, y_start: y, x_end: x, y_end: y, total_dn: flux }
    }

    #[test]
    fn a_centred_stamp_holds_its_flux_and_centroid() {
        let (w, h) = (40, 30);
        let mut img = vec![0.0; w * h];
        let peaks = draw_stamps(&mut img, w, h, &[one(20.3, 14.6, 1000.0)], 0.9, &[(0.0, 0.0)], 0.0, 64)
            .unwrap();
        let total: f64 = img.iter().sum();
        assert!((total - 1000.0).abs() < 1e-3 * 1000.0, "{total}");
        let cx: f64 = img.iter().enumerate().map(|(i, v)| (i % w) as f64 * v).sum::<f64>() / total;
        let cy: f64 = img.iter().enumerate().map(|(i, v)| (i / w) as f64 * v).sum::<f64>() / total;
        assert!((cx - 20.3).abs() < 1e-3 && (cy - 14.6).abs() < 1e-3, "{cx} {cy}");
        let max = img.iter().cloned().fold(0.0, f64::max);
        assert_eq!(peaks[0], max);
    }

    #[test]
    fn a_streak_centres_on_its_midpoint_and_stamps_clip_at_borders() {
        let (w, h) = (40, 30);
        let mut img = vec![0.0; w * h];
        let s = Source { x_start: 10.0, y_start: 10.0, x_end: 16.0, y_end: 12.0, total_dn: 500.0 };
        draw_stamps(&mut img, w, h, &[s], 1.0, &[(0.0, 0.0)], 0.0, 64).unwrap();
        let total: f64 = img.iter().sum();
        let cx: f64 = img.iter().enumerate().map(|(i, v)| (i % w) as f64 * v).sum::<f64>() / total;
        assert!((cx - 13.0).abs() < 1e-3, "{cx}");
        let mut img2 = vec![0.0; w * h];
        draw_stamps(&mut img2, w, h, &[one(0.0, 0.0, 100.0)], 1.0, &[(0.0, 0.0)], 0.0, 64).unwrap();
        let part: f64 = img2.iter().sum();
        // A source on the corner pixel keeps the part beyond its outer edges, Phi(0.5 / sigma)^2.
        let keep = 0.5 * (1.0 + libm::erf(0.5 / SQRT2));
        assert!((part - 100.0 * keep * keep).abs() < 1e-3, "{part}");
    }

    #[test]
    fn the_erf_table_is_within_1e_10_of_erf() {
        let t = erf_table();
        let mut worst = 0.0_f64;
        for i in 0..200_001 {
            let x = -8.0 + 16.0 * i as f64 / 200_000.0;
            worst = worst.max((t.erf(x) - libm::erf(x)).abs());
        }
        assert!(worst < 1e-10, "{worst}");
        assert_eq!(t.erf(f64::NEG_INFINITY), -1.0);
        assert_eq!(t.erf(f64::NAN), -1.0);
    }

    #[test]
    fn bad_arguments_are_errors() {
        let mut img = vec![0.0; 10];
        assert!(draw_stamps(&mut img, 4, 4, &[], 1.0, &[(0.0, 0.0)], 0.0, 64).is_err());
        let mut img = vec![0.0; 16];
        assert!(draw_stamps(&mut img, 4, 4, &[], 0.0, &[(0.0, 0.0)], 0.0, 64).is_err());
        let nan = one(f64::NAN, 1.0, 1.0);
        assert_eq!(draw_stamps(&mut img, 4, 4, &[nan], 1.0, &[(0.0, 0.0)], 0.0, 64).unwrap(), vec![0.0]);
    }
}
