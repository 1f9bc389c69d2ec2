//! The models the LabelAny3D method calls, as capabilities (one trait each) with
//! interchangeable backends:
//!
//! - [`onnx`]: in process through ONNX Runtime (`ort`, loaded at run time from a shared
//!   library), for relative geometry, metric depth and tiled super-resolution;
//! - [`remote`]: any server of the Open Inference Protocol (KServe v2 REST), for every
//!   capability;
//! - [`builtin`]: Lanczos x4 super-resolution and "no amodal completion", so a run works
//!   with only depth and meshes;
//! - precomputed artifacts, which the pipeline reads itself (they are keyed by image and
//!   annotation, not computed from pixels).
//!
//! [`config`] reads the TOML file that says which backend serves which capability.
//!
//! Images are 8-bit sRGB (`image::RgbImage`, `image::RgbaImage` with the mask as alpha);
//! depth is z in metres (or unitless for relative geometry) at the input image's
//! resolution; pixels have their centres at integer coordinates.

pub mod builtin;
pub mod config;
pub mod onnx;
pub mod remote;
mod resample;
pub use resample::{
    resample_map, resample_map_bicubic, resize_pil, resize_pil_bilinear, resize_torch_u8, PilFilter,
};

pub use config::{ModelCatalogue, Models, ModelsConfig};
pub use image::{RgbImage, RgbaImage};
pub use la3d_geometry::DepthMap;

/// What can go wrong in a model call. Each message names the model (its configured name,
/// file or URL) and, for a bad answer, the output and field at fault.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{model}: configuration: {message}")]
    Config { model: String, message: String },
    #[error("{model}: {message}")]
    Runtime { model: String, message: String },
    #[error("{model}: no answer after {attempts} attempts: {message}")]
    Unreachable {
        model: String,
        attempts: u32,
        message: String,
    },
    #[error("{model}: server answered {status}: {message}")]
    Server {
        model: String,
        status: u16,
        message: String,
    },
    #[error("{model}: unexpected answer: {message}")]
    BadResponse { model: String, message: String },
}

impl ModelError {
    /// Worth trying again later (the server was away or overloaded: no connection, a time
    /// out, 429, 502, 503, 504), as opposed to an answer that will be the same next time
    /// (400, 404, and 500 or 501 from a model server: a bug or an unsupported request).
    pub fn is_transient(&self) -> bool {
        match self {
            ModelError::Unreachable { .. } => true,
            ModelError::Server { status, .. } => matches!(*status, 429 | 502 | 503 | 504),
            _ => false,
        }
    }

    /// The same error, its model named with the models file's section (`[metric_depth]
    /// depth_pro.onnx`), for errors found while loading a configuration.
    pub fn in_section(self, section: &str) -> Self {
        let name = |model: String| format!("[{section}] {model}");
        match self {
            ModelError::Config { model, message } => ModelError::Config {
                model: name(model),
                message,
            },
            ModelError::Runtime { model, message } => ModelError::Runtime {
                model: name(model),
                message,
            },
            other => other,
        }
    }

    pub(crate) fn runtime(model: &str, message: impl std::fmt::Display) -> Self {
        ModelError::Runtime {
            model: model.to_string(),
            message: message.to_string(),
        }
    }

    pub(crate) fn bad(model: &str, message: impl std::fmt::Display) -> Self {
        ModelError::BadResponse {
            model: model.to_string(),
            message: message.to_string(),
        }
    }

    pub(crate) fn config(model: &str, message: impl std::fmt::Display) -> Self {
        ModelError::Config {
            model: model.to_string(),
            message: message.to_string(),
        }
    }
}

/// A 3 x 3 matrix from 9 row-major values at full precision; `None` for any other count.
pub(crate) fn k_from_row_major_f64(values: &[f64]) -> Option<[[f64; 3]; 3]> {
    (values.len() == 9).then(|| std::array::from_fn(|r| std::array::from_fn(|c| values[r * 3 + c])))
}

/// A 3 x 3 matrix from 9 row-major values; `None` for any other count.
pub(crate) fn k_from_row_major(values: &[f32]) -> Option<[[f64; 3]; 3]> {
    (values.len() == 9)
        .then(|| std::array::from_fn(|r| std::array::from_fn(|c| f64::from(values[r * 3 + c]))))
}

/// What a relative map is right up to, and so how the scene stage aligns it to metric depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RelativeKind {
    /// z-depth up to a scale (MoGe after its shift recovery): `metric = s * relative`.
    #[default]
    Depth,
    /// z-depth up to a scale and a shift: `metric = s * relative + t`.
    AffineDepth,
    /// Disparity up to a scale and a shift (Depth Anything): `1 / metric = s * relative + t`.
    AffineDisparity,
}

/// Relative geometry of an image, MoGe-like.
#[derive(Debug, Clone, PartialEq)]
pub struct RelativeGeometry {
    /// The relative map at the image's resolution (what it holds: `kind`); invalid pixels
    /// NaN.
    pub depth: DepthMap,
    pub kind: RelativeKind,
    /// Intrinsics normalised by the image size (row 0 by the width, row 1 by the height,
    /// origin at the top-left corner), when the model estimates them.
    pub k_normalised: Option<[[f64; 3]; 3]>,
}

/// Metric depth of an image, Depth Pro-like.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricDepth {
    /// z-depth in metres at the image's resolution; invalid pixels NaN.
    pub depth: DepthMap,
    /// The focal length the model used or estimated, image pixels.
    pub focal_px: Option<f64>,
}

/// One correspondence between two images, pixels of each.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelMatch {
    pub query_px: [f64; 2],
    pub reference_px: [f64; 2],
}

pub trait RelativeGeometryModel: Send + Sync {
    fn relative_geometry(&self, image: &RgbImage) -> Result<RelativeGeometry, ModelError>;
}

pub trait MetricDepthModel: Send + Sync {
    /// `focal_px`: the focal length to assume (image pixels), e.g. the relative model's.
    fn metric_depth(
        &self,
        image: &RgbImage,
        focal_px: Option<f64>,
    ) -> Result<MetricDepth, ModelError>;
}

pub trait SuperResolutionModel: Send + Sync {
    /// How many times larger the output is along each side.
    fn factor(&self) -> u32;
    fn upscale(&self, image: &RgbImage) -> Result<RgbImage, ModelError>;
}

pub trait AmodalCompletionModel: Send + Sync {
    /// Fills the occluded parts of the object in `crop` (its mask in the alpha channel);
    /// `prompt` names the object's category.
    fn complete(&self, crop: &RgbaImage, prompt: &str) -> Result<RgbaImage, ModelError>;
}

pub trait ElevationModel: Send + Sync {
    /// The camera's elevation above the object's horizontal plane, degrees.
    fn elevation_deg(&self, crop: &RgbaImage) -> Result<f64, ModelError>;
}

pub trait ImageTo3dModel: Send + Sync {
    /// A mesh of the object in `crop` as GLB bytes, +Y up, any scale.
    fn mesh_glb(&self, crop: &RgbaImage) -> Result<Vec<u8>, ModelError>;
}

/// A mask found from a box prompt (SAM-like), at the image's resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxMask {
    pub width: u32,
    pub height: u32,
    /// Row-major, `true` inside the object.
    pub inside: Vec<bool>,
    /// The model's own estimate of the mask's quality (SAM's predicted IoU).
    pub score: f32,
}

pub trait SegmentationModel: Send + Sync {
    /// One mask per box (`[x0, y0, x1, y1]`, pixels), the image encoded once.
    fn segment_boxes(
        &self,
        image: &RgbImage,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<BoxMask>, ModelError>;
}

/// An object a detector found for one of the category names it was given.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    /// `[x0, y0, x1, y1]`, pixels, inside the image.
    pub xyxy: [f64; 4],
    pub score: f32,
    /// Which of the names asked for (its index).
    pub category: usize,
}

/// Open-vocabulary detection: the objects of the named categories in a photo, so photos
/// with no annotations at all can be labelled (detect, segment, then the method).
pub trait DetectionModel: Send + Sync {
    fn detect(&self, image: &RgbImage, categories: &[String])
        -> Result<Vec<Detection>, ModelError>;
}

pub trait MatcherModel: Send + Sync {
    fn matches(
        &self,
        query: &RgbImage,
        reference: &RgbImage,
    ) -> Result<Vec<PixelMatch>, ModelError>;
}
