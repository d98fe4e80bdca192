//! Replays the cargo fuzz corpus and every crasher found so far (`fuzz/corpus/<target>/`,
//! `fuzz/regressions/<target>/`) through the fuzz targets' own checks (`fuzz/checks.rs`), so a
//! parser bug that fuzzing once found cannot come back. Fuzzing itself is `cargo fuzz run`
//! (docs/reliability.md); this runs in `make test`.

#[path = "../../fuzz/checks.rs"]
mod checks;

use std::path::PathBuf;

/// Feeds every file of the target's corpus and regressions to `check`; how many there were.
fn replay(target: &str, check: fn(&[u8])) -> usize {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz");
    let mut n = 0;
    for dir in ["corpus", "regressions"] {
        let Ok(entries) = std::fs::read_dir(root.join(dir).join(target)) else {
            continue;
        };
        let mut files: Vec<PathBuf> = entries.flatten().map(|e| e.path()).collect();
        files.sort();
        for file in files {
            let bytes = std::fs::read(&file).unwrap();
            let caught = std::panic::catch_unwind(|| check(&bytes));
            assert!(caught.is_ok(), "{} fails its check", file.display());
            n += 1;
        }
    }
    n
}

#[test]
fn coco_rle_corpus() {
    let n = replay("coco_rle", checks::coco_rle);
    assert!(n >= 4, "the corpus is there ({n} inputs)");
}

#[test]
fn exif_corpus() {
    let n = replay("exif", checks::exif);
    assert!(n >= 3, "the corpus is there ({n} inputs)");
}

#[test]
fn upload_corpus() {
    let n = replay("upload", checks::upload);
    assert!(n >= 4, "the corpus is there ({n} inputs)");
}

#[test]
fn coco_import_corpus() {
    let n = replay("coco_import", checks::coco_import);
    assert!(n >= 2, "the corpus is there ({n} inputs)");
}
