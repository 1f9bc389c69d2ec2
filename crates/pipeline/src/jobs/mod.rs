//! The stages cut into the units a queue runs: one scene job per image, one object job per
//! selected annotation. `run::label_dataset` and the service's workers both call these, so
//! a labelled dataset is the same whichever way it ran. `contract` is what a job carries
//! and returns, `scene` and `object` the two stages, `errors` how their failures map onto
//! the contract's records.

mod contract;
mod errors;
mod object;
mod scene;

pub use contract::*;
pub use object::{
    object_inputs, run_object, visibility_estimates, ObjectTask, CROP_FILL, CROP_SIDE_PX,
};
pub use scene::{load_scene, points_of, run_scene, scene_inputs, scene_points};
