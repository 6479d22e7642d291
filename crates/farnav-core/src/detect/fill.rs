//! Hysteresis and labelling in one (paper 2.1: an 8-connected set of pixels with `I > I1` holding
//! one with `I > I2`): an iterative scanline flood fill from each seed not yet in a cluster. In:
//! the frame, the tiles' keys, the seed masks; out: moment records in raster order. Never
//! allocates (capacities fixed at construction), recurses or panics: a full capacity is a flag.

use super::moments::{accumulate_run, int_saturation, Acc, IntSums};
use super::threshold::TileKeys;
use super::{flags, Detector, ImageView, Pixel, BLOCK, NONE, SEED_LAG};

/// A run waiting in a fill: the whole stretch `x0..x1` of row `y` above the low threshold, with
/// the run it was found next to (`from_y` row, columns `px0..px1`; `from_y` NONE for the seed's).
#[derive(Debug, Clone, Copy)]
pub(super) struct Pending {
    x0: u32,
    x1: u32,
    y: u32,
    from_y: u32,
    px0: u32,
    px1: u32,
}

/// Exact zeros among the 8-neighbours of the run `[x0, x1)` of row `y`.
// Cold: with `zero_below` (the common case) the fill calls it only at a cut; inlined, it takes
// registers from the fill's loop.
#[cold]
#[inline(never)]
fn zeros_around<T: Pixel>(image: &ImageView<'_, T>, x0: usize, x1: usize, y: usize) -> bool {
    let (w, h) = (image.width, image.height);
    let is_zero = |row: &[T], x: usize| row.get(x).is_some_and(|v| v.is_zero());
    let row = image.row(y);
    let (xa, xb) = (x0.saturating_sub(1), (x1 + 1).min(w));
    let mut zero = (x0 > 0 && is_zero(row, x0 - 1)) | (x1 < w && is_zero(row, x1));
    let any_zero = |r: &[T]| r.get(xa..xb).unwrap_or(&[]).iter().fold(false, |z, v| z | v.is_zero());
    if y > 0 {
        zero |= any_zero(image.row(y - 1));
    }
    if y + 1 < h {
        zero |= any_zero(image.row(y + 1));
    }
    zero
}

/// Pixel `v` is above the low threshold of `tile`.
#[inline(always)]
fn above_low<T: Pixel>(v: T, tile: &TileKeys) -> bool {
    if T::IS_INTEGER {
        v.to_bits32() >= tile.lo_int
    } else {
        tile.lo_on && v >= T::from_bits32(tile.lo)
    }
}

impl Detector {
    /// Clusters by seeded fill. The rows are scanned for pixels above the high threshold of their
    /// tile (a block of BLOCK pixels with none costs one vectorised test); each such pixel not yet
    /// in a cluster seeds a scanline fill of its 8-connected set of pixels above the low threshold
    /// of their tiles, whose moments are accumulated run by run. Hysteresis is the seeding itself:
    /// a set without a pixel above the high threshold is never entered, so the noise above the
    /// low threshold costs nothing beyond the scan. Leaves in `accs` the clusters of at least
    /// `min_pixels` pixels in raster order of their first pixel. Returns true on run overflow
    /// (more runs, pending seeds or clusters than `max_runs`): the cluster being filled is
    /// flagged PARTIAL and labelling stops there.
    pub(super) fn label<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> bool {
        self.accs.clear();
        let max_runs = self.capacity.max_runs.min(self.stack.capacity()).min(self.accs.capacity());
        let h = self.height;
        let bpr = self.width.div_ceil(BLOCK);
        let mut n_runs = 0usize;
        let mut overflow = false;
        let int_sat = int_saturation::<T>(self.width, h, self.saturation);
        let zero = T::from_bits32(0);
        let zero_below = self.tile_keys.iter().all(|k| !(k.lo_on && zero >= T::from_bits32(k.lo)));
        // Seeds wait SEED_LAG rows before their fill, so that the rows a fill walks into have
        // been read by the scan already (filling at once misses the cache on every new row).
        for y in 0..h + SEED_LAG - 1 {
            if y < h {
                let any = self.scan_seeds(image.row(y), y);
                if let Some(a) = self.seed_any.get_mut(y % SEED_LAG) {
                    *a = any;
                }
            }
            if overflow || y + 1 < SEED_LAG {
                continue;
            }
            let yf = y + 1 - SEED_LAG;
            if !self.seed_any.get(yf % SEED_LAG).copied().unwrap_or(false) {
                continue;
            }
            let slot = (yf % SEED_LAG) * bpr;
            for bi in 0..bpr {
                // A block is one word of marks (BLOCK = 64): seeds already in a cluster, by fills
                // from above or from this block, drop out as a whole.
                let marks_at = yf * self.visited_wpr + bi;
                let marked = |v: &[u64]| v.get(marks_at).copied().unwrap_or(!0);
                let mut seeds = self.seed_ring.get(slot + bi).copied().unwrap_or(0) & !marked(&self.visited);
                for _ in 0..BLOCK {
                    if seeds == 0 {
                        break;
                    }
                    let x = bi * BLOCK + seeds.trailing_zeros() as usize;
                    if self.accs.len() >= max_runs || !self.fill(image, x, yf, &mut n_runs, max_runs, int_sat, zero_below) {
                        overflow = true;
                        break;
                    }
                    seeds &= !marked(&self.visited);
                }
                if overflow {
                    break;
                }
            }
        }
        // The marks are needed only within this frame: clear them over each cluster's bbox.
        let wpr = self.visited_wpr;
        for acc in &self.accs {
            let (w0, w1) = (acc.bbox[0] as usize / 64, acc.bbox[2] as usize / 64);
            for y in acc.bbox[1] as usize..=acc.bbox[3] as usize {
                // Mostly one or two words a row: stores, not a memset call each.
                let i = y * wpr + w0;
                match w1 - w0 {
                    0 => {
                        if let Some(wd) = self.visited.get_mut(i) {
                            *wd = 0;
                        }
                    }
                    1 => {
                        if let Some([a, b]) = self.visited.get_mut(i..i + 2).and_then(|s| <&mut [u64; 2]>::try_from(s).ok()) {
                            *a = 0;
                            *b = 0;
                        }
                    }
                    n => {
                        if let Some(words) = self.visited.get_mut(i..=i + n) {
                            words.fill(0);
                        }
                    }
                }
            }
        }
        let min_pixels = self.config.min_pixels;
        self.accs.retain(|a| a.n >= min_pixels);
        self.accs.sort_unstable_by_key(|a| a.first_key);
        overflow
    }

    /// Scanline fill of the cluster seeded at pixel `(sx, sy)` into a new slot of `accs`. False
    /// when the runs (`n_runs`, counted over the frame) or the pending seeds reached `max_runs`;
    /// the cluster is then flagged PARTIAL. `int_sat`: see [`int_saturation`]; `zero_below`:
    /// no low threshold admits an exact zero.
    ///
    /// A row's stretches of pixels above the low threshold are marked whole or not at all: the
    /// first run taken in a stretch is all of it (by induction: its seed is unmarked, so the
    /// whole stretch is). So a stretch next to a run is tested for a mark once, at its first
    /// pixel, and is pushed whole: taken, it needs no test of its pixels.
    ///
    /// Terminates: every run taken marks at least one new pixel, and adds at most one seed per
    /// pixel of the rows next to it; a seed already marked is dropped when taken.
    // Kept out of line: inlined, it crowds the seed scan's loop (measured slower).
    #[inline(never)]
    #[allow(clippy::too_many_arguments)]
    fn fill<T: Pixel>(
        &mut self,
        image: &ImageView<'_, T>,
        sx: usize,
        sy: usize,
        n_runs: &mut usize,
        max_runs: usize,
        int_sat: Option<u32>,
        zero_below: bool,
    ) -> bool {
        // One loop per kind of sums: the other kind's state stays out of its registers.
        match (int_sat, zero_below) {
            (Some(cap), true) => self.fill_with::<T, true, true>(image, sx, sy, n_runs, max_runs, cap),
            (Some(cap), false) => self.fill_with::<T, true, false>(image, sx, sy, n_runs, max_runs, cap),
            (None, true) => self.fill_with::<T, false, true>(image, sx, sy, n_runs, max_runs, 0),
            (None, false) => self.fill_with::<T, false, false>(image, sx, sy, n_runs, max_runs, 0),
        }
    }

    /// [`Detector::fill`] with the moments in integers ([`IntSums`], values clipped at `cap`) if
    /// `INT`, else in floating point; `ZERO_BELOW`: `zero_below`. The seed's stretch first; then
    /// each run taken is marked and summed ([`take_run`]) and the open stretches next to it in the
    /// rows above and below are pushed; the record last ([`finish_cluster`]).
    // The scan of the neighbouring rows stays in this function: as a function of its own (inlined,
    // in each of the forms tried) it costs 15-20 instructions more a run in spills, +0.5 % of a
    // detection (callgrind).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn fill_with<T: Pixel, const INT: bool, const ZERO_BELOW: bool>(
        &mut self,
        image: &ImageView<'_, T>,
        sx: usize,
        sy: usize,
        n_runs: &mut usize,
        max_runs: usize,
        cap: u32,
    ) -> bool {
        let zero_below = ZERO_BELOW;
        let (w, h, sat, wpr) = (self.width, self.height, self.saturation, self.visited_wpr);
        let n_tx = self.n_tx;
        let Self { accs, stack, visited, tile_keys, tile_row, .. } = self;
        let mut acc = Acc::at_seed(sx, sy);
        // Tile of column x: x / BLOCK with tiles of BLOCK columns, else 0 (x < 2^16).
        let shift = if n_tx > 1 { BLOCK.trailing_zeros() } else { 16 };
        let view = FillView { image, tile_keys, tile_row, shift, wpr };
        let mut sums = IntSums { peak: -1, ..IntSums::default() };
        let mut ok = true;
        stack.clear();
        if let Some(seed) = view.seed_stretch(visited, sx, sy) {
            stack.push(seed);
        }
        // The last stretch pushed, held out of `stack`: taken next, it skips a store and a load.
        let mut next: Option<Pending> = stack.pop();
        'fill: while let Some(run) = next.take().or_else(|| stack.pop()) {
            let (x0, x1, y) = (run.x0 as usize, run.x1 as usize, run.y as usize);
            if view.marked(visited, x0, y) {
                continue;
            }
            if *n_runs >= max_runs {
                acc.flags |= flags::PARTIAL;
                ok = false;
                break;
            }
            *n_runs += 1;
            mark_run(visited, wpr, x0, x1, y);
            let row = image.row(y);
            take_run::<T, INT>(&mut acc, &mut sums, row, (x0, x1, y), (sx, sy), (sat, cap));
            let mut zero = zeros_next_to::<T, ZERO_BELOW>(image, row, x0, x1, y);
            // Integer pixels with `zero_below` (every low threshold above zero) are tested as v - 1
            // against the threshold - 1: a zero wraps to the top, so that the common pixel, below
            // the threshold and no zero, takes one test.
            let bias = zero_below as u32;
            // Stretches in the rows above and below, 8-connected, each pushed whole (so that a
            // run taken needs no test of its pixels). In the row of the run this one was seeded
            // from, nothing is open next to that run (it was a whole stretch, and its ends are
            // below the threshold): that part is not scanned.
            let (xa, xb) = (x0.saturating_sub(1), (x1 + 1).min(w));
            for ny in [y.wrapping_sub(1), y + 1] {
                if ny >= h {
                    continue;
                }
                let nl = view.line(ny);
                let (skip0, skip1) = if ny as u32 == run.from_y {
                    ((run.px0 as usize).saturating_sub(1).min(xb), run.px1 as usize + 1)
                } else {
                    (xb, xb)
                };
                for (a, b) in [(xa, skip0), (skip1.max(xa), xb)] {
                    let mut xx = a;
                    'chunk: while xx < b {
                        // Pixels of one tile at a time: one threshold, no bounds check per pixel.
                        let end = b.min((xx | (BLOCK - 1)) + 1);
                        let (Some(tile), Some(seg)) = (view.tile_keys.get(nl.1 + (xx >> view.shift)), nl.0.get(xx..end)) else {
                            xx = end;
                            continue;
                        };
                        let tile = *tile;
                        let key = tile.lo_int.wrapping_sub(bias);
                        let mut i = 0;
                        while let Some(&v) = seg.get(i) {
                            i += 1;
                            if T::IS_INTEGER {
                                // Without `zero_below`, `zeros_around` saw the zeros already.
                                if v.to_bits32().wrapping_sub(bias) < key {
                                    continue;
                                }
                                if zero_below && v.is_zero() {
                                    zero = true;
                                    continue;
                                }
                            } else if !above_low(v, &tile) {
                                zero |= v.is_zero();
                                continue;
                            }
                            let mut s = xx + i - 1;
                            // `above_low` by the key alone.
                            let above_key = |v: T| match (T::IS_INTEGER, zero_below) {
                                (true, true) => v.to_bits32() > key,
                                (true, false) => v.to_bits32() >= key,
                                _ => above_low(v, &tile),
                            };
                            while seg.get(i).is_some_and(|&v| above_key(v)) {
                                i += 1;
                            }
                            let mut e = xx + i;
                            let open = !view.marked(visited, s, ny);
                            // Past the tile: the whole stretch if open, else up to b to skip it.
                            if e == end {
                                let lim = if open { w } else { b };
                                while e < lim && view.above(nl, e) {
                                    e += 1;
                                }
                            }
                            if open {
                                if stack.len() + next.is_some() as usize >= max_runs {
                                    // The run's zero neighbours count before the cut, as in full.
                                    if zero || zeros_around(view.image, x0, x1, y) {
                                        acc.flags |= flags::ZERO_BORDER;
                                    }
                                    acc.flags |= flags::PARTIAL;
                                    ok = false;
                                    break 'fill;
                                }
                                if s == a {
                                    while view.above(nl, s.wrapping_sub(1)) {
                                        s -= 1;
                                    }
                                }
                                let held = next.replace(Pending {
                                    x0: s as u32,
                                    x1: e as u32,
                                    y: ny as u32,
                                    from_y: y as u32,
                                    px0: x0 as u32,
                                    px1: x1 as u32,
                                });
                                if let Some(p) = held {
                                    stack.push(p);
                                }
                            }
                            if e > end {
                                xx = e;
                                continue 'chunk;
                            }
                        }
                        xx = end;
                    }
                }
            }
            if zero {
                acc.flags |= flags::ZERO_BORDER;
            }
        }
        finish_cluster::<INT>(&mut acc, &sums, w, h);
        accs.push(acc);
        ok
    }
}

/// Exact zeros next to the run `[x0, x1)` of row `y` (`row`) that the scan of the rows above and
/// below does not see. With `ZERO_BELOW` (a zero is never above a threshold) those are the run's
/// two ends: the pixels the scans pass over are above the threshold, and the ends of the run this
/// one was seeded from were tested with it. Without, all of its 8-neighbours.
#[inline(always)]
fn zeros_next_to<T: Pixel, const ZERO_BELOW: bool>(image: &ImageView<'_, T>, row: &[T], x0: usize, x1: usize, y: usize) -> bool {
    let is_zero = |x: usize| row.get(x).is_some_and(|v| v.is_zero());
    if ZERO_BELOW {
        // Outside the row (x0 - 1 wrapped, x1 = w) `get` finds no pixel.
        is_zero(x0.wrapping_sub(1)) | is_zero(x1)
    } else {
        zeros_around(image, x0, x1, y)
    }
}

/// Add the run `[x0, x1)` of row `y`, in `row`, to the cluster seeded at `(sx, sy)`: its moments
/// (in `sums` with `INT`, values clipped at `cap`, else in `acc`, clipped at `sat`), its pixel
/// count and extent.
#[inline(always)]
fn take_run<T: Pixel, const INT: bool>(
    acc: &mut Acc,
    sums: &mut IntSums,
    row: &[T],
    (x0, x1, y): (usize, usize, usize),
    (sx, sy): (usize, usize),
    (sat, cap): (f64, u32),
) {
    if INT {
        sums.add_run(row, x0, x1, x0 as i64 - sx as i64, y as i64 - sy as i64, cap);
    } else {
        accumulate_run(acc, row, x0, x1, y, sat);
    }
    acc.n += (x1 - x0) as u32;
    let (rx0, rx1, ry) = (x0 as u32, x1 as u32, y as u32);
    acc.bbox[0] = acc.bbox[0].min(rx0);
    acc.bbox[2] = acc.bbox[2].max(rx1 - 1);
    acc.bbox[3] = acc.bbox[3].max(ry);
    acc.first_key = acc.first_key.min(((y as u64) << 32) | x0 as u64);
}

/// The cluster's record once its runs are taken: its top row, the image border flag (a `w x h`
/// frame), and with `INT` the integer sums.
#[inline(always)]
fn finish_cluster<const INT: bool>(acc: &mut Acc, sums: &IntSums, w: usize, h: usize) {
    if acc.n > 0 {
        // The first pixel's row: the cluster's top.
        acc.bbox[1] = (acc.first_key >> 32) as u32;
    }
    let b = acc.bbox;
    if acc.n > 0 && (b[0] == 0 || b[1] == 0 || b[2] as usize + 1 == w || b[3] as usize + 1 == h) {
        acc.flags |= flags::IMAGE_BORDER;
    }
    if INT {
        sums.store(acc);
    }
}

/// What a fill reads of the frame: the rows, the tiles' low thresholds and the marks' layout.
// The detector's vectors by reference, not as slices: their addresses and lengths are read at
// each use rather than held in registers across the scan (as slices, about 4 instructions more
// a run, measured).
struct FillView<'a, T: Pixel> {
    image: &'a ImageView<'a, T>,
    tile_keys: &'a Vec<TileKeys>,
    /// First tile of each row (see `Detector::tile_row`).
    tile_row: &'a Vec<usize>,
    /// `x >> shift` is the tile column of column x (see [`Detector::fill_with`]).
    shift: u32,
    /// Words of marks per row.
    wpr: usize,
}

impl<'a, T: Pixel> FillView<'a, T> {
    /// A row's pixels and the index of its first tile, whose columns below `w` follow it (an
    /// index, not a slice of the row's tiles: fewer bounds and live registers per run).
    #[inline(always)]
    fn line(&self, y: usize) -> (&'a [T], usize) {
        (self.image.row(y), self.tile_row.get(y).copied().unwrap_or(0))
    }

    /// Pixel `x` of a row from [`FillView::line`] is above the low threshold of its tile. False
    /// outside the row, so that the walks to a stretch's ends need no test of the row's ends (a
    /// column left of 0 is wrapped: `x >> shift` stays far from overflow).
    #[inline(always)]
    fn above(&self, (row, t0): (&[T], usize), x: usize) -> bool {
        match (self.tile_keys.get(t0 + (x >> self.shift)), row.get(x)) {
            (Some(tile), Some(&v)) => above_low(v, tile),
            _ => false,
        }
    }

    /// Pixel `(x, y)` is in a cluster already (or outside the marks).
    #[inline(always)]
    fn marked(&self, visited: &[u64], x: usize, y: usize) -> bool {
        visited.get(y * self.wpr + x / 64).is_none_or(|wd| wd >> (x % 64) & 1 != 0)
    }

    /// The whole stretch of row `sy` above the low threshold around the seed `(sx, sy)`, `None`
    /// if the seed is marked or not above it.
    #[inline(always)]
    fn seed_stretch(&self, visited: &[u64], sx: usize, sy: usize) -> Option<Pending> {
        let ln = self.line(sy);
        if !self.marked(visited, sx, sy) && self.above(ln, sx) {
            let (mut x0, mut x1) = (sx, sx + 1);
            while self.above(ln, x0.wrapping_sub(1)) {
                x0 -= 1;
            }
            while self.above(ln, x1) {
                x1 += 1;
            }
            return Some(Pending { x0: x0 as u32, x1: x1 as u32, y: sy as u32, from_y: NONE, px0: 0, px1: 0 });
        }
        None
    }
}

/// Mark the run `[x0, x1)` of row `y` in a cluster (rows of `wpr` words of marks).
#[inline(always)]
#[allow(clippy::ptr_arg)] // see `FillView`
fn mark_run(visited: &mut Vec<u64>, wpr: usize, x0: usize, x1: usize, y: usize) {
    let (w0, w1) = (x0 / 64, (x1 - 1) / 64);
    if w0 == w1 {
        if let Some(wd) = visited.get_mut(y * wpr + w0) {
            *wd |= (!0u64 >> (64 - (x1 - x0))) << (x0 % 64);
        }
    } else {
        for wi in w0..=w1 {
            if let Some(wd) = visited.get_mut(y * wpr + wi) {
                let (a, b) = (x0.max(wi * 64) - wi * 64, x1.min(wi * 64 + 64) - wi * 64);
                *wd |= (!0u64 >> (64 - (b - a))) << a;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use super::*;
    use crate::detect::testutil::{add_star, fixed, run, to_u16};
    use crate::detect::{Cluster, DetectCapacity, DetectConfig, DetectStats};
    use crate::testutil::Rng;

    /// A component of the reference flood fill.
    struct Component {
        pixels: Vec<(usize, usize, f64)>,
        peak: f64,
        bbox: [u16; 4],
        flags: u32,
    }

    impl Component {
        /// Eq. 1 centroid and eq. 2 size with weights `v - b` (raw units), size in intensity.
        fn moments(&self, b: f64, sat: f64) -> (f64, f64, f64) {
            let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
            for &(x, y, v) in &self.pixels {
                let wgt = v.clamp(0.0, sat) - b;
                s += wgt;
                sx += wgt * x as f64;
                sy += wgt * y as f64;
            }
            (sx / s, sy / s, s / sat)
        }
    }

    /// Independent reference: iterative BFS flood fill with 8-connectivity over pixels > t_lo,
    /// components kept if max > t_hi and size >= min_pixels, in raster order of their first pixel.
    fn flood_fill(
        img: &[f64],
        w: usize,
        h: usize,
        t_lo: f64,
        t_hi: f64,
        min_pixels: u32,
        sat: f64,
    ) -> Vec<Component> {
        flood_fill_with(img, w, h, |_, _, v| v > t_lo, |_, _, v| v.min(sat) > t_hi, min_pixels, sat)
    }

    /// [`flood_fill`] with per-pixel threshold tests `above_lo(x, y, v)` and `above_hi(x, y, v)`.
    fn flood_fill_with(
        img: &[f64],
        w: usize,
        h: usize,
        above_lo: impl Fn(usize, usize, f64) -> bool,
        above_hi: impl Fn(usize, usize, f64) -> bool,
        min_pixels: u32,
        sat: f64,
    ) -> Vec<Component> {
        let mut seen = vec![false; w * h];
        let mut out = Vec::new();
        for start in 0..w * h {
            if seen[start] || !above_lo(start % w, start / w, img[start]) {
                continue;
            }
            let mut hot = false;
            let mut q = VecDeque::from([start]);
            seen[start] = true;
            let mut c = Component {
                pixels: Vec::new(),
                peak: f64::NEG_INFINITY,
                bbox: [u16::MAX, u16::MAX, 0, 0],
                flags: 0,
            };
            while let Some(p) = q.pop_front() {
                let (x, y) = (p % w, p / w);
                c.pixels.push((x, y, img[p]));
                c.peak = c.peak.max(img[p]);
                hot |= above_hi(x, y, img[p]);
                c.bbox = [
                    c.bbox[0].min(x as u16),
                    c.bbox[1].min(y as u16),
                    c.bbox[2].max(x as u16),
                    c.bbox[3].max(y as u16),
                ];
                if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
                    c.flags |= flags::IMAGE_BORDER;
                }
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if (dx, dy) == (0, 0) || xx < 0 || yy < 0 || xx >= w as i64 || yy >= h as i64 {
                            continue;
                        }
                        let k = yy as usize * w + xx as usize;
                        if img[k] == 0.0 {
                            c.flags |= flags::ZERO_BORDER;
                        }
                        if !seen[k] && above_lo(xx as usize, yy as usize, img[k]) {
                            seen[k] = true;
                            q.push_back(k);
                        }
                    }
                }
            }
            if c.peak >= sat {
                c.flags |= flags::SATURATED;
            }
            if hot && c.pixels.len() as u32 >= min_pixels {
                out.push(c);
            }
        }
        out
    }

    /// A random u16-valued image of 20-219 x 10-59 pixels: some exact zeros, a noisy floor and
    /// random bright blobs, clipped at 1100.
    fn blob_image(rng: &mut Rng) -> (Vec<f64>, usize, usize) {
        let (w, h) = (20 + rng.below(200), 10 + rng.below(50));
        let mut img: Vec<f64> =
            (0..w * h).map(|_| if rng.uniform() < 0.05 { 0.0 } else { (rng.uniform() * 100.0).round() }).collect();
        for _ in 0..(1 + rng.below(20)) {
            let (x0, y0) = (rng.uniform() * w as f64, rng.uniform() * h as f64);
            add_star(&mut img, w, h, x0, y0, 0.5 + rng.uniform() * 2.5, 300.0 + rng.uniform() * 8000.0);
        }
        for v in img.iter_mut() {
            *v = v.round().min(1100.0);
        }
        (img, w, h)
    }

    /// The brute-force flood fill of a u16 image with the detector's own per-tile thresholds.
    fn flood_fill_by_tiles(det: &Detector, img: &[f64], min_pixels: u32) -> Vec<Component> {
        let tile = |x: usize, y: usize| det.tile_keys[(y / det.tile_h) * det.n_tx + (x / BLOCK).min(det.n_tx - 1)];
        flood_fill_with(
            img,
            det.width,
            det.height,
            |x, y, v| tile(x, y).lo_on && v as u16 >= u16::from_bits32(tile(x, y).lo),
            |x, y, v| tile(x, y).seed_on && v as u16 >= u16::from_bits32(tile(x, y).hi),
            min_pixels,
            det.saturation,
        )
    }

    #[test]
    fn test_hysteresis_matches_brute_force_flood_fill_on_random_images() {
        let mut rng = Rng(11);
        let sat = 1000.0;
        for trial in 0..60 {
            let (img, w, h) = blob_image(&mut rng);
            let t_lo = 60.0 + (rng.uniform() * 80.0).round() + 0.5 * (trial % 2) as f64;
            let t_hi = t_lo + rng.uniform() * 300.0;
            let min_pixels = 1 + (trial % 4) as u32;
            let want = flood_fill(&img, w, h, t_lo, t_hi, min_pixels, sat);
            let img16 = to_u16(&img, 65535.0);
            // Fixed thresholds without and with (global) background subtraction.
            for subtract in [false, true] {
                let cfg = DetectConfig { min_pixels, ..fixed(t_lo / sat, t_hi / sat, subtract) };
                let (got, _) = run(cfg, &img16, w, h, sat);
                check_against_reference(&got, &want, sat, subtract, trial);
            }
            // Auto thresholds on a local mesh of 8-pixel cells: the tiled scan (tiles of 64
            // columns), against a flood fill with the detector's own per-tile thresholds.
            let cfg = DetectConfig { min_pixels, mesh_px: 8, sample_step: 2, ..DetectConfig::default() };
            let mut det = Detector::new(cfg, w, h, sat, DetectCapacity::default()).unwrap();
            let mut got = Vec::new();
            det.detect(&ImageView::new(&img16, w, h, w).unwrap(), &mut got).unwrap();
            assert!(det.local);
            assert!(det.tile_keys.windows(2).any(|k| k[0].lo != k[1].lo), "thresholds vary over the tiles");
            let want = flood_fill_by_tiles(&det, &img, min_pixels);
            check_against_reference(&got, &want, sat, true, trial);
        }
    }

    #[test]
    fn test_fill_with_low_thresholds_admitting_zero_matches_brute_force_flood_fill() {
        // Tiles whose low threshold admits a zero: the fill without `zero_below` (the plain
        // threshold test, zeros found around each run), beside tiles with it, against a flood
        // fill with the same tiles.
        let mut rng = Rng(23);
        let sat = 1000.0;
        for trial in 0..30 {
            let (img, w, h) = blob_image(&mut rng);
            let img16 = to_u16(&img, 65535.0);
            let view = ImageView::new(&img16, w, h, w).unwrap();
            // Raw moments: a cluster of mostly background has weights I - B of no definite sign.
            let cfg = DetectConfig {
                min_pixels: 1,
                mesh_px: 8,
                sample_step: 2,
                subtract_background: false,
                ..DetectConfig::default()
            };
            let mut det = Detector::new(cfg, w, h, sat, DetectCapacity::default()).unwrap();
            det.detect(&view, &mut Vec::new()).unwrap();
            // Some tiles (the left one among them, so that their clusters reach the image's
            // edges and other tiles) take every pixel, zeros too.
            let n_tiles = det.tile_keys.len();
            for (t, k) in det.tile_keys.iter_mut().enumerate() {
                if t == 0 || rng.uniform() < 0.2 {
                    (k.lo, k.lo_int, k.lo_on) = (0, 0, true);
                }
            }
            assert!(n_tiles == 1 || det.tile_keys.iter().any(|k| k.lo_int > 0), "trial {trial}");
            det.label(&view);
            let (mut got, mut stats) = (Vec::new(), DetectStats::default());
            det.emit(det.accs.len(), &mut got, &mut stats);
            let want = flood_fill_by_tiles(&det, &img, 1);
            check_against_reference(&got, &want, sat, false, trial);
        }
    }

    fn check_against_reference(got: &[Cluster], want: &[Component], sat: f64, subtract: bool, trial: usize) {
        assert_eq!(got.len(), want.len(), "trial {trial}: {} clusters vs {}", got.len(), want.len());
        for (g, e) in got.iter().zip(want) {
            assert_eq!(
                (g.n_pixels, g.bbox, g.flags),
                (e.pixels.len() as u32, e.bbox, e.flags),
                "trial {trial}"
            );
            assert!((g.peak - e.peak.min(sat) / sat).abs() < 1e-12);
            let b = if subtract { g.background * sat } else { 0.0 };
            let (x, y, size) = e.moments(b, sat);
            assert!((g.x - x).abs() < 1e-9 && (g.y - y).abs() < 1e-9, "trial {trial}: {g:?} vs {x}, {y}");
            assert!((g.weighted_size - size).abs() < 1e-9 * size.abs().max(1.0));
        }
    }

    #[test]
    fn test_flags_image_border_zero_border_and_saturation() {
        let (w, h) = (80, 60);
        let mut img = vec![0.0; w * h];
        // An ROI window [20, 60) x [10, 50) at level 100 and a small one [74, 80) x [0, 6) at the
        // image corner; everything outside them exactly 0, as in an ROI product.
        let inside =
            |x: usize, y: usize| ((20..60).contains(&x) && (10..50).contains(&y)) || (x >= 74 && y < 6);
        for y in 0..h {
            for x in 0..w {
                if inside(x, y) {
                    img[y * w + x] = 100.0;
                }
            }
        }
        add_star(&mut img, w, h, 40.0, 30.0, 1.0, 3000.0); // inside the window
        add_star(&mut img, w, h, 20.5, 40.0, 1.0, 3000.0); // cut by the window edge
        add_star(&mut img, w, h, 30.0, 20.0, 0.8, 60000.0); // saturated, inside
        add_star(&mut img, w, h, 79.0, 2.0, 1.0, 3000.0); // on the image border
        for y in 0..h {
            for x in 0..w {
                if !inside(x, y) {
                    img[y * w + x] = 0.0;
                }
            }
        }
        let img16 = to_u16(&img, 4095.0);
        let (c, st) = run(fixed(150.0 / 4095.0, 400.0 / 4095.0, true), &img16, w, h, 4095.0);
        assert_eq!(c.len(), 4, "{c:?}");
        let at = |x: f64, y: f64| c.iter().find(|k| (k.x - x).abs() < 1.0 && (k.y - y).abs() < 1.0).unwrap();
        assert_eq!(at(40.0, 30.0).flags, 0);
        assert_eq!(at(21.0, 40.0).flags & flags::ZERO_BORDER, flags::ZERO_BORDER);
        assert_eq!(at(21.0, 40.0).flags & flags::IMAGE_BORDER, 0);
        assert_eq!(at(21.0, 40.0).bbox[0], 20);
        assert_eq!(at(30.0, 20.0).flags, flags::SATURATED);
        assert_eq!(at(30.0, 20.0).peak, 1.0);
        let edge = c.iter().find(|k| k.x > 77.0).unwrap();
        assert_eq!(edge.flags & flags::IMAGE_BORDER, flags::IMAGE_BORDER);
        // The window background is the estimate, zeros excluded.
        assert!((st.background * 4095.0 - 100.0).abs() < 1.0, "{}", st.background * 4095.0);
        assert!(st.zero_fraction > 0.5);
    }

    #[test]
    fn test_run_capacity_overflow_is_reported_and_partial_clusters_flagged() {
        let (w, h) = (200, 120);
        let mut img = vec![100u16; w * h];
        // A complete small star at the top, then a tall saturated bar (one run per row).
        for y in 10..13 {
            for x in 50..53 {
                img[y * w + x] = 1000;
            }
        }
        for y in 30..90 {
            for x in 100..105 {
                img[y * w + x] = 4095;
            }
        }
        let cap = DetectCapacity { max_clusters: 100, max_runs: 20 };
        let mut det = Detector::new(fixed(150.0 / 4095.0, 300.0 / 4095.0, true), w, h, 4095.0, cap).unwrap();
        let mut out = Vec::with_capacity(100);
        let st = det.detect(&ImageView::new(&img, w, h, w).unwrap(), &mut out).unwrap();
        assert!(st.run_overflow);
        assert_eq!(out.len(), 2);
        // 3 runs for the star, then the bar's rows 30..47 fit in the remaining 17.
        assert_eq!(out[0].flags & flags::PARTIAL, 0);
        assert_eq!((out[0].x, out[0].y, out[0].n_pixels), (51.0, 11.0, 9));
        assert_eq!(out[1].flags & flags::PARTIAL, flags::PARTIAL);
        assert_eq!(out[1].flags & flags::SATURATED, flags::SATURATED);
        assert_eq!((out[1].bbox[1], out[1].bbox[3]), (30, 46));
        assert_eq!(out[1].n_pixels, 17 * 5);
    }

    #[test]
    fn test_pixels_above_the_low_threshold_only_cost_no_runs() {
        // 400 isolated pixels above t_low (none above t_high) and one star: with room for only
        // 8 runs, the star is found whole and nothing overflows, because labelling starts from
        // pixels above t_high (a run-length labelling of every pixel above t_low would need 403).
        let (w, h) = (160, 120);
        let mut img = vec![100u16; w * h];
        let mut rng = Rng(21);
        let mut placed = 0;
        while placed < 400 {
            let (x, y) = (rng.below(w), rng.below(h));
            let near_star = x.abs_diff(80) < 4 && y.abs_diff(60) < 4;
            let lonely = (y.saturating_sub(1)..(y + 2).min(h))
                .all(|yy| (x.saturating_sub(1)..(x + 2).min(w)).all(|xx| img[yy * w + xx] == 100));
            if !near_star && lonely {
                img[y * w + x] = 200;
                placed += 1;
            }
        }
        for (dy, dx, v) in [(0, 0, 1000), (0, 1, 600), (1, 0, 600), (1, 1, 400)] {
            img[(60 + dy) * w + 80 + dx] = v;
        }
        let cap = DetectCapacity { max_clusters: 10, max_runs: 8 };
        let mut det = Detector::new(fixed(150.0 / 4095.0, 300.0 / 4095.0, false), w, h, 4095.0, cap).unwrap();
        let mut out = Vec::with_capacity(10);
        let st = det.detect(&ImageView::new(&img, w, h, w).unwrap(), &mut out).unwrap();
        assert!(!st.run_overflow);
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].n_pixels, out[0].flags), (4, 0));
        assert_eq!(out[0].bbox, [80, 60, 81, 61]);
    }

    #[test]
    fn test_fill_counts_the_held_stretch_among_the_pending_ones() {
        // A run of 21 pixels over 6 single-pixel stretches, room for 5 runs: the sixth stretch
        // finds 5 pending (the last one pushed held apart counts too), so the cluster stops at
        // its first run; counting only the stack, it would go on to the run limit (25 pixels).
        let (w, h) = (24, 5);
        let mut img = vec![100u16; w * h];
        img[w..w + 21].fill(1000);
        for x in (0..12).step_by(2) {
            img[2 * w + x] = 200;
        }
        let cap = DetectCapacity { max_clusters: 10, max_runs: 5 };
        let mut det = Detector::new(fixed(150.0 / 4095.0, 300.0 / 4095.0, false), w, h, 4095.0, cap).unwrap();
        let mut out = Vec::with_capacity(10);
        let st = det.detect(&ImageView::new(&img, w, h, w).unwrap(), &mut out).unwrap();
        assert!(st.run_overflow);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].flags & flags::PARTIAL, flags::PARTIAL);
        assert_eq!(out[0].n_pixels, 21);
    }
}
