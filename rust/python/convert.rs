//! Conversions between numpy/Python values and crate types, and the mapping
//! of crate errors to `corrigible.errors` exceptions. Shared by every binding.

use crate::error::Error;
use crate::trajectory::Trajectory;
use nalgebra::DMatrix;
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;

/// Raise the `corrigible.errors` class that matches a crate error.
pub(crate) fn raise(py: Python<'_>, err: Error) -> PyErr {
    let class = match &err {
        Error::Urdf(_) => "UrdfError",
        Error::UnknownName { .. } => "UnknownNameError",
        Error::Shape { .. } => "ShapeError",
        Error::NonFinite { .. } => "NonFiniteError",
        Error::Value { .. } => "ParameterError",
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

pub(crate) trait OrRaise<T> {
    fn or_raise(self, py: Python<'_>) -> PyResult<T>;
}

impl<T> OrRaise<T> for crate::error::Result<T> {
    fn or_raise(self, py: Python<'_>) -> PyResult<T> {
        self.map_err(|e| raise(py, e))
    }
}

/// Any array-like of numbers as a float64 array with `ndim` dimensions
/// (row-major values and shape).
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
            let converted = np
                .call_method1("asarray", (obj, "float64"))
                .map_err(|e| PyTypeError::new_err(format!("{arg}: not an array of numbers ({e})")))?;
            converted.extract()?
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
    let values: Vec<f64> = arr.as_array().iter().copied().collect();
    if values.iter().any(|v| !v.is_finite()) {
        return Err(raise(py, Error::NonFinite { arg }));
    }
    Ok((values, shape))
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

pub(crate) fn trajectory(obj: &Bound<'_, PyAny>, arg: &'static str, dof: usize) -> PyResult<Trajectory> {
    let (v, shape) = array(obj, arg, 2)?;
    if shape[1] != dof {
        return Err(error_class(
            obj.py(),
            "ShapeError",
            format!("{arg}: expected shape (T, {dof}), got {shape:?}"),
        ));
    }
    Trajectory::new(shape[0], shape[1], v).or_raise(obj.py())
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
