//! Omni3D-style inputs: images with their intrinsics and 2D boxes, no masks (SUN RGB-D,
//! nuScenes, Objectron and the other Omni3D sources). la3d labels them by asking a
//! box-prompted segmentation model for each box's mask and writing a COCO file with those
//! masks and the images' K, which the rest of the pipeline reads as any COCO input.
//!
//! ```json
//! {"images": [{"id": 7, "file_path": "a.jpg", "width": 640, "height": 480,
//!              "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]]}],
//!  "categories": [{"id": 3, "name": "chair"}],
//!  "annotations": [{"id": 1, "image_id": 7, "category_id": 3,
//!                   "bbox2D_tight": [10, 20, 110, 220]}]}
//! ```
//!
//! `file_name` is accepted for `file_path`, and a COCO `bbox` (`[x, y, w, h]`) for
//! `bbox2D_tight` (`[x0, y0, x1, y1]`).
//!
//! The list form, the COCO3D val 2D detections LabelAny3D's evaluation ships
//! (`coco3d_val_oracle2d.json`), is read too: one record per image with its boxes inside,
//! no file names and no categories:
//!
//! ```json
//! [{"image_id": 1000000, "width": 480, "height": 640, "K": [[447, 0, 240], [0, 447, 320], [0, 0, 1]],
//!   "instances": [{"category_id": 32, "bbox": [154.1, 390.4, 100.6, 226.6], "score": 0.99}]}]
//! ```
//!
//! Its category ids are Omni3D's: those of COCO3D's 80 categories are named from la3d's
//! table and the others (OVMono3D's further classes) left out and counted. Each image's
//! file comes from the caller (`file_of`, e.g. `<image_id>.jpg` in the images folder) when
//! the record names none; annotation ids are given in file order from 1.

use std::collections::{BTreeMap, HashMap, HashSet};

use serde::Deserialize;
use serde_json::{json, Value};

use crate::coco::Category;
use crate::located::{parse_located, FileError, RecordError};
use crate::mask::Mask;

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct BoxImage {
    pub id: u64,
    #[serde(alias = "file_name")]
    pub file_path: String,
    pub width: u32,
    pub height: u32,
    /// Required in a box file; absent for photos whose boxes came from a detector (their
    /// intrinsics are then estimated, as for any COCO image).
    #[serde(default, rename = "K")]
    pub k: Option<[[f64; 3]; 3]>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct BoxAnnotation {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    #[serde(default, rename = "bbox2D_tight")]
    pub bbox2d_tight: Option<[f64; 4]>,
    /// COCO's `[x, y, w, h]`, when `bbox2D_tight` is absent.
    #[serde(default)]
    pub bbox: Option<[f64; 4]>,
    /// Where the list form had it (`[3].instances[1]`), for messages.
    #[serde(skip)]
    pub record: Option<String>,
}

impl BoxAnnotation {
    /// `[x0, y0, x1, y1]`, pixels.
    pub fn xyxy(&self) -> Option<[f64; 4]> {
        self.bbox2d_tight
            .or_else(|| self.bbox.map(|[x, y, w, h]| [x, y, x + w, y + h]))
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct BoxDataset {
    pub images: Vec<BoxImage>,
    pub categories: Vec<Category>,
    pub annotations: Vec<BoxAnnotation>,
    /// The list form's boxes of categories outside COCO3D's: how many per category id.
    #[serde(skip)]
    pub left_out_categories: BTreeMap<u64, usize>,
}

/// One image of the list form.
#[derive(Debug, Deserialize)]
struct ListImage {
    image_id: u64,
    #[serde(rename = "K")]
    k: [[f64; 3]; 3],
    width: u32,
    height: u32,
    #[serde(default, alias = "file_name")]
    file_path: Option<String>,
    instances: Vec<ListInstance>,
}

#[derive(Debug, Deserialize)]
struct ListInstance {
    category_id: u64,
    bbox: [f64; 4],
}

/// Why the caller found no file for an image (its own error, whatever its type).
pub type NoImageFile = Box<dyn std::error::Error + Send + Sync>;

/// Reads either form: the Omni3D-style object, or the list form with `file_of` naming an
/// image's file where its record does not (an error message when it cannot).
pub fn parse_box_file(
    file: &str,
    bytes: &[u8],
    file_of: &dyn Fn(u64) -> Result<String, NoImageFile>,
) -> Result<BoxDataset, FileError> {
    let first = bytes.iter().find(|b| !b.is_ascii_whitespace());
    if first != Some(&b'[') {
        return parse_box_dataset(file, bytes);
    }
    let list: Vec<ListImage> = parse_located(file, bytes, crate::located::describe_member)?;
    let mut dataset = BoxDataset {
        images: Vec::with_capacity(list.len()),
        categories: Vec::new(),
        annotations: Vec::new(),
        left_out_categories: BTreeMap::new(),
    };
    let mut used = BTreeMap::new();
    for (i, entry) in list.into_iter().enumerate() {
        let file_path = match entry.file_path {
            Some(f) => f,
            None => file_of(entry.image_id).map_err(|e| {
                FileError::Record(RecordError {
                    file: file.to_string(),
                    record: format!("[{i}] (image {})", entry.image_id),
                    field: "file_path".into(),
                    message: e.to_string(),
                })
            })?,
        };
        for (j, instance) in entry.instances.into_iter().enumerate() {
            let known = crate::categories::CATEGORIES
                .iter()
                .find(|c| u64::from(c.omni3d_id) == instance.category_id);
            let Some(category) = known else {
                *dataset
                    .left_out_categories
                    .entry(instance.category_id)
                    .or_insert(0) += 1;
                continue;
            };
            used.insert(instance.category_id, category);
            let id = dataset.annotations.len() as u64 + 1;
            dataset.annotations.push(BoxAnnotation {
                id,
                image_id: entry.image_id,
                category_id: instance.category_id,
                bbox2d_tight: None,
                bbox: Some(instance.bbox),
                record: Some(format!("[{i}].instances[{j}]")),
            });
        }
        dataset.images.push(BoxImage {
            id: entry.image_id,
            file_path,
            width: entry.width,
            height: entry.height,
            k: Some(entry.k),
        });
    }
    dataset.categories = used
        .into_iter()
        .map(|(id, c)| Category {
            id,
            name: c.name.to_string(),
            supercategory: c.supercategory.to_string(),
        })
        .collect();
    check_box_dataset(file, dataset)
}

/// Parses and checks an Omni3D-style box file; errors name the file, the record and the
/// field.
pub fn parse_box_dataset(file: &str, bytes: &[u8]) -> Result<BoxDataset, FileError> {
    let dataset: BoxDataset = parse_located(file, bytes, crate::located::describe_member)?;
    check_box_dataset(file, dataset)
}

fn check_box_dataset(file: &str, dataset: BoxDataset) -> Result<BoxDataset, FileError> {
    let err = |record: String, field: &str, message: String| {
        FileError::Record(RecordError {
            file: file.to_string(),
            record,
            field: field.to_string(),
            message,
        })
    };
    let mut images = HashMap::new();
    for im in &dataset.images {
        crate::coco::check_id(file, &format!("image {}", im.id), "id", im.id)?;
        let valid_k =
            im.k.is_some_and(|k| k.iter().flatten().all(|v| v.is_finite()) && k[0][0] > 0.0);
        if im.width == 0 || im.height == 0 || !valid_k {
            return Err(err(
                format!("image {}", im.id),
                if valid_k { "width" } else { "K" },
                "an empty size, or a K missing or without a positive focal length".into(),
            ));
        }
        if images.insert(im.id, im).is_some() {
            return Err(err(
                format!("image {}", im.id),
                "id",
                "duplicate image id".into(),
            ));
        }
    }
    let categories = crate::coco::category_ids(file, &dataset.categories)?;
    if dataset.annotations.is_empty() {
        return Err(err(
            "the file".into(),
            "annotations",
            "empty, so there is nothing to label".into(),
        ));
    }
    let mut seen = HashSet::new();
    for a in &dataset.annotations {
        let record = || {
            a.record
                .clone()
                .unwrap_or_else(|| format!("annotation {}", a.id))
        };
        let box_field = if a.bbox2d_tight.is_some() {
            "bbox2D_tight"
        } else {
            "bbox"
        };
        let refs = crate::coco::AnnotationRefs {
            id: a.id,
            image_id: a.image_id,
            category_id: a.category_id,
        };
        refs.check(file, &mut seen, |i| images.contains_key(&i), &categories)?;
        let Some(im) = images.get(&a.image_id) else {
            continue;
        };
        let Some([x0, y0, x1, y1]) = a.xyxy() else {
            return Err(err(
                record(),
                "bbox2D_tight",
                "missing (and no `bbox`)".into(),
            ));
        };
        let inside = x0.is_finite()
            && y0.is_finite()
            && x1.is_finite()
            && y1.is_finite()
            && x1 > x0
            && y1 > y0
            && x1 > 0.0
            && y1 > 0.0
            && x0 < f64::from(im.width)
            && y0 < f64::from(im.height);
        if !inside {
            return Err(err(
                record(),
                box_field,
                format!(
                    "[{x0}, {y0}, {x1}, {y1}] is not a box on the {}x{} image",
                    im.width, im.height
                ),
            ));
        }
    }
    Ok(dataset)
}

/// The COCO instances file of a box dataset whose masks a segmentation model found:
/// `masks[annotation id]` as compressed RLE, the images' K kept, a box without a mask left
/// out (its id in the second value).
pub fn coco_with_masks(dataset: &BoxDataset, masks: &HashMap<u64, Mask>) -> (Value, Vec<u64>) {
    let mut missing = Vec::new();
    let annotations: Vec<Value> = dataset
        .annotations
        .iter()
        .filter_map(|a| {
            let Some(mask) = masks.get(&a.id) else {
                missing.push(a.id);
                return None;
            };
            let rle = mask.to_run_length();
            Some(json!({
                "id": a.id,
                "image_id": a.image_id,
                "category_id": a.category_id,
                "bbox": rle.bbox_xywh(),
                "area": rle.area(),
                "iscrowd": 0,
                "segmentation": {
                    "size": [rle.height, rle.width],
                    "counts": rle.to_compressed_string(),
                },
            }))
        })
        .collect();
    let images: Vec<Value> = dataset
        .images
        .iter()
        .map(|im| {
            let mut image = json!({"id": im.id, "file_name": im.file_path, "width": im.width,
                                   "height": im.height});
            if let Some(k) = im.k {
                image["K"] = json!(k);
            }
            image
        })
        .collect();
    (
        json!({"images": images, "categories": dataset.categories, "annotations": annotations}),
        missing,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mask::decode_segmentation;

    const FILE: &str = r#"{
      "images": [{"id": 7, "file_path": "a.jpg", "width": 8, "height": 6,
                  "K": [[5, 0, 4], [0, 5, 3], [0, 0, 1]]}],
      "categories": [{"id": 3, "name": "chair"}],
      "annotations": [{"id": 1, "image_id": 7, "category_id": 3, "bbox2D_tight": [1, 1, 4, 5]},
                      {"id": 2, "image_id": 7, "category_id": 3, "bbox": [2, 0, 3, 2]}]
    }"#;

    /// The masks go out as COCO RLE that la3d's own COCO reader decodes back to the same
    /// pixels, with the image's K.
    #[test]
    fn a_box_file_becomes_a_coco_file_with_the_masks_and_k() {
        let d = parse_box_dataset("boxes.json", FILE.as_bytes()).unwrap();
        assert_eq!(d.annotations[1].xyxy(), Some([2.0, 0.0, 5.0, 2.0]));
        let bits: Vec<bool> = (0..48)
            .map(|i| (i % 8) >= 1 && (i % 8) < 4 && i / 8 >= 1)
            .collect();
        let mask = Mask::new(6, 8, bits).unwrap();
        let (coco, missing) = coco_with_masks(&d, &HashMap::from([(1, mask.clone())]));
        assert_eq!(missing, vec![2]);
        let text = serde_json::to_vec(&coco).unwrap();
        let back = crate::coco::parse_instances("derived.json", &text).unwrap();
        assert_eq!(
            back.images[0].k,
            Some([[5.0, 0.0, 4.0], [0.0, 5.0, 3.0], [0.0, 0.0, 1.0]])
        );
        let seg = back.annotations[0].segmentation.as_ref().unwrap();
        let decoded = decode_segmentation(seg, 6, 8).unwrap().to_mask();
        assert_eq!(decoded, mask);
    }

    #[test]
    fn bad_boxes_are_named() {
        let bad = FILE.replace("[1, 1, 4, 5]", "[4, 1, 1, 5]");
        let e = parse_box_dataset("boxes.json", bad.as_bytes())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("annotation 1") && e.contains("bbox2D_tight"),
            "{e}"
        );
        let bad = FILE.replace(
            r#""image_id": 7, "category_id": 3, "bbox": [2, 0, 3, 2]"#,
            r#""image_id": 7, "category_id": 3"#,
        );
        let e = parse_box_dataset("boxes.json", bad.as_bytes())
            .unwrap_err()
            .to_string();
        assert!(e.contains("annotation 2") && e.contains("missing"), "{e}");
        let bad = FILE.replace("[[5, 0, 4]", "[[0, 0, 4]");
        let e = parse_box_dataset("boxes.json", bad.as_bytes())
            .unwrap_err()
            .to_string();
        assert!(e.contains("image 7") && e.contains("`K`"), "{e}");
    }

    const LIST: &str = r#"[
      {"image_id": 1000000, "width": 8, "height": 6, "K": [[5, 0, 4], [0, 5, 3], [0, 0, 1]],
       "instances": [{"category_id": 32, "bbox": [1, 1, 3, 4], "score": 0.9},
                     {"category_id": 94, "bbox": [0, 0, 2, 2], "score": 0.5},
                     {"category_id": 7, "bbox": [2, 0, 3, 2], "score": 0.4}]},
      {"image_id": 1000001, "file_name": "named.png", "width": 8, "height": 6,
       "K": [[5, 0, 4], [0, 5, 3], [0, 0, 1]], "instances": []}
    ]"#;

    /// The list form: files from the caller where the record has none, categories named by
    /// their Omni3D ids from la3d's table, the others left out and counted, ids in order.
    #[test]
    fn the_list_form_of_coco3d_detections_is_read() {
        let d = parse_box_file("oracle.json", LIST.as_bytes(), &|id| {
            Ok(format!("{id}.jpg"))
        })
        .unwrap();
        assert_eq!(d.images[0].file_path, "1000000.jpg");
        assert_eq!(d.images[1].file_path, "named.png");
        let names: Vec<(u64, &str)> = d
            .categories
            .iter()
            .map(|c| (c.id, c.name.as_str()))
            .collect();
        assert_eq!(names, vec![(7, "person"), (32, "toilet")]);
        assert_eq!(d.left_out_categories, BTreeMap::from([(94, 1)]));
        let ids: Vec<(u64, u64)> = d
            .annotations
            .iter()
            .map(|a| (a.id, a.category_id))
            .collect();
        assert_eq!(ids, vec![(1, 32), (2, 7)]);
        assert_eq!(d.annotations[0].xyxy(), Some([1.0, 1.0, 4.0, 5.0]));
        let e = parse_box_file("oracle.json", LIST.as_bytes(), &|_| {
            Err("no such file".into())
        })
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("oracle.json")
                && e.contains("[0] (image 1000000)")
                && e.contains("file_path")
                && e.contains("no such file"),
            "{e}"
        );
        let bad = LIST.replace("[2, 0, 3, 2]", "[9, 0, 3, 2]");
        let e = parse_box_file("oracle.json", bad.as_bytes(), &|id| Ok(format!("{id}.jpg")))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("[0].instances[2]") && e.contains("`bbox`"),
            "{e}"
        );
        // The object form still goes through the same entry point.
        assert_eq!(
            parse_box_file("boxes.json", FILE.as_bytes(), &|_| Err("".into())).unwrap(),
            parse_box_dataset("boxes.json", FILE.as_bytes()).unwrap()
        );
    }
}
