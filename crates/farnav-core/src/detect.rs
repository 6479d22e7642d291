//! Cluster detection (paper 2.1, eq. 1-2): hysteresis thresholding, 8-connected labelling,
//! brightness centre and weighted size.
//!
//! OWNER: stages.
//!
//! Intensity is `I = value / saturation` clipped to [0, 1] as in the paper. The background level
//! B is estimated robustly and subtracted before centroiding and before the weighted size
//! (`I - B`, pixels of a cluster only), so the centroid of a PSF on a pedestal is unbiased.
//! Labelling is iterative (seeded scanline fill, no recursion), with a documented capacity of
//! clusters and runs; an overflow is reported in [`DetectStats`], never a crash.
//!
//! Per frame:
//! 1. Background (skipped in `Fixed` mode without background subtraction; global only in `Fixed`
//!    mode, as [`DetectConfig::background`] is the model of `Auto`): a subsample of every
//!    `sample_step`-th row and column, exact zeros (outside the windows of ROI products) and
//!    non-finite values excluded. Median and `1.4826 MAD`, once more after clipping the samples
//!    beyond 5 sigma of the first estimate (stars, hot pixels). Integer-valued data (all of
//!    u8/u16, and f32 frames holding integers) use a counting histogram with the CDF interpolated
//!    inside each integer bin; other f32 data use selection. `Local` adds a mesh of `mesh_px`
//!    cells, each with its own median and MAD from a histogram of bins a quarter of the
//!    pixel-to-pixel noise wide (exact selection when a cell falls outside it), cells with too few
//!    non-zero samples taking the global values, then a 3x3 median filter over the mesh; B and
//!    sigma are bilinear between cell centres. A cell's sigma includes the background structure
//!    inside the cell (a gradient across it), which makes its thresholds conservative.
//! 2. Thresholds in raw pixel units per tile (one tile per frame in `Global` and `Fixed`, tiles
//!    of 64 columns by up to 32 rows in `Local`, evaluated at the tile centre), converted once to
//!    the pixel type, so the scan of a row is a compare against a per-block constant: an integer
//!    compare for u8/u16. `I > I1` is `value >= first value above I1 * saturation`.
//! 3. Seeds: the rows are scanned for pixels above the high threshold of their tile, 64 pixels at
//!    a time (a block with none is passed after one branch-free, vectorised test; a block with
//!    some gives a bit mask of them by vector compares).
//! 4. Hysteresis and labelling in one: each seed not yet in a cluster starts a scanline fill of
//!    its 8-connected set of pixels above the low threshold of their tiles (a stack of pending
//!    seeds, one bit per pixel marking the pixels taken). A set without a pixel above the high
//!    threshold is never entered, so the noise above the low threshold costs nothing beyond the
//!    scan. Fills start a few rows behind the scan, on rows already read. A cluster is kept if
//!    it has at least `min_pixels` pixels.
//! 5. Moments: the fill accumulates, run by run, the raw sums of `I`, `I x`,
//!    `I y`, `I x^2`, `I x y`, `I y^2` and the same geometric sums (in exact integers for
//!    integer pixels when no sum can reach 2^53, which gives the f64 sums bit for bit). With B the background at the
//!    cluster (constant over a cluster: bilinear at its geometric centre), the eq. 1 centroid with
//!    weights `I - B` is `(sum I x - B sum x) / (sum I - B n)`, and eq. 2 is `sum I - B n`. With
//!    `subtract_background = false` the weights are `I` as in the paper (biased towards the
//!    geometric centre of the pixel set on a pedestal). A cluster whose background-subtracted
//!    weight is not positive (possible with `Fixed` thresholds below B) falls back to raw weights.
//!    Flags: image border, exact-zero 8-neighbour (ROI window edge), saturation, partial (cut by
//!    the run capacity).
//!
//! Clusters come out in raster order of their first pixel. Pixel coordinates: the centre of
//! pixel (column, row) is (column, row). Memory is sized in [`Detector::new`]; `detect` does not
//! allocate.

/// A pixel type the core reads without conversion.
pub trait Pixel: Copy + PartialOrd + Send + Sync + 'static {
    /// Every value of the type is an integer in 0..=65535 (a counting histogram applies).
    const IS_INTEGER: bool = false;
    /// The raw value as f32 (no scaling).
    fn to_f32(self) -> f32;
    /// True for exact zero (ROI products are exactly 0 outside their windows).
    fn is_zero(self) -> bool;
    /// The smallest value of the type strictly above `t` (raw units), `None` if there is none,
    /// so that `v > t` is `v >= first_above(t)` evaluated in the pixel's own type.
    fn first_above(t: f64) -> Option<Self>;
    /// Lossless 32-bit code of the value (per-tile thresholds are stored type-independently).
    fn to_bits32(self) -> u32;
    /// Inverse of [`Pixel::to_bits32`].
    fn from_bits32(bits: u32) -> Self;
    /// The value as a count of a 65536-bin histogram: `Some` for every u8/u16, and for f32
    /// values that are integers in 0..=65535 (so that a float frame holding integers is
    /// estimated exactly like the integer frame).
    fn as_count(self) -> Option<u32>;
    /// True if any of `pixels` is `>= k`. Written branch-free so it vectorises; integer types
    /// override it with an OR of saturating differences (two vector operations per register).
    #[inline(always)]
    fn any_at_least(pixels: &[Self], k: Self) -> bool {
        let mut any = false;
        for &v in pixels {
            any |= v >= k;
        }
        any
    }
    /// The key of [`Pixel::any_seed`] for the threshold `k` (`None`: nothing is a seed), `None`
    /// if the type has no key for it.
    #[inline]
    fn seed_key(k: Option<Self>) -> Option<Self> {
        k
    }
    /// True if any of `block` is a seed by `key` (from [`Pixel::seed_key`] of the threshold `k`:
    /// `v >= k`), without a test of `k`'s special values.
    #[inline(always)]
    fn any_seed(block: &[Self; BLOCK], key: Self) -> bool {
        Self::any_at_least(block, key)
    }
    /// Bit `i` set where `block[i] >= k`.
    #[inline(always)]
    fn mask_at_least(block: &[Self; BLOCK], k: Self) -> u64 {
        let mut bytes = [0u8; BLOCK];
        for (b, &v) in bytes.iter_mut().zip(block.iter()) {
            *b = (v >= k) as u8;
        }
        pack_bits(&bytes)
    }
}

/// 64 bytes of 0 or 1 as the bits of a u64 (byte `i` to bit `i`), eight bytes at a time by one
/// multiply: with bytes `b_j` in {0, 1}, the top byte of `w * 0x0102_0408_1020_4080` is
/// `sum b_j 2^j`, without carries. The compares that make the bytes vectorise; a bit-per-pixel
/// loop does not.
#[inline(always)]
fn pack_bits(bytes: &[u8; BLOCK]) -> u64 {
    let mut m = 0u64;
    for (j, oct) in bytes.chunks_exact(8).enumerate() {
        let mut w = 0u64;
        for (i, &b) in oct.iter().enumerate() {
            w |= (b as u64) << (8 * i);
        }
        m |= (w.wrapping_mul(0x0102_0408_1020_4080) >> 56) << (8 * j);
    }
    m
}

/// `v >= k` for some `v` of an unsigned integer slice: with `k > 0`, `v >= k` iff
/// `v -sat (k - 1) != 0`, so the test is an OR of saturating differences.
macro_rules! any_at_least_unsigned {
    ($t:ty) => {
        #[inline(always)]
        fn any_at_least(pixels: &[$t], k: $t) -> bool {
            if k == 0 {
                return !pixels.is_empty();
            }
            let km1 = k - 1;
            let mut acc: $t = 0;
            for &v in pixels {
                acc |= v.saturating_sub(km1);
            }
            acc != 0
        }
        /// `k - 1`, so that the seeds are the pixels above it; `MAX` leaves none, and `k = 0`
        /// (every pixel) has no key.
        #[inline]
        fn seed_key(k: Option<$t>) -> Option<$t> {
            k.map_or(Some(<$t>::MAX), |k| k.checked_sub(1))
        }
        #[inline(always)]
        fn any_seed(block: &[$t; BLOCK], key: $t) -> bool {
            let mut acc: $t = 0;
            for &v in block {
                acc |= v.saturating_sub(key);
            }
            acc != 0
        }
    };
}

/// `floor(t) + 1` clamped below at 0, `None` above `max` (smallest integer strictly above t).
#[inline]
fn first_integer_above(t: f64, max: f64) -> Option<f64> {
    if t.is_nan() {
        return None;
    }
    if t < 0.0 {
        return Some(0.0);
    }
    if t >= max {
        return None;
    }
    // t in [0, max): the cast truncates, which is the floor (f64::floor is a libm call on baseline x86-64).
    Some((t as u64) as f64 + 1.0)
}

/// `Pixel` for an unsigned integer type: raw values compare as integers.
macro_rules! impl_unsigned_pixel {
    ($t:ty) => {
        impl Pixel for $t {
            const IS_INTEGER: bool = true;
            #[inline]
            fn to_f32(self) -> f32 {
                self as f32
            }
            #[inline]
            fn is_zero(self) -> bool {
                self == 0
            }
            #[inline]
            fn first_above(t: f64) -> Option<Self> {
                first_integer_above(t, <$t>::MAX as f64).map(|f| f as $t)
            }
            #[inline]
            fn to_bits32(self) -> u32 {
                self as u32
            }
            #[inline(always)]
            fn as_count(self) -> Option<u32> {
                Some(self as u32)
            }
            #[inline]
            fn from_bits32(bits: u32) -> Self {
                bits as $t
            }
            any_at_least_unsigned!($t);
        }
    };
}

impl_unsigned_pixel!(u8);
impl_unsigned_pixel!(u16);

impl Pixel for f32 {
    #[inline]
    fn to_f32(self) -> f32 {
        self
    }
    #[inline]
    fn is_zero(self) -> bool {
        self == 0.0
    }
    fn first_above(t: f64) -> Option<Self> {
        if t.is_nan() {
            return None;
        }
        let k = t as f32; // nearest, saturating to +-inf
        let k = if (k as f64) > t { k } else { next_up_f32(k) };
        if k == f32::INFINITY || k.is_nan() {
            None
        } else {
            Some(k)
        }
    }
    #[inline]
    fn to_bits32(self) -> u32 {
        self.to_bits()
    }
    #[inline(always)]
    fn as_count(self) -> Option<u32> {
        // The cast saturates (NaN to 0): the round trip tells integers in range from the rest.
        let u = self as u32;
        (u <= 0xFFFF && u as f32 == self).then_some(u)
    }
    #[inline]
    fn from_bits32(bits: u32) -> Self {
        f32::from_bits(bits)
    }
    /// `k`, or NaN (below nothing) for no seeds.
    #[inline]
    fn seed_key(k: Option<Self>) -> Option<Self> {
        Some(k.unwrap_or(f32::NAN))
    }
}

/// The next representable f32 above `k` (`f32::next_up`, kept local for the MSRV).
fn next_up_f32(k: f32) -> f32 {
    if k.is_nan() || k == f32::INFINITY {
        return k;
    }
    if k == 0.0 {
        return f32::from_bits(1);
    }
    let bits = k.to_bits();
    if k > 0.0 {
        f32::from_bits(bits + 1)
    } else {
        f32::from_bits(bits - 1)
    }
}

/// Image view errors.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageError {
    /// Width or height is zero, or the stride is smaller than the width.
    BadShape { width: usize, height: usize, stride: usize },
    /// The data slice is too short for the shape.
    TooShort { len: usize, need: usize },
    /// The image size differs from the configured camera.
    SizeMismatch { width: usize, height: usize, expected_width: usize, expected_height: usize },
}

impl core::fmt::Display for ImageError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ImageError::BadShape { width, height, stride } => {
                write!(f, "bad shape {width}x{height} with row stride {stride}")
            }
            ImageError::TooShort { len, need } => write!(f, "{len} pixels given, {need} needed"),
            ImageError::SizeMismatch { width, height, expected_width, expected_height } => write!(
                f,
                "image is {width}x{height} (columns x rows), the camera is {expected_width}x{expected_height}"
            ),
        }
    }
}

/// A borrowed, row-major single-channel image; `stride` is the row pitch in pixels.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a, T: Pixel> {
    data: &'a [T],
    width: usize,
    height: usize,
    stride: usize,
}

impl<'a, T: Pixel> ImageView<'a, T> {
    /// View `data` as `height` rows of `width` pixels, rows `stride` pixels apart.
    pub fn new(data: &'a [T], width: usize, height: usize, stride: usize) -> Result<Self, ImageError> {
        if width == 0 || height == 0 || stride < width {
            return Err(ImageError::BadShape { width, height, stride });
        }
        let need = (height - 1) * stride + width;
        if data.len() < need {
            return Err(ImageError::TooShort { len: data.len(), need });
        }
        Ok(Self { data, width, height, stride })
    }
    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Row pitch, pixels.
    pub fn stride(&self) -> usize {
        self.stride
    }
    /// Row `y` as a slice of `width` pixels.
    #[inline]
    pub fn row(&self, y: usize) -> &'a [T] {
        &self.data[y * self.stride..y * self.stride + self.width]
    }
}

/// How the thresholds I1 (low) and I2 (high) are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ThresholdMode {
    /// Constants `i1`, `i2` in intensity units [0, 1] (paper: from a configuration file).
    Fixed,
    /// `I1 = B + k_low * sigma`, `I2 = B + k_high * sigma` from a robust background level B and
    /// noise sigma (median / MAD of a pixel subsample, exact zeros of ROI products excluded).
    Auto,
}

/// How the background B is modelled in [`ThresholdMode::Auto`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BackgroundMode {
    /// One level and noise for the whole frame.
    Global,
    /// A coarse mesh of levels and noises (cells of `mesh_px` pixels, median-filtered and
    /// bilinearly interpolated, as SEP/SExtractor do), for vignetting, stray light and gradients.
    Local,
}

/// Detection configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectConfig {
    /// Threshold mode. Default `Auto`.
    pub threshold: ThresholdMode,
    /// Fixed low threshold I1, intensity [0, 1]. Default 0.05.
    pub i1: f64,
    /// Fixed high threshold I2, intensity [0, 1], >= i1. Default 0.10.
    pub i2: f64,
    /// Auto low threshold, background sigmas above B. Default 3.0.
    pub k_low: f64,
    /// Auto high threshold, background sigmas above B, >= k_low. Default 6.0.
    pub k_high: f64,
    /// Background model for `Auto`. Default `Local`.
    pub background: BackgroundMode,
    /// Mesh cell size of the local background, pixels. Default 64.
    pub mesh_px: u32,
    /// Subsampling step of the background estimate, pixels (every n-th row and column). Default 4.
    pub sample_step: u32,
    /// Clusters with fewer pixels are dropped. Default 1.
    pub min_pixels: u32,
    /// Subtract B before centroiding and weighted size. Default `true`.
    pub subtract_background: bool,
}

impl Default for DetectConfig {
    fn default() -> Self {
        Self {
            threshold: ThresholdMode::Auto,
            i1: 0.05,
            i2: 0.10,
            k_low: 3.0,
            k_high: 6.0,
            background: BackgroundMode::Local,
            mesh_px: 64,
            sample_step: 4,
            min_pixels: 1,
            subtract_background: true,
        }
    }
}

/// Bit flags of a cluster.
pub mod flags {
    /// The cluster touches the outer image border.
    pub const IMAGE_BORDER: u32 = 1 << 0;
    /// The cluster touches an exact-zero pixel (edge of an ROI window): possibly truncated.
    pub const ZERO_BORDER: u32 = 1 << 1;
    /// At least one pixel is at saturation.
    pub const SATURATED: u32 = 1 << 2;
    /// The cluster hit the per-cluster pixel or run capacity (its moments are partial).
    pub const PARTIAL: u32 = 1 << 3;
}

/// One detected cluster.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Cluster {
    /// Brightness centre x (eq. 1), pixels.
    pub x: f64,
    /// Brightness centre y (eq. 1), pixels.
    pub y: f64,
    /// Weighted size s (eq. 2): sum of `I - B` over the cluster, intensity units.
    pub weighted_size: f64,
    /// Number of pixels.
    pub n_pixels: u32,
    /// Peak intensity (not background subtracted), [0, 1].
    pub peak: f64,
    /// Intensity-weighted second moments about the centre, pixels^2 (sharpness evidence).
    pub mxx: f64,
    /// See `mxx`.
    pub myy: f64,
    /// See `mxx`.
    pub mxy: f64,
    /// Bounding box, inclusive: x_min, y_min, x_max, y_max.
    pub bbox: [u16; 4],
    /// Background level B at the centre, intensity.
    pub background: f64,
    /// Bit set of [`flags`].
    pub flags: u32,
}

/// Capacities of the detector, fixed at construction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectCapacity {
    /// Most clusters reported per frame; the brightest are kept on overflow. Default 1024.
    pub max_clusters: usize,
    /// Most runs (row segments) of cluster pixels per frame; also the most pending fill seeds
    /// and the most clusters before the `max_clusters` cut. Default 65536.
    pub max_runs: usize,
}

impl Default for DetectCapacity {
    fn default() -> Self {
        Self { max_clusters: 1024, max_runs: 65536 }
    }
}

/// What the detector measured on a frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DetectStats {
    /// Global (or median of the mesh) background level B, intensity.
    pub background: f64,
    /// Global (or median of the mesh) noise sigma, intensity.
    pub noise: f64,
    /// Low threshold used (at the median background), intensity.
    pub i1: f64,
    /// High threshold used, intensity.
    pub i2: f64,
    /// Fraction of sampled pixels that were exactly zero (ROI product indicator).
    pub zero_fraction: f64,
    /// More clusters than `max_clusters` were found; the faintest were dropped.
    pub cluster_overflow: bool,
    /// More runs (or pending seeds, or clusters) than `max_runs`: labelling stopped; the cluster
    /// being filled is flagged PARTIAL, clusters not reached by then are missing.
    pub run_overflow: bool,
    /// Clusters found before the capacity cut.
    pub n_found: usize,
}

/// Pixels per block of the run scan: a block entirely below the threshold is skipped after one
/// branch-free test. Also the width of a threshold tile of the local background.
const BLOCK: usize = 64;
// A block's seeds and a word of the marks line up (see `Detector::label`).
const _: () = assert!(BLOCK == 64);
/// Rows between finding a seed and filling its cluster (see [`Detector::label`]).
const SEED_LAG: usize = 16;
/// Pixels per part of a partial block (at the end of a row) tested at once.
const SUB: usize = 16;
/// Rows of a threshold tile of the local background (at most; no more than `mesh_px`).
const TILE_MAX_H: usize = 32;
/// MAD to Gaussian sigma.
const MAD_TO_SIGMA: f64 = 1.482_6;
/// Samples further than this many sigmas from the first estimate are dropped for the second.
const CLIP_SIGMAS: f64 = 5.0;
/// Fewest non-zero samples on the configured grid; below, the frame is sampled at every pixel.
const MIN_GLOBAL_SAMPLES: usize = 32;
/// Samples collected at most by the every-pixel fallback (and the least the buffers hold).
const MIN_SAMPLE_CAPACITY: usize = 4096;
/// Bins of a cell histogram, each a quarter of the global sigma wide (+-32 sigma).
const CELL_BINS: usize = 256;
// A u8 slot of the one-pass local background names any bin (and no more).
const _: () = assert!(CELL_BINS == 256);
/// Bins of the counting histogram of integer-valued data.
const HIST_BINS: usize = 65536;
const NONE: u32 = u32::MAX;

/// A run waiting in a fill: the whole stretch `x0..x1` of row `y` above the low threshold, with
/// the run it was found next to (`from_y` row, columns `px0..px1`; `from_y` NONE for the seed's).
#[derive(Debug, Clone, Copy)]
struct Pending {
    x0: u32,
    x1: u32,
    y: u32,
    from_y: u32,
    px0: u32,
    px1: u32,
}

/// Thresholds of one tile in the pixel type's 32-bit code (see [`Pixel::first_above`]).
#[derive(Debug, Clone, Copy, Default)]
struct TileKeys {
    lo: u32,
    hi: u32,
    lo_on: bool,
    /// For integer pixels (whose code is the value): `lo`, or above every value when the low
    /// threshold is off, so that the fill's test is one integer compare.
    lo_int: u32,
    /// Both thresholds are below saturation: the tile can hold seeds (a seed is a cluster
    /// pixel too).
    seed_on: bool,
    /// The key of the seed test ([`Pixel::seed_key`]) of `hi` with `seed_on`, else of no seeds;
    /// unused when a tile of the frame has none.
    seed: u32,
}

/// Moments of one cluster, raw pixel units, coordinates relative to `(x_ref, y_ref)` (its first
/// pixel) to keep the second moments precise.
#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    x_ref: f64,
    y_ref: f64,
    s0: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    sxy: f64,
    syy: f64,
    gx: f64,
    gy: f64,
    gxx: f64,
    gxy: f64,
    gyy: f64,
    n: u32,
    peak_raw: f64,
    bbox: [u32; 4],
    flags: u32,
    /// `(y << 32) | x` of the cluster's first pixel in raster order (the output order).
    first_key: u64,
}

/// What the subsampling found.
#[derive(Debug, Clone, Copy)]
struct SampleSummary {
    n: usize,
    zeros: usize,
    invalid: usize,
    min: f32,
    max: f32,
    integer: bool,
    /// The counting histogram already holds these samples.
    in_hist: bool,
}

impl SampleSummary {
    fn new() -> Self {
        Self {
            n: 0,
            zeros: 0,
            invalid: 0,
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
            integer: true,
            in_hist: false,
        }
    }
    /// Integer-valued within the counting histogram's range.
    fn is_integer(&self) -> bool {
        self.integer && self.n > 0 && self.min >= 0.0 && self.max <= (HIST_BINS - 1) as f32
    }
}

/// Hysteresis cluster detector with buffers sized at construction.
#[derive(Debug, Clone)]
pub struct Detector {
    config: DetectConfig,
    width: usize,
    height: usize,
    capacity: DetectCapacity,
    saturation: f64,
    /// Background needed by this configuration (Auto, or Fixed with subtraction).
    estimate_background: bool,
    /// Local mesh in use (Local background and more than one cell).
    local: bool,
    // Sampling grid: columns x_off + j step, rows y_off + i step.
    step: usize,
    x_off: usize,
    y_off: usize,
    // Background mesh (one cell without `local`); samples stored cell by cell.
    n_mx: usize,
    n_my: usize,
    mesh_col_start: Vec<usize>,
    mesh_row_start: Vec<usize>,
    cell_cx: Vec<f64>,
    cell_cy: Vec<f64>,
    /// Grid positions per cell.
    cell_cap: Vec<usize>,
    cell_bg: Vec<f64>,
    cell_sigma: Vec<f64>,
    mesh_tmp: Vec<f64>,
    /// The mesh with a one-cell border of linear extrapolation, `(n_mx + 2) x (n_my + 2)`.
    mesh_ext: Vec<f64>,
    /// The sampling grid, row-major `n_sy x n_sx`, pixel values as [`Pixel::to_bits32`].
    grid: Vec<u32>,
    n_sx: usize,
    n_sy: usize,
    samples: Vec<f32>,
    work: Vec<f32>,
    hist: Box<[u32; HIST_BINS]>,
    /// Counts per block of 256 histogram bins.
    coarse: Box<[u32; 256]>,
    /// Cell histograms of one mesh row (one per cell, zero between cells), and the sum of the
    /// cells' bins over the frame (when a cell needs the global level).
    band_hist: Vec<[u32; CELL_BINS]>,
    global_bins: Vec<u32>,
    /// A cell has fewer than 4 grid positions: never enough for a local estimate.
    small_cells: bool,
    /// Bin of every count in a cell histogram of the one-pass local background (zero to bin 0,
    /// see [`Detector::estimate_local_integer`]), for the bins `bin_key` (base, width).
    bin_slot: Box<[u8; HIST_BINS]>,
    bin_key: Option<(i64, u64)>,
    // Threshold tiles: CHUNK columns (or the whole row) by tile_h rows.
    tile_h: usize,
    n_tx: usize,
    n_ty: usize,
    /// Mesh interpolation position of each tile column / row centre (fixed geometry).
    tile_ix: Vec<(usize, usize, f64)>,
    tile_iy: Vec<(usize, usize, f64)>,
    tile_keys: Vec<TileKeys>,
    /// Every tile has a seed key: the scan tests whole blocks by it (see [`seeds_of_block`]).
    seed_keyed: bool,
    // This frame's global background and noise, raw units (in the one-pass local background,
    // the mesh's medians unless a cell took the global level).
    bg: f64,
    sigma: f64,
    // Labelling: one bit per pixel (rows of `visited_wpr` words) marks the pixels already in
    // a cluster; pending fill seeds and the clusters found, both of capacity max_runs.
    visited: Vec<u64>,
    visited_wpr: usize,
    /// First tile of each row's tile row (`(y / tile_h) * n_tx`).
    tile_row: Vec<usize>,
    stack: Vec<Pending>,
    /// Seed masks (pixels above the high threshold) of the last SEED_LAG rows, one word per block.
    seed_ring: Vec<u64>,
    seed_any: Vec<bool>,
    accs: Vec<Acc>,
    rank: Vec<f64>,
    rank_tmp: Vec<f64>,
    /// Each mesh row's (B, sigma) interpolated along x at the tile column centres, `n_my x n_tx`
    /// (see [`Detector::set_thresholds`]).
    mesh_at_tile_x: Vec<(f64, f64)>,
}

fn config_error(field: &'static str, reason: impl Into<String>) -> crate::Error {
    crate::Error::Config { field, reason: reason.into() }
}

/// Median of a slice by selection (upper median for even lengths); reorders the slice.
fn select_median(buf: &mut [f32]) -> f64 {
    if buf.is_empty() {
        return 0.0;
    }
    let k = buf.len() / 2;
    let (_, m, _) = buf.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *m as f64
}

/// Robust (median, sigma) of `values` by selection, clipped once at 5 sigma; `work` must be at
/// least as long as `values`.
fn selection_stats(values: &[f32], work: &mut [f32]) -> (f64, f64) {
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
fn hist_median_mad(counts: &[u32], e0: f64, w: f64) -> Option<(f64, f64)> {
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
fn hist_robust(counts: &[u32], n: u64, e0: f64, w: f64, guard_bins: bool) -> Option<(f64, f64)> {
    hist_robust_from(counts, n, (0, 0), e0, w, guard_bins)
}

/// [`hist_robust`] with the first median scan started at `start` (see [`median_bin`]).
fn hist_robust_from(counts: &[u32], n: u64, start: (usize, u64), e0: f64, w: f64, guard_bins: bool) -> Option<(f64, f64)> {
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

/// Linear interpolation position on a sorted axis of centres: (i0, i1, t) with
/// `value = v[i0] (1 - t) + v[i1] t`. Beyond the outermost centres (at most half a cell, to the
/// image edge) the end pair is extrapolated linearly, so that a gradient holds up to the border.
fn axis_position(centres: &[f64], x: f64) -> (usize, usize, f64) {
    let n = centres.len();
    if n <= 1 || !x.is_finite() {
        return (0, 0, 0.0);
    }
    let i = centres.partition_point(|&c| c <= x).saturating_sub(1).min(n - 2);
    let span = centres[i + 1] - centres[i];
    let t = if span > 0.0 { (x - centres[i]) / span } else { 0.0 };
    (i, i + 1, t.clamp(-1.0, 2.0))
}

/// True if any pixel is `>= k`: branch-free over fixed-size blocks so that it becomes vector
/// compares (about half an instruction a pixel for u16 on baseline x86-64).
#[inline(always)]
fn any_at_least<T: Pixel>(pixels: &[T], k: T) -> bool {
    // Fixed lengths let the compiler unroll into straight vector code.
    if let Ok(full) = <&[T; BLOCK]>::try_from(pixels) {
        return T::any_at_least(full, k);
    }
    if let Ok(full) = <&[T; 8]>::try_from(pixels) {
        return T::any_at_least(full, k);
    }
    // A partial block (the end of a row): whole SUB-pixel parts, then the rest.
    let mut parts = pixels.chunks_exact(SUB);
    let mut any = false;
    for part in &mut parts {
        if let Ok(full) = <&[T; SUB]>::try_from(part) {
            any |= T::any_at_least(full, k);
        }
    }
    any | T::any_at_least(parts.remainder(), k)
}

/// Whole-count cell bins of integer samples: bin `(u - base) * m >> 24` in fixed point (see
/// `cell_stats`), or `u - base` with `UNIT` (bins of one count, `base` within i32 range), clamped
/// to the histogram's ends.
#[derive(Debug, Clone, Copy)]
struct IntBins {
    base: i64,
    int_max: i64,
    m: u64,
}

impl IntBins {
    #[inline(always)]
    fn bin<const UNIT: bool>(&self, u: u32) -> usize {
        if UNIT {
            (u as i32 - self.base as i32).clamp(0, CELL_BINS as i32 - 1) as usize
        } else {
            let d = (u as i64 - self.base).clamp(0, self.int_max);
            ((d as u64 * self.m) >> 24).min(CELL_BINS as u64 - 1) as usize
        }
    }
}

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

/// The count below the centre bin of a cell histogram, where the cell's median scan starts
/// (the cells' medians are near it).
#[inline(always)]
fn count_below_centre(h: &[u32; CELL_BINS]) -> u32 {
    h[..CELL_BINS / 2].iter().sum()
}

/// Count a cell's integer samples (zeros excluded) into two histograms of CELL_BINS bins,
/// alternating, so that neighbours in the same bin do not wait on each other's increment;
/// returns the number counted.
#[inline(always)]
fn count_cell<const UNIT: bool>(cells: &[u32], counts: &mut [u32; CELL_BINS], counts_b: &mut [u32; CELL_BINS], bins: IntBins) -> usize {
    let mut fill = 0usize;
    let mut pairs = cells.chunks_exact(2);
    for p in &mut pairs {
        let (u, v) = (p[0], p[1]);
        counts[bins.bin::<UNIT>(u)] += (u != 0) as u32;
        counts_b[bins.bin::<UNIT>(v)] += (v != 0) as u32;
        fill += (u != 0) as usize + (v != 0) as usize;
    }
    for &u in pairs.remainder() {
        counts[bins.bin::<UNIT>(u)] += (u != 0) as u32;
        fill += (u != 0) as usize;
    }
    fill
}

/// Median of nine values by a fixed network of 19 compare-exchanges: branch-free, where a sort
/// by insertion mispredicts on every mesh cell; written out so that the values stay in registers.
// Only p4 is read at the end: the other outputs of the last exchanges are unused.
#[allow(unused_assignments)]
#[inline]
fn median9(p: [f64; 9]) -> f64 {
    let [mut p0, mut p1, mut p2, mut p3, mut p4, mut p5, mut p6, mut p7, mut p8] = p;
    macro_rules! ce {
        ($($a:ident $b:ident),*) => {$(
            let (x, y) = ($a, $b);
            $a = x.min(y);
            $b = x.max(y);
        )*};
    }
    ce!(p1 p2, p4 p5, p7 p8, p0 p1, p3 p4, p6 p7, p1 p2, p4 p5, p7 p8, p0 p3);
    ce!(p5 p8, p4 p7, p3 p6, p1 p4, p2 p5, p4 p7, p4 p2, p6 p4, p4 p2);
    p4
}

/// Median of f64 values by selection (mean of the two middle values for even lengths).
fn median_f64(v: &mut [f64]) -> f64 {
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

/// [`seeds_of`] of a whole block by the tile's seed key (`block.len() == BLOCK`, else no seeds):
/// one load per block instead of the tests of `seed_on` and of the threshold's special values.
#[inline(always)]
fn seeds_of_block<T: Pixel>(block: &[T], tile: TileKeys) -> u64 {
    let Ok(full) = <&[T; BLOCK]>::try_from(block) else { return 0 };
    if !T::any_seed(full, T::from_bits32(tile.seed)) {
        return 0;
    }
    T::mask_at_least(full, T::from_bits32(tile.hi))
}

/// The pixels of a block at or above the high threshold of its tile: the seeds of clusters (the
/// low threshold never exceeds the high one, so every seed is a cluster pixel).
#[inline(always)]
fn seeds_of<T: Pixel>(block: &[T], tile: TileKeys) -> u64 {
    let khi = T::from_bits32(tile.hi);
    if !(tile.seed_on && any_at_least(block, khi)) {
        return 0;
    }
    match <&[T; BLOCK]>::try_from(block) {
        Ok(full) => T::mask_at_least(full, khi),
        Err(_) => {
            // The partial block at the end of a row.
            let mut m = 0u64;
            for (i, &v) in block.iter().enumerate().take(BLOCK) {
                m |= ((v >= khi) as u64) << i;
            }
            m
        }
    }
}

/// A cluster's moments in exact integers, for integer pixels on frames small enough that no sum
/// reaches 2^53 (see [`int_saturation`]): the f64 sums of the same integers would be exact too,
/// so the result is the same, without a conversion and four multiplies per pixel in floating
/// point. Offsets from the cluster's first seed, as in [`Acc`].
#[derive(Debug, Clone, Copy, Default)]
struct IntSums {
    /// Sums of `I`, `I dx`, `I dy`, `I dx^2`, `I dx dy`, `I dy^2`.
    s: [i64; 6],
    /// Sums of `dx`, `dy`, `dx^2`, `dx dy`, `dy^2`.
    g: [i64; 5],
    /// Largest raw value, -1 before the first pixel.
    peak: i64,
}

impl IntSums {
    /// Add the run `[x0, x1)` of `row` at offsets `dx0` (of `x0`) and `dy`, values clipped at `cap`.
    #[inline(always)]
    fn add_run<T: Pixel>(&mut self, row: &[T], x0: usize, x1: usize, dx0: i64, dy: i64, cap: u32) {
        let (mut s0, mut sx, mut sxx, mut peak) = (0i64, 0i64, 0i64, self.peak);
        for (dx, &v) in (dx0..).zip(row.get(x0..x1).unwrap_or(&[])) {
            let raw = v.to_bits32();
            peak = peak.max(raw as i64);
            let val = raw.min(cap) as i64;
            s0 += val;
            sx += val * dx;
            sxx += val * dx * dx;
        }
        self.peak = peak;
        // Geometric sums of the run in closed form.
        let n = (x1 - x0) as i64;
        // Unsigned divisions of the (nonnegative) sums of 0..n and its squares: a shift and a
        // multiply, no sign fix-up.
        let (tri, sq) = {
            let m = n as u64;
            ((m * m.wrapping_sub(1) / 2) as i64, (m.wrapping_sub(1) * m * (2 * m).wrapping_sub(1) / 6) as i64)
        };
        let gx = n * dx0 + tri;
        let gxx = n * dx0 * dx0 + 2 * dx0 * tri + sq;
        let [a0, ax, ay, axx, axy, ayy] = &mut self.s;
        *a0 += s0;
        *ax += sx;
        *ay += dy * s0;
        *axx += sxx;
        *axy += dy * sx;
        *ayy += dy * dy * s0;
        let [bx, by, bxx, bxy, byy] = &mut self.g;
        *bx += gx;
        *by += dy * n;
        *bxx += gxx;
        *bxy += dy * gx;
        *byy += dy * dy * n;
    }

    /// The sums into `acc` (exact conversions: every sum is below 2^53).
    fn store(&self, acc: &mut Acc) {
        let f = |v: i64| v as f64;
        let [s0, sx, sy, sxx, sxy, syy] = self.s.map(f);
        let [gx, gy, gxx, gxy, gyy] = self.g.map(f);
        (acc.s0, acc.sx, acc.sy, acc.sxx, acc.sxy, acc.syy) = (s0, sx, sy, sxx, sxy, syy);
        (acc.gx, acc.gy, acc.gxx, acc.gxy, acc.gyy) = (gx, gy, gxx, gxy, gyy);
        acc.peak_raw = if self.peak < 0 { f64::NEG_INFINITY } else { self.peak as f64 };
    }
}

/// The value at which integer pixels clip (`u32::MAX`: never) if a cluster's moments may be
/// summed in integers ([`IntSums`]) with the same result as in f64: integer pixel type, clipped
/// values integers too (integer `sat`, or none reaching it), and a frame small enough that
/// no sum over any set of its pixels reaches 2^53 (65535 times the largest of the sums of
/// `dx^2`, `dy^2`, `|dx dy|` and 1 over a whole frame, offsets from any pixel); 752x580 needs
/// 2^52.3.
fn int_saturation<T: Pixel>(w: usize, h: usize, sat: f64) -> Option<u32> {
    if !T::IS_INTEGER {
        return None;
    }
    let cap = if sat >= 65535.0 {
        u32::MAX
    } else if (sat as u32) as f64 == sat {
        sat as u32
    } else {
        return None;
    };
    let (w, h) = (w as f64, h as f64);
    let sq = |n: f64| (n - 1.0) * n * (2.0 * n - 1.0) / 6.0;
    let tri = |n: f64| n * (n - 1.0) / 2.0;
    let bound = (h * sq(w)).max(w * sq(h)).max(tri(w) * tri(h)).max(w * h);
    // A margin for the rounding of this bound.
    (65535.0 * bound < 0.99 * 9_007_199_254_740_992.0).then_some(cap)
}

/// Add the run `[x0, x1)` of row `y` to a cluster's moments and peak in floating point.
#[inline]
fn accumulate_run<T: Pixel>(acc: &mut Acc, row: &[T], x0: usize, x1: usize, y: usize, sat: f64) {
    let dy = y as f64 - acc.y_ref;
    let (mut s0, mut sx, mut sxx, mut gx, mut gxx) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut peak = acc.peak_raw;
    for (i, &v) in row.get(x0..x1).unwrap_or(&[]).iter().enumerate() {
        let raw = v.to_f32() as f64;
        let val = raw.clamp(0.0, sat);
        let dx = (x0 + i) as f64 - acc.x_ref;
        s0 += val;
        sx += val * dx;
        sxx += val * dx * dx;
        gx += dx;
        gxx += dx * dx;
        peak = peak.max(raw);
    }
    acc.peak_raw = peak;
    let len = (x1 - x0) as f64;
    acc.s0 += s0;
    acc.sx += sx;
    acc.sy += dy * s0;
    acc.sxx += sxx;
    acc.sxy += dy * sx;
    acc.syy += dy * dy * s0;
    acc.gx += gx;
    acc.gy += dy * len;
    acc.gxx += gxx;
    acc.gxy += dy * gx;
    acc.gyy += dy * dy * len;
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
    /// Detector for `width x height` frames with saturation value `saturation`.
    ///
    /// Validates the configuration (the error names the field, e.g. `detect.k_low`) and sizes
    /// every buffer: about `12 * width * height / sample_step^2` bytes of samples (at least
    /// 48 KiB), 256 KiB of histogram, 128 KiB of cell bin slots, one bit per pixel of marks, and
    /// about 180 bytes per run of `capacity.max_runs` (touched only as clusters occur).
    pub fn new(
        config: DetectConfig,
        width: usize,
        height: usize,
        saturation: f64,
        capacity: DetectCapacity,
    ) -> crate::Result<Self> {
        let c = &config;
        if !(c.i1.is_finite() && (0.0..=1.0).contains(&c.i1)) {
            return Err(config_error("detect.i1", "must be in [0, 1]"));
        }
        if !(c.i2.is_finite() && c.i2 >= c.i1 && c.i2 <= 1.0) {
            return Err(config_error("detect.i2", "must be in [i1, 1]"));
        }
        if !(c.k_low.is_finite() && c.k_low > 0.0) {
            return Err(config_error("detect.k_low", "must be finite and > 0"));
        }
        if !(c.k_high.is_finite() && c.k_high >= c.k_low) {
            return Err(config_error("detect.k_high", "must be finite and >= k_low"));
        }
        if c.mesh_px < 4 {
            return Err(config_error("detect.mesh_px", "must be at least 4"));
        }
        if c.sample_step == 0 {
            return Err(config_error("detect.sample_step", "must be at least 1"));
        }
        if c.min_pixels == 0 {
            return Err(config_error("detect.min_pixels", "must be at least 1"));
        }
        if width == 0 || height == 0 || width > 65536 || height > 65536 {
            return Err(config_error(
                "camera.width",
                format!("image {width}x{height} must be 1..=65536 on each side"),
            ));
        }
        if !(saturation.is_finite() && saturation > 0.0) {
            return Err(config_error(
                "camera.saturation",
                format!("must be finite and > 0, got {saturation}"),
            ));
        }
        if capacity.max_clusters == 0 {
            return Err(config_error("capacities.max_clusters", "must be at least 1"));
        }
        if capacity.max_runs == 0 || capacity.max_runs >= NONE as usize {
            return Err(config_error("capacities.max_runs", "must be in 1..2^32-1"));
        }

        let estimate_background = c.threshold == ThresholdMode::Auto || c.subtract_background;
        let step = c.sample_step as usize;
        let x_off = (step / 2).min(width - 1);
        let y_off = (step / 2).min(height - 1);
        let n_sx = (width - x_off).div_ceil(step);
        let n_sy = (height - y_off).div_ceil(step);
        let mesh = c.mesh_px as usize;
        // The mesh serves the thresholds of `Auto`; `Fixed` subtracts the global level.
        let want_local = c.background == BackgroundMode::Local && c.threshold == ThresholdMode::Auto;
        let (mesh_w, mesh_h) = if want_local { (mesh, mesh) } else { (width, height) };
        let n_mx = width.div_ceil(mesh_w);
        let n_my = height.div_ceil(mesh_h);
        let local = want_local && n_mx * n_my > 1;
        // First sampled index at or after a cell edge: ceil((edge - off) / step).
        let start_of = |edge: usize, off: usize, n: usize| -> usize {
            if edge <= off {
                0
            } else {
                (edge - off).div_ceil(step).min(n)
            }
        };
        let mesh_col_start: Vec<usize> = (0..=n_mx).map(|cx| start_of(cx * mesh_w, x_off, n_sx)).collect();
        let mesh_row_start: Vec<usize> = (0..=n_my).map(|cy| start_of(cy * mesh_h, y_off, n_sy)).collect();
        let centre = |i: usize, size: usize, total: usize| {
            let a = i * size;
            (a + ((i + 1) * size).min(total) - 1) as f64 * 0.5
        };
        let cell_cx: Vec<f64> = (0..n_mx).map(|i| centre(i, mesh_w, width)).collect();
        let cell_cy: Vec<f64> = (0..n_my).map(|i| centre(i, mesh_h, height)).collect();
        let n_cells = n_mx * n_my;
        let mut cell_cap = Vec::with_capacity(n_cells);
        let total = n_sx * n_sy;
        for cy in 0..n_my {
            for cx in 0..n_mx {
                let cap = (mesh_col_start[cx + 1] - mesh_col_start[cx])
                    * (mesh_row_start[cy + 1] - mesh_row_start[cy]);
                cell_cap.push(cap);
            }
        }
        let sample_capacity = total.max(MIN_SAMPLE_CAPACITY);
        // Local thresholds per BLOCK columns (so a scan block never straddles two tiles).
        let (tile_w, tile_h) = if local { (BLOCK, TILE_MAX_H.min(mesh)) } else { (width, height) };
        let n_tx = width.div_ceil(tile_w);
        let n_ty = height.div_ceil(tile_h);
        let n_tiles = n_tx * n_ty;
        let tile_ix = (0..n_tx).map(|i| axis_position(&cell_cx, centre(i, tile_w, width))).collect();
        let tile_iy = (0..n_ty).map(|i| axis_position(&cell_cy, centre(i, tile_h, height))).collect();
        let max_runs = capacity.max_runs;
        // A fixed-size histogram: indexing by a u16 value needs no bounds check.
        let hist: Box<[u32; HIST_BINS]> = vec![0u32; HIST_BINS]
            .into_boxed_slice()
            .try_into()
            .map_err(|_| config_error("detect", "histogram allocation"))?;
        let bin_slot: Box<[u8; HIST_BINS]> = vec![0u8; HIST_BINS]
            .into_boxed_slice()
            .try_into()
            .map_err(|_| config_error("detect", "histogram allocation"))?;
        Ok(Self {
            config,
            width,
            height,
            capacity,
            saturation,
            estimate_background,
            local,
            step,
            x_off,
            y_off,
            n_mx,
            n_my,
            mesh_col_start,
            mesh_row_start,
            cell_cx,
            cell_cy,
            small_cells: cell_cap.iter().any(|&c| c < 4),
            cell_cap,
            cell_bg: vec![0.0; n_cells],
            cell_sigma: vec![0.0; n_cells],
            mesh_tmp: vec![0.0; n_cells],
            mesh_ext: vec![0.0; (n_mx + 2) * (n_my + 2)],
            grid: vec![0; total],
            n_sx,
            n_sy,
            samples: vec![0.0; sample_capacity],
            work: vec![0.0; sample_capacity],
            hist,
            coarse: Box::new([0; 256]),
            band_hist: vec![[0; CELL_BINS]; if local { n_mx } else { 0 }],
            global_bins: vec![0; CELL_BINS],
            bin_slot,
            bin_key: None,
            tile_h,
            n_tx,
            n_ty,
            tile_ix,
            tile_iy,
            tile_keys: vec![TileKeys::default(); n_tiles],
            seed_keyed: false,
            bg: 0.0,
            sigma: 0.0,
            visited: vec![0; width.div_ceil(64) * height],
            visited_wpr: width.div_ceil(64),
            tile_row: (0..height).map(|y| (y / tile_h) * n_tx).collect(),
            stack: Vec::with_capacity(max_runs),
            seed_ring: vec![0; SEED_LAG * width.div_ceil(BLOCK)],
            seed_any: vec![false; SEED_LAG],
            accs: Vec::with_capacity(max_runs),
            rank: Vec::with_capacity(max_runs),
            rank_tmp: Vec::with_capacity(max_runs),
            mesh_at_tile_x: vec![(0.0, 0.0); if local { n_my * n_tx } else { 0 }],
        })
    }

    /// Detect clusters; clears and fills `out` (never beyond `capacity.max_clusters`; `out`
    /// should be created with that capacity so this does not allocate).
    pub fn detect<T: Pixel>(
        &mut self,
        image: &ImageView<'_, T>,
        out: &mut Vec<Cluster>,
    ) -> Result<DetectStats, ImageError> {
        if image.width() != self.width || image.height() != self.height {
            return Err(ImageError::SizeMismatch {
                width: image.width(),
                height: image.height(),
                expected_width: self.width,
                expected_height: self.height,
            });
        }
        out.clear();
        let mut stats = DetectStats::default();
        if self.estimate_background {
            self.touch_grid_rows(image);
            self.estimate(image, &mut stats);
        } else {
            self.bg = 0.0;
            self.sigma = 0.0;
        }
        self.set_thresholds::<T>(&mut stats);
        let run_overflow = self.label(image);
        stats.run_overflow = run_overflow;
        let n_slots = self.accs.len();
        self.emit(n_slots, out, &mut stats);
        Ok(stats)
    }

    /// Read one pixel of every cache line of the sampled rows, before the background passes
    /// read them sample by sample. A fresh frame is not in cache, and those passes, dense in
    /// work per line and a new page every row, keep only a few misses in flight; these loads
    /// are independent and few, so many misses overlap (measured: most of the cost of a cold
    /// frame's background estimate). The value is discarded.
    fn touch_grid_rows<T: Pixel>(&self, image: &ImageView<'_, T>) {
        let per_line = (64 / core::mem::size_of::<T>()).max(1);
        let mut acc = 0u32;
        for i in 0..self.n_sy {
            let row = image.row(self.y_off + i * self.step);
            // Whole chunks, then the rest: `chunks` costs a length computation per line.
            let chunks = row.chunks_exact(per_line);
            acc ^= chunks.remainder().first().map_or(0, |v| v.to_bits32());
            for c in chunks {
                acc ^= c[0].to_bits32();
            }
            acc ^= row.last().map_or(0, |v| v.to_bits32());
        }
        core::hint::black_box(acc);
    }

    /// The configuration.
    pub fn config(&self) -> &DetectConfig {
        &self.config
    }

    /// The background level B and noise sigma at a pixel position in the last frame, intensity
    /// (zero when no background is estimated: `Fixed` without subtraction).
    pub fn background_at(&self, x: f64, y: f64) -> (f64, f64) {
        let (b, s) = self.background_raw_at(x, y);
        (b / self.saturation, s / self.saturation)
    }

    fn background_raw_at(&self, x: f64, y: f64) -> (f64, f64) {
        if !self.local {
            return (self.bg, self.sigma);
        }
        self.mesh_bilinear(axis_position(&self.cell_cx, x), axis_position(&self.cell_cy, y))
    }

    /// B of [`Detector::background_raw_at`] alone (the clusters need no sigma).
    fn background_level_raw_at(&self, x: f64, y: f64) -> f64 {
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
    fn mesh_bilinear(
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

    /// Subsample on the grid (row-major, zeros included); integer pixel types are counted into the
    /// histogram on the way, zeros in bin 0.
    fn sample_grid<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> SampleSummary {
        let (step, x_off, n_sx, local) = (self.step, self.x_off, self.n_sx, self.local);
        let Self { grid, hist, coarse, .. } = self;
        // Smallest non-zero value minus one (zeros wrap to u32::MAX) and largest value, kept in
        // registers: the coarse block counts are summed from the histogram afterwards, since
        // counting them here would chain every sample through one memory location (the
        // background's block) and serialise the loop.
        let (mut min_m1, mut max) = (u32::MAX, 0u32);
        for i in 0..self.n_sy {
            let row = image.row(self.y_off + i * step);
            let src = row.get(x_off..).unwrap_or(&[]);
            let dst = grid.get_mut(i * n_sx..(i + 1) * n_sx).unwrap_or(&mut []);
            if T::IS_INTEGER && !local {
                // Only the histogram is needed: the grid serves the mesh. (chunks_exact: `chunks`
                // and `step_by` cost a length check per sample.)
                let mut count = |v: T| {
                    let u = v.to_bits32() & 0xFFFF;
                    hist[u as usize] += 1;
                    min_m1 = min_m1.min(u.wrapping_sub(1));
                    max = max.max(u);
                };
                // The whole chunks, then the rest (a chained iterator tests which part it is in
                // at every sample).
                let mut chunks = src.chunks_exact(step);
                for c in &mut chunks {
                    if let Some(&v) = c.first() {
                        count(v);
                    }
                }
                if let Some(&v) = chunks.remainder().first() {
                    count(v);
                }
            } else if T::IS_INTEGER {
                for (d, &v) in dst.iter_mut().zip(src.iter().step_by(step)) {
                    let u = v.to_bits32() & 0xFFFF;
                    *d = u;
                    hist[u as usize] += 1;
                    min_m1 = min_m1.min(u.wrapping_sub(1));
                    max = max.max(u);
                }
            } else {
                for (d, &v) in dst.iter_mut().zip(src.iter().step_by(step)) {
                    *d = v.to_bits32();
                }
            }
        }
        let mut s = SampleSummary::new();
        if T::IS_INTEGER {
            // Zeros are "no data": out of the histogram.
            s.zeros = hist[0] as usize;
            hist[0] = 0;
            s.n = grid.len() - s.zeros;
            s.in_hist = true;
            if s.n > 0 {
                let (vmin, vmax) = ((min_m1 + 1).min(0xFFFF) as usize, (max as usize).min(0xFFFF));
                for b in vmin >> 8..=vmax >> 8 {
                    coarse[b] = hist[b << 8..(b << 8) + 256].iter().sum();
                }
                s.min = vmin as f32;
                s.max = vmax as f32;
            }
        } else {
            let (mut fmin, mut fmax, mut integer) = (f32::INFINITY, f32::NEG_INFINITY, true);
            for &u in grid.iter() {
                let v = T::from_bits32(u);
                let f = v.to_f32();
                if v.is_zero() {
                    s.zeros += 1;
                } else if !f.is_finite() {
                    s.invalid += 1;
                } else {
                    s.n += 1;
                    fmin = fmin.min(f);
                    fmax = fmax.max(f);
                    integer &= f == (f as i32) as f32;
                }
            }
            s.min = fmin;
            s.max = fmax;
            s.integer = integer;
        }
        s
    }

    /// Clear the counting histogram after use (only the 256-bin blocks that were touched).
    fn clear_hist(&mut self) {
        for b in 0..256 {
            if self.coarse[b] > 0 {
                self.hist[b << 8..(b << 8) + 256].fill(0);
                self.coarse[b] = 0;
            }
        }
        self.hist[0..256].fill(0);
    }

    /// Clear the counting histogram over values `vmin..=vmax` (nothing when vmin > vmax).
    fn clear_hist_range(&mut self, vmin: u32, vmax: u32) {
        if vmin <= vmax {
            if let Some(h) = self.hist.get_mut(vmin as usize..=(vmax as usize).min(HIST_BINS - 1)) {
                h.fill(0);
            }
        }
    }

    /// Every-pixel fallback for nearly empty (ROI) frames: contiguous samples, up to the buffer.
    fn sample_dense<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> SampleSummary {
        let mut s = SampleSummary::new();
        let cap = self.samples.len();
        'rows: for y in 0..self.height {
            for &v in image.row(y) {
                if s.n >= cap {
                    break 'rows;
                }
                if v.is_zero() {
                    continue;
                }
                let f = v.to_f32();
                if !f.is_finite() {
                    continue;
                }
                self.samples[s.n] = f;
                s.n += 1;
                s.min = s.min.min(f);
                s.max = s.max.max(f);
                if !T::IS_INTEGER && f != (f as i32) as f32 {
                    s.integer = false;
                }
            }
        }
        s
    }

    /// Non-zero finite grid values as f32 into `samples`, returning their count.
    fn compact_grid<T: Pixel>(&mut self) -> usize {
        let mut k = 0;
        for &u in self.grid.iter() {
            let v = T::from_bits32(u);
            let f = v.to_f32();
            if !v.is_zero() && f.is_finite() {
                if let Some(d) = self.samples.get_mut(k) {
                    *d = f;
                    k += 1;
                }
            }
        }
        k
    }

    /// Robust global (median, sigma): `dense` = contiguous `samples[..n]`, else the grid.
    fn global_stats<T: Pixel>(&mut self, s: &SampleSummary, dense: bool) -> (f64, f64) {
        if s.n == 0 {
            self.clear_hist();
            return (0.0, 0.0);
        }
        if s.is_integer() {
            if !s.in_hist {
                let n = if dense { s.n } else { self.compact_grid::<T>() };
                for k in 0..n {
                    let u = (self.samples[k] as usize).min(HIST_BINS - 1);
                    self.hist[u] += 1;
                    self.coarse[u >> 8] += 1;
                }
            }
            let r = self.integer_stats(s);
            self.clear_hist();
            return r;
        }
        let n = if dense { s.n } else { self.compact_grid::<T>() };
        selection_stats(&self.samples[..n], &mut self.work[..n])
    }

    /// Counting-histogram statistics of integer-valued samples (already in the histogram).
    fn integer_stats(&mut self, s: &SampleSummary) -> (f64, f64) {
        let vmin = s.min as usize;
        let vmax = (s.max as usize).min(HIST_BINS - 1);
        let n = s.n as u64;
        let (hist, coarse) = (&self.hist, &self.coarse);
        let kth = |k: u64| -> usize {
            let mut acc = 0u64;
            let mut cb = vmin >> 8;
            while cb < (vmax >> 8) {
                let c = coarse[cb] as u64;
                if acc + c > k {
                    break;
                }
                acc += c;
                cb += 1;
            }
            let mut v = (cb << 8).max(vmin);
            while v <= vmax {
                acc += hist[v] as u64;
                if acc > k {
                    return v;
                }
                v += 1;
            }
            vmax
        };
        // First pass: median and a percentile sigma, robust to any number of bright samples.
        let m0 = kth(n / 2) as f64;
        let p16 = kth((0.158_655 * n as f64) as u64) as f64;
        let p84 = kth(((0.841_345 * n as f64) as u64).min(n - 1)) as f64;
        let h = (CLIP_SIGMAS * 0.5 * (p84 - p16)).max(3.0);
        let lo = ((m0 - h).floor().max(vmin as f64)) as usize;
        let hi = ((m0 + h).ceil().min(vmax as f64)) as usize;
        // Second pass inside the clip window, the CDF interpolated in each integer bin.
        match hist_median_mad(&self.hist[lo..=hi], lo as f64 - 0.5, 1.0) {
            Some((m, mad)) => (m, MAD_TO_SIGMA * mad),
            None => (m0, 0.5 * (p84 - p16)),
        }
    }

    /// Background estimate of the frame: global, then the mesh in `Local`.
    fn estimate<T: Pixel>(&mut self, image: &ImageView<'_, T>, stats: &mut DetectStats) {
        if self.local && self.estimate_local_integer(image, stats) {
            return;
        }
        let mut s = self.sample_grid(image);
        let total = s.n + s.zeros + s.invalid;
        stats.zero_fraction = if total > 0 { s.zeros as f64 / total as f64 } else { 0.0 };
        let mut dense = false;
        if s.n < MIN_GLOBAL_SAMPLES && self.step > 1 {
            let d = self.sample_dense(image);
            if d.n > s.n {
                self.clear_hist();
                s = d;
                dense = true;
            }
        }
        let (bg, sigma) = self.global_stats::<T>(&s, dense);
        self.bg = if bg.is_finite() { bg } else { 0.0 };
        self.sigma = if sigma.is_finite() { sigma.max(0.0) } else { 0.0 };
        let sat = self.saturation;
        if self.local {
            if dense {
                self.cell_bg.fill(self.bg);
                self.cell_sigma.fill(self.sigma);
            } else {
                self.cell_stats::<T>(&s);
                self.median_filter_mesh();
            }
            let n_cells = self.cell_bg.len();
            self.mesh_tmp.copy_from_slice(&self.cell_bg);
            let b_med = median_f64(&mut self.mesh_tmp[..n_cells]);
            self.mesh_tmp.copy_from_slice(&self.cell_sigma);
            let s_med = median_f64(&mut self.mesh_tmp[..n_cells]);
            stats.background = b_med / sat;
            stats.noise = s_med / sat;
        } else {
            stats.background = self.bg / sat;
            stats.noise = self.sigma / sat;
        }
    }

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
    fn estimate_local_integer<T: Pixel>(&mut self, image: &ImageView<'_, T>, stats: &mut DetectStats) -> bool {
        let (step, x_off, y_off) = (self.step, self.x_off, self.y_off);
        // Any sample that is not an integer count (f32 frames) sends the frame to the general
        // path; `code` then stands in with a value that is counted nowhere.
        let not_counts = core::cell::Cell::new(false);
        let code = |v: T| match v.as_count() {
            Some(u) => u,
            None => {
                not_counts.set(true);
                0
            }
        };
        // First level: a sparse subsample into the counting histogram.
        let mut pre = SampleSummary::new();
        let (n_pre, zeros_pre, vmin, vmax, pre_counts) = self.first_level_counts(image);
        pre.zeros = zeros_pre;
        pre.n = n_pre - zeros_pre;
        if pre.n < MIN_GLOBAL_SAMPLES || !pre_counts {
            self.clear_hist_range(vmin, vmax);
            return false;
        }
        for b in vmin >> 8..=vmax >> 8 {
            self.coarse[b as usize] = self.hist[(b as usize) << 8..((b as usize) << 8) + 256].iter().sum();
        }
        pre.min = vmin as f32;
        pre.max = vmax as f32;
        pre.in_hist = true;
        let (c0, s0) = self.integer_stats(&pre);
        self.clear_hist();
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
        let (n_mx, n_my) = (self.n_mx, self.n_my);
        // The global level serves only the cells without local information (NaN below), which
        // need exact zeros (or fewer than 4 grid positions): the cells add their histograms to
        // the global one when the first level saw a zero, and otherwise the grid is counted again
        // in the rare frame that needs it.
        let sum_global = zeros_pre > 0 || self.small_cells;
        let Self { band_hist, global_bins, mesh_col_start, mesh_row_start, cell_bg, cell_sigma, cell_cap, bin_slot, .. } = self;
        let slot: &[u8; HIST_BINS] = bin_slot;
        if sum_global {
            global_bins.fill(0);
        }
        let mut zeros = 0usize;
        let mut n_total = 0usize;
        // Leading cells whose row parts are whole CELL_ROW_PX-pixel pieces of the row at step 4
        // (cell k from pixel k CELL_ROW_PX on): counted two by two by the fixed-length loop.
        let per_cell = CELL_ROW_PX / 4;
        let n_fast = if step == 4 {
            mesh_col_start.iter().skip(1).enumerate().take_while(|&(k, &s)| s == (k + 1) * per_cell).count()
        } else {
            0
        };
        let mut any_nan = false;
        for cy in 0..n_my {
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
                    let (ja, jb) = (mesh_col_start[cx], mesh_col_start[cx + 1]);
                    let mut zc = 0u32;
                    for i in i0..i1 {
                        let row = image.row(y_off + i * step);
                        let src = row.get(x_off + ja * step..).unwrap_or(&[]).iter().step_by(step).take(jb - ja);
                        for &v in src {
                            zc += (code(v) == 0) as u32;
                        }
                    }
                    let zc = zc.min(counts[0]);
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
                            let (ja, jb) = (mesh_col_start[cx], mesh_col_start[cx + 1]);
                            let mut k = 0;
                            for i in i0..i1 {
                                let row = image.row(y_off + i * step);
                                let src = row.get(x_off + ja * step..).unwrap_or(&[]).iter().step_by(step).take(jb - ja);
                                for &v in src {
                                    let u = code(v);
                                    if let (true, Some(d)) = (u != 0, self.samples.get_mut(k)) {
                                        *d = u as f32;
                                        k += 1;
                                    }
                                }
                            }
                            selection_stats(&self.samples[..k], &mut self.work[..k])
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
        }
        let n_valid = n_total - zeros;
        if n_valid < MIN_GLOBAL_SAMPLES || not_counts.get() {
            return false;
        }
        if any_nan {
            if !sum_global {
                self.count_global(image, u32::try_from(zeros).unwrap_or(u32::MAX));
            }
            // Global level and noise: the same two-pass estimate over all cells' samples.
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
        self.median_filter_mesh();
        let total = n_total;
        stats.zero_fraction = if total > 0 { zeros as f64 / total as f64 } else { 0.0 };
        let n_cells = self.cell_bg.len();
        self.mesh_tmp.copy_from_slice(&self.cell_bg);
        let b_med = median_f64(&mut self.mesh_tmp[..n_cells]);
        self.mesh_tmp.copy_from_slice(&self.cell_sigma);
        let s_med = median_f64(&mut self.mesh_tmp[..n_cells]);
        if !any_nan {
            // No cell needed the global level: the mesh's medians stand for it.
            self.bg = b_med;
            self.sigma = s_med;
        }
        stats.background = b_med / self.saturation;
        stats.noise = s_med / self.saturation;
        true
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

    /// Per-cell robust statistics from the grid samples: a histogram of each cell's samples in
    /// bins a quarter of the pixel noise wide (whole counts for integer data), centred on the
    /// global level; cells whose estimate reaches the histogram's ends use exact selection.
    fn cell_stats<T: Pixel>(&mut self, s: &SampleSummary) {
        let integer = s.is_integer();
        let (bg, sigma) = (self.bg, self.sigma);
        let (n_sx, n_sy) = (self.n_sx, self.n_sy);
        let valid = |u: u32| -> Option<f32> {
            let v = T::from_bits32(u);
            let f = v.to_f32();
            if v.is_zero() || !f.is_finite() {
                None
            } else {
                Some(f)
            }
        };
        // Bin width from the pixel-to-pixel noise (differences of grid neighbours, every 8th pair
        // of every other row): the global sigma also holds the large-scale structure a mesh is
        // there to follow.
        let mut nd = 0;
        for i in (0..n_sy).step_by(2) {
            let row = &self.grid[i * n_sx..(i + 1) * n_sx];
            for j in (0..n_sx.saturating_sub(1)).step_by(8) {
                if let (Some(a), Some(b)) = (valid(row[j]), valid(row[j + 1])) {
                    if let Some(d) = self.work.get_mut(nd) {
                        *d = (b - a).abs();
                        nd += 1;
                    }
                }
            }
        }
        let noise = if nd >= 16 {
            MAD_TO_SIGMA * select_median(&mut self.work[..nd]) * core::f64::consts::FRAC_1_SQRT_2
        } else {
            sigma
        };
        let noise = if noise > 0.0 { noise } else { sigma };
        let w = if integer {
            (noise / 4.0).round().max(1.0)
        } else if noise > 0.0 {
            noise / 4.0
        } else {
            bg.abs().max(1.0) * 1e-6
        };
        let centre = if integer { bg.round() } else { bg };
        let e0 = centre - (CELL_BINS / 2) as f64 * w - if integer { 0.5 } else { 0.0 };
        let (e0f, inv_wf) = (e0 as f32, (1.0 / w) as f32);
        // Integer pixel types: the grid holds the values themselves, binned in integers. Bin b
        // holds base + b w ... base + b w + w - 1 (e0 = base - 0.5); m = ceil(2^24 / w) makes
        // (d m) >> 24 = floor(d / w) exact for d < 2^24 / w >= the 65536 possible values.
        let int_bins = T::IS_INTEGER && integer;
        let w_int = w as u64;
        let base_int = (e0 + 0.5) as i64;
        let m_int = (1u64 << 24).div_ceil(w_int.max(1));
        let int_max = (CELL_BINS as i64) * (w_int as i64);
        let unit_bins = w_int == 1 && (i32::MIN as i64 / 2..=i32::MAX as i64 / 2).contains(&base_int);
        let mut counts = [0u32; CELL_BINS];
        let mut counts_b = [0u32; CELL_BINS];
        for cy in 0..self.n_my {
            let (i0, i1) = (self.mesh_row_start[cy], self.mesh_row_start[cy + 1]);
            for cx in 0..self.n_mx {
                let c = cy * self.n_mx + cx;
                let (j0, j1) = (self.mesh_col_start[cx], self.mesh_col_start[cx + 1]);
                counts.fill(0);
                counts_b.fill(0);
                let mut fill = 0usize;
                for i in i0..i1 {
                    let cells = &self.grid[i * n_sx + j0..i * n_sx + j1];
                    if int_bins {
                        // Whole-count bins in fixed point: bin = (u - base) * m >> 24. Pairs of
                        // samples count into two histograms (merged below), so that neighbours in
                        // the same bin do not wait on each other's increment.
                        let bins = IntBins { base: base_int, int_max, m: m_int };
                        fill += if unit_bins {
                            count_cell::<true>(cells, &mut counts, &mut counts_b, bins)
                        } else {
                            count_cell::<false>(cells, &mut counts, &mut counts_b, bins)
                        };
                    } else {
                        for &u in cells {
                            if let Some(f) = valid(u) {
                                // The saturating cast truncates; offsets below the range go to bin 0.
                                let b = (((f - e0f) * inv_wf) as i32).clamp(0, CELL_BINS as i32 - 1) as usize;
                                counts[b] += 1;
                                fill += 1;
                            }
                        }
                    }
                }
                for (a, &b) in counts.iter_mut().zip(counts_b.iter()) {
                    *a += b;
                }
                if fill < (self.cell_cap[c] / 2).clamp(4, 16) {
                    // Mostly exact zeros (outside ROI windows) or invalid: no local information.
                    self.cell_bg[c] = bg;
                    self.cell_sigma[c] = sigma;
                    continue;
                }
                let (m, sd) = match hist_robust(&counts, fill as u64, e0, w, true) {
                    Some(r) => r,
                    None => {
                        // The cell is far from the global level (strong gradient): exact selection.
                        let mut k = 0;
                        for i in i0..i1 {
                            for &u in &self.grid[i * n_sx + j0..i * n_sx + j1] {
                                if let (Some(f), Some(d)) = (valid(u), self.samples.get_mut(k)) {
                                    *d = f;
                                    k += 1;
                                }
                            }
                        }
                        selection_stats(&self.samples[..k], &mut self.work[..k])
                    }
                };
                self.cell_bg[c] = m;
                self.cell_sigma[c] = sd.max(0.0);
            }
        }
    }

    /// 3x3 median filter over the mesh, for B and sigma: a cell dominated by a bright extended
    /// source takes its neighbours' level. Beyond the mesh edges the neighbours are extrapolated
    /// linearly (`2 v[0] - v[1]`), so that a gradient passes unchanged up to the border (plain
    /// reflection or truncation would pull the edge cells towards their inner neighbours).
    fn median_filter_mesh(&mut self) {
        let (nx, ny) = (self.n_mx, self.n_my);
        let ex = nx + 2;
        let Self { cell_bg, cell_sigma, mesh_ext, mesh_tmp, .. } = self;
        if nx == 0 || ny == 0 || mesh_ext.len() != ex * (ny + 2) || cell_bg.len() != nx * ny {
            return;
        }
        // Neighbours used by the extrapolation at each end of an axis (the cell itself when the
        // axis has one cell).
        let (x1, xm) = (1.min(nx - 1), nx.saturating_sub(2));
        let (y1, ym) = (1.min(ny - 1), ny.saturating_sub(2));
        for pass in 0..2 {
            let src: &[f64] = if pass == 0 { cell_bg } else { cell_sigma };
            // The mesh with its one-cell linear extension, built once so that the 3x3 windows
            // read it directly: rows extended along x, then the first and last rows along y
            // from the extended rows (corners included).
            for (e, s) in mesh_ext.chunks_exact_mut(ex).skip(1).zip(src.chunks_exact(nx)) {
                e[1..=nx].copy_from_slice(s);
                e[0] = 2.0 * s[0] - s[x1];
                e[nx + 1] = 2.0 * s[nx - 1] - s[xm];
            }
            let (top, rest) = mesh_ext.split_at_mut(ex);
            let (inner, bottom) = rest.split_at_mut(ny * ex);
            let row = |k: usize| &inner[k * ex..(k + 1) * ex];
            for ((t, &a), &b) in top.iter_mut().zip(row(0)).zip(row(y1)) {
                *t = 2.0 * a - b;
            }
            for ((t, &a), &b) in bottom.iter_mut().zip(row(ny - 1)).zip(row(ym)) {
                *t = 2.0 * a - b;
            }
            let ext: &[f64] = mesh_ext;
            for (out_row, rows) in mesh_tmp.chunks_exact_mut(nx).zip(ext.windows(3 * ex).step_by(ex)) {
                let (r0, r12) = rows.split_at(ex);
                let (r1, r2) = r12.split_at(ex);
                let windows = r0.windows(3).zip(r1.windows(3)).zip(r2.windows(3));
                for (o, ((a, b), c)) in out_row.iter_mut().zip(windows) {
                    *o = median9([a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2]]);
                }
            }
            if pass == 0 {
                cell_bg.copy_from_slice(mesh_tmp);
            } else {
                cell_sigma.copy_from_slice(mesh_tmp);
            }
        }
    }

    /// Low and high thresholds per tile, converted once to the pixel type.
    fn set_thresholds<T: Pixel>(&mut self, stats: &mut DetectStats) {
        let c = &self.config;
        let sat = self.saturation;
        let auto = c.threshold == ThresholdMode::Auto;
        // Intensity is clipped at 1: nothing is above a threshold at or beyond saturation.
        let key = |t: f64| if t < sat { T::first_above(t) } else { None };
        let n_tx = self.n_tx;
        // The bilinear interpolation of `mesh_bilinear` in two steps: along x once per mesh row
        // and tile column (the same products), then along y per tile.
        let by_rows = auto && self.local && self.mesh_at_tile_x.len() == self.n_my * n_tx;
        if by_rows {
            let n = self.n_mx;
            let at = |v: &[f64], i: usize, j: usize| v.get(j * n + i).copied().unwrap_or(0.0);
            for (j, out) in self.mesh_at_tile_x.chunks_exact_mut(n_tx).enumerate() {
                for (o, &(i0, i1, tx)) in out.iter_mut().zip(self.tile_ix.iter()) {
                    let x = |v: &[f64]| at(v, i0, j) * (1.0 - tx) + at(v, i1, j) * tx;
                    *o = (x(&self.cell_bg), x(&self.cell_sigma));
                }
            }
        }
        let mut keyed = true;
        for ty in 0..self.n_ty {
            for tx in 0..self.n_tx {
                let t = ty * self.n_tx + tx;
                let (lo, hi) = if auto {
                    let (b, s) = if by_rows {
                        let (j0, j1, fy) = self.tile_iy[ty];
                        let row = |j: usize| self.mesh_at_tile_x.get(j * n_tx + tx).copied().unwrap_or((0.0, 0.0));
                        let ((b0, s0), (b1, s1)) = (row(j0), row(j1));
                        (b0 * (1.0 - fy) + b1 * fy, s0 * (1.0 - fy) + s1 * fy)
                    } else if self.local {
                        self.mesh_bilinear(self.tile_ix[tx], self.tile_iy[ty])
                    } else {
                        (self.bg, self.sigma)
                    };
                    (b + c.k_low * s, b + c.k_high * s)
                } else {
                    (c.i1 * sat, c.i2 * sat)
                };
                let (klo, khi) = (key(lo), key(hi));
                let seed_on = klo.is_some() && khi.is_some();
                let seed = T::seed_key(khi.filter(|_| seed_on));
                keyed &= seed.is_some();
                self.tile_keys[t] = TileKeys {
                    lo: klo.map_or(0, |k| k.to_bits32()),
                    hi: khi.map_or(0, |k| k.to_bits32()),
                    lo_on: klo.is_some(),
                    lo_int: klo.map_or(u32::MAX, |k| k.to_bits32()),
                    seed_on,
                    seed: seed.map_or(0, |k| k.to_bits32()),
                };
            }
        }
        self.seed_keyed = keyed;
        if auto {
            stats.i1 = stats.background + c.k_low * stats.noise;
            stats.i2 = stats.background + c.k_high * stats.noise;
        } else {
            stats.i1 = c.i1;
            stats.i2 = c.i2;
        }
    }

    /// Clusters by seeded fill. The rows are scanned for pixels above the high threshold of their
    /// tile (a block of BLOCK pixels with none costs one vectorised test); each such pixel not yet
    /// in a cluster seeds a scanline fill of its 8-connected set of pixels above the low threshold
    /// of their tiles, whose moments are accumulated run by run. Hysteresis is the seeding itself:
    /// a set without a pixel above the high threshold is never entered, so the noise above the
    /// low threshold costs nothing beyond the scan. Leaves in `accs` the clusters of at least
    /// `min_pixels` pixels in raster order of their first pixel. Returns true on run overflow
    /// (more runs, pending seeds or clusters than `max_runs`): the cluster being filled is
    /// flagged PARTIAL and labelling stops there.
    fn label<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> bool {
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

    /// Seed masks of row `y` (pixels above the high threshold of their tile) into its slot of
    /// the seed ring; true if there is any.
    #[inline]
    fn scan_seeds<T: Pixel>(&mut self, row: &[T], y: usize) -> bool {
        let bpr = self.width.div_ceil(BLOCK);
        let t0 = (y / self.tile_h) * self.n_tx;
        let keys = self.tile_keys.get(t0..t0 + self.n_tx).unwrap_or(&[]);
        let slot = (y % SEED_LAG) * bpr;
        let ring = self.seed_ring.get_mut(slot..slot + bpr).unwrap_or(&mut []);
        // Whole blocks as fixed-size arrays: straight vector code with no per-block length
        // bookkeeping; the partial block at the end of the row apart.
        let blocks = row.chunks_exact(BLOCK);
        let tail = blocks.remainder();
        let n_full = row.len() / BLOCK;
        let mut any = 0u64;
        // Whole blocks by the seed keys, else by the plain test (a rare frame).
        let keyed = self.seed_keyed;
        let mut put = |r: &mut u64, block: &[T], tile: TileKeys| {
            *r = if keyed { seeds_of_block(block, tile) } else { seeds_of(block, tile) };
            any |= *r;
        };
        if keys.len() == 1 {
            let tile = keys[0];
            for (r, block) in ring.iter_mut().zip(blocks) {
                put(r, block, tile);
            }
        } else {
            // Local thresholds: one tile per block.
            for ((r, block), &tile) in ring.iter_mut().zip(blocks).zip(keys.iter()) {
                put(r, block, tile);
            }
        }
        if !tail.is_empty() {
            let tile = if keys.len() == 1 { keys.first() } else { keys.get(n_full) };
            if let (Some(r), Some(&tile)) = (ring.get_mut(n_full), tile) {
                *r = seeds_of(tail, tile);
                any |= *r;
            }
        }
        any != 0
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
    /// `INT`, else in floating point; `ZERO_BELOW`: `zero_below`.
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
        let mut acc = Acc {
            x_ref: sx as f64,
            y_ref: sy as f64,
            peak_raw: f64::NEG_INFINITY,
            bbox: [sx as u32, sy as u32, sx as u32, sy as u32],
            first_key: u64::MAX,
            ..Acc::default()
        };
        // A row's pixels and the index of its first tile, whose columns below `w` follow it (an
        // index, not a slice of the row's tiles: fewer bounds and live registers per run).
        let line = |y: usize| -> (&[T], usize) { (image.row(y), tile_row.get(y).copied().unwrap_or(0)) };
        // Tile of column x: x / BLOCK with tiles of BLOCK columns, else 0 (x < 2^16).
        let shift = if n_tx > 1 { BLOCK.trailing_zeros() } else { 16 };
        // False outside the row, so that the walks to a stretch's ends need no test of the row's
        // ends (a column left of 0 is wrapped: `x >> shift` stays far from overflow).
        let above = |(row, t0): (&[T], usize), x: usize| -> bool {
            match (tile_keys.get(t0 + (x >> shift)), row.get(x)) {
                (Some(tile), Some(&v)) => above_low(v, tile),
                _ => false,
            }
        };
        let marked = |visited: &[u64], x: usize, y: usize| -> bool {
            visited.get(y * wpr + x / 64).is_none_or(|wd| wd >> (x % 64) & 1 != 0)
        };
        let is_zero = |row: &[T], x: usize| row.get(x).is_some_and(|v| v.is_zero());
        let zeros_around = |x0: usize, x1: usize, y: usize| zeros_around(image, x0, x1, y);
        // Integer pixels with `zero_below` (every low threshold above zero) are tested as v - 1
        // against the threshold - 1: a zero wraps to the top, so that the common pixel, below
        // the threshold and no zero, takes one test.
        let bias = zero_below as u32;
        let mut sums = IntSums { peak: -1, ..IntSums::default() };
        let mut ok = true;
        stack.clear();
        let ln = line(sy);
        if !marked(visited, sx, sy) && above(ln, sx) {
            let (mut x0, mut x1) = (sx, sx + 1);
            while above(ln, x0.wrapping_sub(1)) {
                x0 -= 1;
            }
            while above(ln, x1) {
                x1 += 1;
            }
            stack.push(Pending { x0: x0 as u32, x1: x1 as u32, y: sy as u32, from_y: NONE, px0: 0, px1: 0 });
        }
        // The last stretch pushed, held out of `stack`: taken next, it skips a store and a load.
        let mut next: Option<Pending> = stack.pop();
        'fill: while let Some(run) = next.take().or_else(|| stack.pop()) {
            let (x0, x1, y) = (run.x0 as usize, run.x1 as usize, run.y as usize);
            if marked(visited, x0, y) {
                continue;
            }
            if *n_runs >= max_runs {
                acc.flags |= flags::PARTIAL;
                ok = false;
                break;
            }
            *n_runs += 1;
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
            let row = image.row(y);
            if INT {
                sums.add_run(row, x0, x1, x0 as i64 - sx as i64, y as i64 - sy as i64, cap);
            } else {
                accumulate_run(&mut acc, row, x0, x1, y, sat);
            }
            acc.n += (x1 - x0) as u32;
            let (rx0, rx1, ry) = (x0 as u32, x1 as u32, y as u32);
            acc.bbox[0] = acc.bbox[0].min(rx0);
            acc.bbox[2] = acc.bbox[2].max(rx1 - 1);
            acc.bbox[3] = acc.bbox[3].max(ry);
            acc.first_key = acc.first_key.min(((y as u64) << 32) | x0 as u64);
            // Exact zeros next to the run. With `zero_below`, a zero is never above a threshold,
            // so the scans below see every one that matters: the pixels they pass over are above
            // the threshold, and the ends of the run this one was seeded from were tested with it.
            let mut zero = if zero_below {
                // Outside the row (x0 - 1 wrapped, x1 = w) `get` finds no pixel.
                is_zero(row, x0.wrapping_sub(1)) | is_zero(row, x1)
            } else {
                zeros_around(x0, x1, y)
            };
            // Stretches in the rows above and below, 8-connected, each pushed whole (so that a
            // run taken needs no test of its pixels). In the row of the run this one was seeded
            // from, nothing is open next to that run (it was a whole stretch, and its ends are
            // below the threshold): that part is not scanned.
            let (xa, xb) = (x0.saturating_sub(1), (x1 + 1).min(w));
            for ny in [y.wrapping_sub(1), y + 1] {
                if ny >= h {
                    continue;
                }
                let nl = line(ny);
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
                        let (Some(tile), Some(seg)) = (tile_keys.get(nl.1 + (xx >> shift)), nl.0.get(xx..end)) else {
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
                            let open = !marked(visited, s, ny);
                            // Past the tile: the whole stretch if open, else up to b to skip it.
                            if e == end {
                                let lim = if open { w } else { b };
                                while e < lim && above(nl, e) {
                                    e += 1;
                                }
                            }
                            if open {
                                if stack.len() + next.is_some() as usize >= max_runs {
                                    // The run's zero neighbours count before the cut, as in full.
                                    if zero || zeros_around(x0, x1, y) {
                                        acc.flags |= flags::ZERO_BORDER;
                                    }
                                    acc.flags |= flags::PARTIAL;
                                    ok = false;
                                    break 'fill;
                                }
                                if s == a {
                                    while above(nl, s.wrapping_sub(1)) {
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
        if acc.n > 0 {
            // The first pixel's row: the cluster's top.
            acc.bbox[1] = (acc.first_key >> 32) as u32;
        }
        let b = acc.bbox;
        if acc.n > 0 && (b[0] == 0 || b[1] == 0 || b[2] as usize + 1 == w || b[3] as usize + 1 == h) {
            acc.flags |= flags::IMAGE_BORDER;
        }
        if INT {
            sums.store(&mut acc);
        }
        accs.push(acc);
        ok
    }

    /// The cluster of eq. 1-2 from its moments.
    fn make_cluster(&self, acc: &Acc) -> Cluster {
        let sat = self.saturation;
        let n = acc.n.max(1) as f64;
        let (gcx, gcy) = (acc.gx / n, acc.gy / n);
        let b_raw = if self.estimate_background {
            self.background_level_raw_at(acc.x_ref + gcx, acc.y_ref + gcy)
        } else {
            0.0
        };
        // Weights I - B with a B constant over the cluster: subtract B times the geometric sums.
        let moments = |b: f64| {
            (
                acc.s0 - b * n,
                acc.sx - b * acc.gx,
                acc.sy - b * acc.gy,
                acc.sxx - b * acc.gxx,
                acc.sxy - b * acc.gxy,
                acc.syy - b * acc.gyy,
            )
        };
        let mut m = moments(if self.config.subtract_background { b_raw } else { 0.0 });
        if !(m.0 > 0.0) {
            m = moments(0.0);
        }
        let (wsum, sx, sy, sxx, sxy, syy) = m;
        let finite = [wsum, sx, sy, sxx, sxy, syy].iter().all(|v| v.is_finite());
        let (cx, cy, mxx, myy, mxy, size) = if wsum > 0.0 && finite {
            let cx = sx / wsum; // eq. 1
            let cy = sy / wsum;
            (cx, cy, sxx / wsum - cx * cx, syy / wsum - cy * cy, sxy / wsum - cx * cy, wsum / sat)
        // eq. 2
        } else if !finite {
            // A float frame with infinite (or f32::MAX-sized) pixels: their intensity clips to
            // full scale, so the cluster is the geometric centre of n full-scale pixels (the raw
            // moments would give inf / inf).
            (gcx, gcy, acc.gxx / n - gcx * gcx, acc.gyy / n - gcy * gcy, acc.gxy / n - gcx * gcy, n)
        } else {
            // All-zero weights: the geometric centre.
            (gcx, gcy, acc.gxx / n - gcx * gcx, acc.gyy / n - gcy * gcy, acc.gxy / n - gcx * gcy, 0.0)
        };
        let mut fl = acc.flags;
        if acc.peak_raw >= sat {
            fl |= flags::SATURATED;
        }
        let b16 = |v: u32| v.min(u16::MAX as u32) as u16;
        Cluster {
            x: acc.x_ref + cx,
            y: acc.y_ref + cy,
            weighted_size: size,
            n_pixels: acc.n,
            peak: acc.peak_raw.clamp(0.0, sat) / sat,
            mxx: mxx.max(0.0),
            myy: myy.max(0.0),
            mxy,
            bbox: [b16(acc.bbox[0]), b16(acc.bbox[1]), b16(acc.bbox[2]), b16(acc.bbox[3])],
            background: b_raw / sat,
            flags: fl,
        }
    }

    /// Emit the clusters in raster order; on overflow only the `max_clusters` largest by eq. 2
    /// weighted size (ties in raster order).
    fn emit(&mut self, n_slots: usize, out: &mut Vec<Cluster>, stats: &mut DetectStats) {
        let max_out = self.capacity.max_clusters;
        stats.n_found = n_slots;
        stats.cluster_overflow = n_slots > max_out;
        if !stats.cluster_overflow {
            for acc in &self.accs[..n_slots] {
                out.push(self.make_cluster(acc));
            }
            return;
        }
        self.rank.clear();
        self.rank_tmp.clear();
        for slot in 0..n_slots {
            let acc = self.accs[slot];
            let size = self.make_cluster(&acc).weighted_size;
            self.rank.push(size);
            self.rank_tmp.push(size);
        }
        let (_, c, _) = self.rank_tmp.select_nth_unstable_by(max_out - 1, |a, b| b.total_cmp(a));
        let cut = *c;
        let above = self.rank.iter().filter(|&&r| r > cut).count();
        let mut ties = max_out.saturating_sub(above);
        for slot in 0..n_slots {
            let r = self.rank[slot];
            let keep = if r > cut {
                true
            } else if r == cut && ties > 0 {
                ties -= 1;
                true
            } else {
                false
            };
            if keep && out.len() < max_out {
                let acc = self.accs[slot];
                out.push(self.make_cluster(&acc));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;

    use crate::testutil::Rng;

    /// erf by Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7).
    fn erf(x: f64) -> f64 {
        let s = x.signum();
        let x = x.abs();
        let t = 1.0 / (1.0 + 0.327_591_1 * x);
        let y = 1.0
            - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t
                + 0.254_829_592)
                * t
                * (-x * x).exp();
        s * y
    }

    /// Fraction of a unit Gaussian of sigma `s` centred at `c` falling in pixel `[p - 0.5, p + 0.5]`.
    fn pixel_fraction(p: f64, c: f64, s: f64) -> f64 {
        let k = 1.0 / (s * core::f64::consts::SQRT_2);
        0.5 * (erf((p + 0.5 - c) * k) - erf((p - 0.5 - c) * k))
    }

    /// Add a pixel-integrated Gaussian star of total `flux` (raw units) to a float frame.
    fn add_star(img: &mut [f64], w: usize, h: usize, x0: f64, y0: f64, sigma: f64, flux: f64) {
        let r = (6.0 * sigma).ceil() as i64;
        for y in (y0.round() as i64 - r).max(0)..=(y0.round() as i64 + r).min(h as i64 - 1) {
            let fy = pixel_fraction(y as f64, y0, sigma);
            for x in (x0.round() as i64 - r).max(0)..=(x0.round() as i64 + r).min(w as i64 - 1) {
                img[y as usize * w + x as usize] += flux * fy * pixel_fraction(x as f64, x0, sigma);
            }
        }
    }

    fn to_u16(img: &[f64], max: f64) -> Vec<u16> {
        img.iter().map(|&v| v.round().clamp(0.0, max) as u16).collect()
    }

    fn run<T: Pixel>(
        cfg: DetectConfig,
        img: &[T],
        w: usize,
        h: usize,
        sat: f64,
    ) -> (Vec<Cluster>, DetectStats) {
        let cap = DetectCapacity::default();
        let mut det = Detector::new(cfg, w, h, sat, cap).unwrap();
        let mut out = Vec::with_capacity(cap.max_clusters);
        let view = ImageView::new(img, w, h, w).unwrap();
        let stats = det.detect(&view, &mut out).unwrap();
        (out, stats)
    }

    fn fixed(i1: f64, i2: f64, subtract: bool) -> DetectConfig {
        DetectConfig {
            threshold: ThresholdMode::Fixed,
            i1,
            i2,
            subtract_background: subtract,
            ..DetectConfig::default()
        }
    }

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

    /// The seeds of a whole block by its seed key equal a bit-by-bit test, for every pixel type,
    /// at thresholds on, between and off the values, of 0 and the type's maximum, with the tile's
    /// seeds on and off; only a zero threshold of an unsigned type has no key.
    #[test]
    fn test_whole_block_seeds_equal_a_bit_by_bit_test() {
        fn check<T: Pixel>(rng: &mut Rng, val: impl Fn(u32) -> T, max: T) {
            let zero = val(0);
            let pick = |rng: &mut Rng, n: usize| match rng.below(12) {
                0 => zero,
                1 => max,
                _ => val(rng.below(n) as u32),
            };
            for _ in 0..600 {
                let block: Vec<T> = (0..BLOCK).map(|_| pick(rng, 300)).collect();
                let hi = pick(rng, 320);
                let seed_on = rng.below(5) > 0;
                let key = T::seed_key(seed_on.then_some(hi));
                let seed = key.map_or(0, |k| k.to_bits32());
                let tile = TileKeys { hi: hi.to_bits32(), seed_on, seed, ..TileKeys::default() };
                let want = (0..BLOCK).fold(0u64, |m, i| m | (((seed_on && block[i] >= hi) as u64) << i));
                if key.is_some() {
                    assert_eq!(seeds_of_block(&block, tile), want);
                } else {
                    assert!(T::IS_INTEGER && seed_on && hi.to_bits32() == 0);
                }
                assert_eq!(seeds_of(&block, tile), want);
                // A block that is not whole has no seeds by the whole-block path.
                assert_eq!(seeds_of_block(&block[..BLOCK - 1], tile), 0);
            }
        }
        let mut rng = Rng(5);
        check::<u8>(&mut rng, |v| v.min(255) as u8, u8::MAX);
        check::<u16>(&mut rng, |v| (v * 200) as u16, u16::MAX);
        check::<f32>(&mut rng, |v| v as f32 * 0.5, f32::INFINITY);
    }

    #[test]
    fn test_pixel_first_above_is_strictly_above() {
        assert_eq!(u16::first_above(99.5), Some(100));
        assert_eq!(u16::first_above(100.0), Some(101));
        assert_eq!(u16::first_above(-3.0), Some(0));
        assert_eq!(u16::first_above(65534.5), Some(65535));
        assert_eq!(u16::first_above(65535.0), None);
        assert_eq!(u16::first_above(f64::NAN), None);
        assert_eq!(u8::first_above(254.9), Some(255));
        assert_eq!(u8::first_above(255.0), None);
        for t in [0.1, 1.0, 123.456, -2.5, 1e-30, 3.4e38] {
            let k = f32::first_above(t).unwrap();
            assert!((k as f64) > t, "{t}");
            assert!((next_down(k) as f64) <= t, "{t}: {k} is not the first above");
        }
        assert_eq!(f32::first_above(f64::INFINITY), None);
        assert_eq!(f32::first_above(1e39), None);
    }

    fn next_down(k: f32) -> f32 {
        -next_up_f32(-k)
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
    fn test_centroid_of_gaussian_on_pedestal_is_unbiased_with_background_subtraction() {
        let (w, h) = (64, 48);
        let pedestal = 0.2;
        let sigma = 1.2;
        let flux = 5.0; // peak ~0.55 above the pedestal
        let mut worst_sub: f64 = 0.0;
        let mut worst_raw: f64 = 0.0;
        for &(dx, dy) in &[(0.0, 0.0), (0.1, 0.3), (0.25, -0.4), (0.4, 0.45), (0.5, 0.5), (-0.37, 0.12)] {
            let (x0, y0) = (31.0 + dx, 22.0 + dy);
            let mut img = vec![pedestal; w * h];
            add_star(&mut img, w, h, x0, y0, sigma, flux);
            let img32: Vec<f32> = img.iter().map(|&v| v as f32).collect();
            // Low threshold just above the pedestal so that the cluster holds ~all the flux.
            let cfg = DetectConfig {
                background: BackgroundMode::Global,
                ..fixed(pedestal + 1e-3, pedestal + 0.05, true)
            };
            let (c, st) = run(cfg.clone(), &img32, w, h, 1.0);
            assert_eq!(c.len(), 1);
            assert!((st.background - pedestal).abs() < 1e-6, "B {}", st.background);
            assert!((c[0].background - pedestal).abs() < 1e-6);
            worst_sub = worst_sub.max((c[0].x - x0).abs()).max((c[0].y - y0).abs());
            // eq. 2: the weighted size is the flux above the pedestal, summed over the cluster.
            let in_cluster: f64 = img32
                .iter()
                .filter(|&&v| v as f64 > pedestal + 1e-3)
                .map(|&v| v as f64 - st.background)
                .sum();
            assert!((c[0].weighted_size - in_cluster).abs() < 1e-9, "{} vs {in_cluster}", c[0].weighted_size);
            assert!((c[0].weighted_size - flux).abs() < 0.01 * flux);
            // Second moments: sigma^2 plus the pixel's 1/12.
            // (the 0.2 % of the flux below the low threshold, far out, lowers them a little).
            assert!((c[0].mxx - (sigma * sigma + 1.0 / 12.0)).abs() < 0.05, "mxx {}", c[0].mxx);
            assert!((c[0].myy - (sigma * sigma + 1.0 / 12.0)).abs() < 0.05, "myy {}", c[0].myy);
            assert!(c[0].mxy.abs() < 0.01);
            let (r, _) = run(DetectConfig { subtract_background: false, ..cfg }, &img32, w, h, 1.0);
            worst_raw = worst_raw.max((r[0].x - x0).abs()).max((r[0].y - y0).abs());
            // Without subtraction eq. 2 includes the pedestal under every pixel.
            assert!((r[0].weighted_size - (in_cluster + st.background * r[0].n_pixels as f64)).abs() < 1e-6);
        }
        assert!(worst_sub < 0.01, "with subtraction: worst bias {worst_sub} px");
        assert!(worst_raw > 0.03, "without subtraction the pedestal pulls the centroid: {worst_raw} px");
    }

    /// 752 x 580 u16 frame: level `bg(x, y)`, Gaussian noise `noise`, and stars.
    fn frame(rng: &mut Rng, bg: impl Fn(f64, f64) -> f64, noise: f64, stars: &[(f64, f64, f64)]) -> Vec<f64> {
        let (w, h) = (752, 580);
        let mut img = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                img[y * w + x] = bg(x as f64, y as f64) + noise * rng.normal();
            }
        }
        for &(x, y, flux) in stars {
            add_star(&mut img, w, h, x, y, 1.0, flux);
        }
        img
    }

    #[test]
    fn test_background_and_noise_estimates_are_robust_to_stars() {
        let mut rng = Rng(5);
        let stars: Vec<(f64, f64, f64)> = (0..300)
            .map(|_| {
                (10.0 + rng.uniform() * 730.0, 10.0 + rng.uniform() * 560.0, 200.0 + rng.uniform() * 40000.0)
            })
            .collect();
        let img = frame(&mut rng, |_, _| 300.0, 5.0, &stars);
        let img16 = to_u16(&img, 4095.0);
        let imgf: Vec<f32> = img.iter().map(|&v| v as f32).collect(); // non-integer: selection path
        for background in [BackgroundMode::Global, BackgroundMode::Local] {
            let cfg = DetectConfig { background, ..DetectConfig::default() };
            let (_, s16) = run(cfg.clone(), &img16, 752, 580, 4095.0);
            let (_, sf) = run(cfg, &imgf, 752, 580, 4095.0);
            for (name, s) in [("u16", s16), ("f32", sf)] {
                let (b, n) = (s.background * 4095.0, s.noise * 4095.0);
                assert!((b - 300.0).abs() < 0.3, "{background:?} {name}: B = {b}");
                assert!((n - 5.0).abs() < 0.25, "{background:?} {name}: sigma = {n}");
                assert!((s.i1 - s.background - 3.0 * s.noise).abs() < 1e-12);
                assert_eq!(s.zero_fraction, 0.0);
            }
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
    fn test_roi_frame_auto_threshold_finds_sources_not_window_edges() {
        let mut rng = Rng(9);
        let (w, h) = (752, 580);
        let mut img = vec![0.0; w * h];
        let windows = [(40, 30), (300, 100), (600, 400), (100, 500), (500, 250), (700, 20)];
        let mut truth = Vec::new();
        for (k, &(x0, y0)) in windows.iter().enumerate() {
            for y in y0..y0 + 32 {
                for x in x0..x0 + 32 {
                    img[y * w + x] = 200.0 + 4.0 * rng.normal();
                }
            }
            if k < 4 {
                let (sx, sy) =
                    (x0 as f64 + 12.0 + rng.uniform() * 8.0, y0 as f64 + 12.0 + rng.uniform() * 8.0);
                truth.push((sx, sy));
                let star = vec![(sx, sy, 3000.0)];
                let mut s = vec![0.0; w * h];
                for &(x, y, f) in &star {
                    add_star(&mut s, w, h, x, y, 1.0, f);
                }
                for (a, b) in img.iter_mut().zip(&s) {
                    *a += b;
                }
            }
        }
        let img16 = to_u16(&img, 4095.0);
        for background in [BackgroundMode::Global, BackgroundMode::Local] {
            let (c, st) = run(DetectConfig { background, ..DetectConfig::default() }, &img16, w, h, 4095.0);
            assert_eq!(c.len(), truth.len(), "{background:?}: {c:?}");
            for (sx, sy) in &truth {
                let k = c.iter().find(|k| (k.x - sx).abs() < 0.2 && (k.y - sy).abs() < 0.2);
                assert!(k.is_some(), "{background:?}: star at ({sx}, {sy}) not found");
                assert_eq!(k.unwrap().flags & flags::ZERO_BORDER, 0);
            }
            assert!(
                (st.background * 4095.0 - 200.0).abs() < 1.0,
                "{background:?}: B {}",
                st.background * 4095.0
            );
            assert!((st.noise * 4095.0 - 4.0).abs() < 0.6, "{background:?}: sigma {}", st.noise * 4095.0);
            assert!(st.zero_fraction > 0.95);
        }
    }

    #[test]
    fn test_local_background_finds_faint_stars_in_the_dark_corner_that_global_misses() {
        let mut rng = Rng(21);
        // A gradient from 100 DN (left) to 300 DN (right), noise 5 DN.
        let bg = |x: f64, _y: f64| 100.0 + 200.0 * x / 751.0;
        let faint: Vec<(f64, f64, f64)> =
            (0..6).map(|k| (30.0 + 25.0 * k as f64, 40.0 + 60.0 * k as f64, 700.0)).collect();
        let img = frame(&mut rng, bg, 5.0, &faint);
        let img16 = to_u16(&img, 4095.0);
        let (local, sl) = run(DetectConfig::default(), &img16, 752, 580, 4095.0);
        let (global, sg) = run(
            DetectConfig { background: BackgroundMode::Global, ..DetectConfig::default() },
            &img16,
            752,
            580,
            4095.0,
        );
        let found = |c: &[Cluster]| {
            faint
                .iter()
                .filter(|(x, y, _)| c.iter().any(|k| (k.x - x).abs() < 0.5 && (k.y - y).abs() < 0.5))
                .count()
        };
        assert_eq!(found(&local), faint.len(), "local found {} of {}", found(&local), faint.len());
        assert_eq!(local.len(), faint.len(), "local: no false clusters");
        assert_eq!(found(&global), 0, "global sigma is inflated by the gradient");
        assert!(sg.noise > 5.0 * sl.noise);
        // The local background at a star is the gradient there.
        for k in &local {
            assert!(
                (k.background * 4095.0 - bg(k.x, k.y)).abs() < 3.0,
                "{} vs {}",
                k.background * 4095.0,
                bg(k.x, k.y)
            );
        }
    }

    #[test]
    fn test_tile_thresholds_by_mesh_rows_and_cluster_background_equal_the_bilinear_mesh() {
        let mut rng = Rng(31);
        // A 2-D gradient and a noise that varies, so that no two mesh cells are alike; odd sizes
        // leave partial tiles and cells at the ends.
        for &(w, h) in &[(752usize, 580usize), (301, 207)] {
            let img: Vec<f64> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f64, (i / w) as f64);
                    100.0 + 0.3 * x + 0.2 * y + 0.001 * x * y + (3.0 + 0.01 * x) * rng.normal()
                })
                .collect();
            let img16 = to_u16(&img, 4095.0);
            let mut det = Detector::new(DetectConfig::default(), w, h, 4095.0, DetectCapacity::default()).unwrap();
            assert!(det.local);
            let mut out = Vec::new();
            det.detect(&ImageView::new(&img16, w, h, w).unwrap(), &mut out).unwrap();
            // The clusters' B alone is the B of the full interpolation, inside and beyond the centres.
            for k in 0..500 {
                let (x, y) = (rng.uniform() * (w + 40) as f64 - 20.0, rng.uniform() * (h + 40) as f64 - 20.0);
                assert_eq!(det.background_level_raw_at(x, y).to_bits(), det.background_raw_at(x, y).0.to_bits(), "{w}x{h} {k}");
            }
            let c = det.config.clone();
            for ty in 0..det.n_ty {
                for tx in 0..det.n_tx {
                    let (b, s) = det.mesh_bilinear(det.tile_ix[tx], det.tile_iy[ty]);
                    let key = |t: f64| if t < 4095.0 { u16::first_above(t).map(|k| k as u32) } else { None };
                    let (lo, hi) = (key(b + c.k_low * s), key(b + c.k_high * s));
                    let k = det.tile_keys[ty * det.n_tx + tx];
                    assert_eq!((k.lo, k.hi, k.lo_on), (lo.unwrap_or(0), hi.unwrap_or(0), lo.is_some()), "{w}x{h} tile {tx} {ty}");
                }
            }
        }
    }

    #[test]
    fn test_infinite_float_pixels_give_a_finite_saturated_cluster() {
        // Found by the fuzz target: inf / inf moments gave a NaN centre.
        for (hot, next) in [(f32::INFINITY, f32::MAX), (f32::MAX, f32::MAX), (f32::INFINITY, 500.0)] {
            let mut img = vec![100.0f32; 16 * 16];
            img[5 * 16 + 6] = hot;
            img[5 * 16 + 7] = next;
            img[6 * 16 + 6] = next;
            img[6 * 16 + 7] = 3000.0;
            // Pixels clip to the saturation: with a saturation near f64::MAX the clipped sums
            // overflow too.
            let cfgs = [DetectConfig::default(), DetectConfig { threshold: ThresholdMode::Fixed, i1: 0.0, i2: 0.0, ..DetectConfig::default() }];
            for (cfg, sat) in cfgs.into_iter().flat_map(|c| [(c.clone(), 4095.0), (c.clone(), 1e300), (c, f64::MAX)]) {
                let (out, _) = run(cfg, &img, 16, 16, sat);
                for c in &out {
                    assert!(c.x.is_finite() && c.y.is_finite() && c.weighted_size.is_finite(), "{hot} {next} {sat}: {c:?}");
                    assert!(c.mxx.is_finite() && c.myy.is_finite() && c.mxy.is_finite(), "{c:?}");
                }
            }
        }
    }

    #[test]
    fn test_cluster_capacity_overflow_keeps_the_brightest() {
        let mut rng = Rng(3);
        let stars: Vec<(f64, f64, f64)> = (0..40)
            .map(|k| {
                (20.0 + (k % 10) as f64 * 70.0, 30.0 + (k / 10) as f64 * 120.0, 1000.0 + 100.0 * k as f64)
            })
            .collect();
        let img = frame(&mut rng, |_, _| 100.0, 3.0, &stars);
        let img16 = to_u16(&img, 4095.0);
        let cap = DetectCapacity { max_clusters: 10, max_runs: 65536 };
        let mut det = Detector::new(DetectConfig::default(), 752, 580, 4095.0, cap).unwrap();
        let mut out = Vec::with_capacity(10);
        let st = det.detect(&ImageView::new(&img16, 752, 580, 752).unwrap(), &mut out).unwrap();
        assert!(st.cluster_overflow);
        assert_eq!(st.n_found, 40);
        assert_eq!(out.len(), 10);
        assert_eq!(out.capacity(), 10, "no reallocation");
        // The brightest 10 (stars 30..40) are kept, in raster order.
        for k in &out {
            assert!(k.weighted_size * 4095.0 > 3700.0, "{}", k.weighted_size * 4095.0);
        }
        for p in out.windows(2) {
            assert!((p[0].bbox[1], p[0].bbox[0]) <= (p[1].bbox[1], p[1].bbox[0]));
        }
        // No overflow with room to spare.
        let (all, st) = run(DetectConfig::default(), &img16, 752, 580, 4095.0);
        assert!(!st.cluster_overflow && all.len() == 40 && st.n_found == 40);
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

    #[test]
    fn test_u8_u16_f32_give_the_same_clusters() {
        let mut rng = Rng(8);
        let stars: Vec<(f64, f64, f64)> = (0..50)
            .map(|_| {
                (5.0 + rng.uniform() * 740.0, 5.0 + rng.uniform() * 570.0, 100.0 + rng.uniform() * 1500.0)
            })
            .collect();
        let img = frame(&mut rng, |x, y| 40.0 + 10.0 * (x + y) / 1332.0, 3.0, &stars);
        let img8: Vec<u8> = img.iter().map(|&v| v.round().clamp(0.0, 255.0) as u8).collect();
        let img16: Vec<u16> = img8.iter().map(|&v| v as u16).collect();
        let img32: Vec<f32> = img8.iter().map(|&v| v as f32).collect();
        for cfg in [
            DetectConfig::default(),
            DetectConfig { background: BackgroundMode::Global, ..DetectConfig::default() },
            fixed(55.0 / 255.0, 70.0 / 255.0, true),
        ] {
            let (a, sa) = run(cfg.clone(), &img8, 752, 580, 255.0);
            let (b, sb) = run(cfg.clone(), &img16, 752, 580, 255.0);
            let (c, sc) = run(cfg.clone(), &img32, 752, 580, 255.0);
            assert!(a.len() > 40, "{}", a.len());
            assert_eq!(a, b, "{cfg:?}");
            assert_eq!(a, c, "{cfg:?}");
            assert_eq!(sa, sb);
            assert_eq!(sa, sc);
        }
        // Noise of 30 counts: background bins wider than one count.
        let bright: Vec<(f64, f64, f64)> = stars.iter().map(|&(x, y, f)| (x, y, 20.0 * f)).collect();
        let img = frame(&mut rng, |x, y| 1000.0 + 300.0 * (x + y) / 1332.0, 30.0, &bright);
        let img16: Vec<u16> = img.iter().map(|&v| v.round().clamp(0.0, 65535.0) as u16).collect();
        let img32: Vec<f32> = img16.iter().map(|&v| v as f32).collect();
        for cfg in [DetectConfig::default(), DetectConfig { background: BackgroundMode::Global, ..DetectConfig::default() }] {
            let (b, sb) = run(cfg.clone(), &img16, 752, 580, 65535.0);
            let (c, sc) = run(cfg.clone(), &img32, 752, 580, 65535.0);
            assert!(b.len() > 40, "{}", b.len());
            assert_eq!((b, sb), (c, sc), "{cfg:?}");
        }
    }

    #[test]
    fn test_size_mismatch_strided_views_and_config_errors() {
        let mut det =
            Detector::new(DetectConfig::default(), 40, 30, 4095.0, DetectCapacity::default()).unwrap();
        let img = vec![100u16; 41 * 30];
        let mut out = Vec::new();
        let v = ImageView::new(&img, 41, 30, 41).unwrap();
        assert_eq!(
            det.detect(&v, &mut out),
            Err(ImageError::SizeMismatch { width: 41, height: 30, expected_width: 40, expected_height: 30 })
        );
        // A 40 x 30 view with a row pitch of 41: the extra column is never read.
        let mut img = vec![100u16; 41 * 30];
        for y in 0..30 {
            img[y * 41 + 40] = 4000; // outside the view
        }
        img[15 * 41 + 20] = 3000;
        let v = ImageView::new(&img, 40, 30, 41).unwrap();
        det.detect(&v, &mut out).unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].x, out[0].y), (20.0, 15.0));
        let bad = |c: DetectConfig| match Detector::new(c, 40, 30, 4095.0, DetectCapacity::default()) {
            Err(crate::Error::Config { field, .. }) => field,
            _ => "ok",
        };
        let d = DetectConfig::default();
        assert_eq!(bad(DetectConfig { i1: 1.5, ..d.clone() }), "detect.i1");
        assert_eq!(bad(DetectConfig { i2: 0.01, ..d.clone() }), "detect.i2");
        assert_eq!(bad(DetectConfig { k_low: 0.0, ..d.clone() }), "detect.k_low");
        assert_eq!(bad(DetectConfig { k_high: 1.0, ..d.clone() }), "detect.k_high");
        assert_eq!(bad(DetectConfig { mesh_px: 2, ..d.clone() }), "detect.mesh_px");
        assert_eq!(bad(DetectConfig { sample_step: 0, ..d.clone() }), "detect.sample_step");
        assert_eq!(bad(DetectConfig { min_pixels: 0, ..d.clone() }), "detect.min_pixels");
        assert!(matches!(
            Detector::new(d.clone(), 40, 30, f64::NAN, DetectCapacity::default()),
            Err(crate::Error::Config { field: "camera.saturation", .. })
        ));
        assert!(matches!(
            Detector::new(d, 40, 30, 4095.0, DetectCapacity { max_clusters: 0, max_runs: 10 }),
            Err(crate::Error::Config { field: "capacities.max_clusters", .. })
        ));
    }

    #[test]
    fn test_empty_all_zero_and_tiny_frames_do_not_fail() {
        for (w, h) in [(1, 1), (3, 1), (1, 5), (33, 2)] {
            let img = vec![0u16; w * h];
            let (c, st) = run(DetectConfig::default(), &img, w, h, 4095.0);
            assert!(c.is_empty());
            assert_eq!(st.zero_fraction, 1.0);
            let img: Vec<f32> = vec![f32::NAN; w * h];
            let (c, _) = run(DetectConfig::default(), &img, w, h, 1.0);
            assert!(c.is_empty());
        }
        // A nearly empty ROI frame: one tiny window the grid barely sees.
        let (w, h) = (200, 100);
        let mut img = vec![0u16; w * h];
        for y in 50..53 {
            for x in 101..104 {
                img[y * w + x] = 100;
            }
        }
        img[51 * w + 102] = 2000;
        let (c, st) = run(DetectConfig::default(), &img, w, h, 4095.0);
        assert_eq!(c.len(), 1);
        assert_eq!((c[0].x, c[0].y), (102.0, 51.0));
        assert!((st.background * 4095.0 - 100.0).abs() < 1.0);
    }

    #[test]
    fn test_median9_network_matches_a_sort() {
        let mut rng = Rng(17);
        for trial in 0..5000 {
            let mut v = [0.0f64; 9];
            for x in v.iter_mut() {
                // Few distinct values on every other trial, for ties.
                *x = if trial % 2 == 0 { (rng.uniform() * 4.0).floor() } else { rng.normal() };
            }
            let mut sorted = v;
            sorted.sort_by(|a, b| a.total_cmp(b));
            assert_eq!(median9(v), sorted[4], "{v:?}");
        }
    }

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

    /// [`hist_median_mad`] as first written: the scan from bin 0, both counts read every step.
    fn plain_hist_median_mad(counts: &[u32], e0: f64, w: f64) -> Option<(f64, f64)> {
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
    fn plain_hist_robust(counts: &[u32], e0: f64, w: f64, guard_bins: bool) -> Option<(f64, f64)> {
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

    #[test]
    fn test_detector_reuse_gives_identical_results_without_growing() {
        let mut rng = Rng(6);
        let stars: Vec<(f64, f64, f64)> = (0..80)
            .map(|_| (rng.uniform() * 752.0, rng.uniform() * 580.0, 500.0 + rng.uniform() * 5000.0))
            .collect();
        let img16 = to_u16(&frame(&mut rng, |_, _| 150.0, 4.0, &stars), 4095.0);
        let view = ImageView::new(&img16, 752, 580, 752).unwrap();
        let mut det =
            Detector::new(DetectConfig::default(), 752, 580, 4095.0, DetectCapacity::default()).unwrap();
        let mut out = Vec::with_capacity(1024);
        let s1 = det.detect(&view, &mut out).unwrap();
        let first = out.clone();
        let caps = (det.stack.capacity(), det.accs.capacity(), det.samples.capacity(), out.capacity());
        let s2 = det.detect(&view, &mut out).unwrap();
        assert_eq!(first, out);
        assert_eq!(s1, s2);
        assert_eq!(caps, (det.stack.capacity(), det.accs.capacity(), det.samples.capacity(), out.capacity()));
        assert!(det.hist.iter().all(|&c| c == 0), "the histogram is left cleared");
    }
}
