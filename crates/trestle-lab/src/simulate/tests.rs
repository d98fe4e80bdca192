use super::*;
use trestle_core::coco::Mask;

fn small(mode: Mode, dir: &Path) -> Options {
    Options {
        mode,
        out: dir.to_path_buf(),
        photos: 6,
        seed: 7,
        width: 320,
        height: 240,
        forward_overlap: 0.7,
        side_overlap: 0.6,
        years: 2,
        min_overlap: 0.15,
        source: vec![],
        source_root: PathBuf::new(),
        source_mm_per_px: 1.0,
        layout: Layout::Grid,
        passes: 1,
    }
}

#[test]
fn uav_survey_has_consistent_truth() {
    let dir = tempfile::tempdir().unwrap();
    let summary = run(&small(Mode::Uav, dir.path())).unwrap();
    assert_eq!(summary.photos, 6);
    let truth: CocoFile =
        serde_json::from_slice(&std::fs::read(dir.path().join("truth.json")).unwrap()).unwrap();
    assert_eq!(truth.images.len(), 6);
    for img in &truth.images {
        let photo = image::open(dir.path().join("photos").join(&img.file_name)).unwrap();
        assert_eq!((photo.width(), photo.height()), (320, 240));
    }
    // Every annotation's mask decodes at its image's size, and its bbox agrees.
    for a in &truth.annotations {
        let img = &truth.images[(a.image_id - 1) as usize];
        let m = Mask::from_segmentation(&a.segmentation, img.width, img.height).unwrap();
        let b = m.bbox().unwrap();
        assert_eq!(
            a.bbox.unwrap(),
            [b[0] as f64, b[1] as f64, b[2] as f64, b[3] as f64]
        );
    }
    // 70 % forward overlap: neighbours along a flight line overlap.
    let overlaps: OverlapTruth =
        serde_json::from_slice(&std::fs::read(dir.path().join("overlaps.json")).unwrap()).unwrap();
    assert!(overlaps
        .pairs
        .iter()
        .any(|p| p.a == "uav_0001.jpg" && p.b == "uav_0002.jpg" && p.overlap > 0.5));
    // The same seed gives the same survey.
    let again = tempfile::tempdir().unwrap();
    assert_eq!(run(&small(Mode::Uav, again.path())).unwrap(), summary);
    assert_eq!(
        std::fs::read(dir.path().join("truth.json")).unwrap(),
        std::fs::read(again.path().join("truth.json")).unwrap()
    );
}

#[test]
fn manual_survey_spans_years() {
    let dir = tempfile::tempdir().unwrap();
    let summary = run(&small(Mode::Manual, dir.path())).unwrap();
    assert_eq!(summary.photos, 6);
    let plan: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("surveys.json")).unwrap()).unwrap();
    assert_eq!(plan["surveys"].as_array().unwrap().len(), 2);
    assert_eq!(plan["surveys"][1]["captured_on"], "2025-06-11");
}

/// How much darker the photo is under its crack annotations than elsewhere (grey levels).
fn crack_contrast(dir: &Path) -> Vec<f64> {
    let truth: CocoFile =
        serde_json::from_slice(&std::fs::read(dir.join("truth.json")).unwrap()).unwrap();
    let mut out = Vec::new();
    for img in &truth.images {
        let photo = image::open(dir.join("photos").join(&img.file_name))
            .unwrap()
            .to_luma8();
        let mean_all = photo.pixels().map(|p| f64::from(p[0])).sum::<f64>()
            / f64::from(img.width * img.height);
        for a in truth
            .annotations
            .iter()
            .filter(|a| a.image_id == img.id && a.category_id == CRACK)
        {
            let m = Mask::from_segmentation(&a.segmentation, img.width, img.height).unwrap();
            let (mut sum, mut n) = (0.0, 0.0);
            for (i, &v) in m.data.iter().enumerate() {
                if v != 0 {
                    sum += f64::from(photo.as_raw()[i]);
                    n += 1.0;
                }
            }
            out.push(mean_all - sum / n);
        }
    }
    out
}

/// `n` source photos `w`×`h`: grey concrete with one dark crack each, its mask beside it.
fn source_photos(n: u32, w: u32, h: u32) -> tempfile::TempDir {
    let src = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(src.path().join("img")).unwrap();
    std::fs::create_dir_all(src.path().join("masks")).unwrap();
    for k in 0..n {
        let row = 20 + (7 * k) % (h - 40);
        let photo = image::RgbImage::from_fn(w, h, |x, y| {
            let v = 150 + ((x * 7 + y * 13 + k) % 23) as u8;
            if y.abs_diff(row) <= 1 && (20..w - 20).contains(&x) {
                image::Rgb([40, 40, 40])
            } else {
                image::Rgb([v, v, v])
            }
        });
        let mask = image::GrayImage::from_fn(w, h, |x, y| {
            image::Luma([if y.abs_diff(row) <= 1 && (20..w - 20).contains(&x) {
                255
            } else {
                0
            }])
        });
        photo
            .save(src.path().join(format!("img/s{k}.png")))
            .unwrap();
        mask.save(src.path().join(format!("masks/s{k}.png")))
            .unwrap();
    }
    src
}

#[test]
fn a_wall_from_source_photos_keeps_their_cracks() {
    let src = source_photos(12, 160, 120);
    let dir = tempfile::tempdir().unwrap();
    let mut opts = small(Mode::Uav, dir.path());
    opts.source = vec![src.path().to_path_buf()];
    let summary = run(&opts).unwrap();
    assert!(
        summary.annotations > 0 && summary.defect_pairs > 0,
        "{summary:?}"
    );
    let plan: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("surveys.json")).unwrap()).unwrap();
    assert_eq!(plan["source"]["photos_found"], 12);
    // Every crack annotation lies on dark crack pixels of its photo.
    let contrast = crack_contrast(dir.path());
    assert!(!contrast.is_empty());
    assert!(
        contrast.iter().all(|&c| c > 40.0),
        "crack masks off the cracks: {contrast:?}"
    );
}

#[test]
fn passes_over_photos_laid_as_shot_link_their_cracks_across_years() {
    let src = source_photos(2, 500, 400);
    let dir = tempfile::tempdir().unwrap();
    let mut opts = small(Mode::Uav, dir.path());
    opts.source = vec![src.path().to_path_buf()];
    opts.layout = Layout::Native;
    opts.passes = 2;
    let summary = run(&opts).unwrap();
    let plan: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("surveys.json")).unwrap()).unwrap();
    // Nothing resized: the wall keeps the sources' own scale.
    assert_eq!(plan["source"]["scale"], 1.0);
    assert_eq!(plan["mm_per_px"], 1.0);
    let surveys = plan["surveys"].as_array().unwrap();
    assert_eq!(surveys.len(), 2);
    assert_eq!(surveys[0]["captured_on"], "2024-05-01");
    assert_eq!(surveys[1]["captured_on"], "2025-05-01");
    // A 500×400 photo under a 320×240 footprint: 3×3 shots at 0.7 / 0.6 overlap in pass 1;
    // 1.25x closer (256×192) in pass 2: 5×4.
    let counts: Vec<usize> = surveys
        .iter()
        .map(|s| s["photos"].as_array().unwrap().len())
        .collect();
    assert_eq!(counts, [2 * 9, 2 * 20], "{summary:?}");
    let truth: CocoFile =
        serde_json::from_slice(&std::fs::read(dir.path().join("truth.json")).unwrap()).unwrap();
    let pass_of = |image_id: i64| {
        let name = &truth.images[image_id as usize - 1].file_name;
        name.split('_').next().unwrap().to_string()
    };
    let by_id: HashMap<i64, &CocoAnnotation> =
        truth.annotations.iter().map(|a| (a.id, a)).collect();
    // The same crack links photos of the two passes: defect pairs across the years.
    let across = truth
        .defect_pairs
        .as_ref()
        .unwrap()
        .iter()
        .filter(|(a, b)| pass_of(by_id[a].image_id) != pass_of(by_id[b].image_id))
        .count();
    assert!(across > 0, "no defect pair across the passes: {summary:?}");
    let cracks: BTreeSet<i64> = truth
        .annotations
        .iter()
        .filter(|a| a.category_id == CRACK)
        .filter_map(|a| a.defect_id)
        .collect();
    assert_eq!(cracks.len(), 2, "one crack per source photo");
    // Every crack annotation lies on dark crack pixels of its photo.
    let contrast = crack_contrast(dir.path());
    assert!(contrast.iter().all(|&c| c > 40.0), "{contrast:?}");
    // A grid wall cannot take passes, nor a hand-held survey a native wall.
    opts.layout = Layout::Grid;
    assert!(run(&opts).is_err());
    opts.layout = Layout::Native;
    opts.passes = 1;
    opts.mode = Mode::Manual;
    assert!(run(&opts).is_err());
}

#[test]
fn a_wall_from_uav75_keeps_its_cracks() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/uav75");
    if !data.exists() {
        eprintln!("skipping: {} is absent", data.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut opts = small(Mode::Manual, dir.path());
    opts.source = vec![data];
    opts.width = 640;
    opts.height = 480;
    let summary = run(&opts).unwrap();
    assert!(summary.annotations > 0, "{summary:?}");
    // Real cracks are thin and their labels line-wise: most masks sit on darker pixels.
    let contrast = crack_contrast(dir.path());
    let darker = contrast.iter().filter(|&&c| c > 5.0).count();
    assert!(
        darker * 10 >= contrast.len() * 8,
        "crack masks off the cracks: {contrast:?}"
    );
}
