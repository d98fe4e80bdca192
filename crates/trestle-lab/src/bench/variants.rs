//! Bench variants: a name on `trestle-lab bench --variants` and the configuration it runs
//! (`colmap` is the peer, run beside them, not a configuration).

use trestle::config::Config;

/// The configuration a variant runs: `base` with the variant's settings changed.
pub fn configure(base: &Config, name: &str) -> anyhow::Result<Config> {
    let mut config = base.clone();
    match name {
        // The defaults; the distributed ones run as processes (bench::processes).
        "retrieval" | "load" | "postgres" | "postgres-2" | "postgres-kill" => {}
        "exhaustive" => {
            config.matching.retrieval.top_k = usize::MAX;
            config.matching.closure.max_pairs_per_photo = usize::MAX;
            config.matching.closure.max_pairs_per_hand_held_photo = usize::MAX;
            config.matching.closure.skip_placed_apart = false;
        }
        "no-skip" => config.matching.closure.skip_placed_apart = false,
        "no-guided" => config.matching.closure.guided = false,
        "one-way" => config.matching.retrieval.both_ways = false,
        "no-zoom" => config.matching.retrieval.zoom_top_k = 0,
        "full-resolution" => config.detection.full_resolution = true,
        "full-precision" => config.detection.full_precision = true,
        "int8" => config.detection.full_precision = false,
        "zoom-all" => config.matching.retrieval.zoom_all_surveys = true,
        "no-rectify" => config.matching.closure.rectify = false,
        "no-retry" => config.matching.closure.retry_predicted = false,
        "no-last-try" => config.matching.closure.last_tries = false,
        "k20" => {
            config.matching.retrieval.top_k = 20;
            config.matching.closure.max_pairs_per_photo = 20;
            config.matching.closure.max_pairs_per_hand_held_photo = 40;
        }
        "gps" => config.matching.retrieval.gps_radius_m = 2.5,
        "gps-nearest" => config.matching.retrieval.gps_nearest = 8,
        "sift" => config.matching.retrieval.alpha = 1.0,
        "cnn" => config.matching.retrieval.alpha = 0.0,
        "votes-only" => config.matching.verify.geometric = false,
        "no-alone" => config.matching.verify.agreement_alone = 2.0,
        "no-transitive" => config.matching.closure.transitive = false,
        "closure-any" => {
            config.matching.closure.transitive_min_overlap = 0.0;
            config.matching.closure.transitive_common = 1;
        }
        other => {
            let (key, value) = other.split_once('=').unwrap_or((other, ""));
            let number = value.parse::<f64>().ok().filter(|v| *v >= 0.0);
            match (key, number) {
                ("alpha", Some(a)) if a <= 1.0 => config.matching.retrieval.alpha = a,
                ("k", Some(k)) => {
                    config.matching.retrieval.top_k = k as usize;
                    config.matching.closure.max_pairs_per_photo = k as usize;
                    config.matching.closure.max_pairs_per_hand_held_photo = 2 * k as usize;
                }
                ("inliers", Some(n)) => config.matching.verify.min_inliers = n as _,
                ("alone", Some(a)) => config.matching.verify.agreement_alone = a,
                ("checks", Some(n)) if n >= 1.0 => {
                    config.matching.verify.flann_checks = n as _
                }
                ("budget", Some(n)) if n >= 0.0 => {
                    config.matching.closure.max_pairs_per_photo = n as usize;
                    config.matching.closure.max_pairs_per_hand_held_photo = n as usize;
                }
                ("guided-radius", Some(r)) if r > 0.0 => {
                    config.matching.closure.guided_radius_px = r
                }
                ("isolated", Some(n)) => config.matching.retrieval.isolated_top_k = n as usize,
                ("zoom", Some(n)) => config.matching.retrieval.zoom_top_k = n as usize,
                ("contrast", Some(c)) if c > 0.0 => {
                    config.matching.features.contrast_threshold = c
                }
                ("features", Some(n)) if n >= 1.0 => {
                    config.matching.features.max_features = n as _
                }
                ("closure", Some(o)) if o <= 1.0 => {
                    config.matching.closure.transitive_min_overlap = o
                }
                ("closure-overlap", Some(o)) if o <= 1.0 => {
                    config.matching.closure.transitive_min_overlap = o;
                    config.matching.closure.transitive_defects = false;
                }
                _ => anyhow::bail!(
                    "unknown variant {other:?} (colmap, retrieval, exhaustive, no-skip, no-guided, no-rectify, no-retry, no-last-try, k20, gps, gps-nearest, sift, cnn, alpha=A, k=K, inliers=N, checks=N, features=N, contrast=C, isolated=N, zoom=N, zoom-all, full-resolution, guided-radius=R, budget=N, closure=O, closure-overlap=O, votes-only, no-alone, alone=A, no-transitive, closure-any)"
                ),
            }
        }
    }
    Ok(config)
}
