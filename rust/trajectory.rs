//! A trajectory: T waypoints of an n-joint arm, stored row-major (waypoint after
//! waypoint) so a waypoint is a contiguous slice, matching a numpy (T, n) array.

use crate::error::{check_finite, Error, Result};
use crate::limits::{at_most, MAX_JOINTS, MAX_WAYPOINTS};

/// Joint values beyond this are not angles or lengths of any arm; refusing
/// them keeps every later sum and square far from overflow.
pub const MAX_JOINT_VALUE: f64 = 1e6;

/// Fail unless (n_waypoints, dof) is within the documented bounds, so the
/// product is small and never wraps.
fn check_size(n_waypoints: usize, dof: usize) -> Result<()> {
    at_most("n_waypoints", n_waypoints, MAX_WAYPOINTS)?;
    at_most("dof", dof, MAX_JOINTS)
}

#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    dof: usize,
    data: Vec<f64>,
}

impl Trajectory {
    /// Build from row-major data of `n_waypoints * dof` values.
    pub fn new(n_waypoints: usize, dof: usize, data: Vec<f64>) -> Result<Self> {
        if n_waypoints < 2 || dof == 0 {
            return Err(Error::Shape {
                arg: "xi",
                expected: "at least 2 waypoints of at least 1 joint".into(),
                got: format!("({n_waypoints}, {dof})"),
            });
        }
        check_size(n_waypoints, dof)?;
        if data.len() != n_waypoints * dof {
            return Err(Error::Shape {
                arg: "xi",
                expected: format!("{} values for ({n_waypoints}, {dof})", n_waypoints * dof),
                got: format!("{}", data.len()),
            });
        }
        check_finite("xi", &data)?;
        if let Some(v) = data.iter().find(|v| v.abs() > MAX_JOINT_VALUE) {
            return Err(Error::Value {
                arg: "xi",
                problem: format!("joint value {v:e} is beyond +-{MAX_JOINT_VALUE:e}"),
            });
        }
        Ok(Self { dof, data })
    }

    /// Waypoints evenly spaced on the joint-space line from `start` to `goal`.
    pub fn straight_line(start: &[f64], goal: &[f64], n_waypoints: usize) -> Result<Self> {
        if start.len() != goal.len() {
            return Err(Error::Shape {
                arg: "goal",
                expected: format!("{} joints like start", start.len()),
                got: format!("{}", goal.len()),
            });
        }
        let dof = start.len();
        check_size(n_waypoints, dof)?;
        let mut data = Vec::with_capacity(n_waypoints * dof);
        for t in 0..n_waypoints {
            let s = t as f64 / (n_waypoints.max(2) - 1) as f64;
            data.extend(start.iter().zip(goal).map(|(a, b)| a + s * (b - a)));
        }
        Self::new(n_waypoints, dof, data)
    }

    pub fn n_waypoints(&self) -> usize {
        self.data.len() / self.dof
    }

    pub fn dof(&self) -> usize {
        self.dof
    }

    pub fn waypoint(&self, t: usize) -> &[f64] {
        &self.data[t * self.dof..(t + 1) * self.dof]
    }

    pub fn waypoint_mut(&mut self, t: usize) -> &mut [f64] {
        &mut self.data[t * self.dof..(t + 1) * self.dof]
    }

    pub fn waypoints(&self) -> std::slice::ChunksExact<'_, f64> {
        self.data.chunks_exact(self.dof)
    }

    /// All values, row-major.
    pub fn as_slice(&self) -> &[f64] {
        &self.data
    }

    pub fn as_mut_slice(&mut self) -> &mut [f64] {
        &mut self.data
    }

    pub fn into_vec(self) -> Vec<f64> {
        self.data
    }
}
