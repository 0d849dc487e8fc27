//! Bindings of stage 2: `Feature` descriptions and the `FeatureSet`.

use super::*;
use crate::features::spec::{Default, Form, Value, KINDS};
use crate::features::{self, FeatureKind};
use crate::mlp::Mlp;
use crate::python::convert::{
    array, configurations, matrix_to_array2, to_array2, trajectory, vector, OrRaise,
};
use nalgebra::{DMatrix, DVector};
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use std::sync::{Arc, Mutex};

/// One feature description; build it with the functions of `corrigible.features`
/// or from a plain description with `Feature.from_dict`.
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
    /// last layer has one output. Hidden layers use LeakyReLU. `softplus`:
    /// the output unit is softplus, unclamped (FERL's head), instead of
    /// linear and clamped to [0, 1].
    #[staticmethod]
    #[pyo3(signature = (name, layers, leaky_slope=0.01, output_range=(0.0, 1.0), softplus=false))]
    fn learned(
        py: Python<'_>,
        name: &str,
        layers: &Bound<'_, PyList>,
        leaky_slope: f64,
        output_range: (f64, f64),
        softplus: bool,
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
        mlp.softplus = softplus;
        Ok(Self {
            inner: features::Feature::learned(name, mlp),
        })
    }

    #[getter]
    fn name(&self) -> String {
        self.inner.name.clone()
    }

    /// Everything that defines the feature, as plain Python values (for
    /// saving; `Feature.from_dict` rebuilds it).
    fn to_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_python(py, &self.inner.to_value())
    }

    /// The feature a description gives, every field checked (ParameterError
    /// naming the field). `authored`: a scenario's `[[features]]` table
    /// (defaults filled in, objects under `objects`); else as `to_dict`
    /// writes it. `at` is where the description is, for the messages.
    #[staticmethod]
    #[pyo3(signature = (d, at=None, authored=false))]
    fn from_dict(py: Python<'_>, d: &Bound<'_, PyAny>, at: Option<&str>, authored: bool) -> PyResult<Self> {
        let form = if authored { Form::Authored } else { Form::Saved };
        let value = from_python(d, 0);
        Ok(Self {
            inner: features::Feature::from_value(&value, at, form).or_raise(py)?,
        })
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
        self.inner.kind.name()
    }

    /// True for a feature of the motion between consecutive waypoints
    /// (efficiency): it has no value at a single configuration.
    #[getter]
    fn is_segment(&self) -> bool {
        self.inner.is_segment()
    }

    fn __repr__(&self) -> String {
        format!("Feature('{}', kind='{}')", self.inner.name, self.kind())
    }
}

/// Every feature kind and its fields, as `features::spec::KINDS` lists them:
/// [{"name", "authored", "objects", "fields": [{"name", "type", "objects",
/// "default", "meaning"}]}] ("objects": how many object names; default None
/// when the field is required).
#[pyfunction]
pub fn feature_kinds(py: Python<'_>) -> PyResult<Bound<'_, PyList>> {
    let out = PyList::empty(py);
    for kind in KINDS {
        let fields = PyList::empty(py);
        for f in kind.fields {
            let d = PyDict::new(py);
            d.set_item("name", f.name)?;
            d.set_item("type", f.ty.name())?;
            d.set_item("objects", f.ty.objects())?;
            match f.default {
                None => d.set_item("default", py.None())?,
                Some(Default::Number(x)) => d.set_item("default", x)?,
                Some(Default::Flag(b)) => d.set_item("default", b)?,
                Some(Default::Vector3(v)) => d.set_item("default", v.to_vec())?,
            }
            d.set_item("meaning", f.meaning)?;
            fields.append(d)?;
        }
        let d = PyDict::new(py);
        d.set_item("name", kind.name)?;
        d.set_item("authored", kind.authored)?;
        d.set_item("objects", kind.objects())?;
        d.set_item("fields", fields)?;
        out.append(d)?;
    }
    Ok(out)
}

/// A plain value as Python builtins (lists, dicts, floats, bools, strings).
fn to_python<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Number(x) => PyFloat::new(py, *x).into_any(),
        Value::Text(s) | Value::Other(s) => PyString::new(py, s).into_any(),
        Value::List(items) => {
            let list = PyList::empty(py);
            for item in items {
                list.append(to_python(py, item)?)?;
            }
            list.into_any()
        }
        Value::Map(pairs) => {
            let d = PyDict::new(py);
            for (k, item) in pairs {
                d.set_item(k, to_python(py, item)?)?;
            }
            d.into_any()
        }
    })
}

/// Deeper Python values are refused unread (descriptions nest a few levels per
/// shifted feature).
const MAX_DEPTH: usize = 4 * crate::limits::MAX_FEATURE_NESTING + 16;

/// A Python value as a plain one; what has no plain form becomes
/// `Value::Other`, which the reader refuses naming the field.
fn from_python(v: &Bound<'_, PyAny>, depth: usize) -> Value {
    if depth > MAX_DEPTH {
        return Value::Other("a value nested too deeply".into());
    }
    if let Ok(b) = v.cast::<PyBool>() {
        return Value::Bool(b.is_true());
    }
    if v.is_instance_of::<PyFloat>() || v.is_instance_of::<PyInt>() {
        return match v.extract::<f64>() {
            Ok(x) => Value::Number(x),
            Err(_) => Value::Other("an integer too large".into()),
        };
    }
    if let Ok(s) = v.cast::<PyString>() {
        return Value::Text(s.to_string_lossy().into_owned());
    }
    if let Ok(d) = v.cast::<PyDict>() {
        let mut pairs = Vec::with_capacity(d.len());
        for (k, item) in d.iter() {
            let Ok(k) = k.extract::<String>() else {
                return Value::Other("a table with a key that is not a string".into());
            };
            pairs.push((k, from_python(&item, depth + 1)));
        }
        return Value::Map(pairs);
    }
    if v.is_instance_of::<PyList>() || v.is_instance_of::<PyTuple>() {
        if let Ok(items) = v.try_iter() {
            return Value::List(
                items
                    .flatten()
                    .map(|item| from_python(&item, depth + 1))
                    .collect(),
            );
        }
    }
    // numpy scalars and arrays: their plain form (`tolist`), else refused.
    if let Ok(plain) = v.call_method0("tolist") {
        if !plain.is(v) && !plain.hasattr("tolist").unwrap_or(true) {
            return from_python(&plain, depth + 1);
        }
    }
    let what = v.get_type().name().map_or_else(|_| "?".into(), |n| n.to_string());
    Value::Other(format!("a value of type {what}"))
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
        let (v, p) = configurations(qs, "qs", dof)?;
        let out = fs.configuration_values(&v).or_raise(py)?;
        Ok(to_array2(py, p, fs.len(), out))
    }

    /// (values (P, M), gradients (P, M, dof)): each feature at each
    /// configuration of qs (P, dof), one by one, and its gradient there.
    #[allow(clippy::type_complexity)]
    fn gradients<'py>(
        &self,
        py: Python<'py>,
        qs: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray3<f64>>)> {
        let fs = self.get();
        let dof = fs.robot().dof();
        let (v, p) = configurations(qs, "qs", dof)?;
        let (values, grads) = fs.configuration_gradients(&v).or_raise(py)?;
        let grads = PyArray1::from_vec(py, grads).reshape([p, fs.len(), dof])?;
        Ok((to_array2(py, p, fs.len(), values), grads))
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
