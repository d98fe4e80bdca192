//! The paper's metrics, made exact (ARCHITECTURE.md): truth association, pairwise and chain
//! precision/recall, detection IoU/F1 per class, and retrieval of overlapping pairs.

use std::collections::{BTreeMap, HashMap, HashSet};

use serde::{Deserialize, Serialize};

use crate::coco::{CocoFile, Mask, MaskCrop, MaskError};

/// Masks are dilated by this many pixels before they are compared.
pub const DILATE_PX: i64 = 3;
/// p covers g when |P ∩ G| >= this × min(|P|, |G|) (dilated masks).
pub const COVER_FRACTION: f64 = 0.3;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("annotation {id}: {source}")]
    Mask { id: i64, source: MaskError },
    #[error("annotation {id} refers to image {image_id}, which the file does not list")]
    UnknownImage { id: i64, image_id: i64 },
}

/// True overlapping image pairs, as `trestle simulate` writes them (`overlaps.json`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct OverlapTruth {
    pub pairs: Vec<OverlapPair>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OverlapPair {
    pub a: String,
    pub b: String,
    /// Fraction of the smaller footprint that the two share.
    pub overlap: f64,
}

#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct Score {
    pub true_positives: usize,
    pub predicted: usize,
    pub truth: usize,
    pub recalled: usize,
    pub precision: f64,
    pub recall: f64,
}

impl Score {
    fn new(true_positives: usize, predicted: usize, recalled: usize, truth: usize) -> Self {
        let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        Self {
            true_positives,
            predicted,
            truth,
            recalled,
            precision: ratio(true_positives, predicted),
            recall: ratio(recalled, truth),
        }
    }

    pub fn f1(&self) -> f64 {
        let (p, r) = (self.precision, self.recall);
        if p + r == 0.0 {
            0.0
        } else {
            2.0 * p * r / (p + r)
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ClassScore {
    /// Pixel IoU over all images: Σ|P∩G| / Σ|P∪G| (undilated).
    pub iou: f64,
    /// Instances: a prediction is right when it covers a truth annotation.
    pub instances: Score,
    pub f1: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Report {
    /// None when the predicted file lists no `defect_matches`.
    pub pairwise: Option<Score>,
    pub chains: Score,
    pub detection: BTreeMap<String, ClassScore>,
    /// None without `--overlaps` or without predicted `overlaps`.
    pub retrieval: Option<Score>,
    /// Predicted images whose file name is not in the truth.
    pub unmatched_images: usize,
}

/// Retrieval: the `found` photo pairs (by file name, either order) against the true overlaps.
pub fn overlap_score<'a>(
    truth: &OverlapTruth,
    found: impl IntoIterator<Item = (&'a str, &'a str)>,
) -> Score {
    let key = |a: &str, b: &str| {
        if a < b {
            (a.to_string(), b.to_string())
        } else {
            (b.to_string(), a.to_string())
        }
    };
    let truth_set: HashSet<(String, String)> =
        truth.pairs.iter().map(|p| key(&p.a, &p.b)).collect();
    let found_set: HashSet<(String, String)> = found.into_iter().map(|(a, b)| key(a, b)).collect();
    let tp = found_set.intersection(&truth_set).count();
    Score::new(tp, found_set.len(), tp, truth_set.len())
}

struct Occurrence {
    id: i64,
    image: String,
    class: String,
    defect: Option<i64>,
    crop: Option<MaskCrop>,
}

fn occurrences(file: &CocoFile) -> Result<Vec<Occurrence>, EvalError> {
    let images = file.image_by_id();
    let names = file.category_names();
    let mut out = Vec::with_capacity(file.annotations.len());
    for a in &file.annotations {
        let image = images.get(&a.image_id).ok_or(EvalError::UnknownImage {
            id: a.id,
            image_id: a.image_id,
        })?;
        let mask = Mask::from_segmentation(&a.segmentation, image.width, image.height)
            .map_err(|source| EvalError::Mask { id: a.id, source })?;
        out.push(Occurrence {
            id: a.id,
            image: image.file_name.clone(),
            class: names
                .get(&a.category_id)
                .map_or_else(|| a.category_id.to_string(), |n| n.to_string()),
            defect: a.defect_id,
            crop: MaskCrop::dilated(&mask, DILATE_PX),
        });
    }
    Ok(out)
}

fn covers(p: &Occurrence, g: &Occurrence) -> bool {
    if p.image != g.image || p.class != g.class {
        return false;
    }
    let (Some(pc), Some(gc)) = (&p.crop, &g.crop) else {
        return false;
    };
    let inter = pc.intersection(gc) as f64;
    inter > 0.0 && inter >= COVER_FRACTION * pc.area.min(gc.area) as f64
}

fn pair(a: i64, b: i64) -> (i64, i64) {
    (a.min(b), a.max(b))
}

/// Groups annotation ids by defect id: the chains of a file.
fn chains_of(occ: &[Occurrence]) -> BTreeMap<i64, Vec<i64>> {
    let mut chains: BTreeMap<i64, Vec<i64>> = BTreeMap::new();
    for o in occ {
        if let Some(d) = o.defect {
            chains.entry(d).or_default().push(o.id);
        }
    }
    chains
}

/// Pixel IoU per class, from undilated masks, image by image.
fn pixel_iou(
    truth: &CocoFile,
    predicted: &CocoFile,
) -> Result<BTreeMap<String, (u64, u64)>, EvalError> {
    let mut totals: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let mut by_image: HashMap<&str, Vec<(&CocoFile, &crate::coco::CocoAnnotation)>> =
        HashMap::new();
    for file in [truth, predicted] {
        let images = file.image_by_id();
        for a in &file.annotations {
            let image = images.get(&a.image_id).ok_or(EvalError::UnknownImage {
                id: a.id,
                image_id: a.image_id,
            })?;
            by_image
                .entry(image.file_name.as_str())
                .or_default()
                .push((file, a));
        }
    }
    let truth_images: HashMap<&str, _> = truth
        .images
        .iter()
        .map(|i| (i.file_name.as_str(), i))
        .collect();
    for (name, anns) in by_image {
        let Some(image) = truth_images.get(name) else {
            continue;
        };
        let mut unions: HashMap<(String, bool), Mask> = HashMap::new();
        for (file, a) in anns {
            let class = file
                .category_names()
                .get(&a.category_id)
                .map_or_else(|| a.category_id.to_string(), |n| n.to_string());
            let is_truth = std::ptr::eq(file, truth);
            let mask = Mask::from_segmentation(&a.segmentation, image.width, image.height)
                .map_err(|source| EvalError::Mask { id: a.id, source })?;
            let entry = unions.entry((class, is_truth)).or_insert_with(|| Mask {
                width: image.width,
                height: image.height,
                data: vec![0; mask.data.len()],
            });
            for (d, s) in entry.data.iter_mut().zip(&mask.data) {
                *d |= *s;
            }
        }
        let classes: HashSet<String> = unions.keys().map(|(c, _)| c.clone()).collect();
        for class in classes {
            let t = unions.get(&(class.clone(), true));
            let p = unions.get(&(class.clone(), false));
            let (mut inter, mut union) = (0u64, 0u64);
            let len = t.or(p).map_or(0, |m| m.data.len());
            for i in 0..len {
                let a = t.map_or(0, |m| m.data[i]);
                let b = p.map_or(0, |m| m.data[i]);
                inter += u64::from(a & b);
                union += u64::from(a | b);
            }
            let e = totals.entry(class).or_default();
            e.0 += inter;
            e.1 += union;
        }
    }
    Ok(totals)
}

/// Pixel scores of a segmentation class, the model card's definitions
/// (models/training/crack_eval.py computes the same in Python):
/// IoU = TP / (TP + FP + FN) and accuracy = TP / (TP + FN) over the whole set; pixel accuracy
/// over all pixels; F1 at 2 px from precision = predicted pixels within 2 px (Chebyshev) of a
/// true one and recall = true pixels within 2 px of a predicted one.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct PixelTally {
    pub tp: u64,
    pub fp: u64,
    pub fn_: u64,
    pub total: u64,
    pub correct: u64,
    pub predicted: u64,
    pub predicted_near: u64,
    pub truth: u64,
    pub truth_near: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PixelScores {
    pub iou: f64,
    pub accuracy: f64,
    pub pixel_accuracy: f64,
    pub precision_2px: f64,
    pub recall_2px: f64,
    pub f1_2px: f64,
}

impl PixelTally {
    /// Adds another tally's counts (pooling sets).
    pub fn merge(&mut self, o: &PixelTally) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
        self.total += o.total;
        self.correct += o.correct;
        self.predicted += o.predicted;
        self.predicted_near += o.predicted_near;
        self.truth += o.truth;
        self.truth_near += o.truth_near;
    }

    /// Adds one image: `predicted` and `truth` are row-major 0/1 masks of `width`.
    pub fn add(&mut self, predicted: &[u8], truth: &[u8], width: usize) {
        let near_truth = dilate_square(truth, width, 2);
        let near_predicted = dilate_square(predicted, width, 2);
        for i in 0..truth.len() {
            let (p, t) = (predicted[i] != 0, truth[i] != 0);
            self.tp += u64::from(p && t);
            self.fp += u64::from(p && !t);
            self.fn_ += u64::from(!p && t);
            self.correct += u64::from(p == t);
            self.predicted += u64::from(p);
            self.predicted_near += u64::from(p && near_truth[i] != 0);
            self.truth += u64::from(t);
            self.truth_near += u64::from(t && near_predicted[i] != 0);
        }
        self.total += truth.len() as u64;
    }

    pub fn scores(&self) -> PixelScores {
        let ratio = |a: u64, b: u64| a as f64 / b.max(1) as f64;
        let p = ratio(self.predicted_near, self.predicted);
        let r = ratio(self.truth_near, self.truth);
        PixelScores {
            iou: ratio(self.tp, self.tp + self.fp + self.fn_),
            accuracy: ratio(self.tp, self.tp + self.fn_),
            pixel_accuracy: ratio(self.correct, self.total),
            precision_2px: p,
            recall_2px: r,
            f1_2px: if p + r > 0.0 {
                2.0 * p * r / (p + r)
            } else {
                0.0
            },
        }
    }
}

/// A (2r+1)-square dilation of a row-major 0/1 mask (separable: rows, then columns).
/// How one photo's crack detections fall on its labelled cracks (ARCHITECTURE.md, detections
/// per labelled crack). A labelled crack is a connected component (8-connected) of the label
/// after a 7x7 dilation, so that an annotator's line broken by gaps of up to 6 px counts once,
/// holding at least [`MIN_LABELLED_PIXELS`] labelled pixels. A detection is on a crack when one
/// of its pixels lies in that component (within 3 px of its label).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CrackCounts {
    pub photos: usize,
    /// Photos with a labelled crack and no crack detection at all.
    #[serde(default)]
    pub photos_missed: usize,
    /// Labelled cracks.
    pub labelled: usize,
    pub detections: usize,
    /// Labelled cracks that at least one detection is on.
    pub found: usize,
    /// Labelled cracks that two or more detections are on.
    pub split: usize,
    /// Detections on two or more labelled cracks.
    pub merged: usize,
    /// Detections on no labelled crack.
    pub unlabelled: usize,
    /// Σ over found cracks of the detections on them.
    pub pieces: usize,
}

/// A labelled crack holds at least this many labelled pixels (ARCHITECTURE.md).
pub const MIN_LABELLED_PIXELS: usize = 30;

impl CrackCounts {
    /// Adds one photo: `truth` is its 0/1 label (row-major, `width` wide); each detection is its
    /// box `[x, y, w, h]` and the 0/1 mask inside it.
    pub fn add(&mut self, truth: &[u8], width: usize, detections: &[([u32; 4], &[u8])]) {
        let (component, labelled) = labelled_cracks(truth, width);
        let mut on: Vec<Vec<usize>> = vec![Vec::new(); labelled];
        for (d, ([x0, y0, w, h], crop)) in detections.iter().enumerate() {
            let mut touched: Vec<usize> = Vec::new();
            for y in 0..*h as usize {
                for x in 0..*w as usize {
                    if crop[y * *w as usize + x] == 0 {
                        continue;
                    }
                    let c = component[(*y0 as usize + y) * width + *x0 as usize + x];
                    if c > 0 && !touched.contains(&(c - 1)) {
                        touched.push(c - 1);
                    }
                }
            }
            match touched.len() {
                0 => self.unlabelled += 1,
                1 => {}
                _ => self.merged += 1,
            }
            for c in touched {
                on[c].push(d);
            }
        }
        self.photos += 1;
        self.photos_missed += usize::from(labelled > 0 && detections.is_empty());
        self.labelled += labelled;
        self.detections += detections.len();
        self.found += on.iter().filter(|d| !d.is_empty()).count();
        self.split += on.iter().filter(|d| d.len() > 1).count();
        self.pieces += on.iter().map(Vec::len).sum::<usize>();
    }

    pub fn merge(&mut self, other: &CrackCounts) {
        self.photos += other.photos;
        self.photos_missed += other.photos_missed;
        self.labelled += other.labelled;
        self.detections += other.detections;
        self.found += other.found;
        self.split += other.split;
        self.merged += other.merged;
        self.unlabelled += other.unlabelled;
        self.pieces += other.pieces;
    }

    /// Crack detections per labelled crack: every detection counted, over every labelled crack.
    pub fn per_labelled(&self) -> f64 {
        self.detections as f64 / self.labelled.max(1) as f64
    }

    /// Detections on a crack, per crack found: how many pieces a found crack comes in.
    pub fn pieces_per_found(&self) -> f64 {
        self.pieces as f64 / self.found.max(1) as f64
    }
}

/// The labelled cracks of a 0/1 label (row-major, `width` wide), as [`CrackCounts`] counts
/// them: each pixel's crack (1-based; 0 none, within 3 px of no labelled crack) and how many.
pub fn labelled_cracks(truth: &[u8], width: usize) -> (Vec<usize>, usize) {
    let near = dilate_square(truth, width, 3);
    let (mut component, all) = components(&near, width);
    // Components with too few labelled pixels are no labelled crack: renumber the rest.
    let mut size = vec![0usize; all + 1];
    for (c, &t) in component.iter().zip(truth) {
        if t != 0 {
            size[*c] += 1;
        }
    }
    let mut number = vec![0usize; all + 1];
    let mut labelled = 0;
    for c in 1..=all {
        if size[c] >= MIN_LABELLED_PIXELS {
            labelled += 1;
            number[c] = labelled;
        }
    }
    for c in &mut component {
        *c = number[*c];
    }
    (component, labelled)
}

/// 8-connected components of a 0/1 mask: each pixel's component (1-based, 0 off) and the count.
fn components(mask: &[u8], width: usize) -> (Vec<usize>, usize) {
    let height = mask.len() / width.max(1);
    let mut component = vec![0usize; mask.len()];
    let mut count = 0;
    let mut stack = Vec::new();
    for start in 0..mask.len() {
        if mask[start] == 0 || component[start] != 0 {
            continue;
        }
        count += 1;
        component[start] = count;
        stack.push(start);
        while let Some(at) = stack.pop() {
            let (x, y) = (at % width, at / width);
            for ny in y.saturating_sub(1)..(y + 2).min(height) {
                for nx in x.saturating_sub(1)..(x + 2).min(width) {
                    let n = ny * width + nx;
                    if mask[n] != 0 && component[n] == 0 {
                        component[n] = count;
                        stack.push(n);
                    }
                }
            }
        }
    }
    (component, count)
}

fn dilate_square(mask: &[u8], width: usize, r: usize) -> Vec<u8> {
    let height = mask.len() / width.max(1);
    let mut rows = vec![0u8; mask.len()];
    for y in 0..height {
        for x in 0..width {
            let (a, b) = (x.saturating_sub(r), (x + r).min(width - 1));
            rows[y * width + x] =
                u8::from(mask[y * width + a..=y * width + b].iter().any(|&v| v != 0));
        }
    }
    let mut out = vec![0u8; mask.len()];
    for y in 0..height {
        let (a, b) = (y.saturating_sub(r), (y + r).min(height - 1));
        for x in 0..width {
            out[y * width + x] = u8::from((a..=b).any(|yy| rows[yy * width + x] != 0));
        }
    }
    out
}

pub fn evaluate(
    truth: &CocoFile,
    predicted: &CocoFile,
    overlaps: Option<&OverlapTruth>,
) -> Result<Report, EvalError> {
    let truth_occ = occurrences(truth)?;
    let pred_occ = occurrences(predicted)?;
    let truth_names: HashSet<&str> = truth.images.iter().map(|i| i.file_name.as_str()).collect();
    let unmatched_images = predicted
        .images
        .iter()
        .filter(|i| !truth_names.contains(i.file_name.as_str()))
        .count();

    // Association: which truth annotations each prediction covers.
    let mut truth_by_image: HashMap<&str, Vec<&Occurrence>> = HashMap::new();
    for g in &truth_occ {
        truth_by_image.entry(g.image.as_str()).or_default().push(g);
    }
    let mut cover: HashMap<i64, Vec<i64>> = HashMap::new();
    for p in &pred_occ {
        let covered: Vec<i64> = truth_by_image
            .get(p.image.as_str())
            .into_iter()
            .flatten()
            .filter(|g| covers(p, g))
            .map(|g| g.id)
            .collect();
        cover.insert(p.id, covered);
    }
    let truth_defect: HashMap<i64, Option<i64>> =
        truth_occ.iter().map(|g| (g.id, g.defect)).collect();
    let truth_image: HashMap<i64, &str> =
        truth_occ.iter().map(|g| (g.id, g.image.as_str())).collect();
    let empty = Vec::new();
    let cov = |p: i64| cover.get(&p).unwrap_or(&empty);

    // Pairwise.
    let truth_pairs: HashSet<(i64, i64)> = match &truth.defect_pairs {
        Some(pairs) => pairs.iter().map(|&(a, b)| pair(a, b)).collect(),
        None => {
            let mut pairs = HashSet::new();
            for members in chains_of(&truth_occ).values() {
                for (i, &a) in members.iter().enumerate() {
                    for &b in &members[i + 1..] {
                        if truth_image[&a] != truth_image[&b] {
                            pairs.insert(pair(a, b));
                        }
                    }
                }
            }
            pairs
        }
    };
    let pairwise = predicted.defect_matches.as_ref().map(|matches| {
        let mut tp = 0;
        let mut recalled = HashSet::new();
        for &(p, q, _) in matches {
            let mut hit = false;
            for &g in cov(p) {
                for &h in cov(q) {
                    let (dg, dh) = (truth_defect[&g], truth_defect[&h]);
                    if dg.is_some() && dg == dh {
                        hit = true;
                    }
                    if truth_pairs.contains(&pair(g, h)) {
                        recalled.insert(pair(g, h));
                    }
                }
            }
            tp += usize::from(hit);
        }
        Score::new(tp, matches.len(), recalled.len(), truth_pairs.len())
    });

    // Chains: predicted chains largest first, each claims the truth chain it best covers.
    let mut truth_chains: Vec<(i64, HashSet<i64>)> = chains_of(&truth_occ)
        .into_iter()
        .filter(|(_, m)| m.len() >= 2)
        .map(|(d, m)| (d, m.into_iter().collect()))
        .collect();
    let n_truth_chains = truth_chains.len();
    let mut pred_chains: Vec<(i64, Vec<i64>)> = chains_of(&pred_occ)
        .into_iter()
        .filter(|(_, m)| m.len() >= 2)
        .collect();
    pred_chains.sort_by(|a, b| b.1.len().cmp(&a.1.len()).then(a.0.cmp(&b.0)));
    let mut chain_tp = 0;
    for (_, members) in &pred_chains {
        let covered: HashSet<i64> = members
            .iter()
            .flat_map(|&p| cov(p).iter().copied())
            .collect();
        let best = truth_chains
            .iter()
            .enumerate()
            .map(|(i, (_, c))| (i, c.intersection(&covered).count(), c.len()))
            .filter(|&(_, inter, len)| inter >= 2 && 2 * inter >= len)
            .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)));
        if let Some((i, _, _)) = best {
            truth_chains.remove(i);
            chain_tp += 1;
        }
    }
    let chains = Score::new(chain_tp, pred_chains.len(), chain_tp, n_truth_chains);

    // Detection per class.
    let ious = pixel_iou(truth, predicted)?;
    let mut detection = BTreeMap::new();
    let classes: HashSet<&str> = truth_occ
        .iter()
        .chain(&pred_occ)
        .map(|o| o.class.as_str())
        .collect();
    for class in classes {
        let preds: Vec<&Occurrence> = pred_occ.iter().filter(|o| o.class == class).collect();
        let truths: Vec<&Occurrence> = truth_occ.iter().filter(|o| o.class == class).collect();
        let tp = preds.iter().filter(|p| !cov(p.id).is_empty()).count();
        let covered: HashSet<i64> = preds
            .iter()
            .flat_map(|p| cov(p.id).iter().copied())
            .collect();
        let instances = Score::new(tp, preds.len(), covered.len(), truths.len());
        let (inter, union) = ious.get(class).copied().unwrap_or((0, 0));
        let iou = if union == 0 {
            0.0
        } else {
            inter as f64 / union as f64
        };
        detection.insert(
            class.to_string(),
            ClassScore {
                iou,
                f1: instances.f1(),
                instances,
            },
        );
    }

    // Retrieval.
    let retrieval = match (overlaps, &predicted.overlaps) {
        (Some(t), Some(found)) => {
            let names: HashMap<i64, &str> = predicted
                .images
                .iter()
                .map(|i| (i.id, i.file_name.as_str()))
                .collect();
            Some(overlap_score(
                t,
                found
                    .iter()
                    .filter_map(|(a, b)| Some((*names.get(a)?, *names.get(b)?))),
            ))
        }
        _ => None,
    };

    Ok(Report {
        pairwise,
        chains,
        detection,
        retrieval,
        unmatched_images,
    })
}

impl Report {
    /// The table `trestle eval` prints.
    pub fn table(&self) -> String {
        let mut out =
            String::from("| metric | precision | recall | F1 | counts |\n|---|---|---|---|---|\n");
        let row = |name: &str, s: &Score| {
            format!(
                "| {name} | {:.3} | {:.3} | {:.3} | {} TP of {} predicted; {} of {} truth recalled |\n",
                s.precision, s.recall, s.f1(), s.true_positives, s.predicted, s.recalled, s.truth
            )
        };
        match &self.pairwise {
            Some(s) => out.push_str(&row("pairwise", s)),
            None => {
                out.push_str("| pairwise | – | – | – | no defect_matches in the prediction |\n")
            }
        }
        out.push_str(&row("chains", &self.chains));
        if let Some(s) = &self.retrieval {
            out.push_str(&row("retrieval", s));
        }
        for (class, c) in &self.detection {
            out.push_str(&row(
                &format!("detection {class} (IoU {:.3})", c.iou),
                &c.instances,
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::coco::{CocoAnnotation, CocoCategory, CocoImage, Segmentation};

    /// A file of `n` 20×20 images; `anns` = (annotation id, image index, square x, defect id).
    fn file(n: usize, anns: &[(i64, usize, u32, Option<i64>)]) -> CocoFile {
        let images = (0..n)
            .map(|i| CocoImage {
                id: i as i64 + 1,
                file_name: format!("img{i}.jpg"),
                width: 20,
                height: 20,
            })
            .collect();
        let annotations = anns
            .iter()
            .map(|&(id, image, x, defect)| {
                let mut m = Mask::new(20, 20).unwrap();
                for yy in 5..9 {
                    for xx in x..x + 4 {
                        m.set(xx, yy);
                    }
                }
                CocoAnnotation {
                    id,
                    image_id: image as i64 + 1,
                    category_id: 1,
                    bbox: None,
                    segmentation: Segmentation::Rle {
                        size: [20, 20],
                        counts: m.to_rle(),
                    },
                    defect_id: defect,
                    score: None,
                    iscrowd: 0,
                }
            })
            .collect();
        CocoFile {
            images,
            categories: vec![CocoCategory {
                id: 1,
                name: "crack".into(),
            }],
            annotations,
            ..CocoFile::default()
        }
    }

    #[test]
    fn association_needs_overlap_of_dilated_masks() {
        let truth = file(1, &[(1, 0, 2, Some(1))]);
        // 2 px apart: the dilated masks share more than 30 % of the smaller one.
        let near = file(1, &[(10, 0, 8, None)]);
        let far = file(1, &[(10, 0, 15, None)]);
        let r = evaluate(&truth, &near, None).unwrap();
        assert_eq!(r.detection["crack"].instances.true_positives, 1);
        let r = evaluate(&truth, &far, None).unwrap();
        assert_eq!(r.detection["crack"].instances.true_positives, 0);
    }

    #[test]
    fn paper_fig1_pairwise_below_chain() {
        // One crack seen in 4 photos; the matcher links them as a path A-B, B-C, C-D.
        let truth = file(
            4,
            &[
                (1, 0, 2, Some(7)),
                (2, 1, 2, Some(7)),
                (3, 2, 2, Some(7)),
                (4, 3, 2, Some(7)),
            ],
        );
        let mut pred = file(
            4,
            &[
                (11, 0, 2, Some(1)),
                (12, 1, 2, Some(1)),
                (13, 2, 2, Some(1)),
                (14, 3, 2, Some(1)),
            ],
        );
        pred.defect_matches = Some(vec![(11, 12, 30.0), (12, 13, 25.0), (13, 14, 40.0)]);
        let r = evaluate(&truth, &pred, None).unwrap();
        let pw = r.pairwise.unwrap();
        assert_eq!((pw.precision, pw.recall), (1.0, 0.5), "3 of 6 truth pairs");
        assert_eq!((r.chains.precision, r.chains.recall), (1.0, 1.0));
    }

    #[test]
    fn defect_pairs_limit_the_truth_pairs() {
        let mut truth = file(
            3,
            &[(1, 0, 2, Some(7)), (2, 1, 2, Some(7)), (3, 2, 2, Some(7))],
        );
        truth.defect_pairs = Some(vec![(1, 2), (2, 3)]);
        let mut pred = file(3, &[(11, 0, 2, Some(1)), (12, 1, 2, Some(1))]);
        pred.defect_matches = Some(vec![(11, 12, 10.0)]);
        let pw = evaluate(&truth, &pred, None).unwrap().pairwise.unwrap();
        assert_eq!((pw.truth, pw.recalled), (2, 1));
    }

    #[test]
    fn split_chain_counts_once() {
        let truth = file(
            4,
            &[
                (1, 0, 2, Some(7)),
                (2, 1, 2, Some(7)),
                (3, 2, 2, Some(7)),
                (4, 3, 2, Some(7)),
            ],
        );
        let pred = file(
            4,
            &[
                (11, 0, 2, Some(1)),
                (12, 1, 2, Some(1)),
                (13, 2, 2, Some(2)),
                (14, 3, 2, Some(2)),
            ],
        );
        let r = evaluate(&truth, &pred, None).unwrap();
        assert_eq!(
            (r.chains.true_positives, r.chains.predicted, r.chains.truth),
            (1, 2, 1)
        );
        assert_eq!((r.chains.precision, r.chains.recall), (0.5, 1.0));
    }

    #[test]
    fn merged_chain_claims_one_truth_chain() {
        let truth = file(
            4,
            &[
                (1, 0, 2, Some(7)),
                (2, 1, 2, Some(7)),
                (3, 2, 12, Some(8)),
                (4, 3, 12, Some(8)),
            ],
        );
        let pred = file(
            4,
            &[
                (11, 0, 2, Some(1)),
                (12, 1, 2, Some(1)),
                (13, 2, 12, Some(1)),
                (14, 3, 12, Some(1)),
            ],
        );
        let r = evaluate(&truth, &pred, None).unwrap();
        assert_eq!((r.chains.precision, r.chains.recall), (1.0, 0.5));
    }

    #[test]
    fn a_chain_covering_less_than_half_is_wrong() {
        let truth = file(
            5,
            &[
                (1, 0, 2, Some(7)),
                (2, 1, 2, Some(7)),
                (3, 2, 2, Some(7)),
                (4, 3, 2, Some(7)),
                (5, 4, 2, Some(7)),
            ],
        );
        let pred = file(5, &[(11, 0, 2, Some(1)), (12, 1, 2, Some(1))]);
        let r = evaluate(&truth, &pred, None).unwrap();
        assert_eq!(r.chains.true_positives, 0, "2 of 5 is under half");
    }

    #[test]
    fn unmatched_prediction_is_a_false_positive() {
        let truth = file(2, &[(1, 0, 2, Some(7)), (2, 1, 2, Some(7))]);
        // The second prediction sits where no truth is.
        let mut pred = file(2, &[(11, 0, 2, Some(1)), (12, 1, 14, Some(1))]);
        pred.defect_matches = Some(vec![(11, 12, 20.0)]);
        let r = evaluate(&truth, &pred, None).unwrap();
        let pw = r.pairwise.unwrap();
        assert_eq!((pw.true_positives, pw.recalled), (0, 0));
        assert_eq!(r.chains.true_positives, 0);
        assert_eq!(r.detection["crack"].instances.precision, 0.5);
    }

    #[test]
    fn retrieval_by_file_name() {
        let truth = file(3, &[]);
        let mut pred = file(3, &[]);
        pred.overlaps = Some(vec![(1, 2), (1, 3)]);
        let overlaps = OverlapTruth {
            pairs: vec![
                OverlapPair {
                    a: "img1.jpg".into(),
                    b: "img0.jpg".into(),
                    overlap: 0.6,
                },
                OverlapPair {
                    a: "img1.jpg".into(),
                    b: "img2.jpg".into(),
                    overlap: 0.6,
                },
            ],
        };
        let s = evaluate(&truth, &pred, Some(&overlaps))
            .unwrap()
            .retrieval
            .unwrap();
        assert_eq!((s.precision, s.recall), (0.5, 0.5));
    }

    #[test]
    fn pixel_iou() {
        let truth = file(1, &[(1, 0, 2, None)]);
        let pred = file(1, &[(11, 0, 4, None)]);
        let r = evaluate(&truth, &pred, None).unwrap();
        // 4x4 squares offset by 2: 8 shared of 24.
        assert!((r.detection["crack"].iou - 8.0 / 24.0).abs() < 1e-12);
    }
}

#[cfg(test)]
mod crack_count_tests {
    use super::CrackCounts;

    /// A 60×12 label with one crack along row 2 broken by a 3 px gap (one crack, 32 labelled
    /// pixels), and a second crack along row 10 from x = 28 (32 pixels).
    fn label() -> Vec<u8> {
        let mut t = vec![0u8; 720];
        for x in (0..10).chain(13..35) {
            t[2 * 60 + x] = 1;
        }
        for x in 28..60 {
            t[10 * 60 + x] = 1;
        }
        t
    }

    #[test]
    fn a_broken_label_line_is_one_crack_and_pieces_are_counted() {
        let t = label();
        // Two pieces on the first crack, one detection spanning both cracks, one off both.
        let a = [1u8; 5];
        let b = [1u8; 5];
        let span = vec![1u8; 12 * 9];
        let off = [1u8; 2];
        let mut c = CrackCounts::default();
        c.add(
            &t,
            60,
            &[
                ([0, 2, 5, 1], &a),
                ([15, 3, 5, 1], &b),
                ([24, 2, 12, 9], &span),
                ([0, 11, 2, 1], &off),
            ],
        );
        assert_eq!(c.labelled, 2);
        assert_eq!(c.detections, 4);
        assert_eq!(c.found, 2);
        assert_eq!(c.split, 1, "the first crack came in three pieces");
        assert_eq!(c.merged, 1);
        assert_eq!(c.unlabelled, 1);
        assert_eq!(c.pieces, 4);
        assert!((c.per_labelled() - 2.0).abs() < 1e-12);
        assert!((c.pieces_per_found() - 2.0).abs() < 1e-12);
        assert_eq!(c.photos_missed, 0);
        // A 6 px gap is still one crack, a 7 px gap two (each side at least 30 pixels).
        let line = |gap: usize| {
            let mut t = vec![0u8; 720];
            for x in (0..30).chain(30 + gap..60) {
                t[2 * 60 + x] = 1;
            }
            t
        };
        let mut c = CrackCounts::default();
        c.add(&line(6), 60, &[]);
        assert_eq!((c.labelled, c.found, c.photos_missed), (1, 0, 1));
        let mut c = CrackCounts::default();
        c.add(&line(7), 60, &[]);
        // 30 and 23 labelled pixels: only the first is a labelled crack.
        assert_eq!(c.labelled, 1);
        // Under 30 labelled pixels is no labelled crack, and a detection on it is on none.
        let mut t = vec![0u8; 720];
        for x in 0..29 {
            t[2 * 60 + x] = 1;
        }
        let mut c = CrackCounts::default();
        c.add(&t, 60, &[([0, 2, 5, 1], &a)]);
        assert_eq!((c.labelled, c.unlabelled, c.photos_missed), (0, 1, 0));
    }
}
