//! Detection scored pixel by pixel, pooled over a set (IoU, and precision and recall within
//! 2 px), and labelled cracks counted against the detections that lie on them.

use super::*;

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
pub(crate) fn components(mask: &[u8], width: usize) -> (Vec<usize>, usize) {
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

pub(crate) fn dilate_square(mask: &[u8], width: usize, r: usize) -> Vec<u8> {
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
