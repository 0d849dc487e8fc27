//! The optimal correction of the paper's eq. (5) and (13):
//!
//!   u* = argmin ||u||^2  s.t.  Phi_S(xi_base + deform(u, index)) = target
//!
//! for any subset S of features. With equalities only, a feasible-path
//! trust-region method: a restoration phase (Newton or Gauss-Newton steps on
//! ||g||^2 in the row space of J) until the targets are met, then steps along
//! the null space of J on the Lagrangian's quadratic model, each projected
//! back onto the constraints and accepted only if ||u|| shrank. From a
//! feasible start (the human's own push) the answer is thus never longer than
//! the start. A stationary least-squares fit that misses the targets is
//! `Infeasible`. From a given start that misses the targets (Algorithm 2's
//! shifted ones), Newton's method on the KKT conditions is tried first (from
//! the start's linearisation, then from 0's) and kept only when its answer
//! passes the same tests and is no longer than the start; the trust-region
//! method runs otherwise, with its whole `max_iterations` (Newton's steps
//! come on top: sharing the budget cost 18 of 6,306 such problems of the
//! reliability sweep that the trust region alone solves).
//! With a bound on ||u|| or the joint limits of the deformed
//! trajectory, the free solve is tried first (a free local minimum inside the
//! bounds is a bounded one); otherwise each step is a small QP solved by
//! Clarabel, globalised by a backtracking line search on the l1 merit
//! ||u||^2 + rho ||g||_1.
//!
//! Only the waypoints the deformation moves change with u, so the features of
//! every other waypoint are summed once, up front.
//!
//! Stage 4 of the pipeline (with [`crate::confidence`]): `problem` is
//! Phi_S(u) and the solve's entry, `equality` the trust-region method,
//! `bounded` the QP-step SQP; this file holds the options, the results,
//! the one-shot functions and `explain_push`.

mod bounded;
mod equality;
mod problem;

pub use problem::CorrectionProblem;

use crate::deformation::Deformation;
use crate::error::{Error, Num, Result};
use crate::features::FeatureSet;
use crate::limits::{at_most, MAX_ITERATIONS, MAX_MAGNITUDE};
use crate::trajectory::Trajectory;
use nalgebra::{DMatrix, DVector};

/// How a solve ended. Only `Converged` is an answer; every other status comes
/// with the best `u` found so that a caller can inspect it, never use it blindly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Constraints met to `tolerance` and the step has vanished (KKT point).
    Converged,
    /// The least-squares fit of the targets (within bounds) stopped at a
    /// nonzero residual; `u` is that fit. The search is local: from 0 with
    /// nearly dependent or more features than joints, a reachable target can
    /// end here too (benches/README.md, the reliability sweep). A solve that
    /// met the targets at some iterate never says it.
    Infeasible,
    /// The iteration limit was hit before convergence.
    MaxIterations,
    /// A feature's gradient vanishes along the moved waypoints while its target
    /// is not met: no correction at this index can change it.
    Degenerate,
}

impl Status {
    pub fn as_str(&self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::Infeasible => "infeasible",
            Status::MaxIterations => "max_iterations",
            Status::Degenerate => "degenerate",
        }
    }
}

#[derive(Debug, Clone)]
pub struct CorrectionOptions {
    /// Iterations of the trust-region method. From a start that misses the
    /// targets, Newton's method on the KKT conditions takes at most 2 x 6
    /// steps before it; `Correction::iterations` counts both.
    pub max_iterations: usize,
    /// Largest allowed |Phi_S_i - target_i| at a solution.
    pub tolerance: f64,
    /// A feature whose gradient norm (w.r.t. u) is below this counts as flat.
    pub gradient_tolerance: f64,
    /// Optional bound ||u|| <= u_norm_max (solved with Clarabel).
    pub u_norm_max: Option<f64>,
    /// Keep the deformed trajectory inside the robot's joint limits (Clarabel).
    pub joint_limits: bool,
}

impl Default for CorrectionOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            tolerance: 1e-10,
            gradient_tolerance: 1e-12,
            u_norm_max: None,
            joint_limits: false,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Correction {
    pub u: Vec<f64>,
    pub status: Status,
    pub iterations: usize,
    /// max_i |Phi_S_i(xi_base + deform(u)) - target_i| at the returned u.
    pub residual: f64,
}

impl Correction {
    pub fn converged(&self) -> bool {
        self.status == Status::Converged
    }
    pub fn norm(&self) -> f64 {
        self.u.iter().map(|v| v * v).sum::<f64>().sqrt()
    }
}

/// Feasible iterations without a decrease of ||u||^2 by more than
/// [`STALL_SHARE`] after which a point is accepted as the (nonsmooth) minimum.
const STALL_ITERATIONS: usize = 5;

/// A decrease of ||u||^2 smaller than this share of it is no progress for
/// [`StallWatch`]: far below what any reader of u* resolves (beta-hat and
/// the explained share change by about as much), and a kinked feature's
/// iterates can crawl along a kink by such steps for dozens of iterations
/// (a learned feature's u* in `missing_feature`: ||u|| 12.799222 at
/// iteration 10, 12.799210 at 60).
const STALL_SHARE: f64 = 1e-8;

/// Features with kinks (a learned network's LeakyReLU units, its [0, 1]
/// clamp) have no smooth KKT point: a feasible iterate whose ||u||^2 has not
/// shrunk by more than [`STALL_SHARE`] for [`STALL_ITERATIONS`] feasible
/// iterations is the answer.
#[derive(Debug)]
struct StallWatch {
    count: usize,
    best_norm2: f64,
}

impl Default for StallWatch {
    fn default() -> Self {
        Self {
            count: 0,
            best_norm2: f64::INFINITY,
        }
    }
}

impl StallWatch {
    /// Record an iterate (`feasible`, `norm2` = ||u||^2); true once it has stalled.
    fn stalled(&mut self, feasible: bool, norm2: f64) -> bool {
        if !feasible {
            self.count = 0;
            return false;
        }
        if norm2 < self.best_norm2 * (1.0 - STALL_SHARE) {
            self.count = 0;
            self.best_norm2 = norm2;
        } else {
            self.count += 1;
        }
        self.count >= STALL_ITERATIONS
    }
}

/// Per-constraint weights (multipliers, predicted residuals) from values of
/// the active rows: `value(a)` at active row a's constraint, 0 elsewhere.
fn spread(m: usize, active: &[usize], value: impl Fn(usize) -> f64) -> Vec<f64> {
    let mut out = vec![0.0; m];
    for (a, &k) in active.iter().enumerate() {
        out[k] = value(a);
    }
    out
}

/// The constraint rows u can move (gradient norm above the tolerance), and
/// the status of stopping now: `Degenerate` when a flat row's target is unmet.
fn active_rows(jac: &DMatrix<f64>, g: &DVector<f64>, opts: &CorrectionOptions) -> (Vec<usize>, Status) {
    let active: Vec<usize> = (0..g.len())
        .filter(|&k| jac.row(k).norm() > opts.gradient_tolerance)
        .collect();
    let flat_unmet = (0..g.len()).any(|k| !active.contains(&k) && g[k].abs() > opts.tolerance);
    let met = if flat_unmet {
        Status::Degenerate
    } else {
        Status::Converged
    };
    (active, met)
}

fn validate_options(opts: &CorrectionOptions) -> Result<()> {
    let bad = |arg, problem: String| Err(Error::Value { arg, problem });
    if !(opts.tolerance.is_finite() && opts.tolerance > 0.0) {
        return bad(
            "tolerance",
            format!("must be positive, got {}", Num(opts.tolerance)),
        );
    }
    if !(opts.gradient_tolerance.is_finite() && opts.gradient_tolerance >= 0.0) {
        return bad(
            "gradient_tolerance",
            format!("must be non-negative, got {}", Num(opts.gradient_tolerance)),
        );
    }
    if let Some(r) = opts.u_norm_max {
        if !(r.is_finite() && r > 0.0) {
            return bad("u_norm_max", format!("must be positive, got {}", Num(r)));
        }
        if r > MAX_MAGNITUDE {
            return bad(
                "u_norm_max",
                format!("must be at most {MAX_MAGNITUDE:e} Nm (None for no bound), got {r:e}"),
            );
        }
    }
    at_most("max_iterations", opts.max_iterations, MAX_ITERATIONS)?;
    Ok(())
}

/// One-shot form of [`CorrectionProblem::solve`].
#[allow(clippy::too_many_arguments)]
pub fn optimal_correction_from(
    fs: &FeatureSet,
    xi_base: &Trajectory,
    target: &[f64],
    deformation: &Deformation,
    index: usize,
    subset: &[usize],
    opts: &CorrectionOptions,
    initial: Option<&[f64]>,
) -> Result<Correction> {
    CorrectionProblem::new(fs, xi_base, deformation, index, subset)?.solve_from(target, opts, initial)
}

/// One-shot form of [`CorrectionProblem::solve`].
pub fn optimal_correction(
    fs: &FeatureSet,
    xi_base: &Trajectory,
    target: &[f64],
    deformation: &Deformation,
    index: usize,
    subset: &[usize],
    opts: &CorrectionOptions,
) -> Result<Correction> {
    CorrectionProblem::new(fs, xi_base, deformation, index, subset)?.solve(target, opts)
}

/// What [`explain_push`] found: u*, the features it was solved for, and
/// Phi(xi_R), Phi(xi_H) over all features (the learner records them).
#[derive(Debug, Clone)]
pub struct PushExplanation {
    pub u_star: Correction,
    pub subset: Vec<usize>,
    pub phi_r: Vec<f64>,
    pub phi_h: Vec<f64>,
}

/// u_H* for a push: Algorithm 1's detection step, as the learner and the
/// batches do it. xi_H = deform(xi_R, u_H, index); the features the push
/// changed by more than `feature_tolerance` are the constraints (a feature it
/// left unchanged needs no correction: chasing a 1e-9 wobble of a far-away
/// feature along its vanishing gradient could take an absurd u). The solve
/// starts at u_H, which meets these targets by construction: the feasible-path
/// solver then only takes steps that stay on them and shorten u, so u* is never
/// longer than the push (from 0 the restoration may land on a farther branch
/// of the constraints: 68 of 2,494 feasible problems of benches/reliability.py
/// ended longer than u_H), and it skips the restoration phase (3 iterations
/// instead of 12 on the criterion scene). With no feature changed, u* = 0 over
/// all features.
///
/// # Errors
/// As [`Deformation::apply`], [`FeatureSet::phi`] and [`optimal_correction`];
/// [`Error::Value`] (arg `feature_tolerance`) for a negative or NaN tolerance.
#[allow(clippy::too_many_arguments)]
pub fn explain_push(
    fs: &FeatureSet,
    xi_r: &Trajectory,
    u_h: &[f64],
    deformation: &Deformation,
    index: usize,
    feature_tolerance: f64,
    opts: &CorrectionOptions,
) -> Result<PushExplanation> {
    if !feature_tolerance.is_finite() || feature_tolerance < 0.0 {
        return Err(Error::Value {
            arg: "feature_tolerance",
            problem: format!("must be finite and >= 0, got {}", Num(feature_tolerance)),
        });
    }
    // The push is also the solve's start: checked here under its own name.
    crate::error::check_len("u_h", u_h, fs.robot().dof())?;
    crate::limits::check_magnitude("u_h", u_h)?;
    let xi_h = deformation.apply(xi_r, u_h, index)?;
    let (phi_r, phi_h) = (fs.phi(xi_r)?, fs.phi(&xi_h)?);
    let changed: Vec<usize> = (0..fs.len())
        .filter(|&k| (phi_h[k] - phi_r[k]).abs() > feature_tolerance)
        .collect();
    if changed.is_empty() {
        let all: Vec<usize> = (0..fs.len()).collect();
        let u_star = optimal_correction(fs, xi_r, &phi_r, deformation, index, &all, opts)?;
        return Ok(PushExplanation {
            u_star,
            subset: all,
            phi_r,
            phi_h,
        });
    }
    let target: Vec<f64> = changed.iter().map(|&k| phi_h[k]).collect();
    let c = CorrectionProblem::new(fs, xi_r, deformation, index, &changed)?.solve_from(
        &target,
        opts,
        Some(u_h),
    )?;
    Ok(PushExplanation {
        u_star: c,
        subset: changed,
        phi_r,
        phi_h,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Feature;
    use crate::test_support::crossing_scene;

    /// The crossing scene plus a far-away object whose feature is flat along
    /// the whole trajectory, and efficiency.
    pub(super) fn scene() -> (FeatureSet, Trajectory) {
        crossing_scene(
            vec![
                Feature::proximity("far", "far", 0.1, false),
                Feature::efficiency("efficiency", 1.0),
            ],
            vec![("far".into(), [5.0, 5.0, 5.0])],
        )
    }

    pub(super) fn kkt_check(
        fs: &FeatureSet,
        xi: &Trajectory,
        d: &Deformation,
        index: usize,
        subset: &[usize],
        c: &Correction,
    ) {
        let mut p = CorrectionProblem::new(fs, xi, d, index, subset).unwrap();
        let mut phi = vec![0.0; subset.len()];
        let mut jac = DMatrix::zeros(subset.len(), fs.robot().dof());
        p.evaluate(&c.u, &mut phi, &mut jac);
        // Stationarity of ||u||^2 + lambda^T g: u lies in the row space of J.
        let u = DVector::from_column_slice(&c.u);
        let jjt = &jac * jac.transpose();
        let proj = jac.transpose() * jjt.cholesky().unwrap().solve(&(&jac * &u));
        let off = (&u - proj).norm();
        assert!(
            off < 1e-8 * (1.0 + u.norm()),
            "u* is {off:e} off the row space of J: {c:?}"
        );
    }

    #[test]
    fn target_already_met_gives_zero() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let target = fs.phi(&xi).unwrap();
        let c = optimal_correction(
            &fs,
            &xi,
            &target,
            &d,
            6,
            &[0, 1, 2, 3],
            &CorrectionOptions::default(),
        )
        .unwrap();
        assert_eq!(c.status, Status::Converged);
        assert_eq!(c.u, vec![0.0; 7]);
        assert_eq!(c.iterations, 0);
    }

    #[test]
    fn explain_push_leaves_out_the_features_the_push_did_not_change() {
        // The crossing scene plus a far-away feature (no efficiency, whose
        // isotropic constraint may end `max_iterations` honestly).
        let (fs, xi) = crossing_scene(
            vec![Feature::proximity("far", "far", 0.1, false)],
            vec![("far".into(), [5.0, 5.0, 5.0])],
        );
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let u_h = [1.0, -0.5, 0.3, 0.8, 0.0, 0.4, -0.2];
        let e = explain_push(&fs, &xi, &u_h, &d, 6, 1e-3, &CorrectionOptions::default()).unwrap();
        let (c, subset) = (e.u_star, e.subset);
        assert_eq!(e.phi_r, fs.phi(&xi).unwrap());
        assert_eq!(e.phi_h, fs.phi(&d.apply(&xi, &u_h, 6).unwrap()).unwrap());
        // The far-away feature (index 2) is flat along the path: never a constraint.
        assert!(!subset.contains(&2), "{subset:?}");
        assert!(c.converged(), "{c:?}");
        let norm_h = u_h.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(c.norm() <= norm_h + 1e-9);
        // A zero push changes nothing: u* = 0 over every feature.
        let zero = explain_push(&fs, &xi, &[0.0; 7], &d, 6, 1e-3, &CorrectionOptions::default()).unwrap();
        assert_eq!(zero.subset, (0..fs.len()).collect::<Vec<_>>());
        assert_eq!(zero.u_star.u, vec![0.0; 7]);
        for bad in [-1.0, f64::NAN] {
            assert!(matches!(
                explain_push(&fs, &xi, &u_h, &d, 6, bad, &CorrectionOptions::default()),
                Err(Error::Value {
                    arg: "feature_tolerance",
                    ..
                })
            ));
        }
    }

    #[test]
    fn explains_a_real_correction_with_no_more_effort_and_meets_kkt() {
        let (fs, xi) = scene();
        for d in [
            Deformation::windowed(20, 0.05, 5).unwrap(),
            Deformation::whole(20, 0.02).unwrap(),
        ] {
            for (subset, u_h) in [
                (vec![0usize], [1.0, -2.0, 0.5, 1.0, 0.0, 0.5, 0.0]),
                (vec![1], [-1.0, 1.5, 0.0, -0.5, 1.0, 0.0, 0.3]),
                (vec![0, 1], [2.0, 1.0, -1.0, 0.0, 0.5, -0.5, 0.0]),
            ] {
                let xi_h = d.apply(&xi, &u_h, 6).unwrap();
                let all = fs.phi(&xi_h).unwrap();
                let target: Vec<f64> = subset.iter().map(|&i| all[i]).collect();
                let c = optimal_correction(&fs, &xi, &target, &d, 6, &subset, &CorrectionOptions::default())
                    .unwrap();
                assert_eq!(c.status, Status::Converged, "{subset:?}: {c:?}");
                assert!(c.residual < 1e-8);
                let u_h_norm = u_h.iter().map(|v| v * v).sum::<f64>().sqrt();
                assert!(
                    c.norm() <= u_h_norm + 1e-9,
                    "||u*|| {} > ||u_H|| {u_h_norm}",
                    c.norm()
                );
                // Independent check of the constraint, through the public deformation.
                let xi_star = d.apply(&xi, &c.u, 6).unwrap();
                let got = fs.phi(&xi_star).unwrap();
                for (k, &i) in subset.iter().enumerate() {
                    assert!((got[i] - target[k]).abs() < 1e-8);
                }
                kkt_check(&fs, &xi, &d, 6, &subset, &c);
            }
        }
    }

    #[test]
    fn an_absurd_target_is_infeasible_not_infinite() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let c = optimal_correction(&fs, &xi, &[4e298], &d, 6, &[0], &CorrectionOptions::default()).unwrap();
        assert_eq!(c.status, Status::Infeasible);
        assert!(c.u.iter().all(|v| v.is_finite()) && c.residual.is_finite());
    }

    #[test]
    fn bad_input_is_an_error() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let o = CorrectionOptions::default();
        assert!(optimal_correction(&fs, &xi, &[0.0, 0.0], &d, 6, &[0], &o).is_err());
        assert!(optimal_correction(&fs, &xi, &[f64::NAN], &d, 6, &[0], &o).is_err());
        assert!(optimal_correction(&fs, &xi, &[0.0], &d, 6, &[9], &o).is_err());
        assert!(optimal_correction(&fs, &xi, &[], &d, 6, &[], &o).is_err());
        assert!(optimal_correction(&fs, &xi, &[0.0], &d, 19, &[0], &o).is_err());
        let d10 = Deformation::windowed(10, 0.05, 5).unwrap();
        assert!(optimal_correction(&fs, &xi, &[0.0], &d10, 1, &[0], &o).is_err());
        let bad = CorrectionOptions {
            tolerance: 0.0,
            ..Default::default()
        };
        assert!(optimal_correction(&fs, &xi, &[0.0], &d, 6, &[0], &bad).is_err());
    }
}
