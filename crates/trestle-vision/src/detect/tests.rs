use super::*;

#[test]
fn tiles_cover_the_side_and_overlap() {
    assert_eq!(starts(300, 512, 64), vec![0]);
    assert_eq!(starts(512, 512, 64), vec![0]);
    let s = starts(4000, 512, 64);
    assert_eq!(*s.first().unwrap(), 0);
    assert_eq!(*s.last().unwrap(), 4000 - 512);
    for pair in s.windows(2) {
        assert!(pair[1] - pair[0] <= 512 - 64, "{s:?}");
    }
    assert_eq!(mirror(-1, 10), 1);
    assert_eq!(mirror(10, 10), 8);
    assert_eq!(mirror(5, 1), 0);
}

#[test]
fn a_line_measures_its_length_and_width() {
    // A 3-px-wide horizontal bar, 40 px long.
    let (w, h) = (40u32, 5u32);
    let mut crop = vec![0u8; (w * h) as usize];
    for y in 1..4 {
        for x in 0..w {
            crop[(y * w + x) as usize] = 1;
        }
    }
    let (length, width) = skeleton_measure(&crop, w, h).unwrap();
    assert!((34.0..=40.0).contains(&length), "{length}");
    assert!((2.5..=3.5).contains(&width), "{width}");
    // A 1-px diagonal of 20 pixels: length 19·√2.
    let mut diag = vec![0u8; 400];
    for i in 0..20 {
        diag[i * 20 + i] = 1;
    }
    let (length, width) = skeleton_measure(&diag, 20, 20).unwrap();
    assert!(
        (length - 19.0 * std::f64::consts::SQRT_2).abs() < 1.5,
        "{length}"
    );
    assert_eq!(width, 1.0);
}

#[test]
fn regions_are_split_measured_and_small_ones_dropped() {
    let (w, h) = (60u32, 30u32);
    let mut binary = vec![0u8; (w * h) as usize];
    let mut prob = vec![0.1f32; (w * h) as usize];
    for x in 5..45 {
        binary[(10 * w + x) as usize] = 1;
        prob[(10 * w + x) as usize] = 0.9;
    }
    // A 2×2 speck, under the minimum area.
    for (x, y) in [(50, 20), (51, 20), (50, 21), (51, 21)] {
        binary[(y * w + x) as usize] = 1;
    }
    let found = regions(&binary, w, h, &prob, "crack", 10).unwrap();
    assert_eq!(found.len(), 1);
    let f = &found[0];
    assert_eq!(f.bbox, [5, 10, 40, 1]);
    assert_eq!(f.area, 40);
    assert!((f.score - 0.9).abs() < 1e-6);
    assert!((f.length_px - 39.0).abs() < 1.01, "{}", f.length_px);
    let mask = coco::Mask::from_rle([h, w], &f.rle).unwrap();
    assert_eq!(mask.area(), 40);
    assert!(mask.get(5, 10) && mask.get(44, 10) && !mask.get(45, 10));
    assert!(!f.polygons.is_empty() && f.polygons[0].len() >= 6);
}

#[test]
fn short_detections_are_dropped_after_joining_not_before() {
    // Two 30 px pieces of one horizontal crack, 6 px apart, and a 12 px speck of texture.
    let (w, h) = (120u32, 40u32);
    let mut map = vec![0.05f32; (w * h) as usize];
    for x in (10..40).chain(46..76) {
        map[(10 * w + x) as usize] = 0.9;
    }
    for x in 90..102 {
        map[(30 * w + x) as usize] = 0.9;
    }
    let probabilities = Probabilities {
        width: w,
        height: h,
        maps: vec![map],
    };
    let crack = |join_gap: Option<f64>, min_length: Option<f64>| Reported {
        index: 1,
        class: "crack".into(),
        threshold: 0.5,
        continue_threshold: None,
        join_gap,
        branch_gap: None,
        min_length,
    };
    let lengths = |r: Reported| -> Vec<f64> {
        let mut l: Vec<f64> = found_in(&probabilities, &[r], 5)
            .unwrap()
            .iter()
            .map(|f| f.length_px.round())
            .collect();
        l.sort_by(f64::total_cmp);
        l
    };
    assert_eq!(lengths(crack(None, None)).len(), 3);
    assert_eq!(lengths(crack(Some(10.0), None)).len(), 2);
    // Each piece is under 40 px; joined, one detection of both skeletons (58 px), which is kept.
    let kept = lengths(crack(Some(10.0), Some(40.0)));
    assert_eq!(kept.len(), 1, "{kept:?}");
    assert!(kept[0] >= 50.0, "{kept:?}");
    // Without joining every piece is too short.
    assert!(lengths(crack(None, Some(40.0))).is_empty());
    // The speck alone goes at 20 px.
    assert_eq!(lengths(crack(Some(10.0), Some(20.0))).len(), 1);
    assert_eq!(lengths(crack(Some(10.0), Some(10.0))).len(), 2);
}
