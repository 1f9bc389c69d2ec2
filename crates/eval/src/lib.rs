//! Evaluation of 3D boxes: COCOeval's engine with a 3D IoU (Omni3D's AP3D / AR3D), the
//! relative-layout variant of LabelAny3D, per-category tables and per-object rows.
//!
//! Pure computation: inputs are parsed files, outputs are values.

pub mod engine;
pub mod join;
pub mod omni3d;
pub mod scenarios;
