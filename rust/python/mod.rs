//! Python bindings (the `python` feature): a thin layer that converts numpy
//! arrays, validates shapes and maps crate errors to `corrigible.errors`.
//! No algorithm lives here. One file per area; each registers its names.

mod batch;
mod collision;
mod convert;
mod core;
mod diagnosis;
mod human;
mod planner;
mod training;

use pyo3::prelude::*;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    core::register(m)?;
    planner::register(m)?;
    human::register(m)?;
    training::register(m)?;
    diagnosis::register(m)?;
    batch::register(m)?;
    collision::register(m)?;
    Ok(())
}
