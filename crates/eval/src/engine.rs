//! COCOeval's matching and accumulation, with the IoU and the range variable left open.
//!
//! This is a line-by-line port of pycocotools' `COCOeval.evaluateImg` and `accumulate`
//! (stable merge sorts, the `1 - 1e-10` IoU cap, the ignore-ordering break, matching at the
//! largest maxDet only, the precision envelope and `searchsorted(side='left')`), checked
//! against pycocotools itself on 2D boxes. Omni3D's 3D evaluation is this engine with a 3D
//! IoU and depth instead of area as the range variable.

use std::collections::HashMap;

/// `numpy.linspace(start, stop, num)`: `start + i * step`, with the last value `stop`.
pub fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    if num == 1 {
        return vec![start];
    }
    let step = (stop - start) / (num - 1) as f64;
    let mut v: Vec<f64> = (0..num).map(|i| i as f64 * step + start).collect();
    v[num - 1] = stop;
    v
}

#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    pub iou_thresholds: Vec<f64>,
    pub recall_thresholds: Vec<f64>,
    /// Ascending; matching runs at the last one.
    pub max_dets: Vec<usize>,
    /// Named inclusive ranges of the range variable (area in 2D, depth in 3D).
    pub ranges: Vec<(String, [f64; 2])>,
}

impl Params {
    /// pycocotools' defaults for `iouType='bbox'`.
    pub fn coco_bbox() -> Self {
        Self {
            iou_thresholds: linspace(0.5, 0.95, 10),
            recall_thresholds: linspace(0.0, 1.0, 101),
            max_dets: vec![1, 10, 100],
            ranges: vec![
                ("all".into(), [0.0, 1e10]),
                ("small".into(), [0.0, 32.0 * 32.0]),
                ("medium".into(), [32.0 * 32.0, 96.0 * 96.0]),
                ("large".into(), [96.0 * 96.0, 1e10]),
            ],
        }
    }

    /// Omni3D's 3D evaluation: IoU 0.05 to 0.50, depth ranges in metres.
    pub fn omni3d() -> Self {
        Self {
            iou_thresholds: linspace(0.05, 0.5, 10),
            recall_thresholds: linspace(0.0, 1.0, 101),
            max_dets: vec![1, 10, 100],
            ranges: vec![
                ("all".into(), [0.0, 1e5]),
                ("near".into(), [0.0, 10.0]),
                ("medium".into(), [10.0, 35.0]),
                ("far".into(), [35.0, 1e5]),
            ],
        }
    }
}

/// A ground-truth record.
#[derive(Debug, Clone, PartialEq)]
pub struct Gt {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    /// Ignored regardless of range (COCO: crowd; Omni3D: its ignore rules).
    pub ignore: bool,
    /// Crowd ground truth can be matched by many detections (COCO only).
    pub crowd: bool,
    /// Area in 2D, depth in 3D.
    pub range_value: f64,
}

/// A detection record.
#[derive(Debug, Clone, PartialEq)]
pub struct Dt {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    pub score: f64,
    pub range_value: f64,
}

/// Accumulated arrays in pycocotools' layout: precision `[T][R][K][A][M]`, recall
/// `[T][K][A][M]`, -1 where a category has no ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Accumulated {
    pub params: Params,
    pub category_ids: Vec<u64>,
    pub precision: Vec<f64>,
    pub recall: Vec<f64>,
    pub scores: Vec<f64>,
}

impl Accumulated {
    fn dims(&self) -> (usize, usize, usize, usize, usize) {
        (
            self.params.iou_thresholds.len(),
            self.params.recall_thresholds.len(),
            self.category_ids.len(),
            self.params.ranges.len(),
            self.params.max_dets.len(),
        )
    }

    pub fn precision_at(&self, t: usize, r: usize, k: usize, a: usize, m: usize) -> f64 {
        let (_, nr, nk, na, nm) = self.dims();
        self.precision[(((t * nr + r) * nk + k) * na + a) * nm + m]
    }

    pub fn recall_at(&self, t: usize, k: usize, a: usize, m: usize) -> f64 {
        let (_, _, nk, na, nm) = self.dims();
        self.recall[((t * nk + k) * na + a) * nm + m]
    }

    fn threshold_index(&self, iou: f64) -> Option<usize> {
        self.params
            .iou_thresholds
            .iter()
            .position(|t| (t - iou).abs() < 1e-9)
    }

    fn range_index(&self, name: &str) -> Option<usize> {
        self.params.ranges.iter().position(|(n, _)| n == name)
    }

    fn max_det_index(&self, m: usize) -> Option<usize> {
        self.params.max_dets.iter().position(|&d| d == m)
    }

    /// COCOeval's `_summarize`: the mean over valid entries (> -1), or -1 when none.
    /// `categories` restricts to some category indices (None = all).
    pub fn summarize(
        &self,
        ap: bool,
        iou: Option<f64>,
        range: &str,
        max_det: usize,
        categories: Option<&[usize]>,
    ) -> f64 {
        let (nt, nr, nk, _, _) = self.dims();
        let (Some(a), Some(m)) = (self.range_index(range), self.max_det_index(max_det)) else {
            return -1.0;
        };
        let ts: Vec<usize> = match iou {
            Some(v) => match self.threshold_index(v) {
                Some(t) => vec![t],
                None => return -1.0,
            },
            None => (0..nt).collect(),
        };
        let ks: Vec<usize> = categories.map_or_else(|| (0..nk).collect(), <[usize]>::to_vec);
        let (mut sum, mut n) = (0.0, 0usize);
        for &t in &ts {
            for &k in &ks {
                if ap {
                    for r in 0..nr {
                        let v = self.precision_at(t, r, k, a, m);
                        if v > -1.0 {
                            sum += v;
                            n += 1;
                        }
                    }
                } else {
                    let v = self.recall_at(t, k, a, m);
                    if v > -1.0 {
                        sum += v;
                        n += 1;
                    }
                }
            }
        }
        if n == 0 {
            -1.0
        } else {
            sum / n as f64
        }
    }
}

/// The outcome of `evaluateImg` for one image, category and range.
struct ImageEval {
    /// `[T][D]` matched flags and ignore flags, D = detections kept (<= max maxDet).
    dt_matched: Vec<bool>,
    dt_ignore: Vec<bool>,
    dt_scores: Vec<f64>,
    gt_ignore: Vec<bool>,
    n_dt: usize,
}

/// Per (image, category): ground-truth and detection indices and the IoU matrix
/// `[detections sorted by score, cut to max maxDet][gt in given order]`.
struct Cell {
    gts: Vec<usize>,
    dts: Vec<usize>,
    ious: Vec<f64>,
}

/// Stable sort of indices by descending score (numpy `argsort(-s, kind='mergesort')`).
fn by_score_desc(idx: &mut [usize], score: impl Fn(usize) -> f64) {
    idx.sort_by(|&a, &b| {
        score(b)
            .partial_cmp(&score(a))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
}

/// Runs evaluate + accumulate. `iou(d, g)` gives the IoU of detection `d` with ground
/// truth `g` (indices into the slices). Images are those listed in `image_ids`, categories
/// those in `category_ids` (pycocotools takes all of the ground truth file's).
pub fn evaluate(
    params: &Params,
    image_ids: &[u64],
    category_ids: &[u64],
    gts: &[Gt],
    dts: &[Dt],
    iou: impl Fn(usize, usize) -> f64,
) -> Accumulated {
    let max_det = params.max_dets.last().copied().unwrap_or(0);
    let mut cells: HashMap<(u64, u64), Cell> = HashMap::new();
    for (i, g) in gts.iter().enumerate() {
        cells
            .entry((g.image_id, g.category_id))
            .or_insert_with(|| Cell {
                gts: vec![],
                dts: vec![],
                ious: vec![],
            })
            .gts
            .push(i);
    }
    for (i, d) in dts.iter().enumerate() {
        cells
            .entry((d.image_id, d.category_id))
            .or_insert_with(|| Cell {
                gts: vec![],
                dts: vec![],
                ious: vec![],
            })
            .dts
            .push(i);
    }
    for cell in cells.values_mut() {
        by_score_desc(&mut cell.dts, |i| dts[i].score);
        cell.dts.truncate(max_det);
        cell.ious = Vec::with_capacity(cell.dts.len() * cell.gts.len());
        for &d in &cell.dts {
            for &g in &cell.gts {
                cell.ious.push(iou(d, g));
            }
        }
    }

    let (nt, nr, nk, na, nm) = (
        params.iou_thresholds.len(),
        params.recall_thresholds.len(),
        category_ids.len(),
        params.ranges.len(),
        params.max_dets.len(),
    );
    let mut precision = vec![-1.0; nt * nr * nk * na * nm];
    let mut recall = vec![-1.0; nt * nk * na * nm];
    let mut scores = vec![-1.0; nt * nr * nk * na * nm];

    for (k, &cat) in category_ids.iter().enumerate() {
        for (a, (_, range)) in params.ranges.iter().enumerate() {
            let evals: Vec<ImageEval> = image_ids
                .iter()
                .filter_map(|&img| cells.get(&(img, cat)))
                .filter_map(|cell| evaluate_image(params, cell, gts, dts, *range))
                .collect();
            for (m, &md) in params.max_dets.iter().enumerate() {
                accumulate_one(
                    params,
                    &evals,
                    md,
                    k,
                    a,
                    m,
                    nk,
                    na,
                    nm,
                    &mut precision,
                    &mut recall,
                    &mut scores,
                );
            }
        }
    }
    Accumulated {
        params: params.clone(),
        category_ids: category_ids.to_vec(),
        precision,
        recall,
        scores,
    }
}

fn evaluate_image(
    params: &Params,
    cell: &Cell,
    gts: &[Gt],
    dts: &[Dt],
    range: [f64; 2],
) -> Option<ImageEval> {
    if cell.gts.is_empty() && cell.dts.is_empty() {
        return None;
    }
    let outside = |v: f64| v < range[0] || v > range[1];
    let g_ignore: Vec<bool> = cell
        .gts
        .iter()
        .map(|&g| gts[g].ignore || outside(gts[g].range_value))
        .collect();
    // Non-ignored ground truth first, stably.
    let mut gt_order: Vec<usize> = (0..cell.gts.len()).collect();
    gt_order.sort_by_key(|&j| g_ignore[j]);
    let gt_ignore: Vec<bool> = gt_order.iter().map(|&j| g_ignore[j]).collect();
    let crowd: Vec<bool> = gt_order.iter().map(|&j| gts[cell.gts[j]].crowd).collect();
    // Detections are already sorted by score and cut to the largest maxDet.
    let n_dt = cell.dts.len();
    let n_gt = gt_order.len();
    let nt = params.iou_thresholds.len();
    let mut dt_matched = vec![false; nt * n_dt];
    let mut dt_ignore = vec![false; nt * n_dt];
    let mut gt_matched = vec![false; nt * n_gt];
    let ng_cols = cell.gts.len();
    if n_dt > 0 && n_gt > 0 {
        for (t, &thr) in params.iou_thresholds.iter().enumerate() {
            for d in 0..n_dt {
                let mut best = thr.min(1.0 - 1e-10);
                let mut m: Option<usize> = None;
                for (gi, &gj) in gt_order.iter().enumerate() {
                    if gt_matched[t * n_gt + gi] && !crowd[gi] {
                        continue;
                    }
                    if let Some(mi) = m {
                        if !gt_ignore[mi] && gt_ignore[gi] {
                            break;
                        }
                    }
                    let v = cell.ious[d * ng_cols + gj];
                    if v < best {
                        continue;
                    }
                    best = v;
                    m = Some(gi);
                }
                if let Some(mi) = m {
                    dt_ignore[t * n_dt + d] = gt_ignore[mi];
                    dt_matched[t * n_dt + d] = true;
                    gt_matched[t * n_gt + mi] = true;
                }
            }
        }
    }
    for d in 0..n_dt {
        if outside(dts[cell.dts[d]].range_value) {
            for t in 0..nt {
                if !dt_matched[t * n_dt + d] {
                    dt_ignore[t * n_dt + d] = true;
                }
            }
        }
    }
    Some(ImageEval {
        dt_matched,
        dt_ignore,
        dt_scores: cell.dts.iter().map(|&d| dts[d].score).collect(),
        gt_ignore,
        n_dt,
    })
}

#[allow(clippy::too_many_arguments)]
fn accumulate_one(
    params: &Params,
    evals: &[ImageEval],
    max_det: usize,
    k: usize,
    a: usize,
    m: usize,
    nk: usize,
    na: usize,
    nm: usize,
    precision: &mut [f64],
    recall: &mut [f64],
    scores: &mut [f64],
) {
    if evals.is_empty() {
        return;
    }
    let nt = params.iou_thresholds.len();
    let nr = params.recall_thresholds.len();
    // Concatenate each image's first `max_det` detections, then sort all by score.
    let mut entries: Vec<(usize, usize)> = Vec::new();
    for (e, ev) in evals.iter().enumerate() {
        for d in 0..ev.n_dt.min(max_det) {
            entries.push((e, d));
        }
    }
    let mut order: Vec<usize> = (0..entries.len()).collect();
    by_score_desc(&mut order, |i| {
        let (e, d) = entries[i];
        evals[e].dt_scores[d]
    });
    let npig = evals
        .iter()
        .map(|ev| ev.gt_ignore.iter().filter(|g| !**g).count())
        .sum::<usize>();
    if npig == 0 {
        return;
    }
    let sorted_scores: Vec<f64> = order
        .iter()
        .map(|&i| evals[entries[i].0].dt_scores[entries[i].1])
        .collect();
    let nd = order.len();
    for t in 0..nt {
        let (mut tp, mut fp) = (0.0f64, 0.0f64);
        let mut rc = Vec::with_capacity(nd);
        let mut pr = Vec::with_capacity(nd);
        for &i in &order {
            let (e, d) = entries[i];
            let ev = &evals[e];
            let matched = ev.dt_matched[t * ev.n_dt + d];
            let ignored = ev.dt_ignore[t * ev.n_dt + d];
            if !ignored {
                if matched {
                    tp += 1.0;
                } else {
                    fp += 1.0;
                }
            }
            rc.push(tp / npig as f64);
            pr.push(tp / (fp + tp + f64::EPSILON));
        }
        let r_index = ((t * nk + k) * na + a) * nm + m;
        recall[r_index] = if nd > 0 { rc[nd - 1] } else { 0.0 };
        for i in (1..nd).rev() {
            if pr[i] > pr[i - 1] {
                pr[i - 1] = pr[i];
            }
        }
        for (ri, &thr) in params.recall_thresholds.iter().enumerate() {
            // searchsorted(rc, thr, side='left'): first index with rc >= thr.
            let pi = rc.partition_point(|&v| v < thr);
            let p_index = (((t * nr + ri) * nk + k) * na + a) * nm + m;
            if pi < nd {
                precision[p_index] = pr[pi];
                scores[p_index] = sorted_scores[pi];
            } else {
                // pycocotools stops filling at the first recall threshold out of reach;
                // the rest stay 0.
                for rj in ri..nr {
                    let pj = (((t * nr + rj) * nk + k) * na + a) * nm + m;
                    precision[pj] = 0.0;
                    scores[pj] = 0.0;
                }
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_numpy() {
        let t = linspace(0.05, 0.5, 10);
        assert_eq!(t[0], 0.05);
        assert_eq!(t[2], 2.0 * 0.05 + 0.05);
        assert_eq!(t[9], 0.5);
        assert_eq!(linspace(0.0, 1.0, 101)[37], 37.0 * 0.01);
    }

    #[test]
    fn a_perfect_detector_scores_one() {
        let gts: Vec<Gt> = (0..4)
            .map(|i| Gt {
                id: i + 1,
                image_id: i % 2,
                category_id: 1,
                ignore: false,
                crowd: false,
                range_value: 5.0,
            })
            .collect();
        let dts: Vec<Dt> = gts
            .iter()
            .map(|g| Dt {
                id: g.id,
                image_id: g.image_id,
                category_id: 1,
                score: 0.9,
                range_value: 5.0,
            })
            .collect();
        let acc = evaluate(&Params::omni3d(), &[0, 1], &[1], &gts, &dts, |d, g| {
            if d == g {
                0.8
            } else {
                0.0
            }
        });
        assert_eq!(acc.summarize(true, None, "all", 100, None), 1.0);
        assert_eq!(acc.summarize(false, None, "all", 100, None), 1.0);
        // Nothing is far, so the far range has no ground truth.
        assert_eq!(acc.summarize(true, None, "far", 100, None), -1.0);
        // AP50 with IoU 0.8 is 1, and a threshold that does not exist gives -1.
        assert_eq!(acc.summarize(true, Some(0.5), "all", 100, None), 1.0);
        assert_eq!(acc.summarize(true, Some(0.77), "all", 100, None), -1.0);
    }
}
