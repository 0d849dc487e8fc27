//! Bindings of crate::batch: many u* solves, detections or diagnoses in one
//! call, on a rayon pool, with the GIL released for the whole batch.
//!
//! Items are stacked along a leading axis N. When an item fails, the call
//! raises that item's error (the same class as the one-by-one function would
//! raise) with "batch item <i>: " in front, for the first failing item in
//! order; no partial results are returned.

use super::convert::{array, confidence_options, diagnosis_options, error_class, interruptible, raise};
use super::core::{PyCorrection, PyDeformation, PyFeatureSet};
use super::diagnosis::PyDiagnosis;
use crate::batch;
use crate::correction::CorrectionOptions;
use crate::error::{Error, Result};
use crate::trajectory::Trajectory;
use nalgebra::Vector3;
use numpy::PyArray1;
use pyo3::prelude::*;

/// The error of item `i`, raised as its own class with the index in front.
fn item_error(py: Python<'_>, i: usize, err: Error) -> PyErr {
    let e = raise(py, err);
    PyErr::from_type(e.get_type(py), format!("batch item {i}: {}", e.value(py)))
}

/// Every item's value, or the error of the first item that failed.
fn all_or_first_error<T>(py: Python<'_>, results: Vec<Result<T>>) -> PyResult<Vec<T>> {
    results
        .into_iter()
        .enumerate()
        .map(|(i, r)| r.map_err(|e| item_error(py, i, e)))
        .collect()
}

fn shape_error(py: Python<'_>, msg: String) -> PyErr {
    error_class(py, "ShapeError", msg)
}

/// (N, T, dof) as N trajectories.
fn trajectories(obj: &Bound<'_, PyAny>, arg: &'static str, dof: usize) -> PyResult<Vec<Trajectory>> {
    let py = obj.py();
    let (values, shape) = array(obj, arg, 3)?;
    let (t, d) = (shape[1], shape[2]);
    if d != dof || t < 2 {
        return Err(shape_error(
            py,
            format!("{arg}: expected shape (N, T, {dof}) with T >= 2, got {shape:?}"),
        ));
    }
    values
        .chunks_exact(t * d)
        .enumerate()
        .map(|(i, xi)| Trajectory::new(t, d, xi.to_vec()).map_err(|e| item_error(py, i, e)))
        .collect()
}

/// (n, cols) as n rows.
fn rows(obj: &Bound<'_, PyAny>, arg: &'static str, n: usize, cols: usize) -> PyResult<Vec<Vec<f64>>> {
    let (values, shape) = array(obj, arg, 2)?;
    if shape != [n, cols] {
        return Err(shape_error(
            obj.py(),
            format!("{arg}: expected shape ({n}, {cols}), got {shape:?}"),
        ));
    }
    Ok((0..n)
        .map(|i| values[i * cols..(i + 1) * cols].to_vec())
        .collect())
}

/// (n,) correction indices: non-negative integers.
fn index_list(obj: &Bound<'_, PyAny>, n: usize) -> PyResult<Vec<usize>> {
    let py = obj.py();
    let (values, shape) = array(obj, "indices", 1)?;
    if shape[0] != n {
        return Err(shape_error(
            py,
            format!("indices: expected shape ({n},), got ({},)", shape[0]),
        ));
    }
    values
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            if v >= 0.0 && v.fract() == 0.0 && v < 1e15 {
                Ok(v as usize)
            } else {
                Err(raise(
                    py,
                    Error::Value {
                        arg: "indices",
                        problem: format!("item {i} is {v}, not a non-negative integer"),
                    },
                ))
            }
        })
        .collect()
}

/// u* = argmin ||u||^2 s.t. Phi_S(xi_bases[i] + deform(u, indices[i])) =
/// targets[i] for every i, S the named `features` (all when None), on
/// `threads` workers (None: all cores) with the GIL released. Returns one
/// Correction per item, equal to `optimal_correction` of that item.
#[pyfunction]
#[pyo3(signature = (feature_set, xi_bases, targets, deformation, indices, features=None, *,
                    threads=None, max_iterations=50, tolerance=1e-10))]
#[allow(clippy::too_many_arguments)]
fn batch_optimal_correction(
    py: Python<'_>,
    feature_set: &PyFeatureSet,
    xi_bases: &Bound<'_, PyAny>,
    targets: &Bound<'_, PyAny>,
    deformation: &PyDeformation,
    indices: &Bound<'_, PyAny>,
    features: Option<Vec<String>>,
    threads: Option<usize>,
    max_iterations: usize,
    tolerance: f64,
) -> PyResult<Vec<PyCorrection>> {
    let fs = &feature_set.get();
    let xis = trajectories(xi_bases, "xi_bases", fs.robot().dof())?;
    let n = xis.len();
    let subset = feature_set.subset(py, features)?;
    let targets = rows(targets, "targets", n, subset.len())?;
    let index = index_list(indices, n)?;
    let problems: Vec<batch::CorrectionItem> = xis
        .into_iter()
        .zip(targets)
        .zip(index)
        .map(|((xi, target), index)| (xi, target, index))
        .collect();
    let opts = CorrectionOptions {
        max_iterations,
        tolerance,
        ..CorrectionOptions::default()
    };
    let results = interruptible(py, || {
        batch::optimal_corrections(fs, &problems, &deformation.inner, &subset, &opts, threads)
    })?;
    Ok(all_or_first_error(py, results)?
        .into_iter()
        .map(|inner| PyCorrection { inner })
        .collect())
}

/// (betas (N,), u_star_norms (N,), statuses) of `batch_detect`.
type Detections<'py> = (
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Vec<&'static str>,
);

/// Algorithm 1's detection of every push u_h[i] at indices[i] of xi_r[i], as
/// `Learner.detect` does it: u* by `explain_push` (features changed by more
/// than `feature_tolerance`), and beta-hat (effort weight `lam`, numerator
/// `k`, default dof). Returns (betas (N,), u_star_norms (N,), statuses): beta
/// is 0.0 for an item whose u* did not converge (its status says why).
#[pyfunction]
#[pyo3(signature = (feature_set, xi_r, u_h, indices, deformation, *, lam=1.0, k=None,
                    feature_tolerance=1e-3, threads=None))]
#[allow(clippy::too_many_arguments)]
fn batch_detect<'py>(
    py: Python<'py>,
    feature_set: &PyFeatureSet,
    xi_r: &Bound<'py, PyAny>,
    u_h: &Bound<'py, PyAny>,
    indices: &Bound<'py, PyAny>,
    deformation: &PyDeformation,
    lam: f64,
    k: Option<f64>,
    feature_tolerance: f64,
    threads: Option<usize>,
) -> PyResult<Detections<'py>> {
    let fs = &feature_set.get();
    let dof = fs.robot().dof();
    let xis = trajectories(xi_r, "xi_r", dof)?;
    let n = xis.len();
    let pushes = rows(u_h, "u_h", n, dof)?;
    let index = index_list(indices, n)?;
    let items: Vec<batch::DetectionItem> = xis
        .into_iter()
        .zip(pushes)
        .zip(index)
        .map(|((xi, u), index)| (xi, u, index))
        .collect();
    let conf = confidence_options(lam, k);
    let corr = CorrectionOptions::default();
    let results = interruptible(py, || {
        batch::detections(
            fs,
            &items,
            &deformation.inner,
            &conf,
            &corr,
            feature_tolerance,
            threads,
        )
    })?;
    let detections = all_or_first_error(py, results)?;
    let betas = detections
        .iter()
        .map(|(_, c)| c.map_or(0.0, |c| c.beta))
        .collect();
    let norms = detections.iter().map(|(u, _)| u.norm()).collect();
    let statuses = detections.iter().map(|(u, _)| u.status.as_str()).collect();
    Ok((
        PyArray1::from_vec(py, betas),
        PyArray1::from_vec(py, norms),
        statuses,
    ))
}

/// Algorithm 2's diagnosis of every push u_h[i] at indices[i] of xi_r[i] for
/// the object shift deltas[i] (training minus now), as `diagnose` does it, on
/// `threads` workers (None: all cores) with the GIL released.
#[pyfunction]
#[pyo3(signature = (feature_set, xi_r, u_h, indices, deltas, deformation, *, lam=1.0, k=None,
                    threads=None, feature_tolerance=1e-3))]
#[allow(clippy::too_many_arguments)]
fn batch_diagnose(
    py: Python<'_>,
    feature_set: &PyFeatureSet,
    xi_r: &Bound<'_, PyAny>,
    u_h: &Bound<'_, PyAny>,
    indices: &Bound<'_, PyAny>,
    deltas: &Bound<'_, PyAny>,
    deformation: &PyDeformation,
    lam: f64,
    k: Option<f64>,
    threads: Option<usize>,
    feature_tolerance: f64,
) -> PyResult<Vec<PyDiagnosis>> {
    let fs = &feature_set.get();
    let dof = fs.robot().dof();
    let xis = trajectories(xi_r, "xi_r", dof)?;
    let n = xis.len();
    let pushes = rows(u_h, "u_h", n, dof)?;
    let index = index_list(indices, n)?;
    let deltas = rows(deltas, "deltas", n, 3)?;
    let items: Vec<batch::DiagnosisItem> = xis
        .into_iter()
        .zip(pushes)
        .zip(index)
        .zip(deltas)
        .map(|(((xi, u), index), d)| (xi, u, index, Vector3::new(d[0], d[1], d[2])))
        .collect();
    let opts = diagnosis_options(lam, k, feature_tolerance);
    let results = interruptible(py, || {
        batch::diagnoses(fs, &items, &deformation.inner, &opts, threads)
    })?;
    Ok(all_or_first_error(py, results)?
        .into_iter()
        .map(|inner| PyDiagnosis { inner })
        .collect())
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(batch_optimal_correction, m)?)?;
    m.add_function(wrap_pyfunction!(batch_detect, m)?)?;
    m.add_function(wrap_pyfunction!(batch_diagnose, m)?)?;
    Ok(())
}
