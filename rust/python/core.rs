//! Bindings of the core: Robot, Deformation, features, u*, confidence, updates.

use super::convert::{
    array, checked, error_class, matrix_to_array2, native, raise, to_array2, trajectory, vector, OrRaise,
    LONG_ITERATIONS,
};
use crate::confidence::{self, ConfidenceKind, ConfidenceOptions};
use crate::correction::{self, CorrectionOptions};
use crate::deformation;
use crate::error::{Error, Num};
use crate::features::{self, FeatureKind};
use crate::kinematics::{self, IkOptions};
use crate::mlp::Mlp;
use crate::trajectory::Trajectory;
use crate::update::{self, ChiSquare, RelevanceModel, UpdateOptions};
use nalgebra::{DMatrix, DVector, Rotation3, Vector3};
use numpy::{PyArray1, PyArray2};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::sync::{Arc, Mutex};

// ---------------------------------------------------------------- Robot

type Pose<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray2<f64>>);

/// A serial arm loaded from a URDF: kinematics, Jacobian, inverse kinematics.
#[pyclass(module = "corrigible", name = "Robot", frozen)]
pub struct PyRobot {
    pub inner: kinematics::Robot,
}

#[pymethods]
impl PyRobot {
    /// Load the chain from the URDF root to `ee_link`. A relative path that does
    /// not exist is looked up in pybullet_data.
    #[staticmethod]
    fn from_urdf(py: Python<'_>, path: &Bound<'_, PyAny>, ee_link: &str) -> PyResult<Self> {
        let resolved: String = py
            .import("corrigible._paths")?
            .call_method1("resolve_urdf", (path,))?
            .extract()?;
        let inner =
            kinematics::Robot::from_urdf_file(std::path::Path::new(&resolved), ee_link).or_raise(py)?;
        Ok(Self { inner })
    }

    /// Parse a URDF given as a string.
    #[staticmethod]
    fn from_urdf_string(py: Python<'_>, xml: &str, ee_link: &str) -> PyResult<Self> {
        Ok(Self {
            inner: kinematics::Robot::from_urdf_str(xml, ee_link).or_raise(py)?,
        })
    }

    /// Number of movable joints in the chain.
    #[getter]
    fn dof(&self) -> usize {
        self.inner.dof()
    }

    #[getter]
    fn joint_names(&self) -> Vec<String> {
        self.inner.joint_names().to_vec()
    }

    #[getter]
    fn link_names(&self) -> Vec<String> {
        self.inner.link_names().to_vec()
    }

    /// (dof, 2) array of [lower, upper]; +-inf for continuous joints.
    fn joint_limits<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let v: Vec<f64> = self
            .inner
            .joint_limits()
            .iter()
            .flat_map(|(a, b)| [*a, *b])
            .collect();
        to_array2(py, self.inner.dof(), 2, v)
    }

    /// End-effector position (3,).
    fn fk<'py>(&self, py: Python<'py>, q: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let q = vector(q, "q", Some(self.inner.dof()))?;
        let pose = self.inner.ee_pose(&q).or_raise(py)?;
        Ok(PyArray1::from_slice(py, pose.translation.vector.as_slice()))
    }

    /// End-effector (position (3,), rotation (3, 3)).
    fn ee_pose<'py>(&self, py: Python<'py>, q: &Bound<'py, PyAny>) -> PyResult<Pose<'py>> {
        let q = vector(q, "q", Some(self.inner.dof()))?;
        let pose = self.inner.ee_pose(&q).or_raise(py)?;
        let rot = pose.rotation.to_rotation_matrix().into_inner();
        Ok((
            PyArray1::from_slice(py, pose.translation.vector.as_slice()),
            matrix_to_array2(py, &DMatrix::from_iterator(3, 3, rot.iter().copied())),
        ))
    }

    /// World position of every link on the chain (n_links, 3), root first.
    fn link_positions<'py>(
        &self,
        py: Python<'py>,
        q: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = vector(q, "q", Some(self.inner.dof()))?;
        let p = self.inner.link_positions(&q).or_raise(py)?;
        let n = p.len();
        Ok(to_array2(
            py,
            n,
            3,
            p.iter().flat_map(|v| [v.x, v.y, v.z]).collect(),
        ))
    }

    /// Geometric Jacobian (6, dof) of the end-effector origin: linear rows, then angular.
    fn jacobian<'py>(&self, py: Python<'py>, q: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = vector(q, "q", Some(self.inner.dof()))?;
        let j = self.inner.jacobian(&q).or_raise(py)?;
        let mut v = Vec::with_capacity(6 * j.ncols());
        for i in 0..6 {
            v.extend(j.row(i).iter());
        }
        Ok(to_array2(py, 6, j.ncols(), v))
    }

    /// Joint configuration reaching `position` (and `orientation`, a 3x3
    /// rotation, if given) from `seed`, within joint limits. Raises
    /// UnreachableError when it cannot.
    #[pyo3(signature = (position, seed, orientation=None, max_iterations=None, tolerance=None))]
    fn ik<'py>(
        &self,
        py: Python<'py>,
        position: &Bound<'py, PyAny>,
        seed: &Bound<'py, PyAny>,
        orientation: Option<&Bound<'py, PyAny>>,
        max_iterations: Option<usize>,
        tolerance: Option<f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let p = vector(position, "position", Some(3))?;
        let seed = vector(seed, "seed", Some(self.inner.dof()))?;
        let rot = match orientation {
            None => None,
            Some(o) => {
                let (v, shape) = array(o, "orientation", 2)?;
                if shape != [3, 3] {
                    return Err(error_class(
                        py,
                        "ShapeError",
                        format!("orientation: expected shape (3, 3), got {shape:?}"),
                    ));
                }
                // Robot::ik refuses a matrix that is not a rotation.
                Some(Rotation3::from_matrix_unchecked(
                    nalgebra::Matrix3::from_row_slice(&v),
                ))
            }
        };
        let mut opts = IkOptions::default();
        if let Some(n) = max_iterations {
            opts.max_iterations = n;
        }
        if let Some(t) = tolerance {
            opts.position_tolerance = t;
        }
        let target = Vector3::new(p[0], p[1], p[2]);
        let long = opts.max_iterations > LONG_ITERATIONS;
        let sol = native(py, long, || self.inner.ik(&target, rot.as_ref(), &seed, &opts))?;
        Ok(PyArray1::from_vec(py, sol.q))
    }

    fn __repr__(&self) -> String {
        format!(
            "Robot(dof={}, ee_link='{}')",
            self.inner.dof(),
            self.inner.link_names().last().map(String::as_str).unwrap_or("")
        )
    }
}

// ---------------------------------------------------------------- Deformation

/// xi_H = xi_R + mu A^-1 U_H. `window=None` uses the whole-trajectory form
/// (A is T x T); an integer uses that many waypoints after the correction.
#[pyclass(module = "corrigible", name = "Deformation", frozen)]
pub struct PyDeformation {
    pub inner: deformation::Deformation,
}

#[pymethods]
impl PyDeformation {
    #[new]
    #[pyo3(signature = (n_waypoints, mu, window=None))]
    fn new(py: Python<'_>, n_waypoints: usize, mu: f64, window: Option<usize>) -> PyResult<Self> {
        let inner = match window {
            Some(w) => deformation::Deformation::windowed(n_waypoints, mu, w),
            None => deformation::Deformation::whole(n_waypoints, mu),
        }
        .or_raise(py)?;
        Ok(Self { inner })
    }

    #[getter]
    fn n_waypoints(&self) -> usize {
        self.inner.n_waypoints()
    }
    #[getter]
    fn mu(&self) -> f64 {
        self.inner.mu()
    }
    #[getter]
    fn window(&self) -> Option<usize> {
        self.inner.window()
    }
    /// The largest correction index accepted.
    #[getter]
    fn last_index(&self) -> usize {
        self.inner.last_index()
    }

    /// Per-waypoint weights (T,) of a unit correction at `index` (mu included).
    fn shape<'py>(&self, py: Python<'py>, index: usize) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let s = self.inner.shape(index).or_raise(py)?;
        let mut w = vec![0.0; self.inner.n_waypoints()];
        w[s.range()].copy_from_slice(&s.weights);
        Ok(PyArray1::from_vec(py, w))
    }

    /// The deformed trajectory xi + mu A^-1 U_H for correction `u` at waypoint `index`.
    fn apply<'py>(
        &self,
        py: Python<'py>,
        xi: &Bound<'py, PyAny>,
        u: &Bound<'py, PyAny>,
        index: usize,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let (v, shape) = array(xi, "xi", 2)?;
        let xi = Trajectory::new(shape[0], shape[1], v).or_raise(py)?;
        let u = vector(u, "u", Some(shape[1]))?;
        let out = self.inner.apply(&xi, &u, index).or_raise(py)?;
        Ok(to_array2(py, shape[0], shape[1], out.into_vec()))
    }

    fn __repr__(&self) -> String {
        match self.inner.window() {
            Some(w) => format!(
                "Deformation(n_waypoints={}, mu={}, window={w})",
                self.inner.n_waypoints(),
                self.inner.mu()
            ),
            None => format!(
                "Deformation(n_waypoints={}, mu={}, window=None)",
                self.inner.n_waypoints(),
                self.inner.mu()
            ),
        }
    }
}

// ---------------------------------------------------------------- Features

/// One feature description; build it with the functions of `corrigible.features`.
#[pyclass(module = "corrigible", name = "Feature", frozen)]
#[derive(Clone)]
pub struct PyFeature {
    pub inner: features::Feature,
}

#[pymethods]
impl PyFeature {
    #[staticmethod]
    #[pyo3(signature = (name, object, sigma, planar=false))]
    fn proximity(name: &str, object: &str, sigma: f64, planar: bool) -> Self {
        Self {
            inner: features::Feature::proximity(name, object, sigma, planar),
        }
    }
    #[staticmethod]
    #[pyo3(signature = (name, table_z=0.0, range=1.0))]
    fn height(name: &str, table_z: f64, range: f64) -> Self {
        Self {
            inner: features::Feature::height(name, table_z, range),
        }
    }
    #[staticmethod]
    #[pyo3(signature = (name, axis=(0.0, 0.0, 1.0)))]
    fn upright(name: &str, axis: (f64, f64, f64)) -> Self {
        Self {
            inner: features::Feature::upright(name, [axis.0, axis.1, axis.2]),
        }
    }
    /// exp(-d^2 / 2 sigma^2), d the distance to the segment between two objects.
    #[staticmethod]
    #[pyo3(signature = (name, a, b, sigma))]
    fn between(name: &str, a: &str, b: &str, sigma: f64) -> Self {
        Self {
            inner: features::Feature::between(name, a, b, sigma),
        }
    }
    /// `inner` evaluated with the end effector displaced by `delta` (eq. 14).
    #[staticmethod]
    fn shifted(name: &str, inner: &PyFeature, delta: &Bound<'_, PyAny>) -> PyResult<Self> {
        let d = vector(delta, "delta", Some(3))?;
        Ok(Self {
            inner: features::Feature::shifted(name, inner.inner.clone(), [d[0], d[1], d[2]]),
        })
    }
    #[staticmethod]
    #[pyo3(signature = (name, scale=1.0))]
    fn efficiency(name: &str, scale: f64) -> Self {
        Self {
            inner: features::Feature::efficiency(name, scale),
        }
    }
    /// A network feature from its layers [(W (out, in), b (out,)), ...]; the
    /// last layer has one output. Hidden layers use LeakyReLU.
    #[staticmethod]
    #[pyo3(signature = (name, layers, leaky_slope=0.01, output_range=(0.0, 1.0)))]
    fn learned(
        py: Python<'_>,
        name: &str,
        layers: &Bound<'_, PyList>,
        leaky_slope: f64,
        output_range: (f64, f64),
    ) -> PyResult<Self> {
        let mut weights = Vec::new();
        for item in layers.iter() {
            let (w, b): (Bound<'_, PyAny>, Bound<'_, PyAny>) = item.extract()?;
            let (wv, ws) = array(&w, "layers", 2)?;
            let bv = vector(&b, "layers", None)?;
            weights.push((DMatrix::from_row_slice(ws[0], ws[1], &wv), DVector::from_vec(bv)));
        }
        let mut mlp = Mlp::new(weights, leaky_slope).or_raise(py)?;
        mlp.set_normalization(output_range.0, output_range.1)
            .or_raise(py)?;
        Ok(Self {
            inner: features::Feature::learned(name, mlp),
        })
    }

    #[getter]
    fn name(&self) -> String {
        self.inner.name.clone()
    }

    /// Everything that defines the feature, as plain Python values (for
    /// saving; `corrigible.features.from_dict` rebuilds it).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        feature_dict(py, &self.inner)
    }

    /// Names of the objects the feature refers to.
    #[getter]
    fn objects(&self) -> Vec<String> {
        self.inner.object_names().into_iter().map(String::from).collect()
    }

    /// For a realigned feature, the displacement Delta it is evaluated with.
    #[getter]
    fn shift<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        match &self.inner.kind {
            FeatureKind::Shifted { delta, .. } => Some(PyArray1::from_slice(py, delta.as_slice())),
            _ => None,
        }
    }

    #[getter]
    fn kind(&self) -> &'static str {
        match self.inner.kind {
            FeatureKind::Proximity { .. } => "proximity",
            FeatureKind::Height { .. } => "height",
            FeatureKind::Upright { .. } => "upright",
            FeatureKind::Efficiency { .. } => "efficiency",
            FeatureKind::Learned(_) => "learned",
            FeatureKind::Between { .. } => "between",
            FeatureKind::Shifted { .. } => "shifted",
        }
    }

    fn __repr__(&self) -> String {
        format!("Feature('{}', kind='{}')", self.inner.name, self.kind())
    }
}

fn feature_dict<'py>(py: Python<'py>, f: &features::Feature) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("name", &f.name)?;
    match &f.kind {
        FeatureKind::Proximity {
            object,
            sigma,
            planar,
        } => {
            d.set_item("kind", "proximity")?;
            d.set_item("object", object)?;
            d.set_item("sigma", sigma)?;
            d.set_item("planar", planar)?;
        }
        FeatureKind::Between { objects, sigma } => {
            d.set_item("kind", "between")?;
            d.set_item("objects", objects.to_vec())?;
            d.set_item("sigma", sigma)?;
        }
        FeatureKind::Height { table_z, range } => {
            d.set_item("kind", "height")?;
            d.set_item("table_z", table_z)?;
            d.set_item("range", range)?;
        }
        FeatureKind::Upright { axis } => {
            d.set_item("kind", "upright")?;
            d.set_item("axis", axis.as_slice().to_vec())?;
        }
        FeatureKind::Efficiency { scale } => {
            d.set_item("kind", "efficiency")?;
            d.set_item("scale", scale)?;
        }
        FeatureKind::Learned(mlp) => {
            d.set_item("kind", "learned")?;
            let layers = PyList::empty(py);
            for (w, b) in mlp.layers() {
                let rows: Vec<Vec<f64>> = (0..w.nrows())
                    .map(|i| w.row(i).iter().copied().collect())
                    .collect();
                layers.append((rows, b.iter().copied().collect::<Vec<f64>>()))?;
            }
            d.set_item("layers", layers)?;
            d.set_item("leaky_slope", mlp.leaky_slope)?;
            d.set_item("output_range", (mlp.out_lo, mlp.out_hi))?;
        }
        FeatureKind::Shifted { inner, delta } => {
            d.set_item("kind", "shifted")?;
            d.set_item("inner", feature_dict(py, inner)?)?;
            d.set_item("delta", delta.as_slice().to_vec())?;
        }
    }
    Ok(d)
}

/// A robot, its features and the object positions they refer to.
#[pyclass(module = "corrigible", name = "FeatureSet", frozen)]
pub struct PyFeatureSet {
    // Shared and copied on write: every call works on its own snapshot, so a
    // `set_object` from another thread never races a running batch.
    inner: Mutex<Arc<features::FeatureSet>>,
}

fn objects_from_dict(objects: &Bound<'_, PyDict>) -> PyResult<Vec<(String, [f64; 3])>> {
    let mut out = Vec::new();
    for (k, v) in objects.iter() {
        let name: String = k
            .extract()
            .map_err(|_| PyTypeError::new_err("objects: keys must be names (str)"))?;
        let p = vector(&v, "objects", Some(3))?;
        out.push((name, [p[0], p[1], p[2]]));
    }
    Ok(out)
}

#[pymethods]
impl PyFeatureSet {
    #[new]
    #[pyo3(signature = (robot, features, objects=None))]
    fn new(
        py: Python<'_>,
        robot: &PyRobot,
        features: Vec<PyRef<'_, PyFeature>>,
        objects: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let objects = match objects {
            Some(d) => objects_from_dict(d)?,
            None => Vec::new(),
        };
        let feats = features.iter().map(|f| f.inner.clone()).collect();
        Ok(Self::wrap(
            features::FeatureSet::new(robot.inner.clone(), feats, objects).or_raise(py)?,
        ))
    }

    #[getter]
    fn names(&self) -> Vec<String> {
        self.get().names()
    }

    #[getter]
    fn robot(&self) -> PyRobot {
        PyRobot {
            inner: self.get().robot().clone(),
        }
    }

    /// {name: position (3,)} of the objects the features refer to.
    #[getter]
    fn objects<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let fs = self.get();
        for (n, p) in fs.object_names().iter().zip(fs.objects()) {
            d.set_item(n, PyArray1::from_slice(py, p.as_slice()))?;
        }
        Ok(d)
    }

    /// The features, in order.
    #[getter]
    fn features(&self) -> Vec<PyFeature> {
        self.get()
            .features()
            .iter()
            .map(|f| PyFeature { inner: f.clone() })
            .collect()
    }

    /// A new FeatureSet: these features plus `feature`, same robot and objects.
    fn with_feature(&self, py: Python<'_>, feature: &PyFeature) -> PyResult<Self> {
        let fs = self.get();
        let mut feats = fs.features().to_vec();
        feats.push(feature.inner.clone());
        let objects = fs
            .object_names()
            .iter()
            .zip(fs.objects())
            .map(|(n, p)| (n.clone(), [p.x, p.y, p.z]))
            .collect();
        Ok(Self::wrap(
            features::FeatureSet::new(fs.robot().clone(), feats, objects).or_raise(py)?,
        ))
    }

    fn set_object(&self, py: Python<'_>, name: &str, position: &Bound<'_, PyAny>) -> PyResult<()> {
        let p = vector(position, "position", Some(3))?;
        let mut fs = self.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        Arc::make_mut(&mut fs)
            .set_object(name, [p[0], p[1], p[2]])
            .or_raise(py)
    }

    fn __len__(&self) -> usize {
        self.get().len()
    }

    /// Phi(xi) (M,): each feature summed over the waypoints of xi (T, dof).
    fn phi<'py>(&self, py: Python<'py>, xi: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let fs = self.get();
        let xi = trajectory(xi, "xi", fs.robot().dof())?;
        Ok(PyArray1::from_vec(py, fs.phi(&xi).or_raise(py)?))
    }

    /// (T, M) per-waypoint feature values; rows sum to phi(xi). Efficiency
    /// counts the segment that starts at each waypoint.
    fn waypoint_values<'py>(
        &self,
        py: Python<'py>,
        xi: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let fs = self.get();
        let xi = trajectory(xi, "xi", fs.robot().dof())?;
        let v = fs.waypoint_values(&xi).or_raise(py)?;
        Ok(to_array2(py, xi.n_waypoints(), fs.len(), v))
    }

    /// d Phi / d xi (M, T*dof), xi flattened row-major (waypoint after waypoint).
    fn jacobian<'py>(&self, py: Python<'py>, xi: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let fs = self.get();
        let xi = trajectory(xi, "xi", fs.robot().dof())?;
        let (_, j) = fs.phi_and_jacobian(&xi).or_raise(py)?;
        Ok(matrix_to_array2(py, &j))
    }

    fn __repr__(&self) -> String {
        let fs = self.get();
        format!("FeatureSet({:?}, objects={:?})", fs.names(), fs.object_names())
    }
}

impl PyFeatureSet {
    pub(crate) fn wrap(fs: features::FeatureSet) -> Self {
        Self {
            inner: Mutex::new(Arc::new(fs)),
        }
    }

    /// The current feature set (a snapshot: later `set_object` calls do not
    /// change it).
    pub(crate) fn get(&self) -> Arc<features::FeatureSet> {
        Arc::clone(&self.inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner()))
    }

    pub(crate) fn subset(&self, py: Python<'_>, names: Option<Vec<String>>) -> PyResult<Vec<usize>> {
        let fs = self.get();
        match names {
            None => Ok((0..fs.len()).collect()),
            Some(ns) => ns.iter().map(|n| fs.index_of(n).or_raise(py)).collect(),
        }
    }
}

// ---------------------------------------------------------------- u*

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
/// `initial` starts the SQP elsewhere than u = 0 (e.g. at the human's push).
#[pyfunction]
#[pyo3(signature = (feature_set, xi_base, target, deformation, index, features=None, *,
                    max_iterations=50, tolerance=1e-10, gradient_tolerance=1e-12,
                    u_norm_max=None, joint_limits=false, initial=None))]
#[allow(clippy::too_many_arguments)]
fn optimal_correction(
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
/// `feature_tolerance` are the constraints, and a solve from 0 that fails or
/// ends longer than ||u_h|| is repeated from u_h. Returns (the Correction, the
/// names of the features it was solved for, all of them with u* = 0 when the
/// push changed none; Phi(xi_r) and Phi(xi_h) over all features).
#[pyfunction]
#[pyo3(signature = (feature_set, xi_r, u_h, deformation, index, *, feature_tolerance=1e-3))]
fn explain_push<'py>(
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

// ---------------------------------------------------------------- beta and theta

/// beta-hat = k / (2 lam (||u_h||^2 - ||u_star||^2)); k defaults to len(u_h).
/// Returns (beta, kind): kind "finite", "capped" (u_star explains u_h exactly,
/// beta = beta_max) or "excess" (||u_star|| > ||u_h||; the magnitude of the gap is used).
#[pyfunction]
#[pyo3(signature = (u_h, u_star, lam=1.0, k=None, beta_max=1e6))]
fn confidence_detail(
    py: Python<'_>,
    u_h: &Bound<'_, PyAny>,
    u_star: &Bound<'_, PyAny>,
    lam: f64,
    k: Option<f64>,
    beta_max: f64,
) -> PyResult<(f64, &'static str)> {
    let uh = vector(u_h, "u_h", None)?;
    let us = vector(u_star, "u_star", None)?;
    let opts = ConfidenceOptions {
        lambda: lam,
        k,
        beta_max,
    };
    let c = confidence::confidence(&uh, &us, &opts).or_raise(py)?;
    let kind = match c.kind {
        ConfidenceKind::Finite => "finite",
        ConfidenceKind::Capped => "capped",
        ConfidenceKind::Excess => "excess",
    };
    Ok((c.beta, kind))
}

/// P(beta | E) as two chi-square densities (df, loc, scale) and a prior P(E=1).
#[pyclass(module = "corrigible", name = "RelevanceModel", frozen)]
#[derive(Clone)]
pub struct PyRelevanceModel {
    pub inner: RelevanceModel,
}

#[pymethods]
impl PyRelevanceModel {
    #[new]
    #[pyo3(signature = (relevant=None, irrelevant=None, prior_relevant=None))]
    fn new(
        py: Python<'_>,
        relevant: Option<(f64, f64, f64)>,
        irrelevant: Option<(f64, f64, f64)>,
        prior_relevant: Option<f64>,
    ) -> PyResult<Self> {
        let mut m = RelevanceModel::default();
        let chi = |arg: &'static str, (df, loc, scale): (f64, f64, f64)| {
            if df > 0.0 && scale > 0.0 && loc.is_finite() && df.is_finite() && scale.is_finite() {
                Ok(ChiSquare { df, loc, scale })
            } else {
                Err(raise(
                    py,
                    Error::Value {
                        arg,
                        problem: format!(
                            "(df, loc, scale) needs df > 0 and scale > 0, got ({df}, {loc}, {scale})"
                        ),
                    },
                ))
            }
        };
        if let Some(r) = relevant {
            m.relevant = chi("relevant", r)?;
        }
        if let Some(r) = irrelevant {
            m.irrelevant = chi("irrelevant", r)?;
        }
        if let Some(p) = prior_relevant {
            if !(p > 0.0 && p < 1.0) {
                return Err(raise(
                    py,
                    Error::Value {
                        arg: "prior_relevant",
                        problem: format!("must be in (0, 1), got {}", Num(p)),
                    },
                ));
            }
            m.prior_relevant = p;
        }
        Ok(Self { inner: m })
    }

    #[getter]
    fn relevant(&self) -> (f64, f64, f64) {
        let c = &self.inner.relevant;
        (c.df, c.loc, c.scale)
    }
    #[getter]
    fn irrelevant(&self) -> (f64, f64, f64) {
        let c = &self.inner.irrelevant;
        (c.df, c.loc, c.scale)
    }
    #[getter]
    fn prior_relevant(&self) -> f64 {
        self.inner.prior_relevant
    }

    /// P(E = 1 | beta): the probability that a correction with this beta is relevant.
    fn p_relevant(&self, py: Python<'_>, beta: f64) -> PyResult<f64> {
        // beta is a rationality: NaN or a negative value is a bug upstream,
        // and the formula would answer it with an indifferent 0.5.
        if beta.is_nan() || beta < 0.0 {
            return Err(raise(
                py,
                Error::Value {
                    arg: "beta",
                    problem: format!("must be a number >= 0, got {}", Num(beta)),
                },
            ));
        }
        Ok(self.inner.p_relevant(beta))
    }

    fn __repr__(&self) -> String {
        format!(
            "RelevanceModel(relevant={:?}, irrelevant={:?}, prior_relevant={})",
            self.relevant(),
            self.irrelevant(),
            self.inner.prior_relevant
        )
    }
}

fn gains(py: Python<'_>, alpha: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    if let Ok(a) = alpha.extract::<f64>() {
        return Ok(vec![a]);
    }
    let _ = py;
    vector(alpha, "alpha", None)
}

/// One weight update. With `beta=None`, the plain rule
/// theta - alpha (phi_h - phi_r); with a beta, the confidence-weighted rule of
/// eq. (10)-(11): the step is scaled by gamma = Gamma_1 / (Gamma_1 + Gamma_0).
/// Returns (theta_new, gamma); gamma is 1 for the plain rule.
#[pyfunction]
#[pyo3(signature = (theta, phi_h, phi_r, *, alpha=None, beta=None, model=None,
                    theta_min=0.0, theta_max=f64::INFINITY, likelihood_ratio=None))]
#[allow(clippy::too_many_arguments)]
fn update_weights<'py>(
    py: Python<'py>,
    theta: &Bound<'py, PyAny>,
    phi_h: &Bound<'py, PyAny>,
    phi_r: &Bound<'py, PyAny>,
    alpha: Option<&Bound<'py, PyAny>>,
    beta: Option<f64>,
    model: Option<&PyRelevanceModel>,
    theta_min: f64,
    theta_max: f64,
    likelihood_ratio: Option<f64>,
) -> PyResult<(Bound<'py, PyArray1<f64>>, f64)> {
    let theta = vector(theta, "theta", None)?;
    let phi_h = vector(phi_h, "phi_h", Some(theta.len()))?;
    let phi_r = vector(phi_r, "phi_r", Some(theta.len()))?;
    let gains = match alpha {
        Some(a) => gains(py, a)?,
        None => vec![1.0],
    };
    let opts = UpdateOptions {
        gains,
        theta_min,
        theta_max,
    };
    match beta {
        None => {
            let t = update::plain_update(&theta, &phi_h, &phi_r, &opts).or_raise(py)?;
            Ok((PyArray1::from_vec(py, t), 1.0))
        }
        Some(b) => {
            let m = model.map(|m| m.inner).unwrap_or_default();
            let r =
                update::confidence_weighted_update(&theta, &phi_h, &phi_r, b, &m, &opts, likelihood_ratio)
                    .or_raise(py)?;
            Ok((PyArray1::from_vec(py, r.theta), r.gamma))
        }
    }
}

/// Chi-square density exactly as scipy.stats.chi2.pdf(x, df, loc, scale).
#[pyfunction]
#[pyo3(signature = (x, df, loc=0.0, scale=1.0))]
fn chi2_pdf(x: f64, df: f64, loc: f64, scale: f64) -> f64 {
    ChiSquare { df, loc, scale }.pdf(x)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRobot>()?;
    m.add_class::<PyDeformation>()?;
    m.add_class::<PyFeature>()?;
    m.add_class::<PyFeatureSet>()?;
    m.add_class::<PyCorrection>()?;
    m.add_class::<PyRelevanceModel>()?;
    m.add_function(wrap_pyfunction!(optimal_correction, m)?)?;
    m.add_function(wrap_pyfunction!(explain_push, m)?)?;
    m.add_function(wrap_pyfunction!(confidence_detail, m)?)?;
    m.add_function(wrap_pyfunction!(update_weights, m)?)?;
    m.add_function(wrap_pyfunction!(chi2_pdf, m)?)?;
    m.add("LIMITS", limits_dict(m.py())?)?;
    Ok(())
}

/// The documented bounds of `rust/limits.rs`, so Python checks the same ones.
fn limits_dict(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    use crate::limits::*;
    let d = PyDict::new(py);
    for (name, value) in [
        ("waypoints", MAX_WAYPOINTS),
        ("joints", MAX_JOINTS),
        ("features", MAX_FEATURES),
        ("objects", MAX_OBJECTS),
        ("batch_items", MAX_BATCH_ITEMS),
        ("threads", MAX_THREADS),
        ("iterations", MAX_ITERATIONS),
        ("hidden_width", MAX_HIDDEN_WIDTH),
        ("hidden_layers", MAX_HIDDEN_LAYERS),
        ("network_weights", MAX_NETWORK_WEIGHTS),
        ("epochs", MAX_EPOCHS),
        ("training_batch", MAX_TRAINING_BATCH),
        ("training_pairs", MAX_TRAINING_PAIRS),
        ("urdf_bytes", MAX_URDF_BYTES),
        ("urdf_depth", MAX_URDF_DEPTH),
        ("array_values", MAX_ARRAY_VALUES),
    ] {
        d.set_item(name, value)?;
    }
    d.set_item("magnitude", MAX_MAGNITUDE)?;
    Ok(d)
}
