//! The inner loops allocate nothing once their workspaces exist. Counted by a
//! global allocator that wraps the system one; it lives in this test binary
//! only (so the library's own tests run on the plain allocator) and counts
//! per thread, so tests running side by side do not see each other's
//! allocations.

use corrigible::correction::CorrectionProblem;
use corrigible::deformation::Deformation;
use corrigible::features::{raw_state_dim, Feature, FeatureSet};
use corrigible::mlp::Mlp;
use corrigible::trajectory::Trajectory;
use nalgebra::{DMatrix, Matrix6xX};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
#[path = "../benches/support/mod.rs"]
mod support;
use support::panda;

struct PerThread;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn tick() {
    // try_with: a thread being torn down may still free and allocate.
    let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
}

unsafe impl GlobalAlloc for PerThread {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        tick();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        tick();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        tick();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: PerThread = PerThread;

/// Allocations made by this thread during `f`.
fn allocations(f: impl FnOnce()) -> u64 {
    let before = ALLOCATIONS.with(Cell::get);
    f();
    ALLOCATIONS.with(Cell::get) - before
}

const Q_A: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8];

fn scene() -> (FeatureSet, Trajectory) {
    let robot = panda();
    let mut q_b = Q_A;
    q_b[0] += 1.0;
    q_b[1] += 0.3;
    let xi = Trajectory::straight_line(&Q_A, &q_b, 20).unwrap();
    let p = robot.ee_pose(xi.waypoint(8)).unwrap().translation.vector;
    let features = vec![
        Feature::proximity("laptop", "laptop", 0.15, false),
        Feature::between("between", "laptop", "vase", 0.2),
        Feature::height("table", -0.2, 1.5),
        Feature::upright("cup", [0.0, 0.0, 1.0]),
        Feature::efficiency("efficiency", 0.5),
        Feature::learned("learned", Mlp::random(&[raw_state_dim(2), 16, 8, 1], 7)),
        Feature::shifted(
            "laptop_moved",
            Feature::proximity("p", "laptop", 0.15, false),
            [0.05, -0.1, 0.02],
        ),
    ];
    let objects = vec![
        ("laptop".to_string(), [p.x + 0.05, p.y - 0.05, p.z - 0.05]),
        ("vase".to_string(), [p.x - 0.1, p.y + 0.15, p.z]),
    ];
    (FeatureSet::new(robot, features, objects).unwrap(), xi)
}

#[test]
fn counter_sees_allocations() {
    assert!(allocations(|| drop(std::hint::black_box(vec![1u8; 16]))) >= 1);
}

#[test]
fn forward_kinematics_and_jacobian_allocate_nothing() {
    let robot = panda();
    let mut frames = robot.new_frames();
    let mut jac = Matrix6xX::zeros(robot.dof());
    let n = allocations(|| {
        for _ in 0..10 {
            robot.forward(&Q_A, &mut frames);
            frames.jacobian_into(&robot, &mut jac);
        }
    });
    assert_eq!(n, 0);
}

#[test]
fn phi_and_jacobian_of_a_trajectory_allocate_nothing_after_the_first_call() {
    let (fs, xi) = scene();
    let all: Vec<usize> = (0..fs.len()).collect();
    let mut ws = fs.new_workspace();
    let mut phi = vec![0.0; all.len()];
    let mut jac = DMatrix::zeros(all.len(), xi.as_slice().len());
    // The first call with a Jacobian sizes the gradient rows in the workspace.
    fs.phi_subset_into(&xi, &all, &mut ws, &mut phi, Some(&mut jac))
        .unwrap();
    let n = allocations(|| {
        for _ in 0..3 {
            fs.phi_subset_into(&xi, &all, &mut ws, &mut phi, Some(&mut jac))
                .unwrap();
            fs.phi_subset_into(&xi, &all[..2], &mut ws, &mut phi[..2], None)
                .unwrap();
        }
    });
    assert_eq!(n, 0, "20 waypoints, every kind of feature");
}

#[test]
fn one_u_star_evaluation_allocates_nothing() {
    let (fs, xi) = scene();
    let d = Deformation::windowed(20, 0.05, 5).unwrap();
    let subset = [0, 1, 2];
    let mut problem = CorrectionProblem::new(&fs, &xi, &d, 6, &subset).unwrap();
    let u = [0.3, -0.2, 0.1, 0.4, 0.0, -0.1, 0.2];
    let mut phi = [0.0; 3];
    let mut jac = DMatrix::zeros(3, 7);
    problem.evaluate(&u, &mut phi, &mut jac);
    assert_eq!(allocations(|| problem.evaluate(&u, &mut phi, &mut jac)), 0);
}

#[test]
fn network_evaluation_allocates_nothing() {
    let mlp = Mlp::random(&[18, 64, 64, 1], 3);
    let mut ws = mlp.new_workspace();
    let x = [0.1; 18];
    let mut grad = [0.0; 18];
    let n = allocations(|| {
        std::hint::black_box(mlp.value_and_grad(&x, &mut grad, &mut ws));
    });
    assert_eq!(n, 0);
}
