//! Models run in process by ONNX Runtime (`ort` with `load-dynamic`): the runtime is a
//! shared library found at run time (the PyPI `onnxruntime` wheel's, installed by
//! `scripts/setup-onnx`), named by the configuration or `ORT_DYLIB_PATH`.
//!
//! What a model's tensors mean is configuration ([`DenseConfig`], [`TiledConfig`]), so MoGe,
//! Depth Pro and super-resolution exports plug in without code: input and output names,
//! input resolution, normalisation, and whether the output is depth, inverse depth or a
//! point map.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{Tensor, TensorElementType};
use serde::{Deserialize, Serialize};

use crate::resample::{
    image_to_nchw, image_to_nchw_bilinear, image_to_nchw_cubic, keep_aspect_lower_bound,
    keep_aspect_nearest, nchw_to_image, resample_map, resample_map_bicubic, resize_torch_u8,
    Normalisation, PilFilter,
};
use thiserror::Error;

use crate::{
    DepthMap, MetricDepth, MetricDepthModel, ModelError, RelativeGeometry, RelativeGeometryModel,
    RelativeKind, RgbImage, SuperResolutionModel,
};

static ENVIRONMENT: OnceLock<Result<Environment, RuntimeLoadError>> = OnceLock::new();

/// Why the process has no ONNX Runtime (kept for the process: one library per process).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RuntimeLoadError {
    #[error(
        "no ONNX Runtime library: set `onnxruntime` in the models file or ORT_DYLIB_PATH \
         (scripts/setup-onnx installs one)"
    )]
    NoLibrary,
    /// ort's error, as text: the environment outlives it and ort's error is not `Clone`.
    #[error("{path}: {message}")]
    Load { path: String, message: String },
}

/// The process's ONNX Runtime, loaded on first use from `library` (else `ORT_DYLIB_PATH`).
/// One library per process: a later call with another path gets the first one.
pub fn environment(library: Option<&Path>) -> Result<&'static Environment, ModelError> {
    let env = ENVIRONMENT.get_or_init(|| {
        let path = match library {
            Some(p) => p.to_path_buf(),
            None => std::env::var_os("ORT_DYLIB_PATH")
                .map(PathBuf::from)
                .ok_or(RuntimeLoadError::NoLibrary)?,
        };
        let load = |e: &dyn std::fmt::Display| RuntimeLoadError::Load {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        ort::init_from(&path)
            .map_err(|e| load(&e))?
            .with_name("la3d")
            .build()
            .map_err(|e| load(&e))
    });
    env.as_ref()
        .map_err(|e| ModelError::config("onnxruntime", e.to_string()))
}

/// What a dense output holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DenseOutput {
    /// z-depth.
    Depth,
    /// 1 / z (Depth Pro's and many relative models' native output).
    InverseDepth,
    /// x, y, z per pixel in camera space: `[.., H, W, 3]` or `[.., 3, H, W]`; z is taken.
    PointMap,
    /// MoGe's network output: a point map right up to a scale and a z shift, with the
    /// focal unknown. The shift and focal are recovered as MoGe's `infer()` does
    /// (`la3d_geometry::affine_points`), giving depth and normalised intrinsics.
    AffinePointMap,
    /// Disparity up to a scale and a shift (Depth Anything); aligned by the scene stage.
    AffineDisparity,
    /// Depth up to a scale and a shift; aligned by the scene stage.
    AffineDepth,
    /// Depth Pro's network output: inverse depth for a canonical focal length, made metric
    /// with the focal length (the one given, else the `fov_output`'s field of view, degrees,
    /// as `0.5 W / tan(fov / 2)`): `W / f` times it is inverse depth, resized to the image
    /// and inverted after clamping to [1e-4, 1e4], as Depth Pro's `infer()` and
    /// transformers' `post_process_depth_estimation` do.
    CanonicalInverseDepth,
}

/// How the image is brought to the model's `size`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizeRule {
    /// Exactly `size`.
    #[default]
    Stretch,
    /// The aspect kept, both sides at least `size`'s, each a multiple of `multiple_of`
    /// (Depth Anything's `Resize(keep_aspect_ratio=True, resize_method='lower_bound')`).
    KeepAspectLowerBound,
    /// The aspect kept by the side whose scale is nearer 1, each side the nearest multiple
    /// of `multiple_of` (transformers' `DPTImageProcessor` with `keep_aspect_ratio=True`).
    KeepAspectNearest,
}

/// The filter the image is resized with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputFilter {
    /// Bilinear on 8-bit pixels.
    #[default]
    Triangle,
    /// OpenCV's `INTER_CUBIC` on the normalised float image (Depth Anything's).
    Cubic,
    /// PyTorch's `interpolate(mode="bilinear", align_corners=False)` on the normalised float
    /// image, without antialiasing (Depth Pro's image processor).
    Bilinear,
    /// torchvision's antialiased bicubic on the 8-bit image (transformers'
    /// `DPTImageProcessor`; PyTorch's native 8-bit CPU kernel: Pillow's weights in 16-bit
    /// fixed point).
    TorchvisionBicubic,
}

/// How the output is resampled to the image's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputResize {
    /// Bilinear with pixel centres aligned (`align_corners=False`).
    #[default]
    HalfPixel,
    /// Bilinear with corner pixels aligned (`align_corners=True`, Depth Anything's).
    AlignCorners,
    /// PyTorch's bicubic with pixel centres aligned (transformers'
    /// `post_process_depth_estimation` for Depth Anything and DPT).
    Bicubic,
}

/// A constant input fed on every run (MoGe's `num_tokens`): an integer is a scalar int64
/// tensor, a number with a fraction a scalar float32.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Constant {
    Int(i64),
    Float(f64),
}

/// An ONNX Runtime execution provider, in the order a model's `execution_providers` list
/// tries them. Absent: ONNX Runtime's default (CPU). A listed provider the library was not
/// built with, or one that fails to start (no GPU, no CUDA libraries), is an error at load:
/// a run asked for a GPU never silently runs on the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Provider {
    Cpu,
    /// The `onnxruntime-gpu` wheel's library has it.
    Cuda,
    Tensorrt,
}

impl Provider {
    fn name(self) -> &'static str {
        match self {
            Provider::Cpu => "cpu",
            Provider::Cuda => "cuda",
            Provider::Tensorrt => "tensorrt",
        }
    }
}

/// Named settings of real exports, so a models file for one is a few lines. Every field
/// given beside a preset overrides it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Preset {
    /// MoGe (v1): `image` [1, 3, H, W] in [0, 1] at any size and `num_tokens`; `points`
    /// (affine) and `mask`.
    #[serde(rename = "moge-1")]
    Moge1,
    /// MoGe-2 as its docs/onnx.md exports it: MoGe-1's plus `metric_scale`, so its depth
    /// is metric (usable as `metric_depth` as well as `relative_geometry`).
    #[serde(rename = "moge-2")]
    Moge2,
    /// Depth Anything V2: `image` [1, 3, 518, 518] with ImageNet normalisation,
    /// `depth` [1, H, W] holding affine-invariant disparity.
    #[serde(rename = "depth-anything-v2")]
    DepthAnythingV2,
    /// Depth Anything V2 as transformers runs it (`DepthAnythingForDepthEstimation`,
    /// `DPTImageProcessor` and `post_process_depth_estimation`): `pixel_values` at the size
    /// nearest 518 on multiples of 14 (the side whose scale is nearer 1 kept), torchvision's
    /// 8-bit bicubic, ImageNet normalisation; `predicted_depth` [1, H, W] (affine-invariant
    /// disparity) resized back bicubically.
    #[serde(rename = "depth-anything-v2-transformers")]
    DepthAnythingV2Transformers,
    /// Depth Pro as transformers' `DepthProForDepthEstimation` exports:
    /// `pixel_values` [1, 3, 1536, 1536] normalised to [-1, 1] after a bilinear resize;
    /// `predicted_depth` (canonical inverse depth) and `field_of_view` (degrees). Metric,
    /// with its own focal length when none is given.
    #[serde(rename = "depth-pro")]
    DepthPro,
}

impl Preset {
    fn spec(self) -> DenseSpec {
        let names = |input: &str, output: &str, kind| DenseSpec {
            input: Some(input.into()),
            output: Some(output.into()),
            output_kind: Some(kind),
            ..DenseSpec::default()
        };
        match self {
            // `infer()`'s default resolution level 9 means the most tokens of the range.
            Preset::Moge1 => DenseSpec {
                mask_output: Some("mask".into()),
                constants: Some(BTreeMap::from([("num_tokens".into(), Constant::Int(2500))])),
                ..names("image", "points", DenseOutput::AffinePointMap)
            },
            Preset::Moge2 => DenseSpec {
                mask_output: Some("mask".into()),
                metric_scale_output: Some("metric_scale".into()),
                constants: Some(BTreeMap::from([("num_tokens".into(), Constant::Int(3600))])),
                ..names("image", "points", DenseOutput::AffinePointMap)
            },
            Preset::DepthAnythingV2 => DenseSpec {
                size: Some([518, 518]),
                resize: Some(ResizeRule::KeepAspectLowerBound),
                multiple_of: Some(14),
                input_filter: Some(InputFilter::Cubic),
                output_resize: Some(OutputResize::AlignCorners),
                mean: Some(IMAGENET_MEAN),
                std: Some(IMAGENET_STD),
                ..names("image", "depth", DenseOutput::AffineDisparity)
            },
            Preset::DepthAnythingV2Transformers => DenseSpec {
                size: Some([518, 518]),
                resize: Some(ResizeRule::KeepAspectNearest),
                multiple_of: Some(14),
                input_filter: Some(InputFilter::TorchvisionBicubic),
                output_resize: Some(OutputResize::Bicubic),
                mean: Some(IMAGENET_MEAN),
                std: Some(IMAGENET_STD),
                ..names(
                    "pixel_values",
                    "predicted_depth",
                    DenseOutput::AffineDisparity,
                )
            },
            Preset::DepthPro => DenseSpec {
                size: Some([1536, 1536]),
                input_filter: Some(InputFilter::Bilinear),
                mean: Some([0.5; 3]),
                std: Some([0.5; 3]),
                fov_output: Some("field_of_view".into()),
                ..names(
                    "pixel_values",
                    "predicted_depth",
                    DenseOutput::CanonicalInverseDepth,
                )
            },
        }
    }
}

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

fn default_scale() -> f32 {
    1.0 / 255.0
}
fn default_mean() -> [f32; 3] {
    [0.0; 3]
}
fn default_std() -> [f32; 3] {
    [1.0; 3]
}
fn default_threads() -> usize {
    1
}

/// A model with an image in and a dense map (and optionally intrinsics) out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "DenseSpec")]
pub struct DenseConfig {
    /// The `.onnx` file (relative paths: to the models file's folder).
    pub model: PathBuf,
    /// The image input, `[1, 3, H, W]` float32.
    pub input: String,
    pub output: String,
    pub output_kind: DenseOutput,
    /// An output of normalised intrinsics (`[3, 3]`, leading 1s allowed), MoGe-style.
    pub intrinsics_output: Option<String>,
    /// An input taking the focal length (`[1]` float32, pixels of the model's input).
    pub focal_input: Option<String>,
    /// A validity output (`[.., H, W]`, probabilities): pixels at or below
    /// `mask_threshold` are invalid, as MoGe's `mask > 0.5`.
    pub mask_output: Option<String>,
    pub mask_threshold: f32,
    /// A scalar output multiplying the depth (MoGe-2's `metric_scale`).
    pub metric_scale_output: Option<String>,
    /// A scalar output of the horizontal field of view, degrees (Depth Pro's), for
    /// `canonical_inverse_depth` when no focal length is given.
    pub fov_output: Option<String>,
    /// Inputs fed the same value on every run.
    pub constants: BTreeMap<String, Constant>,
    /// Whether `constants` are the preset's: then one the model lacks is left out (MoGe's
    /// static exports have no `num_tokens`), where a constant the file names must exist.
    #[serde(skip)]
    pub constants_optional: bool,
    /// `[W, H]` the model takes; the image is resized to it and the output resized back.
    /// Absent: the image's own size (models with dynamic axes).
    pub size: Option<[u32; 2]>,
    pub resize: ResizeRule,
    pub multiple_of: u32,
    pub input_filter: InputFilter,
    pub output_resize: OutputResize,
    /// Pixel normalisation: `(value * scale - mean[c]) / std[c]`.
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub threads: usize,
    /// Execution providers to run on, in order (absent: ONNX Runtime's default, CPU).
    pub execution_providers: Vec<Provider>,
    /// The preset the settings came from (for messages; its values are already in).
    pub preset: Option<Preset>,
}

/// The models file's form of [`DenseConfig`]: every setting optional, a preset filling
/// what is left out.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenseSpec {
    preset: Option<Preset>,
    model: Option<PathBuf>,
    input: Option<String>,
    output: Option<String>,
    output_kind: Option<DenseOutput>,
    intrinsics_output: Option<String>,
    focal_input: Option<String>,
    mask_output: Option<String>,
    mask_threshold: Option<f32>,
    metric_scale_output: Option<String>,
    fov_output: Option<String>,
    constants: Option<BTreeMap<String, Constant>>,
    size: Option<[u32; 2]>,
    resize: Option<ResizeRule>,
    multiple_of: Option<u32>,
    input_filter: Option<InputFilter>,
    output_resize: Option<OutputResize>,
    scale: Option<f32>,
    mean: Option<[f32; 3]>,
    std: Option<[f32; 3]>,
    threads: Option<usize>,
    execution_providers: Option<Vec<Provider>>,
}

/// A dense model's section that names too little, or settings that contradict each other.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DenseConfigError {
    #[error("missing field `{field}`{hint}")]
    Missing {
        field: &'static str,
        hint: &'static str,
    },
    #[error(
        "`fov_output` with `{kind}`: a field of view makes only `canonical_inverse_depth` metric"
    )]
    FovNeedsCanonical { kind: String },
    #[error(
        "`intrinsics_output` with `affine_point_map`: the intrinsics are recovered from the \
         point map"
    )]
    IntrinsicsOfAffinePoints,
}

impl TryFrom<DenseSpec> for DenseConfig {
    type Error = DenseConfigError;

    fn try_from(given: DenseSpec) -> Result<Self, DenseConfigError> {
        let base = given.preset.map(Preset::spec).unwrap_or_default();
        let hint = if given.preset.is_some() {
            ""
        } else {
            " (or name a `preset`: moge-1, moge-2, depth-anything-v2, \
             depth-anything-v2-transformers, depth-pro)"
        };
        let required = |field: &'static str, v: Option<String>| {
            v.ok_or(DenseConfigError::Missing { field, hint })
        };
        let config = DenseConfig {
            model: given.model.ok_or(DenseConfigError::Missing {
                field: "model",
                hint: "",
            })?,
            input: required("input", given.input.or(base.input))?,
            output: required("output", given.output.or(base.output))?,
            output_kind: given.output_kind.or(base.output_kind).ok_or(
                DenseConfigError::Missing {
                    field: "output_kind",
                    hint,
                },
            )?,
            intrinsics_output: given.intrinsics_output.or(base.intrinsics_output),
            focal_input: given.focal_input.or(base.focal_input),
            mask_output: given.mask_output.or(base.mask_output),
            mask_threshold: given.mask_threshold.unwrap_or(0.5),
            metric_scale_output: given.metric_scale_output.or(base.metric_scale_output),
            fov_output: given.fov_output.or(base.fov_output),
            constants_optional: given.constants.is_none() && base.constants.is_some(),
            constants: given.constants.or(base.constants).unwrap_or_default(),
            size: given.size.or(base.size),
            resize: given.resize.or(base.resize).unwrap_or_default(),
            multiple_of: given.multiple_of.or(base.multiple_of).unwrap_or(1).max(1),
            input_filter: given.input_filter.or(base.input_filter).unwrap_or_default(),
            output_resize: given
                .output_resize
                .or(base.output_resize)
                .unwrap_or_default(),
            scale: given.scale.or(base.scale).unwrap_or_else(default_scale),
            mean: given.mean.or(base.mean).unwrap_or_else(default_mean),
            std: given.std.or(base.std).unwrap_or_else(default_std),
            threads: given
                .threads
                .or(base.threads)
                .unwrap_or_else(default_threads),
            execution_providers: given.execution_providers.unwrap_or_default(),
            preset: given.preset,
        };
        if config.fov_output.is_some() && config.output_kind != DenseOutput::CanonicalInverseDepth {
            return Err(DenseConfigError::FovNeedsCanonical {
                kind: serde_json::to_value(config.output_kind)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default(),
            });
        }
        if config.output_kind == DenseOutput::AffinePointMap && config.intrinsics_output.is_some() {
            return Err(DenseConfigError::IntrinsicsOfAffinePoints);
        }
        Ok(config)
    }
}

/// An ONNX Runtime session whose input and output names were checked at load.
struct LoadedModel {
    /// The model file, for messages.
    name: String,
    // `Session::run` takes `&mut`; one run at a time per loaded model.
    session: Mutex<Session>,
    /// Each input's element type and dimensions (-1 where dynamic), as the model declares.
    inputs: BTreeMap<String, (TensorElementType, Vec<i64>)>,
}

/// A side of a tensor la3d feeds: known at load, or set per image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Side {
    Fixed(i64),
    PerImage,
}

/// One output tensor, copied out of the session: its shape and float32 values.
struct Output {
    dims: Vec<i64>,
    values: Vec<f32>,
}

impl LoadedModel {
    fn load(
        model: &Path,
        threads: usize,
        providers: &[Provider],
        library: Option<&Path>,
        inputs: &[&str],
        optional: &[&str],
        outputs: &[&str],
    ) -> Result<Self, ModelError> {
        use ort::ep::{ExecutionProvider, TensorRT, CPU, CUDA};
        let name = model.display().to_string();
        let env = environment(library)?;
        let builder = Session::builder(env).map_err(|e| ModelError::runtime(&name, e))?;
        let mut builder = builder
            .with_intra_threads(threads.max(1))
            .map_err(|e| ModelError::runtime(&name, e))?;
        if !providers.is_empty() {
            let mut dispatch = Vec::new();
            for p in providers {
                let (available, ep) = match p {
                    Provider::Cpu => (CPU::is_available(), CPU::default().build()),
                    Provider::Cuda => (CUDA::is_available(), CUDA::default().build()),
                    Provider::Tensorrt => (TensorRT::is_available(), TensorRT::default().build()),
                };
                if !available.map_err(|e| ModelError::runtime(&name, e))? {
                    return Err(ModelError::config(
                        &name,
                        format!(
                            "execution provider `{}`: the ONNX Runtime library has no such \
                             provider (the onnxruntime-gpu wheel's library has cuda and \
                             tensorrt)",
                            p.name()
                        ),
                    ));
                }
                dispatch.push(ep.error_on_failure());
            }
            builder = builder.with_execution_providers(dispatch).map_err(|e| {
                ModelError::config(&name, format!("execution providers {providers:?}: {e}"))
            })?;
        }
        let session = builder
            .commit_from_file(model)
            .map_err(|e| ModelError::runtime(&name, e))?;
        let have_in: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
        let have_out: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        for i in inputs {
            if !have_in.contains(i) {
                return Err(ModelError::config(
                    &name,
                    format!("no input `{i}` (the model has {have_in:?})"),
                ));
            }
        }
        if let Some(unfed) = have_in
            .iter()
            .find(|i| !inputs.contains(i) && !optional.contains(i))
        {
            return Err(ModelError::config(
                &name,
                format!(
                    "the model's input `{unfed}` is not fed (an input the configuration does not \
                     name; give a constant one under `constants`)"
                ),
            ));
        }
        for o in outputs {
            if !have_out.contains(o) {
                return Err(ModelError::config(
                    &name,
                    format!("no output `{o}` (the model has {have_out:?})"),
                ));
            }
        }
        let mut specs = BTreeMap::new();
        for i in session.inputs() {
            let (Some(ty), Some(shape)) = (i.dtype().tensor_type(), i.dtype().tensor_shape())
            else {
                return Err(ModelError::config(
                    &name,
                    format!("input `{}` is not a tensor ({})", i.name(), i.dtype()),
                ));
            };
            specs.insert(i.name().to_string(), (ty, shape.iter().copied().collect()));
        }
        Ok(Self {
            name,
            session: Mutex::new(session),
            inputs: specs,
        })
    }

    /// Refuses at load an input tensor la3d could not feed, instead of failing every object
    /// at run time: an element type other than float32 or float16 (fed converted), or a
    /// static side that differs from a side la3d feeds the same for every image. `why` says
    /// where the sides come from, for the message.
    fn check_tensor(&self, input: &str, fed: &[Side], why: &str) -> Result<(), ModelError> {
        let Some((ty, dims)) = self.inputs.get(input) else {
            return Ok(());
        };
        if !matches!(ty, TensorElementType::Float32 | TensorElementType::Float16) {
            return Err(ModelError::config(
                &self.name,
                format!("input `{input}`: element type {ty}; la3d feeds float32 or float16"),
            ));
        }
        let show = |sides: &[Side]| {
            let parts: Vec<String> = sides
                .iter()
                .map(|s| match s {
                    Side::Fixed(v) => v.to_string(),
                    Side::PerImage => "per image".into(),
                })
                .collect();
            format!("[{}]", parts.join(", "))
        };
        // A side set per image can only be checked per image (`tensor` does): a static
        // export serves the images whose size it was made for.
        let wrong = dims.len() != fed.len()
            || dims.iter().zip(fed).any(|(d, f)| match f {
                Side::Fixed(v) => *d >= 0 && d != v,
                Side::PerImage => false,
            });
        if wrong {
            return Err(ModelError::config(
                &self.name,
                format!(
                    "input `{input}`: the model takes {dims:?} (-1: any), la3d feeds {} \
                     ({why}); export it with dynamic sides or configure the size it takes",
                    show(fed)
                ),
            ));
        }
        Ok(())
    }

    /// Refuses a constant input of a type la3d cannot make from a number.
    fn check_constant(&self, input: &str, value: Constant) -> Result<(), ModelError> {
        let Some((ty, _)) = self.inputs.get(input) else {
            return Ok(());
        };
        let fits = match value {
            Constant::Int(_) => matches!(
                ty,
                TensorElementType::Int64
                    | TensorElementType::Int32
                    | TensorElementType::Float32
                    | TensorElementType::Float16
            ),
            Constant::Float(_) => {
                matches!(ty, TensorElementType::Float32 | TensorElementType::Float16)
            }
        };
        if fits {
            Ok(())
        } else {
            Err(ModelError::config(
                &self.name,
                format!(
                    "constant input `{input}`: the model takes {ty}, the configuration gives \
                     {value:?}"
                ),
            ))
        }
    }

    fn input_type(&self, input: &str) -> TensorElementType {
        self.inputs
            .get(input)
            .map_or(TensorElementType::Float32, |(ty, _)| *ty)
    }

    /// A tensor input from float32 values, narrowed to float16 for a half-precision input.
    fn tensor(
        &self,
        name: &str,
        shape: Vec<i64>,
        data: Vec<f32>,
    ) -> Result<
        (
            std::borrow::Cow<'static, str>,
            ort::session::SessionInputValue<'static>,
        ),
        ModelError,
    > {
        let runtime = |e| ModelError::runtime(&self.name, e);
        if let Some((_, dims)) = self.inputs.get(name) {
            let fits =
                dims.len() == shape.len() && dims.iter().zip(&shape).all(|(d, s)| *d < 0 || d == s);
            if !fits {
                return Err(ModelError::config(
                    &self.name,
                    format!(
                        "input `{name}`: the model takes {dims:?} (-1: any), this image is fed \
                         as {shape:?}; export it with dynamic sides or configure the size it \
                         takes"
                    ),
                ));
            }
        }
        let t: ort::session::SessionInputValue<'static> =
            if self.input_type(name) == TensorElementType::Float16 {
                let half: Vec<half::f16> = data.into_iter().map(half::f16::from_f32).collect();
                Tensor::from_array((shape, half)).map_err(runtime)?.into()
            } else {
                Tensor::from_array((shape, data)).map_err(runtime)?.into()
            };
        Ok((name.to_string().into(), t))
    }

    /// A scalar constant input: int64 for an integer, float32 otherwise.
    fn constant(
        &self,
        name: &str,
        value: Constant,
    ) -> Result<
        (
            std::borrow::Cow<'static, str>,
            ort::session::SessionInputValue<'static>,
        ),
        ModelError,
    > {
        let shape: Vec<i64> = Vec::new();
        let runtime = |e| ModelError::runtime(&self.name, e);
        let float = match value {
            Constant::Int(v) => v as f64,
            Constant::Float(v) => v,
        };
        let t: ort::session::SessionInputValue<'static> = match (value, self.input_type(name)) {
            (Constant::Int(v), TensorElementType::Int32) => {
                let v = i32::try_from(v).map_err(|_| {
                    ModelError::config(
                        &self.name,
                        format!("constant input `{name}`: {v} does not fit the model's int32"),
                    )
                })?;
                Tensor::from_array((shape, vec![v]))
                    .map_err(runtime)?
                    .into()
            }
            (Constant::Int(v), TensorElementType::Int64) => Tensor::from_array((shape, vec![v]))
                .map_err(runtime)?
                .into(),
            (_, TensorElementType::Float16) => {
                Tensor::from_array((shape, vec![half::f16::from_f64(float)]))
                    .map_err(runtime)?
                    .into()
            }
            _ => Tensor::from_array((shape, vec![float as f32]))
                .map_err(runtime)?
                .into(),
        };
        Ok((name.to_string().into(), t))
    }

    /// Runs the model and copies out the named outputs (float32 or float16), in order.
    fn run(
        &self,
        inputs: Vec<(
            std::borrow::Cow<'static, str>,
            ort::session::SessionInputValue<'static>,
        )>,
        outputs: &[&str],
    ) -> Result<Vec<Output>, ModelError> {
        let mut session = self
            .session
            .lock()
            .map_err(|_| ModelError::runtime(&self.name, "an earlier run panicked"))?;
        let answer = session
            .run(inputs)
            .map_err(|e| ModelError::runtime(&self.name, e))?;
        outputs
            .iter()
            .map(|o| {
                let value = &answer[*o];
                // Half-precision exports answer in float16; widened here, exactly.
                if let Ok((shape, values)) = value.try_extract_tensor::<half::f16>() {
                    return Ok(Output {
                        dims: shape.iter().copied().collect(),
                        values: values.iter().map(|v| v.to_f32()).collect(),
                    });
                }
                let (shape, values) = value
                    .try_extract_tensor::<f32>()
                    .map_err(|e| ModelError::bad(&self.name, format!("output `{o}`: {e}")))?;
                Ok(Output {
                    dims: shape.iter().copied().collect(),
                    values: values.to_vec(),
                })
            })
            .collect()
    }
}

/// A dense-output model (relative geometry or metric depth) in an ONNX Runtime session.
pub struct OnnxDense {
    config: DenseConfig,
    model: LoadedModel,
}

impl OnnxDense {
    pub fn load(mut config: DenseConfig, library: Option<&Path>) -> Result<Self, ModelError> {
        let mut inputs = vec![config.input.as_str()];
        inputs.extend(config.focal_input.as_deref());
        let constants: Vec<&str> = config.constants.keys().map(String::as_str).collect();
        let optional = if config.constants_optional {
            constants
        } else {
            inputs.extend(constants);
            Vec::new()
        };
        let model = LoadedModel::load(
            &config.model,
            config.threads,
            &config.execution_providers,
            library,
            &inputs,
            &optional,
            &config
                .output_names()
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
        )?;
        let (sides, why) = match (config.size, config.resize) {
            (Some([w, h]), ResizeRule::Stretch) => (
                [Side::Fixed(i64::from(h)), Side::Fixed(i64::from(w))],
                format!("size = [{w}, {h}]"),
            ),
            (Some(_), ResizeRule::KeepAspectLowerBound | ResizeRule::KeepAspectNearest) => (
                [Side::PerImage; 2],
                "a keep-aspect `resize` gives each image its own size".into(),
            ),
            (None, _) => (
                [Side::PerImage; 2],
                "no `size`: each image is fed at its own size".into(),
            ),
        };
        model.check_tensor(
            &config.input,
            &[Side::Fixed(1), Side::Fixed(3), sides[0], sides[1]],
            &why,
        )?;
        if let Some(focal) = &config.focal_input {
            model.check_tensor(focal, &[Side::Fixed(1)], "the focal length in pixels")?;
        }
        config
            .constants
            .retain(|input, _| model.inputs.contains_key(input));
        for (input, value) in &config.constants {
            model.check_constant(input, *value)?;
        }
        Ok(Self { config, model })
    }

    /// Runs the model: the depth (or inverse depth turned into depth, or the relative map
    /// of an affine output) at the image's size, and the normalised intrinsics when the
    /// model gives them (an output, or MoGe's recovery); for metric depth they are unused.
    fn infer(
        &self,
        image: &RgbImage,
        focal_px: Option<f64>,
    ) -> Result<RelativeGeometry, ModelError> {
        let c = &self.config;
        let name = &self.model.name;
        let target = c.size.map(|[w, h]| match c.resize {
            ResizeRule::Stretch => (w, h),
            ResizeRule::KeepAspectLowerBound => {
                keep_aspect_lower_bound(image.width(), image.height(), (w, h), c.multiple_of)
            }
            ResizeRule::KeepAspectNearest => {
                keep_aspect_nearest(image.width(), image.height(), (w, h), c.multiple_of)
            }
        });
        let (data, w, h) = match (c.input_filter, target) {
            (InputFilter::Cubic, Some(size)) => {
                image_to_nchw_cubic(image, size, &c.normalisation())
            }
            (InputFilter::Bilinear, Some(size)) => {
                image_to_nchw_bilinear(image, size, &c.normalisation())
            }
            (InputFilter::TorchvisionBicubic, Some((tw, th))) => image_to_nchw(
                &resize_torch_u8(image, tw, th, PilFilter::Bicubic),
                None,
                &c.normalisation(),
            ),
            (_, target) => image_to_nchw(image, target, &c.normalisation()),
        };
        let mut inputs =
            vec![self
                .model
                .tensor(&c.input, vec![1, 3, i64::from(h), i64::from(w)], data)?];
        if let Some(focal_name) = &c.focal_input {
            let focal = focal_px.ok_or_else(|| {
                ModelError::config(name, "the model takes a focal length; none was given")
            })?;
            // The model sees the resized image: its focal length is in the resized pixels.
            let in_model_px = focal * f64::from(w) / f64::from(image.width());
            inputs.push(
                self.model
                    .tensor(focal_name, vec![1], vec![in_model_px as f32])?,
            );
        }
        for (input, value) in &c.constants {
            inputs.push(self.model.constant(input, *value)?);
        }
        let names = c.output_names();
        let wanted: Vec<&str> = names.iter().map(String::as_str).collect();
        let outputs = self.model.run(inputs, &wanted)?;
        let output = |wanted: &Option<String>| {
            wanted
                .as_ref()
                .and_then(|n| names.iter().position(|m| m == n))
                .and_then(|i| outputs.get(i))
        };
        let bad = |field: &str, m: String| ModelError::bad(name, format!("output `{field}`: {m}"));
        let mut map = dense_map(&outputs[0].dims, &outputs[0].values, c.output_kind)
            .map_err(|e| bad(&c.output, e.to_string()))?;
        let (mw, mh) = (map.width, map.height);
        let count = mw as usize * mh as usize;
        let mask = match (&c.mask_output, output(&c.mask_output)) {
            (Some(field), Some(m)) => {
                if m.values.len() != count {
                    return Err(bad(
                        field,
                        format!(
                            "{} values (shape {:?}) for a {mw} x {mh} map",
                            m.values.len(),
                            m.dims
                        ),
                    ));
                }
                Some(
                    m.values
                        .iter()
                        .map(|p| *p > c.mask_threshold)
                        .collect::<Vec<bool>>(),
                )
            }
            _ => None,
        };
        let mut k_normalised = None;
        if let Some(points) = &map.points {
            let found = la3d_geometry::affine_points::recover_focal_shift(
                points,
                mask.as_deref(),
                mw as usize,
                mh as usize,
                None,
            )
            .ok_or_else(|| bad(&c.output, "the point map's size does not match".into()))?;
            // As MoGe: z + shift in float32, and no depth at or behind the camera.
            let shift = found.shift as f32;
            for (d, p) in map.values.iter_mut().zip(points) {
                *d = p[2] + shift;
            }
            k_normalised = Some(found.normalised_k(mw as usize, mh as usize));
        }
        if let Some(scale_output) = output(&c.metric_scale_output) {
            let field = c.metric_scale_output.as_deref().unwrap_or_default();
            let &[scale] = scale_output.values.as_slice() else {
                return Err(bad(
                    field,
                    format!("shape {:?}: expected one value", scale_output.dims),
                ));
            };
            if !(scale.is_finite() && scale > 0.0) {
                return Err(bad(field, format!("{scale} is not a positive scale")));
            }
            for d in &mut map.values {
                *d *= scale;
            }
        }
        if c.output_kind == DenseOutput::CanonicalInverseDepth {
            let fov_deg = match (&c.fov_output, output(&c.fov_output)) {
                (Some(field), Some(fov)) => match fov.values.as_slice() {
                    [v] => Some(f64::from(*v)),
                    _ => {
                        return Err(bad(
                            field,
                            format!("shape {:?}: expected one value", fov.dims),
                        ))
                    }
                },
                _ => None,
            };
            return canonical_to_depth(&map, image, focal_px, fov_deg, mask.as_deref())
                .map_err(|e| bad(c.fov_output.as_deref().unwrap_or(&c.output), e.to_string()));
        }
        let affine = matches!(
            c.output_kind,
            DenseOutput::AffineDisparity | DenseOutput::AffineDepth
        );
        for (i, d) in map.values.iter_mut().enumerate() {
            let masked_out = mask.as_ref().is_some_and(|m| !m[i]);
            let valid = if affine {
                d.is_finite()
            } else {
                DepthMap::is_valid_value(*d)
            };
            if masked_out || !valid {
                *d = DepthMap::INVALID;
            }
        }
        let valid = if affine {
            f32::is_finite
        } else {
            DepthMap::is_valid_value
        };
        let size = (image.width(), image.height());
        let depth = match c.output_resize {
            OutputResize::Bicubic => resample_map_bicubic(&map.values, (mw, mh), size, valid),
            corners => resample_map(
                &map.values,
                (mw, mh),
                size,
                corners == OutputResize::AlignCorners,
                valid,
            ),
        };
        if let (Some(k_name), Some(k)) = (&c.intrinsics_output, output(&c.intrinsics_output)) {
            k_normalised = Some(crate::k_from_row_major(&k.values).ok_or_else(|| {
                bad(
                    k_name,
                    format!("{} values, expected a 3 x 3 matrix", k.values.len()),
                )
            })?);
        }
        Ok(RelativeGeometry {
            depth,
            kind: match c.output_kind {
                DenseOutput::AffineDisparity => RelativeKind::AffineDisparity,
                DenseOutput::AffineDepth => RelativeKind::AffineDepth,
                _ => RelativeKind::Depth,
            },
            k_normalised,
        })
    }
}

/// Depth Pro's post-processing: canonical inverse depth made metric by the focal length
/// (given in image pixels, else from the field of view), resized to the image, clamped and
/// inverted; the intrinsics are that focal length at the image's centre.
fn canonical_to_depth(
    map: &DenseMap,
    image: &RgbImage,
    focal_px: Option<f64>,
    fov_deg: Option<f64>,
    mask: Option<&[bool]>,
) -> Result<RelativeGeometry, OutputError> {
    let (w, h) = (f64::from(image.width()), f64::from(image.height()));
    let focal = match (focal_px, fov_deg) {
        (Some(f), _) => f,
        (None, Some(fov)) => 0.5 * w / (0.5 * fov.to_radians()).tan(),
        (None, None) => return Err(OutputError::NoFocal),
    };
    if !(focal.is_finite() && focal > 0.0) {
        return Err(OutputError::BadFocal { focal, fov_deg });
    }
    let ratio = w / focal;
    let inverse: Vec<f32> = map
        .values
        .iter()
        .enumerate()
        .map(|(i, v)| {
            if mask.is_some_and(|m| !m[i]) {
                f32::NAN
            } else {
                (f64::from(*v) * ratio) as f32
            }
        })
        .collect();
    let mut depth = resample_map(
        &inverse,
        (map.width, map.height),
        (image.width(), image.height()),
        false,
        f32::is_finite,
    );
    for d in &mut depth.values_m {
        *d = if d.is_finite() {
            1.0 / d.clamp(1e-4, 1e4)
        } else {
            DepthMap::INVALID
        };
    }
    Ok(RelativeGeometry {
        depth,
        kind: RelativeKind::Depth,
        k_normalised: Some([
            [focal / w, 0.0, 0.5],
            [0.0, focal / h, 0.5],
            [0.0, 0.0, 1.0],
        ]),
    })
}

/// What is wrong with a model's output (or the focal length it needs), before the model's
/// name is put on it (`ModelError`).
#[derive(Debug, Clone, PartialEq, Error)]
enum OutputError {
    #[error("shape {dims:?}: expected [.., H, W]")]
    NotAPlane { dims: Vec<i64> },
    #[error("shape {dims:?}: a point map is [.., H, W, 3] or [.., 3, H, W]")]
    NotPoints { dims: Vec<i64> },
    #[error("shape {dims:?} does not hold {values} values")]
    Size { dims: Vec<i64>, values: usize },
    #[error("shape {dims:?}")]
    Side { dims: Vec<i64> },
    #[error("no focal length given and no `fov_output` to estimate one")]
    NoFocal,
    #[error("the focal length {focal} px (field of view {fov_deg:?} degrees) is not positive")]
    BadFocal { focal: f64, fov_deg: Option<f64> },
}

/// A dense output read: per pixel its value (depth, inverse depth turned into depth, or
/// the raw affine value), and for an affine point map the points themselves.
struct DenseMap {
    values: Vec<f32>,
    points: Option<Vec<[f32; 3]>>,
    width: u32,
    height: u32,
}

/// Reads a dense output of `kind` with leading axes of length 1 (batch, channel).
fn dense_map(dims: &[i64], values: &[f32], kind: DenseOutput) -> Result<DenseMap, OutputError> {
    let plain = |(values, width, height): (Vec<f32>, u32, u32)| DenseMap {
        values,
        points: None,
        width,
        height,
    };
    match kind {
        DenseOutput::AffinePointMap => {
            let (points, width, height) = point_triples(dims, values)?;
            Ok(DenseMap {
                values: points.iter().map(|p| p[2]).collect(),
                points: Some(points),
                width,
                height,
            })
        }
        DenseOutput::AffineDisparity
        | DenseOutput::AffineDepth
        | DenseOutput::CanonicalInverseDepth => {
            let (w, h) = plane_size(dims)?;
            Ok(plain((values.to_vec(), w, h)))
        }
        _ => dense_plane(dims, values, kind).map(plain),
    }
}

/// `(W, H)` of a `[.., H, W]` output whose leading axes are 1, checked against its values.
fn plane_size(dims: &[i64]) -> Result<(u32, u32), OutputError> {
    let first = dims.iter().position(|d| *d != 1).unwrap_or(dims.len());
    let side = |v: i64| {
        u32::try_from(v).map_err(|_| OutputError::Side {
            dims: dims.to_vec(),
        })
    };
    match dims[first..] {
        [h, w] => Ok((side(w)?, side(h)?)),
        _ => Err(OutputError::NotAPlane {
            dims: dims.to_vec(),
        }),
    }
}

/// The points of a `[.., H, W, 3]` (MoGe's layout) or `[.., 3, H, W]` output.
fn point_triples(dims: &[i64], values: &[f32]) -> Result<(Vec<[f32; 3]>, u32, u32), OutputError> {
    let first = dims.iter().position(|d| *d != 1).unwrap_or(dims.len());
    let size = |h: i64, w: i64| -> Result<(usize, usize), OutputError> {
        let (h, w) = (usize::try_from(h), usize::try_from(w));
        match (h, w) {
            (Ok(h), Ok(w))
                if h.checked_mul(w).and_then(|n| n.checked_mul(3)) == Some(values.len()) =>
            {
                Ok((h, w))
            }
            _ => Err(OutputError::Size {
                dims: dims.to_vec(),
                values: values.len(),
            }),
        }
    };
    match dims[first..] {
        [h, w, 3] => {
            let (h, w) = size(h, w)?;
            let points = values.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
            Ok((points, w as u32, h as u32))
        }
        [3, h, w] => {
            let (h, w) = size(h, w)?;
            let n = h * w;
            let points = (0..n)
                .map(|i| [values[i], values[n + i], values[2 * n + i]])
                .collect();
            Ok((points, w as u32, h as u32))
        }
        _ => Err(OutputError::NotPoints {
            dims: dims.to_vec(),
        }),
    }
}

/// The z plane of a dense output, as depth with invalid pixels NaN, and its `(W, H)`.
fn dense_plane(
    dims: &[i64],
    values: &[f32],
    kind: DenseOutput,
) -> Result<(Vec<f32>, u32, u32), OutputError> {
    // Leading axes of length 1 (batch, channel) carry nothing.
    let first = dims.iter().position(|d| *d != 1).unwrap_or(dims.len());
    let core: Vec<usize> = dims[first..].iter().map(|d| *d as usize).collect();
    let to_depth = |v: f32| {
        let z = if kind == DenseOutput::InverseDepth {
            1.0 / v
        } else {
            v
        };
        if DepthMap::is_valid_value(z) {
            z
        } else {
            DepthMap::INVALID
        }
    };
    match (kind, core.as_slice()) {
        (DenseOutput::PointMap, [3, h, w]) if *w != 3 => Ok((
            values[2 * h * w..].iter().map(|v| to_depth(*v)).collect(),
            *w as u32,
            *h as u32,
        )),
        // MoGe's layout first; `[3, H, 3]` is read this way too.
        (DenseOutput::PointMap, [h, w, 3]) => Ok((
            values.chunks_exact(3).map(|p| to_depth(p[2])).collect(),
            *w as u32,
            *h as u32,
        )),
        (DenseOutput::PointMap, _) => Err(OutputError::NotPoints {
            dims: dims.to_vec(),
        }),
        (_, [h, w]) => Ok((
            values.iter().map(|v| to_depth(*v)).collect(),
            *w as u32,
            *h as u32,
        )),
        _ => Err(OutputError::NotAPlane {
            dims: dims.to_vec(),
        }),
    }
}

impl RelativeGeometryModel for OnnxDense {
    fn relative_geometry(&self, image: &RgbImage) -> Result<RelativeGeometry, ModelError> {
        self.infer(image, None)
    }
}

impl MetricDepthModel for OnnxDense {
    fn metric_depth(
        &self,
        image: &RgbImage,
        focal_px: Option<f64>,
    ) -> Result<MetricDepth, ModelError> {
        let found = self.infer(image, focal_px)?;
        let focal_px = if self.config.output_kind == DenseOutput::CanonicalInverseDepth {
            // The focal length the depth was made metric with, given or estimated.
            found
                .k_normalised
                .map(|k| k[0][0] * f64::from(image.width()))
        } else {
            focal_px.filter(|_| self.config.focal_input.is_some())
        };
        Ok(MetricDepth {
            depth: found.depth,
            focal_px,
        })
    }
}

impl DenseConfig {
    /// The outputs read: the dense map, then the intrinsics, mask and metric scale when
    /// configured.
    fn output_names(&self) -> Vec<String> {
        let mut names = vec![self.output.clone()];
        names.extend(self.intrinsics_output.clone());
        names.extend(self.mask_output.clone());
        names.extend(self.metric_scale_output.clone());
        names.extend(self.fov_output.clone());
        names
    }

    fn normalisation(&self) -> Normalisation {
        Normalisation {
            scale: self.scale,
            mean: self.mean,
            std: self.std,
        }
    }
}

fn default_factor() -> u32 {
    4
}
fn default_tile() -> u32 {
    128
}
fn default_overlap() -> u32 {
    16
}

/// A super-resolution model run tile by tile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TiledConfig {
    pub model: PathBuf,
    /// `[1, 3, tile, tile]` float32 in.
    pub input: String,
    /// `[1, 3, tile * factor, tile * factor]` float32 out, same normalisation as the input.
    pub output: String,
    #[serde(default = "default_factor")]
    pub factor: u32,
    /// Tile side, input pixels. Images smaller than a tile are padded by repeating their
    /// edge, so models with a fixed input size work.
    #[serde(default = "default_tile")]
    pub tile: u32,
    /// Input pixels neighbouring tiles share; the seam is blended over it.
    #[serde(default = "default_overlap")]
    pub overlap: u32,
    #[serde(default = "default_scale")]
    pub scale: f32,
    #[serde(default = "default_mean")]
    pub mean: [f32; 3],
    #[serde(default = "default_std")]
    pub std: [f32; 3],
    #[serde(default = "default_threads")]
    pub threads: usize,
    #[serde(default)]
    pub execution_providers: Vec<Provider>,
}

impl TiledConfig {
    fn normalisation(&self) -> Normalisation {
        Normalisation {
            scale: self.scale,
            mean: self.mean,
            std: self.std,
        }
    }
}

pub struct OnnxTiled {
    config: TiledConfig,
    model: LoadedModel,
}

impl OnnxTiled {
    pub fn load(config: TiledConfig, library: Option<&Path>) -> Result<Self, ModelError> {
        let name = config.model.display().to_string();
        if config.factor == 0 || config.tile == 0 || config.overlap * 2 >= config.tile {
            return Err(ModelError::config(
                &name,
                format!(
                    "factor {}, tile {}, overlap {}: need factor >= 1 and overlap < tile / 2",
                    config.factor, config.tile, config.overlap
                ),
            ));
        }
        let model = LoadedModel::load(
            &config.model,
            config.threads,
            &config.execution_providers,
            library,
            &[&config.input],
            &[],
            &[&config.output],
        )?;
        let t = Side::Fixed(i64::from(config.tile));
        model.check_tensor(
            &config.input,
            &[Side::Fixed(1), Side::Fixed(3), t, t],
            &format!("tile = {}", config.tile),
        )?;
        Ok(Self { config, model })
    }

    fn run_tile(&self, tile: Vec<f32>) -> Result<Vec<f32>, ModelError> {
        let c = &self.config;
        let t = i64::from(c.tile);
        let input = self.model.tensor(&c.input, vec![1, 3, t, t], tile)?;
        let mut outputs = self.model.run(vec![input], &[&c.output])?;
        let Output { dims, values } = outputs.swap_remove(0);
        let ot = t * i64::from(c.factor);
        if dims != [1, 3, ot, ot] {
            return Err(ModelError::bad(
                &self.model.name,
                format!(
                    "output `{}`: shape {dims:?}, expected [1, 3, {ot}, {ot}] (tile {t} x factor {})",
                    c.output, c.factor
                ),
            ));
        }
        Ok(values)
    }
}

/// Tile origins along one axis of `len` pixels: stride `tile - overlap`, the last tile
/// flush with the end.
pub fn tile_starts(len: u32, tile: u32, overlap: u32) -> Vec<u32> {
    if len <= tile {
        return vec![0];
    }
    let stride = tile - overlap;
    let mut starts: Vec<u32> = (0..)
        .map(|i| i * stride)
        .take_while(|s| s + tile < len)
        .collect();
    starts.push(len - tile);
    starts
}

/// Blend weight at `u` of `span` output pixels: rising over `ramp` pixels at an edge that
/// meets another tile, 1 elsewhere. The rise is a smoothstep, so the few pixels next to a
/// tile's edge, which a model with spatial context sees least of, weigh almost nothing.
fn feather(u: u32, span: u32, ramp: u32, before: bool, after: bool) -> f32 {
    let ramp = ramp.max(1) as f32;
    let smooth = |t: f32| {
        let t = t.clamp(0.0, 1.0);
        t * t * (3.0 - 2.0 * t)
    };
    let mut w = 1.0f32;
    if before {
        w = w.min(smooth((u as f32 + 0.5) / ramp));
    }
    if after {
        w = w.min(smooth((span as f32 - u as f32 - 0.5) / ramp));
    }
    w
}

impl SuperResolutionModel for OnnxTiled {
    fn factor(&self) -> u32 {
        self.config.factor
    }

    fn upscale(&self, image: &RgbImage) -> Result<RgbImage, ModelError> {
        let c = &self.config;
        let norm = c.normalisation();
        let (w, h) = image.dimensions();
        let (f, t) = (c.factor, c.tile);
        let (ow, oh) = (w * f, h * f);
        let mut sum = vec![0.0f32; 3 * ow as usize * oh as usize];
        let mut weight = vec![0.0f32; ow as usize * oh as usize];
        let xs = tile_starts(w, t, c.overlap);
        let ys = tile_starts(h, t, c.overlap);
        let tile_plane = (t * t) as usize;
        let out_t = t * f;
        let out_plane = (out_t * out_t) as usize;
        for (yi, &y0) in ys.iter().enumerate() {
            for (xi, &x0) in xs.iter().enumerate() {
                let mut tile = vec![0.0f32; 3 * tile_plane];
                for ty in 0..t {
                    for tx in 0..t {
                        // Past the image (a tile larger than it): repeat the edge.
                        let p = image.get_pixel((x0 + tx).min(w - 1), (y0 + ty).min(h - 1));
                        for ch in 0..3 {
                            tile[ch * tile_plane + (ty * t + tx) as usize] =
                                norm.apply(p.0[ch], ch);
                        }
                    }
                }
                let out = self.run_tile(tile)?;
                let ramp = c.overlap * f;
                let wxs: Vec<f32> = (0..out_t)
                    .map(|ux| feather(ux, out_t, ramp, xi > 0, xi + 1 < xs.len()))
                    .collect();
                for uy in 0..out_t {
                    let gy = y0 * f + uy;
                    if gy >= oh {
                        break;
                    }
                    let wy = feather(uy, out_t, ramp, yi > 0, yi + 1 < ys.len());
                    for ux in 0..out_t {
                        let gx = x0 * f + ux;
                        if gx >= ow {
                            break;
                        }
                        let wgt = wxs[ux as usize] * wy;
                        let g = (gy * ow + gx) as usize;
                        let u = (uy * out_t + ux) as usize;
                        weight[g] += wgt;
                        for ch in 0..3 {
                            sum[ch * (ow * oh) as usize + g] += wgt * out[ch * out_plane + u];
                        }
                    }
                }
            }
        }
        let plane = (ow * oh) as usize;
        for (i, wgt) in weight.iter().enumerate() {
            // Every output pixel lies inside some tile away from its feathered edge, so its
            // weight is positive.
            for ch in 0..3 {
                sum[ch * plane + i] /= wgt.max(f32::MIN_POSITIVE);
            }
        }
        Ok(nchw_to_image(&sum, ow, oh, &norm))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_cover_every_pixel_with_the_overlap_asked() {
        for (len, tile, overlap) in [
            (10, 16, 4),
            (16, 16, 4),
            (17, 16, 4),
            (100, 32, 8),
            (257, 64, 16),
        ] {
            let s = tile_starts(len, tile, overlap);
            assert_eq!(s[0], 0);
            assert!(s.last().copied().unwrap_or(0) + tile >= len);
            for pair in s.windows(2) {
                assert!(pair[1] > pair[0], "{s:?}");
                assert!(pair[0] + tile >= pair[1] + overlap, "overlap {s:?}");
            }
        }
    }

    /// Depth Pro's post-processing on a known map: a constant canonical inverse depth `c`
    /// with focal `f` on a `W`-wide image is depth `f / (W c)`; without a focal the field of
    /// view gives it; neither is an error; a field of view on another kind is refused.
    #[test]
    fn canonical_inverse_depth_is_made_metric_by_the_focal_length() {
        let map = DenseMap {
            values: vec![0.5; 4],
            points: None,
            width: 2,
            height: 2,
        };
        let image = RgbImage::new(200, 100);
        let g = canonical_to_depth(&map, &image, Some(400.0), None, None).unwrap();
        assert!(g.depth.values_m.iter().all(|d| (d - 4.0).abs() < 1e-6));
        assert_eq!(g.k_normalised.unwrap()[0][0], 2.0);
        // A 90-degree field of view: f = W / 2.
        let g = canonical_to_depth(&map, &image, None, Some(90.0), None).unwrap();
        assert!(g.depth.values_m.iter().all(|d| (d - 1.0).abs() < 1e-6));
        assert!((g.k_normalised.unwrap()[1][1] - 1.0).abs() < 1e-12);
        // Zero inverse depth is clamped (1e4 m), a masked pixel invalid.
        let zeros = DenseMap {
            values: vec![0.0; 4],
            ..map
        };
        let g = canonical_to_depth(&zeros, &image, Some(100.0), None, Some(&[true; 4])).unwrap();
        assert!(g.depth.values_m.iter().all(|d| *d == 1e4));
        assert_eq!(
            canonical_to_depth(&zeros, &image, None, None, None).unwrap_err(),
            OutputError::NoFocal
        );
        assert!(canonical_to_depth(&zeros, &image, None, Some(0.0), None).is_err());
        let spec: DenseSpec = toml::from_str(
            "model = \"m.onnx\"\ninput = \"i\"\noutput = \"o\"\noutput_kind = \"depth\"\nfov_output = \"fov\"\n",
        )
        .unwrap();
        let err = DenseConfig::try_from(spec).unwrap_err();
        assert!(
            err.to_string().contains("`fov_output` with `depth`"),
            "{err}"
        );
    }

    #[test]
    fn dense_outputs_of_each_kind_and_layout() {
        // 2 x 3 map, z = 1..6.
        let z: Vec<f32> = (1..=6).map(|v| v as f32).collect();
        let (d, w, h) = dense_plane(&[1, 1, 2, 3], &z, DenseOutput::Depth).unwrap();
        assert_eq!((d.clone(), w, h), (z.clone(), 3, 2));
        let inv: Vec<f32> = z.iter().map(|v| 1.0 / v).collect();
        let (d2, ..) = dense_plane(&[1, 2, 3], &inv, DenseOutput::InverseDepth).unwrap();
        for (a, b) in d2.iter().zip(&z) {
            assert!((a - b).abs() < 1e-5);
        }
        let hwc: Vec<f32> = z.iter().flat_map(|v| [0.0, 0.0, *v]).collect();
        assert_eq!(
            dense_plane(&[1, 2, 3, 3], &hwc, DenseOutput::PointMap)
                .unwrap()
                .0,
            z
        );
        let z8: Vec<f32> = (1..=8).map(|v| v as f32).collect();
        let mut chw = vec![0.0; 16];
        chw.extend(&z8);
        let (d3, w3, h3) = dense_plane(&[1, 3, 2, 4], &chw, DenseOutput::PointMap).unwrap();
        assert_eq!((d3, w3, h3), (z8, 4, 2));
        let bad = dense_plane(&[1, 2, 3, 4], &[0.0; 24], DenseOutput::PointMap).unwrap_err();
        assert!(bad.to_string().contains("[1, 2, 3, 4]"), "{bad}");
        let neg = dense_plane(&[2, 1], &[-1.0, 0.0], DenseOutput::Depth)
            .unwrap()
            .0;
        assert!(neg.iter().all(|v| v.is_nan()));
    }
}

fn sam_side() -> u32 {
    1024
}
fn sam_mean() -> [f32; 3] {
    [123.675, 116.28, 103.53]
}
fn sam_std() -> [f32; 3] {
    [58.395, 57.12, 57.375]
}

/// SAM exported as its repository's `scripts/export_onnx_model.py` does: the image encoder
/// alone (`image` [1, 3, side, side], normalised in 0-255 units and zero-padded as
/// `Sam.preprocess` does, in; `image_embeddings` out) and the prompt decoder
/// (`SamOnnxModel`: `image_embeddings, point_coords, point_labels, mask_input,
/// has_mask_input, orig_im_size` in; `masks, iou_predictions, ..` out, logits at the
/// original size).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamConfig {
    pub encoder: PathBuf,
    pub decoder: PathBuf,
    /// The encoder's square input (SAM's `ResizeLongestSide` target).
    #[serde(default = "sam_side")]
    pub side: u32,
    #[serde(default = "sam_mean")]
    pub pixel_mean: [f32; 3],
    #[serde(default = "sam_std")]
    pub pixel_std: [f32; 3],
    /// Logits above this are inside (SAM's `mask_threshold`, 0).
    #[serde(default)]
    pub mask_threshold: f32,
    #[serde(default = "default_threads")]
    pub threads: usize,
    #[serde(default)]
    pub execution_providers: Vec<Provider>,
}

const SAM_DECODER_INPUTS: [&str; 6] = [
    "image_embeddings",
    "point_coords",
    "point_labels",
    "mask_input",
    "has_mask_input",
    "orig_im_size",
];

/// SAM's two ONNX sessions.
pub struct OnnxSam {
    config: SamConfig,
    encoder: LoadedModel,
    decoder: LoadedModel,
}

impl OnnxSam {
    pub fn load(config: SamConfig, library: Option<&Path>) -> Result<Self, ModelError> {
        let encoder = LoadedModel::load(
            &config.encoder,
            config.threads,
            &config.execution_providers,
            library,
            &["image"],
            &[],
            &["image_embeddings"],
        )?;
        let side = Side::Fixed(i64::from(config.side));
        encoder.check_tensor(
            "image",
            &[Side::Fixed(1), Side::Fixed(3), side, side],
            &format!("side = {}", config.side),
        )?;
        let decoder = LoadedModel::load(
            &config.decoder,
            config.threads,
            &config.execution_providers,
            library,
            &SAM_DECODER_INPUTS,
            &[],
            &["masks", "iou_predictions"],
        )?;
        Ok(Self {
            config,
            encoder,
            decoder,
        })
    }

    /// `ResizeLongestSide.get_preprocess_shape`: the longer side to `side`, rounded.
    fn resized(&self, w: u32, h: u32) -> (u32, u32) {
        let scale = f64::from(self.config.side) / f64::from(w.max(h));
        let round = |v: u32| (f64::from(v) * scale + 0.5) as u32;
        (round(w).max(1), round(h).max(1))
    }
}

impl crate::SegmentationModel for OnnxSam {
    fn segment_boxes(
        &self,
        image: &RgbImage,
        boxes: &[[f64; 4]],
    ) -> Result<Vec<crate::BoxMask>, ModelError> {
        let c = &self.config;
        let (w, h) = image.dimensions();
        let (rw, rh) = self.resized(w, h);
        let norm = Normalisation {
            scale: 1.0,
            mean: c.pixel_mean,
            std: c.pixel_std,
        };
        // Resized as SamPredictor does (PIL's bilinear), then normalised.
        let (resized, _, _) = image_to_nchw(
            &crate::resample::resize_pil_bilinear(image, rw, rh),
            None,
            &norm,
        );
        // Zero-padded at the bottom and right to side x side, after normalising.
        let side = c.side as usize;
        let mut input = vec![0.0f32; 3 * side * side];
        let (rw, rh) = (rw as usize, rh as usize);
        for ch in 0..3 {
            for y in 0..rh.min(side) {
                let from = ch * rw * rh + y * rw;
                let to = ch * side * side + y * side;
                let n = rw.min(side);
                input[to..to + n].copy_from_slice(&resized[from..from + n]);
            }
        }
        let s = i64::from(c.side);
        let encoded = self.encoder.run(
            vec![self.encoder.tensor("image", vec![1, 3, s, s], input)?],
            &["image_embeddings"],
        )?;
        let Some(embeddings) = encoded.into_iter().next() else {
            return Err(ModelError::bad(&self.encoder.name, "no `image_embeddings`"));
        };
        let (sx, sy) = (rw as f64 / f64::from(w), rh as f64 / f64::from(h));
        let low = embeddings.dims.get(2).copied().unwrap_or(64) * 4;
        let plane = w as usize * h as usize;
        boxes
            .iter()
            .map(|b| {
                let coords = vec![
                    (b[0] * sx) as f32,
                    (b[1] * sy) as f32,
                    (b[2] * sx) as f32,
                    (b[3] * sy) as f32,
                ];
                let d = &self.decoder;
                let inputs = vec![
                    d.tensor(
                        "image_embeddings",
                        embeddings.dims.clone(),
                        embeddings.values.clone(),
                    )?,
                    d.tensor("point_coords", vec![1, 2, 2], coords)?,
                    d.tensor("point_labels", vec![1, 2], vec![2.0, 3.0])?,
                    d.tensor(
                        "mask_input",
                        vec![1, 1, low, low],
                        vec![0.0; (low * low) as usize],
                    )?,
                    d.tensor("has_mask_input", vec![1], vec![0.0])?,
                    d.tensor("orig_im_size", vec![2], vec![h as f32, w as f32])?,
                ];
                let out = d.run(inputs, &["masks", "iou_predictions"])?;
                let (masks, scores) = (&out[0], &out[1]);
                // The single-mask answer (SAM's `multimask_output=False`) is the first.
                if masks.values.len() < plane || scores.values.is_empty() {
                    return Err(ModelError::bad(
                        &d.name,
                        format!(
                            "output `masks`: shape {:?}, expected [1, N, {h}, {w}]",
                            masks.dims
                        ),
                    ));
                }
                Ok(crate::BoxMask {
                    width: w,
                    height: h,
                    inside: masks.values[..plane]
                        .iter()
                        .map(|v| *v > c.mask_threshold)
                        .collect(),
                    score: scores.values[0],
                })
            })
            .collect()
    }
}
