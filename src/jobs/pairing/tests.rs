use super::*;
use crate::overlaps::closure::Edge;
use crate::store::blobs::LocalFile;
use trestle_lab::simulate::camera::{Camera, View};
use trestle_lab::simulate::render;
use trestle_lab::simulate::surface::Scene;
use trestle_vision::features::extract;
use trestle_vision::geometry::{apply, mul, Mat3};

/// These photos are described at OpenCV's contrast threshold: at the service's lower
/// default the 90-degree pair has enough keypoints to verify plainly, and the tries after
/// the first would show nothing.
fn cfg() -> MatchingConfig {
    let mut cfg = MatchingConfig::default();
    cfg.features.contrast_threshold = 0.04;
    cfg
}

fn photo(wall: &image::RgbImage, dir: &std::path::Path, id: i64, cam: &Camera) -> PairedPhoto {
    let path = dir.join(format!("{id}.jpg"));
    render::shoot(wall, cam, &path);
    let features = extract(&path, cfg().features(), |_, _| true).unwrap();
    PairedPhoto {
        features: features.encode(),
        defects: vec![],
        photo: Ok(LocalFile::at(path)),
        utilities: vec![],
    }
}

fn candidate(id: i64, photo: PairedPhoto) -> Candidate {
    Candidate {
        scores: Scores::unscored(id),
        photo,
    }
}

/// Photo 1 from 45 degrees on one side, 2 head on, 3 from 45 degrees on the other side
/// (at `far` from the spot): 1 and 3 are 90 degrees apart, beyond SIFT's descriptors.
fn three_views(dir: &std::path::Path, far: f64) -> (PairedPhoto, Candidate, Candidate, [Mat3; 2]) {
    let wall = Scene::generate(3000, 2000, 4, 1, 5).render(0);
    let view = |tilt: f64, azimuth: f64, distance: f64| {
        let v = View {
            target: (1500.0, 1000.0),
            distance,
            tilt: tilt.to_radians(),
            azimuth,
            roll: 0.0,
        };
        Camera::look_at(800, 600, 1000.0, v)
    };
    let cams = [
        view(45.0, 0.0, 900.0),
        view(0.0, 0.0, 1000.0),
        view(45.0, std::f64::consts::PI, far),
    ];
    let h = |a: usize, b: usize| mul(&cams[b].surface_to_photo(), &cams[a].photo_to_surface());
    (
        photo(&wall, dir, 1, &cams[0]),
        candidate(2, photo(&wall, dir, 2, &cams[1])),
        candidate(3, photo(&wall, dir, 3, &cams[2])),
        [h(0, 1), h(1, 2)],
    )
}

fn placed(edges: &[(i64, i64, Mat3)]) -> Option<Placement> {
    let edges: Vec<Edge> = edges
        .iter()
        .map(|&(a, b, h)| Edge {
            a,
            b,
            h: Some(h),
            inliers: 50,
        })
        .collect();
    Some(Placement::new(&edges))
}

/// (verified, inliers) of the pair with photo `id`.
fn verdict(out: &[PairResult], id: i64) -> (bool, i64) {
    out.iter()
        .find(|r| r.overlap.image_b == id)
        .map(|r| (r.overlap.verified, r.overlap.inliers))
        .unwrap()
}

#[test]
fn a_pair_that_failed_before_anything_placed_it_is_matched_again_once_placed() {
    // 2 and 3 are known to overlap; nothing places 1 until its pair with 2 verifies.
    let dir = tempfile::tempdir().unwrap();
    let (own, near, steep, [_, h23]) = three_views(dir.path(), 900.0);
    let cfg = cfg();
    let run = |candidates: &[Candidate], known: Known| {
        pair_all(
            1,
            &own,
            candidates,
            &cfg,
            placed(&[(2, 3, h23)]),
            false,
            known,
        )
        .unwrap()
    };
    let predicted = |out: &[PairResult], id: i64| {
        out.iter()
            .find(|r| r.overlap.image_b == id)
            .map(|r| r.overlap.predicted)
    };
    // Alone, the steep pair fails: nothing predicts it, and its row says so (the closure
    // tries it again once it predicts it) unless the closure asked for it.
    let alone = run(std::slice::from_ref(&steep), Known::Nothing);
    assert!(!verdict(&alone, 3).0, "the steep pair verifies plainly");
    assert_eq!(predicted(&alone, 3), Some(0));
    let asked = run(std::slice::from_ref(&steep), Known::Predicted);
    assert_eq!(predicted(&asked, 3), Some(1));
    let last = run(std::slice::from_ref(&steep), Known::Last);
    assert_eq!(predicted(&last, 3), Some(2));
    // Tried first, it fails too; then the pair with 2 places 1, and it is tried again.
    let both = run(&[steep, near], Known::Nothing);
    assert!(verdict(&both, 2).0, "the head-on pair verifies plainly");
    assert!(
        verdict(&both, 3).0,
        "the steep pair is not matched again once placed"
    );
    assert_eq!(predicted(&both, 3), Some(1));
}

#[test]
fn a_steep_pair_the_placement_predicts_is_described_from_the_other_view() {
    // Everything is placed: 1~2 and 2~3 are known. Guided by the prediction, the steep
    // pair's own descriptors still do not match (measured: no inliers); described from
    // the other photo's view they do (26).
    let dir = tempfile::tempdir().unwrap();
    let (own, _, steep, [h12, h23]) = three_views(dir.path(), 1200.0);
    let run = |rectify: bool| {
        let mut cfg = cfg();
        cfg.closure.rectify = rectify;
        let placement = placed(&[(1, 2, h12), (2, 3, h23)]);
        let out = pair_all(
            1,
            &own,
            std::slice::from_ref(&steep),
            &cfg,
            placement,
            false,
            Known::Nothing,
        );
        verdict(&out.unwrap(), 3)
    };
    let (guided, _) = run(false);
    assert!(!guided, "guided alone, the steep pair verifies");
    let (rectified, inliers) = run(true);
    assert!(
        rectified,
        "described from the other view, the steep pair does not verify"
    );
    assert!(inliers >= 15);
    // From photo 3's side the candidate (1, nearer the spot) is the finer end: it is the
    // one described from the other's view, with the same outcome.
    let (photo_1, _, mut candidate_1, _) = three_views(dir.path(), 1200.0);
    let photo_3 = std::mem::replace(&mut candidate_1.photo, photo_1);
    candidate_1.scores.image_id = 1;
    let placement = placed(&[(1, 2, h12), (2, 3, h23)]);
    let cfg = cfg();
    let out = pair_all(
        3,
        &photo_3,
        &[candidate_1],
        &cfg,
        placement,
        false,
        Known::Nothing,
    );
    let (verified, from_3) = verdict(&out.unwrap(), 1);
    assert!(
        verified,
        "described from photo 3's view, photo 1 does not verify"
    );
    assert!(from_3 >= 15);
}

/// A thin crack mask: a line `width_px` wide from `from` to `to`, on a photo of `size`.
fn crack(id: i64, image_id: i64, size: (u32, u32), from: (f64, f64), to: (f64, f64)) -> Detection {
    let mut mask = trestle_core::coco::Mask::new(size.0, size.1).unwrap();
    let steps = ((to.0 - from.0).hypot(to.1 - from.1)).ceil() as usize;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = (from.0 + t * (to.0 - from.0), from.1 + t * (to.1 - from.1));
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (px, py) = (x as i64 + dx, y as i64 + dy);
            if px >= 0 && py >= 0 && (px as u32) < size.0 && (py as u32) < size.1 {
                mask.set(px as u32, py as u32);
            }
        }
    }
    let [bx, by, bw, bh] = mask.bbox().unwrap();
    Detection {
        id,
        image_id,
        asset_id: 1,
        class: "crack".into(),
        score: Some(0.9),
        bbox_x: bx.into(),
        bbox_y: by.into(),
        bbox_w: bw.into(),
        bbox_h: bh.into(),
        area: mask.area() as i64,
        rle: mask.to_rle(),
        mask_width: size.0.into(),
        mask_height: size.1.into(),
        source: "model".into(),
        external_id: None,
        created_at: 0,
        length_px: 0.0,
        model: None,
        width_px: None,
        polygons: None,
        mm_per_px: None,
        crowd: false,
    }
}

#[test]
fn a_thin_crack_with_too_few_votes_is_matched_where_its_masks_land_on_each_other() {
    // Two overlapping head-on views. Photo 1 has a thin crack; photo 2 has the same crack
    // where the views' homography carries it, and a second one 80 px below it. No pair has
    // enough keypoint votes (min_votes is out of reach), so only the masks can match them.
    let dir = tempfile::tempdir().unwrap();
    let wall = Scene::generate(3000, 2000, 4, 1, 5).render(0);
    let view = |x: f64| {
        Camera::look_at(
            800,
            600,
            1000.0,
            View {
                target: (x, 1000.0),
                distance: 1000.0,
                tilt: 0.0,
                azimuth: 0.0,
                roll: 0.0,
            },
        )
    };
    let cams = [view(1500.0), view(1700.0)];
    let h12 = mul(&cams[1].surface_to_photo(), &cams[0].photo_to_surface());
    let carried = |p: (f64, f64)| apply(&h12, p.0, p.1).unwrap();
    let (from, to) = ((350.0, 250.0), (600.0, 330.0));
    let mut own = photo(&wall, dir.path(), 1, &cams[0]);
    own.defects = vec![crack(11, 1, (800, 600), from, to)];
    let mut other = candidate(2, photo(&wall, dir.path(), 2, &cams[1]));
    let below = |p: (f64, f64)| (p.0, p.1 + 80.0);
    other.photo.defects = vec![
        crack(21, 2, (800, 600), carried(from), carried(to)),
        crack(22, 2, (800, 600), below(carried(from)), below(carried(to))),
    ];
    let run = |agreement_alone: f64| {
        let mut cfg = cfg();
        cfg.verify.min_votes = usize::MAX;
        cfg.verify.agreement_alone = agreement_alone;
        let out = pair_all(
            1,
            &own,
            std::slice::from_ref(&other),
            &cfg,
            None,
            false,
            Known::Nothing,
        )
        .unwrap();
        assert!(verdict(&out, 2).0, "the overlapping views do not verify");
        let found: Vec<(i64, i64)> = out[0].defects.iter().map(|f| (f.0 .0, f.1 .0)).collect();
        found
    };
    assert_eq!(
        run(0.8),
        vec![(11, 21)],
        "the masks that land on each other are one defect"
    );
    assert!(
        run(2.0).is_empty(),
        "above 1, a match still needs its votes"
    );
}
