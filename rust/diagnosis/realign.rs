//! Realignment (eq. 14): the diagnosed features moved with their object by
//! wrapping them as `Feature::shifted`.

use crate::error::{Error, Result};
use crate::features::{Feature, FeatureSet};
use nalgebra::Vector3;

/// Realignment (eq. 14), `phi~_i(R~, o~) = phi_i(R, o - Delta)`: a new
/// FeatureSet (same robot, same objects) in which each feature of `features`
/// (indices into `fs`) is wrapped as `Feature::shifted(old, Delta)` with
/// Delta = (training position of `object`) - `new_position`, i.e. the old
/// feature evaluated with the end effector displaced by Delta. Near the new
/// position the wrapped feature reads what the old one read near the training
/// position, and the old feature stays inside the wrapper. Works for every
/// per-waypoint feature, learned ones included (they read the task state).
///
/// # Errors
/// * [`Error::UnknownName`] if `object` is not an object of `fs`.
/// * [`Error::Value`] if `features` is empty or out of range, or names a
///   trajectory-level feature (efficiency), and the position errors of
///   [`FeatureSet::new`].
pub fn realign(
    fs: &FeatureSet,
    features: &[usize],
    object: &str,
    new_position: [f64; 3],
) -> Result<FeatureSet> {
    let names = fs.object_names();
    let Some(k) = names.iter().position(|n| n == object) else {
        return Err(Error::UnknownName {
            kind: "object",
            name: object.into(),
            hint: format!(" (objects: {names:?})"),
        });
    };
    crate::error::check_finite("new_position", &new_position)?;
    if features.is_empty() {
        return Err(Error::Value {
            arg: "features",
            problem: "at least one feature to realign is needed".into(),
        });
    }
    if let Some(&bad) = features.iter().find(|&&i| i >= fs.len()) {
        return Err(Error::Value {
            arg: "features",
            problem: format!("feature index {bad} out of range for {} features", fs.len()),
        });
    }
    let delta = fs.objects()[k] - Vector3::from(new_position);
    let out: Vec<Feature> = fs
        .features()
        .iter()
        .enumerate()
        .map(|(i, f)| {
            if features.contains(&i) {
                // Realign to where the object is now: replace an earlier shift.
                let trained = match &f.kind {
                    crate::features::FeatureKind::Shifted { inner, .. } => (**inner).clone(),
                    _ => f.clone(),
                };
                Feature::shifted(&f.name, trained, [delta.x, delta.y, delta.z])
            } else {
                f.clone()
            }
        })
        .collect();
    let objects = names
        .iter()
        .zip(fs.objects())
        .map(|(n, p)| (n.clone(), [p.x, p.y, p.z]))
        .collect();
    FeatureSet::new(fs.robot().clone(), out, objects)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diagnosis::shift_trajectory;
    use crate::diagnosis::tests::*;
    use crate::kinematics::IkOptions;
    use crate::mlp::Mlp;
    use crate::test_support::panda;

    /// phi~(xi) = phi(xi + Delta): the realigned feature where the object
    /// stands now equals the trained one on the shifted trajectory.
    #[test]
    fn realigned_feature_equals_the_old_one_on_the_shifted_trajectory() {
        let robot = panda();
        let (fs, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        // A second feature on the laptop, trained with it too, which is not realigned.
        let fs = FeatureSet::new(
            robot.clone(),
            vec![
                fs.features()[0].clone(),
                fs.features()[1].clone(),
                Feature::proximity("laptop_wide", "laptop", 0.3, true),
                Feature::height("height", 0.0, 0.5),
            ],
            vec![("laptop".into(), LAPTOP_TRAIN), ("vase".into(), VASE)],
        )
        .unwrap();
        let realigned = realign(&fs, &[0], "laptop", LAPTOP_TEST).unwrap();
        assert_eq!(realigned.names(), fs.names());
        let shifted = shift_trajectory(&robot, &xi, &delta(), &IkOptions::default()).unwrap();
        assert!(shifted.reachable());
        let new = realigned.waypoint_values(&xi).unwrap();
        let old_shifted = fs.waypoint_values(&shifted.xi).unwrap();
        let old = fs.waypoint_values(&xi).unwrap();
        let m = fs.len();
        for t in 0..T {
            let (a, b) = (new[t * m], old_shifted[t * m]);
            // |d phi / d p| <= 1 / (sigma sqrt(e)) ~ 4 per metre; IK is within 1e-5 m.
            assert!((a - b).abs() < 1e-4, "waypoint {t}: {a} vs {b}");
            for k in 1..m {
                assert_eq!(new[t * m + k], old[t * m + k], "feature {k} must not change");
            }
        }
        // The near-the-new-position value is large, the old one small.
        let phi_new = realigned.phi(&xi).unwrap()[0];
        let phi_old = fs.phi(&xi).unwrap()[0];
        assert!(phi_new > 5.0 * phi_old, "{phi_new} vs {phi_old}");

        // Realigning again replaces the shift: back at the training position
        // the wrapped feature is the trained one.
        let back = realign(&realigned, &[0], "laptop", LAPTOP_TRAIN).unwrap();
        match &back.features()[0].kind {
            crate::features::FeatureKind::Shifted { delta, .. } => assert_eq!(delta.norm(), 0.0),
            other => panic!("{other:?}"),
        }
        assert_eq!(back.phi(&xi).unwrap(), fs.phi(&xi).unwrap());
    }

    /// A learned feature (a network on the task state) realigns the same way.
    #[test]
    fn a_learned_feature_realigns_through_the_wrapper() {
        let robot = panda();
        let (_, _, xi) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let dim = crate::features::raw_state_dim(1);
        let fs = FeatureSet::new(
            robot.clone(),
            vec![Feature::learned("mlp", Mlp::random(&[dim, 8, 1], 3))],
            vec![("laptop".into(), LAPTOP_TRAIN)],
        )
        .unwrap();
        let realigned = realign(&fs, &[0], "laptop", LAPTOP_TEST).unwrap();
        let shifted = shift_trajectory(&robot, &xi, &delta(), &IkOptions::default()).unwrap();
        assert!(shifted.reachable());
        let new = realigned.waypoint_values(&xi).unwrap();
        let old = fs.waypoint_values(&shifted.xi).unwrap();
        for t in 0..T {
            // The network reads the EE pose: IK keeps it to 1e-5 m and 1e-4 rad.
            assert!(
                (new[t] - old[t]).abs() < 1e-3 * (1.0 + old[t].abs()),
                "waypoint {t}"
            );
        }
    }

    #[test]
    fn realign_errors_are_honest() {
        let robot = panda();
        let (fs, _, _) = scenario([0.30, 0.45, 0.20], [0.62, 0.40, 0.20], LAPTOP_TEST);
        let p = LAPTOP_TEST;
        assert!(matches!(
            realign(&fs, &[0], "desk", p),
            Err(Error::UnknownName { kind: "object", .. })
        ));
        assert!(matches!(
            realign(&fs, &[], "laptop", p),
            Err(Error::Value { arg: "features", .. })
        ));
        assert!(matches!(
            realign(&fs, &[5], "laptop", p),
            Err(Error::Value { arg: "features", .. })
        ));
        assert!(matches!(
            realign(&fs, &[0], "laptop", [f64::NAN, 0.0, 0.0]),
            Err(Error::NonFinite { .. })
        ));
        // A trajectory-level feature has no end effector to shift.
        let eff = FeatureSet::new(
            robot,
            vec![Feature::efficiency("e", 1.0)],
            vec![("laptop".into(), LAPTOP_TRAIN)],
        )
        .unwrap();
        assert!(matches!(
            realign(&eff, &[0], "laptop", p),
            Err(Error::Value { .. })
        ));
    }
}
