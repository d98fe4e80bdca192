//! Which photos overlap, the matching policy: retrieval (a visual vocabulary, bags of words
//! with TF-IDF weights, and the fusion that ranks candidate photo pairs), the closure of the
//! overlap graph (`closure`) and the placement of photos by their verified homographies
//! (`placement`). The stored rows hold the truth; everything here is rebuilt from them.

pub mod bow;
pub mod closure;
pub mod placement;
pub mod vocabulary;

use std::collections::HashSet;

/// What the ranking knows of a photo.
#[derive(Debug, Clone)]
pub struct Photo {
    pub id: i64,
    pub survey_id: i64,
    /// Capture time (EXIF) or upload order: sorts a survey into its sequence.
    pub order: (Option<String>, i64),
    pub gps: Option<(f64, f64)>,
    pub s_sift: Option<f64>,
    pub s_cnn: Option<f64>,
    /// S_CNN of the best window of one photo against the other whole (either way).
    pub s_zoom: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
pub struct Ranking {
    pub top_k: usize,
    pub alpha: f64,
    pub min_score: f64,
    pub sequence_neighbours: usize,
    pub gps_radius_m: f64,
    /// The nearest photos by GPS, whatever their distance.
    pub gps_nearest: usize,
    /// The best photos by S_zoom, besides the top k.
    pub zoom_top_k: usize,
}

/// Fused score S = a·S_SIFT + (1 - a)·S_CNN, using whichever exists when one is missing.
pub fn fused(s_sift: Option<f64>, s_cnn: Option<f64>, alpha: f64) -> Option<f64> {
    match (s_sift, s_cnn) {
        (Some(a), Some(b)) => Some(alpha * a + (1.0 - alpha) * b),
        (a, b) => a.or(b),
    }
}

/// Mean and standard deviation of one score over the photos ranked.
struct Spread {
    mean: f64,
    sd: f64,
}

impl Spread {
    fn of(values: impl Iterator<Item = f64>) -> Self {
        let v: Vec<f64> = values.collect();
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            sd: var.sqrt(),
        }
    }

    fn standard(&self, v: f64) -> f64 {
        if self.sd > 1e-12 {
            (v - self.mean) / self.sd
        } else {
            0.0
        }
    }
}

fn metres((lat1, lon1): (f64, f64), (lat2, lon2): (f64, f64)) -> f64 {
    let (p1, p2) = (lat1.to_radians(), lat2.to_radians());
    let (dp, dl) = ((lat2 - lat1).to_radians(), (lon2 - lon1).to_radians());
    let a = (dp / 2.0).sin().powi(2) + p1.cos() * p2.cos() * (dl / 2.0).sin().powi(2);
    6_371_000.0 * 2.0 * a.sqrt().asin()
}

/// The candidates of `me` among `others`, in the order worth trying: its capture-sequence
/// neighbours in the same survey (nearest first), photos taken nearby (nearest first), then the
/// top-k by fused score (best first; each score standardised over `others` first, and the raw
/// fused score must reach `min_score`), then the best `zoom_top_k` by S_zoom: a close-up of a
/// part of `me`, or a photo `me` shows a part of, whose bag of words and whole descriptor
/// differ from `me`'s. Without any score (no vocabulary, no CNN) every photo is a candidate.
pub fn candidates(me: &Photo, others: &[Photo], survey: &[Photo], r: &Ranking) -> Vec<i64> {
    if others
        .iter()
        .all(|o| fused(o.s_sift, o.s_cnn, r.alpha).is_none())
    {
        return others.iter().map(|o| o.id).collect();
    }
    let allowed: HashSet<i64> = others.iter().map(|o| o.id).collect();
    let mut out: Vec<i64> = Vec::new();
    let push = |id: i64, out: &mut Vec<i64>| {
        if allowed.contains(&id) && !out.contains(&id) {
            out.push(id);
        }
    };
    let mut sequence: Vec<&Photo> = survey
        .iter()
        .filter(|p| p.survey_id == me.survey_id)
        .collect();
    sequence.sort_by(|a, b| a.order.cmp(&b.order));
    if let Some(pos) = sequence.iter().position(|p| p.id == me.id) {
        for step in 1..=r.sequence_neighbours {
            if let Some(before) = pos.checked_sub(step) {
                push(sequence[before].id, &mut out);
            }
            if let Some(after) = sequence.get(pos + step) {
                push(after.id, &mut out);
            }
        }
    }
    if let Some(here) = me.gps {
        let mut by_distance: Vec<(f64, i64)> = others
            .iter()
            .filter_map(|o| o.gps.map(|g| (metres(here, g), o.id)))
            .collect();
        by_distance.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (i, &(d, id)) in by_distance.iter().enumerate() {
            if i < r.gps_nearest || (r.gps_radius_m > 0.0 && d <= r.gps_radius_m) {
                push(id, &mut out);
            }
        }
    }
    // Ranked by the fusion of standardised scores: S_SIFT and S_CNN spread very differently
    // (here about 0.3 against 0.05), so raw weights would not mean what `alpha` says.
    let (sift, cnn) = (
        Spread::of(others.iter().filter_map(|o| o.s_sift)),
        Spread::of(others.iter().filter_map(|o| o.s_cnn)),
    );
    let mut scored: Vec<(f64, i64)> = others
        .iter()
        .filter(|o| fused(o.s_sift, o.s_cnn, r.alpha).is_some_and(|s| s >= r.min_score))
        .filter_map(|o| {
            fused(
                o.s_sift.map(|v| sift.standard(v)),
                o.s_cnn.map(|v| cnn.standard(v)),
                r.alpha,
            )
            .map(|s| (s, o.id))
        })
        .collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    for &(_, id) in scored.iter().take(r.top_k) {
        push(id, &mut out);
    }
    let mut zoomed: Vec<(f64, i64)> = others
        .iter()
        .filter_map(|o| o.s_zoom.map(|s| (s, o.id)))
        .collect();
    zoomed.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    for &(_, id) in zoomed.iter().take(r.zoom_top_k) {
        push(id, &mut out);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn photo(id: i64, s: Option<f64>) -> Photo {
        Photo {
            id,
            survey_id: 1,
            order: (None, id),
            gps: None,
            s_sift: s,
            s_cnn: None,
            s_zoom: None,
        }
    }

    #[test]
    fn top_k_plus_sequence_neighbours() {
        let r = Ranking {
            top_k: 2,
            alpha: 1.0,
            min_score: 0.1,
            sequence_neighbours: 1,
            gps_radius_m: 0.0,
            gps_nearest: 0,
            zoom_top_k: 0,
        };
        let me = photo(5, None);
        let others = vec![
            photo(1, Some(0.9)),
            photo(2, Some(0.05)),
            photo(3, Some(0.5)),
            photo(4, Some(0.2)),
            photo(6, Some(0.0)),
        ];
        let mut survey = others.clone();
        survey.push(me.clone());
        // 4 and 6 as neighbours of 5 in the sequence, first; then 1 and 3 by score; 2 is under
        // the minimum.
        assert_eq!(candidates(&me, &others, &survey, &r), vec![4, 6, 1, 3]);
    }

    #[test]
    fn fusion_weighs_standardised_scores() {
        let r = Ranking {
            top_k: 1,
            alpha: 0.5,
            min_score: 0.0,
            sequence_neighbours: 0,
            gps_radius_m: 0.0,
            gps_nearest: 0,
            zoom_top_k: 0,
        };
        let with = |id, sift, cnn| Photo {
            s_sift: Some(sift),
            s_cnn: Some(cnn),
            ..photo(id, None)
        };
        // SIFT spreads widely and CNN narrowly. Photo 1 is a little ahead by SIFT, photo 2 far
        // ahead by CNN relative to its spread: with equal weights, 2 wins. Raw scores would pick 1.
        let others = vec![
            with(1, 0.60, 0.80),
            with(2, 0.55, 0.90),
            with(3, 0.10, 0.80),
            with(4, 0.05, 0.81),
        ];
        assert_eq!(candidates(&photo(9, None), &others, &[], &r), vec![2]);
        let sift_only = Ranking { alpha: 1.0, ..r };
        assert_eq!(
            candidates(&photo(9, None), &others, &[], &sift_only),
            vec![1]
        );
    }

    #[test]
    fn without_scores_everything_is_a_candidate() {
        let r = Ranking {
            top_k: 1,
            alpha: 0.5,
            min_score: 0.0,
            sequence_neighbours: 0,
            gps_radius_m: 0.0,
            gps_nearest: 0,
            zoom_top_k: 0,
        };
        let others = vec![photo(1, None), photo(2, None)];
        assert_eq!(
            candidates(&photo(3, None), &others, &others, &r),
            vec![1, 2]
        );
        assert_eq!(fused(Some(0.4), Some(0.8), 0.5), Some(0.6000000000000001));
    }

    #[test]
    fn gps_neighbours() {
        let r = Ranking {
            top_k: 0,
            alpha: 1.0,
            min_score: 0.0,
            sequence_neighbours: 0,
            gps_radius_m: 20.0,
            gps_nearest: 0,
            zoom_top_k: 0,
        };
        let mut me = photo(9, Some(0.0));
        me.gps = Some((47.0, 8.0));
        let mut near = photo(1, Some(0.0));
        near.gps = Some((47.0001, 8.0));
        let mut far = photo(2, Some(0.0));
        far.gps = Some((47.01, 8.0));
        assert_eq!(
            candidates(&me, &[near.clone(), far.clone()], &[], &r),
            vec![1]
        );
        let nearest = Ranking {
            gps_radius_m: 0.0,
            gps_nearest: 1,
            ..r
        };
        assert_eq!(candidates(&me, &[far, near], &[], &nearest), vec![1]);
    }

    #[test]
    fn a_close_up_comes_in_by_its_best_window() {
        let r = Ranking {
            top_k: 1,
            alpha: 0.5,
            min_score: 0.0,
            sequence_neighbours: 0,
            gps_radius_m: 0.0,
            gps_nearest: 0,
            zoom_top_k: 1,
        };
        let with = |id, s, zoom| Photo {
            s_sift: Some(s),
            s_cnn: Some(s),
            s_zoom: Some(zoom),
            ..photo(id, None)
        };
        let me = photo(9, None);
        // 1 is best whole; 3, a close-up of a part of 9, is worst whole and best by a window.
        let others = vec![with(1, 0.6, 0.5), with(2, 0.4, 0.45), with(3, 0.1, 0.8)];
        assert_eq!(candidates(&me, &others, &[], &r), vec![1, 3]);
        let off = Ranking { zoom_top_k: 0, ..r };
        assert_eq!(candidates(&me, &others, &[], &off), vec![1]);
    }
}
