//! Serial-chain kinematics for a robot arm described by a URDF: stage 1 of
//! the pipeline, under every feature, correction and plan.
//!
//! `urdf-rs` is used only to parse the XML; the chain extraction (`urdf`),
//! forward kinematics and geometric Jacobian (`chain`) and inverse
//! kinematics (`ik`) are implemented here. This file holds the types.
//!
//! Conventions (the URDF ones):
//! * the frame of a joint's child link is `T_parent * Trans(xyz) * R(rpy) * motion(q)`,
//!   with `R(rpy) = Rz(yaw) * Ry(pitch) * Rx(roll)`;
//! * the joint axis is expressed in the joint frame (after the origin transform);
//! * every pose reported here is the pose of a *link frame* (not of a centre of
//!   mass or a visual), expressed in the frame of the root link of the URDF tree.
//!
//! The inner loop (`Robot::forward` followed by `Frames::jacobian_into`)
//! performs no heap allocation: all storage lives in a [`Frames`] workspace
//! created once with [`Robot::new_frames`].

mod chain;
mod ik;
mod urdf;

pub(crate) use ik::{validate_options, Goal, IkWorkspace};
pub use ik::{IkOptions, IkSolution};
pub(crate) use urdf::parse_urdf;

use nalgebra::{Isometry3, Unit, Vector3};

/// The kind of a movable joint in the chain. Continuous joints are
/// `Revolute` with limits `(-inf, inf)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
}

/// What a chain step does after its fixed origin transform.
#[derive(Debug, Clone, Copy)]
enum Motion {
    Fixed,
    Revolute(Unit<Vector3<f64>>),
    /// Revolute about the joint frame's z axis (`sign` 1) or its negative
    /// (`sign` -1), as every Panda and iiwa joint is: the same rotation as
    /// `Revolute(sign * z)`, applied with the zero terms of the products left out.
    RevoluteZ {
        sign: f64,
    },
    Prismatic(Unit<Vector3<f64>>),
}

impl Motion {
    /// `RevoluteZ` for an axis that is exactly +z or -z, else `Revolute`.
    fn revolute(axis: Unit<Vector3<f64>>) -> Motion {
        if axis.x == 0.0 && axis.y == 0.0 && axis.z.abs() == 1.0 {
            Motion::RevoluteZ { sign: axis.z }
        } else {
            Motion::Revolute(axis)
        }
    }
}

/// One URDF joint on the path from the root link to the end-effector link.
#[derive(Debug, Clone)]
struct Step {
    /// `Trans(xyz) * R(rpy)` of the joint's `<origin>`.
    origin: Isometry3<f64>,
    /// Which components of `origin` are exactly zero, so that composing
    /// with it can leave their terms out.
    sparsity: Sparsity,
    motion: Motion,
}

/// The exact zeros of a step's origin: its translation is zero or along x,
/// y or z only, its rotation is the identity or about x or z only. Composing with a
/// sparse origin leaves out the products with those zeros, in the order of
/// nalgebra's general products, so the result is the same to the last bit
/// (up to the sign of a zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Sparsity {
    translation: TranslationKind,
    rotation: RotationKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TranslationKind {
    Zero,
    AlongX,
    AlongY,
    AlongZ,
    General,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RotationKind {
    Identity,
    AboutX,
    AboutZ,
    General,
}

impl Sparsity {
    #[cfg(test)]
    const GENERAL: Sparsity = Sparsity {
        translation: TranslationKind::General,
        rotation: RotationKind::General,
    };

    fn of(origin: &Isometry3<f64>) -> Sparsity {
        let v = origin.translation.vector;
        let r = origin.rotation;
        let translation = match (v.x == 0.0, v.y == 0.0, v.z == 0.0) {
            (true, true, true) => TranslationKind::Zero,
            (false, true, true) => TranslationKind::AlongX,
            (true, false, true) => TranslationKind::AlongY,
            (true, true, false) => TranslationKind::AlongZ,
            _ => TranslationKind::General,
        };
        let rotation = match (r.i == 0.0, r.j == 0.0, r.k == 0.0) {
            (true, true, true) if r.w == 1.0 => RotationKind::Identity,
            (false, true, true) => RotationKind::AboutX,
            (true, true, false) => RotationKind::AboutZ,
            _ => RotationKind::General,
        };
        Sparsity {
            translation,
            rotation,
        }
    }
}

/// A serial kinematic chain from the root link of a URDF to a chosen
/// end-effector link.
#[derive(Debug, Clone)]
pub struct Robot {
    /// Every joint on the chain (fixed ones included), root to tip.
    steps: Vec<Step>,
    joint_names: Vec<String>,
    joint_kinds: Vec<JointKind>,
    joint_limits: Vec<(f64, f64)>,
    link_names: Vec<String>,
}

/// Preallocated workspace filled by [`Robot::forward`].
///
/// Holds, in the root-link frame: the pose of each movable joint's frame
/// (after its origin transform, i.e. the frame in which its axis is given,
/// before the joint's own motion), the unit axis of each movable joint, and the
/// pose of every link on the chain (root first, end-effector last).
#[derive(Debug, Clone)]
pub struct Frames {
    joint_frames: Vec<Isometry3<f64>>,
    joint_axes: Vec<Vector3<f64>>,
    link_poses: Vec<Isometry3<f64>>,
}
