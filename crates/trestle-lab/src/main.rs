use std::path::PathBuf;

use clap::{Parser, Subcommand};

use trestle::config::Config;

#[derive(Parser)]
#[command(
    name = "trestle-lab",
    version,
    about = "Trestle's instruments: simulate surveys, run the service end to end and score it"
)]
struct Cli {
    /// TOML config file (layered: defaults < file < TRESTLE_* env < flags).
    #[arg(long, global = true, env = "TRESTLE_CONFIG")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate an inspection survey with exact truth (photos, truth.json, overlaps.json, surveys.json).
    Simulate {
        #[arg(long, value_enum, default_value = "uav")]
        mode: trestle_lab::simulate::Mode,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 150)]
        photos: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 2000)]
        width: u32,
        #[arg(long, default_value_t = 1500)]
        height: u32,
        /// UAV: overlap along a flight line.
        #[arg(long, default_value_t = 0.7)]
        forward_overlap: f64,
        /// UAV: overlap between flight lines.
        #[arg(long, default_value_t = 0.6)]
        side_overlap: f64,
        /// Manual: how many yearly surveys.
        #[arg(long, default_value_t = 3)]
        years: usize,
        /// Pairs sharing less of the smaller footprint are not true overlaps.
        #[arg(long, default_value_t = 0.15)]
        min_overlap: f64,
        /// Compose the wall from real photos with crack masks found under this folder (repeat
        /// for several), e.g. ../shared/data/uav75, or listed in this .json file (per set,
        /// `pairs` of photo and mask, as models/training/list_files.py writes them, e.g.
        /// models/crack-seg.test-sources.json); without it the wall is procedural.
        #[arg(long)]
        source: Vec<PathBuf>,
        /// What the paths of a .json --source list are relative to.
        #[arg(long, default_value = "../shared/data")]
        source_root: PathBuf,
        /// The source photos' own resolution, mm per pixel.
        #[arg(long, default_value_t = 1.0)]
        source_mm_per_px: f64,
        /// How --source photos are laid: `grid` (resized to cover square cells) or `native`
        /// (whole, at their own scale; UAV passes fly over each, and --photos is ignored).
        #[arg(long, value_enum, default_value = "grid")]
        layout: trestle_lab::simulate::Layout,
        /// UAV over a native layout: passes, one survey a year each (later ones 1.25x closer).
        #[arg(long, default_value_t = 1)]
        passes: usize,
    },
    /// Run the service end to end on a simulated survey and report timings and scores.
    Bench {
        /// A folder written by `trestle-lab simulate`; without it one is simulated into --work.
        #[arg(long)]
        input: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "uav")]
        mode: trestle_lab::simulate::Mode,
        #[arg(long, default_value_t = 150)]
        photos: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Simulate from real photos with crack masks under this folder or in this .json list
        /// (see `simulate --source`).
        #[arg(long)]
        source: Vec<PathBuf>,
        /// What the paths of a .json --source list are relative to.
        #[arg(long, default_value = "../shared/data")]
        source_root: PathBuf,
        /// Instead of a simulated survey, real photos with known cameras (scene folders of
        /// `images/` and `gt_dense_cameras/`, e.g. ../shared/data/strecha): true overlaps come
        /// from the cameras, so retrieval is scored on real photos.
        #[arg(long, conflicts_with_all = ["input", "source"])]
        cameras: Option<PathBuf>,
        /// Instead of a simulated survey, real labelled photos whose true overlaps are listed
        /// with their homographies (e.g. docs/bench/uav75-pairs.json, from
        /// models/training/uav75_pairs.py; photos relative to --source-root): truth cracks are
        /// the labels' cracks, one defect where two agree under a pair's homography.
        #[arg(long, conflicts_with_all = ["input", "source", "cameras"])]
        pairs: Option<PathBuf>,
        /// Scratch folder (service data dirs are wiped and rebuilt here).
        #[arg(long, default_value = "target/bench")]
        work: PathBuf,
        /// Comma-separated: colmap (the peer: COLMAP 3.8 on the same photos, CPU SIFT and
        /// exhaustive matching; needs `apt-get install colmap`), retrieval (the defaults),
        /// exhaustive (every pair), k20 (top_k 20, pair budgets 20 and 40 per photo),
        /// gps (plus photos taken within 2.5 m), gps-nearest (plus the 8 nearest by GPS),
        /// sift (S = S_SIFT), cnn (S = S_CNN), alpha=A (S = A·S_SIFT + (1-A)·S_CNN), k=K (top_k),
        /// inliers=N (min_inliers), checks=N (flann_checks: FLANN's search effort), features=N (max_features), contrast=C (contrast_threshold: SIFT's contrast threshold), isolated=N (isolated_top_k: how far retrieval reaches for a photo that verified no pair; 0 is off), no-guided (no second, guided try of pairs the placement predicts to overlap), one-way (retrieval from the new photo only, not also from the earlier photos that would now choose it), no-zoom (no candidates by S_zoom, the photos' windows against each other whole; zoom_top_k 0), zoom-all (S_zoom for every pair, not only those with a hand-held photo; zoom_all_surveys), zoom=N (zoom_top_k), full-resolution (detection.full_resolution: every model on every tile at full resolution, the reference path), full-precision (detection.full_precision, the default: quantized models replaced by their full-precision references), int8 (the quantized models themselves), guided-radius=R (guided_radius_px), budget=N (max_pairs_per_photo and max_pairs_per_hand_held_photo), no-rectify (no third try of a predicted pair, described from the other photo's view), no-retry (no second match of a pair that failed before anything predicted it, once the closure predicts it), no-last-try (no last match, on the quiet asset, of the pairs that failed under a prediction), no-skip (match every retrieval candidate, even those the
        /// verified homographies place apart), closure=O (the overlap the closure needs predicted), closure-overlap=O (the same, without
        /// also trying pairs predicted to bring defects together),
        /// votes-only (the paper's rule: votes from ratio-test matches, no geometric check),
        /// no-alone (a defect match needs min_votes keypoint votes, whatever its masks' agreement),
        /// alone=A (agreement_alone: the agreement under a homography that stands without votes),
        /// no-transitive (without closing the overlap graph), closure-any (closing it through
        /// every shared partner, predicted overlap or not), load (the defaults, with wrk on the
        /// read endpoints while the survey processes; needs `apt-get install wrk`).
        #[arg(long, default_value = "retrieval,exhaustive")]
        variants: String,
        /// Where the detections come from: `truth` (imported from the survey's truth, so
        /// matching is measured alone) or `model` (the bundled detection models run on every
        /// photo, as for an inspector's survey; the truth only scores them).
        #[arg(long, value_enum, default_value = "truth")]
        detection: trestle_lab::bench::Detections,
        /// Run every variant this many times, in turn (A, B, A, B, ...): the order photos and
        /// pairs finish in changes from run to run, and so do the scores; the report adds each
        /// variant's median and range.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=20))]
        runs: u32,
        /// The `load` variant: how long wrk runs, and with how many connections.
        #[arg(long, default_value_t = 30)]
        load_seconds: u64,
        #[arg(long, default_value_t = 32)]
        load_connections: u32,
        /// Markdown report; a .json beside it holds the figures.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Variants postgres, postgres-2, postgres-kill: their PostgreSQL database (emptied).
        #[arg(long)]
        store_url: Option<String>,
        /// The same variants' bucket, `s3://bucket/prefix?endpoint=...` (a prefix per run).
        #[arg(long)]
        blobs_url: Option<String>,
    },
    /// The detection model through the service's Rust path: the model card's test scores
    /// recomputed on its test files, time per 512×512 tile and per 12 MP photo, peak memory.
    BenchDetection {
        /// The real data root the test files are relative to.
        #[arg(long, default_value = "../shared/data")]
        data: PathBuf,
        /// The export's scores and test file list.
        #[arg(long, default_value = "models/crack-seg.scores.json")]
        scores: PathBuf,
        #[arg(long, default_value_t = 10)]
        tile_runs: usize,
        #[arg(long, default_value_t = 3)]
        photo_runs: usize,
        #[arg(long, default_value = "target/bench")]
        work: PathBuf,
        /// The ruler model's rendered test set (export_ruler.py --test-out), to score it too.
        #[arg(long)]
        rulers: Option<PathBuf>,
        #[arg(long, default_value = "models/ruler-seg.scores.json")]
        ruler_scores: PathBuf,
        /// Score only these of the export's test sets (comma-separated, e.g. `uav75`; default
        /// all): on a slow machine the 748 uavcrack tiles take a while.
        #[arg(long, value_delimiter = ',')]
        sets: Vec<String>,
        /// Score the rulers at each of these long sides (comma-separated; 0: native scale; with
        /// `@SCALE:THRESHOLD`, gated coarse to fine) instead of the manifest's own.
        #[arg(long, value_delimiter = ',')]
        ruler_max_side: Vec<trestle_lab::bench::detection::RulerPass>,
        /// Instead of the test bench: sweep the crack class's continue threshold and join gap on
        /// these labelled files (validation only: `models/crack-seg.validation.json`).
        #[arg(long)]
        sweep: Option<PathBuf>,
        /// Instead of the test bench: combine these `--sweep` reports (.json, comma-separated),
        /// one per held-out fold, and choose the setting over them (`joining::combine`).
        #[arg(long, value_delimiter = ',')]
        combine_sweeps: Vec<PathBuf>,
        /// Instead of the test bench: sweep the crack model's coarse-to-fine gate on these
        /// labelled photos larger than a tile (a list like `--sweep`'s, relative to `--data`;
        /// validation photos only for choosing), at each `--coarse-scale` and
        /// `--coarse-threshold`.
        #[arg(long)]
        gate_sweep: Option<PathBuf>,
        #[arg(long, value_delimiter = ',', default_value = "0.25,0.5")]
        coarse_scale: Vec<f32>,
        #[arg(long, value_delimiter = ',', default_value = "0.1,0.2,0.3")]
        coarse_threshold: Vec<f32>,
        /// Markdown report; a .json beside it holds the figures.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Simulate a small survey procedurally, run it through the service on --data-dir (kept, for
    /// the viewer) and print its chain metrics. Do not run it while a server uses the same data dir.
    Demo {
        #[arg(long, default_value = "data")]
        data_dir: PathBuf,
        #[arg(long, default_value_t = 24)]
        photos: usize,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Where the simulated photos are written.
        #[arg(long, default_value = "target/demo")]
        work: PathBuf,
    },
    /// Train the visual vocabulary (k-means on RootSIFT) from folders of photos.
    Vocab {
        /// Folders searched (recursively) for .jpg/.png photos.
        #[arg(long, required = true)]
        input: Vec<PathBuf>,
        #[arg(long, default_value_t = 1024)]
        words: usize,
        /// Descriptors taken from each photo.
        #[arg(long, default_value_t = 400)]
        per_image: usize,
        /// Photos used at most (chosen evenly).
        #[arg(long, default_value_t = 400)]
        max_images: usize,
        #[arg(long, default_value = "models/vocabulary.bin")]
        out: PathBuf,
    },
    /// Compare a prediction (an asset export) with the truth: pairwise, chain, detection and
    /// retrieval scores, as defined in ARCHITECTURE.md.
    Eval {
        /// Truth: COCO with defect ids (and optionally defect_pairs).
        #[arg(long)]
        truth: PathBuf,
        /// Prediction: the same shape (an asset export).
        #[arg(long)]
        predicted: PathBuf,
        /// True overlapping image pairs (`overlaps.json` from `trestle-lab simulate`).
        #[arg(long)]
        overlaps: Option<PathBuf>,
        /// Where to write the scores as JSON.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Simulate {
            mode,
            out,
            photos,
            seed,
            width,
            height,
            forward_overlap,
            side_overlap,
            years,
            min_overlap,
            source,
            source_root,
            source_mm_per_px,
            layout,
            passes,
        } => {
            let started = std::time::Instant::now();
            let options = trestle_lab::simulate::Options {
                mode,
                out,
                photos,
                seed,
                width,
                height,
                forward_overlap,
                side_overlap,
                years,
                min_overlap,
                source,
                source_root,
                source_mm_per_px,
                layout,
                passes,
            };
            let summary = trestle_lab::simulate::run(&options)?;
            println!("{}", serde_json::to_string(&summary)?);
            eprintln!(
                "simulated {} photos in {:.1} s into {}",
                summary.photos,
                started.elapsed().as_secs_f64(),
                options.out.display()
            );
            Ok(())
        }
        Command::Bench {
            input,
            mode,
            photos,
            seed,
            source,
            source_root,
            cameras,
            pairs,
            work,
            variants,
            detection,
            runs,
            load_seconds,
            load_connections,
            out,
            store_url,
            blobs_url,
        } => {
            log_warnings();
            let input = trestle_lab::bench::inputs::prepare(
                trestle_lab::bench::inputs::Given {
                    input,
                    cameras,
                    pairs,
                    mode,
                    photos,
                    seed,
                    source,
                    source_root,
                },
                &work,
            )?;
            let base = Config::load(cli.config.as_deref(), serde_json::json!({}))?;
            let mut list = Vec::new();
            let mut colmap = None;
            for name in variants.split(',').map(str::trim).filter(|v| !v.is_empty()) {
                if name == "colmap" {
                    colmap = Some(base.clone());
                    continue;
                }
                let config = trestle_lab::bench::variants::configure(&base, name)?;
                list.push((name.to_string(), config));
            }
            let mut shared = trestle_lab::bench::processes::Shared::new(store_url, blobs_url);
            shared.config_file = cli.config.clone();
            let options = trestle_lab::bench::BenchOptions {
                input,
                work,
                variants: list,
                detection,
                runs: runs as usize,
                colmap,
                load: trestle_lab::bench::load::LoadOptions {
                    seconds: load_seconds,
                    connections: load_connections,
                },
                shared,
            };
            let result = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?
                .block_on(trestle_lab::bench::run(&options))?;
            trestle_lab::bench::write_report(&result.markdown(), &result, out.as_deref())?;
            let errors = result.load_errors();
            anyhow::ensure!(
                errors == 0,
                "the load run had {errors} errors (see the report)"
            );
            Ok(())
        }
        Command::BenchDetection {
            data,
            scores,
            tile_runs,
            photo_runs,
            work,
            rulers,
            ruler_scores,
            sets,
            ruler_max_side,
            sweep,
            combine_sweeps,
            gate_sweep,
            coarse_scale,
            coarse_threshold,
            out,
        } => {
            use trestle_lab::bench::{detection, joining, write_report};
            if !combine_sweeps.is_empty() {
                let r = joining::combine(&combine_sweeps)?;
                return write_report(&r.markdown(), &r, out.as_deref());
            }
            let config = Config::load(cli.config.as_deref(), serde_json::json!({}))?;
            log_warnings();
            if !data.exists() {
                anyhow::bail!(
                    "{} does not exist: the test photos live there",
                    data.display()
                );
            }
            let options = detection::DetectionBenchOptions {
                data,
                models: config.models.dir.clone(),
                onnxruntime: config.models.onnxruntime.clone(),
                scores,
                tiling: trestle_vision::detect::Tiling {
                    tile: config.detection.tile,
                    overlap: config.detection.overlap,
                    full_resolution: config.detection.full_resolution,
                },
                tile_runs,
                photo_runs,
                work,
                rulers,
                ruler_scores,
                ruler_passes: ruler_max_side,
                load: config.detection.load_options(1),
                sets,
            };
            if let Some(files) = sweep {
                let r = detection::sweep(&options, &files)?;
                return write_report(&r.markdown(), &r, out.as_deref());
            }
            if let Some(survey) = gate_sweep {
                let r = detection::gate_sweep(&options, &survey, &coarse_scale, &coarse_threshold)?;
                return write_report(&r.markdown(), &r, out.as_deref());
            }
            let r = detection::run(&options)?;
            write_report(&r.markdown(), &r, out.as_deref())
        }
        Command::Demo {
            data_dir,
            photos,
            seed,
            work,
        } => {
            log_warnings();
            let input = trestle_lab::bench::inputs::demo_survey(&work, photos, seed)?;
            let mut config = Config::load(cli.config.as_deref(), serde_json::json!({}))?;
            config.data_dir = data_dir.clone();
            eprintln!("demo: uploading, importing the truth detections, matching (about a minute)");
            let (asset, report) = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?
                .block_on(trestle_lab::bench::demo(&input, config))?;
            print!("{}", report.table());
            println!(
                "\nAsset {asset} is in {}. Serve it (`make run`), open http://127.0.0.1:8080/ui/#/assets/{asset} and paste the key in {}.",
                data_dir.display(),
                data_dir.join("admin.key").display()
            );
            Ok(())
        }
        Command::Vocab {
            input,
            words,
            per_image,
            max_images,
            out,
        } => {
            let started = std::time::Instant::now();
            let (vocabulary, chosen) =
                trestle_lab::vocab::build(&input, words, per_image, max_images)?;
            vocabulary.save(&out)?;
            println!(
                "{} words from {} photos in {:.0} s -> {}",
                vocabulary.len(),
                chosen,
                started.elapsed().as_secs_f64(),
                out.display()
            );
            Ok(())
        }
        Command::Eval {
            truth,
            predicted,
            overlaps,
            out,
        } => {
            let truth: trestle_core::coco::CocoFile = read_json(&truth)?;
            let predicted: trestle_core::coco::CocoFile = read_json(&predicted)?;
            let overlaps: Option<trestle_lab::eval::OverlapTruth> =
                overlaps.as_deref().map(read_json).transpose()?;
            let report = trestle_lab::eval::evaluate(&truth, &predicted, overlaps.as_ref())?;
            print!("{}", report.table());
            if let Some(out) = out {
                std::fs::write(&out, serde_json::to_string_pretty(&report)?)?;
            }
            Ok(())
        }
    }
}

/// The service's log at `warn`: an instrument's output is its report.
fn log_warnings() {
    trestle::init_logging(&Config {
        log_level: "warn".into(),
        ..Config::default()
    });
}
