use super::*;
use trestle_core::coco::{CocoAnnotation, CocoCategory, CocoImage, Segmentation};

/// A file of `n` 20×20 images; `anns` = (annotation id, image index, square x, defect id).
fn file(n: usize, anns: &[(i64, usize, u32, Option<i64>)]) -> CocoFile {
    let images = (0..n)
        .map(|i| CocoImage {
            id: i as i64 + 1,
            file_name: format!("img{i}.jpg"),
            width: 20,
            height: 20,
        })
        .collect();
    let annotations = anns
        .iter()
        .map(|&(id, image, x, defect)| {
            let mut m = Mask::new(20, 20).unwrap();
            for yy in 5..9 {
                for xx in x..x + 4 {
                    m.set(xx, yy);
                }
            }
            CocoAnnotation {
                id,
                image_id: image as i64 + 1,
                category_id: 1,
                bbox: None,
                segmentation: Segmentation::Rle {
                    size: [20, 20],
                    counts: m.to_rle(),
                },
                defect_id: defect,
                score: None,
                iscrowd: 0,
            }
        })
        .collect();
    CocoFile {
        images,
        categories: vec![CocoCategory {
            id: 1,
            name: "crack".into(),
        }],
        annotations,
        ..CocoFile::default()
    }
}

#[test]
fn association_needs_overlap_of_dilated_masks() {
    let truth = file(1, &[(1, 0, 2, Some(1))]);
    // 2 px apart: the dilated masks share more than 30 % of the smaller one.
    let near = file(1, &[(10, 0, 8, None)]);
    let far = file(1, &[(10, 0, 15, None)]);
    let r = evaluate(&truth, &near, None).unwrap();
    assert_eq!(r.detection["crack"].instances.true_positives, 1);
    let r = evaluate(&truth, &far, None).unwrap();
    assert_eq!(r.detection["crack"].instances.true_positives, 0);
}

#[test]
fn paper_fig1_pairwise_below_chain() {
    // One crack seen in 4 photos; the matcher links them as a path A-B, B-C, C-D.
    let truth = file(
        4,
        &[
            (1, 0, 2, Some(7)),
            (2, 1, 2, Some(7)),
            (3, 2, 2, Some(7)),
            (4, 3, 2, Some(7)),
        ],
    );
    let mut pred = file(
        4,
        &[
            (11, 0, 2, Some(1)),
            (12, 1, 2, Some(1)),
            (13, 2, 2, Some(1)),
            (14, 3, 2, Some(1)),
        ],
    );
    pred.defect_matches = Some(vec![(11, 12, 30.0), (12, 13, 25.0), (13, 14, 40.0)]);
    let r = evaluate(&truth, &pred, None).unwrap();
    let pw = r.pairwise.unwrap();
    assert_eq!((pw.precision, pw.recall), (1.0, 0.5), "3 of 6 truth pairs");
    assert_eq!((r.chains.precision, r.chains.recall), (1.0, 1.0));
}

#[test]
fn defect_pairs_limit_the_truth_pairs() {
    let mut truth = file(
        3,
        &[(1, 0, 2, Some(7)), (2, 1, 2, Some(7)), (3, 2, 2, Some(7))],
    );
    truth.defect_pairs = Some(vec![(1, 2), (2, 3)]);
    let mut pred = file(3, &[(11, 0, 2, Some(1)), (12, 1, 2, Some(1))]);
    pred.defect_matches = Some(vec![(11, 12, 10.0)]);
    let pw = evaluate(&truth, &pred, None).unwrap().pairwise.unwrap();
    assert_eq!((pw.truth, pw.recalled), (2, 1));
}

#[test]
fn split_chain_counts_once() {
    let truth = file(
        4,
        &[
            (1, 0, 2, Some(7)),
            (2, 1, 2, Some(7)),
            (3, 2, 2, Some(7)),
            (4, 3, 2, Some(7)),
        ],
    );
    let pred = file(
        4,
        &[
            (11, 0, 2, Some(1)),
            (12, 1, 2, Some(1)),
            (13, 2, 2, Some(2)),
            (14, 3, 2, Some(2)),
        ],
    );
    let r = evaluate(&truth, &pred, None).unwrap();
    assert_eq!(
        (r.chains.true_positives, r.chains.predicted, r.chains.truth),
        (1, 2, 1)
    );
    assert_eq!((r.chains.precision, r.chains.recall), (0.5, 1.0));
}

#[test]
fn merged_chain_claims_one_truth_chain() {
    let truth = file(
        4,
        &[
            (1, 0, 2, Some(7)),
            (2, 1, 2, Some(7)),
            (3, 2, 12, Some(8)),
            (4, 3, 12, Some(8)),
        ],
    );
    let pred = file(
        4,
        &[
            (11, 0, 2, Some(1)),
            (12, 1, 2, Some(1)),
            (13, 2, 12, Some(1)),
            (14, 3, 12, Some(1)),
        ],
    );
    let r = evaluate(&truth, &pred, None).unwrap();
    assert_eq!((r.chains.precision, r.chains.recall), (1.0, 0.5));
}

#[test]
fn a_chain_covering_less_than_half_is_wrong() {
    let truth = file(
        5,
        &[
            (1, 0, 2, Some(7)),
            (2, 1, 2, Some(7)),
            (3, 2, 2, Some(7)),
            (4, 3, 2, Some(7)),
            (5, 4, 2, Some(7)),
        ],
    );
    let pred = file(5, &[(11, 0, 2, Some(1)), (12, 1, 2, Some(1))]);
    let r = evaluate(&truth, &pred, None).unwrap();
    assert_eq!(r.chains.true_positives, 0, "2 of 5 is under half");
}

#[test]
fn unmatched_prediction_is_a_false_positive() {
    let truth = file(2, &[(1, 0, 2, Some(7)), (2, 1, 2, Some(7))]);
    // The second prediction sits where no truth is.
    let mut pred = file(2, &[(11, 0, 2, Some(1)), (12, 1, 14, Some(1))]);
    pred.defect_matches = Some(vec![(11, 12, 20.0)]);
    let r = evaluate(&truth, &pred, None).unwrap();
    let pw = r.pairwise.unwrap();
    assert_eq!((pw.true_positives, pw.recalled), (0, 0));
    assert_eq!(r.chains.true_positives, 0);
    assert_eq!(r.detection["crack"].instances.precision, 0.5);
}

#[test]
fn retrieval_by_file_name() {
    let truth = file(3, &[]);
    let mut pred = file(3, &[]);
    pred.overlaps = Some(vec![(1, 2), (1, 3)]);
    let overlaps = OverlapTruth {
        pairs: vec![
            OverlapPair {
                a: "img1.jpg".into(),
                b: "img0.jpg".into(),
                overlap: 0.6,
            },
            OverlapPair {
                a: "img1.jpg".into(),
                b: "img2.jpg".into(),
                overlap: 0.6,
            },
        ],
    };
    let s = evaluate(&truth, &pred, Some(&overlaps))
        .unwrap()
        .retrieval
        .unwrap();
    assert_eq!((s.precision, s.recall), (0.5, 0.5));
}

#[test]
fn pixel_iou() {
    let truth = file(1, &[(1, 0, 2, None)]);
    let pred = file(1, &[(11, 0, 4, None)]);
    let r = evaluate(&truth, &pred, None).unwrap();
    // 4x4 squares offset by 2: 8 shared of 24.
    assert!((r.detection["crack"].iou - 8.0 / 24.0).abs() < 1e-12);
}
