//! `PipelineConfig` <-> nested dict with the Rust field names.
//!
//! The Rust `PipelineConfig::paper()` / `robust()` are the single source of the defaults. A dict
//! from Python starts from the defaults of its `mode` (default `"robust"`) and overwrites only the
//! keys it gives; an unknown key or a value of the wrong type is a `ConfigError` naming the full
//! key path (`"track.dp_max_px"`). The struct destructurings are exhaustive on purpose: a field
//! added to a core config fails to compile here until it is exposed.

use farnav_core::aberration::AberrationConfig;
use farnav_core::detect::{BackgroundMode, DetectCapacity, DetectConfig, ThresholdMode};
use farnav_core::pipeline::{AttitudeConfig, Capacities, Mode, PipelineConfig};
use farnav_core::starid::{StarIdConfig, StarIdMethod};
use farnav_core::target::{TargetConfig, TargetMethod};
use farnav_core::track::{HotspotMethod, LinkMethod, TrackConfig};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyString};

use crate::errors::{err, Kind};

const MODES: &[(&str, Mode)] = &[("paper", Mode::Paper), ("robust", Mode::Robust)];
const THRESHOLDS: &[(&str, ThresholdMode)] = &[("auto", ThresholdMode::Auto), ("fixed", ThresholdMode::Fixed)];
const BACKGROUNDS: &[(&str, BackgroundMode)] = &[("global", BackgroundMode::Global), ("local", BackgroundMode::Local)];
const STARID_METHODS: &[(&str, StarIdMethod)] =
    &[("nearest", StarIdMethod::Nearest), ("consensus", StarIdMethod::Consensus)];
const HOTSPOT_METHODS: &[(&str, HotspotMethod)] = &[
    ("velocity", HotspotMethod::Velocity),
    ("evidence", HotspotMethod::Evidence),
    ("user_list_only", HotspotMethod::UserListOnly),
];
const LINK_METHODS: &[(&str, LinkMethod)] = &[("paper", LinkMethod::Paper), ("motion_model", LinkMethod::MotionModel)];
const TARGET_METHODS: &[(&str, TargetMethod)] = &[("paper", TargetMethod::Paper), ("track", TargetMethod::Track)];

fn name_of<T: PartialEq + Copy>(table: &[(&'static str, T)], v: T) -> &'static str {
    table.iter().find(|(_, x)| *x == v).map(|(n, _)| *n).unwrap_or("?")
}

/// The defaults of a mode by name.
pub fn mode_defaults(mode: &str) -> PyResult<PipelineConfig> {
    match mode {
        "paper" => Ok(PipelineConfig::paper()),
        "robust" => Ok(PipelineConfig::robust()),
        _ => Err(err(
            Kind::Config,
            format!("config key 'mode' must be 'robust' or 'paper', got '{mode}'"),
            Some("mode"),
        )),
    }
}

// ---- to dict ----

/// Nested dict of a pipeline config.
pub fn pipeline_to_dict<'py>(py: Python<'py>, c: &PipelineConfig) -> PyResult<Bound<'py, PyDict>> {
    let PipelineConfig { mode, detect, starid, track, target, attitude, aberration } = c;
    let d = PyDict::new(py);
    d.set_item("mode", name_of(MODES, *mode))?;
    d.set_item("detect", detect_to_dict(py, detect)?)?;
    d.set_item("starid", starid_to_dict(py, starid)?)?;
    d.set_item("track", track_to_dict(py, track)?)?;
    d.set_item("target", target_to_dict(py, target)?)?;
    d.set_item("attitude", attitude_to_dict(py, attitude)?)?;
    d.set_item("aberration", aberration_to_dict(py, aberration)?)?;
    Ok(d)
}

/// Dict of the detection table.
pub fn detect_to_dict<'py>(py: Python<'py>, c: &DetectConfig) -> PyResult<Bound<'py, PyDict>> {
    let DetectConfig { threshold, i1, i2, k_low, k_high, background, mesh_px, sample_step, min_pixels, subtract_background } =
        c;
    let d = PyDict::new(py);
    d.set_item("threshold", name_of(THRESHOLDS, *threshold))?;
    d.set_item("i1", *i1)?;
    d.set_item("i2", *i2)?;
    d.set_item("k_low", *k_low)?;
    d.set_item("k_high", *k_high)?;
    d.set_item("background", name_of(BACKGROUNDS, *background))?;
    d.set_item("mesh_px", *mesh_px)?;
    d.set_item("sample_step", *sample_step)?;
    d.set_item("min_pixels", *min_pixels)?;
    d.set_item("subtract_background", *subtract_background)?;
    Ok(d)
}

fn starid_to_dict<'py>(py: Python<'py>, c: &StarIdConfig) -> PyResult<Bound<'py, PyDict>> {
    let StarIdConfig {
        method,
        mag_limit,
        match_radius_px,
        max_prior_error_deg,
        refine_radius_px,
        min_consensus,
        max_anchor_clusters,
        max_anchor_stars,
    } = c;
    let d = PyDict::new(py);
    d.set_item("method", name_of(STARID_METHODS, *method))?;
    d.set_item("mag_limit", *mag_limit)?;
    d.set_item("match_radius_px", *match_radius_px)?;
    d.set_item("max_prior_error_deg", *max_prior_error_deg)?;
    d.set_item("refine_radius_px", *refine_radius_px)?;
    d.set_item("min_consensus", *min_consensus)?;
    d.set_item("max_anchor_clusters", *max_anchor_clusters)?;
    d.set_item("max_anchor_stars", *max_anchor_stars)?;
    Ok(d)
}

fn track_to_dict<'py>(py: Python<'py>, c: &TrackConfig) -> PyResult<Bound<'py, PyDict>> {
    let TrackConfig {
        w_p,
        w_s,
        dp_max_px,
        ds_max,
        n_min,
        v_min_px_s,
        hotspot_method,
        hot_radius_px,
        link,
        ds_rel_max,
        dp_fast_px,
        static_tol_px,
        hot_evidence,
        sharp_ratio,
        psf_ratio,
        inertial_tol_px,
        jitter_min_px,
    } = c;
    let d = PyDict::new(py);
    d.set_item("w_p", *w_p)?;
    d.set_item("w_s", *w_s)?;
    d.set_item("dp_max_px", *dp_max_px)?;
    d.set_item("ds_max", *ds_max)?;
    d.set_item("n_min", *n_min)?;
    d.set_item("v_min_px_s", *v_min_px_s)?;
    d.set_item("hotspot_method", name_of(HOTSPOT_METHODS, *hotspot_method))?;
    d.set_item("hot_radius_px", *hot_radius_px)?;
    d.set_item("link", name_of(LINK_METHODS, *link))?;
    d.set_item("ds_rel_max", *ds_rel_max)?;
    d.set_item("dp_fast_px", *dp_fast_px)?;
    d.set_item("static_tol_px", *static_tol_px)?;
    d.set_item("hot_evidence", *hot_evidence)?;
    d.set_item("sharp_ratio", *sharp_ratio)?;
    d.set_item("psf_ratio", *psf_ratio)?;
    d.set_item("inertial_tol_px", *inertial_tol_px)?;
    d.set_item("jitter_min_px", *jitter_min_px)?;
    Ok(d)
}

fn target_to_dict<'py>(py: Python<'py>, c: &TargetConfig) -> PyResult<Bound<'py, PyDict>> {
    let TargetConfig { method, confirm_frames, coast_frames, report_coasted, gate_px, min_confidence, reacquire_frames } =
        c;
    let d = PyDict::new(py);
    d.set_item("method", name_of(TARGET_METHODS, *method))?;
    d.set_item("confirm_frames", *confirm_frames)?;
    d.set_item("coast_frames", *coast_frames)?;
    d.set_item("report_coasted", *report_coasted)?;
    d.set_item("gate_px", *gate_px)?;
    d.set_item("min_confidence", *min_confidence)?;
    d.set_item("reacquire_frames", *reacquire_frames)?;
    Ok(d)
}

fn attitude_to_dict<'py>(py: Python<'py>, c: &AttitudeConfig) -> PyResult<Bound<'py, PyDict>> {
    let AttitudeConfig { estimate, n_min, lambda, max_residual_px } = c;
    let d = PyDict::new(py);
    d.set_item("estimate", *estimate)?;
    d.set_item("n_min", *n_min)?;
    d.set_item("lambda", *lambda)?;
    d.set_item("max_residual_px", *max_residual_px)?;
    Ok(d)
}

fn aberration_to_dict<'py>(py: Python<'py>, c: &AberrationConfig) -> PyResult<Bound<'py, PyDict>> {
    let AberrationConfig { enabled, annual, orbital } = c;
    let d = PyDict::new(py);
    d.set_item("enabled", *enabled)?;
    d.set_item("annual", *annual)?;
    d.set_item("orbital", *orbital)?;
    Ok(d)
}

// ---- from dict ----

pub(crate) fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

fn type_name(v: &Bound<'_, PyAny>) -> String {
    v.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into())
}

fn bad(path: &str, what: &str, v: &Bound<'_, PyAny>) -> PyErr {
    let shown = v.repr().map(|r| r.to_string()).unwrap_or_else(|_| "?".into());
    err(
        Kind::Config,
        format!("config key '{path}' must be {what}, got {} {shown}", type_name(v)),
        Some(path),
    )
}

pub(crate) fn as_table<'a, 'py>(v: &'a Bound<'py, PyAny>, path: &str) -> PyResult<&'a Bound<'py, PyDict>> {
    v.cast::<PyDict>().map_err(|_| bad(path, "a table (dict)", v))
}

pub(crate) fn key_of(k: &Bound<'_, PyAny>, prefix: &str) -> PyResult<String> {
    match k.cast::<PyString>() {
        Ok(s) => Ok(s.to_str()?.to_string()),
        Err(_) => {
            let where_ = if prefix.is_empty() { "the config".to_string() } else { format!("'{prefix}'") };
            Err(err(
                Kind::Config,
                format!("keys of {where_} must be strings, got {} {}", type_name(k), k.repr()?),
                if prefix.is_empty() { None } else { Some(prefix) },
            ))
        }
    }
}

pub(crate) fn unknown(path: &str, prefix: &str, known: &Bound<'_, PyDict>) -> PyErr {
    let names: Vec<String> = known.keys().iter().map(|k| k.to_string()).collect();
    let table = if prefix.is_empty() { "the config".to_string() } else { format!("'{prefix}'") };
    err(
        Kind::Config,
        format!("unknown key '{path}'; the keys of {table} are: {}", names.join(", ")),
        Some(path),
    )
}

pub(crate) fn num(v: &Bound<'_, PyAny>, path: &str) -> PyResult<f64> {
    // bool is an int subclass in Python; a flag given for a number is a mistake, not 0 or 1.
    if v.is_instance_of::<PyBool>() || v.is_instance_of::<PyString>() {
        return Err(bad(path, "a number", v));
    }
    v.extract::<f64>().map_err(|_| bad(path, "a number", v))
}

pub(crate) fn uint(v: &Bound<'_, PyAny>, path: &str) -> PyResult<u32> {
    if v.is_instance_of::<PyBool>() || v.is_instance_of::<PyFloat>() {
        return Err(bad(path, "a non-negative integer", v));
    }
    v.extract::<u32>().map_err(|_| bad(path, "a non-negative integer below 2**32", v))
}

fn boolean(v: &Bound<'_, PyAny>, path: &str) -> PyResult<bool> {
    if !v.is_instance_of::<PyBool>() {
        return Err(bad(path, "true or false (bool)", v));
    }
    v.extract::<bool>()
}

fn choice<T: Copy>(v: &Bound<'_, PyAny>, path: &str, table: &[(&'static str, T)]) -> PyResult<T> {
    let names: Vec<String> = table.iter().map(|(n, _)| format!("'{n}'")).collect();
    let what = format!("one of {}", names.join(", "));
    let s = v.cast::<PyString>().map_err(|_| bad(path, &what, v))?.to_str()?.to_string();
    table.iter().find(|(n, _)| *n == s).map(|(_, x)| *x).ok_or_else(|| bad(path, &what, v))
}

/// Pipeline config from a nested dict (or the robust defaults for `None`).
pub fn pipeline_from_dict(obj: Option<&Bound<'_, PyAny>>) -> PyResult<PipelineConfig> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(PipelineConfig::robust());
    };
    let py = obj.py();
    let d = as_table(obj, "config")?;
    let mode = match d.get_item("mode")? {
        Some(m) => choice(&m, "mode", MODES)?,
        None => Mode::Robust,
    };
    let mut c = match mode {
        Mode::Paper => PipelineConfig::paper(),
        Mode::Robust => PipelineConfig::robust(),
    };
    c.mode = mode;
    for (k, v) in d.iter() {
        let key = key_of(&k, "")?;
        match key.as_str() {
            "mode" => {} // applied first
            "detect" => apply_detect(as_table(&v, "detect")?, "detect", &mut c.detect)?,
            "starid" => apply_starid(as_table(&v, "starid")?, "starid", &mut c.starid)?,
            "track" => apply_track(as_table(&v, "track")?, "track", &mut c.track)?,
            "target" => apply_target(as_table(&v, "target")?, "target", &mut c.target)?,
            "attitude" => apply_attitude(as_table(&v, "attitude")?, "attitude", &mut c.attitude)?,
            "aberration" => apply_aberration(as_table(&v, "aberration")?, "aberration", &mut c.aberration)?,
            _ => return Err(unknown(&key, "", &pipeline_to_dict(py, &c)?)),
        }
    }
    Ok(c)
}

/// Overwrite the detection fields given in `d` (key paths prefixed by `prefix`).
pub fn apply_detect(d: &Bound<'_, PyDict>, prefix: &str, c: &mut DetectConfig) -> PyResult<()> {
    for (k, v) in d.iter() {
        let key = key_of(&k, prefix)?;
        let p = join(prefix, &key);
        match key.as_str() {
            "threshold" => c.threshold = choice(&v, &p, THRESHOLDS)?,
            "i1" => c.i1 = num(&v, &p)?,
            "i2" => c.i2 = num(&v, &p)?,
            "k_low" => c.k_low = num(&v, &p)?,
            "k_high" => c.k_high = num(&v, &p)?,
            "background" => c.background = choice(&v, &p, BACKGROUNDS)?,
            "mesh_px" => c.mesh_px = uint(&v, &p)?,
            "sample_step" => c.sample_step = uint(&v, &p)?,
            "min_pixels" => c.min_pixels = uint(&v, &p)?,
            "subtract_background" => c.subtract_background = boolean(&v, &p)?,
            _ => return Err(unknown(&p, prefix, &detect_to_dict(d.py(), c)?)),
        }
    }
    Ok(())
}

fn apply_starid(d: &Bound<'_, PyDict>, prefix: &str, c: &mut StarIdConfig) -> PyResult<()> {
    for (k, v) in d.iter() {
        let key = key_of(&k, prefix)?;
        let p = join(prefix, &key);
        match key.as_str() {
            "method" => c.method = choice(&v, &p, STARID_METHODS)?,
            "mag_limit" => c.mag_limit = num(&v, &p)?,
            "match_radius_px" => c.match_radius_px = num(&v, &p)?,
            "max_prior_error_deg" => c.max_prior_error_deg = num(&v, &p)?,
            "refine_radius_px" => c.refine_radius_px = num(&v, &p)?,
            "min_consensus" => c.min_consensus = uint(&v, &p)?,
            "max_anchor_clusters" => c.max_anchor_clusters = uint(&v, &p)?,
            "max_anchor_stars" => c.max_anchor_stars = uint(&v, &p)?,
            _ => return Err(unknown(&p, prefix, &starid_to_dict(d.py(), c)?)),
        }
    }
    Ok(())
}

fn apply_track(d: &Bound<'_, PyDict>, prefix: &str, c: &mut TrackConfig) -> PyResult<()> {
    for (k, v) in d.iter() {
        let key = key_of(&k, prefix)?;
        let p = join(prefix, &key);
        match key.as_str() {
            "w_p" => c.w_p = num(&v, &p)?,
            "w_s" => c.w_s = num(&v, &p)?,
            "dp_max_px" => c.dp_max_px = num(&v, &p)?,
            "ds_max" => c.ds_max = num(&v, &p)?,
            "n_min" => c.n_min = uint(&v, &p)?,
            "v_min_px_s" => c.v_min_px_s = num(&v, &p)?,
            "hotspot_method" => c.hotspot_method = choice(&v, &p, HOTSPOT_METHODS)?,
            "hot_radius_px" => c.hot_radius_px = num(&v, &p)?,
            "link" => c.link = choice(&v, &p, LINK_METHODS)?,
            "ds_rel_max" => c.ds_rel_max = num(&v, &p)?,
            "dp_fast_px" => c.dp_fast_px = num(&v, &p)?,
            "static_tol_px" => c.static_tol_px = num(&v, &p)?,
            "hot_evidence" => c.hot_evidence = num(&v, &p)?,
            "sharp_ratio" => c.sharp_ratio = num(&v, &p)?,
            "psf_ratio" => c.psf_ratio = num(&v, &p)?,
            "inertial_tol_px" => c.inertial_tol_px = num(&v, &p)?,
            "jitter_min_px" => c.jitter_min_px = num(&v, &p)?,
            _ => return Err(unknown(&p, prefix, &track_to_dict(d.py(), c)?)),
        }
    }
    Ok(())
}

fn apply_target(d: &Bound<'_, PyDict>, prefix: &str, c: &mut TargetConfig) -> PyResult<()> {
    for (k, v) in d.iter() {
        let key = key_of(&k, prefix)?;
        let p = join(prefix, &key);
        match key.as_str() {
            "method" => c.method = choice(&v, &p, TARGET_METHODS)?,
            "confirm_frames" => c.confirm_frames = uint(&v, &p)?,
            "coast_frames" => c.coast_frames = uint(&v, &p)?,
            "report_coasted" => c.report_coasted = boolean(&v, &p)?,
            "gate_px" => c.gate_px = num(&v, &p)?,
            "min_confidence" => c.min_confidence = num(&v, &p)?,
            "reacquire_frames" => c.reacquire_frames = uint(&v, &p)?,
            _ => return Err(unknown(&p, prefix, &target_to_dict(d.py(), c)?)),
        }
    }
    Ok(())
}

fn apply_attitude(d: &Bound<'_, PyDict>, prefix: &str, c: &mut AttitudeConfig) -> PyResult<()> {
    for (k, v) in d.iter() {
        let key = key_of(&k, prefix)?;
        let p = join(prefix, &key);
        match key.as_str() {
            "estimate" => c.estimate = boolean(&v, &p)?,
            "n_min" => c.n_min = uint(&v, &p)?,
            "lambda" => c.lambda = num(&v, &p)?,
            "max_residual_px" => c.max_residual_px = num(&v, &p)?,
            _ => return Err(unknown(&p, prefix, &attitude_to_dict(d.py(), c)?)),
        }
    }
    Ok(())
}

fn apply_aberration(d: &Bound<'_, PyDict>, prefix: &str, c: &mut AberrationConfig) -> PyResult<()> {
    for (k, v) in d.iter() {
        let key = key_of(&k, prefix)?;
        let p = join(prefix, &key);
        match key.as_str() {
            "enabled" => c.enabled = boolean(&v, &p)?,
            "annual" => c.annual = boolean(&v, &p)?,
            "orbital" => c.orbital = boolean(&v, &p)?,
            _ => return Err(unknown(&p, prefix, &aberration_to_dict(d.py(), c)?)),
        }
    }
    Ok(())
}

// ---- capacities ----

/// Dict of the buffer capacities.
pub fn capacities_to_dict<'py>(py: Python<'py>, c: &Capacities) -> PyResult<Bound<'py, PyDict>> {
    let Capacities { max_clusters, max_runs, max_stars, max_hot } = c;
    let d = PyDict::new(py);
    d.set_item("max_clusters", *max_clusters)?;
    d.set_item("max_runs", *max_runs)?;
    d.set_item("max_stars", *max_stars)?;
    d.set_item("max_hot", *max_hot)?;
    Ok(d)
}

fn count(v: &Bound<'_, PyAny>, path: &str) -> PyResult<usize> {
    let n = uint(v, path)?;
    if n == 0 {
        return Err(bad(path, "a positive integer", v));
    }
    Ok(n as usize)
}

/// Capacities from a dict (`None` = defaults); keys as [`capacities_to_dict`].
pub fn capacities_from_dict(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Capacities> {
    let mut c = Capacities::default();
    let Some(obj) = obj.filter(|o| !o.is_none()) else { return Ok(c) };
    let d = as_table(obj, "capacities")?;
    for (k, v) in d.iter() {
        let key = key_of(&k, "capacities")?;
        let p = join("capacities", &key);
        match key.as_str() {
            "max_clusters" => c.max_clusters = count(&v, &p)?,
            "max_runs" => c.max_runs = count(&v, &p)?,
            "max_stars" => c.max_stars = count(&v, &p)?,
            "max_hot" => c.max_hot = count(&v, &p)?,
            _ => return Err(unknown(&p, "capacities", &capacities_to_dict(d.py(), &c)?)),
        }
    }
    Ok(c)
}

/// Detector capacities from a dict with keys `max_clusters`, `max_runs` (`None` = defaults).
pub fn detect_capacity_from_dict(obj: Option<&Bound<'_, PyAny>>) -> PyResult<DetectCapacity> {
    let mut c = DetectCapacity::default();
    let Some(obj) = obj.filter(|o| !o.is_none()) else { return Ok(c) };
    let d = as_table(obj, "capacities")?;
    for (k, v) in d.iter() {
        let key = key_of(&k, "capacities")?;
        let p = join("capacities", &key);
        match key.as_str() {
            "max_clusters" => c.max_clusters = count(&v, &p)?,
            "max_runs" => c.max_runs = count(&v, &p)?,
            _ => {
                let known = PyDict::new(d.py());
                known.set_item("max_clusters", c.max_clusters)?;
                known.set_item("max_runs", c.max_runs)?;
                return Err(unknown(&p, "capacities", &known));
            }
        }
    }
    Ok(c)
}
