//! The planner's outer loop: trust-region SQP steps accepted on the ratio
//! of actual to predicted improvement, termination, and the penalty schedule
//! mu for collisions.

use super::collisions::MU_MAX;
use super::problem::{Bounds, QpData};
use super::*;
use crate::error::Result;
use crate::interrupt;
use crate::trajectory::Trajectory;

/// Distance (rad) within which a QP solution counts as on a joint limit and
/// is put exactly on it.
pub(super) const LIMIT_SNAP: f64 = 1e-6;
/// The trust box used when asking whether any progress is possible at all.
pub(super) const UNBOUNDED_RADIUS: f64 = 1e3;

impl<'a> Problem<'a> {
    pub(super) fn run(&mut self, xi: Trajectory, opts: &PlannerOptions) -> Result<Plan> {
        let dof = self.dof;
        let n = self.n_interior() * dof;
        let interior = dof..dof + n;
        let mut cand = self.point(xi.clone());
        let mut cur = self.point(xi);
        self.evaluate(&mut cur)?;
        let mut model = self.new_model();
        self.linearise(&cur, opts.feature_curvature, &mut model);
        let mut bounds = Bounds {
            lo: vec![0.0; n],
            hi: vec![0.0; n],
            by_trust: vec![(false, false); n],
        };
        let mut qp = QpData::new(dof, self.n_interior());
        let mut delta = opts.trust_radius;
        let mut iterations = 0;
        let status = loop {
            let status = loop {
                // An interrupted plan stops like one out of iterations; `run` then
                // reports the interruption instead.
                if iterations >= opts.max_iterations || interrupt::requested() {
                    break PlanStatus::MaxIterations;
                }
                let mu = self.mu();
                let x = &cur.xi.as_slice()[interior.clone()];
                self.step_bounds(x, delta, &mut bounds);
                let Some(mut d) = self.solve_qp(&model, &bounds, &mut qp) else {
                    break PlanStatus::Failed;
                };
                let Bounds { lo, hi, by_trust } = &bounds;
                iterations += 1;
                // Put variables the QP left a hair inside a joint limit onto it.
                for c in 0..n {
                    let (ql, qh) = self.limits[c % dof];
                    if !by_trust[c].1 && hi[c] - d[c] < LIMIT_SNAP {
                        d[c] = qh - x[c];
                    } else if !by_trust[c].0 && d[c] - lo[c] < LIMIT_SNAP {
                        d[c] = ql - x[c];
                    }
                }
                let limited = d.iter().zip(by_trust).any(|(v, &(tl, th))| {
                    (th && *v >= delta * (1.0 - 1e-5)) || (tl && *v <= -delta * (1.0 - 1e-5))
                });
                let pred = self.promised(&model, &d);
                let threshold = opts.tolerance * cur.merit(mu).abs().max(1e-3);
                cand.xi.as_mut_slice().copy_from_slice(cur.xi.as_slice());
                for (c, (v, s)) in cand.xi.as_mut_slice()[interior.clone()]
                    .iter_mut()
                    .zip(&d)
                    .enumerate()
                {
                    let (ql, qh) = self.limits[c % dof];
                    *v = (*v + s).clamp(ql, qh);
                }
                self.evaluate(&mut cand)?;
                let actual = cur.merit(mu) - cand.merit(mu);
                if !limited && pred <= threshold {
                    if actual > 0.0 {
                        std::mem::swap(&mut cur, &mut cand);
                        if self.collide.is_some() {
                            self.linearise(&cur, opts.feature_curvature, &mut model);
                        }
                    }
                    break PlanStatus::Converged;
                }
                let ratio = if pred > 0.0 {
                    actual / pred
                } else {
                    f64::NEG_INFINITY
                };
                if ratio > 0.1 {
                    std::mem::swap(&mut cur, &mut cand);
                    self.linearise(&cur, opts.feature_curvature, &mut model);
                    if ratio > 0.75 {
                        delta = (1.5 * delta).min(opts.trust_radius);
                    }
                } else {
                    delta *= 0.5;
                    if delta < opts.min_trust_radius {
                        // Is any progress possible at all? Minimise the model over
                        // the joint limits alone.
                        let x = &cur.xi.as_slice()[interior.clone()];
                        self.step_bounds(x, UNBOUNDED_RADIUS, &mut bounds);
                        break match self.solve_qp(&model, &bounds, &mut qp) {
                            None => PlanStatus::Failed,
                            Some(d) if self.promised(&model, &d) <= threshold => PlanStatus::Converged,
                            Some(_) => PlanStatus::Stalled,
                        };
                    }
                }
            };
            // Still in collision at a stationary point of the merit: weigh the
            // violation more and go on (TrajOpt's penalty loop).
            let margin = self.collide.as_ref().map(|c| c.scene.margin());
            if let (Some(m), Some(c)) = (margin, self.collide.as_mut()) {
                // (A collision at the fixed start or goal no weight can move.)
                let violated = m - cur.least_free > COLLISION_TOLERANCE;
                let stopped = matches!(status, PlanStatus::Converged | PlanStatus::Stalled);
                if violated && stopped && c.mu < MU_MAX && iterations < opts.max_iterations {
                    c.mu *= 10.0;
                    delta = opts.trust_radius;
                    continue;
                }
            }
            break status;
        };
        let (status, min_distance) = match &self.collide {
            None => (status, None),
            Some(c) => {
                let least = (c.scene.n_pairs() > 0).then_some(cur.least);
                let violated = c.scene.margin() - cur.least > COLLISION_TOLERANCE;
                let status = if violated && status != PlanStatus::Failed {
                    PlanStatus::Infeasible
                } else {
                    status
                };
                (status, least)
            }
        };
        Ok(Plan {
            cost: cur.cost(),
            feature_cost: cur.feature,
            smoothness_cost: cur.smooth,
            xi: cur.xi,
            status,
            iterations,
            min_distance,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Feature;
    use crate::planner::tests::*;
    use crate::test_support::{panda, PANDA_HOME};

    #[test]
    fn plan_meets_endpoints_and_limits_and_lowers_the_cost() {
        let fs = scene();
        for theta in [[1.0, 0.5, 0.0], [1.0, 0.5, 2.0], [-1.0, 0.0, 0.0]] {
            let p = plan(
                &fs,
                &theta,
                &PANDA_HOME,
                &goal(),
                T,
                None,
                &PlannerOptions::default(),
            )
            .unwrap();
            assert_eq!(p.status, PlanStatus::Converged, "theta {theta:?}: {:?}", p.status);
            assert!(p.iterations > 1);
            assert_eq!(p.xi.n_waypoints(), T);
            assert_eq!(p.xi.waypoint(0), &PANDA_HOME[..]);
            assert_eq!(p.xi.waypoint(T - 1), &goal()[..]);
            within_limits(fs.robot(), &p.xi);
            let (total, feature, smooth) = trajectory_cost(&fs, &theta, &p.xi, 1.0).unwrap();
            assert!((total - p.cost).abs() < 1e-12 * (1.0 + total.abs()));
            assert!((feature - p.feature_cost).abs() < 1e-12 * (1.0 + feature.abs()));
            assert!((smooth - p.smoothness_cost).abs() < 1e-12 * (1.0 + smooth));
            let (seed_cost, _, _) = trajectory_cost(&fs, &theta, &line(), 1.0).unwrap();
            assert!(
                p.cost < seed_cost - 1e-3,
                "theta {theta:?}: {} vs seed {seed_cost}",
                p.cost
            );
        }
    }

    #[test]
    fn endpoints_are_exact_even_where_the_line_rounds() {
        let fs = scene();
        let start = [
            -0.426815,
            0.547088,
            -0.11665490838874838,
            -1.361754,
            0.064141,
            1.905179,
            0.3,
        ];
        let goal = [0.5, 0.2, 0.23775550839117313, -1.7, 0.1, 1.6, 0.23775550839117313];
        let p = plan(
            &fs,
            &[1.0, 1.0, 0.0],
            &start,
            &goal,
            9,
            None,
            &PlannerOptions::default(),
        )
        .unwrap();
        assert_eq!(p.xi.waypoint(0), &start[..]);
        assert_eq!(p.xi.waypoint(8), &goal[..]);
        let mut seed = p.xi.clone();
        seed.waypoint_mut(8)[2] += 1e-12;
        let q = plan(
            &fs,
            &[1.0, 1.0, 0.0],
            &start,
            &goal,
            9,
            Some(&seed),
            &PlannerOptions::default(),
        )
        .unwrap();
        assert_eq!(q.xi.waypoint(8), &goal[..]);
    }

    #[test]
    fn zero_weights_give_the_straight_line() {
        let fs = scene();
        // A seed bent away from the line: the smoothness optimum with fixed
        // endpoints is the evenly spaced line, whatever the seed.
        let mut seed = line();
        for t in 1..T - 1 {
            let s = (std::f64::consts::PI * t as f64 / (T - 1) as f64).sin();
            for (j, v) in seed.waypoint_mut(t).iter_mut().enumerate() {
                *v += 0.4 * s * if j % 2 == 0 { 1.0 } else { -0.5 };
            }
        }
        let opts = PlannerOptions {
            smoothness: 0.7,
            ..Default::default()
        };
        let p = plan(&fs, &[0.0; 3], &PANDA_HOME, &goal(), T, Some(&seed), &opts).unwrap();
        assert_eq!(p.status, PlanStatus::Converged);
        let want = line();
        for (a, b) in p.xi.as_slice().iter().zip(want.as_slice()) {
            assert!((a - b).abs() < 1e-7, "{a} vs {b}");
        }
        // The closed-form cost of the line: w_s (T-1) ||(goal - start)/(T-1)||^2.
        let d2: f64 = PANDA_HOME
            .iter()
            .zip(goal())
            .map(|(a, b)| (b - a) * (b - a))
            .sum();
        assert!((p.smoothness_cost - 0.7 * d2 / (T - 1) as f64).abs() < 1e-10);
        assert_eq!(p.feature_cost, 0.0);
        // From the line itself there is nothing to do: one QP confirms it.
        let q = plan(&fs, &[0.0; 3], &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert_eq!((q.status, q.iterations), (PlanStatus::Converged, 1));
        assert_eq!(q.xi, want);
    }

    #[test]
    fn a_limit_the_optimum_wants_to_cross_is_held_exactly() {
        let (fs, start, goal) = limit_scene(panda());
        let hi = fs.robot().joint_limits()[0].1;
        let opts = PlannerOptions {
            tolerance: 1e-12,
            ..Default::default()
        };
        let p = plan(&fs, &[-5.0], &start, &goal, 8, None, &opts).unwrap();
        assert_eq!(p.status, PlanStatus::Converged);
        within_limits(fs.robot(), &p.xi);
        for t in 1..7 {
            let v = p.xi.waypoint(t)[0];
            assert!((v - hi).abs() < 1e-12, "waypoint {t}: joint 0 at {v}, limit {hi}");
        }
        // At the limit the cost still falls outward: d cost / d q0 < 0.
        let g = total_gradient(&fs, &[-5.0], &p.xi, 1.0);
        for t in 1..7 {
            assert!(
                g[(t - 1) * 7] < -1e-3,
                "waypoint {t}: gradient {}",
                g[(t - 1) * 7]
            );
        }
        assert_eq!(assert_kkt(&fs, &[-5.0], &p, 1.0), 6);
    }

    #[test]
    fn kkt_holds_at_the_returned_plan() {
        let fs = scene();
        let opts = PlannerOptions {
            tolerance: 1e-12,
            max_iterations: 300,
            smoothness: 0.5,
            ..Default::default()
        };
        for theta in [[1.0, 0.5, 0.0], [1.0, 0.5, 2.0], [-1.0, 0.3, 0.5]] {
            let mut g = PANDA_HOME;
            g[0] += 0.5;
            let p = plan(&fs, &theta, &PANDA_HOME, &g, 7, None, &opts).unwrap();
            assert_eq!(p.status, PlanStatus::Converged, "theta {theta:?}");
            assert_kkt(&fs, &theta, &p, 0.5);
        }
    }

    #[test]
    fn proximity_weights_push_away_and_pull_toward() {
        let fs = scene();
        let base = min_distance(&fs, &line(), 0);
        let opts = PlannerOptions::default();
        let away = plan(&fs, &[2.0, 0.0, 0.0], &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        let toward = plan(&fs, &[-2.0, 0.0, 0.0], &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert!(away.converged() && toward.converged());
        let (a, t) = (min_distance(&fs, &away.xi, 0), min_distance(&fs, &toward.xi, 0));
        assert!(a > base + 0.02, "repelled: {a} vs line {base}");
        assert!(t < base - 0.02, "attracted: {t} vs line {base}");
    }

    #[test]
    fn replanning_from_the_previous_plan_is_quicker() {
        let fs = scene();
        let opts = PlannerOptions::default();
        let theta = [1.0, 0.5, 1.0];
        let cold = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        let nudged = [1.1, 0.45, 1.0];
        let warm = plan(&fs, &nudged, &PANDA_HOME, &goal(), T, Some(&cold.xi), &opts).unwrap();
        let fresh = plan(&fs, &nudged, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert!(warm.converged() && fresh.converged());
        assert!(
            warm.iterations < fresh.iterations,
            "{} vs {}",
            warm.iterations,
            fresh.iterations
        );
        assert!((warm.cost - fresh.cost).abs() < 1e-5 * fresh.cost.abs());
        // Seeded by its own converged answer, the planner stops at once.
        let again = plan(&fs, &nudged, &PANDA_HOME, &goal(), T, Some(&warm.xi), &opts).unwrap();
        assert_eq!((again.status, again.iterations), (PlanStatus::Converged, 1));
    }

    #[test]
    fn the_linear_model_reaches_the_same_plan_more_slowly() {
        let fs = scene();
        let theta = [1.0, 0.5, 0.0];
        let mut g = PANDA_HOME;
        g[0] += 0.5;
        let curved = plan(&fs, &theta, &PANDA_HOME, &g, 8, None, &PlannerOptions::default()).unwrap();
        let opts = PlannerOptions {
            feature_curvature: false,
            max_iterations: 2000,
            ..Default::default()
        };
        let linear = plan(&fs, &theta, &PANDA_HOME, &g, 8, None, &opts).unwrap();
        assert!(curved.converged());
        assert!(linear.iterations > curved.iterations);
        assert!((linear.cost - curved.cost).abs() < 1e-4 * curved.cost.abs());
    }

    #[test]
    fn statuses_are_honest() {
        let fs = scene();
        let theta = [1.0, 0.5, 1.0];
        let opts = PlannerOptions {
            max_iterations: 1,
            ..Default::default()
        };
        let p = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert_eq!(p.status, PlanStatus::MaxIterations);
        assert!(!p.converged());
        assert_eq!(p.iterations, 1);
        assert_eq!(p.status.as_str(), "max_iterations");
        // Never worse than the seed, and still a valid trajectory.
        let (seed_cost, _, _) = trajectory_cost(&fs, &theta, &line(), 1.0).unwrap();
        assert!(p.cost <= seed_cost);
        within_limits(fs.robot(), &p.xi);
        // A trust region that may not move at all: the plan stays at the seed
        // and says it stalled rather than converged.
        let opts = PlannerOptions {
            trust_radius: 1e-9,
            min_trust_radius: 1e-9,
            ..Default::default()
        };
        let p = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        assert_eq!(p.status, PlanStatus::MaxIterations);
    }

    /// A feature clamped at 1 has a kink: wanting the end effector higher
    /// drives waypoints onto it, where the one-sided gradient promises an
    /// improvement no step delivers. That is a stall, not convergence. (The
    /// clamp is a learned feature's [0, 1] normalisation of a linear net on
    /// the end effector's height.)
    #[test]
    fn a_kink_is_reported_as_a_stall() {
        let robot = panda();
        let mut goal = PANDA_HOME;
        goal[0] += 1.0;
        let line = Trajectory::straight_line(&PANDA_HOME, &goal, 10).unwrap();
        let z = robot.ee_pose(line.waypoint(5)).unwrap().translation.vector.z;
        let clamped_height = |table_z: f64| {
            let mut w = nalgebra::DMatrix::zeros(1, crate::features::raw_state_dim(0));
            w[(0, 2)] = 1.0; // the end effector's height
            let mut mlp =
                crate::mlp::Mlp::new(vec![(w, nalgebra::DVector::from_element(1, -table_z))], 0.01).unwrap();
            mlp.set_normalization(0.0, 0.5).unwrap();
            FeatureSet::new(robot.clone(), vec![Feature::learned("h", mlp)], vec![]).unwrap()
        };
        let fs = clamped_height(z - 0.48);
        let p = plan(
            &fs,
            &[-5.0],
            &PANDA_HOME,
            &goal,
            10,
            None,
            &PlannerOptions::default(),
        )
        .unwrap();
        assert_eq!(p.status, PlanStatus::Stalled);
        assert_eq!(p.status.as_str(), "stalled");
        within_limits(fs.robot(), &p.xi);
        let (seed_cost, _, _) = trajectory_cost(&fs, &[-5.0], &line, 1.0).unwrap();
        assert!(p.cost < seed_cost);
        // Already past the kink everywhere, the feature is flat: converged at once.
        let fs = clamped_height(z - 0.51);
        let p = plan(
            &fs,
            &[-5.0],
            &PANDA_HOME,
            &goal,
            10,
            None,
            &PlannerOptions::default(),
        )
        .unwrap();
        assert_eq!((p.status, p.iterations), (PlanStatus::Converged, 1));
    }
}
