//! What a bench runs on: a folder made by `trestle-lab simulate`, a survey made from a list of
//! truly overlapping real photo pairs (`--pairs`), photos with known cameras (`--cameras`), or
//! a survey simulated on the spot (kept under `--work` for the next run).

use std::path::{Path, PathBuf};

use crate::simulate::{Layout, Mode, Options};

/// The bench's input options, as given on the command line.
pub struct Given {
    pub input: Option<PathBuf>,
    pub cameras: Option<PathBuf>,
    pub pairs: Option<PathBuf>,
    pub mode: Mode,
    pub photos: usize,
    pub seed: u64,
    pub source: Vec<PathBuf>,
    pub source_root: PathBuf,
}

/// The folder the bench reads (photos/, truth.json, overlaps.json, surveys.json), made under
/// `work` where it is not given.
pub fn prepare(given: Given, work: &Path) -> anyhow::Result<PathBuf> {
    Ok(match (given.input, given.cameras) {
        (Some(dir), _) => dir,
        (None, None) if given.pairs.is_some() => {
            let list = given.pairs.unwrap_or_default();
            let name = list
                .file_stem()
                .map_or("pairs".into(), |n| n.to_string_lossy().into_owned());
            let dir = work.join(format!("pairs-{name}"));
            std::fs::create_dir_all(&dir)?;
            let (photos, defects, overlaps) =
                super::pairs::prepare(&list, &given.source_root, &dir)?;
            eprintln!(
                "bench: {photos} photos from {}, {defects} cracks seen twice or more, {overlaps} true overlaps",
                list.display()
            );
            dir
        }
        (None, Some(root)) => {
            let name = root
                .file_name()
                .map_or("cameras".into(), |n| n.to_string_lossy().into_owned());
            let dir = work.join(format!("cameras-{name}"));
            std::fs::create_dir_all(&dir)?;
            let (photos, pairs) = super::cameras::prepare(&root, &dir, 0.15)?;
            eprintln!(
                "bench: {photos} photos from {}, {pairs} true overlaps from their cameras",
                root.display()
            );
            dir
        }
        (None, None) => {
            let dir = work.join(format!(
                "sim-{}{}-{}-{}",
                serde_json::to_value(given.mode)?.as_str().unwrap_or("uav"),
                if given.source.is_empty() { "" } else { "-real" },
                given.photos,
                given.seed
            ));
            if !dir.join("truth.json").exists() {
                let options = Options {
                    mode: given.mode,
                    out: dir.clone(),
                    photos: given.photos,
                    seed: given.seed,
                    width: 2000,
                    height: 1500,
                    forward_overlap: 0.7,
                    side_overlap: 0.6,
                    years: 3,
                    min_overlap: 0.15,
                    source: given.source,
                    source_root: given.source_root,
                    source_mm_per_px: 1.0,
                    layout: Layout::Grid,
                    passes: 1,
                };
                crate::simulate::run(&options)?;
            }
            dir
        }
    })
}

/// The demo's survey: `photos` simulated drone photos of a cracked wall under `work`, made on
/// the first run and kept.
pub fn demo_survey(work: &Path, photos: usize, seed: u64) -> anyhow::Result<PathBuf> {
    let input = work.join(format!("uav-{photos}-{seed}"));
    if !input.join("truth.json").exists() {
        eprintln!(
            "demo: simulating {photos} drone photos of a cracked wall into {}",
            input.display()
        );
        crate::simulate::run(&Options {
            mode: Mode::Uav,
            out: input.clone(),
            photos,
            seed,
            width: 1600,
            height: 1200,
            forward_overlap: 0.7,
            side_overlap: 0.6,
            years: 1,
            min_overlap: 0.15,
            source: vec![],
            source_root: PathBuf::new(),
            source_mm_per_px: 1.0,
            layout: Layout::Grid,
            passes: 1,
        })?;
    }
    Ok(input)
}
