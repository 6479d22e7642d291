//! Cluster detection (paper 2.1, eq. 1-2): hysteresis thresholding, 8-connected labelling,
//! brightness centre and weighted size.
//!
//! OWNER: stages.
//!
//! Intensity is `I = value / saturation` clipped to [0, 1] as in the paper. The background level
//! B is estimated robustly and subtracted before centroiding and before the weighted size
//! (`I - B`, pixels of a cluster only), so the centroid of a PSF on a pedestal is unbiased.
//! Labelling is iterative (run-length union-find, single pass over the rows), with a documented
//! capacity of clusters and runs; an overflow is reported in [`DetectStats`], never a crash.

/// A pixel type the core reads without conversion.
pub trait Pixel: Copy + Send + Sync + 'static {
    /// The raw value as f32 (no scaling).
    fn to_f32(self) -> f32;
    /// True for exact zero (ROI products are exactly 0 outside their windows).
    fn is_zero(self) -> bool;
}

impl Pixel for u8 {
    #[inline]
    fn to_f32(self) -> f32 {
        self as f32
    }
    #[inline]
    fn is_zero(self) -> bool {
        self == 0
    }
}
impl Pixel for u16 {
    #[inline]
    fn to_f32(self) -> f32 {
        self as f32
    }
    #[inline]
    fn is_zero(self) -> bool {
        self == 0
    }
}
impl Pixel for f32 {
    #[inline]
    fn to_f32(self) -> f32 {
        self
    }
    #[inline]
    fn is_zero(self) -> bool {
        self == 0.0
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
    /// Most above-threshold runs per frame. Default 65536.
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
    /// More runs than `max_runs`; labelling stopped early for the remaining rows.
    pub run_overflow: bool,
    /// Clusters found before the capacity cut.
    pub n_found: usize,
}

/// Hysteresis cluster detector with buffers sized at construction.
#[derive(Debug, Clone)]
pub struct Detector {
    config: DetectConfig,
    width: usize,
    height: usize,
    capacity: DetectCapacity,
    // run buffers, union-find, accumulators, background mesh...
}

impl Detector {
    /// Detector for `width x height` frames with saturation value `saturation`.
    pub fn new(config: DetectConfig, width: usize, height: usize, saturation: f64, capacity: DetectCapacity) -> crate::Result<Self> {
        todo!()
    }

    /// Detect clusters; clears and fills `out` (never beyond `capacity.max_clusters`; `out`
    /// should be created with that capacity so this does not allocate).
    pub fn detect<T: Pixel>(&mut self, image: &ImageView<'_, T>, out: &mut Vec<Cluster>) -> Result<DetectStats, ImageError> {
        todo!()
    }

    /// The configuration.
    pub fn config(&self) -> &DetectConfig {
        &self.config
    }
}
