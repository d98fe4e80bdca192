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

#[test]
fn a_ruler_pass_reads_a_side_and_an_optional_gate() {
    let pass = |s: &str| s.parse::<RulerPass>();
    assert_eq!(pass("0").unwrap(), RulerPass::default());
    assert_eq!(pass("2048").unwrap().max_side, Some(2048));
    let gated = pass("2048@0.5:0.1").unwrap();
    assert_eq!(
        gated.gate,
        Some(Gate {
            scale: 0.5,
            threshold: 0.1
        })
    );
    assert_eq!(gated.to_string(), "2048, gate 0.5 / 0.1");
    assert_eq!(pass("0").unwrap().to_string(), "native");
    for bad in ["", "big", "2048@0.5", "2048@1.5:0.1", "2048@0.5:2", "-1"] {
        assert!(pass(bad).is_err(), "{bad:?} was read");
    }
}
