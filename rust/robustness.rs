//! Property tests: on arbitrary input, the kinematics and the solvers either
//! answer with finite numbers or return an `Error`; they never panic.

use crate::correction::{optimal_correction, CorrectionOptions, Status};
use crate::deformation::Deformation;
use crate::features::{Feature, FeatureSet};
use crate::kinematics::IkOptions;
use crate::test_support::{panda, PANDA_HOME};
use crate::trajectory::Trajectory;
use nalgebra::Vector3;
use proptest::prelude::*;

/// Any f64, with the awkward ones (NaN, infinities, huge, tiny) well represented.
fn any_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -4.0..4.0f64,
        1 => prop::num::f64::ANY,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(1e300),
        1 => Just(-1e-300),
    ]
}

fn scene() -> FeatureSet {
    FeatureSet::new(
        panda(),
        vec![
            Feature::proximity("laptop", "laptop", 0.15, false),
            Feature::height("table", 0.0, 0.5),
            Feature::efficiency("efficiency", 1.0),
        ],
        vec![("laptop".into(), [0.5, 0.1, 0.2])],
    )
    .unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn kinematics_never_panic(q in prop::collection::vec(any_value(), 0..9),
                              target in prop::array::uniform3(any_value())) {
        let robot = panda();
        if let Ok(pose) = robot.ee_pose(&q) {
            prop_assert!(pose.translation.vector.iter().all(|v| v.is_finite()));
        }
        if let Ok(j) = robot.jacobian(&q) {
            prop_assert!(j.iter().all(|v| v.is_finite()));
        }
        let opts = IkOptions { max_iterations: 30, ..IkOptions::default() };
        if let Ok(sol) = robot.ik(&Vector3::from(target), None, &q, &opts) {
            prop_assert!(sol.q.iter().all(|v| v.is_finite()));
            let limits = robot.joint_limits();
            prop_assert!(sol.q.iter().zip(limits).all(|(v, (lo, hi))| *v >= *lo && *v <= *hi));
        }
    }

    #[test]
    fn the_correction_solver_never_panics_or_returns_nan(
        u in prop::array::uniform7(any_value()),
        target in prop::collection::vec(any_value(), 3),
        index in 0usize..16,
        bounded in any::<bool>(),
    ) {
        let fs = scene();
        let mut goal = PANDA_HOME;
        goal[0] += 1.0;
        let xi = Trajectory::straight_line(&PANDA_HOME, &goal, 12).unwrap();
        let d = Deformation::windowed(12, 0.05, 4).unwrap();
        let _ = d.apply(&xi, &u, index);
        let opts = CorrectionOptions {
            max_iterations: 15,
            u_norm_max: bounded.then_some(5.0),
            ..CorrectionOptions::default()
        };
        if let Ok(c) = optimal_correction(&fs, &xi, &target, &d, index, &[0, 1, 2], &opts) {
            prop_assert!(c.u.iter().all(|v| v.is_finite()), "{c:?}");
            prop_assert!(c.residual.is_finite() || c.status != Status::Converged, "{c:?}");
            if c.status == Status::Converged {
                prop_assert!(c.residual <= opts.tolerance);
            }
        }
    }
}

/// The arm stretched straight up: the Jacobian loses rank. FK, the Jacobian,
/// a u* solve and IK toward a point beyond reach must stay finite and honest.
#[test]
fn a_singular_configuration_is_handled() {
    let robot = panda();
    let straight = [0.0; 7];
    let j = robot.jacobian(&straight).unwrap();
    let s = j.clone().svd(false, false).singular_values;
    assert!(s.iter().all(|v| v.is_finite()));
    assert!(s.min() < 1e-6, "the stretched arm should be singular: {s}");
    let fs = FeatureSet::new(robot.clone(), vec![Feature::height("table", 0.0, 0.5)], vec![]).unwrap();
    let xi = Trajectory::new(10, 7, vec![0.0; 70]).unwrap();
    let d = Deformation::windowed(10, 0.05, 3).unwrap();
    let phi = fs.phi(&xi).unwrap();
    for target in [phi[0], phi[0] - 0.2, phi[0] + 5.0] {
        let c = optimal_correction(&fs, &xi, &[target], &d, 2, &[0], &CorrectionOptions::default()).unwrap();
        assert!(c.u.iter().all(|v| v.is_finite()), "{c:?}");
        if (target - phi[0]).abs() > 1.0 {
            assert_ne!(
                c.status,
                Status::Converged,
                "an unreachable height is no answer: {c:?}"
            );
        }
    }
    let top = robot.ee_pose(&straight).unwrap().translation.vector;
    let beyond = top + Vector3::new(0.0, 0.0, 1.0);
    assert!(robot.ik(&beyond, None, &straight, &IkOptions::default()).is_err());
}

/// A size near or past its bound, or far past it (the wrapping products of
/// issue 15 came from values near 2^63).
fn size_near(bound: usize) -> impl Strategy<Value = usize> {
    prop_oneof![
        (bound.saturating_sub(2)..=bound.saturating_add(2)),
        Just(usize::MAX),
        Just(usize::MAX / 2),
        Just(1usize << 62),
        0usize..4,
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Every constructor that takes a size from outside refuses what is past
    /// its bound with an error, before allocating, and builds what is within.
    #[test]
    fn sizes_near_their_bounds_are_built_or_refused(
        n in size_near(crate::limits::MAX_WAYPOINTS),
        window in size_near(crate::limits::MAX_WAYPOINTS),
        dof in size_near(crate::limits::MAX_JOINTS),
        width in size_near(crate::limits::MAX_HIDDEN_WIDTH),
        epochs in size_near(crate::limits::MAX_EPOCHS),
        threads in size_near(crate::limits::MAX_THREADS),
    ) {
        use crate::limits::*;
        let whole = Deformation::whole(n, 0.05);
        prop_assert_eq!(whole.is_ok(), (2..=MAX_WAYPOINTS).contains(&n));
        let windowed = Deformation::windowed(n, 0.05, window);
        prop_assert_eq!(windowed.is_ok(), whole.is_ok() && window >= 1 && window <= n - 2);
        if let Ok(d) = windowed {
            prop_assert!(d.shape(0).unwrap().weights.iter().all(|v| v.is_finite()));
        }
        // A trajectory of n x dof zeros: only within the bounds, and the data
        // length must match the shape (never a wrapped product).
        if n <= MAX_WAYPOINTS && dof <= MAX_JOINTS {
            let t = Trajectory::new(n, dof, vec![0.0; n * dof]);
            prop_assert_eq!(t.is_ok(), n >= 2 && dof >= 1);
        } else {
            prop_assert!(Trajectory::new(n, dof, vec![0.0; 4]).is_err());
        }
        // Training options are refused before any network is allocated.
        let opts = crate::training::TrainOptions {
            hidden: vec![width],
            epochs,
            ..Default::default()
        };
        let traces = vec![vec![vec![0.0, 1.0], vec![1.0, 0.0], vec![0.5, 0.2]]];
        let ok = (1..=MAX_HIDDEN_WIDTH).contains(&width) && (1..=MAX_EPOCHS).contains(&epochs);
        if !ok {
            prop_assert!(crate::training::train_feature(&traces, &opts, None).is_err());
        }
        // The thread bound is checked before any pool starts.
        let fs = scene();
        let xi = Trajectory::straight_line(&PANDA_HOME, &PANDA_HOME, 12).unwrap();
        let d = Deformation::windowed(12, 0.05, 4).unwrap();
        let items = vec![(xi, vec![0.0], 3)];
        let batch = crate::batch::optimal_corrections(
            &fs, &items, &d, &[0], &CorrectionOptions::default(), Some(threads),
        );
        prop_assert_eq!(batch.is_ok(), (1..=MAX_THREADS).contains(&threads));
    }
}
