//! Bindings of stage 4: u* (`optimal_correction`, `Correction`) and
//! `explain_push`.

use super::*;
use crate::correction::{self, CorrectionOptions};
use crate::python::convert::{checked, native, trajectory, vector, OrRaise, LONG_ITERATIONS};
use numpy::PyArray1;
use pyo3::prelude::*;

/// The result of an optimal-correction solve. Only `status == "converged"`
/// is an answer; `check()` raises ConvergenceError otherwise.
#[pyclass(module = "corrigible", name = "Correction", frozen)]
pub struct PyCorrection {
    pub(crate) inner: correction::Correction,
}

#[pymethods]
impl PyCorrection {
    #[getter]
    fn u<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.u)
    }
    /// "converged", "infeasible", "max_iterations" or "degenerate".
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
    /// max |Phi_S(xi_base + deform(u)) - target| at the returned u.
    #[getter]
    fn residual(&self) -> f64 {
        self.inner.residual
    }
    /// ||u||.
    #[getter]
    fn norm(&self) -> f64 {
        self.inner.norm()
    }
    /// Return self if converged, else raise ConvergenceError with the status.
    fn check(slf: PyRef<'_, Self>) -> PyResult<Py<Self>> {
        let (ok, status, it) = (
            slf.inner.converged(),
            slf.inner.status.as_str(),
            slf.inner.iterations,
        );
        let detail = format!("residual {:.3e}", slf.inner.residual);
        checked(slf, ok, "optimal correction", status, it, detail)
    }
    fn __repr__(&self) -> String {
        format!(
            "Correction(status='{}', norm={:.6}, residual={:.3e}, iterations={})",
            self.inner.status.as_str(),
            self.inner.norm(),
            self.inner.residual,
            self.inner.iterations
        )
    }
}

/// u* = argmin ||u||^2 s.t. Phi_S(xi_base + deform(u, index)) = target, S the
/// named `features` (all when None). `target` has one value per feature of S.
/// `initial` starts the solve elsewhere than u = 0 (e.g. at the human's push);
/// the answer is then never longer than `initial` when `initial` meets the
/// targets. From an `initial` that misses them, Newton's method on the KKT
/// conditions runs first (at most 12 steps) and the trust region, with its
/// whole `max_iterations`, if Newton does not settle; `iterations` counts
/// the steps of both.
#[pyfunction]
#[pyo3(signature = (feature_set, xi_base, target, deformation, index, features=None, *,
                    max_iterations=50, tolerance=1e-10, gradient_tolerance=1e-12,
                    u_norm_max=None, joint_limits=false, initial=None))]
#[allow(clippy::too_many_arguments)]
pub(super) fn optimal_correction(
    py: Python<'_>,
    feature_set: &PyFeatureSet,
    xi_base: &Bound<'_, PyAny>,
    target: &Bound<'_, PyAny>,
    deformation: &PyDeformation,
    index: usize,
    features: Option<Vec<String>>,
    max_iterations: usize,
    tolerance: f64,
    gradient_tolerance: f64,
    u_norm_max: Option<f64>,
    joint_limits: bool,
    initial: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyCorrection> {
    let fs = &feature_set.get();
    let xi = trajectory(xi_base, "xi_base", fs.robot().dof())?;
    let subset = feature_set.subset(py, features)?;
    let target = vector(target, "target", Some(subset.len()))?;
    let opts = CorrectionOptions {
        max_iterations,
        tolerance,
        gradient_tolerance,
        u_norm_max,
        joint_limits,
    };
    let initial = match initial {
        Some(u0) => Some(vector(u0, "initial", Some(fs.robot().dof()))?),
        None => None,
    };
    let inner = native(py, max_iterations > LONG_ITERATIONS, || {
        correction::optimal_correction_from(
            fs,
            &xi,
            &target,
            &deformation.inner,
            index,
            &subset,
            &opts,
            initial.as_deref(),
        )
    })?;
    Ok(PyCorrection { inner })
}

/// (u*, the features it was solved for, Phi(xi_r), Phi(xi_h)).
type Explanation<'py> = (
    PyCorrection,
    Vec<String>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
);

/// u_H* for the push `u_h` at waypoint `index` of `xi_r`, as Algorithm 1
/// detects it: the features the push changed by more than
/// `feature_tolerance` are the constraints, solved from u_h (which meets
/// them, so u* is never longer than the push). Returns (the Correction, the
/// names of the features it was solved for, all of them with u* = 0 when the
/// push changed none; Phi(xi_r) and Phi(xi_h) over all features).
#[pyfunction]
#[pyo3(signature = (feature_set, xi_r, u_h, deformation, index, *, feature_tolerance=1e-3))]
pub(super) fn explain_push<'py>(
    py: Python<'py>,
    feature_set: &PyFeatureSet,
    xi_r: &Bound<'_, PyAny>,
    u_h: &Bound<'_, PyAny>,
    deformation: &PyDeformation,
    index: usize,
    feature_tolerance: f64,
) -> PyResult<Explanation<'py>> {
    let fs = &feature_set.get();
    let dof = fs.robot().dof();
    let xi = trajectory(xi_r, "xi_r", dof)?;
    let u = vector(u_h, "u_h", Some(dof))?;
    let opts = CorrectionOptions::default();
    let e = py
        .detach(|| correction::explain_push(fs, &xi, &u, &deformation.inner, index, feature_tolerance, &opts))
        .or_raise(py)?;
    let names = fs.names();
    Ok((
        PyCorrection { inner: e.u_star },
        e.subset.into_iter().map(|k| names[k].clone()).collect(),
        PyArray1::from_vec(py, e.phi_r),
        PyArray1::from_vec(py, e.phi_h),
    ))
}
