//! The deformation model of Bajcsy et al. (2017): a push u_H (one value per
//! joint) at waypoint `index` bends the trajectory as xi_H = xi_R + mu A^-1 U_H.
//!
//! Both forms move joint j of waypoint t by `mu * h_t * u_j`, with one shape
//! vector h per correction index, so a deformation is linear and separable
//! per joint. That is what makes the optimal-correction solve cheap.
//!
//! * Windowed (what real robots used): the `window` waypoints right after the
//!   correction move along H = R^-1 e_1, R = K^T K with K the (n+2) x n
//!   second-difference matrix, scaled to ||H|| = sqrt(n). Start and goal never
//!   move, so a window must end before the goal.
//! * Whole trajectory (the paper's general form): A = K^T K over all T
//!   waypoints (T x T), h = A^-1 e_index scaled to ||h|| = sqrt(T). A is
//!   factorised once (Cholesky) at construction and each shape is a solve.

use crate::error::{check_finite, Error, Result};
use crate::trajectory::{Trajectory, MAX_JOINT_VALUE};
use nalgebra::{Cholesky, DMatrix, DVector, Dyn};

/// Which waypoints a correction moves, and by how much per unit of u
/// (mu already folded in): waypoint `first + k` moves by `weights[k] * u`.
#[derive(Debug, Clone, PartialEq)]
pub struct Shape {
    pub first: usize,
    pub weights: Vec<f64>,
}

impl Shape {
    /// Indices of the moved waypoints.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.first..self.first + self.weights.len()
    }
}

#[derive(Debug, Clone)]
enum Form {
    /// Shape of the n-waypoint window, already scaled by mu.
    Window(Vec<f64>),
    /// Cholesky factor of the T x T matrix A.
    Whole(Cholesky<f64, Dyn>),
}

/// The whole-trajectory form holds a dense T x T factor; beyond this it is
/// not what anyone means (use the windowed form).
pub const MAX_WHOLE_WAYPOINTS: usize = 5000;

#[derive(Debug, Clone)]
pub struct Deformation {
    n_waypoints: usize,
    mu: f64,
    form: Form,
}

/// R = K^T K for the (n+2) x n second-difference matrix K (columns 1, -2, 1),
/// built from K itself so there is no hand-derived stencil to get wrong.
fn acceleration_matrix(n: usize) -> DMatrix<f64> {
    let mut k = DMatrix::<f64>::zeros(n + 2, n);
    for j in 0..n {
        k[(j, j)] = 1.0;
        k[(j + 1, j)] = -2.0;
        k[(j + 2, j)] = 1.0;
    }
    k.transpose() * k
}

fn scaled(h: DVector<f64>, n: usize, mu: f64) -> Vec<f64> {
    let scale = mu * (n as f64).sqrt() / h.norm();
    h.iter().map(|v| v * scale).collect()
}

fn check_mu(mu: f64) -> Result<()> {
    check_finite("mu", &[mu])?;
    if mu <= 0.0 {
        return Err(Error::Value {
            arg: "mu",
            problem: format!("must be positive, got {mu}"),
        });
    }
    Ok(())
}

impl Deformation {
    /// Windowed form: the `window` waypoints after the correction move.
    pub fn windowed(n_waypoints: usize, mu: f64, window: usize) -> Result<Self> {
        check_mu(mu)?;
        if window == 0 || window > n_waypoints.saturating_sub(2) {
            return Err(Error::Value {
                arg: "window",
                problem: format!(
                    "must be between 1 and n_waypoints - 2 = {} (start and goal stay fixed), got {window}",
                    n_waypoints as i64 - 2
                ),
            });
        }
        let r = acceleration_matrix(window);
        let mut e1 = DVector::zeros(window);
        e1[0] = 1.0;
        let h = r
            .cholesky()
            .expect("K^T K of a full-column-rank K is positive definite")
            .solve(&e1);
        Ok(Self {
            n_waypoints,
            mu,
            form: Form::Window(scaled(h, window, mu)),
        })
    }

    /// Whole-trajectory form: A is T x T, factorised once.
    pub fn whole(n_waypoints: usize, mu: f64) -> Result<Self> {
        check_mu(mu)?;
        if !(2..=MAX_WHOLE_WAYPOINTS).contains(&n_waypoints) {
            return Err(Error::Value {
                arg: "n_waypoints",
                problem: format!(
                    "must be between 2 and {MAX_WHOLE_WAYPOINTS} for the whole-trajectory form \
                     (it factorises a dense T x T matrix), got {n_waypoints}"
                ),
            });
        }
        let chol = acceleration_matrix(n_waypoints)
            .cholesky()
            .expect("K^T K of a full-column-rank K is positive definite");
        Ok(Self {
            n_waypoints,
            mu,
            form: Form::Whole(chol),
        })
    }

    pub fn n_waypoints(&self) -> usize {
        self.n_waypoints
    }

    pub fn mu(&self) -> f64 {
        self.mu
    }

    /// Window length, or None for the whole-trajectory form.
    pub fn window(&self) -> Option<usize> {
        match &self.form {
            Form::Window(h) => Some(h.len()),
            Form::Whole(_) => None,
        }
    }

    /// The largest correction index this deformation accepts.
    pub fn last_index(&self) -> usize {
        match &self.form {
            Form::Window(h) => self.n_waypoints - 2 - h.len(),
            Form::Whole(_) => self.n_waypoints - 1,
        }
    }

    /// The shape of a correction applied at waypoint `index`.
    pub fn shape(&self, index: usize) -> Result<Shape> {
        if index > self.last_index() {
            let why = match &self.form {
                Form::Window(h) => format!(
                    "a {}-waypoint window after waypoint {index} would reach the goal (waypoint {}); \
                     the last usable index is {}",
                    h.len(),
                    self.n_waypoints - 1,
                    self.last_index()
                ),
                Form::Whole(_) => format!("must be below n_waypoints = {}", self.n_waypoints),
            };
            return Err(Error::Value {
                arg: "index",
                problem: why,
            });
        }
        Ok(match &self.form {
            Form::Window(h) => Shape {
                first: index + 1,
                weights: h.clone(),
            },
            Form::Whole(chol) => {
                let mut e = DVector::zeros(self.n_waypoints);
                e[index] = 1.0;
                Shape {
                    first: 0,
                    weights: scaled(chol.solve(&e), self.n_waypoints, self.mu),
                }
            }
        })
    }

    /// xi + mu A^-1 U_H for a correction `u` (one value per joint) at `index`.
    pub fn apply(&self, xi: &Trajectory, u: &[f64], index: usize) -> Result<Trajectory> {
        self.check_trajectory(xi)?;
        let mut out = xi.clone();
        match &self.form {
            // The window's weights are used in place, not copied into a Shape.
            Form::Window(h) if index <= self.last_index() => add_weights(&mut out, index + 1, h, u)?,
            _ => apply_shape(&mut out, &self.shape(index)?, u)?,
        }
        Ok(out)
    }

    /// Fail unless `xi` has the number of waypoints this deformation was built for.
    pub fn check_trajectory(&self, xi: &Trajectory) -> Result<()> {
        if xi.n_waypoints() != self.n_waypoints {
            return Err(Error::Shape {
                arg: "xi",
                expected: format!("{} waypoints (as the Deformation)", self.n_waypoints),
                got: format!("{}", xi.n_waypoints()),
            });
        }
        Ok(())
    }
}

/// Add `shape * u` to `xi` in place.
pub fn apply_shape(xi: &mut Trajectory, shape: &Shape, u: &[f64]) -> Result<()> {
    add_weights(xi, shape.first, &shape.weights, u)
}

/// Waypoint `first + k` of `xi` moves by `weights[k] * u`.
fn add_weights(xi: &mut Trajectory, first: usize, weights: &[f64], u: &[f64]) -> Result<()> {
    if u.len() != xi.dof() {
        return Err(Error::Shape {
            arg: "u",
            expected: format!("{} values (one per joint)", xi.dof()),
            got: format!("{}", u.len()),
        });
    }
    check_finite("u", u)?;
    for (k, w) in weights.iter().enumerate() {
        for (q, du) in xi.waypoint_mut(first + k).iter_mut().zip(u) {
            *q += w * du;
            if !q.is_finite() || q.abs() > MAX_JOINT_VALUE {
                return Err(Error::Value {
                    arg: "u",
                    problem: format!(
                        "the deformed trajectory leaves +-{MAX_JOINT_VALUE:e} (the push is far too large)"
                    ),
                });
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_shape_solves_the_acceleration_system_and_has_norm_sqrt_n() {
        let d = Deformation::windowed(20, 1.0, 5).unwrap();
        let s = d.shape(3).unwrap();
        assert_eq!(s.range(), 4..9);
        let h = DVector::from_vec(s.weights.clone());
        assert!((h.norm() - 5f64.sqrt()).abs() < 1e-12);
        // R h must be a multiple of e_1: the defining property of H = R^-1 e_1.
        let rh = acceleration_matrix(5) * &h;
        assert!(rh[0] > 0.0);
        for i in 1..5 {
            assert!(rh[i].abs() < 1e-12, "R h = {rh}");
        }
    }

    #[test]
    fn mu_scales_linearly() {
        let a = Deformation::windowed(20, 1.0, 5).unwrap().shape(0).unwrap();
        let b = Deformation::windowed(20, 0.1, 5).unwrap().shape(0).unwrap();
        for (x, y) in a.weights.iter().zip(&b.weights) {
            assert!((0.1 * x - y).abs() < 1e-15);
        }
    }

    #[test]
    fn whole_shape_is_the_index_column_of_a_inverse() {
        let t = 12;
        let d = Deformation::whole(t, 0.5).unwrap();
        let s = d.shape(4).unwrap();
        assert_eq!(s.range(), 0..t);
        let h = DVector::from_vec(s.weights);
        assert!((h.norm() - 0.5 * (t as f64).sqrt()).abs() < 1e-12);
        let ah = acceleration_matrix(t) * h;
        let peak = ah[4];
        for i in 0..t {
            if i != 4 {
                assert!(ah[i].abs() < 1e-10 * peak.abs());
            }
        }
        // Linear in u and independent per joint.
        let xi = Trajectory::new(t, 2, vec![0.0; 2 * t]).unwrap();
        let a = d.apply(&xi, &[1.0, 0.0], 4).unwrap();
        let b = d.apply(&xi, &[2.0, -3.0], 4).unwrap();
        for k in 0..t {
            assert!((b.waypoint(k)[0] - 2.0 * a.waypoint(k)[0]).abs() < 1e-12);
            assert!((b.waypoint(k)[1] + 3.0 * a.waypoint(k)[0]).abs() < 1e-12);
        }
    }

    #[test]
    fn windowed_apply_moves_only_the_window() {
        let t = 10;
        let d = Deformation::windowed(t, 1.0, 3).unwrap();
        let xi = Trajectory::straight_line(&[0.0, 1.0], &[1.0, 2.0], t).unwrap();
        let out = d.apply(&xi, &[1.0, 1.0], 2).unwrap();
        for k in 0..t {
            let moved = out.waypoint(k) != xi.waypoint(k);
            assert_eq!(moved, (3..6).contains(&k), "waypoint {k}");
        }
    }

    #[test]
    fn bad_arguments_are_errors() {
        assert!(Deformation::windowed(20, 0.0, 5).is_err());
        assert!(Deformation::windowed(20, f64::NAN, 5).is_err());
        assert!(Deformation::windowed(6, 1.0, 5).is_err());
        assert!(Deformation::windowed(20, 1.0, 0).is_err());
        let d = Deformation::windowed(20, 1.0, 5).unwrap();
        assert_eq!(d.last_index(), 13);
        assert!(d.shape(13).is_ok());
        assert!(matches!(d.shape(14), Err(Error::Value { arg: "index", .. })));
        let xi = Trajectory::new(19, 1, vec![0.0; 19]).unwrap();
        assert!(d.apply(&xi, &[1.0], 0).is_err());
        let xi = Trajectory::new(20, 2, vec![0.0; 40]).unwrap();
        assert!(d.apply(&xi, &[1.0], 0).is_err());
        assert!(d.apply(&xi, &[1.0, f64::NAN], 0).is_err());
    }
}
