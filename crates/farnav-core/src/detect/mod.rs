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
//!
//! The sub-stages, one algorithm a file, in the order a frame passes them:
//!
//! | file | step | what |
//! |---|---|---|
//! | `pixel.rs` | - | the [`Pixel`] trait: raw values, threshold keys, block tests, bit packing |
//! | `histogram.rs` | 1 | median and MAD from counts (interpolated CDF), by selection, two-pass clipping |
//! | `background/` | 1 | the grid sample, the global level, the local mesh, its median filter, bilinear B |
//! | `threshold.rs` | 2 | I1, I2 per tile (auto or fixed), keys in the pixel type |
//! | `seeds.rs` | 3 | the scan of each row for pixels above I2 |
//! | `fill.rs` | 4 | hysteresis labelling: scanline flood fill above I1, marks, capacities |
//! | `moments.rs` | 5 | run sums, eq. 1 centroid, eq. 2 weighted size, the capacity cut |
//!
//! Each tuned sub-stage keeps the plain version its tests compare it with in its own file.

mod background;
mod fill;
mod histogram;
mod moments;
mod pixel;
mod seeds;
mod threshold;
#[cfg(test)]
mod testutil;

pub use pixel::Pixel;

use background::axis_position;
use fill::Pending;
use moments::Acc;
use threshold::TileKeys;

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
    /// Every tile has a seed key: the scan tests whole blocks by it (see `seeds_of_block` in `seeds.rs`).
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

/// The input checks of [`Detector::new`]: the first that fails names its field.
fn validate(
    c: &DetectConfig,
    width: usize,
    height: usize,
    saturation: f64,
    capacity: &DetectCapacity,
) -> crate::Result<()> {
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
    Ok(())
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
        validate(&config, width, height, saturation, &capacity)?;
        let c = &config;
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
}

#[cfg(test)]
mod tests {
    use super::testutil::{add_star, fixed, frame, run, to_u16};
    use super::*;
    use crate::testutil::Rng;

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
