//! The models file (TOML): which backend serves each capability. A capability left out
//! keeps its default: depth, elevation and meshes from the artifacts folder, Lanczos
//! super-resolution, no amodal completion, no matcher, no segmentation.
//!
//! ```toml
//! onnxruntime = "/opt/onnxruntime/libonnxruntime.so"   # optional; else ORT_DYLIB_PATH
//!
//! [relative_geometry]
//! backend = "onnx"
//! model = "moge-2-vits.onnx"     # relative to this file
//! preset = "moge-2"              # the export's inputs, outputs and post-processing
//!
//! [metric_depth]
//! backend = "remote"
//! url = "http://triton:8000"
//! model = "metric3d"
//!
//! [image_to_3d]
//! backend = "remote"
//! url = "http://trellis:8080"
//! model = "trellis"
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::builtin::{LanczosUpscale, NoAmodalCompletion};
use crate::onnx::{DenseConfig, OnnxDense, OnnxTiled, TiledConfig};
use crate::remote::{RemoteConfig, RemoteModel};
use crate::{
    AmodalCompletionModel, ElevationModel, ImageTo3dModel, MatcherModel, MetricDepthModel,
    ModelError, RelativeGeometryModel, SuperResolutionModel,
};

/// Relative geometry or metric depth.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "backend", rename_all = "snake_case")]
pub enum DepthBackend {
    #[default]
    Artifacts,
    Onnx(DenseConfig),
    Remote(RemoteConfig),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "backend", rename_all = "snake_case")]
pub enum SuperResolutionBackend {
    /// Built in.
    Lanczos {
        #[serde(default = "four")]
        factor: u32,
    },
    Onnx(TiledConfig),
    Remote(RemoteConfig),
}

fn four() -> u32 {
    4
}

impl Default for SuperResolutionBackend {
    fn default() -> Self {
        SuperResolutionBackend::Lanczos { factor: 4 }
    }
}

/// Amodal completion, matching or detection: absent, or a remote model.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "backend", rename_all = "snake_case")]
pub enum OptionalBackend {
    #[default]
    None,
    Remote(RemoteConfig),
}

impl OptionalBackend {
    pub fn is_none(&self) -> bool {
        matches!(self, Self::None)
    }
}

/// Elevation or the mesh: the artifacts folder, or a remote model.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "backend", rename_all = "snake_case")]
pub enum ArtifactOrRemote {
    #[default]
    Artifacts,
    Remote(RemoteConfig),
}

/// Box-prompted segmentation: absent, SAM in ONNX Runtime, or a remote model.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "backend", rename_all = "snake_case")]
pub enum SegmentationBackend {
    #[default]
    None,
    Onnx(crate::onnx::SamConfig),
    Remote(RemoteConfig),
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelsConfig {
    /// ONNX Runtime's shared library; absent: `ORT_DYLIB_PATH`.
    pub onnxruntime: Option<PathBuf>,
    pub relative_geometry: DepthBackend,
    pub metric_depth: DepthBackend,
    pub super_resolution: SuperResolutionBackend,
    pub amodal_completion: OptionalBackend,
    pub elevation: ArtifactOrRemote,
    pub image_to_3d: ArtifactOrRemote,
    pub matcher: OptionalBackend,
    /// Masks from 2D boxes, for datasets that have boxes but no masks.
    pub segmentation: SegmentationBackend,
    /// Boxes from category names, for photos with no annotations (`la3d label --photos`).
    /// Left out of the serialised form when absent, so that runs recorded before it keep
    /// their names.
    #[serde(skip_serializing_if = "OptionalBackend::is_none")]
    pub detection: OptionalBackend,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("{path}: {source}")]
    Parse {
        path: String,
        #[source]
        source: ParseError,
    },
    #[error("models entry {entry:?}: {message}")]
    Entry { entry: String, message: String },
    #[error("no models configuration named {name:?} ({known})")]
    Unknown { name: String, known: String },
}

impl ModelsConfig {
    /// Reads a models file; relative model paths are taken from the file's folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: shown.clone(),
            message: e.to_string(),
        })?;
        let mut config = Self::parse(&text).map_err(|source| ConfigError::Parse {
            path: shown,
            source,
        })?;
        config.resolve_paths(path.parent().unwrap_or(Path::new(".")));
        Ok(config)
    }

    /// Parses TOML text; errors give the line and the key.
    pub fn parse(text: &str) -> Result<Self, ParseError> {
        toml::from_str(text).map_err(|e| placed(text, e))
    }

    fn resolve_paths(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Some(p) = &mut self.onnxruntime {
            fix(p);
        }
        for d in [&mut self.relative_geometry, &mut self.metric_depth] {
            if let DepthBackend::Onnx(c) = d {
                fix(&mut c.model);
            }
        }
        if let SuperResolutionBackend::Onnx(c) = &mut self.super_resolution {
            fix(&mut c.model);
        }
        if let SegmentationBackend::Onnx(c) = &mut self.segmentation {
            fix(&mut c.encoder);
            fix(&mut c.decoder);
        }
        for remote in self.remotes_mut() {
            if let Some(p) = &mut remote.ca_cert {
                fix(p);
            }
        }
    }

    /// Every remote model of the file.
    fn remotes_mut(&mut self) -> Vec<&mut RemoteConfig> {
        let mut out = Vec::new();
        for d in [&mut self.relative_geometry, &mut self.metric_depth] {
            if let DepthBackend::Remote(c) = d {
                out.push(c);
            }
        }
        if let SuperResolutionBackend::Remote(c) = &mut self.super_resolution {
            out.push(c);
        }
        for o in [
            &mut self.amodal_completion,
            &mut self.matcher,
            &mut self.detection,
        ] {
            if let OptionalBackend::Remote(c) = o {
                out.push(c);
            }
        }
        for a in [&mut self.elevation, &mut self.image_to_3d] {
            if let ArtifactOrRemote::Remote(c) = a {
                out.push(c);
            }
        }
        if let SegmentationBackend::Remote(c) = &mut self.segmentation {
            out.push(c);
        }
        out
    }

    /// `true` when the scene stage reads its depth from the artifacts folder.
    pub fn scene_from_artifacts(&self) -> bool {
        self.relative_geometry == DepthBackend::Artifacts
            && self.metric_depth == DepthBackend::Artifacts
    }
}

/// The models configurations a deployment offers, by name. Submissions pick one by its
/// name and can say nothing else about models: which files are loaded, which library is
/// linked and which servers receive images are the deployment's choice (`la3d serve
/// --models` and `la3d work --models`), never a submitter's.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelCatalogue {
    entries: std::collections::BTreeMap<String, ModelsConfig>,
}

impl ModelCatalogue {
    /// Reads `NAME=FILE` entries (`la3d serve` / `la3d work --models`), each file with
    /// [`ModelsConfig::load`].
    pub fn from_entries<S: AsRef<str>>(entries: &[S]) -> Result<Self, ConfigError> {
        let mut catalogue = Self::default();
        for entry in entries {
            let entry = entry.as_ref();
            let Some((name, file)) = entry.split_once('=') else {
                return Err(ConfigError::Entry {
                    entry: entry.to_string(),
                    message: "expected NAME=FILE".into(),
                });
            };
            let config = ModelsConfig::load(Path::new(file))?;
            catalogue.insert(name, config)?;
        }
        Ok(catalogue)
    }

    /// Adds a configuration; names are 1 to 64 of `A-Z a-z 0-9 _ - .` and unique.
    pub fn insert(&mut self, name: &str, config: ModelsConfig) -> Result<(), ConfigError> {
        let valid = !name.is_empty()
            && name.len() <= 64
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
        if !valid {
            return Err(ConfigError::Entry {
                entry: name.to_string(),
                message: "a models name is 1 to 64 of A-Z a-z 0-9 _ - .".into(),
            });
        }
        if self.entries.insert(name.to_string(), config).is_some() {
            return Err(ConfigError::Entry {
                entry: name.to_string(),
                message: "named twice".into(),
            });
        }
        Ok(())
    }

    pub fn get(&self, name: &str) -> Option<&ModelsConfig> {
        self.entries.get(name)
    }

    /// The configuration a dataset names (`None`: everything from the artifacts folder).
    pub fn resolve(&self, name: Option<&str>) -> Result<ModelsConfig, ConfigError> {
        match name {
            None => Ok(ModelsConfig::default()),
            Some(name) => self.get(name).cloned().ok_or_else(|| ConfigError::Unknown {
                name: name.to_string(),
                known: self.names_text(),
            }),
        }
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(String::as_str)
    }

    fn names_text(&self) -> String {
        if self.entries.is_empty() {
            "none is configured".into()
        } else {
            format!("known: {}", self.names().collect::<Vec<_>>().join(", "))
        }
    }
}

/// The backends of a run, loaded. `None` means "read the artifacts folder" (depth,
/// elevation, mesh) or "not available" (matcher).
#[derive(Clone)]
pub struct Models {
    pub relative_geometry: Option<Arc<dyn RelativeGeometryModel>>,
    pub metric_depth: Option<Arc<dyn MetricDepthModel>>,
    pub super_resolution: Arc<dyn SuperResolutionModel>,
    pub amodal_completion: Arc<dyn AmodalCompletionModel>,
    pub elevation: Option<Arc<dyn ElevationModel>>,
    pub image_to_3d: Option<Arc<dyn ImageTo3dModel>>,
    pub matcher: Option<Arc<dyn MatcherModel>>,
    pub segmentation: Option<Arc<dyn crate::SegmentationModel>>,
    pub detection: Option<Arc<dyn crate::DetectionModel>>,
}

impl Default for Models {
    /// Everything from the artifacts folder, Lanczos super-resolution.
    fn default() -> Self {
        Self {
            relative_geometry: None,
            metric_depth: None,
            super_resolution: Arc::new(LanczosUpscale::default()),
            amodal_completion: Arc::new(NoAmodalCompletion),
            elevation: None,
            image_to_3d: None,
            matcher: None,
            segmentation: None,
            detection: None,
        }
    }
}

impl std::fmt::Debug for Models {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Models")
            .field("relative_geometry", &self.relative_geometry.is_some())
            .field("metric_depth", &self.metric_depth.is_some())
            .field("elevation", &self.elevation.is_some())
            .field("image_to_3d", &self.image_to_3d.is_some())
            .field("matcher", &self.matcher.is_some())
            .field("segmentation", &self.segmentation.is_some())
            .field("detection", &self.detection.is_some())
            .finish()
    }
}

impl Models {
    /// Loads every configured backend (ONNX sessions are created here, once).
    pub fn load(config: &ModelsConfig) -> Result<Self, ModelError> {
        let lib = config.onnxruntime.as_deref();
        let remote = |c: &RemoteConfig| RemoteModel::new(c.clone()).map(Arc::new);
        let depth = |d: &DepthBackend| -> Result<Option<Arc<OnnxOrRemote>>, ModelError> {
            Ok(match d {
                DepthBackend::Artifacts => None,
                DepthBackend::Onnx(c) => Some(Arc::new(OnnxOrRemote::Onnx(OnnxDense::load(
                    c.clone(),
                    lib,
                )?))),
                DepthBackend::Remote(c) => {
                    Some(Arc::new(OnnxOrRemote::Remote(RemoteModel::new(c.clone())?)))
                }
            })
        };
        if let DepthBackend::Onnx(c) = &config.metric_depth {
            use crate::onnx::DenseOutput;
            let metric = match c.output_kind {
                DenseOutput::AffinePointMap => c.metric_scale_output.is_some(),
                DenseOutput::AffineDisparity | DenseOutput::AffineDepth => false,
                DenseOutput::Depth
                | DenseOutput::InverseDepth
                | DenseOutput::PointMap
                | DenseOutput::CanonicalInverseDepth => true,
            };
            if !metric {
                return Err(ModelError::config(
                    &c.model.display().to_string(),
                    format!(
                        "[metric_depth]: output_kind {:?} is not metric (a scale is unknown; an \
                         affine point map needs `metric_scale_output`); serve it as \
                         [relative_geometry]",
                        c.output_kind
                    ),
                ));
            }
        }
        let section = |name: &'static str| move |e: ModelError| e.in_section(name);
        let relative_geometry = depth(&config.relative_geometry)
            .map_err(section("relative_geometry"))?
            .map(|m| m as Arc<dyn RelativeGeometryModel>);
        let metric_depth = depth(&config.metric_depth)
            .map_err(section("metric_depth"))?
            .map(|m| m as Arc<dyn MetricDepthModel>);
        let super_resolution: Arc<dyn SuperResolutionModel> = match &config.super_resolution {
            SuperResolutionBackend::Lanczos { factor } => {
                Arc::new(LanczosUpscale { factor: *factor })
            }
            SuperResolutionBackend::Onnx(c) => {
                Arc::new(OnnxTiled::load(c.clone(), lib).map_err(section("super_resolution"))?)
            }
            SuperResolutionBackend::Remote(c) => remote(c).map_err(section("super_resolution"))?,
        };
        let amodal_completion: Arc<dyn AmodalCompletionModel> = match &config.amodal_completion {
            OptionalBackend::None => Arc::new(NoAmodalCompletion),
            OptionalBackend::Remote(c) => remote(c).map_err(section("amodal_completion"))?,
        };
        let elevation = match &config.elevation {
            ArtifactOrRemote::Artifacts => None,
            ArtifactOrRemote::Remote(c) => {
                Some(remote(c).map_err(section("elevation"))? as Arc<dyn ElevationModel>)
            }
        };
        let image_to_3d = match &config.image_to_3d {
            ArtifactOrRemote::Artifacts => None,
            ArtifactOrRemote::Remote(c) => {
                Some(remote(c).map_err(section("image_to_3d"))? as Arc<dyn ImageTo3dModel>)
            }
        };
        let matcher = match &config.matcher {
            OptionalBackend::None => None,
            OptionalBackend::Remote(c) => {
                Some(remote(c).map_err(section("matcher"))? as Arc<dyn MatcherModel>)
            }
        };
        let segmentation =
            match &config.segmentation {
                SegmentationBackend::None => None,
                SegmentationBackend::Onnx(c) => Some(Arc::new(
                    crate::onnx::OnnxSam::load(c.clone(), lib).map_err(section("segmentation"))?,
                )
                    as Arc<dyn crate::SegmentationModel>),
                SegmentationBackend::Remote(c) => Some(remote(c).map_err(section("segmentation"))?
                    as Arc<dyn crate::SegmentationModel>),
            };
        let detection = match &config.detection {
            OptionalBackend::None => None,
            OptionalBackend::Remote(c) => {
                Some(remote(c).map_err(section("detection"))? as Arc<dyn crate::DetectionModel>)
            }
        };
        Ok(Self {
            relative_geometry,
            metric_depth,
            super_resolution,
            amodal_completion,
            elevation,
            image_to_3d,
            matcher,
            segmentation,
            detection,
        })
    }
}

/// A depth backend, either kind, behind both depth capabilities.
enum OnnxOrRemote {
    Onnx(OnnxDense),
    Remote(RemoteModel),
}

impl RelativeGeometryModel for OnnxOrRemote {
    fn relative_geometry(
        &self,
        image: &crate::RgbImage,
    ) -> Result<crate::RelativeGeometry, ModelError> {
        match self {
            OnnxOrRemote::Onnx(m) => m.relative_geometry(image),
            OnnxOrRemote::Remote(m) => m.relative_geometry(image),
        }
    }
}

impl MetricDepthModel for OnnxOrRemote {
    fn metric_depth(
        &self,
        image: &crate::RgbImage,
        focal_px: Option<f64>,
    ) -> Result<crate::MetricDepth, ModelError> {
        match self {
            OnnxOrRemote::Onnx(m) => m.metric_depth(image, focal_px),
            OnnxOrRemote::Remote(m) => m.metric_depth(image, focal_px),
        }
    }
}

/// A parse error with its place. A section read through a tagged enum (`backend = ...`) is
/// buffered before it is read, and serde then reports its unknown names at the section's
/// header (or at line 1, column 1); such an error is placed again at the key or value it
/// names.
fn placed(text: &str, e: toml::de::Error) -> ParseError {
    let message = e.message();
    let token = ["unknown variant `", "unknown field `"]
        .iter()
        .find_map(|lead| message.split_once(lead)?.1.split_once('`').map(|(t, _)| t));
    let Some(token) = token else {
        return ParseError::Toml(e);
    };
    let Ok(doc) = toml::de::DeTable::parse(text) else {
        return ParseError::Toml(e);
    };
    let Some((key, offset)) = find_token(doc.get_ref(), token, "") else {
        return ParseError::Toml(e);
    };
    if e.span().is_some_and(|s| s.contains(&offset)) {
        return ParseError::Toml(e);
    }
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    ParseError::Placed {
        line,
        column,
        key,
        message: message.to_string(),
    }
}

/// A models file that is not TOML or not a models configuration, with its place.
#[derive(Debug, thiserror::Error)]
pub enum ParseError {
    /// toml's own error, which names its place.
    #[error(transparent)]
    Toml(#[from] toml::de::Error),
    /// An unknown name that toml placed at its section's header, placed again at its key.
    #[error("TOML parse error at line {line}, column {column}, key `{key}`: {message}")]
    Placed {
        line: usize,
        column: usize,
        key: String,
        message: String,
    },
}

/// Where `token` is a key or a string value in `table`: its dotted key and byte offset.
fn find_token(table: &toml::de::DeTable<'_>, token: &str, path: &str) -> Option<(String, usize)> {
    for (key, value) in table.iter() {
        let name = key.get_ref().as_ref();
        let dotted = if path.is_empty() {
            name.to_string()
        } else {
            format!("{path}.{name}")
        };
        if name == token {
            return Some((dotted, key.span().start));
        }
        match value.get_ref() {
            toml::de::DeValue::String(v) if v.as_ref() == token => {
                return Some((dotted, value.span().start));
            }
            toml::de::DeValue::Table(inner) => {
                if let Some(found) = find_token(inner, token, &dotted) {
                    return Some(found);
                }
            }
            _ => {}
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_file_is_the_artifacts_default() {
        let c = ModelsConfig::parse("").unwrap();
        assert_eq!(c, ModelsConfig::default());
        assert!(c.scene_from_artifacts());
    }

    #[test]
    fn every_backend_kind_parses_and_paths_resolve_beside_the_file() {
        let text = r#"
            onnxruntime = "lib/libonnxruntime.so"
            [relative_geometry]
            backend = "onnx"
            model = "moge.onnx"
            input = "image"
            output = "points"
            output_kind = "point_map"
            intrinsics_output = "intrinsics"
            size = [518, 392]
            mean = [0.485, 0.456, 0.406]
            std = [0.229, 0.224, 0.225]
            [metric_depth]
            backend = "remote"
            url = "http://triton:8000"
            model = "depth_pro"
            timeout_s = 30
            [super_resolution]
            backend = "onnx"
            model = "/abs/sr.onnx"
            input = "x"
            output = "y"
            tile = 64
            overlap = 8
            [amodal_completion]
            backend = "remote"
            url = "http://gen3dsr:8000"
            model = "amodal"
            [image_to_3d]
            backend = "remote"
            url = "http://trellis:8000"
            model = "trellis"
        "#;
        let dir = std::env::temp_dir().join(format!("la3d-models-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("models.toml");
        std::fs::write(&file, text).unwrap();
        let c = ModelsConfig::load(&file).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        let DepthBackend::Onnx(rel) = &c.relative_geometry else {
            panic!("{:?}", c.relative_geometry)
        };
        assert_eq!(rel.model, dir.join("moge.onnx"));
        assert_eq!(rel.size, Some([518, 392]));
        assert_eq!(c.onnxruntime, Some(dir.join("lib/libonnxruntime.so")));
        let SuperResolutionBackend::Onnx(sr) = &c.super_resolution else {
            panic!()
        };
        assert_eq!(sr.model, PathBuf::from("/abs/sr.onnx"));
        assert_eq!((sr.factor, sr.tile, sr.overlap), (4, 64, 8));
        let DepthBackend::Remote(m) = &c.metric_depth else {
            panic!()
        };
        assert_eq!((m.timeout_s, m.retries), (30.0, 3));
        assert_eq!(c.elevation, ArtifactOrRemote::Artifacts);
        assert!(!c.scene_from_artifacts());
    }

    #[test]
    fn a_catalogue_names_its_configurations_and_refuses_others() {
        let dir = std::env::temp_dir().join(format!("la3d-catalogue-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("remote.toml");
        std::fs::write(
            &file,
            "[elevation]\nbackend = \"remote\"\nurl = \"http://e:8000\"\nmodel = \"e\"\n",
        )
        .unwrap();
        let entry = format!("gpu={}", file.display());
        let c = ModelCatalogue::from_entries(&[entry.as_str()]).unwrap();
        assert_eq!(c.names().collect::<Vec<_>>(), ["gpu"]);
        assert!(matches!(
            c.resolve(Some("gpu")).unwrap().elevation,
            ArtifactOrRemote::Remote(_)
        ));
        assert_eq!(c.resolve(None).unwrap(), ModelsConfig::default());
        let unknown = c.resolve(Some("other")).unwrap_err().to_string();
        assert!(
            unknown.contains("\"other\"") && unknown.contains("known: gpu"),
            "{unknown}"
        );
        let twice = ModelCatalogue::from_entries(&[entry.as_str(), entry.as_str()]).unwrap_err();
        assert!(twice.to_string().contains("named twice"), "{twice}");
        let bare = ModelCatalogue::from_entries(&[file.display().to_string()]).unwrap_err();
        assert!(bare.to_string().contains("NAME=FILE"), "{bare}");
        let bad_name = ModelCatalogue::from_entries(&[format!("a/b={}", file.display())]);
        assert!(bad_name.is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn mistakes_are_named_with_their_key() {
        let unknown = ModelsConfig::parse("[metric_depth]\nbackend = \"onnx\"\nmodel = \"a.onnx\"\ninput = \"i\"\noutput = \"o\"\noutput_kind = \"depth\"\nmeen = [0, 0, 0]\n").unwrap_err().to_string();
        assert!(unknown.contains("meen"), "{unknown}");
        let kind = ModelsConfig::parse("[metric_depth]\nbackend = \"onnx\"\nmodel = \"a.onnx\"\ninput = \"i\"\noutput = \"o\"\noutput_kind = \"disparity\"\n").unwrap_err().to_string();
        assert!(kind.contains("disparity"), "{kind}");
        let backend = ModelsConfig::parse("[image_to_3d]\nbackend = \"onnx\"\n")
            .unwrap_err()
            .to_string();
        assert!(
            backend.contains("onnx") && backend.contains("line 2"),
            "{backend}"
        );
        let section = ModelsConfig::parse("[depth]\nbackend = \"remote\"\n")
            .unwrap_err()
            .to_string();
        assert!(section.contains("depth"), "{section}");
        // Inside a section read by its `backend` tag, serde alone says line 1, column 1.
        let preset = ModelsConfig::parse(
            "onnxruntime = \"x.so\"\n\n[metric_depth]\nbackend = \"onnx\"\npreset = \"moge-3\"\nmodel = \"a.onnx\"\n",
        )
        .unwrap_err().to_string();
        assert!(
            preset.contains("line 5, column 10")
                && preset.contains("metric_depth.preset")
                && preset.contains("moge-3"),
            "{preset}"
        );
        let field = ModelsConfig::parse("[metric_depth]\nbackend = \"onnx\"\npreset = \"moge-2\"\nmodel = \"a.onnx\"\nmeen = [0, 0, 0]\n").unwrap_err().to_string();
        assert!(
            field.contains("line 5, column 1") && field.contains("meen"),
            "{field}"
        );
    }
}
