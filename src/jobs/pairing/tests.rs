use super::*;
use crate::overlaps::closure::Edge;
use crate::store::blobs::LocalFile;
use trestle_lab::simulate::camera::{Camera, View};
use trestle_lab::simulate::render;
use trestle_lab::simulate::surface::Scene;
use trestle_vision::features::extract;
use trestle_vision::geometry::{mul, Mat3};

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
