//! The scene job: intrinsics and metric depth for one image, and their rebuilding for the
//! image's object jobs.

use super::contract::*;
use super::errors::*;

use la3d_api::ErrorDetail;
use la3d_formats::coco;
use la3d_formats::npy::write_npy_f32;
use la3d_geometry::PinholeCamera;
use la3d_models::ModelError;

use crate::artifacts::{read_camera, read_depth};
use crate::{scene_stage, PipelineConfig, SceneGeometry};

/// The scene stage: intrinsics, relative and metric depth from the models or artifacts
/// the run names, aligned. Depth computed by models is stored in the scene cache for the
/// object jobs. Errors name the file or model at fault.
pub fn run_scene(
    sources: &Sources,
    image: &coco::Image,
    config: &PipelineConfig,
) -> Result<(SceneGeometry, SceneSummary), ErrorDetail> {
    let models = &sources.models;
    if models.relative_geometry.is_none() && models.metric_depth.is_none() {
        return scene_from_artifacts(sources, image, config);
    }
    let pixels = sources.load_image(image)?;
    let relative = match &models.relative_geometry {
        Some(m) => Some(m.relative_geometry(&pixels).map_err(|e| model_error(&e))?),
        None => None,
    };
    let (w, h) = (image.width, image.height);
    let camera = match (
        known_camera(image)?,
        relative.as_ref().and_then(|r| r.k_normalised),
    ) {
        (Some(camera), _) => camera,
        (None, Some(k)) => PinholeCamera::from_normalized(k, w, h).map_err(|e| {
            model_error(&ModelError::BadResponse {
                model: "relative geometry".into(),
                message: format!("intrinsics: {e}"),
            })
        })?,
        (None, None) => {
            read_camera(&sources.artifact_dir(image, "the camera")?).map_err(scene_file_error)?
        }
    };
    let (relative_depth, relative_kind) = match relative {
        Some(r) => (r.depth, r.kind),
        None => (
            sources.required_depth(image, "relative_depth.npy", w, h)?,
            la3d_models::RelativeKind::Depth,
        ),
    };
    let metric_depth = match &models.metric_depth {
        Some(m) => {
            m.metric_depth(&pixels, Some(camera.fx))
                .map_err(|e| model_error(&e))?
                .depth
        }
        None => sources.required_depth(image, "metric_depth.npy", w, h)?,
    };
    let scene = scene_stage(
        camera,
        None,
        Some(&relative_depth),
        Some(&metric_depth),
        relative_kind,
        config,
    )
    .map_err(|m| {
        model_error(&ModelError::BadResponse {
            model: "depth".into(),
            message: format!("image {}: {m}", image.id),
        })
    })?;
    let path = sources.scene_cache_dir(image)?.join(SCENE_DEPTH_FILE);
    crate::artifacts::write(
        &path,
        write_npy_f32(&[h as usize, w as usize], &scene.depth.values_m),
    )
    .map_err(scene_file_error)?;
    let summary = summary_of(&scene, DepthSource::SceneCache);
    Ok((scene, summary))
}

/// The camera the dataset gives for the image (Omni3D-style inputs carry K): it wins
/// over the relative-geometry model's and the artifacts folder's estimates.
pub(super) fn known_camera(image: &coco::Image) -> Result<Option<PinholeCamera>, ErrorDetail> {
    image
        .k
        .map(|k| {
            PinholeCamera::from_k(k, image.width, image.height)
                .map_err(|e| image_error(format!("image {}: field `K`: {e}", image.id)))
        })
        .transpose()
}

pub(super) fn summary_of(scene: &SceneGeometry, source: DepthSource) -> SceneSummary {
    SceneSummary {
        k: scene.camera.k_rows(),
        width: scene.camera.width,
        height: scene.camera.height,
        depth_source: source,
        alignment_scale: scene.alignment_scale,
        alignment_shift: scene.alignment_shift,
        ground: scene
            .ground
            .map(|g| [g.normal.x, g.normal.y, g.normal.z, g.offset_m]),
    }
}

pub(super) fn scene_from_artifacts(
    sources: &Sources,
    image: &coco::Image,
    config: &PipelineConfig,
) -> Result<(SceneGeometry, SceneSummary), ErrorDetail> {
    let dir = sources.artifact_dir(image, "the scene")?;
    crate::artifacts::prefetch(&scene_inputs(sources, image, None));
    let camera = match known_camera(image)? {
        Some(camera) => camera,
        None => read_camera(&dir).map_err(scene_file_error)?,
    };
    let (w, h) = (camera.width, camera.height);
    if (w, h) != (image.width, image.height) {
        return Err(artifact_error(format!(
            "{}: fields `W`, `H`: {w}x{h}, but image {} of the COCO file is {}x{}",
            dir.join("cam_params.json").display(),
            image.id,
            image.width,
            image.height
        )));
    }
    let read = |file: &str| read_depth(&dir.join(file), w, h).map_err(scene_file_error);
    let aligned = read("depth_map.npy")?;
    let source = if aligned.is_some() {
        DepthSource::DepthMap
    } else {
        DepthSource::RelativeDepth
    };
    let (relative, metric) = match aligned {
        Some(_) => (None, None),
        None => {
            crate::artifacts::prefetch(&[
                dir.join("relative_depth.npy"),
                dir.join("metric_depth.npy"),
            ]);
            (read("relative_depth.npy")?, read("metric_depth.npy")?)
        }
    };
    let scene = scene_stage(
        camera,
        aligned,
        relative.as_ref(),
        metric.as_ref(),
        la3d_models::RelativeKind::Depth,
        config,
    )
    .map_err(|m| artifact_error(format!("{}: {m}", dir.display())))?;
    let summary = summary_of(&scene, source);
    Ok((scene, summary))
}

/// The files the scene stage reads first: the image when a model reads its pixels, else
/// the artifacts' camera and aligned depth, and the relative and metric depth it falls
/// back on where the dataset's scenes so far had no aligned depth (`seen`: the depth
/// source of an earlier scene of the dataset). Pure; for fetching them at once, ahead of
/// the stage ([`crate::artifacts::prefetch`]).
pub fn scene_inputs(
    sources: &Sources,
    image: &coco::Image,
    seen: Option<DepthSource>,
) -> Vec<std::path::PathBuf> {
    let models = &sources.models;
    if models.relative_geometry.is_some() || models.metric_depth.is_some() {
        return sources.image_path(image).into_iter().collect();
    }
    let Ok(dir) = sources.artifact_dir(image, "the scene") else {
        return Vec::new();
    };
    let mut files = vec!["cam_params.json", "depth_map.npy"];
    if seen == Some(DepthSource::RelativeDepth) {
        files.extend(["relative_depth.npy", "metric_depth.npy"]);
    }
    files.into_iter().map(|f| dir.join(f)).collect()
}

/// The depth file [`load_scene`] reads for a scene of this summary.
pub(super) fn scene_depth_path(
    sources: &Sources,
    image: &coco::Image,
    summary: &SceneSummary,
) -> Result<std::path::PathBuf, ErrorDetail> {
    Ok(match summary.depth_source {
        DepthSource::DepthMap => sources.artifact_dir(image, "depth")?.join("depth_map.npy"),
        DepthSource::RelativeDepth => sources
            .artifact_dir(image, "depth")?
            .join("relative_depth.npy"),
        DepthSource::SceneCache => sources.scene_cache_dir(image)?.join(SCENE_DEPTH_FILE),
    })
}

/// Rebuilds the scene stage's output from its summary, without fitting again.
pub fn load_scene(
    sources: &Sources,
    image: &coco::Image,
    summary: &SceneSummary,
) -> Result<SceneGeometry, ErrorDetail> {
    let camera = PinholeCamera::from_k(summary.k, summary.width, summary.height)
        .map_err(|e| artifact_error(format!("scene summary of image {}: {e}", image.id)))?;
    let path = scene_depth_path(sources, image, summary)?;
    let read = read_depth(&path, summary.width, summary.height)
        .map_err(scene_file_error)?
        .ok_or_else(|| match summary.depth_source {
            // The scene stage's own output is gone (a cleaned or lost cache): the scene
            // job can make it again, and the queue sends it back for that.
            DepthSource::SceneCache => ErrorDetail::transient(
                SCENE_OUTPUT_MISSING,
                format!(
                    "{}: the scene stage's output is missing; its scene runs again",
                    path.display()
                ),
            ),
            _ => artifact_error(format!(
                "{}: missing (the scene stage read it)",
                path.display()
            )),
        })?;
    let depth = if summary.depth_source == DepthSource::RelativeDepth {
        crate::scaled_depth(&read, summary.alignment_scale)
    } else {
        read
    };
    Ok(SceneGeometry {
        camera,
        depth,
        alignment_scale: summary.alignment_scale,
        alignment_shift: summary.alignment_shift,
        ground: summary
            .ground
            .map(|[x, y, z, offset_m]| la3d_geometry::plane::Plane {
                normal: la3d_geometry::Vector3::new(x, y, z),
                offset_m,
            }),
    })
}

/// The image's scene as coloured points for a person to look at (the review page): the
/// aligned depth the object jobs read, unprojected at every `stride`-th pixel of every
/// `stride`-th row, `stride` the smallest that keeps at most `max_points` pixels. With
/// `colours` false the image is not read (the points come grey): a fit needs none.
pub fn scene_points(
    sources: &Sources,
    image: &coco::Image,
    summary: &SceneSummary,
    max_points: usize,
    colours: bool,
) -> Result<la3d_api::PointCloud, ErrorDetail> {
    let scene = load_scene(sources, image, summary)?;
    let pixels = colours.then(|| sources.load_image(image)).transpose()?;
    Ok(points_of(&scene, pixels.as_ref(), max_points))
}

/// [`scene_points`] on a scene already loaded: pure.
pub fn points_of(
    scene: &SceneGeometry,
    pixels: Option<&la3d_models::RgbImage>,
    max_points: usize,
) -> la3d_api::PointCloud {
    // The depth map's own size bounds the reads (it is the camera's when loaded).
    let (w, h) = (scene.depth.width, scene.depth.height);
    let total = u64::from(w) * u64::from(h);
    let budget = max_points.max(1) as u64;
    let mut stride: u32 = 1;
    while (u64::from(w.div_ceil(stride)) * u64::from(h.div_ceil(stride))) > budget
        && u64::from(stride) * u64::from(stride) < total
    {
        stride += 1;
    }
    let mut positions = Vec::new();
    let mut colours = Vec::new();
    for row in (0..h).step_by(stride as usize) {
        for col in (0..w).step_by(stride as usize) {
            let Some(z) = scene.depth.get(col, row) else {
                continue;
            };
            let p = scene.camera.unproject(
                &la3d_geometry::Point2::new(f64::from(col), f64::from(row)),
                f64::from(z),
            );
            positions.push([p.x as f32, p.y as f32, p.z as f32]);
            colours.push(
                pixels
                    .and_then(|p| p.get_pixel_checked(col, row))
                    .map_or([128, 128, 128], |c| c.0),
            );
        }
    }
    la3d_api::PointCloud {
        width: scene.camera.width,
        height: scene.camera.height,
        stride,
        k: scene.camera.k_rows(),
        positions,
        colours,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::{Path, PathBuf};

    fn names(paths: &[PathBuf]) -> Vec<String> {
        paths
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect()
    }

    #[test]
    fn a_scene_fetches_ahead_what_the_datasets_scenes_so_far_read() {
        let sources = Sources::artifacts(Path::new("s3://bucket/artifacts"));
        let image = coco::Image {
            id: 7,
            file_name: "a/000007.jpg".into(),
            width: 64,
            height: 48,
            k: None,
        };
        let first = scene_inputs(&sources, &image, None);
        assert_eq!(names(&first), ["cam_params.json", "depth_map.npy"]);
        assert!(first[0].starts_with("s3://bucket/artifacts/000007"));
        assert_eq!(
            names(&scene_inputs(
                &sources,
                &image,
                Some(DepthSource::RelativeDepth)
            )),
            [
                "cam_params.json",
                "depth_map.npy",
                "relative_depth.npy",
                "metric_depth.npy"
            ]
        );
        let summary = SceneSummary {
            k: [[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]],
            width: 64,
            height: 48,
            depth_source: DepthSource::RelativeDepth,
            alignment_scale: 1.0,
            alignment_shift: 0.0,
            ground: None,
        };
        assert_eq!(
            names(&super::super::object_inputs(&sources, &image, 3, &summary)),
            ["relative_depth.npy", "3.glb", "3.matches.npy"]
        );
    }
}
