//! Bindings of the core: Robot and Deformation (`robot`), features
//! (`features`), u* (`correction`), confidence and updates (`update`).

mod correction;
mod features;
mod robot;
mod update;

pub use correction::PyCorrection;
use correction::{explain_push, optimal_correction};
pub use features::{PyFeature, PyFeatureSet};
pub use robot::{PyDeformation, PyRobot};
use update::PyRelevanceModel;
use update::{chi2_pdf, confidence_detail, update_weights};

use pyo3::prelude::*;
use pyo3::types::PyDict;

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
    m.add_function(wrap_pyfunction!(features::feature_kinds, m)?)?;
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
        ("feature_nesting", MAX_FEATURE_NESTING),
        ("array_values", MAX_ARRAY_VALUES),
    ] {
        d.set_item(name, value)?;
    }
    d.set_item("magnitude", MAX_MAGNITUDE)?;
    Ok(d)
}
