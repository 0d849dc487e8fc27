//! The simulated human's own optimal correction: the push that minimises its
//! true cost plus its effort (the exponent of the Boltzmann model, paper eq. 4),
//!
//!   u_H = argmin_u  theta*^T Phi_H(xi_R + deform(u, index)) + lambda ||u||^2,
//!
//! optionally restricted to a basis, u = B z (B is dof x k). With B = J_v(q)^T,
//! z is the Cartesian force the human applies at the end effector, so only
//! physical pushes are possible; without a basis (B = I) any joint torque is.
//!
//! Newton's method on z: the gradient B^T (dPhi_S/du)^T theta_S + 2 lambda B^T B z
//! is exact (from [`CorrectionProblem::evaluate`], which only recomputes the
//! waypoints the deformation moves); the Hessian is forward differences of that
//! gradient (k cheap evaluations), shifted Levenberg-style when it is not
//! positive definite, and a backtracking (Armijo) line search globalises the
//! steps. Features with a zero weight are never evaluated.

use crate::correction::CorrectionProblem;
use crate::deformation::Deformation;
use crate::error::{check_finite, Error, Num, Result};
use crate::features::FeatureSet;
use crate::interrupt;
use crate::limits::check_magnitude;
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, DVector};

/// How the solve ended. Only `Converged` is a minimiser; the others come with
/// the best z found so far so a caller can inspect it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HumanStatus {
    /// The gradient norm fell to `tolerance`.
    Converged,
    /// The iteration limit was hit first.
    MaxIterations,
    /// The line search could not decrease the cost (or the cost stopped being
    /// finite): the iterate is not a minimiser.
    Failed,
}

impl HumanStatus {
    pub fn as_str(&self) -> &'static str {
        match self {
            HumanStatus::Converged => "converged",
            HumanStatus::MaxIterations => "max_iterations",
            HumanStatus::Failed => "failed",
        }
    }
}

#[derive(Debug, Clone)]
pub struct HumanOptions {
    /// lambda, the weight of the effort ||u||^2; must be positive.
    pub effort: f64,
    pub max_iterations: usize,
    /// Converged when the norm of the gradient in z is at most this.
    pub tolerance: f64,
}

impl Default for HumanOptions {
    fn default() -> Self {
        Self {
            effort: 1.0,
            max_iterations: 100,
            tolerance: 1e-9,
        }
    }
}

#[derive(Debug, Clone)]
pub struct HumanCorrection {
    /// The joint torque u = B z (dof values).
    pub u: Vec<f64>,
    /// The coordinates in the basis (k values; equal to u without a basis).
    pub z: Vec<f64>,
    /// theta*^T Phi_H(xi + deform(u)) + lambda ||u||^2 at the returned z.
    pub cost: f64,
    /// k x k Hessian of the cost in z at the returned z (central differences
    /// of the exact gradient, symmetrised; not shifted, so it is what it is).
    pub hessian: DMatrix<f64>,
    pub status: HumanStatus,
    pub iterations: usize,
    /// Norm of the gradient in z at the returned z.
    pub gradient_norm: f64,
}

impl HumanCorrection {
    pub fn converged(&self) -> bool {
        self.status == HumanStatus::Converged
    }
    pub fn norm(&self) -> f64 {
        self.u.iter().map(|v| v * v).sum::<f64>().sqrt()
    }
}

/// The cost in z and its gradient.
struct Objective<'a> {
    /// None when every weight is zero: the cost is the effort alone.
    problem: Option<CorrectionProblem<'a>>,
    /// Weights of the features the problem evaluates (the non-zero ones).
    weights: Vec<f64>,
    basis: DMatrix<f64>,
    btb: DMatrix<f64>,
    effort: f64,
    phi: Vec<f64>,
    jac: DMatrix<f64>,
}

impl Objective<'_> {
    fn k(&self) -> usize {
        self.basis.ncols()
    }

    fn eval(&mut self, z: &DVector<f64>) -> (f64, DVector<f64>) {
        let btbz = &self.btb * z;
        let mut cost = self.effort * z.dot(&btbz);
        let mut grad = btbz * (2.0 * self.effort);
        if let Some(p) = self.problem.as_mut() {
            let u = &self.basis * z;
            p.evaluate(u.as_slice(), &mut self.phi, &mut self.jac);
            cost += self
                .weights
                .iter()
                .zip(&self.phi)
                .map(|(w, v)| w * v)
                .sum::<f64>();
            // (theta_S^T dPhi_S/du B)^T
            let dtheta = self.jac.tr_mul(&DVector::from_column_slice(&self.weights));
            grad += self.basis.tr_mul(&dtheta);
        }
        (cost, grad)
    }

    fn step(z: f64) -> f64 {
        1e-6 * (1.0 + z.abs())
    }

    /// Forward differences of the gradient, symmetrised.
    fn hessian_forward(&mut self, z: &DVector<f64>, g: &DVector<f64>) -> DMatrix<f64> {
        let k = self.k();
        let mut h = DMatrix::zeros(k, k);
        let mut zp = z.clone();
        for j in 0..k {
            let s = Self::step(z[j]);
            zp[j] = z[j] + s;
            let (_, gp) = self.eval(&zp);
            zp[j] = z[j];
            h.set_column(j, &((gp - g) / s));
        }
        (&h + h.transpose()) * 0.5
    }

    /// Central differences of the gradient, symmetrised (for the reported Hessian).
    fn hessian_central(&mut self, z: &DVector<f64>) -> DMatrix<f64> {
        let k = self.k();
        let mut h = DMatrix::zeros(k, k);
        let mut zp = z.clone();
        for j in 0..k {
            let s = Self::step(z[j]);
            zp[j] = z[j] + s;
            let (_, gp) = self.eval(&zp);
            zp[j] = z[j] - s;
            let (_, gm) = self.eval(&zp);
            zp[j] = z[j];
            h.set_column(j, &((gp - gm) / (2.0 * s)));
        }
        (&h + h.transpose()) * 0.5
    }
}

/// H + shift I, with the smallest shift (plus a margin) that makes it
/// positive definite: a Levenberg step between Newton and steepest descent.
fn positive_definite(h: DMatrix<f64>) -> Option<DMatrix<f64>> {
    let k = h.nrows();
    let eig = h.clone().symmetric_eigen();
    let (lo, hi) = eig
        .eigenvalues
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), &v| {
            (lo.min(v), hi.max(v.abs()))
        });
    if !lo.is_finite() || !hi.is_finite() {
        return None;
    }
    let margin = 1e-8 * hi.max(1e-12);
    if lo > margin {
        return Some(h);
    }
    Some(h + DMatrix::identity(k, k) * (margin - lo))
}

fn validate(
    fs: &FeatureSet,
    theta: &[f64],
    basis: Option<&DMatrix<f64>>,
    opts: &HumanOptions,
) -> Result<DMatrix<f64>> {
    let dof = fs.robot().dof();
    if theta.len() != fs.len() {
        return Err(Error::Shape {
            arg: "theta",
            expected: format!("{} weights (one per feature)", fs.len()),
            got: format!("{}", theta.len()),
        });
    }
    check_magnitude("theta", theta)?;
    crate::limits::at_most(
        "max_iterations",
        opts.max_iterations,
        crate::limits::MAX_ITERATIONS,
    )?;
    if !(opts.effort.is_finite() && opts.effort > 0.0) {
        return Err(Error::Value {
            arg: "effort",
            problem: format!("must be positive, got {}", Num(opts.effort)),
        });
    }
    check_magnitude("effort", &[opts.effort])?;
    if !(opts.tolerance.is_finite() && opts.tolerance > 0.0) {
        return Err(Error::Value {
            arg: "tolerance",
            problem: format!("must be positive, got {}", Num(opts.tolerance)),
        });
    }
    let Some(b) = basis else {
        return Ok(DMatrix::identity(dof, dof));
    };
    if b.nrows() != dof || b.ncols() == 0 {
        return Err(Error::Shape {
            arg: "basis",
            expected: format!("({dof}, k) with k >= 1 (one row per joint)"),
            got: format!("({}, {})", b.nrows(), b.ncols()),
        });
    }
    check_finite("basis", b.as_slice())?;
    // Full column rank, or the effort would not penalise every direction of z
    // and the minimiser (and its Hessian) would not be unique.
    let eig = b.tr_mul(b).symmetric_eigen().eigenvalues;
    let (lo, hi) = eig
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    if !(hi > 0.0 && lo > 1e-12 * hi) {
        return Err(Error::Value {
            arg: "basis",
            problem: format!("must have full column rank (B^T B eigenvalues from {lo:.3e} to {hi:.3e})"),
        });
    }
    Ok(b.clone())
}

/// The human's optimal push at waypoint `index` of `xi` under its own features
/// `fs` (at the true object positions) and weights `theta`; see the module doc.
pub fn human_correction(
    fs: &FeatureSet,
    theta: &[f64],
    xi: &Trajectory,
    deformation: &Deformation,
    index: usize,
    basis: Option<&DMatrix<f64>>,
    opts: &HumanOptions,
) -> Result<HumanCorrection> {
    let basis = validate(fs, theta, basis, opts)?;
    let dof = fs.robot().dof();
    let subset: Vec<usize> = (0..fs.len()).filter(|&i| theta[i] != 0.0).collect();
    let problem = if subset.is_empty() {
        fs.check_trajectory(xi)?;
        deformation.check_trajectory(xi)?;
        deformation.shape(index)?;
        None
    } else {
        Some(CorrectionProblem::new(fs, xi, deformation, index, &subset)?)
    };
    let m = subset.len();
    let mut obj = Objective {
        problem,
        weights: subset.iter().map(|&i| theta[i]).collect(),
        btb: basis.tr_mul(&basis),
        basis,
        effort: opts.effort,
        phi: vec![0.0; m],
        jac: DMatrix::zeros(m, dof),
    };
    let k = obj.k();

    let mut z = DVector::zeros(k);
    let (mut cost, mut grad) = obj.eval(&z);
    let mut iterations = 0;
    let status = loop {
        if !cost.is_finite() || grad.iter().any(|v| !v.is_finite()) {
            break HumanStatus::Failed;
        }
        if grad.norm() <= opts.tolerance {
            break HumanStatus::Converged;
        }
        if iterations >= opts.max_iterations || interrupt::requested() {
            break HumanStatus::MaxIterations;
        }
        iterations += 1;
        let h = obj.hessian_forward(&z, &grad);
        let Some(h) = positive_definite(h) else {
            break HumanStatus::Failed;
        };
        let Some(chol) = h.cholesky() else {
            break HumanStatus::Failed;
        };
        let d = -chol.solve(&grad);
        let slope = grad.dot(&d);
        // Near the optimum the predicted decrease drops below the rounding of
        // the cost; there a step is accepted if it does not raise the cost
        // beyond rounding and it shrinks the gradient.
        let negligible = -slope <= 1e-12 * (1.0 + cost.abs());
        let mut accepted = None;
        let mut a = 1.0;
        for _ in 0..50 {
            let zt = &z + &d * a;
            let (ct, gt) = obj.eval(&zt);
            let finite = ct.is_finite() && gt.iter().all(|v| v.is_finite());
            let armijo = ct <= cost + 1e-4 * a * slope;
            let tiny = negligible && ct <= cost + 1e-14 * (1.0 + cost.abs()) && gt.norm() < grad.norm();
            if finite && (armijo || tiny) {
                accepted = Some((zt, ct, gt));
                break;
            }
            a *= 0.5;
        }
        let Some((zt, ct, gt)) = accepted else {
            break HumanStatus::Failed;
        };
        z = zt;
        cost = ct;
        grad = gt;
    };
    let hessian = obj.hessian_central(&z);
    let u = &obj.basis * &z;
    interrupt::check()?;
    Ok(HumanCorrection {
        u: u.iter().copied().collect(),
        z: z.iter().copied().collect(),
        cost,
        hessian,
        status,
        iterations,
        gradient_norm: grad.norm(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Feature;
    use crate::test_support::{crossing_scene, lcg};

    /// The crossing scene plus efficiency, which is a segment feature.
    fn scene() -> (FeatureSet, Trajectory) {
        crossing_scene(vec![Feature::efficiency("efficiency", 1.0)], vec![])
    }

    /// The cost of a push u computed from scratch with the public API.
    fn cost_of(
        fs: &FeatureSet,
        theta: &[f64],
        xi: &Trajectory,
        d: &Deformation,
        i: usize,
        u: &[f64],
        lam: f64,
    ) -> f64 {
        let xi_h = d.apply(xi, u, i).unwrap();
        let phi = fs.phi(&xi_h).unwrap();
        theta.iter().zip(&phi).map(|(a, b)| a * b).sum::<f64>() + lam * u.iter().map(|v| v * v).sum::<f64>()
    }

    fn force_basis(fs: &FeatureSet, q: &[f64]) -> DMatrix<f64> {
        let j = fs.robot().jacobian(q).unwrap();
        j.rows(0, 3).transpose()
    }

    #[test]
    fn solution_is_stationary_and_no_worse_than_zero_or_nearby_pushes() {
        let (fs, xi) = scene();
        let theta = [1.0, 0.5, 0.3];
        let lam = 0.5;
        let opts = HumanOptions {
            effort: lam,
            ..Default::default()
        };
        for d in [
            Deformation::windowed(20, 0.05, 5).unwrap(),
            Deformation::whole(20, 0.02).unwrap(),
        ] {
            let c = human_correction(&fs, &theta, &xi, &d, 6, None, &opts).unwrap();
            assert_eq!(c.status, HumanStatus::Converged, "{c:?}");
            assert!(c.gradient_norm <= 1e-9);
            assert!(c.norm() > 1e-3, "a real push: {c:?}");
            assert_eq!(c.u, c.z);
            let f = |u: &[f64]| cost_of(&fs, &theta, &xi, &d, 6, u, lam);
            assert!((c.cost - f(&c.u)).abs() < 1e-12 * (1.0 + c.cost.abs()));
            // Independent stationarity check: central differences of the cost.
            for j in 0..7 {
                let s = 1e-5;
                let (mut up, mut um) = (c.u.clone(), c.u.clone());
                up[j] += s;
                um[j] -= s;
                let g = (f(&up) - f(&um)) / (2.0 * s);
                assert!(g.abs() < 1e-6, "d cost / d u_{j} = {g:e}");
            }
            assert!(c.cost <= f(&[0.0; 7]));
            let mut seed = 7;
            for scale in [1e-3, 1e-2, 1e-1] {
                for _ in 0..10 {
                    let u: Vec<f64> =
                        c.u.iter()
                            .map(|v| v + scale * (2.0 * lcg(&mut seed) - 1.0))
                            .collect();
                    assert!(c.cost <= f(&u) + 1e-14, "a perturbation of {scale} is cheaper");
                }
            }
            // The reported Hessian matches second differences of the cost and is PD.
            let s = 1e-4;
            for j in 0..7 {
                let (mut up, mut um) = (c.u.clone(), c.u.clone());
                up[j] += s;
                um[j] -= s;
                let hjj = (f(&up) - 2.0 * f(&c.u) + f(&um)) / (s * s);
                assert!(
                    (hjj - c.hessian[(j, j)]).abs() < 1e-3 * (1.0 + hjj.abs()),
                    "H_{j}{j}"
                );
            }
            assert!(c.hessian.clone().cholesky().is_some());
        }
    }

    #[test]
    fn a_proximity_push_moves_the_trajectory_away_from_the_object() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let theta = [1.0, 0.0, 0.0];
        let opts = HumanOptions {
            effort: 0.1,
            ..Default::default()
        };
        let c = human_correction(&fs, &theta, &xi, &d, 5, None, &opts).unwrap();
        assert!(c.converged(), "{c:?}");
        let xi_h = d.apply(&xi, &c.u, 5).unwrap();
        assert!(fs.phi(&xi_h).unwrap()[0] < fs.phi(&xi).unwrap()[0] - 0.05);
        let laptop = fs.objects()[0];
        let closest = |x: &Trajectory| {
            x.waypoints()
                .map(|q| (fs.robot().ee_pose(q).unwrap().translation.vector - laptop).norm())
                .fold(f64::INFINITY, f64::min)
        };
        assert!(
            closest(&xi_h) > closest(&xi) + 0.005,
            "{} vs {}",
            closest(&xi_h),
            closest(&xi)
        );
    }

    #[test]
    fn more_effort_means_a_smaller_push() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let theta = [1.0, 0.5, 0.0];
        let mut last = f64::INFINITY;
        for effort in [0.2, 0.5, 1.0, 3.0, 10.0] {
            let opts = HumanOptions {
                effort,
                ..Default::default()
            };
            let c = human_correction(&fs, &theta, &xi, &d, 6, None, &opts).unwrap();
            assert!(c.converged(), "{c:?}");
            assert!(
                c.norm() < last,
                "effort {effort}: ||u|| {} after {last}",
                c.norm()
            );
            last = c.norm();
        }
    }

    #[test]
    fn zero_weights_mean_no_push() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let opts = HumanOptions {
            effort: 2.0,
            ..Default::default()
        };
        let c = human_correction(&fs, &[0.0; 3], &xi, &d, 6, None, &opts).unwrap();
        assert_eq!(c.status, HumanStatus::Converged);
        assert_eq!(c.u, vec![0.0; 7]);
        assert_eq!(c.iterations, 0);
        assert_eq!(c.cost, 0.0);
        assert!((&c.hessian - DMatrix::<f64>::identity(7, 7) * 4.0).amax() < 1e-9);
        // Zero weights still validate the index.
        assert!(human_correction(&fs, &[0.0; 3], &xi, &d, 14, None, &opts).is_err());
    }

    #[test]
    fn a_force_push_lies_in_the_column_space_of_the_basis() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let theta = [1.0, 0.5, 0.0];
        let b = force_basis(&fs, xi.waypoint(6));
        let opts = HumanOptions {
            effort: 0.5,
            ..Default::default()
        };
        let c = human_correction(&fs, &theta, &xi, &d, 6, Some(&b), &opts).unwrap();
        assert!(c.converged(), "{c:?}");
        assert_eq!(c.z.len(), 3);
        assert_eq!(c.hessian.shape(), (3, 3));
        let bz = &b * DVector::from_column_slice(&c.z);
        for (a, e) in c.u.iter().zip(bz.iter()) {
            assert!((a - e).abs() < 1e-12);
        }
        // Stationary in z (not in u): check through the public API.
        let f = |z: &[f64]| {
            let u = &b * DVector::from_column_slice(z);
            cost_of(&fs, &theta, &xi, &d, 6, u.as_slice(), 0.5)
        };
        for j in 0..3 {
            let s = 1e-5;
            let (mut zp, mut zm) = (c.z.clone(), c.z.clone());
            zp[j] += s;
            zm[j] -= s;
            assert!(((f(&zp) - f(&zm)) / (2.0 * s)).abs() < 1e-6);
        }
        // Any joint torque can do at least as well as a force push.
        let free = human_correction(&fs, &theta, &xi, &d, 6, None, &opts).unwrap();
        assert!(free.cost <= c.cost + 1e-12);
        assert!(c.cost < f(&[0.0; 3]));
    }

    #[test]
    fn statuses_are_honest() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let theta = [1.0, 0.5, 0.0];
        let opts = HumanOptions {
            max_iterations: 0,
            ..Default::default()
        };
        let c = human_correction(&fs, &theta, &xi, &d, 6, None, &opts).unwrap();
        assert_eq!(c.status, HumanStatus::MaxIterations);
        assert_eq!(c.u, vec![0.0; 7]);
        assert!(c.gradient_norm > 1e-9);
        assert_eq!(HumanStatus::Failed.as_str(), "failed");
    }

    #[test]
    fn bad_input_is_an_error() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let o = HumanOptions::default();
        let th = [1.0, 0.0, 0.0];
        let hc = |theta: &[f64],
                  xi: &Trajectory,
                  d: &Deformation,
                  i,
                  b: Option<&DMatrix<f64>>,
                  o: &HumanOptions| { human_correction(&fs, theta, xi, d, i, b, o) };
        assert!(matches!(
            hc(&[1.0], &xi, &d, 6, None, &o),
            Err(Error::Shape { arg: "theta", .. })
        ));
        assert!(matches!(
            hc(&[f64::NAN, 0.0, 0.0], &xi, &d, 6, None, &o),
            Err(Error::NonFinite { arg: "theta" })
        ));
        for effort in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let bad = HumanOptions {
                effort,
                ..Default::default()
            };
            assert!(matches!(
                hc(&th, &xi, &d, 6, None, &bad),
                Err(Error::Value { arg: "effort", .. })
            ));
        }
        let bad = HumanOptions {
            tolerance: 0.0,
            ..Default::default()
        };
        assert!(hc(&th, &xi, &d, 6, None, &bad).is_err());
        assert!(matches!(
            hc(&th, &xi, &d, 14, None, &o),
            Err(Error::Value { arg: "index", .. })
        ));
        let d10 = Deformation::windowed(10, 0.05, 5).unwrap();
        assert!(hc(&th, &xi, &d10, 1, None, &o).is_err());
        let short = DMatrix::from_element(6, 3, 1.0);
        assert!(matches!(
            hc(&th, &xi, &d, 6, Some(&short), &o),
            Err(Error::Shape { arg: "basis", .. })
        ));
        let empty = DMatrix::<f64>::zeros(7, 0);
        assert!(hc(&th, &xi, &d, 6, Some(&empty), &o).is_err());
        let mut b = force_basis(&fs, xi.waypoint(6));
        b.column_mut(2).fill(0.0);
        assert!(matches!(
            hc(&th, &xi, &d, 6, Some(&b), &o),
            Err(Error::Value { arg: "basis", .. })
        ));
        b[(0, 2)] = f64::NAN;
        assert!(matches!(
            hc(&th, &xi, &d, 6, Some(&b), &o),
            Err(Error::NonFinite { arg: "basis" })
        ));
    }
}
