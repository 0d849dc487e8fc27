//! u* with equality constraints alone: the feasible-path trust-region
//! method (restoration, then null-space steps projected back onto g = 0).

use super::*;
use crate::interrupt;
use nalgebra::linalg::QR;
use nalgebra::{DMatrix, DVector, Dyn};

impl CorrectionProblem<'_> {
    /// Equality constraints alone, by a feasible-path trust-region method in
    /// two phases. Restoration: from an infeasible u, Levenberg-Marquardt
    /// steps on ||g||^2 (each the least-norm step of the linearised
    /// constraints inside the radius) until g = 0 to the tolerance; a
    /// stationary point of ||g||^2 with g != 0 is `Infeasible`. Optimality:
    /// from a feasible u, each step minimises the quadratic model of the
    /// Lagrangian in the null space of J inside the radius and is then
    /// projected back onto g = 0 by Gauss-Newton least-norm corrections; it
    /// is accepted only if the projected point is feasible, lowers ||u||^2
    /// (or the Lagrangian) by a share of the model's decrease, and is no
    /// longer than the point where the phase began. So started at a known
    /// feasible point (the human's push) the answer is never longer than it, and the
    /// iterates cannot wander off where the linearisation means nothing,
    /// which the merit-function SQP this replaces did with nearly parallel
    /// feature gradients. Stops at a KKT point (u in the row space of J).
    pub(super) fn solve_equalities(
        &mut self,
        target: &[f64],
        opts: &CorrectionOptions,
        mut u: DVector<f64>,
        mut phi: Vec<f64>,
        mut jac: DMatrix<f64>,
    ) -> Correction {
        let m = self.n_constraints();
        let n = self.dof();
        let mut g = DVector::from_iterator(m, phi.iter().zip(target).map(|(p, t)| p - t));
        let exact = self.fs.has_hessian(&self.subset);
        let mut try_u = DVector::zeros(n);
        let mut try_jac = DMatrix::zeros(m, n);
        let mut try_g = DVector::zeros(m);
        let mut try_hess = DMatrix::zeros(n, n);
        // The Lagrangian Hessian at u, once known (optimality phase).
        let mut hess = DMatrix::zeros(n, n);
        let mut have_hess = false;
        // The first radius: the length of the Cauchy step of the linearised
        // infeasibility (the minimiser of ||g + J d|| along -J^T g), at least
        // 1 + ||u||. With nearly parallel gradients it stays at the scale of
        // the well-conditioned directions, where the least-norm step can be a
        // hundred times too long.
        let mut radius = {
            let jtg = jac.transpose() * &g;
            let jjtg = &jac * &jtg;
            let cauchy = jtg.norm_squared() * jtg.norm() / jjtg.norm_squared();
            if cauchy.is_finite() {
                cauchy.max(1.0 + u.norm())
            } else {
                1.0 + u.norm()
            }
        };
        let mut feasible = false;
        // ||u||^2 where the optimality phase began: no answer is longer.
        let mut entry_norm2 = f64::INFINITY;
        // The Hessian of the scaled residuals' sum sum_k g_k H_k at u
        // (restoration, analytic features).
        let mut rhess: Option<DMatrix<f64>> = None;
        // Set once an accepted restoration step takes less than
        // SLOW_RESTORATION of ||g||^2 off: the fit is heading for a nonzero
        // residual, and its Newton model is then taken in the full space.
        let mut slow_restoration = false;
        let mut iterations = 0;
        let mut stall = StallWatch::default();

        let status = loop {
            let (active, met) = active_rows(&jac, &g, opts);
            if active.is_empty() {
                break met;
            }
            let res = g.select_rows(&active).amax();
            // Each row scaled to a unit gradient: the same constraints, but a
            // feature with a weak gradient no longer looks like a direction
            // the constraints leave free (J's numerical rank is judged on
            // J J^T's eigenvalues).
            let (ja, _, row_scale) = scaled_rows(&jac, &g, &active);
            if !feasible && res <= opts.tolerance {
                // Optimality from here on; its steps are on the scale of u.
                feasible = true;
                radius = u.norm().max(1e-300);
                entry_norm2 = u.norm_squared();
            }
            // The optimality phase's view of the constraints at u: the KKT
            // test here, and the multipliers and null space of its step.
            let tangent = if feasible {
                let Some(t) = Tangent::new(&ja, &row_scale, &u) else {
                    break Status::Infeasible;
                };
                Some(t)
            } else {
                None
            };
            if let Some(t) = &tangent {
                if t.off_row_space(&u, opts.tolerance) <= KKT_TOLERANCE * (1.0 + u.norm()) {
                    break met;
                }
            }
            // Kinked (learned) features have no smooth KKT point: a feasible u
            // whose norm stops shrinking is the answer.
            if feasible && !exact && stall.stalled(true, u.norm_squared()) {
                break met;
            }
            if iterations >= opts.max_iterations || interrupt::requested() {
                break Status::MaxIterations;
            }
            if radius <= 1e-14 * (1.0 + u.norm()) {
                // No step of any length improves: a least-squares fit that
                // misses the target, or (feasible) a point where the
                // optimality measure is below what rounding lets us resolve.
                break if feasible {
                    Status::MaxIterations
                } else {
                    Status::Infeasible
                };
            }
            iterations += 1;
            if !feasible {
                // Restoration: a trust-region step on 1/2 ||g||^2 (rows
                // scaled). Gauss-Newton's model J^T J misses the constraints'
                // curvature, which dominates along the directions where J is
                // weak (nearly parallel gradients) and makes it crawl; with
                // analytic Hessians the model is Newton's, J^T J + sum g_k H_k.
                // On the raw rows: scaling would blow up the residual of a
                // feature whose gradient fades (a proximity feature far away).
                let (ja, ga) = (jac.select_rows(&active), g.select_rows(&active));
                let Some(gram) = Gram::new(&ja) else {
                    break Status::Infeasible;
                };
                let jtg = ja.transpose() * &ga;
                let (d, pred) = match &rhess {
                    Some(s) => {
                        // In the row space of J only while the targets look
                        // reachable: along its null space g does not change
                        // to first order, and the faint curvature sum g_k H_k
                        // there would send the step to the boundary for
                        // nothing (a least-norm restoration). Once progress is
                        // slow the residual will not reach 0, and the fit's
                        // stationary point (`Infeasible`) needs that curvature:
                        // restricted to the row space, the steps zig-zag
                        // towards it like steepest descent.
                        let y = if slow_restoration {
                            DMatrix::identity(n, n)
                        } else {
                            DMatrix::from_columns(
                                &gram
                                    .range
                                    .iter()
                                    .map(|&i| gram.eig.eigenvectors.column(i))
                                    .collect::<Vec<_>>(),
                            )
                        };
                        let hy = y.transpose() * (ja.transpose() * &ja + s) * &y;
                        let cy = y.transpose() * &jtg;
                        let t = tangent_minimiser(&hy, &cy, radius);
                        let pred = -(cy.dot(&t) + 0.5 * t.dot(&(&hy * &t)));
                        (&y * t, pred)
                    }
                    None => {
                        let (d, pred) = normal_step(&gram, &ja, &ga, radius);
                        (d, 0.5 * pred)
                    }
                };
                if !(pred.is_finite() && d.iter().all(|v| v.is_finite())) {
                    // Targets far outside any feature's range blow the step up.
                    break Status::Infeasible;
                }
                // The constraints cannot be moved any closer: a stationary
                // point of the least-squares fit.
                if pred <= 1e-14 * ga.norm_squared() {
                    break Status::Infeasible;
                }
                // The residual's Hessian at the trial, weighted by its
                // predicted (linearised, scaled) residual.
                let predicted = &ga + &ja * &d;
                let weights = spread(m, &active, |a| predicted[a]);
                try_u.copy_from(&u);
                try_u += &d;
                let finite = self.evaluate_trial(
                    &try_u,
                    target,
                    exact.then_some((&weights[..], &mut try_hess)),
                    &mut phi,
                    &mut try_jac,
                    &mut try_g,
                );
                let actual = 0.5 * (ga.norm_squared() - try_g.select_rows(&active).norm_squared());
                let ratio = if finite { actual / pred } else { f64::NEG_INFINITY };
                let d_norm = d.norm();
                if ratio < ACCEPT_RATIO {
                    radius = 0.5 * d_norm.min(radius);
                    continue;
                }
                update_radius(&mut radius, ratio, d_norm);
                if actual < SLOW_RESTORATION * 0.5 * ga.norm_squared() {
                    slow_restoration = true;
                }
                std::mem::swap(&mut u, &mut try_u);
                std::mem::swap(&mut g, &mut try_g);
                std::mem::swap(&mut jac, &mut try_jac);
                rhess = exact.then(|| {
                    // Exactly symmetric as assembled (PoseTerms::pull_back).
                    let mut s = try_hess.clone();
                    for j in 0..n {
                        s[(j, j)] -= 2.0;
                    }
                    s
                });
                have_hess = false;
                continue;
            }

            // Optimality. Least-squares multipliers: J^T lambda ~ -2u.
            let Some(tangent) = tangent else {
                break Status::Infeasible; // set above whenever feasible
            };
            let lambda = &tangent.lambda;
            let weights = spread(m, &active, |a| lambda[a] / row_scale[a]);
            if !have_hess {
                if exact {
                    self.exact_hessian(
                        &u,
                        target,
                        &weights,
                        &mut hess,
                        &mut phi,
                        &mut try_jac,
                        &mut try_g,
                    );
                } else {
                    hess = self.lagrangian_hessian_raw(&u, &jac, &active, lambda);
                }
                have_hess = true;
            }
            // Not KKT (tested above), so the null space has columns.
            let z = &tangent.null;
            let hz = z.tr_mul(&(&hess * z));
            let cz = z.tr_mul(&u) * 2.0;
            let t = tangent_minimiser(&hz, &cz, radius);
            let pred = -(cz.dot(&t) + 0.5 * t.dot(&(&hz * &t)));
            let d = z * &t;
            let d_norm = d.norm();
            if !(pred > 0.0 && d.iter().all(|v| v.is_finite())) {
                break Status::MaxIterations;
            }
            try_u.copy_from(&u);
            try_u += &d;
            let mut back_on = false;
            let mut last = f64::INFINITY;
            for round in 0..=MAX_PROJECTIONS {
                // The Hessian only at the point kept (below), not at every round.
                let finite = self.evaluate_trial(&try_u, target, None, &mut phi, &mut try_jac, &mut try_g);
                if !finite {
                    break;
                }
                let tga = try_g.select_rows(&active);
                let r = tga.amax();
                // Gauss-Newton converges quadratically near g = 0; a residual
                // that does not halve means the trial left that neighbourhood.
                if r <= opts.tolerance || r > 0.5 * last || round == MAX_PROJECTIONS {
                    back_on = r <= opts.tolerance;
                    break;
                }
                last = r;
                let (tja, tgs, _) = scaled_rows(&try_jac, &try_g, &active);
                let Some(p) = projector_of(&tja) else { break };
                try_u -= p.least_norm(&tja, &tgs);
            }
            // ||u||^2 - ||u + s||^2 = -(2u + s).s, exact to the size of s.
            let s = &try_u - &u;
            let shorter = -(&u * 2.0 + &s).dot(&s);
            // The decrease of the Lagrangian ||u||^2 + lambda.g, which the
            // model predicts too. Its constraint term cancels what moving back
            // onto g = 0 adds to ||u||^2 at first order (lambda times the
            // residuals' change): measured on ||u||^2 alone, that refuses every
            // projected step once the gain left is below it, long before u is
            // stationary when the gradients are faint and u is long. But the
            // term also carries the rounding of g times lambda, so a step
            // that needed no projection is better judged on ||u||^2 itself,
            // which is then exact. A step passes on either.
            let residual_change: f64 = active.iter().map(|&a| weights[a] * (try_g[a] - g[a])).sum();
            let actual = shorter.max(shorter - residual_change);
            let ratio = if back_on { actual / pred } else { f64::NEG_INFINITY };
            // From a feasible start ||u|| never grows past where it began.
            let bounded = try_u.norm_squared() <= entry_norm2;
            if !(ratio >= ACCEPT_RATIO && actual > 0.0 && bounded) {
                // Refused for rounding, not for a bad model: what is left to
                // gain is below what the constraints' residual resolves.
                if below_resolution(&hz, &cz, &t, pred, radius, &weights, &g)
                    && tangent.off_row_space(&u, opts.tolerance) <= RESOLVED_KKT_TOLERANCE * (1.0 + u.norm())
                {
                    break met;
                }
                radius = 0.5 * d_norm.min(radius);
                continue;
            }
            update_radius(&mut radius, ratio, d_norm);
            std::mem::swap(&mut u, &mut try_u);
            std::mem::swap(&mut g, &mut try_g);
            std::mem::swap(&mut jac, &mut try_jac);
            if exact {
                // At the accepted point with the multipliers the step was
                // taken with (the projection's rounds and refused trials need
                // none): the same Hessian for one evaluation per iteration.
                self.exact_hessian(
                    &u,
                    target,
                    &weights,
                    &mut hess,
                    &mut phi,
                    &mut try_jac,
                    &mut try_g,
                );
            } else {
                have_hess = false;
            }
        };
        Correction {
            residual: g.amax(),
            u: u.iter().copied().collect(),
            status,
            iterations,
        }
    }
}

impl CorrectionProblem<'_> {
    /// The equality-only solve from u (phi and jac its values there). From a
    /// given start (`given`: the human's push) that misses the targets,
    /// Newton's method on the KKT conditions first, from the start's
    /// linearisation and then from 0's (closer for an answer much shorter
    /// than the start); the feasible path when neither settles, with its
    /// whole `max_iterations` (Newton's at most 2 x [`NEWTON_STEPS`] steps
    /// come on top: sharing the budget lost 18 of the sweep's 6,306 missed
    /// starts that the trust region alone solves); `iterations` counts all.
    pub(super) fn solve_free(
        &mut self,
        target: &[f64],
        opts: &CorrectionOptions,
        u: &DVector<f64>,
        phi: &[f64],
        jac: &DMatrix<f64>,
        given: bool,
    ) -> Correction {
        let mut spent = 0;
        // Only from a start that misses the targets (Algorithm 2's u_H
        // against the shifted targets). From one that meets them (Algorithm
        // 1's u_H) the feasible path's first step is already an optimality
        // step, and Newton's least-norm first step throws the start away:
        // over the reliability sweep's 2,494 feasible problems from u_H the
        // two took the same time, and on the bundled laptop_moved push
        // Newton first took 8 iterations against 4.
        let met = phi
            .iter()
            .zip(target)
            .all(|(p, t)| (p - t).abs() <= opts.tolerance);
        if given && !met {
            let (found, used) = self.newton_kkt(target, opts, u, u, phi, jac);
            if let Some(c) = found {
                return c;
            }
            spent = used;
            // used == 0: Newton did not apply (learned features have no
            // Hessian) or J is singular at the start; no second try then.
            if used > 0 && used < opts.max_iterations {
                let rest = CorrectionOptions {
                    max_iterations: opts.max_iterations - used,
                    ..opts.clone()
                };
                let (found, more) = self.newton_from_zero(target, &rest, u);
                if let Some(mut c) = found {
                    c.iterations += spent;
                    return c;
                }
                spent += more;
            }
        }
        let mut c = self.solve_equalities(target, opts, u.clone(), phi.to_vec(), jac.clone());
        c.iterations += spent;
        c
    }

    /// [`Self::newton_kkt`] with its first step from the constraints'
    /// linearisation at 0, the start `u0` still bounding the answer's length.
    fn newton_from_zero(
        &mut self,
        target: &[f64],
        opts: &CorrectionOptions,
        u0: &DVector<f64>,
    ) -> (Option<Correction>, usize) {
        let (n, m) = (self.dof(), self.n_constraints());
        let zero = DVector::zeros(n);
        let (mut phi, mut jac) = (vec![0.0; m], DMatrix::zeros(m, n));
        self.evaluate(zero.as_slice(), &mut phi, &mut jac);
        self.newton_kkt(target, opts, u0, &zero, &phi, &jac)
    }

    /// Newton's method on the KKT conditions of min ||u||^2 s.t. g(u) = 0
    /// (2u + J^T lambda = 0, g = 0), from a given start: near a regular
    /// solution it converges quadratically, meeting the constraints and
    /// optimality together, where the feasible path first restores g = 0
    /// and then steps along it (the criterion diagnosis: 3 + 4 and 3 + 7
    /// iterations). Its answer is kept only when it is what the feasible path
    /// would accept: the constraints met to the tolerance, u in J's row space
    /// to [`KKT_TOLERANCE`], a strict local minimum (the Lagrangian Hessian
    /// positive definite on J's null space) and no longer than the start.
    /// Anything else (a residual that does not shrink fast, a flat
    /// constraint, a longer or saddle answer) returns None with the
    /// iterations it spent, and the caller runs the feasible path. Analytic
    /// features only (it needs their Hessians). `u0` is the start that bounds
    /// the answer's length; `at` is where the constraints are linearised for
    /// the first step, with `phi0` and `jac0` their values and Jacobian
    /// there (the start itself, or 0 for an answer much shorter than it).
    pub(super) fn newton_kkt(
        &mut self,
        target: &[f64],
        opts: &CorrectionOptions,
        u0: &DVector<f64>,
        at: &DVector<f64>,
        phi0: &[f64],
        jac0: &DMatrix<f64>,
    ) -> (Option<Correction>, usize) {
        let (m, n) = (self.n_constraints(), self.dof());
        if !self.fs.has_hessian(&self.subset) || m == 0 || m >= n {
            return (None, 0);
        }
        let mut jac = jac0.clone();
        let mut phi = vec![0.0; m];
        let mut g = DVector::from_iterator(m, phi0.iter().zip(target).map(|(p, t)| p - t));
        let mut hess = DMatrix::zeros(n, n);
        // The first step ignores the constraints' curvature: the least-norm
        // point of their linearisation at `at`, J^T (J J^T)^-1 (J at - g).
        // The start's multipliers would weigh that curvature by the push's
        // length, not the answer's (a push nine times longer than u* sent
        // the full Newton step off).
        let Some(gram) = (&jac * jac.transpose()).cholesky() else {
            return (None, 0);
        };
        let mut u = jac.transpose() * gram.solve(&(&jac * at - &g));
        if !self.evaluate_trial(&u, target, None, &mut phi, &mut jac, &mut g) {
            return (None, 1);
        }
        // Least-squares multipliers there (J^T lambda ~ -2u), and the
        // Lagrangian Hessian with them (from the poses just computed).
        let Some(mut lambda) = (&jac * jac.transpose())
            .cholesky()
            .map(|c| c.solve(&(&jac * &u * -2.0)))
        else {
            return (None, 1);
        };
        let mut scratch_jac = jac.clone();
        let mut scratch_g = g.clone();
        self.exact_hessian(
            &u,
            target,
            lambda.as_slice(),
            &mut hess,
            &mut phi,
            &mut scratch_jac,
            &mut scratch_g,
        );
        let kkt_residual = |u: &DVector<f64>, jac: &DMatrix<f64>, lambda: &DVector<f64>, g: &DVector<f64>| {
            (jac.tr_mul(lambda) + u * 2.0).norm() + g.norm()
        };
        let mut last = kkt_residual(&u, &jac, &lambda, &g);
        let mut kkt = DMatrix::zeros(n + m, n + m);
        let mut rhs = DVector::zeros(n + m);
        let max_steps = NEWTON_STEPS.min(opts.max_iterations);
        for step in 2..=max_steps {
            if interrupt::requested() {
                return (None, step - 1);
            }
            // [W J^T; J 0] [d; lambda] = [-2u; -g]. The blocks are refilled
            // in place; only the factorisation takes a copy.
            kkt.view_mut((0, 0), (n, n)).copy_from(&hess);
            kkt.view_mut((0, n), (n, m)).tr_copy_from(&jac);
            kkt.view_mut((n, 0), (m, n)).copy_from(&jac);
            kkt.view_mut((n, n), (m, m)).fill(0.0);
            for j in 0..n {
                rhs[j] = -2.0 * u[j];
            }
            for k in 0..m {
                rhs[n + k] = -g[k];
            }
            let Some(x) = kkt.clone().lu().solve(&rhs) else {
                return (None, step);
            };
            if !x.iter().all(|v| v.is_finite()) {
                return (None, step);
            }
            u += x.rows(0, n);
            lambda.copy_from(&x.rows(n, m));
            if !self.evaluate_trial(
                &u,
                target,
                Some((lambda.as_slice(), &mut hess)),
                &mut phi,
                &mut jac,
                &mut g,
            ) {
                return (None, step);
            }
            let now = kkt_residual(&u, &jac, &lambda, &g);
            if g.amax() <= opts.tolerance {
                let (active, _) = active_rows(&jac, &g, opts);
                if active.len() != m {
                    return (None, step); // a flat constraint: the feasible path decides
                }
                let (ja, _, row_scale) = scaled_rows(&jac, &g, &active);
                let Some(tangent) = Tangent::new(&ja, &row_scale, &u) else {
                    return (None, step);
                };
                if tangent.off_row_space(&u, opts.tolerance) <= KKT_TOLERANCE * (1.0 + u.norm()) {
                    let z = &tangent.null;
                    let minimum = (z.transpose() * &hess * z).cholesky().is_some();
                    let no_longer = u.norm_squared() <= u0.norm_squared();
                    let c = Correction {
                        residual: g.amax(),
                        u: u.iter().copied().collect(),
                        status: Status::Converged,
                        iterations: step,
                    };
                    return ((minimum && no_longer).then_some(c), step);
                }
            }
            // Outside Newton's quadratic neighbourhood (or not finite): leave
            // it to the globalised method.
            if now.is_nan() || now > 0.5 * last {
                return (None, step);
            }
            last = now;
        }
        (None, max_steps)
    }
}

/// At most this many Newton steps on the KKT conditions before the feasible
/// path takes over ([`CorrectionProblem::newton_kkt`]): quadratic convergence
/// from a start whose residual halves at each step needs about five.
const NEWTON_STEPS: usize = 6;

impl CorrectionProblem<'_> {
    /// The analytic Lagrangian Hessian at u for `weights` (multipliers),
    /// exactly symmetric as assembled (no symmetrising); phi, jac and g are
    /// scratch.
    #[allow(clippy::too_many_arguments)]
    fn exact_hessian(
        &mut self,
        u: &DVector<f64>,
        target: &[f64],
        weights: &[f64],
        hess: &mut DMatrix<f64>,
        phi: &mut [f64],
        jac: &mut DMatrix<f64>,
        g: &mut DVector<f64>,
    ) {
        if !self.hessian_from_poses(u.as_slice(), weights, hess) {
            self.evaluate_trial(u, target, Some((weights, &mut *hess)), phi, jac, g);
        }
    }
}

/// Whether the most the quadratic model could still take off ||u||^2 (the
/// full Newton step's decrease; the trust-region step's when it is inside the
/// radius) is below what the constraints' residuals leave undetermined:
/// meeting g_a only to |g_a| changes the optimal ||u||^2 by up to
/// sum |lambda_a g_a| (the multipliers are its sensitivities to the targets).
/// Asked after a refused step. Then, if u is also in J's row space to [`RESOLVED_KKT_TOLERANCE`],
/// it is a KKT point to the precision the constraints are met.
/// Without this the radius halves for dozens of iterations at a point whose
/// ||u|| agrees to 12 digits with the answer (the reliability sweep's
/// `max_iterations` from u_H).
fn below_resolution(
    hz: &DMatrix<f64>,
    cz: &DVector<f64>,
    step: &DVector<f64>,
    pred: f64,
    radius: f64,
    multipliers: &[f64],
    g: &DVector<f64>,
) -> bool {
    let full = if step.norm() < radius {
        pred
    } else {
        let f = tangent_minimiser(hz, cz, f64::INFINITY);
        -(cz.dot(&f) + 0.5 * f.dot(&(hz * &f)))
    };
    let undetermined: f64 = multipliers.iter().zip(g.iter()).map(|(l, r)| (l * r).abs()).sum();
    full.is_finite() && full <= undetermined
}

/// A trial that achieves less than this share of the predicted decrease is
/// refused (Nocedal & Wright's eta, Algorithm 4.1).
const ACCEPT_RATIO: f64 = 0.05;

/// A restoration step that takes less than this share of ||g||^2 off marks
/// a fit that is converging to a nonzero residual (Gauss-Newton on reachable
/// targets takes most of it per step). In the reliability sweep (seed 14) any
/// value from 0.001 to 0.01 detected the same unreachable targets, within 4
/// of 221.
const SLOW_RESTORATION: f64 = 0.01;

/// Gauss-Newton corrections that bring a tangential trial back onto g = 0.
const MAX_PROJECTIONS: usize = 8;

/// Nocedal & Wright's radius update (Algorithm 4.1): shrink after a poor
/// step, grow after a good one that reached the boundary.
fn update_radius(radius: &mut f64, ratio: f64, d_norm: f64) {
    if ratio < 0.25 {
        *radius = 0.25 * d_norm;
    } else if ratio > 0.75 && d_norm >= 0.8 * *radius {
        *radius *= 2.0;
    }
}

/// The active rows of J and g, each divided by its row's gradient norm (and
/// those norms).
fn scaled_rows(
    jac: &DMatrix<f64>,
    g: &DVector<f64>,
    active: &[usize],
) -> (DMatrix<f64>, DVector<f64>, Vec<f64>) {
    let mut ja = jac.select_rows(active);
    let mut ga = g.select_rows(active);
    let mut norms = Vec::with_capacity(active.len());
    for a in 0..active.len() {
        let s = ja.row(a).norm();
        ja.row_mut(a).unscale_mut(s);
        ga[a] /= s;
        norms.push(s);
    }
    (ja, ga, norms)
}

/// Least-norm solves with J: by J^T = Q R when the rows look independent
/// (R's diagonal within 1e-7 of its largest, a proxy for Gram's 1e-14 on
/// squared singular values), else by [`Gram`].
fn projector_of(ja: &DMatrix<f64>) -> Option<Projector> {
    if ja.nrows() <= ja.ncols() {
        if let Some((qr, r)) = independent_rows(ja) {
            return Some(Projector::Rows(qr.q(), r));
        }
    }
    Gram::new(ja).map(Projector::Gram)
}

/// J^T = Q R and its R when J's rows are independent by R's diagonal (within
/// 1e-7 of its largest): the one rank rule of the QR paths
/// ([`projector_of`], [`Tangent::new`]).
fn independent_rows(ja: &DMatrix<f64>) -> Option<(QR<f64, Dyn, Dyn>, DMatrix<f64>)> {
    let qr = ja.transpose().qr();
    let r = qr.r();
    let diag = r.diagonal().map(f64::abs);
    (diag.min() > 1e-7 * diag.max() && diag.max().is_finite()).then_some((qr, r))
}

/// The Levenberg-Marquardt step on ||g + J d|| with ||d|| <= radius (the
/// least-norm Gauss-Newton step when it fits), by the eigenvectors of J^T J
/// and the secular equation, and its predicted decrease of ||g||^2.
fn normal_step(gram: &Gram, ja: &DMatrix<f64>, ga: &DVector<f64>, radius: f64) -> (DVector<f64>, f64) {
    let (eig, range) = (&gram.eig, &gram.range);
    let jtg = ja.transpose() * ga;
    let a: Vec<f64> = range
        .iter()
        .map(|&i| eig.eigenvectors.column(i).dot(&jtg))
        .collect();
    let s: Vec<f64> = range.iter().map(|&i| eig.eigenvalues[i]).collect();
    let nu = secular_shift(&a, &s, radius);
    let mut d = DVector::zeros(ja.ncols());
    for (k, &i) in range.iter().enumerate() {
        d -= eig.eigenvectors.column(i) * (a[k] / (s[k] + nu));
    }
    let pred = ga.norm_squared() - (ga + ja * &d).norm_squared();
    (d, pred)
}

/// `min_x 1/2 x^T H x + c^T x  s.t. ||x|| <= r` for a symmetric H that may be
/// indefinite (Moré-Sorensen, by the eigenvectors of H): the shift nu of
/// (H + nu I) x = -c is at least -lambda_min(H); in the hard case a multiple
/// of the lowest eigenvector takes x to the boundary.
fn tangent_minimiser(h: &DMatrix<f64>, c: &DVector<f64>, r: f64) -> DVector<f64> {
    // The common case near the answer: H positive definite and its Newton
    // step inside the radius, which is then the minimiser (nu = 0). A
    // Cholesky factor settles it at a fraction of an eigendecomposition.
    if let Some(ch) = h.clone().cholesky() {
        let x = -ch.solve(c);
        let diag = ch.l_dirty().diagonal();
        let (lo, hi) = (diag.min(), diag.max());
        // Not for a nearly singular factor (a pivot below 1e-5 of the
        // largest): there the eigen path's floor decides whether the model is
        // flat or curved the wrong way.
        if lo * lo > 1e-10 * hi * hi && x.norm() <= r && x.iter().all(|v| v.is_finite()) {
            return x;
        }
    }
    let eig = h.clone().symmetric_eigen();
    let k = c.len();
    let a: Vec<f64> = (0..k).map(|i| eig.eigenvectors.column(i).dot(c)).collect();
    let (low, smin) = eig
        .eigenvalues
        .iter()
        .copied()
        .enumerate()
        .fold((0, f64::INFINITY), |b, (i, v)| if v < b.1 { (i, v) } else { b });
    let scale = eig.eigenvalues.amax().max(1e-300);
    let floor = 1e-12 * scale;
    let shift = if smin > floor { 0.0 } else { floor - smin };
    let s: Vec<f64> = eig.eigenvalues.iter().map(|v| v + shift).collect();
    let nu = secular_shift(&a, &s, r);
    let mut x = DVector::zeros(k);
    for i in 0..k {
        x -= eig.eigenvectors.column(i) * (a[i] / (s[i] + nu));
    }
    if shift > 0.0 {
        // Negative curvature: the minimiser lies on the boundary.
        let left = r * r - x.norm_squared();
        if left > 0.0 {
            let e = eig.eigenvectors.column(low);
            let sign = if e.dot(&x) >= 0.0 { 1.0 } else { -1.0 };
            // Solve ||x + tau e|| = r for tau of the sign that grows x.
            let b = e.dot(&x);
            let tau = -b + sign * (b * b + left).sqrt();
            x += e * tau;
        }
    }
    x
}

/// How far from J's row space (relative to 1 + ||u||) a KKT point may be.
const KKT_TOLERANCE: f64 = 1e-9;
/// The same, once no step the model can resolve shortens u any more
/// ([`below_resolution`]): the level the KKT tests check answers at.
const RESOLVED_KKT_TOLERANCE: f64 = 1e-8;

/// J^T J by its eigenvectors, split into the row space of J and its null
/// space: directions whose squared singular value is below 1e-14 of the
/// largest count as null (numerically dependent rows: more features than
/// joints, or nearly parallel gradients).
///
/// The eigenvectors come from the SVD of J itself, not from J^T J: forming
/// J^T J squares J's condition number, and with a singular value near the
/// null threshold its computed null vector leans into that weak direction by
/// about 1e-16 / sigma_weak^2 (4e-3 at sigma = 5e-7). The KKT test
/// ||Z^T u|| then never passes at an answer that is stationary to twelve
/// digits (the reliability sweep's `max_iterations` from u_H with M > rank).
struct Gram {
    eig: Eigen,
    range: Vec<usize>,
    null: Vec<usize>,
}

/// At most this many QR sweeps in [`Gram::new`]'s SVD before it gives up.
const SVD_SWEEPS: usize = 1000;

/// The eigen-pairs of J^T J: squared singular values and right singular vectors.
struct Eigen {
    eigenvalues: DVector<f64>,
    eigenvectors: DMatrix<f64>,
}

impl Gram {
    fn new(ja: &DMatrix<f64>) -> Option<Self> {
        let (m, n) = ja.shape();
        if !ja.iter().all(|v| v.is_finite()) {
            return None;
        }
        // A thin SVD returns min(m, n) right vectors; zero rows below J make
        // it square, so V spans all of R^n (the zero rows add nothing to J^T J).
        let square = if m < n {
            let mut p = DMatrix::zeros(n, n);
            p.rows_mut(0, m).copy_from(ja);
            p
        } else {
            ja.clone()
        };
        // nalgebra's own tolerance, with a bound on the sweeps (its default
        // has none); a 7 x 7 converges in a handful.
        let svd = square.try_svd(false, true, 5.0 * f64::EPSILON, SVD_SWEEPS)?;
        let v_t = svd.v_t?;
        let top = svd.singular_values.amax();
        if !(top > 0.0 && top.is_finite()) || v_t.nrows() != n {
            return None;
        }
        let (range, null) = (0..n).partition(|&i| svd.singular_values[i] > 1e-7 * top);
        let eigenvalues = svd.singular_values.map(|s| s * s);
        let eig = Eigen {
            eigenvalues,
            eigenvectors: v_t.transpose(),
        };
        Some(Self { eig, range, null })
    }

    /// (J^T J)^+ x.
    fn pinv_mul(&self, x: &DVector<f64>) -> DVector<f64> {
        let mut out = DVector::zeros(x.len());
        for &i in &self.range {
            let v = self.eig.eigenvectors.column(i);
            out += v * (v.dot(x) / self.eig.eigenvalues[i]);
        }
        out
    }
}

/// What the optimality phase needs of the (scaled) constraint rows at u:
/// the least-squares multipliers of J^T lambda = -2u and an orthonormal
/// basis of J's null space (no columns when the constraints fix u).
struct Tangent {
    lambda: DVector<f64>,
    null: DMatrix<f64>,
    /// Per column of `null`: the largest change of an (unscaled) constraint
    /// per unit step along it, max_a |row_scale_a (J z)_a|. 1e-16 for an
    /// exact null direction; larger for a weak one under the rank cut. Empty
    /// (all 0) for the exact null space of independent rows.
    binding: Vec<f64>,
}

impl Tangent {
    /// How far u is from J's row space, ||Z^T u|| over the null directions
    /// along which u's component could be removed while every constraint
    /// stays within `tolerance` (|z.u| * binding <= tolerance): 0 at a KKT
    /// point of min ||u||^2 s.t. g(u) = 0 (u = J^T lambda). A direction under
    /// the rank cut that u cannot leave without breaking the constraints
    /// binds them at this precision, so u may lie along it: the rank cut
    /// alone made u's component there look free, and the trust region then
    /// ran out of iterations at points that are KKT to 1e-11 in J's full rank
    /// (the reliability sweep's `max_iterations` from u_H).
    fn off_row_space(&self, u: &DVector<f64>, tolerance: f64) -> f64 {
        let along = self.null.tr_mul(u);
        along
            .iter()
            .enumerate()
            .filter(|(c, a)| a.abs() * self.binding.get(*c).unwrap_or(&0.0) <= tolerance)
            .map(|(_, a)| a * a)
            .sum::<f64>()
            .sqrt()
    }

    /// The tangent space of the scaled rows `ja` (each row divided by
    /// `row_scale`) at u.
    fn new(ja: &DMatrix<f64>, row_scale: &[f64], u: &DVector<f64>) -> Option<Self> {
        let (m, n) = ja.shape();
        if m < n {
            // Independent rows (the common case; the rank test of
            // [`projector_of`]): with J^T = QR the null space is the tail of
            // the Householder Q and J J^T = R^T R gives the multipliers, with
            // no n x n eigendecomposition and J's own condition number. That
            // null space is exact (J Z = 0 to rounding): nothing binds.
            if let Some((qr, r)) = independent_rows(ja) {
                let rhs = ja * u * -2.0;
                if let Some(lambda) = r
                    .tr_solve_upper_triangular(&rhs)
                    .and_then(|y| r.solve_upper_triangular(&y))
                {
                    let mut qt = DMatrix::identity(n, n);
                    qr.q_tr_mul(&mut qt);
                    let null = qt.rows(m, n - m).transpose();
                    return Some(Self {
                        lambda,
                        null,
                        binding: Vec::new(),
                    });
                }
            }
        }
        let gram = Gram::new(ja)?;
        let lambda = ja * gram.pinv_mul(&(u * -2.0));
        let mut null = DMatrix::zeros(n, gram.null.len());
        for (c, &i) in gram.null.iter().enumerate() {
            null.set_column(c, &gram.eig.eigenvectors.column(i));
        }
        let along = ja * &null;
        let binding = (0..null.ncols())
            .map(|c| {
                along
                    .column(c)
                    .iter()
                    .zip(row_scale)
                    .fold(0.0_f64, |m, (v, s)| m.max((v * s).abs()))
            })
            .collect();
        Some(Self {
            lambda,
            null,
            binding,
        })
    }
}

/// Least-norm solves with J: by J^T's QR factors when its rows are
/// independent (the common, cheap case), else by [`Gram`].
enum Projector {
    /// J^T's thin Q and R: J = R^T Q^T, so the least-norm x is Q R^-T r,
    /// accurate to J's condition number (J J^T's Cholesky squares it).
    Rows(DMatrix<f64>, DMatrix<f64>),
    Gram(Gram),
}

impl Projector {
    /// The least-norm x with J x = r (least squares when r is out of reach).
    fn least_norm(&self, ja: &DMatrix<f64>, r: &DVector<f64>) -> DVector<f64> {
        match self {
            Projector::Rows(q, rr) => match rr.tr_solve_upper_triangular(r) {
                Some(y) => q * y,
                None => DVector::from_element(ja.ncols(), f64::NAN),
            },
            Projector::Gram(g) => g.pinv_mul(&(ja.transpose() * r)),
        }
    }
}

/// x(nu) = -sum_i e_i a_i / (s_i + nu) over an orthonormal basis e_i with
/// s_i > 0: the smallest nu >= 0 with ||x(nu)|| <= r, by Newton's method on
/// 1/||x(nu)|| - 1/r (concave and increasing in nu, so the iterates rise
/// monotonically to the root).
fn secular_shift(a: &[f64], s: &[f64], r: f64) -> f64 {
    // nu does not change when a and r are scaled together; scaling keeps
    // the squares finite for absurd targets.
    let scale = a.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return 0.0;
    }
    let a: Vec<f64> = a.iter().map(|v| v / scale).collect();
    let r = r / scale;
    let norm2 = |nu: f64| {
        a.iter()
            .zip(s)
            .map(|(a, s)| a * a / ((s + nu) * (s + nu)))
            .sum::<f64>()
    };
    if norm2(0.0) <= r * r {
        return 0.0;
    }
    let mut nu = 0.0;
    for _ in 0..60 {
        let x2 = norm2(nu);
        let x = x2.sqrt();
        if (x - r).abs() <= 1e-10 * r {
            break;
        }
        let d3: f64 = a.iter().zip(s).map(|(a, s)| a * a / (s + nu).powi(3)).sum();
        // phi = 1/x - 1/r, phi' = d3 / x^3, Newton step -phi / phi'.
        let step = (1.0 / r - 1.0 / x) * x2 * x / d3;
        if !(step.is_finite() && step > 0.0) {
            break;
        }
        nu += step;
    }
    nu
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::correction::tests::*;
    use crate::features::Feature;

    /// The scene of benches/batch.rs: two proximity features off a 20-waypoint
    /// line, 64 pushes u_H = J_v^T F of 20 N turning around the vertical at
    /// waypoints 4 to 8. Under the merit-function SQP one of them ended
    /// `max_iterations` at ||u|| 12.9 (issue 14).
    fn batch_bench_problems() -> (FeatureSet, Trajectory, Deformation, Vec<(Vec<f64>, usize)>) {
        let robot = crate::test_support::panda();
        let q_a = crate::test_support::PANDA_HOME;
        let mut q_b = q_a;
        q_b[0] += 1.0;
        q_b[1] += 0.3;
        let xi = Trajectory::straight_line(&q_a, &q_b, 20).unwrap();
        let mut features = Vec::new();
        let mut objects = Vec::new();
        for (k, (s, r, angle)) in [(0.3, 0.06, 0.0), (0.7, 0.08, 2.4_f64)].into_iter().enumerate() {
            let q: Vec<f64> = q_a.iter().zip(&q_b).map(|(a, b)| a + s * (b - a)).collect();
            let p = robot.ee_pose(&q).unwrap().translation.vector;
            let name = format!("object{k}");
            features.push(Feature::proximity(&name, &name, 0.15 + 0.02 * k as f64, false));
            objects.push((name, [p.x + r * angle.cos(), p.y + r * angle.sin(), p.z - 0.03]));
        }
        let fs = FeatureSet::new(robot, features, objects).unwrap();
        let pushes = (0..64)
            .map(|k| {
                let index = 4 + k % 5;
                let angle = 2.0 * std::f64::consts::PI * k as f64 / 64.0;
                let (fx, fy) = (20.0 * angle.cos(), 20.0 * angle.sin());
                let jac = fs.robot().jacobian(xi.waypoint(index)).unwrap();
                let u = (0..7).map(|j| jac[(0, j)] * fx + jac[(1, j)] * fy).collect();
                (u, index)
            })
            .collect();
        (fs, xi, Deformation::windowed(20, 0.05, 5).unwrap(), pushes)
    }

    #[test]
    fn every_push_of_the_batch_bench_converges_no_longer_than_u_h() {
        let (fs, xi, d, pushes) = batch_bench_problems();
        let opts = CorrectionOptions::default();
        for (k, (u_h, index)) in pushes.iter().enumerate() {
            let target = fs.phi(&d.apply(&xi, u_h, *index).unwrap()).unwrap();
            let norm_h = u_h.iter().map(|v| v * v).sum::<f64>().sqrt();
            let mut p = CorrectionProblem::new(&fs, &xi, &d, *index, &[0, 1]).unwrap();
            for initial in [None, Some(&u_h[..])] {
                let c = p.solve_from(&target, &opts, initial).unwrap();
                assert!(c.converged(), "push {k} from {initial:?}: {c:?}");
                assert!(c.residual <= 1e-10, "push {k}: {c:?}");
                // A feasible start bounds the answer.
                if initial.is_some() {
                    assert!(c.norm() <= norm_h, "push {k}: {} > {norm_h}", c.norm());
                }
                // Independent check of the targets through the public deformation.
                let got = fs.phi(&d.apply(&xi, &c.u, *index).unwrap()).unwrap();
                for i in 0..2 {
                    assert!((got[i] - target[i]).abs() < 1e-8, "push {k}");
                }
                kkt_check(&fs, &xi, &d, *index, &[0, 1], &c);
            }
        }
    }

    /// From the human's push (or, where that fails, from the linearisation at
    /// 0, as `solve_free` does), Newton's method on the KKT conditions settles
    /// most of the batch bench's problems in a few steps, at the answer the
    /// feasible path reaches alone from the same start or at a shorter local
    /// minimum (an independent check: the two methods share no step), and
    /// every answer it keeps is a KKT point no longer than u_H.
    #[test]
    fn newton_from_u_h_agrees_with_the_feasible_path() {
        let (fs, xi, d, pushes) = batch_bench_problems();
        let opts = CorrectionOptions::default();
        let (mut by_newton, mut by_zero, mut shorter) = (0, 0, 0);
        // Targets of the pushes themselves, and of a tenth of them started at
        // the whole push (an answer much shorter than the start, as u*_Delta
        // of a feature the shifted push barely changes).
        let problems = pushes.iter().flat_map(|(u, i)| {
            let tenth: Vec<f64> = u.iter().map(|v| 0.1 * v).collect();
            [(u.clone(), u.clone(), *i), (u.clone(), tenth, *i)]
        });
        for (k, (u_h, u_target, index)) in problems.enumerate() {
            let (u_h, index) = (&u_h, &index);
            let target = fs.phi(&d.apply(&xi, &u_target, *index).unwrap()).unwrap();
            let mut p = CorrectionProblem::new(&fs, &xi, &d, *index, &[0, 1]).unwrap();
            let u0 = DVector::from_column_slice(u_h);
            let mut phi = vec![0.0; 2];
            let mut jac = DMatrix::zeros(2, 7);
            p.evaluate(u_h, &mut phi, &mut jac);
            if u_target == *u_h {
                // A start that meets its targets: `solve_from` runs the
                // feasible path alone, as before Newton.
                let free = p.solve_from(&target, &opts, Some(u_h)).unwrap();
                let path = p.solve_equalities(&target, &opts, u0.clone(), phi.clone(), jac.clone());
                assert_eq!(
                    (free.u.clone(), free.iterations),
                    (path.u, path.iterations),
                    "push {k}"
                );
            }
            let (mut newton, spent) = p.newton_kkt(&target, &opts, &u0, &u0, &phi, &jac);
            assert!(spent <= NEWTON_STEPS, "push {k}: {spent} steps");
            if newton.is_none() {
                // The second start of `solve_free`: the linearisation at 0.
                newton = p.newton_from_zero(&target, &opts, &u0).0;
                by_zero += usize::from(newton.is_some());
            }
            let Some(c) = newton else { continue };
            if u_target != *u_h {
                // A missed start: `solve_from` returns Newton's answer.
                let free = p.solve_from(&target, &opts, Some(u_h)).unwrap();
                assert_eq!(free.u, c.u, "push {k}: solve_from did not take Newton's answer");
            }
            by_newton += 1;
            assert_eq!(c.status, Status::Converged);
            assert!(
                c.iterations <= NEWTON_STEPS && c.residual <= opts.tolerance,
                "push {k}: {c:?}"
            );
            assert!(c.norm() <= u0.norm(), "push {k}: {} > {}", c.norm(), u0.norm());
            kkt_check(&fs, &xi, &d, *index, &[0, 1], &c);
            let path = p.solve_equalities(&target, &opts, u0.clone(), phi.clone(), jac.clone());
            assert!(path.converged(), "push {k}: {path:?}");
            // The same KKT point, or (two local minima) one no longer than
            // the feasible path's.
            let gap =
                c.u.iter()
                    .zip(&path.u)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
            if gap > 1e-6 * (1.0 + c.norm()) {
                assert!(
                    c.norm() <= path.norm() * (1.0 + 1e-9),
                    "push {k}: Newton {} is longer than the feasible path's {}",
                    c.norm(),
                    path.norm()
                );
                shorter += 1;
            }
        }
        // Not tuned shares: the test fails only if a start never settles one.
        assert!(by_newton > by_zero, "Newton's method from u_H settled none");
        assert!(
            by_zero > 0,
            "Newton's method from the linearisation at 0 settled none"
        );
        eprintln!(
            "newton_kkt settled {by_newton} of {} problems ({by_zero} from the linearisation at 0; \
             {shorter} at a shorter local minimum than the feasible path's)",
            2 * pushes.len()
        );
    }

    /// Efficiency on a straight line has a zero gradient at u = 0, which makes
    /// subsets that include it hard. Whatever the solver reports must be true.
    #[test]
    fn statuses_are_honest_when_efficiency_is_in_the_subset() {
        let (fs, xi) = scene();
        for d in [
            Deformation::windowed(20, 0.05, 5).unwrap(),
            Deformation::whole(20, 0.02).unwrap(),
        ] {
            let u_h = [0.5, 1.0, 0.0, 1.0, -0.5, 0.5, 1.0];
            let subset = [0usize, 1, 3];
            let xi_h = d.apply(&xi, &u_h, 6).unwrap();
            let all = fs.phi(&xi_h).unwrap();
            let target: Vec<f64> = subset.iter().map(|&i| all[i]).collect();
            let c =
                optimal_correction(&fs, &xi, &target, &d, 6, &subset, &CorrectionOptions::default()).unwrap();
            assert!(c.u.iter().all(|v| v.is_finite()) && c.residual.is_finite());
            if c.converged() {
                assert!(c.residual <= 1e-10);
                kkt_check(&fs, &xi, &d, 6, &subset, &c);
            } else {
                assert!(c.residual > 1e-10 || c.iterations == 50, "{c:?}");
            }
        }
    }

    /// The null-space basis must be orthonormal and annihilated by J even
    /// when the rows are nearly parallel. The eigenvectors of J^T J, which
    /// the optimality phase used before, square J's condition number.
    #[test]
    fn tangent_basis_is_exact_for_nearly_parallel_rows() {
        let mut rng = crate::rng::SplitMix64(7);
        for angle in [1.0, 1e-3, 1e-6] {
            let a = DVector::from_iterator(7, (0..7).map(|_| rng.next_normal()));
            let b = DVector::from_iterator(7, (0..7).map(|_| rng.next_normal()));
            let a = a.normalize();
            let b = (&b - &a * a.dot(&b)).normalize();
            let second = (&a * f64::cos(angle) + &b * f64::sin(angle)).transpose();
            let ja = DMatrix::from_rows(&[a.transpose(), second]);
            let u = DVector::from_iterator(7, (0..7).map(|_| rng.next_normal()));
            let t = Tangent::new(&ja, &[1.0, 1.0], &u).unwrap();
            assert_eq!(t.null.ncols(), 5);
            let off = (&ja * &t.null).amax();
            assert!(off < 1e-15, "angle {angle}: |J Z| = {off:e}");
            let eye = (t.null.transpose() * &t.null - DMatrix::identity(5, 5)).amax();
            assert!(eye < 1e-14, "angle {angle}: Z^T Z - I = {eye:e}");
            // lambda solves J J^T lambda = -2 J u.
            let r = (&ja * ja.transpose() * &t.lambda + &ja * &u * 2.0).amax();
            assert!(r < 1e-12 * (1.0 + t.lambda.amax()), "angle {angle}: {r:e}");
        }
    }

    /// J = U diag(s) V^T with a weak singular value (5e-7, kept in the row
    /// space) beside an exact null: a u along the weak right vector lies in
    /// J's row space, so the KKT test ||Z^T u|| must read 0. The null vectors
    /// of J^T J's eigendecomposition lean into the weak direction by about
    /// 1e-16 / 5e-7^2 (4e-4); the SVD of J's by 1e-16 / 5e-7 (2e-10).
    #[test]
    fn null_basis_is_exact_beside_a_weak_singular_value() {
        let mut rng = crate::rng::SplitMix64(11);
        let mut orthonormal = |r: usize, c: usize| {
            DMatrix::from_fn(r, c, |_, _| rng.next_normal())
                .qr()
                .q()
                .columns(0, c)
                .into_owned()
        };
        // Gram's path for more rows than joints, and for dependent rows.
        for (m, s) in [
            (8, vec![1.0, 0.8, 0.5, 0.3, 0.2, 5e-7, 0.0]),
            (6, vec![1.0, 0.6, 0.4, 0.2, 5e-7, 0.0]),
        ] {
            let k = s.len();
            let (u_left, v) = (orthonormal(m, k), orthonormal(7, k));
            let ja = &u_left * DMatrix::from_diagonal(&DVector::from_vec(s.clone())) * v.transpose();
            let weak = v.column(k - 2).into_owned();
            let t = Tangent::new(&ja, &vec![1.0; m], &weak).unwrap();
            assert_eq!(t.null.ncols(), 7 - (k - 1), "m = {m}: null space dimension");
            let off = t.off_row_space(&weak, 1e-10);
            assert!(off < 1e-8, "m = {m}: ||Z^T u|| = {off:e} for u in J's row space");
            let along = (&ja * &t.null).amax();
            assert!(along < 1e-15, "m = {m}: |J Z| = {along:e}");
        }
    }

    /// A direction under the rank cut (singular value 2e-8 of the scaled
    /// rows) is free for the KKT test only while u's component along it could
    /// be dropped within the tolerance: a component of 1 changes a constraint
    /// by 2e-8 x its row scale there, which binds at 1e-10 (u is then KKT),
    /// and a component of 1e-3 with row scale 1e-2 (2e-13) does not. An exact
    /// null direction is always free.
    #[test]
    fn weak_directions_bind_the_kkt_test_beyond_the_tolerance() {
        let mut rng = crate::rng::SplitMix64(5);
        let q = DMatrix::from_fn(7, 7, |_, _| rng.next_normal()).qr().q();
        // Seven rows (Gram's path), one of them dependent.
        let u_left = DMatrix::from_fn(7, 6, |_, _| rng.next_normal()).qr().q();
        let s = [1.0, 0.7, 0.4, 0.3, 0.2, 2e-8];
        let ja = &u_left * DMatrix::from_diagonal(&DVector::from_row_slice(&s)) * q.columns(0, 6).transpose();
        let (weak, exact) = (q.column(5).into_owned(), q.column(6).into_owned());
        for (along, scale, free) in [(1.0, 1.0, false), (1e-3, 1e-2, true)] {
            let t = Tangent::new(&ja, &[scale; 7], &(&weak * along)).unwrap();
            assert_eq!(t.null.ncols(), 2, "the weak direction is under the rank cut");
            let off = t.off_row_space(&(&weak * along), 1e-10);
            let want = if free { along } else { 0.0 };
            // The SVD resolves the weak direction to about 1e-16 / 2e-8.
            assert!(
                (off - want).abs() < 1e-8,
                "component {along}: ||Z^T u|| = {off:e}, want {want:e}"
            );
            let u = &weak * along + &exact * 0.5;
            let off = t.off_row_space(&u, 1e-10);
            let want = (want * want + 0.25_f64).sqrt();
            assert!(
                (off - want).abs() < 1e-8,
                "with an exact-null component: {off:e}, want {want:e}"
            );
        }
    }

    #[test]
    fn flat_feature_with_met_target_is_zero_and_unmet_is_degenerate() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let phi = fs.phi(&xi).unwrap();
        // The paper's vase case: the feature is flat and already at its target.
        let c = optimal_correction(&fs, &xi, &[phi[2]], &d, 6, &[2], &CorrectionOptions::default()).unwrap();
        assert_eq!(c.status, Status::Converged);
        assert_eq!(c.norm(), 0.0);
        // Flat and asked to change: no correction can do it.
        let c = optimal_correction(
            &fs,
            &xi,
            &[phi[2] + 0.5],
            &d,
            6,
            &[2],
            &CorrectionOptions::default(),
        )
        .unwrap();
        assert_eq!(c.status, Status::Degenerate);
        assert!(c.u.iter().all(|v| v.is_finite()));
        assert!((c.residual - 0.5).abs() < 1e-9);
    }

    #[test]
    fn unreachable_target_is_flagged_with_a_least_squares_fit() {
        let (fs, xi) = scene();
        let d = Deformation::windowed(20, 0.05, 5).unwrap();
        let phi = fs.phi(&xi).unwrap();
        // Only five waypoints move and each contributes at most 1.
        let target = [phi[0] + 10.0];
        let c = optimal_correction(&fs, &xi, &target, &d, 6, &[0], &CorrectionOptions::default()).unwrap();
        assert_eq!(c.status, Status::Infeasible, "{c:?}");
        assert!(c.u.iter().all(|v| v.is_finite()));
        // The fit did move toward the target: the residual shrank from 10.
        assert!(c.residual < 10.0 && c.residual > 5.0, "{c:?}");
    }
}
