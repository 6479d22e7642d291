//! The pipeline's configuration: which composition of stages runs ([`Mode`]), every stage's
//! parameters ([`PipelineConfig`]) and the buffer capacities ([`Capacities`]), each with its
//! defaults and a `validate()` that names the bad field. Plain data, checked once at
//! construction of the [`super::FrameProcessor`].

use crate::aberration::AberrationConfig;
use crate::detect::{BackgroundMode, DetectConfig, ThresholdMode};
use crate::starid::{StarIdConfig, StarIdMethod};
use crate::target::{TargetConfig, TargetMethod};
use crate::track::{HotspotMethod, TrackConfig};
use crate::Error;

/// Largest accepted capacity of any buffer.
const MAX_CAPACITY: usize = 1 << 24;

/// Which composition of stages runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The paper's method as published.
    Paper,
    /// farnav's robust tracker (default).
    Robust,
}

/// Camera attitude estimation settings (paper 2.4).
#[derive(Debug, Clone, PartialEq)]
pub struct AttitudeConfig {
    /// Refine the camera mount from identified stars. Default `true`.
    pub estimate: bool,
    /// Fewest identified stars for an attitude update (paper n_min = 10). Default 4 (robust).
    pub n_min: u32,
    /// Weight of the previous mount estimate in eq. 16, [0, 1). Default 0.9 (smooths). Robust
    /// mode reaches it through the start-up schedule of [`MountFilter::with_startup`], with
    /// measurements weighted by their number of stars ([`MOUNT_WEIGHT_N_REF`]).
    ///
    /// [`MountFilter::with_startup`]: crate::attitude::MountFilter::with_startup
    /// [`MOUNT_WEIGHT_N_REF`]: super::MOUNT_WEIGHT_N_REF
    pub lambda: f64,
    /// Largest star residual after the fit for a solution to be accepted, pixels. Default 2.0.
    pub max_residual_px: f64,
}

impl Default for AttitudeConfig {
    fn default() -> Self {
        Self { estimate: true, n_min: 4, lambda: 0.9, max_residual_px: 2.0 }
    }
}

/// Every parameter of the pipeline. Defaults are those of [`PipelineConfig::robust`].
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineConfig {
    /// Composition. Default `Robust`.
    pub mode: Mode,
    /// Cluster detection (I1, I2 or auto).
    pub detect: DetectConfig,
    /// Star identification (magnitude limit, match radius).
    pub starid: StarIdConfig,
    /// Tracking (omega_p, omega_s, Delta p_max, Delta s_max, N_min, v_min).
    pub track: TrackConfig,
    /// Target selection.
    pub target: TargetConfig,
    /// Attitude estimation (n_min, lambda).
    pub attitude: AttitudeConfig,
    /// Aberration correction on/off.
    pub aberration: AberrationConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self::robust()
    }
}

impl PipelineConfig {
    /// The paper's method: nearest-neighbour star marking, velocity hot spots, eq. 11-13 target,
    /// n_min = 10.
    pub fn paper() -> Self {
        Self {
            mode: Mode::Paper,
            detect: DetectConfig { threshold: ThresholdMode::Auto, background: BackgroundMode::Global, ..DetectConfig::default() },
            starid: StarIdConfig { method: StarIdMethod::Nearest, match_radius_px: 3.0, ..StarIdConfig::default() },
            track: TrackConfig::paper(),
            target: TargetConfig::paper(),
            attitude: AttitudeConfig { estimate: true, n_min: 10, lambda: 0.9, ..AttitudeConfig::default() },
            aberration: AberrationConfig::default(),
        }
    }
    /// farnav's robust composition (the default).
    pub fn robust() -> Self {
        Self {
            mode: Mode::Robust,
            detect: DetectConfig { threshold: ThresholdMode::Auto, background: BackgroundMode::Local, ..DetectConfig::default() },
            starid: StarIdConfig { method: StarIdMethod::Consensus, ..StarIdConfig::default() },
            track: TrackConfig { hotspot_method: HotspotMethod::Evidence, ..TrackConfig::default() },
            target: TargetConfig { method: TargetMethod::Track, ..TargetConfig::default() },
            attitude: AttitudeConfig { n_min: 4, ..AttitudeConfig::default() },
            aberration: AberrationConfig::default(),
        }
    }
    /// Check every field; the error names the field (`"starid.match_radius_px"`).
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |field: &'static str, reason: &str| Err(Error::Config { field, reason: reason.to_string() });
        let d = &self.detect;
        if !(d.i1.is_finite() && (0.0..=1.0).contains(&d.i1)) {
            return bad("detect.i1", "must be in [0, 1]");
        }
        if !(d.i2.is_finite() && d.i2 >= d.i1 && d.i2 <= 1.0) {
            return bad("detect.i2", "must be in [i1, 1]");
        }
        if !(d.k_low.is_finite() && d.k_low > 0.0) {
            return bad("detect.k_low", "must be finite and > 0");
        }
        if !(d.k_high.is_finite() && d.k_high >= d.k_low) {
            return bad("detect.k_high", "must be finite and >= k_low");
        }
        if d.mesh_px < 4 {
            return bad("detect.mesh_px", "must be at least 4");
        }
        if d.sample_step == 0 {
            return bad("detect.sample_step", "must be at least 1");
        }
        if d.min_pixels == 0 {
            return bad("detect.min_pixels", "must be at least 1");
        }
        self.starid.validate()?;
        self.track.validate()?;
        self.target.validate()?;
        let a = &self.attitude;
        if a.n_min < 2 {
            return bad("attitude.n_min", "must be at least 2 (the q-method needs two stars)");
        }
        if !(a.lambda.is_finite() && (0.0..1.0).contains(&a.lambda)) {
            return bad("attitude.lambda", "must be in [0, 1)");
        }
        if !(a.max_residual_px.is_finite() && a.max_residual_px > 0.0) {
            return bad("attitude.max_residual_px", "must be finite and > 0");
        }
        Ok(())
    }
}

/// Buffer capacities, fixed at construction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capacities {
    /// Most clusters per frame. Default 1024.
    pub max_clusters: usize,
    /// Most runs (row segments) of cluster pixels per frame, also the most pending fill seeds
    /// and clusters before the `max_clusters` cut (see `DetectCapacity::max_runs`). Default 65536.
    pub max_runs: usize,
    /// Most catalog stars predicted per frame. Default 1024.
    pub max_stars: usize,
    /// Most entries of the hot-pixel map. Default 4096.
    pub max_hot: usize,
}

impl Default for Capacities {
    fn default() -> Self {
        Self { max_clusters: 1024, max_runs: 65536, max_stars: 1024, max_hot: 4096 }
    }
}

impl Capacities {
    /// Check every field; the error names the field (`"capacities.max_clusters"`).
    pub fn validate(&self) -> crate::Result<()> {
        let check = |field: &'static str, v: usize| {
            if v == 0 || v > MAX_CAPACITY {
                Err(Error::Config { field, reason: format!("must be in [1, {MAX_CAPACITY}], got {v}") })
            } else {
                Ok(())
            }
        };
        check("capacities.max_clusters", self.max_clusters)?;
        check("capacities.max_runs", self.max_runs)?;
        check("capacities.max_stars", self.max_stars)?;
        check("capacities.max_hot", self.max_hot)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_paper_and_robust_compositions() {
        let p = PipelineConfig::paper();
        assert_eq!(p.mode, Mode::Paper);
        assert_eq!((p.detect.threshold, p.detect.background), (ThresholdMode::Auto, BackgroundMode::Global));
        assert_eq!(p.starid.method, StarIdMethod::Nearest);
        assert_eq!(p.starid.match_radius_px, 3.0);
        assert_eq!(p.track.hotspot_method, HotspotMethod::Velocity);
        assert_eq!(p.target.method, TargetMethod::Paper);
        assert_eq!((p.attitude.n_min, p.attitude.lambda), (10, 0.9));
        assert!(p.aberration.enabled && p.aberration.annual && p.aberration.orbital);
        let r = PipelineConfig::robust();
        assert_eq!(r.mode, Mode::Robust);
        assert_eq!((r.detect.threshold, r.detect.background), (ThresholdMode::Auto, BackgroundMode::Local));
        assert_eq!(r.starid.method, StarIdMethod::Consensus);
        assert_eq!(r.track.hotspot_method, HotspotMethod::Evidence);
        assert_eq!(r.target.method, TargetMethod::Track);
        assert_eq!(r.attitude.n_min, 4);
        assert_eq!(PipelineConfig::default(), r);
        assert!(p.validate().is_ok() && r.validate().is_ok());
    }

    #[test]
    fn test_validate_names_the_bad_field() {
        let field_of = |c: PipelineConfig| match c.validate() {
            Err(Error::Config { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let mut c = PipelineConfig::robust();
        c.detect.i2 = 0.01;
        assert_eq!(field_of(c), "detect.i2");
        let mut c = PipelineConfig::robust();
        c.starid.match_radius_px = f64::NAN;
        assert_eq!(field_of(c), "starid.match_radius_px");
        let mut c = PipelineConfig::paper();
        c.track.dp_max_px = -1.0;
        assert_eq!(field_of(c), "track.dp_max_px");
        let mut c = PipelineConfig::paper();
        c.target.min_confidence = 2.0;
        assert_eq!(field_of(c), "target.min_confidence");
        let mut c = PipelineConfig::robust();
        c.attitude.lambda = 1.0;
        assert_eq!(field_of(c), "attitude.lambda");
        let mut c = PipelineConfig::robust();
        c.attitude.n_min = 1;
        assert_eq!(field_of(c), "attitude.n_min");
        let caps = Capacities { max_stars: 0, ..Capacities::default() };
        assert!(matches!(caps.validate(), Err(Error::Config { field: "capacities.max_stars", .. })));
        assert!(Capacities::default().validate().is_ok());
    }
}
