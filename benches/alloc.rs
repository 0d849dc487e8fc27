//! Heap allocations per call of the hot paths, counted by a global allocator
//! that wraps the system one (this binary only: the counter never touches the
//! library or its tests). Same scene as `benches/core.rs`: the Franka Panda
//! (`panda_grasptarget`), T = 20, proximity features 6 to 10 cm off the path.
//!
//! Run with `cargo bench --bench alloc`. Each path runs once untimed (so
//! one-off lazy set-up is not counted), then `CALLS` times; the table gives
//! allocations (alloc + realloc) and bytes requested per call, over every
//! thread of the process (rayon workers included). With `ALLOC_REPEAT=n`
//! each selected path then runs n more times (for `perf stat`).

use corrigible::batch;
use corrigible::correction::{
    optimal_correction, optimal_correction_from, CorrectionOptions, CorrectionProblem,
};
use corrigible::deformation::Deformation;
use corrigible::diagnosis::{diagnose, shift_trajectory, DiagnosisOptions};
use corrigible::features::{raw_state_dim, Feature, FeatureSet};
use corrigible::kinematics::{IkOptions, Robot};
use corrigible::mlp::Mlp;
use corrigible::planner::{plan, PlannerOptions};
use corrigible::trajectory::Trajectory;
use nalgebra::{DMatrix, Matrix6xX, Vector3};
use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
mod support;
use support::panda;

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Relaxed);
        BYTES.fetch_add(layout.size() as u64, Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Relaxed);
        BYTES.fetch_add(layout.size() as u64, Relaxed);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Relaxed);
        BYTES.fetch_add(new_size as u64, Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const CALLS: u64 = 20;
const T: usize = 20;
const Q_A: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8];
const INDEX: usize = 6;

/// A path to count: `report` runs it, once untimed and then `CALLS` times.
struct Counted<F>(F);

fn count<R, F: FnMut() -> R>(f: F) -> Counted<F> {
    Counted(f)
}

/// The first argument that is not a flag (`cargo bench` passes `--bench`):
/// only paths whose name contains it run.
fn filter() -> Option<String> {
    std::env::args().skip(1).find(|a| !a.starts_with("--"))
}

/// Print allocations and bytes per call of `f`, unless filtered out.
fn report<R, F: FnMut() -> R>(name: &str, Counted(mut f): Counted<F>) {
    if filter().is_some_and(|w| !name.contains(w.as_str())) {
        return;
    }
    black_box(f());
    let (a0, b0) = (ALLOCS.load(Relaxed), BYTES.load(Relaxed));
    for _ in 0..CALLS {
        black_box(f());
    }
    let (a1, b1) = (ALLOCS.load(Relaxed), BYTES.load(Relaxed));
    let (allocs, bytes) = ((a1 - a0) as f64 / CALLS as f64, (b1 - b0) as f64 / CALLS as f64);
    println!("| `{name}` | {allocs:.1} | {bytes:.0} |");
    // ALLOC_REPEAT=n calls it n more times, so that the difference of two
    // `perf stat -e instructions` runs (n = 0 and n > 0) gives instructions per call.
    let repeat = std::env::var("ALLOC_REPEAT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    for _ in 0..repeat {
        black_box(f());
    }
}

fn q_b() -> [f64; 7] {
    let mut q = Q_A;
    q[0] += 1.0;
    q[1] += 0.3;
    q
}

/// `m` proximity features as in benches/core.rs, plus a learned one if asked.
fn scene(m: usize, learned: bool) -> FeatureSet {
    let robot = panda();
    let (qa, qb) = (Q_A, q_b());
    let mut features = Vec::new();
    let mut objects = Vec::new();
    for k in 0..m {
        let s = 0.3 + 0.4 * k as f64 / (m - 1).max(1) as f64;
        let q: Vec<f64> = qa.iter().zip(&qb).map(|(a, b)| a + s * (b - a)).collect();
        let p = robot.ee_pose(&q).unwrap().translation.vector;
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
    if learned {
        features.push(Feature::learned(
            "learned",
            Mlp::random(&[raw_state_dim(m), 64, 64, 1], 1),
        ));
    }
    FeatureSet::new(robot, features, objects).unwrap()
}

fn push(robot: &Robot, xi: &Trajectory, index: usize) -> Vec<f64> {
    let jac = robot.jacobian(xi.waypoint(index)).unwrap();
    let f = Vector3::new(1.0, 1.0, 0.0).normalize() * 20.0;
    (0..robot.dof())
        .map(|j| jac[(0, j)] * f.x + jac[(1, j)] * f.y + jac[(2, j)] * f.z)
        .collect()
}

fn main() {
    let fs = scene(2, false);
    let robot = fs.robot().clone();
    let xi = Trajectory::straight_line(&Q_A, &q_b(), T).unwrap();
    let d = Deformation::windowed(T, 0.05, 5).unwrap();
    let whole = Deformation::whole(T, 0.05).unwrap();
    let u_h = push(&robot, &xi, INDEX);
    let subset = [0usize, 1];
    let target = fs.phi(&d.apply(&xi, &u_h, INDEX).unwrap()).unwrap();
    let copts = CorrectionOptions::default();

    println!("| Path | Allocations per call | Bytes per call |");
    println!("|---|---:|---:|");

    let mut frames = robot.new_frames();
    let mut jac6 = Matrix6xX::zeros(robot.dof());
    report(
        "fk_jacobian",
        count(|| {
            robot.forward(&Q_A, &mut frames);
            frames.jacobian_into(&robot, &mut jac6);
        }),
    );

    for (label, set) in [
        ("T=20,M=2", scene(2, false)),
        ("T=20,M=2+learned", scene(2, true)),
    ] {
        let all: Vec<usize> = (0..set.len()).collect();
        let mut ws = set.new_workspace();
        let mut phi = vec![0.0; all.len()];
        let mut jac = DMatrix::zeros(all.len(), xi.as_slice().len());
        report(
            &format!("phi_jacobian/{label}"),
            count(|| {
                set.phi_subset_into(&xi, &all, &mut ws, &mut phi, Some(&mut jac))
                    .unwrap()
            }),
        );
    }
    report("FeatureSet::phi/T=20,M=2", count(|| fs.phi(&xi).unwrap()));

    report(
        "u_star/T=20,M=2",
        count(|| optimal_correction(&fs, &xi, &target, &d, INDEX, &subset, &copts).unwrap()),
    );
    report(
        "u_star/T=20,M=2,from_u_H",
        count(|| {
            optimal_correction_from(&fs, &xi, &target, &d, INDEX, &subset, &copts, Some(&u_h[..])).unwrap()
        }),
    );
    let target_w = fs.phi(&whole.apply(&xi, &u_h, INDEX).unwrap()).unwrap();
    report(
        "u_star/T=20,M=2,whole",
        count(|| optimal_correction(&fs, &xi, &target_w, &whole, INDEX, &subset, &copts).unwrap()),
    );
    let mut problem = CorrectionProblem::new(&fs, &xi, &d, INDEX, &subset).unwrap();
    let mut phi2 = vec![0.0; 2];
    let mut jac2 = DMatrix::zeros(2, robot.dof());
    report(
        "u_star_evaluate/T=20,M=2",
        count(|| problem.evaluate(&u_h, &mut phi2, &mut jac2)),
    );

    let mut q_goal = Q_A;
    for (j, dq) in [0.25, 0.15, -0.1, 0.2, 0.1, -0.15, 0.1].iter().enumerate() {
        q_goal[j] += dq;
    }
    let ik_target = robot.ee_pose(&q_goal).unwrap().translation.vector;
    let ikopts = IkOptions::default();
    report("ik", count(|| robot.ik(&ik_target, None, &Q_A, &ikopts).unwrap()));
    let delta = Vector3::new(0.05, -0.05, 0.02);
    report(
        "shift_trajectory/T=20 (IK of every waypoint)",
        count(|| shift_trajectory(&robot, &xi, &delta, &ikopts).unwrap()),
    );
    let dopts = DiagnosisOptions::default();
    report(
        "diagnosis/T=20,M=2",
        count(|| diagnose(&fs, &xi, &u_h, &d, INDEX, &delta, &dopts).unwrap()),
    );

    report(
        "deformation_apply/windowed,T=20",
        count(|| d.apply(&xi, &u_h, INDEX).unwrap()),
    );
    report(
        "deformation_apply/whole,T=20",
        count(|| whole.apply(&xi, &u_h, INDEX).unwrap()),
    );

    let fs3 = scene(3, false);
    let popts = PlannerOptions::default();
    let (theta, nudged) = ([1.0, 0.8, 0.6], [1.1, 0.75, 0.6]);
    let previous = plan(&fs3, &theta, &Q_A, &q_b(), T, None, &popts).unwrap();
    report(
        &format!("plan/cold/T=20,M=3 ({} iterations)", previous.iterations),
        count(|| plan(&fs3, &theta, &Q_A, &q_b(), T, None, &popts).unwrap()),
    );
    let re = plan(&fs3, &nudged, &Q_A, &q_b(), T, Some(&previous.xi), &popts).unwrap();
    report(
        &format!("plan/replan/T=20,M=3 ({} iterations)", re.iterations),
        count(|| plan(&fs3, &nudged, &Q_A, &q_b(), T, Some(&previous.xi), &popts).unwrap()),
    );

    for sizes in [[18, 64, 64, 1], [18, 128, 128, 1]] {
        let mlp = Mlp::random(&sizes, 1);
        let mut ws = mlp.new_workspace();
        let x = vec![0.1; 18];
        let mut g = vec![0.0; 18];
        report(
            &format!("mlp value_and_grad {sizes:?}"),
            count(|| mlp.value_and_grad(&x, &mut g, &mut ws)),
        );
    }

    // Batch entry points: allocations per call for an empty batch (the pool
    // alone) and for 8 u* solves.
    let items: Vec<batch::CorrectionItem> = (0..8).map(|_| (xi.clone(), target.clone(), INDEX)).collect();
    for threads in [Some(1), Some(2), None] {
        report(
            &format!("batch::optimal_corrections, empty, threads={threads:?}"),
            count(|| batch::optimal_corrections(&fs, &[], &d, &subset, &copts, threads).unwrap()),
        );
        report(
            &format!("batch::optimal_corrections, 8 items, threads={threads:?}"),
            count(|| batch::optimal_corrections(&fs, &items, &d, &subset, &copts, threads).unwrap()),
        );
    }
}
