use super::*;

#[test]
fn ap50_is_the_voc_all_point_area() {
    // Image 0: one truth, found by the best prediction; a second prediction misses.
    // Image 1: two truths, one found.
    let ious = vec![vec![vec![0.8], vec![0.3]], vec![vec![0.6, 0.1]]];
    let predictions = [(0.9, 0, 0), (0.8, 0, 1), (0.7, 1, 0)];
    let ap = ap50(&predictions, &ious, 3);
    assert!(
        (ap - (1.0 / 3.0 + (1.0 / 3.0) * (2.0 / 3.0))).abs() < 1e-9,
        "{ap}"
    );
    // The same truth found twice counts once.
    let twice = vec![vec![vec![0.9], vec![0.8]]];
    assert!((ap50(&[(0.9, 0, 0), (0.8, 0, 1)], &twice, 1) - 1.0).abs() < 1e-9);
    assert_eq!(ap50(&[], &[], 0), 0.0);
}
