//! Criterion benchmarks of the hot paths of `corrigible` on the Franka Panda
//! (end effector `panda_grasptarget`) from pybullet_data.
//!
//! Run with `cargo bench --bench core`; see benches/README.md for results.
//! The Panda URDF is found through $PYBULLET_DATA, else by asking Python for
//! `pybullet_data.getDataPath()`.

use corrigible::collision::{CollisionScene, Obstacle, Shape};
use corrigible::correction::{optimal_correction_from, Correction, CorrectionOptions, CorrectionProblem};
use corrigible::deformation::Deformation;
use corrigible::diagnosis::{diagnose, DiagnosisOptions};
use corrigible::features::{Feature, FeatureSet};
use corrigible::kinematics::{IkOptions, Robot};
use corrigible::planner::{plan, plan_with_collisions, Plan, PlannerOptions, SEGMENT_SUBSTEPS};
use corrigible::trajectory::Trajectory;
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{DMatrix, Matrix6xX, Vector3};
use std::hint::black_box;
mod support;
use support::{panda, pybullet_data};

/// Start of the benchmark trajectory: well inside the limits, gripper over the table.
const Q_A: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8];
/// Correction index for T = 20; other lengths use the same fraction of the path.
const INDEX_T20: usize = 6;
/// Windowed deformation of the correction benchmarks.
const MU: f64 = 0.05;
const WINDOW: usize = 5;
/// Size of the simulated push: a horizontal force at the end effector, in N.
const PUSH_NEWTONS: f64 = 20.0;

/// End of the trajectory: the base turned by 1 rad and the shoulder by 0.3 rad.
fn q_b() -> [f64; 7] {
    let mut q = Q_A;
    q[0] += 1.0;
    q[1] += 0.3;
    q
}

/// The straight joint-space line from Q_A to q_b() with `t` waypoints.
fn trajectory(t: usize) -> Trajectory {
    Trajectory::straight_line(&Q_A, &q_b(), t).expect("valid straight line")
}

/// `m` proximity features, one per object, the objects a few centimetres
/// off the end-effector path and spread between 30% and 70% of the way,
/// where the corrections of these benchmarks land. The scene depends only
/// on `m`, not on the number of waypoints.
fn scene(m: usize) -> FeatureSet {
    let robot = panda();
    let (qa, qb) = (Q_A, q_b());
    let mut features = Vec::with_capacity(m);
    let mut objects = Vec::with_capacity(m);
    for k in 0..m {
        let s = if m == 1 {
            0.5
        } else {
            0.3 + 0.4 * k as f64 / (m - 1) as f64
        };
        let q: Vec<f64> = qa.iter().zip(&qb).map(|(a, b)| a + s * (b - a)).collect();
        let p = robot.ee_pose(&q).expect("valid configuration").translation.vector;
        // Offsets of 6 to 10 cm in directions that turn from object to object.
        let angle = 2.4 * k as f64;
        let r = 0.06 + 0.04 * ((k % 3) as f64 / 2.0);
        let offset = Vector3::new(r * angle.cos(), r * angle.sin(), -0.03 + 0.02 * (k % 4) as f64);
        let name = format!("object{k}");
        features.push(Feature::proximity(
            &name,
            &name,
            0.15 + 0.02 * (k % 3) as f64,
            false,
        ));
        objects.push((name, (p + offset).into()));
    }
    FeatureSet::new(robot, features, objects).expect("valid feature set")
}

/// The correction index of a T-waypoint trajectory: waypoint 6 of 20 scaled
/// to the same fraction of the path.
fn index_for(t: usize) -> usize {
    (INDEX_T20 as f64 * (t - 1) as f64 / 19.0).round() as usize
}

/// A realistic push: tau = J_v^T F for a 20 N horizontal force at the end
/// effector at waypoint `index`.
fn push(robot: &Robot, xi: &Trajectory, index: usize) -> Vec<f64> {
    let jac = robot.jacobian(xi.waypoint(index)).expect("valid configuration");
    let dir = Vector3::new(1.0, 1.0, 0.0).normalize();
    let force = dir * PUSH_NEWTONS;
    (0..robot.dof())
        .map(|j| jac[(0, j)] * force.x + jac[(1, j)] * force.y + jac[(2, j)] * force.z)
        .collect()
}

/// Everything one u* solve needs: Phi_S of the pushed trajectory is the target.
struct SolveCase {
    fs: FeatureSet,
    xi: Trajectory,
    deformation: Deformation,
    index: usize,
    subset: Vec<usize>,
    target: Vec<f64>,
    u_h: Vec<f64>,
    u_h_norm: f64,
    /// Start the solve at u_H, the known feasible point (explain_push does).
    from_push: bool,
}

impl SolveCase {
    fn new(t: usize, m: usize, subset: Vec<usize>, deformation: Deformation) -> Self {
        let fs = scene(m);
        let xi = trajectory(t);
        let index = index_for(t);
        let u_h = push(fs.robot(), &xi, index);
        let xi_h = deformation.apply(&xi, &u_h, index).expect("valid push");
        let all = fs.phi(&xi_h).expect("valid trajectory");
        let target = subset.iter().map(|&i| all[i]).collect();
        let u_h_norm = u_h.iter().map(|v| v * v).sum::<f64>().sqrt();
        Self {
            fs,
            xi,
            deformation,
            index,
            subset,
            target,
            u_h,
            u_h_norm,
            from_push: false,
        }
    }

    fn started_at_push(self) -> Self {
        Self {
            from_push: true,
            ..self
        }
    }

    fn solve(&self) -> Correction {
        optimal_correction_from(
            &self.fs,
            &self.xi,
            &self.target,
            &self.deformation,
            self.index,
            &self.subset,
            &CorrectionOptions::default(),
            self.from_push.then_some(&self.u_h[..]),
        )
        .expect("valid problem")
    }

    /// Solve once and insist on convergence: timing a failed solve says nothing.
    fn check(&self, label: &str) {
        let c = self.solve();
        assert!(c.converged(), "{label}: the u* solve did not converge: {c:?}");
        assert!(c.residual < 1e-8, "{label}: residual {} too large", c.residual);
        eprintln!(
            "{label}: converged in {} SQP iterations, residual {:.1e}, ||u*|| = {:.3} (||u_H|| = {:.3})",
            c.iterations,
            c.residual,
            c.norm(),
            self.u_h_norm
        );
    }
}

fn bench_fk_jacobian(c: &mut Criterion) {
    let robot = panda();
    let mut frames = robot.new_frames();
    let mut jac = Matrix6xX::zeros(robot.dof());
    c.bench_function("fk_jacobian", |b| {
        b.iter(|| {
            robot.forward(black_box(&Q_A), &mut frames);
            frames.jacobian_into(&robot, &mut jac);
            black_box(&jac);
        })
    });
}

fn bench_phi_jacobian(c: &mut Criterion) {
    let mut group = c.benchmark_group("phi_jacobian");
    for (t, m) in [(20, 2), (50, 2), (100, 2), (20, 5), (20, 10)] {
        let fs = scene(m);
        let xi = trajectory(t);
        let subset: Vec<usize> = (0..m).collect();
        let mut ws = fs.new_workspace();
        let mut phi = vec![0.0; m];
        let mut jac = DMatrix::zeros(m, xi.as_slice().len());
        // Every feature must matter somewhere on the path.
        fs.phi_subset_into(&xi, &subset, &mut ws, &mut phi, Some(&mut jac))
            .expect("valid trajectory");
        for k in 0..m {
            assert!(jac.row(k).norm() > 1e-3, "feature {k} is flat along the path");
        }
        group.bench_function(format!("T={t},M={m}"), |b| {
            b.iter(|| {
                fs.phi_subset_into(black_box(&xi), &subset, &mut ws, &mut phi, Some(&mut jac))
                    .unwrap();
                black_box((&phi, &jac));
            })
        });
    }
    group.finish();
}

fn bench_u_star(c: &mut Criterion) {
    let windowed = |t| Deformation::windowed(t, MU, WINDOW).expect("valid deformation");
    let cases = [
        ("T=20,M=2", SolveCase::new(20, 2, vec![0, 1], windowed(20))),
        ("T=20,M=2,subset=1", SolveCase::new(20, 2, vec![0], windowed(20))),
        (
            "T=20,M=2,from_u_H",
            SolveCase::new(20, 2, vec![0, 1], windowed(20)).started_at_push(),
        ),
        ("T=50,M=2", SolveCase::new(50, 2, vec![0, 1], windowed(50))),
        ("T=100,M=2", SolveCase::new(100, 2, vec![0, 1], windowed(100))),
        (
            "T=20,M=2,whole",
            SolveCase::new(
                20,
                2,
                vec![0, 1],
                Deformation::whole(20, MU).expect("valid deformation"),
            ),
        ),
    ];
    let mut group = c.benchmark_group("u_star");
    for (label, case) in &cases {
        case.check(&format!("u_star/{label}"));
        group.bench_function(*label, |b| b.iter(|| black_box(case.solve())));
    }
    group.finish();

    // One evaluation of Phi_S(u) and d Phi_S / d u, the unit of work of a solve.
    let case = &cases[0].1;
    let mut problem = CorrectionProblem::new(&case.fs, &case.xi, &case.deformation, case.index, &case.subset)
        .expect("valid problem");
    let u = push(case.fs.robot(), &case.xi, case.index);
    let mut phi = vec![0.0; case.subset.len()];
    let mut jac = DMatrix::zeros(case.subset.len(), case.fs.robot().dof());
    let mut group = c.benchmark_group("u_star_evaluate");
    group.bench_function("T=20,M=2", |b| {
        b.iter(|| {
            problem.evaluate(black_box(&u), &mut phi, &mut jac);
            black_box((&phi, &jac));
        })
    });
    group.finish();
}

fn bench_ik(c: &mut Criterion) {
    let robot = panda();
    // Target: the end effector of a configuration a few tenths of a radian away.
    let mut q_goal = Q_A;
    for (j, d) in [0.25, 0.15, -0.1, 0.2, 0.1, -0.15, 0.1].iter().enumerate() {
        q_goal[j] += d;
    }
    let target = robot
        .ee_pose(&q_goal)
        .expect("valid configuration")
        .translation
        .vector;
    let opts = IkOptions::default();
    let sol = robot.ik(&target, None, &Q_A, &opts).expect("target is reachable");
    eprintln!(
        "ik: {} iterations, position error {:.1e} m",
        sol.iterations, sol.position_error
    );
    c.bench_function("ik", |b| {
        b.iter(|| black_box(robot.ik(black_box(&target), None, &Q_A, &opts).unwrap()))
    });
}

fn bench_deformation_apply(c: &mut Criterion) {
    let xi = trajectory(20);
    let robot = panda();
    let u = push(&robot, &xi, INDEX_T20);
    let mut group = c.benchmark_group("deformation_apply");
    for (label, d) in [
        ("windowed,T=20", Deformation::windowed(20, MU, WINDOW).unwrap()),
        ("whole,T=20", Deformation::whole(20, MU).unwrap()),
    ] {
        group.bench_function(label, |b| {
            b.iter(|| black_box(d.apply(black_box(&xi), &u, INDEX_T20).unwrap()))
        });
    }
    group.finish();
}

/// Trajectory optimisation at T = 20 with three proximity features: from the
/// straight line, and replanning after a small change of theta seeded by the
/// previous plan (the interactive loop: correct, update theta, replan).
fn bench_plan(c: &mut Criterion) {
    let t = 20;
    let fs = scene(3);
    let (qa, qb) = (Q_A, q_b());
    let opts = PlannerOptions::default();
    let theta = [1.0, 0.8, 0.6];
    let nudged = [1.1, 0.75, 0.6];
    let solve = |theta: &[f64], seed: Option<&Trajectory>| -> Plan {
        plan(&fs, theta, &qa, &qb, t, seed, &opts).expect("valid problem")
    };
    let previous = solve(&theta, None);
    let replanned = solve(&nudged, Some(&previous.xi));
    for (label, p) in [("cold", &previous), ("replan", &replanned)] {
        assert!(p.converged(), "plan/{label}: did not converge: {:?}", p.status);
        eprintln!(
            "plan/{label}/T={t},M=3: {} in {} SQP iterations, cost {:.6}",
            p.status.as_str(),
            p.iterations,
            p.cost
        );
    }
    let mut group = c.benchmark_group("plan");
    group.bench_function("T=20,M=3", |b| {
        b.iter(|| black_box(solve(black_box(&theta), None)))
    });
    group.bench_function("T=20,M=3,replan", |b| {
        b.iter(|| black_box(solve(black_box(&nudged), Some(&previous.xi))))
    });
    group.finish();
}

/// `bench_plan` with collision constraints: the table (the simulator's box,
/// top at z = 0) and the three feature objects as solids (a 6 cm cube, a
/// cylinder of radius 3 cm and height 6 cm, a ball of radius 3.5 cm), margin
/// 2 cm, joint margin 0.05 rad. With `bench_plan`'s weights the features keep
/// the plan clear by themselves (the constraints are evaluated and linearised
/// but do not bind at the optimum; the straight-line seed of the cold plan
/// goes through object1); `attracted` weighs object1 negatively, so the
/// unconstrained plan comes closer than the margin and the constraint binds.
fn bench_plan_collision(c: &mut Criterion) {
    let t = 20;
    let fs = scene(3);
    let (qa, qb) = (Q_A, q_b());
    let opts = PlannerOptions::default();
    let theta = [1.0, 0.8, 0.6];
    let nudged = [1.1, 0.75, 0.6];
    let (attracted, attracted_nudged) = ([1.0, -0.8, 0.6], [1.1, -0.75, 0.6]);
    let shapes = [
        Shape::Box { half: [0.03; 3] },
        Shape::Cylinder {
            radius: 0.03,
            height: 0.06,
        },
        Shape::Sphere { radius: 0.035 },
    ];
    let table = Shape::Box {
        half: [0.45, 0.8, 0.025],
    };
    let mut obstacles = vec![Obstacle::new("table", table, [0.65, 0.0, -0.025]).expect("valid table")];
    for ((name, at), shape) in fs.object_names().iter().zip(fs.objects()).zip(shapes) {
        obstacles.push(Obstacle::new(name, shape, [at.x, at.y, at.z]).expect("valid obstacle"));
    }
    let urdf = pybullet_data().join("franka_panda/panda.urdf");
    let cs = CollisionScene::from_urdf(fs.robot(), &urdf, obstacles, 0.02, 0.05).expect("valid scene");
    let solve = |theta: &[f64], seed: Option<&Trajectory>| -> Plan {
        plan_with_collisions(&fs, theta, &qa, &qb, t, seed, &opts, Some(&cs)).expect("valid problem")
    };
    for (label, th) in [("bench_plan's", theta), ("attracted", attracted)] {
        let free = plan(&fs, &th, &qa, &qb, t, None, &opts).expect("valid problem");
        let before = cs
            .clearance(fs.robot(), &free.xi, SEGMENT_SUBSTEPS)
            .expect("valid")
            .expect("obstacles");
        eprintln!(
            "plan_collision: {label} weights, no constraints: {:.4} m ({} to {} at waypoint {})",
            before.distance, before.link, before.obstacle, before.at
        );
        if label == "attracted" {
            assert!(
                before.distance < 0.02,
                "the constraint would not bind: {before:?}"
            );
        }
    }
    let previous = solve(&theta, None);
    let replanned = solve(&nudged, Some(&previous.xi));
    let attracted_previous = solve(&attracted, None);
    let attracted_replanned = solve(&attracted_nudged, Some(&attracted_previous.xi));
    for (label, p) in [
        ("cold", &previous),
        ("replan", &replanned),
        ("attracted,cold", &attracted_previous),
        ("attracted,replan", &attracted_replanned),
    ] {
        assert!(p.converged(), "plan_collision/{label}: {:?}", p.status);
        eprintln!(
            "plan_collision/{label}/T={t},M=3: {} in {} SQP iterations, cost {:.6}, min distance {:.4} m",
            p.status.as_str(),
            p.iterations,
            p.cost,
            p.min_distance.expect("obstacles")
        );
    }
    let mut group = c.benchmark_group("plan_collision");
    group.bench_function("T=20,M=3", |b| {
        b.iter(|| black_box(solve(black_box(&theta), None)))
    });
    group.bench_function("T=20,M=3,replan", |b| {
        b.iter(|| black_box(solve(black_box(&nudged), Some(&previous.xi))))
    });
    group.bench_function("T=20,M=3,attracted,replan", |b| {
        b.iter(|| black_box(solve(black_box(&attracted_nudged), Some(&attracted_previous.xi))))
    });
    group.finish();
}

/// Algorithm 2's diagnosis of one push for two features: both IK shifts of
/// the trajectory (T = 20, position and orientation per waypoint), the four
/// Phi evaluations and the two one-feature u* solves with their betas.
fn bench_diagnosis(c: &mut Criterion) {
    let fs = scene(2);
    let xi = trajectory(20);
    let deformation = Deformation::windowed(20, MU, WINDOW).expect("valid deformation");
    let u_h = push(fs.robot(), &xi, INDEX_T20);
    // The objects stood 5 cm away (and 2 cm higher) in training.
    let delta = Vector3::new(0.05, -0.05, 0.02);
    let opts = DiagnosisOptions::default();
    let run = || diagnose(&fs, &xi, &u_h, &deformation, INDEX_T20, &delta, &opts).expect("valid problem");
    let d = run();
    assert!(d.reachable(), "the shifted trajectories must be reachable");
    for f in &d.features {
        assert!(
            f.u_star.converged(),
            "diagnosis/{}: u* did not converge: {:?}",
            f.name,
            f.u_star
        );
        eprintln!(
            "diagnosis/T=20,M=2: {}: {} SQP iterations, ||u*|| = {:.3}, beta = {:.3}",
            f.name,
            f.u_star.iterations,
            f.u_star.norm(),
            f.beta
        );
    }
    let mut group = c.benchmark_group("diagnosis");
    group.bench_function("T=20,M=2", |b| b.iter(|| black_box(run())));
    group.finish();
}

criterion_group!(
    benches,
    bench_fk_jacobian,
    bench_phi_jacobian,
    bench_u_star,
    bench_ik,
    bench_deformation_apply,
    bench_plan,
    bench_plan_collision,
    bench_diagnosis
);
criterion_main!(benches);
