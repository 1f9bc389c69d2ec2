//! What comes before scoring: a prediction file joined to its ground truth's numbering,
//! the predictions that can match nothing counted, and the ground truth's stored fields
//! checked against its corners. Shared by `la3d eval` and the Python package, so that both
//! score a pair of files the same way.

use std::collections::{HashMap, HashSet};

use la3d_formats::coco3d::{read_box, Coco3dFile, Disagreement, Predictions};
use serde::Serialize;
use thiserror::Error;

/// How prediction images are matched to ground-truth images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageJoin {
    /// By `id` (the files share a numbering).
    #[default]
    Id,
    /// By the `coco_image_id` both files' images carry.
    CocoImageId,
}

/// How prediction categories are matched to ground-truth categories.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CategoryJoin {
    #[default]
    Id,
    Name,
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum JoinError {
    #[error(
        "joining by coco_image_id or by category name needs a COCO3D prediction file (with \
         its images and categories), not a prediction list"
    )]
    NeedsCoco3d,
    #[error("no ground-truth image has `coco_image_id`, so images cannot be joined by it")]
    NoCocoImageId,
}

/// Renumbers a COCO3D prediction file's image and category ids into the ground truth's.
/// Predictions whose image or category has no counterpart get an id the ground truth does
/// not have (u64::MAX): they score as misses and [`unmatched`] counts them.
pub fn rejoin(
    gt: &Coco3dFile,
    pred: &mut Predictions,
    images: ImageJoin,
    categories: CategoryJoin,
) -> Result<(), JoinError> {
    if images == ImageJoin::Id && categories == CategoryJoin::Id {
        return Ok(());
    }
    let Predictions::Coco3d(file) = pred else {
        return Err(JoinError::NeedsCoco3d);
    };
    if images == ImageJoin::CocoImageId {
        let by_coco: HashMap<u64, u64> = gt
            .images
            .iter()
            .filter_map(|i| Some((i.coco_image_id?, i.id)))
            .collect();
        if by_coco.is_empty() {
            return Err(JoinError::NoCocoImageId);
        }
        let to_gt: HashMap<u64, u64> = file
            .images
            .iter()
            .filter_map(|i| Some((i.id, *by_coco.get(&i.coco_image_id?)?)))
            .collect();
        for a in &mut file.annotations {
            a.image_id = to_gt.get(&a.image_id).copied().unwrap_or(u64::MAX);
        }
    }
    if categories == CategoryJoin::Name {
        let by_name: HashMap<&str, u64> = gt
            .categories
            .iter()
            .map(|c| (c.name.as_str(), c.id))
            .collect();
        let to_gt: HashMap<u64, u64> = file
            .categories
            .iter()
            .filter_map(|c| Some((c.id, *by_name.get(c.name.as_str())?)))
            .collect();
        for a in &mut file.annotations {
            a.category_id = to_gt.get(&a.category_id).copied().unwrap_or(u64::MAX);
        }
    }
    Ok(())
}

/// Predictions whose image or category the ground truth does not have: scored as misses by
/// the protocol, so they are counted aloud.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Unmatched {
    pub predictions: usize,
    pub no_image: usize,
    pub no_category: usize,
    /// The first prediction (its index) whose image the ground truth lacks, and the id.
    pub first_no_image: Option<(usize, u64)>,
    pub first_no_category: Option<(usize, u64)>,
}

pub fn unmatched(gt: &Coco3dFile, pred: &Predictions) -> Unmatched {
    let images: HashSet<u64> = gt.images.iter().map(|i| i.id).collect();
    let categories: HashSet<u64> = gt.categories.iter().map(|c| c.id).collect();
    let pairs: Vec<(u64, u64)> = match pred {
        Predictions::List(list) => list.iter().map(|p| (p.image_id, p.category_id)).collect(),
        Predictions::Coco3d(file) => file
            .annotations
            .iter()
            .map(|a| (a.image_id, a.category_id))
            .collect(),
    };
    let first = |missing: &dyn Fn(&(u64, u64)) -> Option<u64>| {
        pairs
            .iter()
            .enumerate()
            .find_map(|(k, p)| missing(p).map(|id| (k, id)))
    };
    Unmatched {
        predictions: pairs.len(),
        no_image: pairs.iter().filter(|(i, _)| !images.contains(i)).count(),
        no_category: pairs
            .iter()
            .filter(|(_, c)| !categories.contains(c))
            .count(),
        first_no_image: first(&|(i, _)| (!images.contains(i)).then_some(*i)),
        first_no_category: first(&|(_, c)| (!categories.contains(c)).then_some(*c)),
    }
}

/// Ground-truth fields (`center_cam`, `dimensions`, `R_cam`) that disagree with the box's
/// corners, which the evaluation uses.
pub fn disagreements(gt: &Coco3dFile) -> Vec<Disagreement> {
    let mut out = Vec::new();
    for a in &gt.annotations {
        read_box(
            a.id,
            &a.bbox3D_cam,
            a.center_cam,
            a.dimensions,
            a.R_cam,
            &mut out,
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use la3d_formats::coco3d::{parse_coco3d, parse_predictions};

    const GT: &str = r#"{"images": [{"id": 1, "width": 10, "height": 10, "file_path": "a.jpg",
        "K": [[10, 0, 5], [0, 10, 5], [0, 0, 1]]}], "categories": [{"id": 3, "name": "chair"}],
        "annotations": []}"#;

    fn prediction(image: u64, category: u64) -> String {
        let corner = "[0, 0, 1]";
        let corners = [corner; 8].join(",");
        format!(
            r#"{{"image_id": {image}, "category_id": {category}, "score": 1, "bbox3D": [{corners}]}}"#
        )
    }

    #[test]
    fn unmatched_counts_and_names_the_first_of_each_kind() {
        let gt = parse_coco3d("gt", GT.as_bytes()).unwrap();
        let list = [
            prediction(1, 3),
            prediction(1, 9),
            prediction(7, 3),
            prediction(8, 9),
        ];
        let pred = parse_predictions("pred", format!("[{}]", list.join(",")).as_bytes()).unwrap();
        let u = unmatched(&gt, &pred);
        assert_eq!((u.predictions, u.no_image, u.no_category), (4, 2, 2));
        assert_eq!(u.first_no_image, Some((2, 7)));
        assert_eq!(u.first_no_category, Some((1, 9)));
        let mut pred = pred;
        assert_eq!(
            rejoin(&gt, &mut pred, ImageJoin::CocoImageId, CategoryJoin::Id),
            Err(JoinError::NeedsCoco3d)
        );
    }
}
