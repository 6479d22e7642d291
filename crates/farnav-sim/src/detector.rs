//! The detector readout: an expected signal image in, a 16-bit frame out.
//!
//! Mirrors `Sensor.read_out` of `simulate/render.py`: source photons get exact Poisson noise
//! (in electrons, gain applied), the smooth background (sky, vignetted, plus dark plus any static
//! map) gets the Gaussian limit of its shot noise plus read noise; then bias, hot pixels and
//! cosmic rays are added and the result rounded (half to even) and clipped to
//! `[0, saturation]`.

use rand::rngs::SmallRng;
use rand::{Rng, RngCore, SeedableRng};
use rand_distr::{Distribution, Poisson, StandardNormal};

use crate::SimError;

/// Cosmic-ray hits: a Poisson number of straight streaks per frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CosmicRays {
    /// Mean hits per frame.
    pub per_frame: f64,
    /// Mean deposit per hit pixel, DN (each pixel gets `dn * U(0.5, 1.5)`).
    pub dn: f64,
    /// Longest streak, px (lengths are `U(0, max_len_px)`).
    pub max_len_px: f64,
}

/// Readout parameters of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Readout {
    /// DN per photo-electron.
    pub gain_dn_per_e: f64,
    /// Read noise, DN rms.
    pub read_noise_dn: f64,
    /// Constant offset, DN.
    pub bias_dn: f64,
    /// Diffuse sky signal in this exposure at full transmission, DN.
    pub sky_dn: f64,
    /// Dark signal in this exposure, DN.
    pub dark_dn: f64,
    /// Full scale, DN.
    pub saturation: f64,
    /// Cosmic rays.
    pub cosmic: CosmicRays,
}

/// Read out `signal_dn` (expected source signal, vignetting applied; row-major `width` x
/// `height`) into a 16-bit frame.
///
/// `vignetting`: per-pixel sky transmission or None (1); `static_bg`: an extra background map,
/// DN, or None; `hot`: hot pixels `(x, y, signal DN)` added after the noise; `seed`: the noise
/// generator's seed.
#[allow(clippy::too_many_arguments)]
pub fn read_out(
    signal_dn: &[f64],
    width: usize,
    height: usize,
    p: &Readout,
    vignetting: Option<&[f64]>,
    static_bg: Option<&[f64]>,
    hot: &[(usize, usize, f64)],
    seed: u64,
) -> Result<Vec<u16>, SimError> {
    read_out_whole(signal_dn, width, height, p, vignetting, static_bg, hot, seed)
}

fn check(n: usize, p: &Readout, vignetting: Option<&[f64]>, static_bg: Option<&[f64]>) -> Result<(), SimError> {
    for (what, map) in [("vignetting", vignetting), ("static_bg", static_bg)] {
        if let Some(m) = map {
            if m.len() != n {
                return Err(SimError::Length { what, expected: n, got: m.len() });
            }
        }
    }
    if !(p.gain_dn_per_e > 0.0) {
        return Err(SimError::Parameter { what: "gain_dn_per_e", value: p.gain_dn_per_e });
    }
    Ok(())
}

/// Hot pixels and this frame's cosmic-ray deposits `(pixel, DN)`, sorted by pixel: added
/// before quantisation.
fn extras(width: usize, height: usize, p: &Readout, hot: &[(usize, usize, f64)], rng: &mut SmallRng) -> Vec<(usize, f64)> {
    let mut extras: Vec<(usize, f64)> =
        hot.iter().filter(|&&(x, y, _)| x < width && y < height).map(|&(x, y, v)| (y * width + x, v)).collect();
    add_cosmic_rays(&mut extras, width, height, &p.cosmic, rng);
    extras.sort_by_key(|e| e.0);
    extras
}

/// Pixels a block of [`Blocks`] spans along a row.
pub(crate) const BLOCK_PX: usize = 16;

/// Which blocks of `BLOCK_PX` pixels of each row may hold source signal or extras: the
/// readout takes every other block of a flat background straight from the table, without
/// reading the signal there.
#[derive(Debug, Clone)]
pub(crate) struct Blocks {
    pub per_row: usize,
    pub touched: Vec<bool>,
    /// Whether any block may be marked (false: all are clear, nothing to look at).
    pub any: bool,
}

impl Blocks {
    pub fn new(width: usize, height: usize) -> Self {
        let per_row = width.div_ceil(BLOCK_PX);
        Blocks { per_row, touched: vec![false; per_row * height], any: false }
    }

    /// Mark columns `x0..x1` of rows `y0..y1`.
    pub fn mark(&mut self, x0: usize, x1: usize, y0: usize, y1: usize) {
        if x0 >= x1 || y0 >= y1 {
            return;
        }
        self.any = true;
        let (b0, b1) = (x0 / BLOCK_PX, (x1 - 1) / BLOCK_PX);
        for y in y0..y1 {
            self.touched[y * self.per_row + b0..=y * self.per_row + b1].fill(true);
        }
    }
}

/// What every readout sets up first: the generator, the extras it draws, the flat background's
/// table.
struct Setup {
    rng: SmallRng,
    extras: Vec<(usize, f64)>,
    table: RoundedGaussian,
    read2: f64,
    sat: f64,
}

impl Setup {
    fn new(
        width: usize,
        height: usize,
        p: &Readout,
        vignetting: Option<&[f64]>,
        static_bg: Option<&[f64]>,
        hot: &[(usize, usize, f64)],
        seed: u64,
    ) -> Result<Self, SimError> {
        check(width * height, p, vignetting, static_bg)?;
        let mut rng = SmallRng::seed_from_u64(seed);
        let sat = p.saturation.clamp(0.0, 65535.0);
        let read2 = p.read_noise_dn * p.read_noise_dn;
        let extras = extras(width, height, p, hot, &mut rng);
        let table = flat_table(p, read2, sat);
        Ok(Setup { rng, extras, table, read2, sat })
    }
}

/// [`read_out`]: every pixel read, block by block in row-major order.
#[allow(clippy::too_many_arguments)]
fn read_out_whole(
    signal_dn: &[f64],
    width: usize,
    height: usize,
    p: &Readout,
    vignetting: Option<&[f64]>,
    static_bg: Option<&[f64]>,
    hot: &[(usize, usize, f64)],
    seed: u64,
) -> Result<Vec<u16>, SimError> {
    let n = width * height;
    if signal_dn.len() != n {
        return Err(SimError::ImageSize { expected: n, got: signal_dn.len() });
    }
    let Setup { mut rng, extras, table, read2, sat } = Setup::new(width, height, p, vignetting, static_bg, hot, seed)?;
    let flat = vignetting.is_none() && static_bg.is_none();
    let bg_at = |i: usize| background_at(p, vignetting, static_bg, i);
    let mut out = vec![0u16; n];
    let px = Pixels { extras: &extras, table: &table, p, read2, sat };
    let mut cur = Carry::new();
    // The blocks of the canvas's pass, so that both give the same frame for a seed.
    for y in 0..height {
        for lo in (y * width..(y + 1) * width).step_by(BLOCK_PX) {
            let sig = &signal_dn[lo..(lo + BLOCK_PX).min((y + 1) * width)];
            if flat {
                px.fill_flat(lo, sig, &mut out, &mut rng, &mut cur);
            } else {
                px.fill_varying(lo, sig, &mut out, &mut rng, bg_at, &mut cur);
            }
        }
    }
    Ok(out)
}

/// Rows a canvas's readout completes and reads at a time ([`read_out_banded`]): 16 rows of a
/// 752 px frame are 96 kB of signal, which stay in the cache from drawing to reading.
pub(crate) const BAND_ROWS: usize = 16;

/// [`read_out`] of a canvas on a flat background, band of [`BAND_ROWS`] rows by band:
/// `complete(band, y0, y1)` first adds the signal of rows `y0..y1` into `band` (their
/// row-major image, zero on entry, at least `(y1 - y0) * width` long), then the band's blocks
/// are read in row-major order, those `blocks` does not mark straight from the table (they must
/// hold no signal) and the marked ones from `band`, which is zeroed there as it is read; the
/// blocks are left unmarked. The extras' blocks are marked here. The same draws in the same
/// order as [`read_out`] of the whole signal, so the same frame for the same seed.
#[allow(clippy::too_many_arguments)]
pub(crate) fn read_out_banded(
    band: &mut [f64],
    width: usize,
    height: usize,
    p: &Readout,
    hot: &[(usize, usize, f64)],
    seed: u64,
    blocks: &mut Blocks,
    mut complete: impl FnMut(&mut [f64], usize, usize),
) -> Result<Vec<u16>, SimError> {
    let n = width * height;
    if band.len() < BAND_ROWS.min(height) * width {
        return Err(SimError::Length { what: "band", expected: BAND_ROWS.min(height) * width, got: band.len() });
    }
    if blocks.touched.len() != blocks.per_row * height || blocks.per_row != width.div_ceil(BLOCK_PX) {
        return Err(SimError::Length { what: "blocks", expected: width.div_ceil(BLOCK_PX) * height, got: blocks.touched.len() });
    }
    let Setup { mut rng, extras, table, read2, sat } = Setup::new(width, height, p, None, None, hot, seed)?;
    for &(i, _) in &extras {
        blocks.mark(i % width, i % width + 1, i / width, i / width + 1);
    }
    let mut out = vec![0u16; n];
    let px = Pixels { extras: &extras, table: &table, p, read2, sat };
    let mut cur = Carry::new();
    // Blocks in row-major order are consecutive pixels: untouched ones in a row (across rows
    // too) are read in one run.
    let mut run_lo = 0;
    for y0 in (0..height).step_by(BAND_ROWS) {
        let y1 = (y0 + BAND_ROWS).min(height);
        complete(band, y0, y1);
        for y in y0..y1 {
            for k in 0..blocks.per_row {
                let lo = y * width + k * BLOCK_PX;
                let hi = (lo + BLOCK_PX).min((y + 1) * width);
                if std::mem::take(&mut blocks.touched[y * blocks.per_row + k]) {
                    cur.background(&table, &mut out[run_lo..lo], &mut rng);
                    let sig = &mut band[lo - y0 * width..hi - y0 * width];
                    px.fill_flat(lo, sig, &mut out, &mut rng, &mut cur);
                    sig.fill(0.0);
                    run_lo = hi;
                }
            }
        }
    }
    cur.background(&table, &mut out[run_lo..n], &mut rng);
    blocks.any = false;
    Ok(out)
}

/// The smooth background of pixel `i`, DN: sky (vignetted) plus dark plus the static map.
#[inline]
fn background_at(p: &Readout, vignetting: Option<&[f64]>, static_bg: Option<&[f64]>, i: usize) -> f64 {
    p.sky_dn * vignetting.map_or(1.0, |v| v[i]) + p.dark_dn + static_bg.map_or(0.0, |s| s[i])
}

/// The flat background's quantised law (bias, sky and dark with their shot and read noise).
fn flat_table(p: &Readout, read2: f64, sat: f64) -> RoundedGaussian {
    let flat_bg = p.sky_dn + p.dark_dn;
    RoundedGaussian::new(flat_bg + p.bias_dn, (read2 + p.gain_dn_per_e * flat_bg).sqrt(), sat)
}

/// What a pass in pixel order carries from block to block: the index of the next extra, and
/// the unused half of the last 64-bit draw for the background table (one draw serves two
/// pixels).
struct Carry {
    e: usize,
    /// `1 << 32 | bits` when 32 random bits are left over, else 0.
    spare: u64,
}

impl Carry {
    fn new() -> Self {
        Carry { e: 0, spare: 0 }
    }

    /// One draw from the background table.
    #[inline(always)]
    fn sample(&mut self, table: &RoundedGaussian, rng: &mut SmallRng) -> u16 {
        if self.spare != 0 {
            let x = self.spare as u32;
            self.spare = 0;
            return table.at(x);
        }
        let r = rng.next_u64();
        self.spare = (1 << 32) | (r >> 32);
        table.at(r as u32)
    }

    /// `out` filled from the background table: the same draws as [`Carry::sample`] for each
    /// pixel in turn, two pixels a 64-bit draw.
    ///
    /// Not inlined, and on a copy of the generator: in the readout's pass the generator's state
    /// and the table would live on the stack, and this loop is most of a frame's pixels.
    #[inline(never)]
    fn background(&mut self, table: &RoundedGaussian, out: &mut [u16], rng_out: &mut SmallRng) {
        let mut local = rng_out.clone();
        let rng = &mut local;
        let mut it = out.iter_mut();
        if self.spare != 0 {
            match it.next() {
                Some(o) => *o = self.sample(table, rng),
                None => return,
            }
        }
        let mut pairs = it.into_slice().chunks_exact_mut(2);
        if let Ok(cells) = <&[u64; 256]>::try_from(table.cells.as_slice()) {
            for pair in &mut pairs {
                let r = rng.next_u64();
                pair[0] = RoundedGaussian::at_256(cells, r as u32);
                pair[1] = RoundedGaussian::at_256(cells, (r >> 32) as u32);
            }
        } else {
            for pair in &mut pairs {
                let r = rng.next_u64();
                pair[0] = table.at(r as u32);
                pair[1] = table.at((r >> 32) as u32);
            }
        }
        for o in pairs.into_remainder() {
            *o = self.sample(table, rng);
        }
        *rng_out = local;
    }
}

/// What the readout's pixel pass reads besides the signal.
struct Pixels<'a> {
    /// Hot pixels and cosmic-ray deposits `(pixel, DN)`, sorted by pixel.
    extras: &'a [(usize, f64)],
    /// The flat background's quantised law.
    table: &'a RoundedGaussian,
    p: &'a Readout,
    read2: f64,
    sat: f64,
}

impl Pixels<'_> {
    /// Pixels `lo..lo + sig.len()` (at most [`BLOCK_PX`], within a row; `sig` their expected
    /// signal) on a flat background: first all from the background table, as if the block held
    /// nothing; then every pixel that caught source photons or holds an extra is drawn again as
    /// photons plus the Gaussian background's shot and read noise plus extras, rounded. A pixel without either keeps its table value, which
    /// has the law of rounding level + sd * z; so a block that holds nothing draws what an
    /// untouched one does.
    ///
    /// The photons of the block's faint pixels (mean below [`FAINT_E`]: the stamps' wings) are
    /// drawn together: their total from one Poisson draw of the summed mean, each photon then
    /// placed on a pixel with probability proportional to its mean. That is the joint law of
    /// independent Poisson counts, at one draw a block instead of one a pixel. Brighter pixels
    /// get their own Poisson draw.
    #[inline(always)]
    fn fill_flat(&self, lo: usize, sig: &[f64], out: &mut [u16], rng: &mut SmallRng, cur: &mut Carry) {
        let hi = lo + sig.len();
        cur.background(self.table, &mut out[lo..hi], rng);
        let (g, inv_g) = (self.p.gain_dn_per_e, 1.0 / self.p.gain_dn_per_e);
        let mut lam = [0.0_f64; BLOCK_PX];
        let mut faint_sum = 0.0;
        // Bit j: pixel lo + j gets drawn again.
        let mut redraw = 0u32;
        for (j, (l, &s)) in lam.iter_mut().zip(sig).enumerate() {
            *l = if s > 0.0 { s * inv_g } else { 0.0 };
            let bright = !(*l < FAINT_E);
            faint_sum += if bright { 0.0 } else { *l };
            redraw |= u32::from(bright) << j;
        }
        let mut faint_photons = [0.0_f64; BLOCK_PX];
        if faint_sum > 0.0 {
            redraw |= place_faint_photons(&lam[..sig.len()], faint_sum, &mut faint_photons, rng);
        }
        let mut extra = [0.0_f64; BLOCK_PX];
        while cur.e < self.extras.len() && self.extras[cur.e].0 < hi {
            let (i, v) = self.extras[cur.e];
            cur.e += 1;
            // Every extra's block is read in turn, so none lies before `lo`.
            if let Some(j) = i.checked_sub(lo) {
                extra[j] += v;
                redraw |= 1 << j;
            }
        }
        let flat_bg = self.p.sky_dn + self.p.dark_dn;
        while redraw != 0 {
            let j = redraw.trailing_zeros() as usize;
            redraw &= redraw - 1;
            let l = lam[j];
            let photons = if l < FAINT_E { faint_photons[j] } else { poisson(l, rng) } * g;
            if photons == 0.0 && extra[j] == 0.0 {
                continue;
            }
            out[lo + j] = quantise(source_pixel(photons, flat_bg, extra[j], self.p, self.read2, rng), self.sat);
        }
    }

    /// Pixels `lo..lo + sig.len()` on a background that varies from pixel to pixel (`bg_at`), in
    /// order: each its own Poisson photons, Gaussian background, extras, then rounding.
    fn fill_varying(
        &self,
        lo: usize,
        sig: &[f64],
        out: &mut [u16],
        rng: &mut SmallRng,
        bg_at: impl Fn(usize) -> f64,
        cur: &mut Carry,
    ) {
        let (extras, g) = (self.extras, self.p.gain_dn_per_e);
        let hi = lo + sig.len();
        for (i, (o, &s)) in (lo..hi).zip(out[lo..hi].iter_mut().zip(sig)) {
            let mut extra = 0.0;
            while cur.e < extras.len() && extras[cur.e].0 == i {
                extra += extras[cur.e].1;
                cur.e += 1;
            }
            let photons = if s > 0.0 { poisson(s / g, rng) * g } else { 0.0 };
            *o = quantise(source_pixel(photons, bg_at(i), extra, self.p, self.read2, rng), self.sat);
        }
    }
}

/// Pixels whose mean photo-electrons lie below this are drawn with their block's other faint
/// pixels ([`Pixels::fill_flat`]); at 0.5 a faint block's total is mostly zero from one uniform.
const FAINT_E: f64 = 0.5;

/// The photon counts of a block's faint pixels (`0 < lam < FAINT_E`, summing to `faint_sum` >
/// 0) into `photons`: a Poisson total, each photon on pixel j with probability
/// lam_j / faint_sum. Returns the pixels that got one, as bits.
#[inline]
fn place_faint_photons(lam: &[f64], faint_sum: f64, photons: &mut [f64; BLOCK_PX], rng: &mut SmallRng) -> u32 {
    let total = poisson(faint_sum, rng) as usize;
    let mut got = 0u32;
    for _ in 0..total {
        let mut u = rng.random::<f64>() * faint_sum;
        // The last faint pixel takes what rounding leaves past the end of the walk.
        let mut at = usize::MAX;
        for (j, &l) in lam.iter().enumerate() {
            if l < FAINT_E && l > 0.0 {
                at = j;
                if u < l {
                    break;
                }
                u -= l;
            }
        }
        if at < BLOCK_PX {
            photons[at] += 1.0;
            got |= 1 << at;
        }
    }
    got
}

/// The plain reference of [`read_out`]: every pixel drawn from the same law in two passes
/// (the flat background first, then every pixel again), for its tests.
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
fn read_out_plain(
    signal_dn: &[f64],
    width: usize,
    height: usize,
    p: &Readout,
    vignetting: Option<&[f64]>,
    static_bg: Option<&[f64]>,
    hot: &[(usize, usize, f64)],
    seed: u64,
) -> Result<Vec<u16>, SimError> {
    let n = width * height;
    if signal_dn.len() != n {
        return Err(SimError::ImageSize { expected: n, got: signal_dn.len() });
    }
    let Setup { mut rng, extras, table, read2, sat } = Setup::new(width, height, p, vignetting, static_bg, hot, seed)?;
    let g = p.gain_dn_per_e;
    let flat = vignetting.is_none() && static_bg.is_none();
    let bg_at = |i: usize| background_at(p, vignetting, static_bg, i);
    let mut out = vec![0u16; n];
    // Pixels with nothing but the flat background: their quantised value drawn directly from
    // its discrete distribution (the same law as rounding level + sd * z).
    if flat {
        for o in out.iter_mut() {
            *o = table.sample(&mut rng);
        }
    }
    // Every other pixel: Poisson source photons, Gaussian background, extras, then rounding.
    let mut e = 0;
    for i in 0..n {
        let s = signal_dn[i];
        let mut extra = 0.0;
        let mut special = s > 0.0 || !flat;
        while e < extras.len() && extras[e].0 == i {
            extra += extras[e].1;
            e += 1;
            special = true;
        }
        if !special {
            continue;
        }
        let photons = if s > 0.0 { poisson(s / g, &mut rng) * g } else { 0.0 };
        if flat && photons == 0.0 && extra == 0.0 {
            // A faint stamp wing that caught no photon: a background pixel after all.
            out[i] = table.sample(&mut rng);
            continue;
        }
        let bg = bg_at(i);
        let z: f64 = rng.sample(StandardNormal);
        let v = photons + bg + p.bias_dn + z * (read2 + g * bg).max(0.0).sqrt() + extra;
        out[i] = quantise(v, sat);
    }
    Ok(out)
}

/// A pixel with source photons or extras: its background's Gaussian shot and read noise added.
#[inline]
fn source_pixel(photons: f64, bg: f64, extra: f64, p: &Readout, read2: f64, rng: &mut SmallRng) -> f64 {
    let z: f64 = rng.sample(StandardNormal);
    photons + bg + p.bias_dn + z * (read2 + p.gain_dn_per_e * bg).max(0.0).sqrt() + extra
}

fn quantise(v: f64, sat: f64) -> u16 {
    // Adding and taking away 1.5 * 2^52 rounds half to even below 2^51 in magnitude, without
    // the libm call `round_ties_even` is on baseline x86-64.
    const ROUND: f64 = 6_755_399_441_055_744.0;
    let r = if v.abs() < 2_251_799_813_685_248.0 { (v + ROUND) - ROUND } else { v.round_ties_even() };
    if r.is_nan() {
        0
    } else {
        r.clamp(0.0, sat) as u16
    }
}

/// The law of `clip(rint(level + sd * z), 0, sat)` for a standard normal `z`, as a Walker alias
/// table over `level +- 10 sd` (the mass beyond is below 1e-23) drawn with 32 random bits: the
/// top bits pick one of a power of two of cells, the rest are compared with its threshold.
/// Each value's probability is then exact to 2^-32 (a cell's 2^-b of mass split at 32 - b bits).
struct RoundedGaussian {
    /// Per cell: the threshold in the high 32 bits, the cell's own value in bits 16..32 and its
    /// alias's in the low 16, so that a sample loads all three and selects without a branch
    /// (the choice is random: a branch mispredicts).
    cells: Vec<u64>,
    /// 32 minus the bits that pick the cell.
    shift: u32,
}

impl RoundedGaussian {
    fn new(level: f64, sd: f64, sat: f64) -> Self {
        let lo = ((level - 10.0 * sd).floor().max(0.0)) as i64;
        let hi = ((level + 10.0 * sd).ceil().min(sat)).max(lo as f64) as i64;
        let m = (hi - lo + 1) as usize;
        // At least 256 cells: the usual table (sd < 12 DN) is then exactly 256, which the
        // background's loop indexes with the top byte, without a bounds check.
        let cells_n = m.next_power_of_two().max(256);
        let shift = 32 - cells_n.trailing_zeros();
        let cdf = |x: f64| -> f64 {
            if sd > 0.0 {
                0.5 * libm::erfc(-(x - level) / (sd * std::f64::consts::SQRT_2))
            } else if x >= level {
                1.0
            } else {
                0.0
            }
        };
        // Cell k holds [k - 0.5, k + 0.5); the end cells take the clipped tails; the cells past
        // m hold nothing and always give their alias.
        let mut prob: Vec<f64> = (0..cells_n)
            .map(|j| {
                if j >= m {
                    return 0.0;
                }
                let k = (lo + j as i64) as f64;
                let a = if j == 0 { 0.0 } else { cdf(k - 0.5) };
                let b = if j + 1 == m { 1.0 } else { cdf(k + 0.5) };
                (b - a).max(0.0)
            })
            .collect();
        let total: f64 = prob.iter().sum();
        prob.iter_mut().for_each(|q| *q *= cells_n as f64 / total);
        // Vose's alias method; thresholds rounded down, so a value far in the tails (below
        // 2^-32) is never drawn rather than drawn too often.
        let full = 1u64 << shift;
        let mut alias: Vec<usize> = (0..cells_n).collect();
        let mut threshold = vec![full; cells_n];
        let (mut small, mut large): (Vec<usize>, Vec<usize>) = (0..cells_n).partition(|&j| prob[j] < 1.0);
        while let (Some(s), Some(&l)) = (small.pop(), large.last()) {
            threshold[s] = ((prob[s] * full as f64) as u64).min(full - 1);
            alias[s] = l;
            prob[l] -= 1.0 - prob[s];
            if prob[l] < 1.0 {
                large.pop();
                small.push(l);
            }
        }
        let value = |j: usize| (lo + j.min(m - 1) as i64) as u64 & 0xffff;
        let cells = (0..cells_n).map(|j| (threshold[j] << 32) | (value(j) << 16) | value(alias[j])).collect();
        RoundedGaussian { cells, shift }
    }

    /// The value for 32 random bits `x`.
    #[inline(always)]
    fn at(&self, x: u32) -> u16 {
        let j = (x >> self.shift) as usize;
        let c = self.cells[j & (self.cells.len() - 1)];
        let t = x & ((1u32 << self.shift) - 1);
        if (t as u64) < (c >> 32) { (c >> 16) as u16 } else { c as u16 }
    }

    /// [`RoundedGaussian::at`] of a table of 256 cells.
    #[inline(always)]
    fn at_256(cells: &[u64; 256], x: u32) -> u16 {
        let c = cells[(x >> 24) as usize];
        if u64::from(x & 0x00ff_ffff) < (c >> 32) { (c >> 16) as u16 } else { c as u16 }
    }

    /// One value from a fresh 64-bit draw (half of it unused: for the plain reference).
    #[cfg(test)]
    fn sample(&self, rng: &mut SmallRng) -> u16 {
        self.at(rng.next_u64() as u32)
    }
}

/// Below this mean a Poisson count is drawn by inversion (one uniform, one exp, a few steps):
/// most source pixels are faint stamp wings, where setting up the general sampler costs more than
/// the draw.
const POISSON_INVERSION_MAX: f64 = 10.0;

/// An exact Poisson draw of mean `lam` (>= 0).
fn poisson(lam: f64, rng: &mut SmallRng) -> f64 {
    if lam < POISSON_INVERSION_MAX {
        let u: f64 = rng.random();
        // P(0) = exp(-lam) >= 1 - lam: below that bound the draw is 0 without an exponential
        // (most source pixels are stamp wings far below one photon).
        if u <= 1.0 - lam {
            return 0.0;
        }
        let mut p = (-lam).exp();
        let mut cum = p;
        let mut k = 0.0;
        // The tail beyond k = 60 has probability < 1e-30 for lam < 10.
        while u > cum && k < 60.0 {
            k += 1.0;
            p *= lam / k;
            cum += p;
        }
        return k;
    }
    if lam < 1e15 {
        return ptrs(lam, rng);
    }
    match Poisson::new(lam) {
        Ok(d) => d.sample(rng),
        Err(_) => lam, // beyond the sampler's range (> 1e19 e-): the mean is exact enough
    }
}

/// Hormann's transformed rejection with squeeze (PTRS, 1993), exact for `lam >= 10`: cheap to set
/// up per pixel, accepted without a logarithm about 86 % of the time.
fn ptrs(lam: f64, rng: &mut SmallRng) -> f64 {
    let slam = lam.sqrt();
    let b = 0.931 + 2.53 * slam;
    let a = -0.059 + 0.02483 * b;
    let inv_alpha = 1.1239 + 1.1328 / (b - 3.4);
    let vr = 0.9277 - 3.6224 / (b - 2.0);
    loop {
        let u = rng.random::<f64>() - 0.5;
        let v: f64 = rng.random();
        let us = 0.5 - u.abs();
        let k = ((2.0 * a / us + b) * u + lam + 0.43).floor();
        if us >= 0.07 && v <= vr {
            return k;
        }
        if k < 0.0 || (us < 0.013 && v > us) {
            continue;
        }
        // The logarithms only here, past the squeeze (about one draw in seven).
        if (v * inv_alpha / (a / (us * us) + b)).ln() <= -lam + k * lam.ln() - libm::lgamma(k + 1.0) {
            return k;
        }
    }
}

fn add_cosmic_rays(
    extras: &mut Vec<(usize, f64)>,
    width: usize,
    height: usize,
    c: &CosmicRays,
    rng: &mut SmallRng,
) {
    if !(c.per_frame > 0.0) || width == 0 || height == 0 {
        return;
    }
    let count = match Poisson::new(c.per_frame) {
        Ok(d) => d.sample(rng) as usize,
        Err(_) => 0,
    };
    let (wf, hf) = ((width - 1) as f64, (height - 1) as f64);
    let mut pix: Vec<usize> = Vec::new();
    for _ in 0..count {
        let x = rng.random::<f64>() * wf;
        let y = rng.random::<f64>() * hf;
        let length = rng.random::<f64>() * c.max_len_px.max(0.0);
        let ang = rng.random::<f64>() * std::f64::consts::TAU;
        let m = 1usize.max((length / 0.5).ceil() as usize + 1);
        pix.clear();
        for i in 0..m {
            let t = if m > 1 { length * i as f64 / (m - 1) as f64 } else { 0.0 };
            let xi = (x + t * ang.cos()).round_ties_even().clamp(0.0, wf) as usize;
            let yi = (y + t * ang.sin()).round_ties_even().clamp(0.0, hf) as usize;
            pix.push(yi * width + xi);
        }
        pix.sort_unstable();
        pix.dedup();
        for &i in &pix {
            extras.push((i, c.dn * (0.5 + rng.random::<f64>())));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> Readout {
        Readout {
            gain_dn_per_e: 1.0,
            read_noise_dn: 2.0,
            bias_dn: 10.0,
            sky_dn: 20.0,
            dark_dn: 5.0,
            saturation: 4095.0,
            cosmic: CosmicRays { per_frame: 0.0, dn: 1500.0, max_len_px: 6.0 },
        }
    }

    #[test]
    fn flat_background_has_the_expected_mean_and_variance() {
        let (w, h) = (200, 200);
        let img = read_out(&vec![0.0; w * h], w, h, &params(), None, None, &[], 7).unwrap();
        let n = img.len() as f64;
        let mean = img.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = img.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
        // 35 DN; variance 4 + 25 plus 1/12 from rounding.
        assert!((mean - 35.0).abs() < 0.05, "{mean}");
        assert!((var - (29.0 + 1.0 / 12.0)).abs() < 0.6, "{var}");
    }

    #[test]
    fn source_pixels_get_poisson_noise_and_saturate() {
        let (w, h) = (100, 100);
        let mut p = params();
        p.read_noise_dn = 0.0;
        p.sky_dn = 0.0;
        p.dark_dn = 0.0;
        let img = read_out(&vec![400.0; w * h], w, h, &p, None, None, &[(3, 4, 1e6)], 1).unwrap();
        let vals: Vec<f64> =
            img.iter().enumerate().filter(|(i, _)| *i != 4 * w + 3).map(|(_, &v)| v as f64).collect();
        let n = vals.len() as f64;
        let mean = vals.iter().sum::<f64>() / n;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        assert!((mean - 410.0).abs() < 1.0, "{mean}");
        assert!((var - 400.0).abs() < 30.0, "{var}");
        assert_eq!(img[4 * w + 3], 4095);
    }

    #[test]
    fn faint_and_bright_poisson_draws_have_their_mean_and_variance() {
        let mut rng = SmallRng::seed_from_u64(3);
        for lam in [0.01, 0.7, 3.0, 9.9, 10.0, 37.5, 250.0, 4.0e4] {
            let n = 200_000;
            let v: Vec<f64> = (0..n).map(|_| poisson(lam, &mut rng)).collect();
            let mean = v.iter().sum::<f64>() / n as f64;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
            let tol = 5.0 * (lam / n as f64).sqrt();
            assert!((mean - lam).abs() < tol, "{lam}: mean {mean}");
            assert!((var - lam).abs() < 10.0 * tol * (1.0 + lam).sqrt(), "{lam}: var {var}");
        }
    }

    #[test]
    fn faint_photons_drawn_together_are_independent_poisson_counts() {
        // A block's faint pixels (with bright and empty ones among them, which get nothing):
        // per pixel the frequencies of 0, 1 and 2+ photons match Poisson(lam_j), and the counts
        // of two pixels are uncorrelated, as independent draws would be.
        let lam: Vec<f64> = vec![0.3, 0.0, 0.05, 0.49, 2.0, 0.12, 0.0, 0.2];
        let faint: Vec<usize> = (0..lam.len()).filter(|&j| lam[j] > 0.0 && lam[j] < FAINT_E).collect();
        let sum: f64 = faint.iter().map(|&j| lam[j]).sum();
        let mut rng = SmallRng::seed_from_u64(11);
        let n = 400_000;
        let mut freq = vec![[0usize; 3]; lam.len()];
        let (mut s0, mut s3, mut s03) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let mut ph = [0.0; BLOCK_PX];
            let got = place_faint_photons(&lam, sum, &mut ph, &mut rng);
            for (j, f) in freq.iter_mut().enumerate() {
                f[(ph[j] as usize).min(2)] += 1;
                assert_eq!(got >> j & 1 == 1, ph[j] > 0.0);
            }
            s0 += ph[0];
            s3 += ph[3];
            s03 += ph[0] * ph[3];
        }
        for (j, f) in freq.iter().enumerate() {
            let l = if faint.contains(&j) { lam[j] } else { 0.0 };
            let p = [(-l).exp(), l * (-l).exp(), 1.0 - (1.0 + l) * (-l).exp()];
            for k in 0..3 {
                let want = p[k] * n as f64;
                let got = f[k] as f64;
                assert!((got - want).abs() <= 6.0 * want.sqrt() + 1.0, "pixel {j}, {k} photons: {got} vs {want}");
            }
        }
        let nf = n as f64;
        let cov = s03 / nf - (s0 / nf) * (s3 / nf);
        assert!(cov.abs() < 6.0 * (lam[0] * lam[3] / nf).sqrt(), "{cov}");
    }

    #[test]
    fn the_alias_table_draws_the_rounded_clipped_gaussian() {
        let mut rng = SmallRng::seed_from_u64(9);
        for (level, sd, sat) in [(35.0, 5.385, 4095.0), (3.2, 2.0, 4095.0), (4093.0, 3.0, 4095.0), (7.0, 0.0, 10.0)] {
            let t = RoundedGaussian::new(level, sd, sat);
            let n = 400_000;
            let mut counts = std::collections::BTreeMap::new();
            for _ in 0..n {
                *counts.entry(t.sample(&mut rng)).or_insert(0usize) += 1;
            }
            // Against rounding and clipping normal draws.
            let mut ref_counts = std::collections::BTreeMap::new();
            for _ in 0..n {
                let z: f64 = rng.sample(StandardNormal);
                *ref_counts.entry(quantise(level + sd * z, sat)).or_insert(0usize) += 1;
            }
            let keys: std::collections::BTreeSet<u16> = counts.keys().chain(ref_counts.keys()).cloned().collect();
            for k in keys {
                let a = *counts.get(&k).unwrap_or(&0) as f64;
                let b = *ref_counts.get(&k).unwrap_or(&0) as f64;
                assert!((a - b).abs() <= 6.0 * (a + b + 1.0).sqrt(), "{level} {sd}: {k}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_frame() {
        let (w, h) = (30, 20);
        let mut p = params();
        p.cosmic.per_frame = 3.0;
        let a = read_out(&vec![1.0; w * h], w, h, &p, None, None, &[], 5).unwrap();
        let b = read_out(&vec![1.0; w * h], w, h, &p, None, None, &[], 5).unwrap();
        let c = read_out(&vec![1.0; w * h], w, h, &p, None, None, &[], 6).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(read_out(&[0.0; 3], w, h, &p, None, None, &[], 5).is_err());
    }

    #[test]
    fn the_one_pass_readout_draws_what_the_plain_one_does() {
        // Background, faint stamp wings (well below a photon), bright cores and hot pixels, on
        // a flat and on a vignetted background: per pixel class the mean and variance over many
        // frames of the one-pass readout and of the plain two-pass reference agree.
        let (w, h) = (40, 30);
        let mut sig = vec![0.0; w * h];
        for (i, v) in sig.iter_mut().enumerate() {
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            let r2 = (x - 12.3).powi(2) + (y - 9.6).powi(2);
            if r2 < 36.0 {
                *v = 900.0 * (-r2 / 1.62).exp();
            }
        }
        let hot = [(3, 4, 250.0), (30, 20, 40.0)];
        let vig: Vec<f64> = (0..w * h).map(|i| 1.0 - 0.3 * ((i % w) as f64 / w as f64)).collect();
        for vignetting in [None, Some(vig.as_slice())] {
            let classes: [&dyn Fn(usize) -> bool; 4] = [
                &|i| sig[i] == 0.0 && i != 4 * w + 3 && i != 20 * w + 30,
                &|i| sig[i] > 0.0 && sig[i] < 0.5,
                &|i| sig[i] >= 20.0,
                &|i| i == 4 * w + 3 || i == 20 * w + 30,
            ];
            let stats = |plain: bool| -> Vec<(f64, f64, f64)> {
                let mut acc = [(0.0, 0.0, 0.0); 4];
                for seed in 0..300 {
                    let f = if plain { read_out_plain } else { read_out };
                    let img = f(&sig, w, h, &params(), vignetting, None, &hot, 1000 * plain as u64 + seed).unwrap();
                    for (i, &v) in img.iter().enumerate() {
                        for (c, inside) in classes.iter().enumerate() {
                            if inside(i) {
                                let v = v as f64 - sig[i];
                                acc[c].0 += 1.0;
                                acc[c].1 += v;
                                acc[c].2 += v * v;
                            }
                        }
                    }
                }
                acc.iter().map(|&(n, s, s2)| (n, s / n, s2 / n - (s / n).powi(2))).collect()
            };
            let (fast, plain) = (stats(false), stats(true));
            for (c, (a, b)) in fast.iter().zip(&plain).enumerate() {
                // Six standard errors: of the difference of two means of n samples, and of the
                // ratio of two variance estimates (sqrt(2 / n) each, for near-Gaussian counts).
                let n = a.0;
                assert!((a.1 - b.1).abs() < 6.0 * ((a.2 + b.2) / n).sqrt(), "class {c}: mean {a:?} vs {b:?}");
                assert!((a.2 / b.2 - 1.0).abs() < 6.0 * (4.0 / n).sqrt(), "class {c}: variance {a:?} vs {b:?}");
            }
        }
    }
}
