//! The one crossing of errors into Python: every failure becomes an instance of a class of
//! `farnav.errors`, so Python callers catch `farnav.FarnavError` and nothing else.

use farnav_core::{camera, catalog, lap, Error};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

/// The classes of `farnav.errors` the bindings raise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Configuration, camera or catalog values.
    Config,
    /// Image shape, dtype, layout or size.
    Frame,
    /// Any other argument or per-frame input.
    Input,
    /// A failure inside the core.
    Core,
    /// A configured capacity is too small for the request.
    Capacity,
}

impl Kind {
    fn class_name(self) -> &'static str {
        match self {
            Kind::Config => "ConfigError",
            Kind::Frame => "FrameError",
            Kind::Input => "InputError",
            Kind::Core => "CoreError",
            Kind::Capacity => "CapacityError",
        }
    }
}

/// Build a `farnav.errors` exception; `field` sets the `field` attribute of `InputError` and its
/// subclasses (it is left out of the message, which already names it).
pub fn farnav_err(py: Python<'_>, kind: Kind, message: impl Into<String>, field: Option<&str>) -> PyErr {
    let message = message.into();
    let built = (|| -> PyResult<PyErr> {
        let class = py.import("farnav.errors")?.getattr(kind.class_name())?;
        let obj = class.call1((message.as_str(),))?;
        if let Some(f) = field {
            if !matches!(kind, Kind::Core | Kind::Capacity) {
                obj.setattr("field", f)?;
            }
        }
        Ok(PyErr::from_value(obj))
    })();
    // Only reachable when the extension is loaded without its Python package.
    built.unwrap_or_else(|e| {
        let err = PyRuntimeError::new_err(format!("{}: {message}", kind.class_name()));
        err.set_cause(py, Some(e));
        err
    })
}

/// Shorthand for a `farnav.errors` exception, acquiring the interpreter (already held by every
/// caller, so this only re-enters).
pub fn err(kind: Kind, message: impl Into<String>, field: Option<&str>) -> PyErr {
    let message = message.into();
    Python::attach(|py| farnav_err(py, kind, message, field))
}

/// A core error on its way to Python (the single mapping from `farnav_core::Error`).
#[derive(Debug)]
pub struct CoreErr(pub Error);

impl From<Error> for CoreErr {
    fn from(e: Error) -> Self {
        CoreErr(e)
    }
}

impl From<CoreErr> for PyErr {
    fn from(e: CoreErr) -> PyErr {
        let (kind, field) = classify(&e.0);
        err(kind, e.0.to_string(), field)
    }
}

/// Which Python class a core error becomes, and the field it names.
fn classify(e: &Error) -> (Kind, Option<&'static str>) {
    match e {
        Error::Config { field, .. } => (Kind::Config, Some(field)),
        Error::Camera(camera::Error::InvalidParameter { name, .. }) => (Kind::Config, Some(name)),
        #[allow(unreachable_patterns)]
        Error::Camera(_) => (Kind::Config, None),
        Error::Catalog(c) => match c {
            catalog::Error::InvalidStar { field, .. } => (Kind::Config, Some(field)),
            _ => (Kind::Config, None),
        },
        Error::Image(_) => (Kind::Frame, None),
        Error::Input { field, .. } => (Kind::Input, Some(field)),
        Error::Assignment(lap::Error::Capacity { .. }) => (Kind::Capacity, None),
        Error::Assignment(_) | Error::Attitude(_) => (Kind::Core, None),
    }
}

/// `Result` of core calls, mapped into Python exceptions with `?`.
pub trait IntoPyResult<T> {
    /// Map the core error through [`CoreErr`].
    fn py(self) -> PyResult<T>;
}

impl<T> IntoPyResult<T> for Result<T, Error> {
    fn py(self) -> PyResult<T> {
        self.map_err(|e| PyErr::from(CoreErr(e)))
    }
}
