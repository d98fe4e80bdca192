//! Pairwise matching on rendered views of a simulated wall whose true homographies are known
//! (the vision crate's own tests use no simulator: it sits above them).

use trestle_lab::simulate::camera::{Camera, View};
use trestle_lab::simulate::render;
use trestle_lab::simulate::surface::Scene;
use trestle_vision::features::{extract, Settings, Working};
use trestle_vision::geometry::{apply, mul, Mat3};
use trestle_vision::matching::*;

fn shoot(
    wall: &image::RgbImage,
    cam: &Camera,
    dir: &std::path::Path,
    name: &str,
) -> std::path::PathBuf {
    let path = dir.join(name);
    render::shoot(wall, cam, &path);
    path
}

#[test]
fn recovers_a_known_homography_and_rejects_unrelated_views() {
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene::generate(3000, 2000, 4, 1, 11);
    let wall = scene.render(0);
    let view = |x: f64, tilt: f64, roll: f64| View {
        target: (x, 1000.0),
        distance: 1200.0,
        tilt,
        azimuth: 0.4,
        roll,
    };
    let a = Camera::look_at(800, 600, 1000.0, view(1000.0, 0.0, 0.0));
    let b = Camera::look_at(800, 600, 1000.0, view(1300.0, 0.5, 0.3));
    let far = Camera::look_at(800, 600, 1000.0, view(2400.0, 0.0, 0.0));
    let (pa, pb, pf) = (
        shoot(&wall, &a, dir.path(), "a.jpg"),
        shoot(&wall, &b, dir.path(), "b.jpg"),
        shoot(&wall, &far, dir.path(), "f.jpg"),
    );
    let s = Settings::default();
    let (fa, fb, ff) = (
        extract(&pa, s, |_, _| true).unwrap(),
        extract(&pb, s, |_, _| true).unwrap(),
        extract(&pf, s, |_, _| true).unwrap(),
    );
    assert!(fa.keypoints.len() > 300, "{} keypoints", fa.keypoints.len());
    let (mut ia, mut ib, mut i_f) = (
        Index::new(&fa, 32).unwrap(),
        Index::new(&fb, 32).unwrap(),
        Index::new(&ff, 32).unwrap(),
    );
    let settings = MatchSettings::default();

    let m = mutual_matches(&fa, &mut ia, &fb, &mut ib, settings.ratio).unwrap();
    let v = verify(&fa, &fb, &m, &settings)
        .unwrap()
        .expect("overlapping views verify");
    assert_eq!(v.model, Model::Homography);
    let h = v.homography.unwrap();
    let truth = mul(&b.surface_to_photo(), &a.photo_to_surface());
    let mut worst: f64 = 0.0;
    for (x, y) in [
        (200.0, 150.0),
        (600.0, 150.0),
        (400.0, 300.0),
        (200.0, 450.0),
        (600.0, 450.0),
    ] {
        let (ex, ey) = apply(&truth, x, y).unwrap();
        let (gx, gy) = apply(&h, x, y).unwrap();
        worst = worst.max(((ex - gx).powi(2) + (ey - gy).powi(2)).sqrt());
    }
    assert!(
        worst < 3.0,
        "the estimated homography is off by {worst:.2} px"
    );

    let m = mutual_matches(&fa, &mut ia, &ff, &mut i_f, settings.ratio).unwrap();
    assert!(
        verify(&fa, &ff, &m, &settings).unwrap().is_none(),
        "views of different parts of the wall do not verify"
    );

    // Guided by the true homography, the pair verifies with at least as many inliers.
    let guided = guided_matches(&fa, &fb, &truth, 50.0, settings.ratio);
    let g = verify(&fa, &fb, &guided, &settings)
        .unwrap()
        .expect("guided by the truth, the pair verifies");
    assert!(
        g.inliers.len() >= v.inliers.len(),
        "guided {} inliers, plain {}",
        g.inliers.len(),
        v.inliers.len()
    );
    // A wrong prediction verifies nothing: the same pair predicted 300 px off, and the
    // unrelated view predicted to lie exactly on the first.
    let shifted = mul(
        &[[1.0, 0.0, 300.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        &truth,
    );
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for (other, h, what) in [(&fb, &shifted, "300 px off"), (&ff, &identity, "unrelated")] {
        let m = guided_matches(&fa, other, h, 50.0, settings.ratio);
        assert!(
            verify(&fa, other, &m, &settings).unwrap().is_none(),
            "guided by a wrong prediction ({what}), {} matches verified",
            m.len()
        );
    }
}

#[test]
fn described_from_the_other_view_a_steep_pair_verifies() {
    // Two views of the same spot from opposite sides, each tilted 45 degrees: 90 degrees
    // between the viewing directions, beyond what SIFT's descriptors survive.
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene::generate(3000, 2000, 4, 1, 5);
    let wall = scene.render(0);
    let view = |azimuth: f64, distance: f64| View {
        target: (1500.0, 1000.0),
        distance,
        tilt: 45f64.to_radians(),
        azimuth,
        roll: 0.0,
    };
    let a = Camera::look_at(800, 600, 1000.0, view(0.0, 900.0));
    let b = Camera::look_at(800, 600, 1000.0, view(std::f64::consts::PI, 1200.0));
    let (pa, pb) = (
        shoot(&wall, &a, dir.path(), "a.jpg"),
        shoot(&wall, &b, dir.path(), "b.jpg"),
    );
    let s = Settings::default();
    let (fa, fb) = (
        extract(&pa, s, |_, _| true).unwrap(),
        extract(&pb, s, |_, _| true).unwrap(),
    );
    let settings = MatchSettings::default();
    let truth = mul(&b.surface_to_photo(), &a.photo_to_surface());
    let plain = mutual_matches(
        &fa,
        &mut Index::new(&fa, 32).unwrap(),
        &fb,
        &mut Index::new(&fb, 32).unwrap(),
        settings.ratio,
    )
    .unwrap();
    let plain = verify(&fa, &fb, &plain, &settings).unwrap();
    let guided = guided_matches(&fa, &fb, &truth, 50.0, settings.ratio);
    let guided = verify(&fa, &fb, &guided, &settings).unwrap();

    let photo = Working::load(&pa, s.max_side).unwrap();
    let seen = |h: &Mat3| {
        photo
            .features_seen_from(h, (fb.width, fb.height), s, |_, _| true)
            .unwrap()
            .expect("the prediction shows the photo in b's frame")
    };
    let fr = seen(&truth);
    // Keypoints come back in a's pixels, inside a's frame.
    assert!(fr
        .keypoints
        .iter()
        .all(|k| k.x >= 0.0 && k.y >= 0.0 && k.x < 800.0 && k.y < 600.0));
    let m = guided_matches(&fr, &fb, &truth, 50.0, settings.ratio);
    let rectified = verify(&fr, &fb, &m, &settings)
        .unwrap()
        .expect("described from b's view under the true homography, the pair verifies");
    let inliers = |v: &Option<Verified>| v.as_ref().map_or(0, |v| v.inliers.len());
    assert!(
        rectified.inliers.len() > inliers(&plain).max(inliers(&guided)),
        "rectified {} inliers, plain {}, guided {}",
        rectified.inliers.len(),
        inliers(&plain),
        inliers(&guided)
    );
    // The inliers agree with the truth in a's pixels.
    let h = rectified
        .homography
        .expect("a plane: the homography is kept");
    let (ex, ey) = apply(&truth, 400.0, 300.0).unwrap();
    let (gx, gy) = apply(&h, 400.0, 300.0).unwrap();
    assert!(((ex - gx).powi(2) + (ey - gy).powi(2)).sqrt() < 5.0);
    // A wrong prediction (the view 300 px off) verifies nothing.
    let shifted = mul(
        &[[1.0, 0.0, 300.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        &truth,
    );
    let fr = seen(&shifted);
    let m = guided_matches(&fr, &fb, &shifted, 50.0, settings.ratio);
    assert!(
        verify(&fr, &fb, &m, &settings).unwrap().is_none(),
        "rectified under a wrong prediction, {} matches verified",
        m.len()
    );
}
