//! COCO `instances_*.json`: parsing with errors that name the file, the record and the
//! field, and the indexes the pipeline needs.
//!
//! Parsing is typed (serde) in one pass over the bytes. Only when that fails is the file
//! read again, with `serde_path_to_error`, to find the record and field at fault, so the
//! common case pays nothing for good error messages.

use std::collections::HashMap;

use serde::de::IgnoredAny;
use serde::{Deserialize, Deserializer, Serialize};

use crate::located::{parse_located, split_indexed};
use crate::mask::Segmentation;

pub use crate::located::{FileError, RecordError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub id: u64,
    pub file_name: String,
    pub width: u32,
    pub height: u32,
    /// Intrinsics in pixels, when the dataset knows them (Omni3D-style inputs); they win
    /// over estimated ones.
    #[serde(default, rename = "K", skip_serializing_if = "Option::is_none")]
    pub k: Option<[[f64; 3]; 3]>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Category {
    pub id: u64,
    pub name: String,
    #[serde(default)]
    pub supercategory: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Annotation {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    /// `[x, y, w, h]` in pixels.
    pub bbox: Vec<f64>,
    #[serde(default)]
    pub area: f64,
    #[serde(default, deserialize_with = "crowd_flag")]
    pub iscrowd: bool,
    #[serde(default, deserialize_with = "segmentation")]
    pub segmentation: Option<Segmentation>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Dataset {
    pub images: Vec<Image>,
    #[serde(default)]
    pub annotations: Vec<Annotation>,
    pub categories: Vec<Category>,
}

fn crowd_flag<'de, D: Deserializer<'de>>(d: D) -> Result<bool, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Flag {
        Int(i64),
        Bool(bool),
    }
    Ok(match Flag::deserialize(d)? {
        Flag::Int(v) => v != 0,
        Flag::Bool(b) => b,
    })
}

fn segmentation<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Segmentation>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Counts {
        Compressed(String),
        Runs(Vec<u32>),
    }
    #[derive(Deserialize)]
    struct Rle {
        size: [u32; 2],
        counts: Counts,
    }
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        Polygons(Vec<Vec<f64>>),
        Rle(Rle),
    }
    let raw: Option<Raw> = Option::deserialize(d)?;
    Ok(raw.map(|r| match r {
        Raw::Polygons(p) => Segmentation::Polygons(p),
        Raw::Rle(Rle {
            size: [height, width],
            counts: Counts::Compressed(counts),
        }) => Segmentation::Compressed {
            height,
            width,
            counts,
        },
        Raw::Rle(Rle {
            size: [height, width],
            counts: Counts::Runs(counts),
        }) => Segmentation::Counts {
            height,
            width,
            counts,
        },
    }))
}

/// The `id` of every image and annotation, in order, skipping everything else: the cheap
/// second pass that turns an array index from an error path into a record id.
#[derive(Deserialize)]
struct Ids {
    #[serde(default)]
    images: Vec<IdOnly>,
    #[serde(default)]
    annotations: Vec<IdOnly>,
}

#[derive(Deserialize)]
struct IdOnly {
    #[serde(default)]
    id: Option<IdValue>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum IdValue {
    Int(i64),
    Text(String),
    Other(IgnoredAny),
}

impl IdValue {
    fn text(&self) -> Option<String> {
        match self {
            IdValue::Int(v) => Some(v.to_string()),
            IdValue::Text(s) => Some(s.clone()),
            IdValue::Other(_) => None,
        }
    }
}

/// Turns a serde path like `annotations[12].bbox[2]` into (record, field), naming the
/// record by its id when the file has one.
fn locate(bytes: &[u8], path: &str) -> (String, String) {
    let Some((head, index, field)) = split_indexed(path) else {
        return ("top level".to_string(), path.to_string());
    };
    let kind = match head {
        "images" => "image",
        "annotations" => "annotation",
        "categories" => "category",
        other => other,
    };
    let position: usize = index.parse().unwrap_or(usize::MAX);
    let id = serde_json::from_slice::<Ids>(bytes).ok().and_then(|ids| {
        let list = if head == "images" {
            ids.images
        } else {
            ids.annotations
        };
        list.into_iter()
            .nth(position)
            .and_then(|r| r.id)
            .and_then(|v| v.text())
    });
    let record = match id {
        Some(id) => format!("{kind} {id} (entry {index})"),
        None => format!("{kind} entry {index}"),
    };
    (record, field.to_string())
}

/// Parses and validates a COCO instances file held in memory. `file` names it in errors.
pub fn parse_instances(file: &str, bytes: &[u8]) -> Result<Dataset, FileError> {
    let dataset: Dataset = parse_located(file, bytes, |path| locate(bytes, path))?;
    validate(file, &dataset)?;
    Ok(dataset)
}

/// The largest id la3d takes: the largest integer every JSON reader keeps exactly (2^53;
/// JavaScript's, the dashboard's), well inside the job store's signed 64 bits (an id of
/// 2^64 - 1 used to come back as -1).
pub const MAX_ID: u64 = 1 << 53;

/// The most pixels an image may have (2^28, 268 megapixels): a mask is decoded at the
/// image's size, so a record claiming more is refused before anything is allocated.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 28;

/// An id beyond [`MAX_ID`], named.
pub(crate) fn check_id(file: &str, record: &str, field: &str, id: u64) -> Result<(), RecordError> {
    if id > MAX_ID {
        return Err(RecordError {
            file: file.to_string(),
            record: record.to_string(),
            field: field.to_string(),
            message: format!("{id} is beyond 2^53, the largest id la3d keeps exactly"),
        });
    }
    Ok(())
}

/// The categories' ids, each once.
pub(crate) fn category_ids(
    file: &str,
    categories: &[Category],
) -> Result<std::collections::HashSet<u64>, RecordError> {
    let mut ids = std::collections::HashSet::with_capacity(categories.len());
    for c in categories {
        if !ids.insert(c.id) {
            return Err(RecordError {
                file: file.to_string(),
                record: format!("category {}", c.id),
                field: "id".into(),
                message: format!("duplicate category id (\"{}\")", c.name),
            });
        }
    }
    Ok(ids)
}

/// What every annotation record refers to, checked the same way in COCO and box inputs:
/// its id once, an image and a category that exist.
pub(crate) struct AnnotationRefs {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
}

impl AnnotationRefs {
    pub(crate) fn check(
        &self,
        file: &str,
        seen: &mut std::collections::HashSet<u64>,
        image_exists: impl Fn(u64) -> bool,
        categories: &std::collections::HashSet<u64>,
    ) -> Result<(), RecordError> {
        let err = |field: &str, message: String| RecordError {
            file: file.to_string(),
            record: format!("annotation {}", self.id),
            field: field.to_string(),
            message,
        };
        check_id(file, &format!("annotation {}", self.id), "id", self.id)?;
        if !seen.insert(self.id) {
            return Err(err("id", "duplicate annotation id".into()));
        }
        if !image_exists(self.image_id) {
            return Err(err(
                "image_id",
                format!("no image has id {}", self.image_id),
            ));
        }
        if !categories.contains(&self.category_id) {
            return Err(err(
                "category_id",
                format!("no category has id {}", self.category_id),
            ));
        }
        Ok(())
    }
}

fn validate(file: &str, d: &Dataset) -> Result<(), RecordError> {
    let err = |record: String, field: &str, message: String| RecordError {
        file: file.to_string(),
        record,
        field: field.to_string(),
        message,
    };
    let mut images: HashMap<u64, &Image> = HashMap::with_capacity(d.images.len());
    for im in &d.images {
        check_id(file, &format!("image {}", im.id), "id", im.id)?;
        if u64::from(im.width) * u64::from(im.height) > MAX_IMAGE_PIXELS {
            return Err(err(
                format!("image {}", im.id),
                "width",
                format!(
                    "{}x{} is more than {MAX_IMAGE_PIXELS} pixels (2^28), beyond any photo la3d labels",
                    im.width, im.height
                ),
            ));
        }
        if im.width == 0 || im.height == 0 {
            return Err(err(
                format!("image {}", im.id),
                "width",
                format!("image size {}x{} is empty", im.width, im.height),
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
    let categories = category_ids(file, &d.categories)?;
    let mut seen = std::collections::HashSet::with_capacity(d.annotations.len());
    for a in &d.annotations {
        let record = || format!("annotation {}", a.id);
        let refs = AnnotationRefs {
            id: a.id,
            image_id: a.image_id,
            category_id: a.category_id,
        };
        refs.check(file, &mut seen, |i| images.contains_key(&i), &categories)?;
        let Some(im) = images.get(&a.image_id) else {
            continue;
        };
        if a.bbox.len() != 4 || a.bbox.iter().any(|v| !v.is_finite()) {
            return Err(err(
                record(),
                "bbox",
                format!("expected 4 finite numbers [x, y, w, h], got {:?}", a.bbox),
            ));
        }
        if a.bbox[2] < 0.0 || a.bbox[3] < 0.0 {
            return Err(err(
                record(),
                "bbox",
                format!("negative width or height in {:?}", a.bbox),
            ));
        }
        match &a.segmentation {
            Some(Segmentation::Counts { height, width, .. })
            | Some(Segmentation::Compressed { height, width, .. })
                if (*height, *width) != (im.height, im.width) =>
            {
                return Err(err(
                    record(),
                    "segmentation.size",
                    format!(
                        "[{height}, {width}] differs from image {}'s [{}, {}]",
                        im.id, im.height, im.width
                    ),
                ));
            }
            Some(Segmentation::Polygons(polys)) => {
                for (i, p) in polys.iter().enumerate() {
                    if p.len() % 2 != 0 || p.len() < 6 {
                        return Err(err(
                            record(),
                            &format!("segmentation[{i}]"),
                            format!("a polygon needs an even number (at least 6) of coordinates, got {}", p.len()),
                        ));
                    }
                }
            }
            _ => {}
        }
    }
    Ok(())
}

/// Lookups over a parsed dataset.
pub struct DatasetIndex<'a> {
    pub images: HashMap<u64, &'a Image>,
    pub categories: HashMap<u64, &'a Category>,
    /// Annotation indices per image, in file order.
    pub annotations_by_image: HashMap<u64, Vec<usize>>,
}

impl<'a> DatasetIndex<'a> {
    pub fn new(d: &'a Dataset) -> Self {
        let mut annotations_by_image: HashMap<u64, Vec<usize>> = HashMap::new();
        for (i, a) in d.annotations.iter().enumerate() {
            annotations_by_image.entry(a.image_id).or_default().push(i);
        }
        Self {
            images: d.images.iter().map(|i| (i.id, i)).collect(),
            categories: d.categories.iter().map(|c| (c.id, c)).collect(),
            annotations_by_image,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{
      "images": [{"id": 1, "file_name": "a.jpg", "width": 4, "height": 3}],
      "categories": [{"id": 18, "name": "dog", "supercategory": "animal"}],
      "annotations": [
        {"id": 7, "image_id": 1, "category_id": 18, "bbox": [0, 0, 2, 2], "area": 4, "iscrowd": 0,
         "segmentation": [[0, 0, 2, 0, 2, 2, 0, 2]]},
        {"id": 8, "image_id": 1, "category_id": 18, "bbox": [0, 0, 1, 1], "area": 1, "iscrowd": 1,
         "segmentation": {"size": [3, 4], "counts": [0, 1, 11]}},
        {"id": 9, "image_id": 1, "category_id": 18, "bbox": [0, 0, 1, 1], "area": 1, "iscrowd": 0,
         "segmentation": {"size": [3, 4], "counts": "01;"}}
      ]
    }"#;

    #[test]
    fn records_round_trip_through_their_json_form() {
        let d = parse_instances("good.json", GOOD.as_bytes()).unwrap();
        for a in &d.annotations {
            let back: Annotation =
                serde_json::from_value(serde_json::to_value(a).unwrap()).unwrap();
            assert_eq!(&back, a);
        }
        let image: Image =
            serde_json::from_value(serde_json::to_value(&d.images[0]).unwrap()).unwrap();
        assert_eq!(image, d.images[0]);
    }

    #[test]
    fn parses_all_three_segmentation_forms() {
        let d = parse_instances("good.json", GOOD.as_bytes()).unwrap();
        assert_eq!(d.annotations.len(), 3);
        assert!(matches!(
            d.annotations[0].segmentation,
            Some(Segmentation::Polygons(_))
        ));
        assert!(d.annotations[1].iscrowd);
        assert!(matches!(
            d.annotations[1].segmentation,
            Some(Segmentation::Counts {
                height: 3,
                width: 4,
                ..
            })
        ));
        assert!(matches!(
            d.annotations[2].segmentation,
            Some(Segmentation::Compressed { .. })
        ));
        let index = DatasetIndex::new(&d);
        assert_eq!(index.annotations_by_image[&1], vec![0, 1, 2]);
    }

    #[test]
    fn type_errors_name_the_record_and_field() {
        let bad = GOOD.replace(
            r#""bbox": [0, 0, 1, 1], "area": 1, "iscrowd": 1"#,
            r#""bbox": [0, "x", 1, 1], "area": 1, "iscrowd": 1"#,
        );
        let e = parse_instances("bad.json", bad.as_bytes())
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("bad.json: annotation 8 (entry 1): field `bbox[1]`"),
            "{e}"
        );
    }

    #[test]
    fn semantic_errors_name_the_record_and_field() {
        let bad = GOOD.replace(r#""id": 9, "image_id": 1"#, r#""id": 9, "image_id": 5"#);
        let e = parse_instances("bad.json", bad.as_bytes())
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "bad.json: annotation 9: field `image_id`: no image has id 5"
        );
        let bad = GOOD.replace(
            r#""size": [3, 4], "counts": "01;""#,
            r#""size": [4, 4], "counts": "01;""#,
        );
        let e = parse_instances("bad.json", bad.as_bytes())
            .unwrap_err()
            .to_string();
        assert!(e.contains("annotation 9: field `segmentation.size`"), "{e}");
        let bad = GOOD.replace(r#""bbox": [0, 0, 2, 2]"#, r#""bbox": [0, 0, 2]"#);
        let e = parse_instances("bad.json", bad.as_bytes())
            .unwrap_err()
            .to_string();
        assert!(e.contains("annotation 7: field `bbox`"), "{e}");
        let e = parse_instances("trunc.json", &GOOD.as_bytes()[..100])
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("trunc.json: not valid JSON"), "{e}");
        // Two categories with one id: which name an annotation has would be a guess.
        let bad = GOOD.replace(
            r#""categories": [{"id": 18, "name": "dog", "supercategory": "animal"}]"#,
            r#""categories": [{"id": 18, "name": "dog"}, {"id": 18, "name": "cat"}]"#,
        );
        assert_ne!(bad, GOOD);
        let e = parse_instances("dup.json", bad.as_bytes())
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "dup.json: category 18: field `id`: duplicate category id (\"cat\")"
        );
    }
}
