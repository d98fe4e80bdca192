//! The paper's metrics, made exact (ARCHITECTURE.md): truth association, pairwise and chain
//! precision/recall, detection IoU/F1 per class, and retrieval of overlapping pairs.

mod pixels;
#[cfg(test)]
mod tests;

use std::collections::{BTreeMap, HashMap, HashSet};

use serde::{Deserialize, Serialize};

pub use pixels::*;
use trestle_core::coco::{CocoFile, Mask, MaskCrop, MaskError};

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

/// True overlapping image pairs, as `trestle-lab simulate` writes them (`overlaps.json`).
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
    let mut by_image: HashMap<&str, Vec<(&CocoFile, &trestle_core::coco::CocoAnnotation)>> =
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
    /// The table `trestle-lab eval` prints.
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
