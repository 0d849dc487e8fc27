//! Bindings of stage 1 and 3: the arm (`Robot`: FK, Jacobian, IK) and the
//! deformation `Deformation` (xi_H = xi_R + mu A^-1 U_H).

use crate::deformation;
use crate::kinematics::{self, IkOptions};
use crate::python::convert::{
    array, error_class, matrix_to_array2, native, to_array2, vector, OrRaise, LONG_ITERATIONS,
};
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, Rotation3, Vector3};
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;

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
