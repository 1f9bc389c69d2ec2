//! File formats of la3d: COCO datasets in, Omni3D / COCO3D boxes out, and the masks and
//! object selection in between.
//!
//! Everything here works on bytes and values; reading files is the caller's job, so that
//! errors name the file the caller read and nothing here touches the disk.

pub mod annotator;
pub mod boxes;
pub mod categories;
pub mod coco;
pub mod coco3d;
pub mod located;
pub mod mask;
pub mod npy;
pub mod scenarios;
pub mod selection;
