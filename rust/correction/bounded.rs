//! u* with a bound on ||u|| or the joint limits: SQP steps as small QPs
//! solved by Clarabel, with a backtracking line search on the l1 merit.

use super::*;
use crate::error::Result;
use crate::interrupt;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SecondOrderConeT, SolverStatus,
    SupportedConeT, ZeroConeT,
};
use nalgebra::{DMatrix, DVector};

impl CorrectionProblem<'_> {
    /// With a bound on ||u|| or the joint limits of the deformed trajectory,
    /// when the free solve broke a bound or failed: from `u` (with Phi = `phi`
    /// and Jacobian `jac` there) each step is a small QP solved by Clarabel,
    /// globalised by a backtracking line search on the l1 merit
    /// ||u||^2 + rho ||g||_1.
    pub(super) fn solve_bounded(
        &mut self,
        target: &[f64],
        opts: &CorrectionOptions,
        bounds: Option<&[(f64, f64)]>,
        mut u: DVector<f64>,
        mut phi: Vec<f64>,
        mut jac: DMatrix<f64>,
    ) -> Result<Correction> {
        let m = self.n_constraints();
        let n = self.dof();
        let mut g = DVector::from_iterator(m, phi.iter().zip(target).map(|(p, t)| p - t));
        // Model of the Lagrangian's Hessian; 2I at the start makes the first
        // step the closed-form least-norm one.
        let mut hess = DMatrix::identity(n, n).scale(2.0);
        let mut iterations = 0;
        let mut stall = StallWatch::default();
        let mut try_u = DVector::zeros(n);
        let mut try_jac = DMatrix::zeros(m, n);
        let mut try_g = DVector::zeros(m);
        let exact = self.fs.has_hessian(&self.subset);
        let mut try_hess = DMatrix::zeros(n, n);
        // ||u||^2 at the first feasible iterate: no later one is longer, so
        // started at a known feasible point the answer is never longer than it.
        let mut entry_norm2 = f64::INFINITY;

        let status = loop {
            let (active, met) = active_rows(&jac, &g, opts);
            if active.is_empty() {
                break met;
            }
            let ja = jac.select_rows(&active);
            let ga = g.select_rows(&active);
            // Convergence is judged on the features u can move; flat unmet
            // ones make the answer `Degenerate`, not a reason to keep going.
            let res = ga.amax();
            if res <= opts.tolerance && entry_norm2.is_infinite() {
                entry_norm2 = u.norm_squared();
            }
            // Kinked (learned) features: constraints met while ||u|| stops shrinking.
            if stall.stalled(res <= opts.tolerance, u.norm_squared()) {
                break met;
            }
            let Some((d, lambda, restoring)) = qp_step(&ja, &ga, &u, &hess, bounds, opts.u_norm_max) else {
                break Status::Infeasible;
            };
            if !d.iter().all(|v| v.is_finite()) {
                // Targets far outside any feature's range blow the step up.
                break Status::Infeasible;
            }
            let mut d = d;
            let d_norm = d.norm();
            // A crude trust region: multipliers from a nearly flat gradient can
            // propose steps far outside where the linearisation means anything.
            let cap = 2.0 * (1.0 + u.norm());
            if d_norm > cap {
                d *= cap / d_norm;
            }
            // With bounds the step itself is the optimality measure.
            if d_norm <= 1e-10 * (1.0 + u.norm()) {
                if restoring {
                    break Status::Infeasible; // the best fit inside the bounds
                }
                if res <= opts.tolerance {
                    break met;
                }
            }
            if iterations >= opts.max_iterations || interrupt::requested() {
                break Status::MaxIterations;
            }
            // l1 merit ||u||^2 + rho ||g||_1 with rho above the current
            // multipliers. Letting rho fall again matters: a constraint whose
            // gradient starts near zero (efficiency on a straight line) gives
            // huge early multipliers that would otherwise freeze the merit.
            // When the bounds make the linearised targets unreachable the step
            // is a least-squares fit inside them, judged by ||g||^2 alone.
            let rho = 1.1 * lambda.amax() + 1e-8;
            let merit_of = |u: &DVector<f64>, ga: &DVector<f64>| {
                if restoring {
                    ga.norm_squared()
                } else {
                    u.norm_squared() + rho * ga.lp_norm(1)
                }
            };
            let merit = merit_of(&u, &ga);
            let slope = if restoring {
                -1e-12
            } else {
                2.0 * u.dot(&d) - rho * ga.lp_norm(1)
            };
            let mut alpha = 1.0;
            let mut accepted = false;
            // Multipliers per constraint (0 for flat ones): the Hessian of the
            // Lagrangian at the accepted point is built during its evaluation.
            let weights = spread(m, &active, |a| lambda[a]);
            for _ in 0..41 {
                try_u.copy_from(&u);
                try_u.axpy(alpha, &d, 1.0);
                let finite = self.evaluate_trial(
                    &try_u,
                    target,
                    exact.then_some((&weights[..], &mut try_hess)),
                    &mut phi,
                    &mut try_jac,
                    &mut try_g,
                );
                let try_ga = try_g.select_rows(&active);
                // A step into NaN territory is just a bad step: shorten it.
                let try_merit = if finite {
                    merit_of(&try_u, &try_ga)
                } else {
                    f64::INFINITY
                };
                let feasible_and_shorter = finite
                    && !restoring
                    && try_ga.amax() <= opts.tolerance
                    && try_u.norm_squared() <= u.norm_squared() + 1e-14;
                let within = try_u.norm_squared() <= entry_norm2;
                if within && (feasible_and_shorter || try_merit <= merit + 1e-4 * alpha * slope.min(0.0)) {
                    accepted = true;
                    break;
                }
                alpha *= 0.5;
            }
            iterations += 1;
            if !accepted {
                // Nothing along the step improves the merit: a stationary point
                // of the fit (the target is out of reach) or of ||u||.
                break if res <= opts.tolerance && !restoring {
                    met
                } else {
                    Status::Infeasible
                };
            }
            std::mem::swap(&mut u, &mut try_u);
            std::mem::swap(&mut g, &mut try_g);
            std::mem::swap(&mut jac, &mut try_jac);
            hess = if exact {
                self.convexified(try_hess.clone(), &jac, &active)
            } else {
                self.lagrangian_hessian(&u, &jac, &active, &lambda)
            };
        };
        // A feasible iterate was seen (a feasible start, say): whatever
        // stopped the solve, "no u meets the targets" would be false.
        let status = if status == Status::Infeasible && entry_norm2.is_finite() {
            Status::MaxIterations
        } else {
            status
        };
        Ok(Correction {
            residual: g.amax(),
            u: u.iter().copied().collect(),
            status,
            iterations,
        })
    }
}

/// The SQP step with bounds, by Clarabel, over x = u + d:
/// min 1/2 (x-u)^T B (x-u) + 2 u^T (x-u) s.t. J x = J u - g, box, ||x|| <= r.
/// When the linearised equalities cannot be met inside the bounds, falls
/// back to the least-squares fit min ||J x - (J u - g)||^2 inside them.
fn qp_step(
    ja: &DMatrix<f64>,
    ga: &DVector<f64>,
    u: &DVector<f64>,
    hess: &DMatrix<f64>,
    bounds: Option<&[(f64, f64)]>,
    radius: Option<f64>,
) -> Option<(DVector<f64>, DVector<f64>, bool)> {
    let m = ja.nrows();
    let n = u.len();
    let rhs = ja * u - ga;
    // Inequality rows shared by both problems: x_j <= hi_j, -x_j <= -lo_j, SOC.
    let mut ineq_rows: Vec<Vec<f64>> = Vec::new();
    let mut ineq_b: Vec<f64> = Vec::new();
    if let Some(b) = bounds {
        for (j, (lo, hi)) in b.iter().enumerate() {
            if hi.is_finite() {
                let mut r = vec![0.0; n];
                r[j] = 1.0;
                ineq_rows.push(r);
                ineq_b.push(*hi);
            }
            if lo.is_finite() {
                let mut r = vec![0.0; n];
                r[j] = -1.0;
                ineq_rows.push(r);
                ineq_b.push(-lo);
            }
        }
    }
    let n_box = ineq_rows.len();
    if let Some(r) = radius {
        // s = (r, x) in the second-order cone: [0; -I] x + s = [r; 0].
        ineq_rows.push(vec![0.0; n]);
        ineq_b.push(r);
        for j in 0..n {
            let mut row = vec![0.0; n];
            row[j] = -1.0;
            ineq_rows.push(row);
            ineq_b.push(0.0);
        }
    }
    let mut tail_cones: Vec<SupportedConeT<f64>> = Vec::new();
    if n_box > 0 {
        tail_cones.push(NonnegativeConeT(n_box));
    }
    if radius.is_some() {
        tail_cones.push(SecondOrderConeT(n + 1));
    }
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(100)
        .build()
        .ok()?;

    let mut a_rows: Vec<Vec<f64>> = (0..m).map(|i| ja.row(i).iter().copied().collect()).collect();
    a_rows.extend(ineq_rows.iter().cloned());
    let mut b: Vec<f64> = rhs.iter().copied().collect();
    b.extend(&ineq_b);
    let mut cones = vec![ZeroConeT(m)];
    cones.extend(tail_cones.iter().cloned());
    let q: Vec<f64> = (u * 2.0 - hess * u).iter().copied().collect();
    if let Some((x, z)) = clarabel_solve(&dense_upper(hess), &q, &a_rows, &b, &cones, settings.clone()) {
        let lambda = DVector::from_iterator(m, z.iter().take(m).copied());
        return Some((DVector::from_vec(x) - u, lambda, false));
    }
    if ineq_rows.is_empty() {
        return None;
    }
    let jtj = ja.transpose() * ja;
    let eps = 1e-9 * jtj.trace().max(1e-12);
    let p = dense_upper(&((jtj + DMatrix::identity(n, n).scale(eps)) * 2.0));
    let q: Vec<f64> = (ja.transpose() * &rhs * -2.0).iter().copied().collect();
    let (x, _) = clarabel_solve(&p, &q, &ineq_rows, &ineq_b, &tail_cones, settings)?;
    Some((DVector::from_vec(x) - u, DVector::zeros(m), true))
}

fn clarabel_solve(
    p: &CscMatrix<f64>,
    q: &[f64],
    a_rows: &[Vec<f64>],
    b: &[f64],
    cones: &[SupportedConeT<f64>],
    settings: clarabel::solver::DefaultSettings<f64>,
) -> Option<(Vec<f64>, Vec<f64>)> {
    let n = q.len();
    let a = csc_from_rows(a_rows, n);
    let mut solver = DefaultSolver::new(p, q, &a, b, cones, settings).ok()?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {
            Some((solver.solution.x.clone(), solver.solution.z.clone()))
        }
        _ => None,
    }
}

/// Upper triangle of a dense symmetric matrix as CSC (Clarabel wants only that).
fn dense_upper(m: &DMatrix<f64>) -> CscMatrix<f64> {
    let n = m.ncols();
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for j in 0..n {
        for i in 0..=j {
            if m[(i, j)] != 0.0 {
                rowval.push(i);
                nzval.push(m[(i, j)]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(n, n, colptr, rowval, nzval)
}

fn csc_from_rows(rows: &[Vec<f64>], n: usize) -> CscMatrix<f64> {
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for j in 0..n {
        for (i, r) in rows.iter().enumerate() {
            if r[j] != 0.0 {
                rowval.push(i);
                nzval.push(r[j]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(rows.len(), n, colptr, rowval, nzval)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::correction::tests::*;

    #[test]
    fn inactive_bounds_agree_with_the_closed_form() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let u_h = [1.0, -1.0, 0.5, 0.5, 0.0, 0.5, 0.0];
        let xi_h = d.apply(&xi, &u_h, 6).unwrap();
        let target = [fs.phi(&xi_h).unwrap()[0]];
        let free = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &CorrectionOptions::default()).unwrap();
        let opts = CorrectionOptions {
            u_norm_max: Some(100.0),
            joint_limits: true,
            ..Default::default()
        };
        let boxed = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &opts).unwrap();
        assert_eq!(boxed.status, Status::Converged, "{boxed:?}");
        for (a, b) in free.u.iter().zip(&boxed.u) {
            assert!((a - b).abs() < 1e-6, "free {:?} vs bounded {:?}", free.u, boxed.u);
        }
    }

    #[test]
    fn a_tight_norm_bound_is_respected_and_flagged() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let u_h = [2.0, -2.0, 1.0, 1.0, 0.0, 1.0, 0.0];
        let xi_h = d.apply(&xi, &u_h, 6).unwrap();
        let target = [fs.phi(&xi_h).unwrap()[0]];
        let free = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &CorrectionOptions::default()).unwrap();
        let radius = 0.5 * free.norm();
        let opts = CorrectionOptions {
            u_norm_max: Some(radius),
            ..Default::default()
        };
        let c = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &opts).unwrap();
        assert_ne!(c.status, Status::Converged, "{c:?}");
        assert!(c.norm() <= radius * (1.0 + 1e-6), "{} > {radius}", c.norm());
    }

    #[test]
    fn joint_limits_keep_the_deformed_trajectory_inside() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.5, 5).unwrap();
        let limits = fs.robot().joint_limits().to_vec();
        let u_h = [3.0, -3.0, 2.0, 2.0, 0.0, 2.0, 1.0];
        let xi_h = d.apply(&xi, &u_h, 6).unwrap();
        let target = [fs.phi(&xi_h).unwrap()[0]];
        let opts = CorrectionOptions {
            joint_limits: true,
            ..Default::default()
        };
        let c = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &opts).unwrap();
        let xi_star = d.apply(&xi, &c.u, 6).unwrap();
        for q in xi_star.waypoints() {
            for (v, (lo, hi)) in q.iter().zip(&limits) {
                assert!(*v >= lo - 1e-7 && *v <= hi + 1e-7, "{v} outside [{lo}, {hi}]");
            }
        }
    }
}
