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
//!   waypoints (T x T), h = A^-1 e_index scaled to ||h|| = sqrt(T).
//!
//! R and A are the same pentadiagonal matrix (1, -4, 6, -4, 1) of their size,
//! so both are factorised once as a banded Cholesky: O(T) memory and time, and
//! each shape is an O(T) solve. (A dense T x T factor took 200 MB and 15 s
//! at T = 5000.)

use crate::error::{check_finite, Error, Num, Result};
use crate::limits::MAX_WAYPOINTS;
use crate::trajectory::{Trajectory, MAX_JOINT_VALUE};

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

/// Cholesky factor L (R = L L^T) of the n x n matrix K^T K, K the (n+2) x n
/// second-difference matrix: L is lower triangular with three diagonals.
#[derive(Debug, Clone)]
struct BandedCholesky {
    /// L[i][i], L[i][i-1], L[i][i-2] (the last two 0 where they do not exist).
    diag: Vec<f64>,
    sub1: Vec<f64>,
    sub2: Vec<f64>,
}

impl BandedCholesky {
    fn acceleration(n: usize) -> Self {
        // Rows of K^T K: 6 on the diagonal, -4 next to it, 1 two away.
        let (mut diag, mut sub1, mut sub2) = (vec![0.0f64; n], vec![0.0; n], vec![0.0; n]);
        for i in 0..n {
            if i >= 2 {
                sub2[i] = 1.0 / diag[i - 2];
            }
            if i >= 1 {
                let cross = if i >= 2 { sub2[i] * sub1[i - 1] } else { 0.0 };
                sub1[i] = (-4.0 - cross) / diag[i - 1];
            }
            let d = 6.0 - sub1[i] * sub1[i] - sub2[i] * sub2[i];
            debug_assert!(d > 0.0, "K^T K is positive definite");
            diag[i] = d.sqrt();
        }
        Self { diag, sub1, sub2 }
    }

    fn len(&self) -> usize {
        self.diag.len()
    }

    /// x with (K^T K) x = e_index.
    fn solve_unit(&self, index: usize) -> Vec<f64> {
        let n = self.len();
        // Forward: L y = e_index (y is zero before index).
        let mut x = vec![0.0; n];
        for i in index..n {
            let mut r = if i == index { 1.0 } else { 0.0 };
            if i >= 1 {
                r -= self.sub1[i] * x[i - 1];
            }
            if i >= 2 {
                r -= self.sub2[i] * x[i - 2];
            }
            x[i] = r / self.diag[i];
        }
        // Backward: L^T x = y.
        for i in (0..n).rev() {
            let mut r = x[i];
            if i + 1 < n {
                r -= self.sub1[i + 1] * x[i + 1];
            }
            if i + 2 < n {
                r -= self.sub2[i + 2] * x[i + 2];
            }
            x[i] = r / self.diag[i];
        }
        x
    }
}

#[derive(Debug, Clone)]
enum Form {
    /// Shape of the n-waypoint window, already scaled by mu.
    Window(Vec<f64>),
    /// Banded factor of the T x T matrix A.
    Whole(BandedCholesky),
}

#[derive(Debug, Clone)]
pub struct Deformation {
    n_waypoints: usize,
    mu: f64,
    form: Form,
}

fn scaled(h: Vec<f64>, n: usize, mu: f64) -> Vec<f64> {
    let norm = h.iter().map(|v| v * v).sum::<f64>().sqrt();
    let scale = mu * (n as f64).sqrt() / norm;
    h.iter().map(|v| v * scale).collect()
}

fn check_mu(mu: f64) -> Result<()> {
    check_finite("mu", &[mu])?;
    if mu <= 0.0 {
        return Err(Error::Value {
            arg: "mu",
            problem: format!("must be positive, got {}", Num(mu)),
        });
    }
    Ok(())
}

fn check_waypoints(n_waypoints: usize) -> Result<()> {
    if !(2..=MAX_WAYPOINTS).contains(&n_waypoints) {
        return Err(Error::Value {
            arg: "n_waypoints",
            problem: format!("must be between 2 and {MAX_WAYPOINTS}, got {n_waypoints}"),
        });
    }
    Ok(())
}

impl Deformation {
    /// Windowed form: the `window` waypoints after the correction move.
    pub fn windowed(n_waypoints: usize, mu: f64, window: usize) -> Result<Self> {
        check_mu(mu)?;
        check_waypoints(n_waypoints)?;
        if window == 0 || window > n_waypoints.saturating_sub(2) {
            return Err(Error::Value {
                arg: "window",
                problem: format!(
                    "must be between 1 and n_waypoints - 2 = {} (start and goal stay fixed), got {window}",
                    n_waypoints as i64 - 2
                ),
            });
        }
        let h = BandedCholesky::acceleration(window).solve_unit(0);
        Ok(Self {
            n_waypoints,
            mu,
            form: Form::Window(scaled(h, window, mu)),
        })
    }

    /// Whole-trajectory form: A is T x T, factorised once.
    pub fn whole(n_waypoints: usize, mu: f64) -> Result<Self> {
        check_mu(mu)?;
        check_waypoints(n_waypoints)?;
        Ok(Self {
            n_waypoints,
            mu,
            form: Form::Whole(BandedCholesky::acceleration(n_waypoints)),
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
            Form::Whole(chol) => Shape {
                first: 0,
                weights: scaled(chol.solve_unit(index), self.n_waypoints, self.mu),
            },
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
    use nalgebra::{DMatrix, DVector};

    /// R = K^T K for the (n+2) x n second-difference matrix K (columns 1, -2,
    /// 1), built densely from K itself: the independent truth for the banded
    /// factor.
    fn acceleration_matrix(n: usize) -> DMatrix<f64> {
        let mut k = DMatrix::<f64>::zeros(n + 2, n);
        for j in 0..n {
            k[(j, j)] = 1.0;
            k[(j + 1, j)] = -2.0;
            k[(j + 2, j)] = 1.0;
        }
        k.transpose() * k
    }

    #[test]
    fn the_banded_solve_matches_the_dense_one() {
        for n in [1, 2, 3, 7, 40] {
            let dense = acceleration_matrix(n).cholesky().unwrap();
            let banded = BandedCholesky::acceleration(n);
            for index in [0, n / 2, n - 1] {
                let mut e = DVector::zeros(n);
                e[index] = 1.0;
                let want = dense.solve(&e);
                let got = banded.solve_unit(index);
                for (a, b) in want.iter().zip(&got) {
                    assert!(
                        (a - b).abs() <= 1e-9 * want.amax(),
                        "n {n} index {index}: {a} vs {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_largest_deformation_is_cheap_and_solves_its_system() {
        let n = MAX_WAYPOINTS;
        let d = Deformation::whole(n, 0.05).unwrap();
        let h = d.shape(n / 3).unwrap().weights;
        assert!(h.iter().all(|v| v.is_finite()));
        // Backward stability: every row of A h is e_index up to rounding of
        // the row's terms (|A| |h| <= 16 max |h|); A is too ill-conditioned at
        // this size (cond ~ T^4) for a tighter forward check.
        let a_h = |i: usize| {
            let at = |j: isize| {
                if j < 0 || j >= n as isize {
                    0.0
                } else {
                    h[j as usize]
                }
            };
            let i = i as isize;
            at(i - 2) - 4.0 * at(i - 1) + 6.0 * at(i) - 4.0 * at(i + 1) + at(i + 2)
        };
        let scale = 16.0 * h.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(a_h(n / 3) > 1e3 * f64::EPSILON * scale, "the peak row stands out");
        for i in (0..n).filter(|i| *i != n / 3) {
            assert!(a_h(i).abs() < 1e3 * f64::EPSILON * scale, "row {i}: {}", a_h(i));
        }
        assert!(Deformation::whole(n + 1, 0.05).is_err());
        assert!(Deformation::windowed(usize::MAX, 0.05, usize::MAX - 2).is_err());
        assert!(Deformation::windowed(n, 0.05, n - 2).is_ok());
    }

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
