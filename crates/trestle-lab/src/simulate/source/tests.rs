use super::*;
use rand::SeedableRng;

fn source(name: &str, shade: u8, crack_row: Option<u32>) -> SourcePhoto {
    let image = RgbImage::from_fn(100, 80, |_, y| {
        if crack_row == Some(y) {
            image::Rgb([0, 0, 0])
        } else {
            image::Rgb([shade, shade, shade])
        }
    });
    let cracks = GrayImage::from_fn(100, 80, |x, y| {
        image::Luma([if crack_row == Some(y) && (10..90).contains(&x) {
            255
        } else {
            0
        }])
    });
    SourcePhoto {
        name: name.into(),
        image,
        cracks,
        covered: None,
    }
}

#[test]
fn cells_blend_and_cracks_become_instances() {
    let sources = vec![
        source("a", 180, Some(40)),
        source("b", 210, None),
        source("c", 180, Some(20)),
        source("d", 210, Some(60)),
    ];
    let mut rng = StdRng::seed_from_u64(3);
    let c = compose(sources, 200, 200, &mut rng).unwrap();
    assert_eq!(c.sources_used, 4);
    assert_eq!(c.image.dimensions(), (200, 200));
    // Three cracked sources: three instances, each labelled on dark pixels.
    let ids: std::collections::BTreeSet<u16> =
        c.labels.iter().copied().filter(|&l| l > 0).collect();
    assert_eq!(ids, (1..=3).collect());
    // Crack pixels are dark, but for those in a seam, where a neighbour's wall blends in.
    let (mut dark, mut all) = (0, 0);
    for (i, &l) in c.labels.iter().enumerate() {
        if l > 0 {
            all += 1;
            let v = c.image.get_pixel(i as u32 % 200, i as u32 / 200)[0];
            dark += usize::from(v < 160);
        }
    }
    assert!(
        dark * 10 >= all * 9,
        "{dark} of {all} crack pixels are dark"
    );
    // A seam blends: somewhere between two cells of shades 180 and 210 a pixel is between.
    assert!(c.image.pixels().any(|p| p[0] > 185 && p[0] < 205));
    let cells = crack_cells(&c.labels, 200);
    assert_eq!(cells.len(), 3);
    assert!(cells.iter().all(|c| c.len() >= 10));
}

#[test]
fn a_packed_wall_keeps_each_photo_whole_and_at_its_scale() {
    let mut sources = vec![
        source("a", 180, Some(40)),
        source("b", 210, None),
        source("c", 150, Some(20)),
    ];
    // b's left half is transparent (no pixels there): it gets the ground.
    sources[1].covered = Some(GrayImage::from_fn(100, 80, |x, _| {
        image::Luma([if x < 50 { 0 } else { 255 }])
    }));
    let c = pack(sources, 50).unwrap();
    assert_eq!(c.sources_used, 3);
    assert_eq!(c.pieces.len(), 3);
    // Each piece is the 100×80 source, uncropped, inside the wall and apart from the others.
    for (i, p) in c.pieces.iter().enumerate() {
        assert_eq!((p[2], p[3]), (100, 80));
        assert!(p[0] >= 50 && p[1] >= 50);
        assert!(p[0] + p[2] + 50 <= c.image.width() && p[1] + p[3] + 50 <= c.image.height());
        for q in &c.pieces[i + 1..] {
            let apart = p[0] + p[2] <= q[0]
                || q[0] + q[2] <= p[0]
                || p[1] + p[3] <= q[1]
                || q[1] + q[3] <= p[1];
            assert!(apart, "{p:?} overlaps {q:?}");
        }
    }
    // Source pixels land unchanged: the crack row of each cracked photo is black, at its
    // own row, and labelled; the ground between pieces carries no crack.
    let shades: Vec<u8> = c
        .pieces
        .iter()
        .map(|p| c.image.get_pixel(p[0] + 60, p[1] + 5)[0])
        .collect();
    let mut sorted = shades.clone();
    sorted.sort_unstable();
    assert_eq!(sorted, [150, 180, 210]);
    for (p, shade) in c.pieces.iter().zip(&shades) {
        let row = match shade {
            180 => Some(40),
            150 => Some(20),
            _ => None,
        };
        if let Some(r) = row {
            assert_eq!(c.image.get_pixel(p[0] + 50, p[1] + r)[0], 0);
            assert!(c.label(p[0] + 50, p[1] + r) > 0);
            assert_eq!(c.label(p[0] + 5, p[1] + r), 0, "the mask starts at x = 10");
        }
    }
    let ids: std::collections::BTreeSet<u16> =
        c.labels.iter().copied().filter(|&l| l > 0).collect();
    assert_eq!(ids.len(), 2);
    assert_eq!(c.label(10, 10), 0);
    // The ground is the mean of the pixels shown, and b's transparent half is ground.
    let b = c.pieces[shades.iter().position(|&s| s == 210).unwrap()];
    let ground = c.image.get_pixel(10, 10)[0];
    assert!((160..=185).contains(&ground), "ground {ground}");
    assert_eq!(c.image.get_pixel(b[0] + 10, b[1] + 10)[0], ground);
    assert!(!c.shows_photo(f64::from(b[0] + 10), f64::from(b[1] + 10)));
    assert!(c.shows_photo(f64::from(b[0] + 60), f64::from(b[1] + 10)));
    assert!(!c.shows_photo(10.0, 10.0) && !c.shows_photo(-1.0, 5.0));
}

#[test]
fn finds_mask_twins_in_sibling_folders() {
    let dir = tempfile::tempdir().unwrap();
    for (img, lab) in [("train_img", "train_lab"), ("image", "masks_png_derived")] {
        std::fs::create_dir_all(dir.path().join("set").join(img)).unwrap();
        std::fs::create_dir_all(dir.path().join("set").join(lab)).unwrap();
    }
    let s = source("x", 120, Some(10));
    s.image
        .save(dir.path().join("set/train_img/p1.jpg"))
        .unwrap();
    s.cracks
        .save(dir.path().join("set/train_lab/p1.png"))
        .unwrap();
    s.image.save(dir.path().join("set/image/p2.jpg")).unwrap();
    // p3 has no mask: not a source.
    s.image.save(dir.path().join("set/image/p3.jpg")).unwrap();
    s.cracks
        .save(dir.path().join("set/masks_png_derived/p2.png"))
        .unwrap();
    let found = find(&[dir.path().to_path_buf()], Path::new("")).unwrap();
    let names: Vec<String> = found
        .iter()
        .map(|(p, _)| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["p2.jpg", "p1.jpg"]);
    let loaded = load(&found[1].0, &found[1].1).unwrap();
    assert_eq!(
        loaded.cracks.pixels().filter(|p| p[0] == 255).count(),
        80,
        "the mask's crack row survives the load"
    );
    let empty = tempfile::tempdir().unwrap();
    assert!(find(&[empty.path().to_path_buf()], Path::new("")).is_err());

    // A .json list names the same photos relative to a root, and only those.
    let list = empty.path().join("held-out.json");
    std::fs::write(
        &list,
        r#"{"b": {"crack": "red==255", "pairs": [["set/image/p2.jpg", "set/masks_png_derived/p2.png"]]}}"#,
    )
    .unwrap();
    let listed = find(std::slice::from_ref(&list), dir.path()).unwrap();
    assert_eq!(listed, vec![found[0].clone()]);
    // A listed file that is missing is an error, not a smaller wall.
    std::fs::write(
        &list,
        r#"{"b": {"crack": "red==255", "pairs": [["set/image/p9.jpg", "set/masks_png_derived/p9.png"]]}}"#,
    )
    .unwrap();
    let err = find(std::slice::from_ref(&list), dir.path()).unwrap_err();
    assert!(err.to_string().contains("p9.jpg"), "{err}");
}
