//! The planner's collision constraints: link-obstacle distances at the
//! waypoints and at [`SEGMENT_SUBSTEPS`] - 1 evenly spaced points of every
//! joint-space segment between them, linearised at x_k into QP rows, and the
//! exact l1 violation of the merit.

use crate::collision::CollisionScene;
use crate::kinematics::{Frames, Robot};
use crate::trajectory::Trajectory;

/// Link-obstacle distances below margin + this (m) are linearised into each
/// QP; a step that brings a farther one inside the margin is rejected by the
/// exact merit, which counts them all. Chosen for speed, not accuracy: 0.1 m
/// gave 380 rows in the first QP of the benchmark's attracted replan, 0.03 m
/// gives 38, ending at the same clearance (20.0 mm).
pub(super) const ACTIVE_DISTANCE: f64 = 0.03;
/// Each segment between waypoints is checked at s = k / SEGMENT_SUBSTEPS,
/// k = 1 .. SEGMENT_SUBSTEPS - 1. With its midpoint alone (2), plans sat on
/// the margin at a waypoint and at the midpoint and swung through the object
/// between them: on 60 generated dev scenes, 5 first plans were inside an
/// object at a tenth of a segment (by 2 cm at worst, the simulated arm
/// pressing on it with 1,200 N) and 27 below the margin. Quarters (4) still
/// left 2 of those 60 inside an object (by 3.6 mm). With eighths, of 150 dev
/// first plans scanned at 40 points per segment none went inside an object
/// between its constraint points (4 `infeasible` ones missed the margin at
/// the points themselves). The value is the coarsest that passed that scan,
/// so plans can still dip a few mm under the margin between eighths (29 of
/// the 150 by more than 1 mm).
pub const SEGMENT_SUBSTEPS: usize = 8;
/// The largest collision violation (m) a plan may keep and still meet its
/// constraints.
pub const COLLISION_TOLERANCE: f64 = 1e-4;
/// First and largest l1 penalty weight mu (cost per metre of violation).
pub(super) const MU_START: f64 = 10.0;
pub(super) const MU_MAX: f64 = 1e5;

/// One linearised distance: value at x_k and gradient in the joint space of
/// the (at most two) interior waypoints its configuration mixes.
pub(super) struct Row {
    pub(super) value: f64,
    pub(super) grad: Vec<f64>,
    /// (interior waypoint index, weight): the configuration is
    /// sum weight * q, a point of a segment or a waypoint.
    pub(super) parts: Vec<(usize, f64)>,
}

/// a_r^T x for a row over the interior waypoints' coordinates (`dof` per waypoint).
pub(super) fn row_dot(row: &Row, dof: usize, x: &[f64]) -> f64 {
    row.parts
        .iter()
        .map(|&(w, f)| {
            f * row
                .grad
                .iter()
                .zip(&x[w * dof..(w + 1) * dof])
                .map(|(g, v)| g * v)
                .sum::<f64>()
        })
        .sum()
}

/// The collision side of a solve.
pub(super) struct Collide<'a> {
    pub(super) scene: &'a CollisionScene,
    pub(super) robot: &'a Robot,
    pub(super) mu: f64,
    pub(super) frames: Frames,
    pub(super) q: Vec<f64>,
    pub(super) d: Vec<f64>,
    /// Where distances are taken: (a, b, s) is (1 - s) q_a + s q_b (a == b:
    /// the waypoint itself). Every waypoint and the inner points of every
    /// segment ([`SEGMENT_SUBSTEPS`]); the fixed endpoints only count towards
    /// the plan's clearance.
    pub(super) points: Vec<(usize, usize, f64)>,
    pub(super) rows: Vec<Row>,
    /// Per (capsule, obstacle): the closest sphere's pair index and distance.
    pub(super) closest: Vec<(usize, f64)>,
    pub(super) sphere_capsule: Vec<usize>,
}

impl<'a> Collide<'a> {
    pub(super) fn new(scene: &'a CollisionScene, robot: &'a Robot, n_waypoints: usize) -> Self {
        let points = (0..n_waypoints)
            .map(|t| (t, t, 0.0))
            .chain((0..n_waypoints - 1).flat_map(|t| {
                (1..SEGMENT_SUBSTEPS).map(move |k| (t, t + 1, k as f64 / SEGMENT_SUBSTEPS as f64))
            }))
            .collect();
        Self {
            scene,
            robot,
            mu: MU_START,
            frames: robot.new_frames(),
            q: vec![0.0; robot.dof()],
            d: vec![0.0; scene.n_pairs()],
            points,
            rows: Vec::new(),
            closest: vec![(0, f64::INFINITY); scene.capsules().len() * scene.obstacles().len()],
            sphere_capsule: scene.sphere_capsules(),
        }
    }

    /// `self.closest` from the pair distances in `self.d`.
    pub(super) fn reduce(&mut self) {
        let no = self.scene.obstacles().len();
        self.closest.fill((0, f64::INFINITY));
        for (s, &c) in self.sphere_capsule.iter().enumerate() {
            for k in 0..no {
                let r = s * no + k;
                let slot = &mut self.closest[c * no + k];
                if self.d[r] < slot.1 {
                    *slot = (r, self.d[r]);
                }
            }
        }
    }

    pub(super) fn forward(&mut self, xi: &Trajectory, (a, b, s): (usize, usize, f64)) {
        let (qa, qb) = (xi.waypoint(a), xi.waypoint(b));
        for (v, (x, y)) in self.q.iter_mut().zip(qa.iter().zip(qb)) {
            *v = if a == b { *x } else { (1.0 - s) * x + s * y };
        }
        self.robot.forward(&self.q, &mut self.frames);
    }

    /// (sum over points and pairs of max(0, margin - d), smallest d, smallest
    /// d where a variable moves it: not at the fixed start and goal).
    pub(super) fn violation(&mut self, xi: &Trajectory) -> (f64, f64, f64) {
        let m = self.scene.margin();
        let last = xi.n_waypoints() - 1;
        let (mut sum, mut least, mut free) = (0.0, f64::INFINITY, f64::INFINITY);
        for k in 0..self.points.len() {
            let (a, b, s) = self.points[k];
            let fixed = a == b && (a == 0 || a == last);
            self.forward(xi, (a, b, s));
            self.scene
                .distances_into(self.robot, &self.frames, &mut self.d, None);
            self.reduce();
            for &(_, v) in &self.closest {
                sum += (m - v).max(0.0);
                least = least.min(v);
                if !fixed {
                    free = free.min(v);
                }
            }
        }
        (sum, least, free)
    }

    /// The rows of the pairs within margin + ACTIVE_DISTANCE at xi.
    pub(super) fn linearise(&mut self, xi: &Trajectory) {
        let dof = self.robot.dof();
        let n = xi.n_waypoints();
        let reach = self.scene.margin() + ACTIVE_DISTANCE;
        self.rows.clear();
        for k in 0..self.points.len() {
            let (a, b, s) = self.points[k];
            let parts: Vec<(usize, f64)> = if a == b {
                vec![(a, 1.0)]
            } else {
                vec![(a, 1.0 - s), (b, s)]
            }
            .into_iter()
            .filter(|&(w, _)| 0 < w && w < n - 1)
            .map(|(w, f)| (w - 1, f))
            .collect();
            if parts.is_empty() {
                continue;
            }
            self.forward(xi, (a, b, s));
            self.scene
                .distances_into(self.robot, &self.frames, &mut self.d, None);
            self.reduce();
            // Gradients of the active closest pairs only.
            for &(r, v) in &self.closest {
                if v < reach {
                    let mut grad = vec![0.0; dof];
                    self.scene.pair_gradient(self.robot, &self.frames, r, &mut grad);
                    self.rows.push(Row {
                        value: v,
                        grad,
                        parts: parts.clone(),
                    });
                }
            }
        }
    }

    /// grad d . step for one row.
    pub(super) fn linear(&self, row: &Row, step: &[f64]) -> f64 {
        row_dot(row, self.robot.dof(), step)
    }

    /// mu * (linearised violation now - after `step`).
    pub(super) fn predicted_gain(&self, step: &[f64]) -> f64 {
        let m = self.scene.margin();
        let gain: f64 = self
            .rows
            .iter()
            .map(|r| (m - r.value).max(0.0) - (m - r.value - self.linear(r, step)).max(0.0))
            .sum();
        self.mu * gain
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use crate::planner::tests::*;
    use crate::planner::*;
    use crate::test_support::{panda, PANDA_HOME};

    fn panda_urdf() -> std::path::PathBuf {
        crate::test_support::pybullet_data().join("franka_panda/panda.urdf")
    }

    fn sphere_at(name: &str, c: [f64; 3], r: f64) -> crate::collision::Obstacle {
        crate::collision::Obstacle::new(name, crate::collision::Shape::Sphere { radius: r }, c).unwrap()
    }

    #[test]
    fn an_obstacle_on_the_path_is_avoided_by_the_margin() {
        let fs = scene();
        let robot = fs.robot();
        let theta = [1.0, 0.5, 0.0];
        let opts = PlannerOptions::default();
        let free = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        // A ball 4 cm below the unconstrained plan's end effector half way.
        let p = robot.ee_pose(free.xi.waypoint(10)).unwrap().translation.vector;
        let obstacles = vec![sphere_at("ball", [p.x, p.y, p.z - 0.04], 0.05)];
        let cs = CollisionScene::from_urdf(robot, &panda_urdf(), obstacles, 0.02, 0.05).unwrap();
        let before = cs.clearance(robot, &free.xi, SEGMENT_SUBSTEPS).unwrap().unwrap();
        assert!(
            before.distance < 0.0,
            "the unconstrained plan should hit the ball: {before:?}"
        );
        let p = plan_with_collisions(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts, Some(&cs)).unwrap();
        assert_eq!(p.status, PlanStatus::Converged, "{p:?}");
        // Waypoints and the segments' inner points: what the constraints cover.
        let after = cs.clearance(robot, &p.xi, SEGMENT_SUBSTEPS).unwrap().unwrap();
        assert!(after.distance >= 0.02 - COLLISION_TOLERANCE, "{after:?}");
        assert!((p.min_distance.unwrap() - after.distance).abs() < 1e-12);
        // Some pair sits on the margin: the constraint is what bends the plan.
        assert!(after.distance < 0.02 + 1e-3, "{after:?}");
        let lim = cs.joint_limits(robot);
        for q in p.xi.waypoints().skip(1).take(T - 2) {
            for (v, (lo, hi)) in q.iter().zip(&lim) {
                assert!(lo <= v && v <= hi);
            }
        }
        assert!(p.cost > free.cost, "the constrained optimum costs more");
    }

    #[test]
    fn an_unreachable_clearance_is_reported_as_infeasible() {
        let fs = scene();
        let robot = fs.robot();
        // A ball around the goal's end effector: the last interior waypoints cannot leave it.
        let g = robot.ee_pose(&goal()).unwrap().translation.vector;
        let cs = CollisionScene::from_urdf(
            robot,
            &panda_urdf(),
            vec![sphere_at("ball", g.into(), 0.15)],
            0.02,
            0.0,
        )
        .unwrap();
        let p = plan_with_collisions(
            &fs,
            &[1.0, 0.5, 0.0],
            &PANDA_HOME,
            &goal(),
            T,
            None,
            &PlannerOptions::default(),
            Some(&cs),
        )
        .unwrap();
        assert_eq!(p.status, PlanStatus::Infeasible);
        assert_eq!(p.status.as_str(), "infeasible");
        assert!(!p.converged());
        assert!(p.min_distance.unwrap() < 0.02 - COLLISION_TOLERANCE);
    }

    #[test]
    fn far_obstacles_change_nothing() {
        let fs = scene();
        let robot = fs.robot();
        let cs = CollisionScene::from_urdf(
            robot,
            &panda_urdf(),
            vec![sphere_at("far", [5.0, 5.0, 5.0], 0.1)],
            0.02,
            0.0,
        )
        .unwrap();
        let theta = [1.0, 0.5, 2.0];
        let opts = PlannerOptions::default();
        let a = plan(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts).unwrap();
        let b = plan_with_collisions(&fs, &theta, &PANDA_HOME, &goal(), T, None, &opts, Some(&cs)).unwrap();
        assert_eq!(a.xi, b.xi);
        assert_eq!((a.status, a.iterations), (b.status, b.iterations));
        assert!(a.min_distance.is_none() && b.min_distance.unwrap() > 4.0);
    }

    #[test]
    fn the_joint_margin_holds_where_the_optimum_wants_the_limit() {
        let (fs, start, goal) = limit_scene(panda());
        let hi = fs.robot().joint_limits()[0].1;
        let cs = CollisionScene::from_urdf(fs.robot(), &panda_urdf(), vec![], 0.02, 0.05).unwrap();
        let p = plan_with_collisions(
            &fs,
            &[-5.0],
            &start,
            &goal,
            8,
            None,
            &PlannerOptions::default(),
            Some(&cs),
        )
        .unwrap();
        assert_eq!(p.status, PlanStatus::Converged);
        for t in 1..7 {
            let v = p.xi.waypoint(t)[0];
            assert!((v - (hi - 0.05)).abs() < 1e-9, "waypoint {t}: joint 0 at {v}");
        }
    }

    #[test]
    fn a_scene_for_another_robot_is_refused() {
        let fs = scene();
        let other = Robot::from_urdf_file(&panda_urdf(), "panda_link7").unwrap();
        let cs = CollisionScene::from_urdf(&other, &panda_urdf(), vec![], 0.02, 0.0).unwrap();
        let r = plan_with_collisions(
            &fs,
            &[1.0, 0.0, 0.0],
            &PANDA_HOME,
            &goal(),
            T,
            None,
            &PlannerOptions::default(),
            Some(&cs),
        );
        assert!(matches!(r, Err(Error::Value { arg: "collision", .. })));
    }
}
