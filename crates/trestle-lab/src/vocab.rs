//! `trestle-lab vocab`: the visual vocabulary (k-means on RootSIFT) built from folders of
//! photos, evenly sampled.

use std::path::{Path, PathBuf};

use trestle::overlaps::vocabulary::Vocabulary;

/// Trains `words` words on at most `max_images` photos of `input` (every n-th, by name),
/// `per_image` descriptors each; returns the vocabulary and how many photos it saw.
pub fn build(
    input: &[PathBuf],
    words: usize,
    per_image: usize,
    max_images: usize,
) -> anyhow::Result<(Vocabulary, usize)> {
    let mut photos = Vec::new();
    for dir in input {
        collect_photos(dir, &mut photos)?;
    }
    photos.sort();
    let step = (photos.len() / max_images.max(1)).max(1);
    let chosen: Vec<PathBuf> = photos.into_iter().step_by(step).take(max_images).collect();
    let vocabulary = Vocabulary::train(&chosen, words, per_image)?;
    Ok((vocabulary, chosen.len()))
}

fn collect_photos(dir: &Path, out: &mut Vec<PathBuf>) -> anyhow::Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))? {
        let path = entry?.path();
        if path.is_dir() {
            collect_photos(&path, out)?;
        } else if path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
        {
            out.push(path);
        }
    }
    Ok(())
}
