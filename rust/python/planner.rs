//! Bindings of the trajectory optimiser: `plan` and `trajectory_cost`.

use super::collision::PyCollisionScene;
use super::convert::{checked, interruptible, raise, to_array2, trajectory, vector, OrRaise};
use super::core::PyFeatureSet;
use crate::error::Error;
use crate::planner::{self, PlannerOptions};
use numpy::PyArray2;
use pyo3::prelude::*;

/// The result of `plan`. Only `status == "converged"` is a (local) optimum;
/// the other statuses ("max_iterations", "stalled", "failed", "infeasible":
/// a collision margin not met) come with the
/// best trajectory found. `check()` raises ConvergenceError for those.
#[pyclass(module = "corrigible", name = "Plan", frozen)]
pub struct PyPlan {
    inner: planner::Plan,
}

#[pymethods]
impl PyPlan {
    /// (T, dof) waypoints, from `start` to `goal` exactly.
    #[getter]
    fn xi<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let xi = &self.inner.xi;
        to_array2(py, xi.n_waypoints(), xi.dof(), xi.as_slice().to_vec())
    }
    /// "converged", "max_iterations", "stalled", "failed" or "infeasible".
    #[getter]
    fn status(&self) -> &'static str {
        self.inner.status.as_str()
    }
    #[getter]
    fn converged(&self) -> bool {
        self.inner.converged()
    }
    /// QPs solved (SQP iterations, rejected steps included).
    #[getter]
    fn iterations(&self) -> usize {
        self.inner.iterations
    }
    /// feature_cost + smoothness_cost.
    #[getter]
    fn cost(&self) -> f64 {
        self.inner.cost
    }
    /// theta . Phi(xi).
    #[getter]
    fn feature_cost(&self) -> f64 {
        self.inner.feature_cost
    }
    /// smoothness * sum_t ||q_{t+1} - q_t||^2.
    #[getter]
    fn smoothness_cost(&self) -> f64 {
        self.inner.smoothness_cost
    }
    /// With `collision`: the smallest model distance (m) between a link and an
    /// obstacle over the waypoints and segment midpoints; None without.
    #[getter]
    fn min_distance(&self) -> Option<f64> {
        self.inner.min_distance
    }
    /// Return self if converged, else raise ConvergenceError with the status.
    fn check(slf: PyRef<'_, Self>) -> PyResult<Py<Self>> {
        let (ok, status, it) = (
            slf.inner.converged(),
            slf.inner.status.as_str(),
            slf.inner.iterations,
        );
        let detail = format!("cost {:.6}", slf.inner.cost);
        checked(slf, ok, "trajectory optimisation", status, it, detail)
    }
    fn __repr__(&self) -> String {
        format!(
            "Plan(status='{}', cost={:.6}, feature_cost={:.6}, smoothness_cost={:.6}, iterations={}, \
             n_waypoints={}{})",
            self.inner.status.as_str(),
            self.inner.cost,
            self.inner.feature_cost,
            self.inner.smoothness_cost,
            self.inner.iterations,
            self.inner.xi.n_waypoints(),
            self.inner
                .min_distance
                .map_or(String::new(), |d| format!(", min_distance={d:.4}"))
        )
    }
}

/// xi_R = argmin theta . Phi(xi) + smoothness * sum_t ||q_{t+1} - q_t||^2 with
/// the joint configurations `start` and `goal` fixed and every waypoint inside
/// the joint limits. `seed` (T, dof), e.g. the previous plan, must start at
/// `start` and end at `goal`; the straight joint-space line is used when None.
/// With `collision` (a CollisionScene) every link keeps its margin from the
/// obstacles and the joints their margin inside the limits; status
/// "infeasible" says the clearance could not be met (see `min_distance`).
#[pyfunction]
#[pyo3(signature = (feature_set, theta, start, goal, n_waypoints, seed=None, *,
                    smoothness=1.0, max_iterations=100, trust_radius=0.3,
                    min_trust_radius=1e-5, tolerance=1e-6, collision=None))]
#[allow(clippy::too_many_arguments)]
fn plan(
    py: Python<'_>,
    feature_set: &PyFeatureSet,
    theta: &Bound<'_, PyAny>,
    start: &Bound<'_, PyAny>,
    goal: &Bound<'_, PyAny>,
    n_waypoints: i64,
    seed: Option<&Bound<'_, PyAny>>,
    smoothness: f64,
    max_iterations: usize,
    trust_radius: f64,
    min_trust_radius: f64,
    tolerance: f64,
    collision: Option<PyRef<'_, PyCollisionScene>>,
) -> PyResult<PyPlan> {
    let fs = &feature_set.get();
    let dof = fs.robot().dof();
    let theta = vector(theta, "theta", Some(fs.len()))?;
    let start = vector(start, "start", Some(dof))?;
    let goal = vector(goal, "goal", Some(dof))?;
    let n_waypoints = usize::try_from(n_waypoints).map_err(|_| {
        raise(
            py,
            Error::Value {
                arg: "n_waypoints",
                problem: format!("must be at least 3, got {n_waypoints}"),
            },
        )
    })?;
    let seed = seed.map(|s| trajectory(s, "seed", dof)).transpose()?;
    let opts = PlannerOptions {
        smoothness,
        max_iterations,
        trust_radius,
        min_trust_radius,
        tolerance,
        ..Default::default()
    };
    let scene = collision.as_ref().map(|c| &c.inner);
    let inner = interruptible(py, || {
        planner::plan_with_collisions(
            fs,
            &theta,
            &start,
            &goal,
            n_waypoints,
            seed.as_ref(),
            &opts,
            scene,
        )
    })?;
    Ok(PyPlan { inner })
}

/// (total, feature, smoothness) cost of xi (T, dof): theta . Phi(xi) and
/// smoothness * sum_t ||q_{t+1} - q_t||^2.
#[pyfunction]
#[pyo3(signature = (feature_set, theta, xi, smoothness=1.0))]
fn trajectory_cost(
    py: Python<'_>,
    feature_set: &PyFeatureSet,
    theta: &Bound<'_, PyAny>,
    xi: &Bound<'_, PyAny>,
    smoothness: f64,
) -> PyResult<(f64, f64, f64)> {
    let fs = &feature_set.get();
    let theta = vector(theta, "theta", Some(fs.len()))?;
    let xi = trajectory(xi, "xi", fs.robot().dof())?;
    planner::trajectory_cost(fs, &theta, &xi, smoothness).or_raise(py)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPlan>()?;
    m.add_function(wrap_pyfunction!(plan, m)?)?;
    m.add_function(wrap_pyfunction!(trajectory_cost, m)?)?;
    Ok(())
}
