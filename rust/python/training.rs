//! Bindings of learned-feature training (crate::training): `train_feature`
//! and `raw_states`.

use super::convert::{array, configurations, error_class, interruptible, to_array2, vector, OrRaise};
use super::core::{PyFeature, PyRobot};
use crate::features::{self, raw_state_dim};
use crate::training::{self, StateParts, TrainOptions};
use numpy::{PyArray1, PyArray2};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Learn a feature from `traces` (FERL): a list of (L_i, D) arrays of raw
/// states, each ordered from HIGH to LOW value of the feature the person has
/// in mind. Returns (a learned Feature named `name`, normalised to [0, 1] over
/// the training states, and a report {"losses": (epochs,) mean pair loss per
/// epoch, "pairs": pairs per epoch, "epochs": epochs run}).
///
/// `equal_ends` adds FERL's pairs equating the starts of all traces and their
/// ends; leave it on only when the traces start equally high and end equally
/// low. `inputs` names the parts of the task state the network reads, any of
/// "position", "rotation", "objects" (all when None); the others, and any
/// coordinate constant over the traces, get zero weights. `head` is the
/// output unit: "softplus" (FERL's; the feature is softplus(raw) over its
/// largest on the training states, unclamped, so it fades smoothly beyond
/// the traces and keeps a gradient there) or "linear" (min-max over the
/// training states, clamped to [0, 1]). `progress(epoch, loss)`, if given, is called after every epoch (epoch from
/// 1) with the GIL held; an exception it raises stops training and
/// propagates, as does Ctrl-C.
#[pyfunction]
#[pyo3(signature = (name, traces, *, hidden=vec![64, 64], epochs=100, learning_rate=1e-3,
                    weight_decay=1e-3, batch_size=32, seed=0, equal_ends=true, inputs=None,
                    head="softplus", progress=None),
           text_signature = "(name, traces, *, hidden=(64, 64), epochs=100, learning_rate=1e-3, \
                             weight_decay=1e-3, batch_size=32, seed=0, equal_ends=True, inputs=None, \
                             head='softplus', progress=None)")]
#[allow(clippy::too_many_arguments)]
fn train_feature<'py>(
    py: Python<'py>,
    name: &str,
    traces: Vec<Bound<'py, PyAny>>,
    hidden: Vec<usize>,
    epochs: usize,
    learning_rate: f64,
    weight_decay: f64,
    batch_size: usize,
    seed: u64,
    equal_ends: bool,
    inputs: Option<Vec<String>>,
    head: &str,
    progress: Option<Py<PyAny>>,
) -> PyResult<(PyFeature, Bound<'py, PyDict>)> {
    let softplus = match head {
        "softplus" => true,
        "linear" => false,
        other => {
            return Err(error_class(
                py,
                "ParameterError",
                format!("head: must be 'softplus' or 'linear', got '{other}'"),
            ))
        }
    };
    let parts = match inputs {
        None => StateParts::ALL,
        Some(names) => state_parts(py, &names)?,
    };
    if let Some(p) = &progress {
        if !p.bind(py).is_callable() {
            return Err(PyTypeError::new_err(
                "progress: must be callable(epoch, loss) or None",
            ));
        }
    }
    let mut states = Vec::with_capacity(traces.len());
    let mut dim: Option<usize> = None;
    for (k, t) in traces.iter().enumerate() {
        let (v, shape) = array(t, "traces", 2)?;
        if *dim.get_or_insert(shape[1]) != shape[1] {
            return Err(error_class(
                py,
                "ShapeError",
                format!(
                    "traces: every trace needs the same state dimension; trace 0 has {}, trace {k} has {}",
                    dim.unwrap_or(0),
                    shape[1]
                ),
            ));
        }
        let c = shape[1];
        states.push(
            (0..shape[0])
                .map(|r| v[r * c..(r + 1) * c].to_vec())
                .collect::<Vec<_>>(),
        );
    }
    let opts = TrainOptions {
        hidden,
        epochs,
        learning_rate,
        weight_decay,
        batch_size,
        seed,
        equal_ends,
        inputs: parts,
        softplus,
    };
    let mut failure: Option<PyErr> = None;
    // Ctrl-C is watched by `interruptible` and stops training at the next
    // minibatch; `progress` runs on the training thread with the GIL taken.
    let result = interruptible(py, || {
        let mut per_epoch = |epoch: usize, loss: f64| -> bool {
            let Some(p) = &progress else {
                return true;
            };
            Python::attach(|py| match p.call1(py, (epoch, loss)).map(|_| ()) {
                Ok(()) => true,
                Err(e) => {
                    failure = Some(e);
                    false
                }
            })
        };
        training::train_feature_until(&states, &opts, &mut per_epoch)
    });
    if let Some(e) = failure {
        return Err(e);
    }
    let (mlp, report) = result?;
    let info = PyDict::new(py);
    info.set_item("losses", PyArray1::from_vec(py, report.losses))?;
    info.set_item("pairs", report.pairs)?;
    info.set_item("epochs", report.epochs)?;
    Ok((
        PyFeature {
            inner: features::Feature::learned(name, mlp),
        },
        info,
    ))
}

/// (N, D) raw states [q, p_ee, R_ee row-major, object positions] that a
/// learned feature of a FeatureSet on `robot` reads at each row of `qs`
/// (N, dof). `objects` is {name: position (3,)} in the order the FeatureSet
/// is given them; D = dof + 12 + 3 * len(objects).
#[pyfunction]
#[pyo3(signature = (robot, qs, objects=None))]
fn raw_states<'py>(
    py: Python<'py>,
    robot: &PyRobot,
    qs: &Bound<'py, PyAny>,
    objects: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let dof = robot.inner.dof();
    let (v, n) = configurations(qs, "qs", dof)?;
    let mut positions = Vec::new();
    if let Some(d) = objects {
        for (k, p) in d.iter() {
            if k.extract::<String>().is_err() {
                return Err(PyTypeError::new_err("objects: keys must be names (str)"));
            }
            let p = vector(&p, "objects", Some(3))?;
            positions.push([p[0], p[1], p[2]]);
        }
    }
    let qs: Vec<Vec<f64>> = (0..n).map(|r| v[r * dof..(r + 1) * dof].to_vec()).collect();
    let states = training::raw_states(&robot.inner, &qs, &positions).or_raise(py)?;
    let d = raw_state_dim(positions.len());
    Ok(to_array2(py, states.len(), d, states.concat()))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(train_feature, m)?)?;
    m.add_function(wrap_pyfunction!(raw_states, m)?)?;
    Ok(())
}

/// The parts of the task state named in `names` (see `train_feature`).
fn state_parts(py: Python<'_>, names: &[String]) -> PyResult<StateParts> {
    let mut parts = StateParts {
        position: false,
        rotation: false,
        objects: false,
    };
    for n in names {
        match n.as_str() {
            "position" => parts.position = true,
            "rotation" => parts.rotation = true,
            "objects" => parts.objects = true,
            other => {
                return Err(error_class(
                    py,
                    "UnknownNameError",
                    format!("inputs: unknown part '{other}' (known: position, rotation, objects)"),
                ))
            }
        }
    }
    if names.is_empty() {
        return Err(error_class(
            py,
            "ParameterError",
            "inputs: name at least one of position, rotation, objects (or None for all)".into(),
        ));
    }
    Ok(parts)
}
