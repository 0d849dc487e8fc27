//! Bindings of the collision model: `CollisionScene` (link spheres fitted from
//! the URDF, the obstacles, the margins) and its distance queries.

use super::convert::{matrix_to_array2, trajectory, vector, OrRaise};
use super::core::PyRobot;
use crate::collision::{CollisionScene, Obstacle, Shape};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// The arm's links as spheres bounding their URDF collision geometry, static
/// obstacles, and the margins a collision-aware plan keeps: `margin` (m) from
/// every obstacle, `joint_margin` (rad) inside every joint limit.
/// `obstacles`: (name, shape, center, size) with shape "box" (size = half-extents),
/// "cylinder" (radius, full height; upright) or "sphere" (radius,), as
/// corrigible.sim.SceneObject has them.
#[pyclass(module = "corrigible", name = "CollisionScene", frozen)]
pub struct PyCollisionScene {
    pub inner: CollisionScene,
}

type ObstacleSpec<'py> = (String, String, Bound<'py, PyAny>, Bound<'py, PyAny>);
type CapsuleInfo<'py> = (String, Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>, f64);

#[pymethods]
impl PyCollisionScene {
    #[new]
    #[pyo3(signature = (robot, urdf, obstacles, *, margin=0.02, joint_margin=0.05))]
    fn new(
        py: Python<'_>,
        robot: &PyRobot,
        urdf: &Bound<'_, PyAny>,
        obstacles: Vec<ObstacleSpec<'_>>,
        margin: f64,
        joint_margin: f64,
    ) -> PyResult<Self> {
        let resolved: String = py
            .import("corrigible._paths")?
            .call_method1("resolve_urdf", (urdf,))?
            .extract()?;
        let mut obs = Vec::with_capacity(obstacles.len());
        for (name, shape, center, size) in &obstacles {
            let c = vector(center, "center", Some(3))?;
            let s = vector(size, "size", None)?;
            let shape = Shape::from_name(shape, &s)
                .map_err(|e| prefix(e, name))
                .or_raise(py)?;
            obs.push(Obstacle::new(name, shape, [c[0], c[1], c[2]]).or_raise(py)?);
        }
        let inner = py
            .detach(|| {
                CollisionScene::from_urdf(
                    &robot.inner,
                    std::path::Path::new(&resolved),
                    obs,
                    margin,
                    joint_margin,
                )
            })
            .or_raise(py)?;
        Ok(Self { inner })
    }

    #[getter]
    fn margin(&self) -> f64 {
        self.inner.margin()
    }
    #[getter]
    fn joint_margin(&self) -> f64 {
        self.inner.joint_margin()
    }
    /// The obstacles' names, in the columns' order of `link_distances`.
    #[getter]
    fn obstacle_names(&self) -> Vec<String> {
        self.inner.obstacles().iter().map(|o| o.name.clone()).collect()
    }
    /// The URDF links modelled, in the rows' order of `link_distances`.
    #[getter]
    fn links(&self) -> Vec<String> {
        self.inner.capsules().iter().map(|c| c.source.clone()).collect()
    }
    /// Spheres in the model (links no joint moves are left out).
    #[getter]
    fn n_spheres(&self) -> usize {
        self.inner.n_spheres()
    }
    /// Per modelled link: (chain link it rides on, a, b, radius) of its bounding
    /// capsule in that link's frame.
    fn capsules<'py>(&self, py: Python<'py>, robot: &PyRobot) -> PyResult<Vec<CapsuleInfo<'py>>> {
        self.inner.check_robot(&robot.inner).or_raise(py)?;
        Ok(self
            .inner
            .capsules()
            .iter()
            .map(|c| {
                (
                    robot.inner.link_names().get(c.link).cloned().unwrap_or_default(),
                    PyArray1::from_slice(py, c.a.as_slice()),
                    PyArray1::from_slice(py, c.b.as_slice()),
                    c.radius,
                )
            })
            .collect())
    }
    /// (links, obstacles): each modelled link's smallest signed distance (m)
    /// to each obstacle at configuration q; +inf for links no joint moves.
    fn link_distances<'py>(
        &self,
        py: Python<'py>,
        robot: &PyRobot,
        q: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = vector(q, "q", Some(robot.inner.dof()))?;
        let m = self.inner.link_distances(&robot.inner, &q).or_raise(py)?;
        Ok(matrix_to_array2(py, &m))
    }
    /// The closest approach of xi (T, dof) to any obstacle, at the waypoints and
    /// `substeps - 1` points of each joint-space segment between them: a dict
    /// {distance, at (fractional waypoint), link, obstacle, margin, clear}, or
    /// None without obstacles. The default is where the planner keeps its
    /// margin (planner::SEGMENT_SUBSTEPS, the eighths).
    // The text signature spells the constant's value out (stubtest checks it
    // against _core.pyi).
    #[pyo3(signature = (robot, xi, substeps=crate::planner::SEGMENT_SUBSTEPS),
           text_signature = "(self, robot, xi, substeps=8)")]
    fn clearance<'py>(
        &self,
        py: Python<'py>,
        robot: &PyRobot,
        xi: &Bound<'py, PyAny>,
        substeps: usize,
    ) -> PyResult<Option<Bound<'py, PyDict>>> {
        let xi = trajectory(xi, "xi", robot.inner.dof())?;
        let Some(c) = self.inner.clearance(&robot.inner, &xi, substeps).or_raise(py)? else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        d.set_item("distance", c.distance)?;
        d.set_item("at", c.at)?;
        d.set_item("link", c.link)?;
        d.set_item("obstacle", c.obstacle)?;
        d.set_item("margin", self.inner.margin())?;
        d.set_item(
            "clear",
            c.distance >= self.inner.margin() - crate::planner::COLLISION_TOLERANCE,
        )?;
        Ok(Some(d))
    }
    fn __repr__(&self) -> String {
        format!(
            "CollisionScene(links={}, spheres={}, obstacles={:?}, margin={}, joint_margin={})",
            self.inner.capsules().len(),
            self.inner.n_spheres(),
            self.obstacle_names(),
            self.inner.margin(),
            self.inner.joint_margin()
        )
    }
}

/// Name the obstacle in a shape error.
fn prefix(e: crate::error::Error, name: &str) -> crate::error::Error {
    use crate::error::Error;
    match e {
        Error::Value { arg, problem } => Error::Value {
            arg,
            problem: format!("obstacle '{name}': {problem}"),
        },
        Error::Shape { arg, expected, got } => Error::Shape {
            arg,
            expected: format!("{expected} (obstacle '{name}')"),
            got,
        },
        other => other,
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyCollisionScene>()?;
    // The planner keeps its margin at the waypoints and at k / SEGMENT_SUBSTEPS
    // of every segment: what `clearance` checks by default.
    m.add("SEGMENT_SUBSTEPS", crate::planner::SEGMENT_SUBSTEPS)?;
    Ok(())
}
