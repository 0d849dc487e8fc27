pub mod batch;
pub mod collision;
pub mod confidence;
pub mod correction;
pub mod deformation;
pub mod diagnosis;
pub mod error;
pub mod features;
pub mod human;
pub mod interrupt;
pub mod kinematics;
pub mod limits;
pub mod mlp;
pub mod planner;
#[cfg(feature = "python")]
mod python;
#[cfg(test)]
mod robustness;
#[cfg(test)]
mod test_support;
pub mod training;
pub mod trajectory;
pub mod update;
