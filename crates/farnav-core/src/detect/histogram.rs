//! Robust level and spread of the background samples (paper 2.1: B and sigma of the thresholds
//! `B + k sigma`): median and `1.4826 MAD` from histogram counts (CDF interpolated inside each
//! bin) or by selection, clipped once at 5 sigma. In: counts or samples; out: (median, sigma).
//! Never allocates (selection reorders the caller's buffer), never panics on empty input.

use super::{CELL_BINS, CLIP_SIGMAS, MAD_TO_SIGMA};

/// Median of a slice by selection (upper median for even lengths); reorders the slice.
pub(super) fn select_median(buf: &mut [f32]) -> f64 {
    if buf.is_empty() {
        return 0.0;
    }
    let k = buf.len() / 2;
    let (_, m, _) = buf.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *m as f64
}

/// Robust (median, sigma) of `values` by selection, clipped once at 5 sigma; `work` must be at
/// least as long as `values`.
pub(super) fn selection_stats(values: &[f32], work: &mut [f32]) -> (f64, f64) {
    let n = values.len().min(work.len());
    if n == 0 {
        return (0.0, 0.0);
    }
    work[..n].copy_from_slice(&values[..n]);
    let m0 = select_median(&mut work[..n]);
    for v in work[..n].iter_mut() {
        *v = (*v as f64 - m0).abs() as f32;
    }
    let s0 = MAD_TO_SIGMA * select_median(&mut work[..n]);
    let cut = CLIP_SIGMAS * s0;
    let mut n2 = 0;
    for &v in &values[..n] {
        if (v as f64 - m0).abs() <= cut {
            work[n2] = v;
            n2 += 1;
        }
    }
    if n2 == 0 {
        return (m0, s0);
    }
    let m = select_median(&mut work[..n2]);
    for v in work[..n2].iter_mut() {
        *v = (*v as f64 - m).abs() as f32;
    }
    (m, MAD_TO_SIGMA * select_median(&mut work[..n2]))
}

/// Median and MAD of histogrammed data, bin `b` covering `[e0 + b w, e0 + (b + 1) w)` with the
/// counts spread uniformly inside each bin (interpolated CDF). `None` when empty.
///
/// The median is found by one scan; the MAD by walking outwards from the median over the bin
/// edges, where `F(m + d) - F(m - d)` is piecewise linear in `d`.
pub(super) fn hist_median_mad(counts: &[u32], e0: f64, w: f64) -> Option<(f64, f64)> {
    let n: u64 = counts.iter().map(|&c| c as u64).sum();
    hist_median_mad_from(counts, n, (0, 0), e0, w).map(|(r, _)| r)
}

/// The sum of `counts`, whose total is at most `n`: in u32 lanes when that cannot overflow.
#[inline]
fn sum_counts(counts: &[u32], n: u64) -> u64 {
    if n <= u32::MAX as u64 {
        counts.iter().sum::<u32>() as u64
    } else {
        counts.iter().map(|&c| c as u64).sum()
    }
}

/// The median bin of a histogram of total `n > 0` and the count below it: the first bin `b`
/// with `2 (P(b) + c_b) >= n`, `P(b)` the count below bin `b`, or `(nb - 1, P(nb))` if there is
/// none. Found from `start = (s, P(s))`, any `s` in `0..=nb` with its exact count below: upwards
/// when `2 P(s) < n`, else downwards to the last bin `b < s` with `2 P(b) < n` (the same bin,
/// since `P` only grows; the integer comparisons decide it, so that the result equals a scan
/// from bin 0). Whole groups of 16 bins are passed by their (vectorised, fixed-length) sums
/// first, the rest bin by bin. A start beyond the end, or at 0 with a count, scans from bin 0.
#[inline]
fn median_bin(counts: &[u32], n: u64, start: (usize, u64)) -> (usize, u64) {
    let nb = counts.len();
    let (s, p) = if start.0 <= nb && (start.0 > 0 || start.1 == 0) { start } else { (0, 0) };
    if 2 * p >= n {
        // Down: P(b) stays with 2 P(b) >= n until the median bin's lower edge.
        let (mut b, mut p) = (s, p);
        for g in counts[..s].rchunks_exact(16) {
            let sum: u32 = g.iter().sum();
            match p.checked_sub(sum as u64) {
                Some(q) if 2 * q >= n => {
                    p = q;
                    b -= 16;
                }
                _ => break,
            }
        }
        while b > 0 {
            b -= 1;
            p = p.saturating_sub(counts[b] as u64);
            if 2 * p < n {
                return (b, p);
            }
        }
        // Not reached with the exact P(s): P(0) = 0.
        return (0, 0);
    }
    // Mostly the start bin itself (the bin of a first estimate): tested before any group.
    if let Some(&c) = counts.get(s) {
        if c > 0 && 2 * (p + c as u64) >= n {
            return (s, p);
        }
    }
    let (mut g0, mut below) = (s, p);
    for g in counts[g0..].chunks_exact(16) {
        let sum: u32 = g.iter().sum();
        if 2 * (below + sum as u64) >= n {
            break;
        }
        below += sum as u64;
        g0 += 16;
    }
    for (b, &c) in counts.iter().enumerate().skip(g0) {
        let c = c as u64;
        if c > 0 && 2 * (below + c) >= n {
            return (b, below);
        }
        below += c;
    }
    (nb - 1, below)
}

/// [`hist_median_mad`] with the total count `n` known and the median scan started at
/// `start = (s, P(s))`, the exact count below bin `s` (see [`median_bin`]; the same result as
/// from bin 0). Also returns the median bin and the count below it.
fn hist_median_mad_from(counts: &[u32], n: u64, start: (usize, u64), e0: f64, w: f64) -> Option<((f64, f64), (usize, u64))> {
    let nb = counts.len();
    if n == 0 || nb == 0 {
        return None;
    }
    let half = n as f64 * 0.5;
    let (b_med, below_int) = median_bin(counts, n, start);
    let below = below_int as f64;
    let c_med = counts[b_med].max(1) as f64;
    let t = b_med as f64 + ((half - below) / c_med).clamp(0.0, 1.0); // bin units
    let median = e0 + t * w;
    let at_median = (b_med, below_int);
    // Walk: the right edge of the current right bin is at br + 1, the left edge of the current
    // left bin at bl; d advances to whichever is nearer (the right one on a tie, when both
    // sides move). dr and dl are never NaN nor -0; a side beyond its end is infinitely far and
    // holds nothing, so d is infinite only when both are, which ends the walk.
    let mut br = b_med;
    let mut bl = b_med as isize;
    let mut dr = (b_med + 1) as f64 - t;
    let mut dl = t - b_med as f64;
    let mut d = 0.0;
    let mut g = 0.0;
    // The counts of the current bins, read again only when a side moves.
    let mut cr = counts[b_med] as f64;
    let mut cl = cr;
    for _ in 0..(2 * nb + 2) {
        let slope = cr + cl;
        let right = dr <= dl;
        let d_next = if right { dr } else { dl };
        if d_next == f64::INFINITY {
            break;
        }
        // g < half on entry, so an empty step (slope 0) never ends the walk.
        let g_next = g + slope * (d_next - d);
        if g_next >= half {
            return Some(((median, (d + (half - g) / slope) * w), at_median));
        }
        g = g_next;
        d = d_next;
        if right {
            br += 1;
            (dr, cr) = match counts.get(br) {
                Some(&c) => (dr + 1.0, c as f64),
                None => (f64::INFINITY, 0.0),
            };
        }
        if dl <= d {
            bl -= 1;
            // Below bin 0 the index wraps past the end.
            (dl, cl) = match counts.get(bl as usize) {
                Some(&c) => (dl + 1.0, c as f64),
                None => (f64::INFINITY, 0.0),
            };
        }
    }
    Some(((median, d * w), at_median))
}

/// `v.floor()` without the libm call it is on baseline x86-64 (same value, NaN and infinities
/// included; the sign of a zero result may differ, which no caller sees).
#[inline]
fn floor_f64(v: f64) -> f64 {
    const TWO_52: f64 = 4_503_599_627_370_496.0;
    // From 2^52 on every f64 is an integer; NaN and infinities pass through.
    if !(v.abs() < TWO_52) {
        return v;
    }
    // Rounded to an integer (to nearest) by the spacing of 1 between 2^52 and 2^53: no
    // saturating conversion to check. A zero result is +0, as the truncation through i64 gave.
    let c = TWO_52.copysign(v);
    let t = (v + c) - c;
    if t > v {
        t - 1.0
    } else {
        t
    }
}

/// Two-pass robust (median, sigma) from a histogram: clipped to 5 sigma of the first pass.
/// With `guard_bins`, the first and last bins hold everything outside the range, and `None` is
/// returned when the estimate reaches them (the histogram does not cover the data).
pub(super) fn hist_robust(counts: &[u32], n: u64, e0: f64, w: f64, guard_bins: bool) -> Option<(f64, f64)> {
    hist_robust_from(counts, n, (0, 0), e0, w, guard_bins)
}

/// [`hist_robust`] with the first median scan started at `start` (see [`median_bin`]).
pub(super) fn hist_robust_from(counts: &[u32], n: u64, start: (usize, u64), e0: f64, w: f64, guard_bins: bool) -> Option<(f64, f64)> {
    let nb = counts.len();
    let ((m1, mad1), (b_med, _)) = hist_median_mad_from(counts, n, start, e0, w)?;
    let s1 = MAD_TO_SIGMA * mad1;
    let (lo_bound, hi_bound) = if guard_bins { (1usize, nb.saturating_sub(2)) } else { (0, nb - 1) };
    let bin_of = |v: f64| floor_f64((v - e0) / w);
    if guard_bins {
        let (a, b) = (bin_of(m1 - mad1), bin_of(m1 + mad1));
        if !(a >= lo_bound as f64 && b <= hi_bound as f64) {
            return None;
        }
    }
    // As `as usize` (saturating) through i64, which converts in one instruction: b_lo is at
    // least 0 or +inf (i64::MAX, beyond any b_hi as usize::MAX was), b_hi below the bins' end.
    let b_lo = bin_of(m1 - CLIP_SIGMAS * s1).max(lo_bound as f64) as i64 as usize;
    let b_hi = (bin_of(m1 + CLIP_SIGMAS * s1).min(hi_bound as f64) as i64).max(0) as usize;
    if b_lo > b_hi {
        return Some((m1, s1));
    }
    // The clipped pass's median scan starts at the first pass's median bin (the clipped median
    // is near it), its count below summed with the rest of the clipped range.
    let clipped = &counts[b_lo..=b_hi];
    let s = b_med.clamp(b_lo, b_hi + 1) - b_lo;
    let (lower, upper) = clipped.split_at(s);
    let below = sum_counts(lower, n);
    let n2 = below + sum_counts(upper, n);
    match hist_median_mad_from(clipped, n2, (s, below), e0 + b_lo as f64 * w, w) {
        Some(((m2, mad2), _)) => Some((m2, MAD_TO_SIGMA * mad2)),
        None => Some((m1, s1)),
    }
}

/// The count below the centre bin of a cell histogram, where the cell's median scan starts
/// (the cells' medians are near it).
#[inline(always)]
pub(super) fn count_below_centre(h: &[u32; CELL_BINS]) -> u32 {
    h[..CELL_BINS / 2].iter().sum()
}

/// Median of f64 values by selection (mean of the two middle values for even lengths).
pub(super) fn median_f64(v: &mut [f64]) -> f64 {
    let n = v.len();
    if n == 0 {
        return 0.0;
    }
    let (lower, m, _) = v.select_nth_unstable_by(n / 2, |a, b| a.total_cmp(b));
    let m = *m;
    if n % 2 == 1 {
        m
    } else {
        let lo = lower.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lo + m)
    }
}

/// The plain versions the fast ones are tested against.
#[cfg(test)]
pub(super) mod plain {
    use super::*;

    /// [`hist_median_mad`] as first written: the scan from bin 0, both counts read every step.
    pub(in crate::detect) fn plain_hist_median_mad(counts: &[u32], e0: f64, w: f64) -> Option<(f64, f64)> {
        let nb = counts.len();
        let n: u64 = counts.iter().map(|&c| c as u64).sum();
        if n == 0 || nb == 0 {
            return None;
        }
        let half = n as f64 * 0.5;
        let mut below = 0u64;
        let mut b_med = nb - 1;
        for (b, &c) in counts.iter().enumerate() {
            let c = c as u64;
            if c > 0 && 2 * (below + c) >= n {
                b_med = b;
                break;
            }
            below += c;
        }
        let t = b_med as f64 + ((half - below as f64) / counts[b_med].max(1) as f64).clamp(0.0, 1.0);
        let (mut br, mut bl) = (b_med as isize, b_med as isize);
        let (mut dr, mut dl) = ((br + 1) as f64 - t, t - bl as f64);
        let (mut d, mut g) = (0.0, 0.0);
        let count_at = |b: isize| counts.get(b as usize).map_or(0.0, |&c| c as f64);
        for _ in 0..(2 * nb + 2) {
            let slope = count_at(br) + count_at(bl);
            let d_next = if dl < dr { dl } else { dr };
            if !d_next.is_finite() {
                break;
            }
            let g_next = g + slope * (d_next - d);
            if g_next >= half {
                return Some((e0 + t * w, (d + (half - g) / slope) * w));
            }
            g = g_next;
            d = d_next;
            if dr <= d {
                br += 1;
                dr = if (br as usize) < nb { dr + 1.0 } else { f64::INFINITY };
            }
            if dl <= d {
                bl -= 1;
                dl = if bl >= 0 { dl + 1.0 } else { f64::INFINITY };
            }
        }
        Some((e0 + t * w, d * w))
    }

    /// [`hist_robust`] as first written: both passes by [`plain_hist_median_mad`], the clipped
    /// range's count summed and scanned from its lower end.
    pub(in crate::detect) fn plain_hist_robust(counts: &[u32], e0: f64, w: f64, guard_bins: bool) -> Option<(f64, f64)> {
        let nb = counts.len();
        let (m1, mad1) = plain_hist_median_mad(counts, e0, w)?;
        let s1 = MAD_TO_SIGMA * mad1;
        let (lo_bound, hi_bound) = if guard_bins { (1usize, nb.saturating_sub(2)) } else { (0, nb - 1) };
        let bin_of = |v: f64| ((v - e0) / w).floor();
        if guard_bins {
            let (a, b) = (bin_of(m1 - mad1), bin_of(m1 + mad1));
            if !(a >= lo_bound as f64 && b <= hi_bound as f64) {
                return None;
            }
        }
        let b_lo = bin_of(m1 - CLIP_SIGMAS * s1).max(lo_bound as f64) as usize;
        let b_hi = bin_of(m1 + CLIP_SIGMAS * s1).min(hi_bound as f64) as usize;
        if b_lo > b_hi {
            return Some((m1, s1));
        }
        match plain_hist_median_mad(&counts[b_lo..=b_hi], e0 + b_lo as f64 * w, w) {
            Some((m2, mad2)) => Some((m2, MAD_TO_SIGMA * mad2)),
            None => Some((m1, s1)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::plain::{plain_hist_median_mad, plain_hist_robust};
    use super::*;
    use crate::testutil::Rng;

    #[test]
    fn test_floor_without_libm_equals_floor() {
        let mut vals = vec![0.0, -0.0, 0.5, -0.5, 1.0, -1.0, 2.999_999, -2.000_001, 1e-300, -1e-300, 123_456.75];
        vals.extend([4_503_599_627_370_495.5, -4_503_599_627_370_495.5, 9.1e15, -9.1e15, 1e300, -1e300]);
        vals.extend([f64::MAX, f64::MIN, f64::INFINITY, f64::NEG_INFINITY, f64::MIN_POSITIVE]);
        // Halves (ties of the rounding inside), next to the integers and to 2^52.
        vals.extend([1.5, 2.5, -1.5, -2.5, 0.499_999_999_999_999_94, -0.499_999_999_999_999_94]);
        vals.extend([4_503_599_627_370_494.5, -4_503_599_627_370_494.5, 4_503_599_627_370_495.0, 4_503_599_627_370_496.0]);
        vals.extend([1.0 - f64::EPSILON / 2.0, -1.0 + f64::EPSILON / 2.0, 1.0 + f64::EPSILON, -(1.0 + f64::EPSILON)]);
        let mut rng = Rng(13);
        vals.extend((0..2000).map(|_| (rng.uniform() - 0.5) * 1e6));
        vals.extend((0..2000).map(|k| (rng.uniform() - 0.5) * 10f64.powi(k % 36 - 18)));
        for v in vals {
            assert_eq!(floor_f64(v), v.floor(), "{v}");
            // A zero result is +0 (as the truncation through i64 gave before).
            if floor_f64(v) == 0.0 {
                assert!(floor_f64(v).is_sign_positive(), "{v}");
            }
        }
        assert!(floor_f64(f64::NAN).is_nan());
    }

    #[test]
    fn test_histogram_median_from_any_start_up_or_down_equals_plain_versions() {
        let mut rng = Rng(41);
        for trial in 0..400 {
            // Narrow peaks anywhere, sparse tails, empty and one-bin histograms, odd lengths.
            let nb = [CELL_BINS, CELL_BINS, 37, 1, 16, 200][trial % 6];
            let centre = rng.uniform() * nb as f64;
            let spread = 0.3 + rng.uniform() * 12.0;
            let mut counts = vec![0u32; nb];
            for _ in 0..(trial % 300) {
                let b = (centre + spread * rng.normal()).clamp(0.0, nb as f64 - 1.0) as usize;
                counts[if rng.uniform() < 0.1 { (rng.uniform() * nb as f64) as usize % nb } else { b }] += 1;
            }
            let n: u64 = counts.iter().map(|&c| c as u64).sum();
            let below = |s: usize| -> u64 { counts[..s].iter().map(|&c| c as u64).sum() };
            // The median bin by a plain scan from bin 0.
            let b_med = (0..nb).find(|&b| 2 * below(b + 1) >= n).unwrap_or(nb.saturating_sub(1));
            let (e0, w) = (rng.uniform() * 1000.0 - 500.0, 0.5 + rng.uniform() * 8.0);
            let want = plain_hist_median_mad(&counts, e0, w).map(|r| (r, (b_med, below(b_med))));
            // Every start with its count below (scanning up or down); a start beyond the end, or
            // at bin 0 with a count, scans from bin 0.
            for s in 0..=nb {
                assert_eq!(hist_median_mad_from(&counts, n, (s, below(s)), e0, w), want, "trial {trial} start {s}");
            }
            assert_eq!(hist_median_mad_from(&counts, n, (0, n), e0, w), want, "trial {trial}");
            assert_eq!(hist_median_mad_from(&counts, n, (nb + 1, n), e0, w), want, "trial {trial}");
            assert_eq!(hist_median_mad(&counts, e0, w), want.map(|(r, _)| r), "trial {trial}");
            for guard_bins in [false, true] {
                let want = plain_hist_robust(&counts, e0, w, guard_bins);
                assert_eq!(hist_robust(&counts, n, e0, w, guard_bins), want, "trial {trial}");
                for s in [0, nb / 2, b_med, (b_med + 3).min(nb), b_med.saturating_sub(20), nb] {
                    assert_eq!(hist_robust_from(&counts, n, (s, below(s)), e0, w, guard_bins), want, "trial {trial} start {s}");
                }
            }
            if nb == CELL_BINS {
                let h = <&[u32; CELL_BINS]>::try_from(&counts[..]).unwrap();
                assert_eq!(count_below_centre(h) as u64, below(CELL_BINS / 2));
            }
        }
    }
}
