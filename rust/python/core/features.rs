//! Bindings of stage 2: `Feature` descriptions and the `FeatureSet`.

use super::*;
use crate::features::{self, FeatureKind};
use crate::mlp::Mlp;
use crate::python::convert::{array, error_class, matrix_to_array2, to_array2, trajectory, vector, OrRaise};
use nalgebra::{DMatrix, DVector};
use numpy::{PyArray1, PyArray2};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::sync::{Arc, Mutex};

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

    /// (P, M) each feature's value at each configuration of qs (P, dof), one
    /// by one (not a trajectory: efficiency, a motion, is 0).
    fn values<'py>(&self, py: Python<'py>, qs: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let fs = self.get();
        let dof = fs.robot().dof();
        let (v, shape) = array(qs, "qs", 2)?;
        if shape[1] != dof {
            return Err(error_class(
                py,
                "ShapeError",
                format!("qs: expected shape (P, {dof}), got {shape:?}"),
            ));
        }
        let out = fs.configuration_values(&v).or_raise(py)?;
        Ok(to_array2(py, shape[0], fs.len(), out))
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
