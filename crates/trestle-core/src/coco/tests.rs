use super::*;

fn sample() -> Mask {
    let mut m = Mask::new(7, 5).unwrap();
    for (x, y) in [(1, 1), (2, 1), (2, 2), (3, 2), (6, 4), (0, 0)] {
        m.set(x, y);
    }
    m
}

#[test]
fn rle_of_a_crop_is_the_rle_of_the_full_mask() {
    let (w, h) = (23u32, 17u32);
    let mut full = Mask::new(w, h).unwrap();
    let [x0, y0, cw, ch] = [4u32, 3, 9, 11];
    let mut crop = vec![0u8; (cw * ch) as usize];
    for y in 0..ch {
        for x in 0..cw {
            if (x * 7 + y * 3) % 5 < 2 || (x == 0 && y == 0) {
                crop[(y * cw + x) as usize] = 1;
                full.set(x0 + x, y0 + y);
            }
        }
    }
    assert_eq!(rle_of_crop(w, h, [x0, y0, cw, ch], &crop), full.to_rle());
    // A crop flush with the corner and the far edges.
    let mut all = Mask::new(4, 3).unwrap();
    for y in 0..3 {
        for x in 0..4 {
            all.set(x, y);
        }
    }
    assert_eq!(rle_of_crop(4, 3, [0, 0, 4, 3], &[1; 12]), all.to_rle());
}

#[test]
fn rle_round_trips() {
    let m = sample();
    let rle = m.to_rle();
    assert_eq!(rle, "0150O10O<0", "as pycocotools.mask.encode writes it");
    assert_eq!(Mask::from_rle([5, 7], &rle).unwrap(), m);
    let empty = Mask::new(4, 3).unwrap();
    assert_eq!(Mask::from_rle([3, 4], &empty.to_rle()).unwrap(), empty);
}

#[test]
fn rle_matches_pycocotools() {
    // pycocotools.mask.encode of an h=3, w=4 Fortran array with ones at (row 1, col 1),
    // (row 1, col 2), (row 2, col 2): runs [4, 1, 2, 2, 3] -> b"41211" (deltas apply
    // from the fourth run on: 2-1 and 3-2 are both written as '1').
    let mut m = Mask::new(4, 3).unwrap();
    m.set(1, 1);
    m.set(2, 1);
    m.set(2, 2);
    assert_eq!(decode_counts(&m.to_rle()).unwrap(), vec![4, 1, 2, 2, 3]);
    assert_eq!(m.to_rle(), "41211");
    // A large first run needs several characters: 1000 zeros then 5 ones.
    assert_eq!(
        decode_counts(&encode_counts(&[1000, 5])).unwrap(),
        vec![1000, 5]
    );
    // A negative delta (a short run after a long one) round-trips.
    assert_eq!(
        decode_counts(&encode_counts(&[3, 50, 40, 2, 1])).unwrap(),
        vec![3, 50, 40, 2, 1]
    );
}

#[test]
fn bad_rle_is_an_error_not_a_panic() {
    assert!(
        Mask::from_rle([3, 4], "41").is_err(),
        "runs short of the mask"
    );
    assert!(Mask::from_rle([3, 4], "4\u{7f}").is_err());
    assert!(Mask::from_rle([3, 4], "99999999999999999").is_err());
    // 13 continued digits then a negative end: shifted past 64 bits (a fuzzing find).
    assert!(Mask::from_rle([80, 80], "PPPPPPPPPPPPPP@").is_err());
    assert!(matches!(
        Mask::new(100_000, 100_000),
        Err(MaskError::TooLarge(_))
    ));
    let seg = Segmentation::Rle {
        size: [3, 5],
        counts: "F".into(),
    };
    assert!(matches!(
        Mask::from_segmentation(&seg, 4, 3),
        Err(MaskError::SizeMismatch { .. })
    ));
}

#[test]
fn polygons_fill_pixel_centres() {
    let m = Mask::from_polygons(10, 10, &[vec![2.0, 2.0, 6.0, 2.0, 6.0, 5.0, 2.0, 5.0]]).unwrap();
    assert_eq!(m.area(), 12);
    assert_eq!(m.bbox(), Some([2, 2, 4, 3]));
    // Over the border by up to an image size: clipped, not a panic.
    let m = Mask::from_polygons(4, 4, &[vec![-3.0, -3.0, 7.0, -3.0, 7.0, 7.0]]).unwrap();
    assert!(m.area() > 0);
    // Further out, not an annotation of this image.
    assert!(matches!(
        Mask::from_polygons(4, 4, &[vec![-5.0, -5.0, 50.0, -5.0, 50.0, 50.0]]),
        Err(MaskError::PolygonOutside(..))
    ));
    assert!(Mask::from_polygons(4, 4, &[vec![1.0, 1.0]]).is_err());
}

#[test]
fn coco_file_parses_both_segmentations() {
    let text = r#"{"images": [{"id": 1, "file_name": "a.jpg", "width": 4, "height": 3}],
        "categories": [{"id": 1, "name": "crack"}],
        "annotations": [
          {"id": 10, "image_id": 1, "category_id": 1, "bbox": [1, 1, 2, 2], "segmentation": {"size": [3, 4], "counts": "41211"}, "defect_id": 7},
          {"id": 11, "image_id": 1, "category_id": 1, "segmentation": [[0, 0, 2, 0, 2, 2]]}],
        "defect_pairs": [[10, 11]]}"#;
    let f: CocoFile = serde_json::from_str(text).unwrap();
    assert_eq!(f.annotations[0].defect_id, Some(7));
    assert!(matches!(
        f.annotations[1].segmentation,
        Segmentation::Polygons(_)
    ));
    assert_eq!(f.defect_pairs, Some(vec![(10, 11)]));
}
