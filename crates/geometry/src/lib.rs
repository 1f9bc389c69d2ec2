//! Pure geometry for la3d.
//!
//! Everything here is a function of its arguments: no file or network I/O, no async, no
//! global state, and every random choice comes from a seed the caller passes in.
//!
//! Conventions, used by every module:
//! - Camera frame is OpenCV's: +x right, +y down, +z forward; lengths in metres.
//! - Pixels follow OpenCV too: `u = fx * x / z + cx`, and the centre of pixel
//!   `(col, row)` is at `(u, v) = (col, row)`.
//! - Transforms are named `a_from_b`: `cam_from_obj * point_in_obj` is a point in the camera
//!   frame.
//! - Angles are radians unless a name says `_deg`.
//! - Image-shaped data (depth maps, masks) is row-major, `index = row * width + col`.

pub mod affine_points;
pub mod box3d;
pub mod box_edit;
pub mod boxfit;
pub mod camera;
pub mod depth_scale;
pub mod frames;
pub mod iou;
pub mod mesh;
pub mod plane;
pub mod pnp;
pub mod ransac;
pub mod raster;
pub mod sampling;
pub mod scenarios;

pub use nalgebra::{Matrix3, Point2, Point3, Rotation3, Vector2, Vector3};

pub use box3d::{Box3D, BoxError};
pub use camera::{DepthMap, PinholeCamera, PointMap};
pub use frames::{Rigid3, Similarity3};
