//! The local mesh of integer frames in one pass over the grid (paper 2.1, B and sigma where the
//! sky varies): cell bins fixed by a first level and the pixel-to-pixel noise, each sample counted
//! into its cell's histogram by a slot table. In: the frame; out: the cells' B and sigma and the
//! global values. Allocates nothing per frame, never panics; other frames take the general path.

use core::cell::Cell;

use super::global::SampleSummary;
use super::mesh::IntBins;
use crate::detect::histogram::{count_below_centre, hist_robust, hist_robust_from, selection_stats};
use crate::detect::{DetectStats, Detector, ImageView, Pixel, CELL_BINS, HIST_BINS, MAD_TO_SIGMA, MIN_GLOBAL_SAMPLES};

/// The slot of a sample in the cell bins by the slot table (a u8 slot indexes the 256 bins
/// without a bounds check). A sample that is no count (possible for f32 only) takes the slot of
/// a zero and clears `all`.
#[inline(always)]
fn slot_of<T: Pixel>(v: T, slot: &[u8; HIST_BINS], all: &mut bool) -> usize {
    let c = v.as_count();
    *all &= c.is_some();
    slot[(c.unwrap_or(0) & 0xFFFF) as usize] as usize
}

/// Count the first pixel of every `step` pixels of `src` (the last part may be shorter) into
/// the cell histogram `h` by the slot table (exact zeros to bin 0 with the lowest counts, see
/// [`Detector::estimate_local_integer`]). `STEP` > 0 fixes the step at compile time (a shift,
/// not a division, per call). False if a sample was no count (see [`Pixel::as_count`]).
#[inline(always)]
fn count_strided<T: Pixel, const STEP: usize>(src: &[T], step: usize, slot: &[u8; HIST_BINS], h: &mut [u32; CELL_BINS]) -> bool {
    let step = if STEP > 0 { STEP } else { step };
    let mut all = true;
    // The whole chunks, then the rest (`chunks` costs a length computation per sample).
    let mut chunks = src.chunks_exact(step);
    for c in &mut chunks {
        h[slot_of(c[0], slot, &mut all)] += 1;
    }
    if let Some(&v) = chunks.remainder().first() {
        h[slot_of(v, slot, &mut all)] += 1;
    }
    all
}

/// [`count_strided`] of two neighbouring cells' parts of a grid row, `a` into `ha` and `b` into
/// `hb`, their samples alternating (so that neighbours in one bin do not wait on each other's
/// increment), then the rest of the longer one.
#[inline(always)]
fn count_strided_pair<T: Pixel, const STEP: usize>(
    a: &[T],
    b: &[T],
    step: usize,
    slot: &[u8; HIST_BINS],
    ha: &mut [u32; CELL_BINS],
    hb: &mut [u32; CELL_BINS],
) -> bool {
    let step = if STEP > 0 { STEP } else { step };
    let mut all = true;
    let m = (a.len() / step).min(b.len() / step) * step;
    let ((a0, a1), (b0, b1)) = (a.split_at(m), b.split_at(m));
    for (x, y) in a0.chunks_exact(step).zip(b0.chunks_exact(step)) {
        let (i, j) = (slot_of(x[0], slot, &mut all), slot_of(y[0], slot, &mut all));
        ha[i] += 1;
        hb[j] += 1;
    }
    let rest_a = count_strided::<T, STEP>(a1, step, slot, ha);
    let rest_b = count_strided::<T, STEP>(b1, step, slot, hb);
    all && rest_a && rest_b
}

/// Pixels of one cell's part of a grid row on the fast path of the one-pass local background
/// (cells of this width sampled at step 4, the default geometry).
const CELL_ROW_PX: usize = 64;

/// [`count_strided_pair`] at step 4 of the whole rows of two neighbouring cells, CELL_ROW_PX
/// pixels each (the first pixel of each sampled): a fixed length, so that the loop unrolls with
/// no length arithmetic per cell.
// Out of line: inlined into the loop over the cells, every histogram address takes an extra add.
#[inline(never)]
fn count_cell_row_pair<T: Pixel>(
    src: &[T; 2 * CELL_ROW_PX],
    slot: &[u8; HIST_BINS],
    ha: &mut [u32; CELL_BINS],
    hb: &mut [u32; CELL_BINS],
) -> bool {
    let mut all = true;
    let (a, b) = src.split_at(CELL_ROW_PX);
    for k in 0..CELL_ROW_PX / 8 {
        let p = 8 * k;
        let (i, j) = (slot_of(a[p], slot, &mut all), slot_of(b[p], slot, &mut all));
        let (u, v) = (slot_of(a[p + 4], slot, &mut all), slot_of(b[p + 4], slot, &mut all));
        ha[i] += 1;
        hb[j] += 1;
        ha[u] += 1;
        hb[v] += 1;
    }
    all
}

/// [`count_cell_row_pair`] of a whole cell row `a` and the shorter part `b` of the cell after it
/// (at most CELL_ROW_PX pixels: the last cell of the row), its samples alternating with the
/// first ones of `a` as far as it reaches.
#[inline(never)]
fn count_cell_row_and_short<T: Pixel>(
    a: &[T; CELL_ROW_PX],
    b: &[T],
    slot: &[u8; HIST_BINS],
    ha: &mut [u32; CELL_BINS],
    hb: &mut [u32; CELL_BINS],
) -> bool {
    let mut all = true;
    for p in (0..CELL_ROW_PX).step_by(4) {
        let i = slot_of(a[p], slot, &mut all);
        ha[i] += 1;
        if let Some(&v) = b.get(p) {
            hb[slot_of(v, slot, &mut all)] += 1;
        }
    }
    all
}

/// The count of a sample; a sample that is no integer count (f32 frames only) sets `not_counts`,
/// which sends the frame to the general path, and stands in as 0, a value counted nowhere.
#[inline(always)]
fn count_code<T: Pixel>(v: T, not_counts: &Cell<bool>) -> u32 {
    match v.as_count() {
        Some(u) => u,
        None => {
            not_counts.set(true);
            0
        }
    }
}

/// Where the sampling grid lies in the frame: grid column `j` of grid row `i` is pixel
/// `(x_off + j step, y_off + i step)`.
#[derive(Debug, Clone, Copy)]
struct GridLayout {
    step: usize,
    x_off: usize,
    y_off: usize,
}

impl GridLayout {
    /// The samples of grid row `i` in grid columns `ja..jb`.
    #[inline(always)]
    fn row_part<'a, T: Pixel>(self, image: &ImageView<'a, T>, i: usize, (ja, jb): (usize, usize)) -> impl Iterator<Item = &'a T> {
        let row = image.row(self.y_off + i * self.step);
        row.get(self.x_off + ja * self.step..).unwrap_or(&[]).iter().step_by(self.step).take(jb - ja)
    }

    /// Exact zeros among the grid samples of the cell of grid rows `i0..i1` and columns `cols`.
    #[inline(always)]
    fn cell_zeros<T: Pixel>(self, image: &ImageView<'_, T>, (i0, i1): (usize, usize), cols: (usize, usize), not_counts: &Cell<bool>) -> u32 {
        let mut zc = 0u32;
        for i in i0..i1 {
            for &v in self.row_part(image, i, cols) {
                zc += (count_code(v, not_counts) == 0) as u32;
            }
        }
        zc
    }

    /// Robust (median, sigma) of the non-zero grid samples of a cell (as in
    /// [`GridLayout::cell_zeros`]) by exact selection, in the buffers `samples` and `work`.
    #[inline(always)]
    fn cell_selection<T: Pixel>(
        self,
        image: &ImageView<'_, T>,
        (i0, i1): (usize, usize),
        cols: (usize, usize),
        (samples, work): (&mut [f32], &mut [f32]),
        not_counts: &Cell<bool>,
    ) -> (f64, f64) {
        let mut k = 0;
        for i in i0..i1 {
            for &v in self.row_part(image, i, cols) {
                let u = count_code(v, not_counts);
                if let (true, Some(d)) = (u != 0, samples.get_mut(k)) {
                    *d = u as f32;
                    k += 1;
                }
            }
        }
        selection_stats(&samples[..k], &mut work[..k])
    }
}

impl Detector {
    /// Point the slot table at the cell bins `bins` (whole counts `w` wide). Below the bins'
    /// span every count takes bin 0, above it the last bin, whatever the bins: only the counts
    /// in the span of the previous or the new bins are rewritten (none for unchanged bins).
    fn set_bin_slots(&mut self, bins: IntBins, w: u64) {
        let key = (bins.base, w);
        let span = |(base, w): (i64, u64)| (base, base.saturating_add((CELL_BINS as i64).saturating_mul(w as i64)));
        let (lo, hi) = match self.bin_key {
            Some(old) if old == key => return,
            Some(old) => {
                let (a, b) = (span(old), span(key));
                (a.0.min(b.0), a.1.max(b.1))
            }
            None => (1, HIST_BINS as i64 - 1),
        };
        let top = HIST_BINS as i64 - 1;
        let (lo, hi) = (lo.clamp(1, top), hi.clamp(1, top));
        let (s0, s1) = span(key);
        let (mid_lo, mid_hi) = (s0.clamp(lo, hi + 1), s1.clamp(lo, hi + 1).max(s0.clamp(lo, hi + 1)));
        let (lo, mid_lo, mid_hi, hi) = (lo as usize, mid_lo as usize, mid_hi as usize, hi as usize);
        if let Some(t) = self.bin_slot.get_mut(lo..=hi) {
            let (below, rest) = t.split_at_mut(mid_lo - lo);
            let (inside, above) = rest.split_at_mut(mid_hi - mid_lo);
            below.fill(0);
            for (u, s) in inside.iter_mut().enumerate() {
                *s = bins.bin::<false>((mid_lo + u) as u32) as u8;
            }
            above.fill((CELL_BINS - 1) as u8);
        }
        self.bin_key = Some(key);
    }

    /// Every 4th grid sample of every 4th grid row into the counting histogram: (samples, zeros,
    /// smallest non-zero value, largest value, all samples counts). Zeros (and samples that are
    /// no count) go to bin 0 and are taken out after; the smallest value minus one, zeros
    /// wrapping to u32::MAX, stays in a register. When nothing is non-zero, vmin is 0.
    fn first_level_counts<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> (usize, usize, u32, u32, bool) {
        let (step, x_off, y_off) = (self.step, self.x_off, self.y_off);
        let hist = &mut *self.hist;
        let (mut min_m1, mut vmax, mut n, mut all) = (u32::MAX, 0u32, 0usize, true);
        for i in (0..self.n_sy).step_by(4) {
            let src = image.row(y_off + i * step).get(x_off..).unwrap_or(&[]);
            // The first pixel of each whole chunk of 4 steps, then of the rest.
            let chunks = src.chunks_exact(4 * step);
            let last = chunks.remainder().first().copied();
            n += chunks.len() + last.is_some() as usize;
            let mut add = |v: T| {
                let c = v.as_count();
                all &= c.is_some();
                let u = c.unwrap_or(0) & 0xFFFF;
                hist[u as usize] += 1;
                min_m1 = min_m1.min(u.wrapping_sub(1));
                vmax = vmax.max(u);
            };
            for c in chunks {
                add(c[0]);
            }
            if let Some(v) = last {
                add(v);
            }
        }
        let zeros = hist[0] as usize;
        hist[0] = 0;
        (n, zeros, min_m1.wrapping_add(1), vmax, all)
    }

    /// Absolute differences of grid columns 8k and 8k + 1 of every other grid row, both non-zero,
    /// into the counting histogram: (pairs, largest difference, all samples counts).
    fn neighbour_differences<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> (usize, u32, bool) {
        let (step, x_off, y_off) = (self.step, self.x_off, self.y_off);
        let hist = &mut *self.hist;
        let (mut nd, mut d_max, mut all) = (0usize, 0u32, true);
        for i in (0..self.n_sy).step_by(2) {
            let cols = image.row(y_off + i * step).get(x_off..).unwrap_or(&[]);
            // The first two samples of each whole chunk of 8 steps, then of the rest if it holds both.
            let chunks = cols.chunks_exact(8 * step);
            let rest = chunks.remainder();
            let mut add = |a: T, b: T| {
                let (a, b) = (a.as_count(), b.as_count());
                all &= a.is_some() && b.is_some();
                let (a, b) = (a.unwrap_or(0) & 0xFFFF, b.unwrap_or(0) & 0xFFFF);
                if a != 0 && b != 0 {
                    let d = a.abs_diff(b);
                    hist[d as usize] += 1;
                    d_max = d_max.max(d);
                    nd += 1;
                }
            };
            for c in chunks {
                add(c[0], c[step]);
            }
            if let (Some(&a), Some(&b)) = (rest.first(), rest.get(step)) {
                add(a, b);
            }
        }
        (nd, d_max, all)
    }

    /// `Local` background of a frame of integer counts (every u8/u16 frame, f32 frames holding
    /// integers) in one pass over the sampling grid, each sample counted straight into the
    /// histogram of its cell (see [`Detector::cell_stats`] for the bins) at the slot a table gives
    /// its count, mesh row by mesh row. The bins are centred on a first level from every fourth
    /// grid row and column; the global level and noise, which only the cells without local
    /// information take, come from the sum of the cell histograms. False when the grid holds too
    /// few non-zero samples or a sample that is no integer count: the general path then estimates
    /// the frame (densely, or by selection).
    pub(super) fn estimate_local_integer<T: Pixel>(&mut self, image: &ImageView<'_, T>, stats: &mut DetectStats) -> bool {
        // Any sample that is not an integer count (f32 frames) sends the frame to the general
        // path (see `count_code`).
        let not_counts = Cell::new(false);
        let Some((c0, s0, zeros_pre)) = self.first_level(image) else {
            return false;
        };
        let (e0, w) = self.choose_cell_bins(image, c0, s0, &not_counts);
        // The global level serves only the cells without local information (NaN below), which
        // need exact zeros (or fewer than 4 grid positions): the cells add their histograms to
        // the global one when the first level saw a zero, and otherwise the grid is counted again
        // in the rare frame that needs it.
        let sum_global = zeros_pre > 0 || self.small_cells;
        if sum_global {
            self.global_bins.fill(0);
        }
        let mut zeros = 0usize;
        let mut n_total = 0usize;
        // Leading cells whose row parts are whole CELL_ROW_PX-pixel pieces of the row at step 4
        // (cell k from pixel k CELL_ROW_PX on): counted two by two by the fixed-length loop.
        let per_cell = CELL_ROW_PX / 4;
        let n_fast = if self.step == 4 {
            self.mesh_col_start.iter().skip(1).enumerate().take_while(|&(k, &s)| s == (k + 1) * per_cell).count()
        } else {
            0
        };
        let mut any_nan = false;
        for cy in 0..self.n_my {
            self.count_mesh_row(image, cy, n_fast, &not_counts);
            let (row_zeros, row_total, row_nan) = self.mesh_row_stats(image, cy, (e0, w), sum_global, &not_counts);
            zeros += row_zeros;
            n_total += row_total;
            any_nan |= row_nan;
        }
        let n_valid = n_total - zeros;
        if n_valid < MIN_GLOBAL_SAMPLES || not_counts.get() {
            return false;
        }
        if any_nan {
            self.global_for_empty_cells(image, (zeros, n_valid), sum_global, (e0, w), (c0, s0));
        }
        self.median_filter_mesh();
        let total = n_total;
        stats.zero_fraction = if total > 0 { zeros as f64 / total as f64 } else { 0.0 };
        let (b_med, s_med) = self.mesh_medians();
        if !any_nan {
            // No cell needed the global level: the mesh's medians stand for it.
            self.bg = b_med;
            self.sigma = s_med;
        }
        stats.background = b_med / self.saturation;
        stats.noise = s_med / self.saturation;
        true
    }

    /// The first level of the one-pass local background: (level, sigma) of a sparse subsample
    /// (every fourth grid row and column, see [`Detector::first_level_counts`]) by the counting
    /// histogram, left cleared, and the subsample's exact zeros. `None` when it holds too few
    /// non-zero samples or a sample that is no count.
    #[inline(always)]
    fn first_level<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> Option<(f64, f64, usize)> {
        // A sparse subsample into the counting histogram.
        let mut pre = SampleSummary::new();
        let (n_pre, zeros_pre, vmin, vmax, pre_counts) = self.first_level_counts(image);
        pre.zeros = zeros_pre;
        pre.n = n_pre - zeros_pre;
        if pre.n < MIN_GLOBAL_SAMPLES || !pre_counts {
            self.clear_hist_range(vmin, vmax);
            return None;
        }
        for b in vmin >> 8..=vmax >> 8 {
            self.coarse[b as usize] = self.hist[(b as usize) << 8..((b as usize) << 8) + 256].iter().sum();
        }
        pre.min = vmin as f32;
        pre.max = vmax as f32;
        pre.in_hist = true;
        let (c0, s0) = self.integer_stats(&pre);
        self.clear_hist();
        Some((c0, s0, zeros_pre))
    }

    /// The cell bins of the one-pass local background, whole counts a quarter of the
    /// pixel-to-pixel noise wide, centred on the first level `c0` (`s0` its sigma, the width's
    /// fallback), with the slot table pointed at them: (lower edge e0, width w).
    #[inline(always)]
    fn choose_cell_bins<T: Pixel>(&mut self, image: &ImageView<'_, T>, c0: f64, s0: f64, not_counts: &Cell<bool>) -> (f64, f64) {
        // Bin width from the pixel-to-pixel noise (differences of horizontal grid neighbours,
        // every 8th pair of every other grid row): the global sigma also holds the large-scale
        // structure a mesh is there to follow.
        // The differences are counts too: their median from the counting histogram (the same
        // upper median a selection gives).
        let (nd, d_max, diff_counts) = self.neighbour_differences(image);
        if !diff_counts {
            not_counts.set(true);
        }
        let mut d_med = 0u32;
        let mut below = 0usize;
        for (d, &c) in self.hist.iter().enumerate().take(d_max as usize + 1) {
            below += c as usize;
            if below > nd / 2 {
                d_med = d as u32;
                break;
            }
        }
        self.clear_hist_range(0, d_max);
        let noise = if nd >= 16 {
            MAD_TO_SIGMA * d_med as f64 * core::f64::consts::FRAC_1_SQRT_2
        } else {
            s0
        };
        let noise = if noise > 0.0 { noise } else { s0 };
        let w = (noise / 4.0).round().max(1.0);
        let centre = c0.round();
        let e0 = centre - (CELL_BINS / 2) as f64 * w - 0.5;
        let w_int = w as u64;
        let base_int = (e0 + 0.5) as i64;
        let m_int = (1u64 << 24).div_ceil(w_int.max(1));
        let int_max = (CELL_BINS as i64) * (w_int as i64);
        self.set_bin_slots(IntBins { base: base_int, int_max, m: m_int }, w_int);
        (e0, w)
    }

    /// Count the grid rows of mesh row `cy` into the cells' histograms (`band_hist`, one per cell),
    /// each sample at its slot; the first `n_fast` cells by the fixed-length loops (see
    /// [`count_cell_row_pair`]). A sample that is no count sets `not_counts`.
    #[inline(always)]
    fn count_mesh_row<T: Pixel>(&mut self, image: &ImageView<'_, T>, cy: usize, n_fast: usize, not_counts: &Cell<bool>) {
        let (step, x_off, y_off) = (self.step, self.x_off, self.y_off);
        let Self { band_hist, mesh_col_start, mesh_row_start, bin_slot, .. } = self;
        let slot: &[u8; HIST_BINS] = bin_slot;
        let per_cell = CELL_ROW_PX / 4;
        let (i0, i1) = (mesh_row_start[cy], mesh_row_start[cy + 1]);
        // The cells of the mesh row, one histogram each, counted two cells at a time (their
        // samples alternating, so that neighbours in one bin do not wait on each other's
        // increment).
        for i in i0..i1 {
            let row = image.row(y_off + i * step);
            // The cells' samples are consecutive along the row.
            let mut rest = row.get(x_off..).unwrap_or(&[]);
            let n_pieces = n_fast.min(rest.len() / CELL_ROW_PX);
            let n_pairs = n_pieces / 2;
            let (pieces, tail) = rest.split_at(n_pairs * 2 * CELL_ROW_PX);
            rest = tail;
            let (fast, mut slow) = band_hist.split_at_mut(2 * n_pairs);
            for (hh, piece) in fast.chunks_exact_mut(2).zip(pieces.chunks_exact(2 * CELL_ROW_PX)) {
                let ([ha, hb], Ok(piece)) = (hh, <&[T; 2 * CELL_ROW_PX]>::try_from(piece)) else { continue };
                if !count_cell_row_pair(piece, slot, ha, hb) {
                    not_counts.set(true);
                }
            }
            // A cell's part of the row: `n` samples (the last cell's part may end early).
            let mut cols = mesh_col_start.get(2 * n_pairs..).unwrap_or(&[]);
            let mut take = |n: usize| {
                let (src, r) = rest.split_at((n * step).min(rest.len()));
                rest = r;
                src
            };
            // An odd whole piece left, with the cell after it (the last, shorter one in the
            // default geometry) by the fixed-length loop too.
            if let ([ha, hb, ..], &[_, c1, c2, ..]) = (&mut *slow, cols) {
                if n_pieces % 2 == 1 && c2 - c1 <= per_cell {
                    let a = take(per_cell);
                    let b = take(c2 - c1);
                    if let Ok(a) = <&[T; CELL_ROW_PX]>::try_from(a) {
                        if !count_cell_row_and_short(a, b, slot, ha, hb) {
                            not_counts.set(true);
                        }
                    }
                    slow = &mut slow[2..];
                    cols = &cols[2..];
                }
            }
            let mut pairs = slow.chunks_exact_mut(2);
            for (hh, c) in (&mut pairs).zip(cols.windows(3).step_by(2)) {
                let [ha, hb] = hh else { continue };
                let (a, b) = (take(c[1] - c[0]), take(c[2] - c[1]));
                let all_counts = if step == 4 {
                    count_strided_pair::<T, 4>(a, b, step, slot, ha, hb)
                } else {
                    count_strided_pair::<T, 0>(a, b, step, slot, ha, hb)
                };
                if !all_counts {
                    not_counts.set(true);
                }
            }
            if let ([h], [.., c0, c1]) = (pairs.into_remainder(), cols) {
                let a = take(c1 - c0);
                if !count_strided::<T, 0>(a, step, slot, h) {
                    not_counts.set(true);
                }
            }
        }
    }

    /// B and sigma of the cells of mesh row `cy` from their histograms (the bins `(e0, w)`), NaN
    /// for a cell without local information; the histograms are emptied for the next mesh row
    /// (into the global one with `sum_global`). Returns the row's (exact zeros, grid positions,
    /// any NaN cell).
    #[inline(always)]
    fn mesh_row_stats<T: Pixel>(
        &mut self,
        image: &ImageView<'_, T>,
        cy: usize,
        (e0, w): (f64, f64),
        sum_global: bool,
        not_counts: &Cell<bool>,
    ) -> (usize, usize, bool) {
        let (layout, n_mx) = (GridLayout { step: self.step, x_off: self.x_off, y_off: self.y_off }, self.n_mx);
        let Self { band_hist, global_bins, mesh_col_start, mesh_row_start, cell_bg, cell_sigma, cell_cap, samples, work, .. } = self;
        let (i0, i1) = (mesh_row_start[cy], mesh_row_start[cy + 1]);
        let (mut zeros, mut n_total, mut any_nan) = (0usize, 0usize, false);
        for (cx, counts) in band_hist.iter_mut().enumerate().take(n_mx) {
            let c = cy * n_mx + cx;
            let cap = cell_cap.get(c).copied().unwrap_or(0);
            // Every sample is counted in some bin (zeros and counts below the bins in bin 0,
            // counts above in the last): the cell holds all its grid positions.
            debug_assert_eq!(counts.iter().map(|&k| k as usize).sum::<usize>(), cap);
            let mut fill = cap;
            let mut below_centre = count_below_centre(counts) as u64;
            if counts[0] > 0 {
                // Bin 0 holds the exact zeros too (a slot of their own would cost a bounds
                // check per sample): rare outside ROI frames, so they are counted here.
                let cols = (mesh_col_start[cx], mesh_col_start[cx + 1]);
                let zc = layout.cell_zeros(image, (i0, i1), cols, not_counts).min(counts[0]);
                counts[0] -= zc;
                fill -= zc as usize;
                below_centre -= zc as u64;
            }
            n_total += cap;
            zeros += cap - fill;
            // NaN marks a cell without local information (mostly exact zeros outside ROI
            // windows): it takes the global values below. A cell whose estimate reaches the
            // histogram's ends (far from the first level) is measured by exact selection.
            // The median scan starts at the centre bin, up or down.
            let (m, sd) = if fill < (cap / 2).clamp(4, 16) {
                any_nan = true;
                (f64::NAN, f64::NAN)
            } else {
                match hist_robust_from(&counts[..], fill as u64, (CELL_BINS / 2, below_centre), e0, w, true) {
                    Some(r) => r,
                    None => {
                        let cols = (mesh_col_start[cx], mesh_col_start[cx + 1]);
                        layout.cell_selection(image, (i0, i1), cols, (samples, work), not_counts)
                    }
                }
            };
            if let (Some(b), Some(sg)) = (cell_bg.get_mut(c), cell_sigma.get_mut(c)) {
                *b = m;
                *sg = sd.max(0.0);
                if m.is_nan() {
                    *sg = f64::NAN;
                }
            }
            // Emptied for the next mesh row (and frame).
            if sum_global {
                for (g, k) in global_bins.iter_mut().zip(counts.iter_mut()) {
                    *g += *k;
                    *k = 0;
                }
            } else {
                counts.fill(0);
            }
        }
        (zeros, n_total, any_nan)
    }

    /// The global level and noise, which the cells without local information (NaN) take: the
    /// two-pass estimate over all cells' samples (`zeros` exact zeros, `n_valid` others), the
    /// grid counted again first unless the cells added theirs up (`sum_global`); the first
    /// level `(c0, s0)` if it fails.
    #[inline(always)]
    fn global_for_empty_cells<T: Pixel>(
        &mut self,
        image: &ImageView<'_, T>,
        (zeros, n_valid): (usize, usize),
        sum_global: bool,
        (e0, w): (f64, f64),
        (c0, s0): (f64, f64),
    ) {
        if !sum_global {
            self.count_global(image, u32::try_from(zeros).unwrap_or(u32::MAX));
        }
        // The same two-pass estimate as a cell's, over all cells' samples.
        let (bg, sigma) = hist_robust(&self.global_bins, n_valid as u64, e0, w, true).unwrap_or((c0, s0));
        self.bg = if bg.is_finite() { bg } else { 0.0 };
        self.sigma = if sigma.is_finite() { sigma.max(0.0) } else { 0.0 };
        for (b, sg) in self.cell_bg.iter_mut().zip(self.cell_sigma.iter_mut()) {
            if b.is_nan() {
                *b = bg;
                *sg = sigma;
            }
        }
    }

    /// The global histogram of the one-pass local background counted from the grid (for a
    /// frame whose cells did not add theirs up): every sample by the slot table, then the
    /// frame's `zeros` (exact zeros, in bin 0) taken out.
    fn count_global<T: Pixel>(&mut self, image: &ImageView<'_, T>, zeros: u32) {
        let (step, x_off, y_off, n_sx) = (self.step, self.x_off, self.y_off, self.n_sx);
        let Ok(global) = <&mut [u32; CELL_BINS]>::try_from(self.global_bins.as_mut_slice()) else { return };
        global.fill(0);
        for i in 0..self.n_sy {
            let src = image.row(y_off + i * step).get(x_off..).unwrap_or(&[]);
            let src = src.get(..(n_sx * step).min(src.len())).unwrap_or(&[]);
            count_strided::<T, 0>(src, step, &self.bin_slot, global);
        }
        global[0] = global[0].saturating_sub(zeros);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::histogram::median_f64;
    use crate::detect::histogram::plain::plain_hist_robust;
    use crate::detect::testutil::{frame, to_u16};
    use crate::detect::{DetectCapacity, DetectConfig};
    use crate::testutil::Rng;

    /// `n` stars (x, y, flux) spread over a 752 x 580 frame.
    fn vbs_stars(rng: &mut Rng, n: usize) -> Vec<(f64, f64, f64)> {
        (0..n).map(|_| (rng.uniform() * 752.0, rng.uniform() * 580.0, 800.0 + rng.uniform() * 6000.0)).collect()
    }

    #[test]
    fn test_detector_reused_over_changing_backgrounds_equals_a_fresh_one() {
        // The local background keeps its sample slot table from frame to frame and rewrites it
        // only where the bins move: a level or noise change between frames must give exactly what
        // a new detector gives (unit and wider bins, a gradient, a pedestal near saturation).
        let mut rng = Rng(11);
        let stars = vbs_stars(&mut rng, 60);
        let mut det =
            Detector::new(DetectConfig::default(), 752, 580, 4095.0, DetectCapacity::default()).unwrap();
        let (mut out, mut fresh_out) = (Vec::with_capacity(1024), Vec::with_capacity(1024));
        let scenes: [(f64, f64, f64); 6] =
            [(150.0, 3.0, 0.0), (2000.0, 30.0, 0.0), (90.0, 4.0, 0.5), (150.0, 3.0, 0.0), (3500.0, 12.0, -1.0), (400.0, 80.0, 0.0)];
        for (k, &(level, noise, slope)) in scenes.iter().enumerate() {
            let img = to_u16(&frame(&mut rng, |x, _| level + slope * x, noise, &stars), 4095.0);
            let view = ImageView::new(&img, 752, 580, 752).unwrap();
            let s = det.detect(&view, &mut out).unwrap();
            let mut fresh =
                Detector::new(DetectConfig::default(), 752, 580, 4095.0, DetectCapacity::default()).unwrap();
            let s_fresh = fresh.detect(&view, &mut fresh_out).unwrap();
            assert!(!fresh_out.is_empty(), "scene {k} has clusters");
            assert_eq!(out, fresh_out, "scene {k}");
            assert_eq!(s, s_fresh, "scene {k}");
            for (x, y) in [(10.0, 10.0), (376.0, 290.0), (700.0, 560.0)] {
                assert_eq!(det.background_at(x, y), fresh.background_at(x, y), "scene {k} at ({x}, {y})");
            }
        }
    }

    #[test]
    fn test_first_level_and_neighbour_differences_equal_plain_strided_loops() {
        // Chunked strides against `step_by` and indexed pairs, over widths and steps that leave
        // every kind of row end (no rest, a rest with one sample of a pair or with both).
        let mut rng = Rng(31);
        for &(w, h, sample_step) in &[(752, 580, 4), (97, 61, 3), (130, 40, 4), (33, 29, 1), (70, 50, 7), (5, 5, 2), (200, 9, 16)] {
            let img: Vec<u16> = (0..w * h)
                .map(|_| if rng.uniform() < 0.1 { 0 } else { (rng.uniform() * 3000.0) as u16 })
                .collect();
            let view = ImageView::new(&img, w, h, w).unwrap();
            let config = DetectConfig { sample_step, ..DetectConfig::default() };
            let mut det = Detector::new(config, w, h, 4095.0, DetectCapacity::default()).unwrap();
            let (step, x_off, y_off, n_sx, n_sy) = (det.step, det.x_off, det.y_off, det.n_sx, det.n_sy);
            let at = |i: usize, j: usize| img[(y_off + i * step) * w + x_off + j * step] as u32;
            // Plain first level.
            let mut want = vec![0u32; HIST_BINS];
            let (mut n, mut zeros, mut vmin, mut vmax) = (0, 0, u32::MAX, 0u32);
            for i in (0..n_sy).step_by(4) {
                for j in (0..n_sx).step_by(4) {
                    let u = at(i, j);
                    n += 1;
                    if u == 0 {
                        zeros += 1;
                    } else {
                        want[u as usize] += 1;
                        vmin = vmin.min(u);
                        vmax = vmax.max(u);
                    }
                }
            }
            let (gn, gzeros, gvmin, gvmax, all) = det.first_level_counts(&view);
            assert!(all);
            assert_eq!((gn, gzeros, gvmax), (n, zeros, vmax), "{w}x{h} step {sample_step}");
            if gn > gzeros {
                assert_eq!(gvmin, vmin, "{w}x{h} step {sample_step}");
            }
            assert!(det.hist[..] == want[..], "{w}x{h} step {sample_step}");
            det.hist.fill(0);
            // Plain neighbour differences.
            let mut want = vec![0u32; HIST_BINS];
            let (mut nd, mut d_max) = (0, 0u32);
            for i in (0..n_sy).step_by(2) {
                for j in (0..n_sx.saturating_sub(1)).step_by(8) {
                    let (a, b) = (at(i, j), at(i, j + 1));
                    if a != 0 && b != 0 {
                        want[a.abs_diff(b) as usize] += 1;
                        d_max = d_max.max(a.abs_diff(b));
                        nd += 1;
                    }
                }
            }
            let (gnd, gd_max, all) = det.neighbour_differences(&view);
            assert!(all);
            assert_eq!((gnd, gd_max), (nd, d_max), "{w}x{h} step {sample_step}");
            assert!(det.hist[..] == want[..], "{w}x{h} step {sample_step}");
        }
    }

    /// Per bin, how many of the first pixels of every `step` pixels of `src` the slot table puts
    /// there, counted one by one.
    fn plain_strided_counts<T: Pixel>(src: &[T], step: usize, slot: &[u8; HIST_BINS]) -> Vec<u32> {
        let mut h = vec![0u32; CELL_BINS];
        for v in src.iter().step_by(step) {
            h[slot[(v.as_count().unwrap_or(0) & 0xFFFF) as usize] as usize] += 1;
        }
        h
    }

    #[test]
    fn test_fixed_length_and_paired_cell_row_counts_equal_strided_counting() {
        let mut rng = Rng(57);
        let mut slot = [0u8; HIST_BINS];
        for s in slot.iter_mut() {
            *s = (rng.uniform() * CELL_BINS as f64) as u8;
        }
        let with = |h: &[u32; CELL_BINS], k: usize, plain: Vec<u32>| -> bool {
            h.iter().enumerate().all(|(b, &c)| c == plain[b] + if b == k { 3 } else { 0 })
        };
        for trial in 0..200 {
            let px: Vec<u16> = (0..2 * CELL_ROW_PX).map(|_| (rng.uniform() * 65536.0) as u16).collect();
            let (a, b) = px.split_at(CELL_ROW_PX);
            let k = trial % CELL_BINS;
            // Two whole cell rows, counted onto histograms that already hold counts.
            let (mut ha, mut hb) = ([0u32; CELL_BINS], [0u32; CELL_BINS]);
            (ha[k], hb[k]) = (3, 3);
            assert!(count_cell_row_pair(<&[u16; 2 * CELL_ROW_PX]>::try_from(&px[..]).unwrap(), &slot, &mut ha, &mut hb));
            assert!(with(&ha, k, plain_strided_counts(a, 4, &slot)) && with(&hb, k, plain_strided_counts(b, 4, &slot)), "trial {trial}");
            // A whole cell row and a shorter one after it (any length up to a whole one).
            let short = &b[..trial % (CELL_ROW_PX + 1)];
            let (mut ha, mut hb) = ([0u32; CELL_BINS], [0u32; CELL_BINS]);
            (ha[k], hb[k]) = (3, 3);
            assert!(count_cell_row_and_short(<&[u16; CELL_ROW_PX]>::try_from(a).unwrap(), short, &slot, &mut ha, &mut hb));
            assert!(with(&ha, k, plain_strided_counts(a, 4, &slot)) && with(&hb, k, plain_strided_counts(short, 4, &slot)), "trial {trial}");
            // Two parts of any lengths at any step, paired and alone.
            let step = 1 + trial % 7;
            let (la, lb) = ((rng.uniform() * 129.0) as usize, (rng.uniform() * 129.0) as usize);
            let (pa, pb) = (&px[..la], &px[2 * CELL_ROW_PX - lb..]);
            let (mut ha, mut hb) = ([0u32; CELL_BINS], [0u32; CELL_BINS]);
            (ha[k], hb[k]) = (3, 3);
            assert!(count_strided_pair::<u16, 0>(pa, pb, step, &slot, &mut ha, &mut hb));
            assert!(with(&ha, k, plain_strided_counts(pa, step, &slot)) && with(&hb, k, plain_strided_counts(pb, step, &slot)), "trial {trial}");
            if step == 4 {
                let (mut wa, mut wb) = ([0u32; CELL_BINS], [0u32; CELL_BINS]);
                (wa[k], wb[k]) = (3, 3);
                assert!(count_strided_pair::<u16, 4>(pa, pb, step, &slot, &mut wa, &mut wb));
                assert!(wa == ha && wb == hb, "trial {trial}");
            }
            let mut h = [0u32; CELL_BINS];
            h[k] = 3;
            assert!(count_strided::<u16, 0>(pa, step, &slot, &mut h));
            assert!(with(&h, k, plain_strided_counts(pa, step, &slot)), "trial {trial}");
            // A value that is no count is reported (and counted as a zero).
            let mut pf: Vec<f32> = px.iter().map(|&v| v as f32).collect();
            pf[4 * (trial % 32)] = 0.5;
            let (fa, fb) = pf.split_at(CELL_ROW_PX);
            let (mut ha, mut hb) = ([0u32; CELL_BINS], [0u32; CELL_BINS]);
            assert!(!count_cell_row_pair(<&[f32; 2 * CELL_ROW_PX]>::try_from(&pf[..]).unwrap(), &slot, &mut ha, &mut hb));
            assert!(with(&ha, CELL_BINS, plain_strided_counts(fa, 4, &slot)) && with(&hb, CELL_BINS, plain_strided_counts(fb, 4, &slot)));
            let fa = <&[f32; CELL_ROW_PX]>::try_from(fa).unwrap();
            assert!(!count_cell_row_and_short(fa, fb, &slot, &mut ha, &mut hb));
            assert!(!count_strided_pair::<f32, 4>(fa, fb, 4, &slot, &mut ha, &mut hb));
        }
    }

    /// The one-pass local background recomputed plainly from the grid of a frame of row stride
    /// `stride`, in the bins the detector chose: each cell's non-zero samples counted one by one,
    /// the plain robust estimates, NaN cells to the global values, the same median filter.
    /// (cell B, cell sigma, B, sigma, zero fraction, whether a cell took B)
    fn plain_local_background(det: &Detector, img: &[u16], stride: usize) -> (Vec<f64>, Vec<f64>, f64, f64, f64, bool) {
        let (base, w) = det.bin_key.expect("one-pass bins");
        let bins = IntBins { base, int_max: CELL_BINS as i64 * w as i64, m: (1u64 << 24).div_ceil(w) };
        let (e0, wf) = (base as f64 - 0.5, w as f64);
        let mut global = [0u32; CELL_BINS];
        let mut n_valid = 0u64;
        let (mut cell_bg, mut cell_sigma) = (Vec::new(), Vec::new());
        for cy in 0..det.n_my {
            for cx in 0..det.n_mx {
                let mut counts = [0u32; CELL_BINS];
                let mut vals = Vec::new();
                for i in det.mesh_row_start[cy]..det.mesh_row_start[cy + 1] {
                    for j in det.mesh_col_start[cx]..det.mesh_col_start[cx + 1] {
                        let u = img[(det.y_off + i * det.step) * stride + det.x_off + j * det.step] as u32;
                        if u != 0 {
                            counts[bins.bin::<false>(u)] += 1;
                            vals.push(u as f32);
                        }
                    }
                }
                for (g, &c) in global.iter_mut().zip(counts.iter()) {
                    *g += c;
                }
                n_valid += vals.len() as u64;
                let (m, sd) = if vals.len() < (det.cell_cap[cy * det.n_mx + cx] / 2).clamp(4, 16) {
                    (f64::NAN, f64::NAN)
                } else {
                    plain_hist_robust(&counts, e0, wf, true).unwrap_or_else(|| selection_stats(&vals, &mut vals.clone()))
                };
                cell_bg.push(m);
                cell_sigma.push(if m.is_nan() { f64::NAN } else { sd.max(0.0) });
            }
        }
        let (bg, sigma) = plain_hist_robust(&global, e0, wf, true).expect("global estimate");
        let any_nan = cell_bg.iter().any(|b| b.is_nan());
        let mut filtered = det.clone();
        for (b, s) in cell_bg.iter_mut().zip(cell_sigma.iter_mut()) {
            if b.is_nan() {
                (*b, *s) = (bg, sigma);
            }
        }
        filtered.cell_bg = cell_bg;
        filtered.cell_sigma = cell_sigma;
        filtered.median_filter_mesh();
        let total: usize = det.cell_cap.iter().sum();
        let zero_fraction = (total - n_valid as usize) as f64 / total as f64;
        (filtered.cell_bg, filtered.cell_sigma, bg, sigma.max(0.0), zero_fraction, any_nan)
    }

    #[test]
    fn test_one_pass_local_background_equals_plain_counting_with_zeros_and_low_values() {
        // Exact zeros share bin 0 with the lowest counts in the one-pass histograms and are taken
        // out per cell afterwards: frames with zero regions (ROI-like, cell edges inside them),
        // with zeros only where the first level does not look (the global histogram counted
        // again), counts below the bins next to them, and none, each as u16 and as f32 holding
        // integers; and a frame whose last column of cells holds no grid position.
        #[derive(Clone, Copy, PartialEq)]
        enum Zeros {
            None,
            Band,
            Hidden,
        }
        let mut rng = Rng(23);
        let stars = vbs_stars(&mut rng, 40);
        let scenes = [
            (2000.0, 4.0, Zeros::Band, true, 752),
            (90.0, 4.0, Zeros::Band, false, 752),
            (1500.0, 20.0, Zeros::None, false, 752),
            (2500.0, 3.0, Zeros::None, true, 752),
            (300.0, 4.0, Zeros::Hidden, false, 752),
            (800.0, 5.0, Zeros::None, false, 705),
        ];
        for (k, &(level, noise, zeros, low, width)) in scenes.iter().enumerate() {
            let mut img = to_u16(&frame(&mut rng, |_, _| level, noise, &stars), 4095.0);
            for y in 0..580 {
                for x in 0..752 {
                    let v = &mut img[y * 752 + x];
                    if zeros == Zeros::Band && (x < 150 || (y >= 400 && x >= 600)) {
                        *v = 0;
                    }
                    // The grid positions of the top right cell but the first level's (every
                    // fourth grid row and column): too few left for a local estimate.
                    let first_level = x % 16 == 2 && y % 16 == 2;
                    if zeros == Zeros::Hidden && x % 4 == 2 && y % 4 == 2 && x >= 704 && y < 64 && !first_level {
                        *v = 0;
                    }
                    // Counts far below the bins (in bin 0), some next to zeros, some in cells with none.
                    if low && (150..330).contains(&x) && (200..330).contains(&y) && rng.uniform() < 0.3 {
                        *v = 1 + (rng.uniform() * 60.0) as u16;
                    }
                    if low && (120..150).contains(&x) && (100..140).contains(&y) && rng.uniform() < 0.5 {
                        *v = 7;
                    }
                }
            }
            let img_f: Vec<f32> = img.iter().map(|&v| v as f32).collect();
            for as_f32 in [false, true] {
                let mut det =
                    Detector::new(DetectConfig::default(), width, 580, 4095.0, DetectCapacity::default()).unwrap();
                assert!(det.local);
                assert_eq!(det.small_cells, width == 705);
                let view = ImageView::new(&img, width, 580, 752).unwrap();
                if zeros == Zeros::Hidden {
                    let (_, first_level_zeros, vmin, vmax, _) = det.first_level_counts(&view);
                    det.clear_hist_range(vmin, vmax);
                    assert_eq!(first_level_zeros, 0);
                }
                let mut stats = DetectStats::default();
                let one_pass = if as_f32 {
                    det.estimate_local_integer(&ImageView::new(&img_f, width, 580, 752).unwrap(), &mut stats)
                } else {
                    det.estimate_local_integer(&view, &mut stats)
                };
                assert!(one_pass, "scene {k}");
                let (cell_bg, cell_sigma, bg, sigma, zero_fraction, any_nan) = plain_local_background(&det, &img, 752);
                assert_eq!(any_nan, zeros != Zeros::None || width == 705, "scene {k}");
                assert_eq!(stats.zero_fraction, zero_fraction, "scene {k} f32 {as_f32}");
                assert_eq!(det.cell_bg, cell_bg, "scene {k} f32 {as_f32}");
                assert_eq!(det.cell_sigma, cell_sigma, "scene {k} f32 {as_f32}");
                // The global level where a cell took it, else the mesh's medians.
                let median = |v: &[f64]| median_f64(&mut v.to_vec());
                let want = if any_nan { (bg, sigma) } else { (median(&cell_bg), median(&cell_sigma)) };
                assert_eq!((det.bg, det.sigma), want, "scene {k} f32 {as_f32}");
                assert!(det.band_hist.iter().all(|h| h.iter().all(|&c| c == 0)), "the cell histograms are left empty");
            }
        }
    }
}
