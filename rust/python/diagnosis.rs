//! Bindings of Algorithm 2's diagnosis (crate::diagnosis): shifting a
//! trajectory by an object's displacement, the per-feature beta_Delta, and
//! realignment of proximity features.

use super::convert::{diagnosis_options, native, to_array2, trajectory, vector, OrRaise, LONG_TRAJECTORY};
use super::core::{PyCorrection, PyDeformation, PyFeatureSet, PyRobot};
use crate::confidence::ConfidenceKind;
use crate::diagnosis;
use crate::kinematics::IkOptions;
use crate::trajectory::Trajectory;
use nalgebra::Vector3;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

fn delta_of(obj: &Bound<'_, PyAny>) -> PyResult<Vector3<f64>> {
    let d = vector(obj, "delta", Some(3))?;
    Ok(Vector3::new(d[0], d[1], d[2]))
}

fn array_of<'py>(py: Python<'py>, xi: &Trajectory) -> Bound<'py, PyArray2<f64>> {
    to_array2(py, xi.n_waypoints(), xi.dof(), xi.as_slice().to_vec())
}

/// "finite", "capped", "excess", or "unsolved (<status>)" when u* did not converge.
fn kind_name(f: &diagnosis::FeatureDiagnosis) -> String {
    match f.beta_kind {
        Some(ConfidenceKind::Finite) => "finite".into(),
        Some(ConfidenceKind::Capped) => "capped".into(),
        Some(ConfidenceKind::Excess) => "excess".into(),
        None => format!("unsolved ({})", f.u_star.status.as_str()),
    }
}

/// xi + Delta: every waypoint moved so that its end-effector position moves by
/// `delta` (3,) with its orientation kept, by IK within the joint limits.
/// Returns (xi_shifted (T, dof), unreachable): the waypoints IK could not
/// reach hold a best-effort configuration and are listed.
#[pyfunction]
fn shift_trajectory<'py>(
    py: Python<'py>,
    robot: &PyRobot,
    xi: &Bound<'py, PyAny>,
    delta: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Vec<usize>)> {
    let xi = trajectory(xi, "xi", robot.inner.dof())?;
    let delta = delta_of(delta)?;
    let long = xi.n_waypoints() > LONG_TRAJECTORY;
    let s = native(py, long, || {
        diagnosis::shift_trajectory(&robot.inner, &xi, &delta, &IkOptions::default())
    })?;
    Ok((array_of(py, &s.xi), s.unreachable))
}

/// The diagnosis of one feature: its values where the trajectories are and
/// shifted by Delta, the shifted optimal correction u*_Delta and beta_Delta.
#[pyclass(module = "corrigible", name = "FeatureDiagnosis", frozen)]
pub struct PyFeatureDiagnosis {
    inner: diagnosis::FeatureDiagnosis,
}

#[pymethods]
impl PyFeatureDiagnosis {
    #[getter]
    fn name(&self) -> String {
        self.inner.name.clone()
    }
    /// Phi_i(xi_R).
    #[getter]
    fn phi_r(&self) -> f64 {
        self.inner.phi_r
    }
    /// Phi_i(xi_H).
    #[getter]
    fn phi_h(&self) -> f64 {
        self.inner.phi_h
    }
    /// Phi_i(xi_R + Delta).
    #[getter]
    fn phi_r_shifted(&self) -> f64 {
        self.inner.phi_r_shifted
    }
    /// Phi_i(xi_H + Delta).
    #[getter]
    fn phi_h_shifted(&self) -> f64 {
        self.inner.phi_h_shifted
    }
    /// u*_Delta of eq. (13) with its status (u = 0 for a feature that changed
    /// by at most `feature_tolerance`).
    #[getter]
    fn u_star(&self) -> PyCorrection {
        PyCorrection {
            inner: self.inner.u_star.clone(),
        }
    }
    /// beta_Delta of eq. (12); 0.0 when u* did not converge.
    #[getter]
    fn beta(&self) -> f64 {
        self.inner.beta
    }
    /// "finite", "capped", "excess", or "unsolved (<status>)" when u* did not converge.
    #[getter]
    fn beta_kind(&self) -> String {
        kind_name(&self.inner)
    }
    fn __repr__(&self) -> String {
        format!(
            "FeatureDiagnosis('{}', beta={:.4}, beta_kind='{}', phi_r_shifted={:.4}, \
             phi_h_shifted={:.4}, u_star_norm={:.4})",
            self.inner.name,
            self.inner.beta,
            kind_name(&self.inner),
            self.inner.phi_r_shifted,
            self.inner.phi_h_shifted,
            self.inner.u_star.norm()
        )
    }
}

/// The result of `diagnose`: one FeatureDiagnosis per feature, the shifted
/// trajectories and the waypoints IK could not reach. When `reachable` is
/// False, the shifted values (and betas) come from best-effort waypoints.
#[pyclass(module = "corrigible", name = "Diagnosis", frozen)]
pub struct PyDiagnosis {
    pub(crate) inner: diagnosis::Diagnosis,
}

#[pymethods]
impl PyDiagnosis {
    /// Delta (3,), training minus current object position.
    #[getter]
    fn delta<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, self.inner.delta.as_slice())
    }
    /// One FeatureDiagnosis per feature, in the feature set's order.
    #[getter]
    fn features(&self) -> Vec<PyFeatureDiagnosis> {
        self.inner
            .features
            .iter()
            .map(|f| PyFeatureDiagnosis { inner: f.clone() })
            .collect()
    }
    /// {name: beta_Delta}.
    #[getter]
    fn betas<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for f in &self.inner.features {
            d.set_item(&f.name, f.beta)?;
        }
        Ok(d)
    }
    /// Waypoints of xi_R + Delta that IK could not reach.
    #[getter]
    fn unreachable_r(&self) -> Vec<usize> {
        self.inner.unreachable_r.clone()
    }
    /// Waypoints of xi_H + Delta that IK could not reach.
    #[getter]
    fn unreachable_h(&self) -> Vec<usize> {
        self.inner.unreachable_h.clone()
    }
    /// True when both shifts reached every waypoint.
    #[getter]
    fn reachable(&self) -> bool {
        self.inner.reachable()
    }
    /// Largest end-effector position error of either shift, in metres.
    #[getter]
    fn max_position_error(&self) -> f64 {
        self.inner.max_position_error
    }
    /// xi_R + Delta (T, dof) as used.
    #[getter]
    fn xi_r_shifted<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        array_of(py, &self.inner.xi_r_shifted)
    }
    /// xi_H + Delta (T, dof) as used.
    #[getter]
    fn xi_h_shifted<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        array_of(py, &self.inner.xi_h_shifted)
    }
    fn __repr__(&self) -> String {
        let betas: Vec<String> = self
            .inner
            .features
            .iter()
            .map(|f| format!("'{}': {:.4}", f.name, f.beta))
            .collect();
        format!(
            "Diagnosis(delta=[{:.4}, {:.4}, {:.4}], betas={{{}}}, reachable={})",
            self.inner.delta.x,
            self.inner.delta.y,
            self.inner.delta.z,
            betas.join(", "),
            if self.inner.reachable() { "True" } else { "False" }
        )
    }
}

/// Algorithm 2's diagnosis of push `u_h` at waypoint `index` of `xi_r` for an
/// object shift `delta` (training minus now): per feature, u*_Delta (eq. 13) on
/// xi_R + Delta with target Phi_i(xi_H + Delta), and beta_Delta (eq. 12) with
/// effort weight `lam` and numerator `k` (default len(u_h)).
#[pyfunction]
#[pyo3(signature = (feature_set, xi_r, u_h, deformation, index, delta, *, lam=1.0, k=None,
                    feature_tolerance=1e-3))]
#[allow(clippy::too_many_arguments)]
fn diagnose(
    py: Python<'_>,
    feature_set: &PyFeatureSet,
    xi_r: &Bound<'_, PyAny>,
    u_h: &Bound<'_, PyAny>,
    deformation: &PyDeformation,
    index: usize,
    delta: &Bound<'_, PyAny>,
    lam: f64,
    k: Option<f64>,
    feature_tolerance: f64,
) -> PyResult<PyDiagnosis> {
    let fs = &feature_set.get();
    let dof = fs.robot().dof();
    let xi = trajectory(xi_r, "xi_r", dof)?;
    let u_h = vector(u_h, "u_h", Some(dof))?;
    let delta = delta_of(delta)?;
    let opts = diagnosis_options(lam, k, feature_tolerance);
    let long = xi.n_waypoints() > LONG_TRAJECTORY;
    let inner = native(py, long, || {
        diagnosis::diagnose(fs, &xi, &u_h, &deformation.inner, index, &delta, &opts)
    })?;
    Ok(PyDiagnosis { inner })
}

/// A new FeatureSet in which each named feature is realigned to `object`'s
/// `new_position` (eq. 14): wrapped as the old feature evaluated with the end
/// effector displaced by Delta = o_train - new_position. Everything else,
/// objects included, is unchanged.
#[pyfunction]
fn realign(
    py: Python<'_>,
    feature_set: &PyFeatureSet,
    features: Vec<String>,
    object: &str,
    new_position: &Bound<'_, PyAny>,
) -> PyResult<PyFeatureSet> {
    let fs = &feature_set.get();
    let subset = features
        .iter()
        .map(|n| fs.index_of(n).or_raise(py))
        .collect::<PyResult<Vec<usize>>>()?;
    let p = vector(new_position, "new_position", Some(3))?;
    let inner = diagnosis::realign(fs, &subset, object, [p[0], p[1], p[2]]).or_raise(py)?;
    Ok(PyFeatureSet::wrap(inner))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyFeatureDiagnosis>()?;
    m.add_class::<PyDiagnosis>()?;
    m.add_function(wrap_pyfunction!(shift_trajectory, m)?)?;
    m.add_function(wrap_pyfunction!(diagnose, m)?)?;
    m.add_function(wrap_pyfunction!(realign, m)?)?;
    Ok(())
}
