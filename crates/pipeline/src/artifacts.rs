//! Precomputed model outputs from a folder (the layout `la3d synth` writes):
//!
//! ```text
//! <root>/<image stem>/cam_params.json      {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "W": w, "H": h}
//! <root>/<image stem>/depth_map.npy        optional aligned metric z-depth (H x W)
//! <root>/<image stem>/relative_depth.npy   optional scale-invariant depth
//! <root>/<image stem>/metric_depth.npy     optional metric depth
//! <root>/<image stem>/objects/<ann id>.glb or .obj, .elevation.json, .matches.npy (N x 5)
//! ```
//!
//! Depth values that are <= 0, non-finite or the reference's 10000.0 are invalid. Every
//! error names the file.

use std::path::{Path, PathBuf};

use la3d_formats::npy::read_npy;
use la3d_geometry::camera::REFERENCE_INVALID_DEPTH;
use la3d_geometry::mesh::{mesh_from_gltf, mesh_from_obj, TriangleMesh};
use la3d_geometry::{DepthMap, PinholeCamera};

/// What went wrong with an object's artifact: it is not there, it is there but wrong, or it
/// could not be read (shared storage away: worth trying again).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ArtifactError {
    #[error("{0}")]
    Missing(String),
    #[error("{0}")]
    Corrupt(String),
    #[error("{0}")]
    Io(String),
}

/// The object-store URL a path holds (`s3://...`: datasets in a bucket), if it is one.
pub fn object_url(path: &Path) -> Option<&str> {
    path.to_str().filter(|p| la3d_data::is_url(p))
}

fn data_error(e: la3d_data::DataError) -> ArtifactError {
    match e {
        la3d_data::DataError::NotFound(_) => ArtifactError::Missing(e.to_string()),
        // A store away, a bucket gone or credentials refused: the storage's trouble, not
        // the object's answer. The job fails (and is retried); once the store is back,
        // retrying its dead jobs labels what it could not.
        la3d_data::DataError::Unavailable { .. } | la3d_data::DataError::Refused { .. } => {
            ArtifactError::Io(e.to_string())
        }
    }
}

/// An optional artifact: `None` when nothing is at `path`. Anything there that is not a
/// regular file (a FIFO, a folder, a dangling link) is an error, not an absence. An object
/// is fetched once, its 404 (confirmed by a listing) being the absence: a separate "is it
/// there?" question could fail where the fetch would not, and cost a request more.
fn read_optional(path: &Path) -> Result<Option<Vec<u8>>, ArtifactError> {
    if object_url(path).is_none() && std::fs::symlink_metadata(path).is_err() {
        return Ok(None);
    }
    match read_file(path) {
        Ok(bytes) => Ok(Some(bytes)),
        Err(ArtifactError::Missing(_)) if object_url(path).is_some() => Ok(None),
        Err(e) => Err(e),
    }
}

/// Fetches the object-store files among `paths` into the process's cache at once, ahead of
/// their reads (local paths and a process without a cache: nothing). Reads that follow
/// are served from the cache, or meet and name whatever went wrong.
pub fn prefetch(paths: &[PathBuf]) {
    let urls: Vec<&str> = paths.iter().filter_map(|p| object_url(p)).collect();
    if urls.is_empty() {
        return;
    }
    if let Ok(plane) = la3d_data::global() {
        plane.prefetch(&urls);
    }
}

/// The files an object's artifacts stage reads first, for [`prefetch`]: its GLB mesh (the
/// usual export) and its matches (the elevation is read only without them).
pub fn object_files(dir: &Path, annotation_id: u64) -> Vec<PathBuf> {
    let objects = dir.join("objects");
    ["glb", "matches.npy"]
        .iter()
        .map(|ext| objects.join(format!("{annotation_id}.{ext}")))
        .collect()
}

/// Writes a whole file or object (the scene cache); a store that is away is
/// [`ArtifactError::Io`].
pub fn write(path: &Path, bytes: Vec<u8>) -> Result<(), ArtifactError> {
    if let Some(url) = object_url(path) {
        return la3d_data::global()
            .and_then(|d| d.write(url, bytes))
            .map_err(data_error);
    }
    path.parent()
        .map_or(Ok(()), std::fs::create_dir_all)
        .and_then(|()| std::fs::write(path, bytes))
        .map_err(|e| ArtifactError::Io(format!("{}: {e}", path.display())))
}

/// Reads a regular file whole (or an object-store URL's object), telling a missing file and
/// one that cannot be read now from a wrong one. Anything but a regular file (a FIFO, a
/// device, a folder) is refused before it is opened: opening a FIFO blocks until a writer
/// comes, which is never.
pub fn read_file(path: &Path) -> Result<Vec<u8>, ArtifactError> {
    if let Some(url) = object_url(path) {
        return la3d_data::global()
            .and_then(|d| d.read(url))
            .map_err(data_error);
    }
    let io = |e: std::io::Error| {
        let message = format!("{}: {e}", path.display());
        if e.kind() == std::io::ErrorKind::NotFound {
            ArtifactError::Missing(message)
        } else {
            ArtifactError::Io(message)
        }
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        return Err(ArtifactError::Corrupt(format!(
            "{}: not a regular file",
            path.display()
        )));
    }
    std::fs::read(path).map_err(io)
}

/// A file name from input that does not name a file under its folder.
#[derive(Debug, thiserror::Error)]
pub enum PathError {
    #[error("{given:?}: only a file name under {folder} is allowed")]
    NotUnder { given: String, folder: String },
    #[error("{path}: {source}")]
    Unresolved {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: resolves to {real}, outside {root}")]
    Outside {
        path: String,
        real: String,
        root: String,
    },
}

/// `relative` (a file name from input: a COCO `file_name`, a glTF buffer or image `uri`,
/// an OBJ's `mtllib`) resolved under `folder`, refusing anything that would leave it:
/// absolute paths, `..`, URI schemes, and symbolic links pointing outside.
pub fn file_under(folder: &Path, relative: &str) -> Result<PathBuf, PathError> {
    use std::path::Component;
    let given = Path::new(relative);
    let inside = !relative.is_empty()
        && !relative.contains("://")
        && given
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if !inside {
        return Err(PathError::NotUnder {
            given: relative.to_string(),
            folder: folder.display().to_string(),
        });
    }
    if object_url(folder).is_some() {
        // A bucket has no links to follow: the checked components are the whole story.
        let mut joined = folder.to_string_lossy().trim_end_matches('/').to_string();
        for c in given.components() {
            if let Component::Normal(part) = c {
                joined.push('/');
                joined.push_str(&part.to_string_lossy());
            }
        }
        return Ok(PathBuf::from(joined));
    }
    let joined = folder.join(given);
    let unresolved = |path: &Path| {
        let path = path.display().to_string();
        move |source| PathError::Unresolved { path, source }
    };
    let real = joined.canonicalize().map_err(unresolved(&joined))?;
    let root = folder.canonicalize().map_err(unresolved(folder))?;
    if !real.starts_with(&root) {
        return Err(PathError::Outside {
            path: joined.display().to_string(),
            real: real.display().to_string(),
            root: root.display().to_string(),
        });
    }
    Ok(real)
}

pub fn image_dir(root: &Path, stem: &str) -> PathBuf {
    root.join(stem)
}

/// `cam_params.json` of an image's folder: missing, unreadable now (the storage's trouble)
/// or wrong.
pub fn read_camera(dir: &Path) -> Result<PinholeCamera, ArtifactError> {
    let path = dir.join("cam_params.json");
    parse_camera(&path.display().to_string(), &read_file(&path)?)
}

/// `cam_params.json`'s text: `{"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "W": w, "H": h}`;
/// errors start with `file`.
pub fn parse_camera(file: &str, bytes: &[u8]) -> Result<PinholeCamera, ArtifactError> {
    let corrupt = ArtifactError::Corrupt;
    let v: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| corrupt(format!("{file}: {e}")))?;
    let k: [[f64; 3]; 3] = serde_json::from_value(v["K"].clone())
        .map_err(|e| corrupt(format!("{file}: field `K`: {e}")))?;
    let side = |field: &str| {
        let value = v[field]
            .as_u64()
            .ok_or_else(|| corrupt(format!("{file}: field `{field}` missing or not a size")))?;
        u32::try_from(value)
            .map_err(|_| corrupt(format!("{file}: field `{field}`: {value} is too large")))
    };
    PinholeCamera::from_k(k, side("W")?, side("H")?).map_err(|e| corrupt(format!("{file}: {e}")))
}

/// A depth map file, or `None` when it does not exist.
pub fn read_depth(path: &Path, width: u32, height: u32) -> Result<Option<DepthMap>, ArtifactError> {
    let Some(bytes) = read_optional(path)? else {
        return Ok(None);
    };
    let corrupt = |m: String| ArtifactError::Corrupt(format!("{}: {m}", path.display()));
    let a = read_npy(&bytes).map_err(|e| corrupt(e.to_string()))?;
    if a.shape != [height as usize, width as usize] {
        return Err(corrupt(format!(
            "shape {:?}, expected [{height}, {width}]",
            a.shape
        )));
    }
    let values: Vec<f32> = a.data.iter().map(|v| *v as f32).collect();
    DepthMap::with_invalid_marker(width, height, values, REFERENCE_INVALID_DEPTH)
        .map(Some)
        .map_err(|e| corrupt(e.to_string()))
}

/// The object's mesh: `<id>.glb`, else `<id>.gltf`, else `<id>.obj`.
pub fn read_mesh(dir: &Path, annotation_id: u64) -> Result<TriangleMesh, ArtifactError> {
    let objects = dir.join("objects");
    for ext in ["glb", "gltf", "obj"] {
        let path = objects.join(format!("{annotation_id}.{ext}"));
        // Present at all (a FIFO too, which is refused as not a regular file).
        let Some(bytes) = read_optional(&path)? else {
            continue;
        };
        // A mesh's external files live beside it; nothing it names is read from elsewhere.
        let resolver = |uri: &str| -> Result<Vec<u8>, la3d_geometry::mesh::ResolveError> {
            Ok(read_file(&file_under(&objects, uri)?)?)
        };
        let mesh = if ext == "obj" {
            mesh_from_obj(&bytes, &resolver)
        } else {
            mesh_from_gltf(&bytes, &resolver)
        };
        return mesh.map_err(|e| ArtifactError::Corrupt(format!("{}: {e}", path.display())));
    }
    Err(ArtifactError::Missing(format!(
        "{}: no {annotation_id}.glb, .gltf or .obj",
        objects.display()
    )))
}

/// `N x 5` matches, or `None` when the file does not exist.
pub fn read_matches(
    dir: &Path,
    annotation_id: u64,
) -> Result<Option<Vec<[f64; 5]>>, ArtifactError> {
    let path = dir
        .join("objects")
        .join(format!("{annotation_id}.matches.npy"));
    let Some(bytes) = read_optional(&path)? else {
        return Ok(None);
    };
    let corrupt = |m: String| ArtifactError::Corrupt(format!("{}: {m}", path.display()));
    let a = read_npy(&bytes).map_err(|e| corrupt(e.to_string()))?;
    if a.shape.len() != 2 || a.shape[1] != 5 {
        return Err(corrupt(format!("shape {:?}, expected [N, 5]", a.shape)));
    }
    if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
        return Err(corrupt(format!(
            "row {}, column {}: {} is not a number",
            i / 5,
            i % 5,
            a.data[i]
        )));
    }
    Ok(Some(
        a.data
            .chunks_exact(5)
            .map(|r| [r[0], r[1], r[2], r[3], r[4]])
            .collect(),
    ))
}

/// `objects/<id>.elevation.json` (`{"elevation_deg": x}`), or `None` when absent.
pub fn read_elevation(dir: &Path, annotation_id: u64) -> Result<Option<f64>, ArtifactError> {
    let path = dir
        .join("objects")
        .join(format!("{annotation_id}.elevation.json"));
    let Some(bytes) = read_optional(&path)? else {
        return Ok(None);
    };
    parse_elevation(&path.display().to_string(), &bytes).map(Some)
}

/// An elevation file's text: `{"elevation_deg": x}`, x finite and within [-90, 90] degrees.
pub fn parse_elevation(file: &str, bytes: &[u8]) -> Result<f64, ArtifactError> {
    let corrupt = ArtifactError::Corrupt;
    let v: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| corrupt(format!("{file}: {e}")))?;
    let e = v["elevation_deg"]
        .as_f64()
        .filter(|e| e.is_finite())
        .ok_or_else(|| {
            corrupt(format!(
                "{file}: field `elevation_deg` missing or not a number"
            ))
        })?;
    if !(-90.0..=90.0).contains(&e) {
        return Err(corrupt(format!(
            "{file}: field `elevation_deg`: {e} is not an elevation (degrees in [-90, 90])"
        )));
    }
    Ok(e)
}
