//! `la3d label --photos DIR --categories ...`: photos with no annotations become a COCO
//! file. Each photo's objects of the named categories come from the models file's
//! `[detection]` model and their masks from its `[segmentation]` model; the method then
//! labels that file like any COCO dataset (intrinsics estimated, as for any COCO photo).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use la3d_formats::boxes::{coco_with_masks, BoxAnnotation, BoxDataset, BoxImage};
use la3d_formats::categories::{by_name, Category};

/// The categories `--categories` names (comma-separated), each one of COCO3D's, in order,
/// without repeats.
pub fn categories(list: &str) -> Result<Vec<&'static Category>> {
    let mut out: Vec<&'static Category> = Vec::new();
    for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        let Some(category) = by_name(name) else {
            bail!(
                "--categories: {name:?} is not a COCO3D category (COCO's names, for example \
                 chair, person, potted plant, tv)"
            );
        };
        if !out.iter().any(|c| c.name == category.name) {
            out.push(category);
        }
    }
    if out.is_empty() {
        bail!("--categories: no category named");
    }
    Ok(out)
}

/// The photos of `dir` (.jpg, .jpeg, .png, any case), by name.
fn photo_names(dir: &Path) -> Result<Vec<String>> {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let entry = entry.with_context(|| format!("reading {}", dir.display()))?;
        let is_photo = Path::new(&entry.file_name())
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| ["jpg", "jpeg", "png"].contains(&e.to_ascii_lowercase().as_str()));
        if !is_photo || !entry.path().is_file() {
            continue;
        }
        match entry.file_name().into_string() {
            Ok(name) => names.push(name),
            Err(name) => bail!(
                "{}: {:?} is not UTF-8 (a COCO file cannot name it)",
                dir.display(),
                name
            ),
        }
    }
    names.sort();
    if names.is_empty() {
        bail!("--photos {}: no .jpg, .jpeg or .png file", dir.display());
    }
    Ok(names)
}

/// Detects, segments and writes the COCO file `out` for the photos of `dir`.
pub fn detect_and_segment(
    dir: &Path,
    wanted: &[&'static Category],
    config: &la3d_models::ModelsConfig,
    out: &Path,
    quiet: bool,
) -> Result<()> {
    let models = la3d_worker::execute::models_for(config)?;
    let Some(detection) = &models.detection else {
        bail!("--photos needs a [detection] model in the models file (--models)");
    };
    let Some(segmentation) = &models.segmentation else {
        bail!("--photos needs a [segmentation] model in the models file (--models)");
    };
    let names: Vec<String> = wanted.iter().map(|c| c.name.to_string()).collect();
    let mut dataset = BoxDataset {
        images: Vec::new(),
        categories: wanted
            .iter()
            .map(|c| la3d_formats::coco::Category {
                id: u64::from(c.coco_id),
                name: c.name.to_string(),
                supercategory: c.supercategory.to_string(),
            })
            .collect(),
        annotations: Vec::new(),
        left_out_categories: Default::default(),
    };
    let mut masks = HashMap::new();
    for (image_id, file) in (1u64..).zip(photo_names(dir)?) {
        let path = dir.join(&file);
        let pixels = image::open(&path)
            .with_context(|| path.display().to_string())?
            .to_rgb8();
        let found = detection
            .detect(&pixels, &names)
            .with_context(|| format!("detecting in {}", path.display()))?;
        dataset.images.push(BoxImage {
            id: image_id,
            file_path: file,
            width: pixels.width(),
            height: pixels.height(),
            k: None,
        });
        if found.is_empty() {
            continue;
        }
        let boxes: Vec<[f64; 4]> = found.iter().map(|d| d.xyxy).collect();
        let segmented = segmentation
            .segment_boxes(&pixels, &boxes)
            .with_context(|| format!("segmenting {}", path.display()))?;
        for (detected, mask) in found.iter().zip(segmented) {
            let id = u64::try_from(dataset.annotations.len())?.saturating_add(1);
            let mask = la3d_formats::mask::Mask::new(mask.height, mask.width, mask.inside)
                .map_err(|e| {
                    anyhow!(
                        "{}: object {id}: the segmentation's mask: {e}",
                        path.display()
                    )
                })?;
            let category = wanted.get(detected.category).ok_or_else(|| {
                anyhow!("{}: a detection of no category asked for", path.display())
            })?;
            dataset.annotations.push(BoxAnnotation {
                id,
                image_id,
                category_id: u64::from(category.coco_id),
                bbox2d_tight: Some(detected.xyxy),
                bbox: None,
                record: None,
            });
            masks.insert(id, mask);
        }
    }
    let (coco, _) = coco_with_masks(&dataset, &masks);
    std::fs::write(out, serde_json::to_vec(&coco)?)
        .with_context(|| format!("writing {}", out.display()))?;
    if !quiet {
        eprintln!(
            "{} objects of {} found in {} photos, segmented into {}",
            dataset.annotations.len(),
            names.join(", "),
            dataset.images.len(),
            out.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::categories;

    #[test]
    fn category_names_are_coco3ds_in_order_without_repeats() {
        let found = categories(" chair,person ,, chair,potted plant").unwrap();
        let names: Vec<&str> = found.iter().map(|c| c.name).collect();
        assert_eq!(names, ["chair", "person", "potted plant"]);
        let err = categories("chair,sofa-bed").unwrap_err().to_string();
        assert!(err.contains("\"sofa-bed\""), "{err}");
        assert!(categories(" , ").is_err());
    }
}
