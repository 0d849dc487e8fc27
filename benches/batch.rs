//! Throughput of `corrigible::batch` on the Franka Panda (end effector
//! `panda_grasptarget`) from pybullet_data: 64 u* solves (T = 20, M = 2,
//! windowed deformation) and 64 Algorithm 2 diagnoses, at 1 and 2 threads,
//! next to a plain serial loop of the one-by-one functions.
//!
//! Every reported time is PER ITEM: the wall time of one whole batch of 64
//! (thread-pool start included, as a caller pays it) divided by 64, and the
//! throughput line is items per second.
//!
//! Run with
//! `CARGO_TARGET_DIR=/tmp/bench_target cargo bench --bench batch -- --warm-up-time 1 --measurement-time 3`.
//! The Panda URDF is found through $PYBULLET_DATA, else by asking Python for
//! `pybullet_data.getDataPath()`.

use corrigible::batch::{self, CorrectionItem, DiagnosisItem};
use corrigible::correction::{optimal_correction, CorrectionOptions};
use corrigible::deformation::Deformation;
use corrigible::diagnosis::{diagnose, DiagnosisOptions};
use corrigible::features::{Feature, FeatureSet};
use corrigible::kinematics::Robot;
use corrigible::trajectory::Trajectory;
use criterion::{criterion_group, criterion_main, BenchmarkGroup, Criterion, Throughput};
use nalgebra::Vector3;
use std::hint::black_box;
use std::time::{Duration, Instant};
mod support;
use support::panda;

/// Items per batch.
const N: usize = 64;
const T: usize = 20;
/// Start of the trajectory: well inside the limits, gripper over the table.
const Q_A: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8];
const MU: f64 = 0.05;
const WINDOW: usize = 5;
/// Size of each simulated push, a horizontal force at the end effector, in N.
const PUSH_NEWTONS: f64 = 20.0;

/// The joint-space line from Q_A to Q_A with the base turned by 1 rad and the
/// shoulder by 0.3 rad, and two proximity features on objects 6 and 8 cm off
/// the end-effector path at 30% and 70% of the way.
fn scene() -> (FeatureSet, Trajectory) {
    let robot = panda();
    let mut q_b = Q_A;
    q_b[0] += 1.0;
    q_b[1] += 0.3;
    let xi = Trajectory::straight_line(&Q_A, &q_b, T).expect("valid line");
    let mut features = Vec::new();
    let mut objects = Vec::new();
    for (k, (s, r, angle)) in [(0.3, 0.06, 0.0), (0.7, 0.08, 2.4_f64)].into_iter().enumerate() {
        let q: Vec<f64> = Q_A.iter().zip(&q_b).map(|(a, b)| a + s * (b - a)).collect();
        let p = robot.ee_pose(&q).expect("valid configuration").translation.vector;
        let name = format!("object{k}");
        features.push(Feature::proximity(&name, &name, 0.15 + 0.02 * k as f64, false));
        objects.push((
            name,
            (p + Vector3::new(r * angle.cos(), r * angle.sin(), -0.03)).into(),
        ));
    }
    (
        FeatureSet::new(robot, features, objects).expect("valid feature set"),
        xi,
    )
}

/// Push `k` of the batch: u_H = J_v^T F with F horizontal, its direction
/// turning from push to push, at one of the waypoints 4 to 8.
fn push(robot: &Robot, xi: &Trajectory, k: usize) -> (Vec<f64>, usize) {
    let index = 4 + k % 5;
    let angle = 2.0 * std::f64::consts::PI * k as f64 / N as f64;
    let force = Vector3::new(angle.cos(), angle.sin(), 0.0) * PUSH_NEWTONS;
    let jac = robot.jacobian(xi.waypoint(index)).expect("valid configuration");
    let u = (0..robot.dof())
        .map(|j| jac[(0, j)] * force.x + jac[(1, j)] * force.y + jac[(2, j)] * force.z)
        .collect();
    (u, index)
}

/// Time `run` (one whole batch of N) per item, as items per second.
fn per_item<M: criterion::measurement::Measurement<Value = Duration>>(
    group: &mut BenchmarkGroup<'_, M>,
    name: &str,
    run: impl Fn(),
) {
    group.bench_function(name, |b| {
        b.iter_custom(|iters| {
            let start = Instant::now();
            for _ in 0..iters {
                run();
            }
            start.elapsed() / N as u32
        })
    });
}

fn bench_u_star(c: &mut Criterion) {
    let (fs, xi) = scene();
    let d = Deformation::windowed(T, MU, WINDOW).expect("valid deformation");
    let subset = [0usize, 1];
    let problems: Vec<CorrectionItem> = (0..N)
        .map(|k| {
            let (u, index) = push(fs.robot(), &xi, k);
            let target = fs
                .phi(&d.apply(&xi, &u, index).expect("valid push"))
                .expect("valid");
            (xi.clone(), target, index)
        })
        .collect();
    let opts = CorrectionOptions::default();
    let solve = |threads| {
        batch::optimal_corrections(&fs, &problems, &d, &subset, &opts, Some(threads)).expect("valid batch")
    };
    let solved = solve(2);
    let converged = solved
        .iter()
        .filter(|r| r.as_ref().is_ok_and(|c| c.converged()))
        .count();
    let iterations: usize = solved.iter().flatten().map(|c| c.iterations).sum();
    // Every push here is feasible (its own u_H meets the target), so a solve
    // that does not converge is a solver weakness: say which, and time on.
    for (k, r) in solved.iter().enumerate() {
        match r {
            Ok(c) if !c.converged() => eprintln!(
                "batch_u_star: item {k} did NOT converge: {} after {} iterations, ||u|| {:.3}, residual {:.1e}",
                c.status.as_str(),
                c.iterations,
                c.norm(),
                c.residual
            ),
            Err(e) => panic!("batch_u_star: item {k} is invalid: {e}"),
            _ => {}
        }
    }
    eprintln!(
        "batch_u_star: {converged}/{N} converged, {:.1} SQP iterations on average",
        iterations as f64 / N as f64
    );

    let mut group = c.benchmark_group("batch_u_star/T=20,M=2,N=64");
    group.throughput(Throughput::Elements(1));
    per_item(&mut group, "serial", || {
        for (xi, target, index) in &problems {
            black_box(optimal_correction(&fs, xi, target, &d, *index, &subset, &opts).expect("valid"));
        }
    });
    for threads in [1, 2] {
        per_item(&mut group, &format!("threads={threads}"), || {
            black_box(solve(threads));
        });
    }
    group.finish();
}

fn bench_diagnoses(c: &mut Criterion) {
    let (fs, xi) = scene();
    let d = Deformation::windowed(T, MU, WINDOW).expect("valid deformation");
    let items: Vec<DiagnosisItem> = (0..N)
        .map(|k| {
            let (u, index) = push(fs.robot(), &xi, k);
            // The objects stood a few centimetres away in training.
            let a = 0.7 * k as f64;
            let delta = Vector3::new(0.05 * a.cos(), 0.05 * a.sin(), 0.02);
            (xi.clone(), u, index, delta)
        })
        .collect();
    let opts = DiagnosisOptions::default();
    let run = |threads| batch::diagnoses(&fs, &items, &d, &opts, Some(threads)).expect("valid batch");
    let done = run(2);
    let ok = done
        .iter()
        .filter(|r| {
            r.as_ref()
                .is_ok_and(|g| g.reachable() && g.features.iter().all(|f| f.u_star.converged()))
        })
        .count();
    assert!(
        ok == N,
        "only {ok} of {N} diagnoses were reachable with every u* converged"
    );
    eprintln!("batch_diagnosis: {ok}/{N} reachable with every u* converged");

    let mut group = c.benchmark_group("batch_diagnosis/T=20,M=2,N=64");
    group.throughput(Throughput::Elements(1));
    group.sample_size(30);
    per_item(&mut group, "serial", || {
        for (xi, u, index, delta) in &items {
            black_box(diagnose(&fs, xi, u, &d, *index, delta, &opts).expect("valid"));
        }
    });
    for threads in [1, 2] {
        per_item(&mut group, &format!("threads={threads}"), || {
            black_box(run(threads));
        });
    }
    group.finish();
}

/// What one batch call costs besides its items: an empty batch, and a batch
/// of one u* solve next to the same solve called directly. Times per CALL.
fn bench_call_overhead(c: &mut Criterion) {
    let (fs, xi) = scene();
    let d = Deformation::windowed(T, MU, WINDOW).expect("valid deformation");
    let subset = [0usize, 1];
    let (u, index) = push(fs.robot(), &xi, 0);
    let target = fs
        .phi(&d.apply(&xi, &u, index).expect("valid push"))
        .expect("valid");
    let one = [(xi.clone(), target.clone(), index)];
    let opts = CorrectionOptions::default();
    let mut group = c.benchmark_group("batch_call");
    group.bench_function("direct u*", |b| {
        b.iter(|| black_box(optimal_correction(&fs, &xi, &target, &d, index, &subset, &opts)))
    });
    for threads in [Some(1), Some(2), None] {
        let t = threads.map_or("None".to_string(), |n| n.to_string());
        group.bench_function(format!("empty,threads={t}"), |b| {
            b.iter(|| black_box(batch::optimal_corrections(&fs, &[], &d, &subset, &opts, threads)))
        });
        group.bench_function(format!("1 u*,threads={t}"), |b| {
            b.iter(|| black_box(batch::optimal_corrections(&fs, &one, &d, &subset, &opts, threads)))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_call_overhead, bench_u_star, bench_diagnoses);
criterion_main!(benches);
