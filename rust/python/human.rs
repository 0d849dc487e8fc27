//! Bindings of the simulated human's optimal correction (crate::human).

use super::convert::{
    array, checked, error_class, matrix_to_array2, native, trajectory, vector, LONG_ITERATIONS,
};
use super::core::{PyDeformation, PyFeatureSet};
use crate::human::{self, HumanOptions};
use nalgebra::DMatrix;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;

/// The human's own optimal push. Only `status == "converged"` is a
/// minimiser; `check()` raises ConvergenceError otherwise.
#[pyclass(module = "corrigible", name = "HumanCorrection", frozen)]
pub struct PyHumanCorrection {
    inner: human::HumanCorrection,
}

#[pymethods]
impl PyHumanCorrection {
    /// The joint torque u = B z (dof,).
    #[getter]
    fn u<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.u)
    }
    /// Coordinates in the basis (k,); equal to u without a basis.
    #[getter]
    fn z<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.z)
    }
    /// theta^T Phi(xi + deform(u)) + effort ||u||^2 at the returned z.
    #[getter]
    fn cost(&self) -> f64 {
        self.inner.cost
    }
    /// (k, k) Hessian of the cost in z at the returned z.
    #[getter]
    fn hessian<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix_to_array2(py, &self.inner.hessian)
    }
    /// "converged", "max_iterations" or "failed".
    #[getter]
    fn status(&self) -> &'static str {
        self.inner.status.as_str()
    }
    #[getter]
    fn converged(&self) -> bool {
        self.inner.converged()
    }
    #[getter]
    fn iterations(&self) -> usize {
        self.inner.iterations
    }
    /// Norm of the gradient of the cost in z at the returned z.
    #[getter]
    fn gradient_norm(&self) -> f64 {
        self.inner.gradient_norm
    }
    /// Return self if converged, else raise ConvergenceError with the status.
    fn check(slf: PyRef<'_, Self>) -> PyResult<Py<Self>> {
        let (ok, status, it) = (
            slf.inner.converged(),
            slf.inner.status.as_str(),
            slf.inner.iterations,
        );
        let detail = format!("gradient norm {:.3e}", slf.inner.gradient_norm);
        checked(slf, ok, "human correction", status, it, detail)
    }
    fn __repr__(&self) -> String {
        format!(
            "HumanCorrection(status='{}', norm={:.6}, cost={:.6}, gradient_norm={:.3e}, iterations={})",
            self.inner.status.as_str(),
            self.inner.norm(),
            self.inner.cost,
            self.inner.gradient_norm,
            self.inner.iterations
        )
    }
}

/// u_H = argmin_u theta^T Phi(xi + deform(u, index)) + effort ||u||^2 with
/// u = basis @ z when a (dof, k) `basis` is given (e.g. J_v(q)^T for a
/// Cartesian force push), by Newton's method on z.
#[pyfunction]
#[pyo3(signature = (feature_set, theta, xi, deformation, index, *,
                    effort=1.0, basis=None, max_iterations=100, tolerance=1e-9))]
#[allow(clippy::too_many_arguments)]
fn human_correction(
    py: Python<'_>,
    feature_set: &PyFeatureSet,
    theta: &Bound<'_, PyAny>,
    xi: &Bound<'_, PyAny>,
    deformation: &PyDeformation,
    index: usize,
    effort: f64,
    basis: Option<&Bound<'_, PyAny>>,
    max_iterations: usize,
    tolerance: f64,
) -> PyResult<PyHumanCorrection> {
    let fs = &feature_set.get();
    let dof = fs.robot().dof();
    let theta = vector(theta, "theta", Some(fs.len()))?;
    let xi = trajectory(xi, "xi", dof)?;
    let basis = match basis {
        None => None,
        Some(b) => {
            let (v, shape) = array(b, "basis", 2)?;
            if shape[0] != dof || shape[1] == 0 {
                return Err(error_class(
                    py,
                    "ShapeError",
                    format!("basis: expected shape ({dof}, k) with k >= 1, got {shape:?}"),
                ));
            }
            Some(DMatrix::from_row_slice(shape[0], shape[1], &v))
        }
    };
    let opts = HumanOptions {
        effort,
        max_iterations,
        tolerance,
    };
    let long = max_iterations > LONG_ITERATIONS;
    let inner = native(py, long, || {
        human::human_correction(fs, &theta, &xi, &deformation.inner, index, basis.as_ref(), &opts)
    })?;
    Ok(PyHumanCorrection { inner })
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyHumanCorrection>()?;
    m.add_function(wrap_pyfunction!(human_correction, m)?)?;
    Ok(())
}
