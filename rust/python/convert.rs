//! Conversions between numpy/Python values and crate types, and the mapping
//! of crate errors to `corrigible.errors` exceptions. Shared by every binding.

use crate::confidence::ConfidenceOptions;
use crate::diagnosis::DiagnosisOptions;
use crate::error::Error;
use crate::interrupt;
use crate::limits;
use crate::trajectory::Trajectory;
use nalgebra::DMatrix;
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyKeyboardInterrupt, PyTypeError, PyValueError};
use pyo3::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Raise the `corrigible.errors` class that matches a crate error.
pub(crate) fn raise(py: Python<'_>, err: Error) -> PyErr {
    let class = match &err {
        Error::Interrupted => return PyKeyboardInterrupt::new_err("interrupted"),
        Error::Urdf(_) => "UrdfError",
        Error::UnknownName { .. } => "UnknownNameError",
        Error::Shape { .. } => "ShapeError",
        Error::NonFinite { .. } => "NonFiniteError",
        Error::Value { .. } | Error::Field { .. } => "ParameterError",
        Error::Unreachable(_) => "UnreachableError",
    };
    error_class(py, class, err.to_string())
}

pub(crate) fn error_class(py: Python<'_>, class: &str, msg: String) -> PyErr {
    match py.import("corrigible.errors").and_then(|m| m.getattr(class)) {
        Ok(cls) => PyErr::from_type(cls.cast_into().expect("errors are classes"), msg),
        Err(e) => e,
    }
}

/// The `check()` of every solver result: the result itself when it
/// converged, else ConvergenceError saying what, how it ended and `detail`.
pub(crate) fn checked<T: pyo3::PyClass>(
    slf: PyRef<'_, T>,
    converged: bool,
    what: &str,
    status: &str,
    iterations: usize,
    detail: String,
) -> PyResult<Py<T>> {
    if converged {
        return Ok(slf.into());
    }
    Err(error_class(
        slf.py(),
        "ConvergenceError",
        format!("{what} did not converge: status {status} after {iterations} iterations ({detail})"),
    ))
}

/// How often a waiting call looks for Ctrl-C.
const SIGNAL_POLL: Duration = Duration::from_millis(20);

/// Run `work` without the GIL on a helper thread while this thread watches
/// for signals: on Ctrl-C (or any signal handler that raises) the work is
/// asked to stop through `crate::interrupt`, and the handler's exception
/// (KeyboardInterrupt) is raised as soon as the work has stopped, which
/// every loop does at its next iteration. Costs a thread start (~20 us), so
/// it wraps the calls that can run long, not the microsecond ones.
pub(crate) fn interruptible<T: Send>(
    py: Python<'_>,
    work: impl FnOnce() -> crate::error::Result<T> + Send,
) -> PyResult<T> {
    let flag = interrupt::StopFlag::default();
    // Set by the worker before it wakes the watcher: `is_finished` turns true
    // only after the thread has returned, so waiting on it alone would miss
    // the wake-up and sleep a whole poll period on every call.
    let done = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let watcher = std::thread::current();
        let worker = {
            let flag = Arc::clone(&flag);
            let done = &done;
            scope.spawn(move || {
                let out = interrupt::with_flag(Some(flag), work);
                done.store(true, Ordering::Release);
                watcher.unpark();
                out
            })
        };
        loop {
            let finished = || done.load(Ordering::Acquire) || worker.is_finished();
            if finished() {
                break;
            }
            py.detach(|| std::thread::park_timeout(SIGNAL_POLL));
            if finished() {
                break;
            }
            if let Err(signal) = py.check_signals() {
                flag.store(true, Ordering::Relaxed);
                // The work stops at its next check; its result is discarded.
                let _ = py.detach(|| worker.join());
                return Err(signal);
            }
        }
        match py.detach(|| worker.join()) {
            Ok(result) => result.or_raise(py),
            Err(panic) => std::panic::resume_unwind(panic),
        }
    })
}

/// Iteration budgets above this make a call long enough to be worth
/// watching for Ctrl-C (the defaults are 50-200).
pub(crate) const LONG_ITERATIONS: usize = 10_000;
/// Trajectories longer than this make a per-waypoint IK call long enough.
pub(crate) const LONG_TRAJECTORY: usize = 200;

/// `work` without the GIL: watched for Ctrl-C through [`interruptible`] when
/// `long`, else on this thread (no thread start for a microsecond solve).
pub(crate) fn native<T: Send>(
    py: Python<'_>,
    long: bool,
    work: impl FnOnce() -> crate::error::Result<T> + Send,
) -> PyResult<T> {
    if long {
        interruptible(py, work)
    } else {
        py.detach(work).or_raise(py)
    }
}

pub(crate) trait OrRaise<T> {
    fn or_raise(self, py: Python<'_>) -> PyResult<T>;
}

impl<T> OrRaise<T> for crate::error::Result<T> {
    fn or_raise(self, py: Python<'_>) -> PyResult<T> {
        self.map_err(|e| raise(py, e))
    }
}

/// Any array-like of real numbers as a float64 array with `ndim` dimensions
/// (row-major values and shape). Complex values are refused (numpy would drop
/// their imaginary part), and so is an array of more than
/// `limits::MAX_ARRAY_VALUES` values, before anything is copied.
pub(crate) fn array(
    obj: &Bound<'_, PyAny>,
    arg: &'static str,
    ndim: usize,
) -> PyResult<(Vec<f64>, Vec<usize>)> {
    let py = obj.py();
    let arr: PyReadonlyArrayDyn<'_, f64> = match obj.extract() {
        Ok(a) => a,
        Err(_) => {
            let np = py.import("numpy")?;
            // Only a conversion failure is "not numbers"; anything else (Ctrl-C
            // during a long conversion, MemoryError) propagates as it is.
            let not_numbers = |e: PyErr| {
                if e.is_instance_of::<PyTypeError>(py) || e.is_instance_of::<PyValueError>(py) {
                    PyTypeError::new_err(format!("{arg}: not an array of numbers ({e})"))
                } else {
                    e
                }
            };
            let raw = np.call_method1("asarray", (obj,)).map_err(not_numbers)?;
            let kind: String = raw.getattr("dtype")?.getattr("kind")?.extract()?;
            if kind == "c" {
                return Err(PyTypeError::new_err(format!(
                    "{arg}: expected real numbers, got complex ones"
                )));
            }
            check_array_size(py, arg, &raw.getattr("shape")?.extract::<Vec<usize>>()?)?;
            // As numpy converts: numeric strings, ints, bools; None gives NaN.
            np.call_method1("asarray", (raw, "float64"))
                .map_err(not_numbers)?
                .extract()?
        }
    };
    if arr.ndim() != ndim {
        return Err(error_class(
            py,
            "ShapeError",
            format!(
                "{arg}: expected a {ndim}-D array, got {}-D with shape {:?}",
                arr.ndim(),
                arr.shape()
            ),
        ));
    }
    let shape = arr.shape().to_vec();
    check_array_size(py, arg, &shape)?;
    let values: Vec<f64> = arr.as_array().iter().copied().collect();
    if values.iter().any(|v| !v.is_finite()) {
        return Err(raise(py, Error::NonFinite { arg }));
    }
    Ok((values, shape))
}

fn check_array_size(py: Python<'_>, arg: &'static str, shape: &[usize]) -> PyResult<()> {
    limits::product_at_most(arg, shape, limits::MAX_ARRAY_VALUES)
        .map(|_| ())
        .or_raise(py)
}

pub(crate) fn vector(obj: &Bound<'_, PyAny>, arg: &'static str, len: Option<usize>) -> PyResult<Vec<f64>> {
    let (v, shape) = array(obj, arg, 1)?;
    if let Some(n) = len {
        if shape[0] != n {
            return Err(error_class(
                obj.py(),
                "ShapeError",
                format!("{arg}: expected shape ({n},), got ({},)", shape[0]),
            ));
        }
    }
    Ok(v)
}

/// Configurations, one per row of a (P, dof) array: (row-major values, P).
pub(crate) fn configurations(
    obj: &Bound<'_, PyAny>,
    arg: &'static str,
    dof: usize,
) -> PyResult<(Vec<f64>, usize)> {
    rows_of(obj, arg, dof, "P")
}

/// A (rows, dof) array as row-major values and its row count; `rows` names
/// the first dimension in the error.
fn rows_of(obj: &Bound<'_, PyAny>, arg: &'static str, dof: usize, rows: &str) -> PyResult<(Vec<f64>, usize)> {
    let (v, shape) = array(obj, arg, 2)?;
    if shape[1] != dof {
        return Err(error_class(
            obj.py(),
            "ShapeError",
            format!("{arg}: expected shape ({rows}, {dof}), got {shape:?}"),
        ));
    }
    Ok((v, shape[0]))
}

pub(crate) fn trajectory(obj: &Bound<'_, PyAny>, arg: &'static str, dof: usize) -> PyResult<Trajectory> {
    let (v, t) = rows_of(obj, arg, dof, "T")?;
    Trajectory::new(t, dof, v).or_raise(obj.py())
}

pub(crate) fn to_array2<'py>(
    py: Python<'py>,
    rows: usize,
    cols: usize,
    row_major: Vec<f64>,
) -> Bound<'py, PyArray2<f64>> {
    PyArray1::from_vec(py, row_major)
        .reshape([rows, cols])
        .expect("length matches shape")
}

pub(crate) fn matrix_to_array2<'py>(py: Python<'py>, m: &DMatrix<f64>) -> Bound<'py, PyArray2<f64>> {
    let mut v = Vec::with_capacity(m.len());
    for i in 0..m.nrows() {
        v.extend(m.row(i).iter());
    }
    to_array2(py, m.nrows(), m.ncols(), v)
}

/// beta-hat's options from the keywords `lam` and `k` (the rest default).
pub(crate) fn confidence_options(lam: f64, k: Option<f64>) -> ConfidenceOptions {
    ConfidenceOptions {
        lambda: lam,
        k,
        ..ConfidenceOptions::default()
    }
}

/// Algorithm 2's options from the keywords `lam`, `k` and `feature_tolerance`.
pub(crate) fn diagnosis_options(lam: f64, k: Option<f64>, feature_tolerance: f64) -> DiagnosisOptions {
    DiagnosisOptions {
        confidence: confidence_options(lam, k),
        feature_tolerance,
        ..DiagnosisOptions::default()
    }
}
