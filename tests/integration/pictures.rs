//! Pictures: overlays, chain views and pair views are valid images of the requested size, with
//! the drawing where the detection is and the photo untouched elsewhere; they are cached by
//! content; bad parameters get 4xx. Also the viewer's static files.

use crate::common;

use axum::http::{header, Method, StatusCode};
use common::*;
use serde_json::Value;
use trestle_core::coco::Mask;

fn decode(bytes: &[u8]) -> image::RgbImage {
    image::load_from_memory(bytes)
        .expect("a valid picture")
        .to_rgb8()
}

/// The largest detection of a photo with a chain, and its mask.
async fn a_detection(app: &TestApp, asset: i64) -> (Value, Mask) {
    let chains = app.get(&format!("/v1/assets/{asset}/chains")).await.json();
    let rep = chains["items"][0]["representative"].clone();
    let d = rep["detection"].clone();
    let size = &d["segmentation"]["size"];
    let mask = Mask::from_rle(
        [
            size[0].as_u64().unwrap() as u32,
            size[1].as_u64().unwrap() as u32,
        ],
        d["segmentation"]["counts"].as_str().unwrap(),
    )
    .unwrap();
    (d, mask)
}

#[tokio::test]
async fn overlay_draws_detections_where_they_are_and_leaves_the_rest() {
    let app = TestApp::start().await;
    let (asset, _, _sim) = simulated_asset(&app, 4, 11).await;
    let (det, mask) = a_detection(&app, asset).await;
    let image_id = det["image_id"].as_i64().unwrap();
    let original = decode(&app.get(&format!("/v1/images/{image_id}/file")).await.body);

    let r = app.get(&format!("/v1/images/{image_id}/overlay.png")).await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.headers[header::CONTENT_TYPE], "image/png");
    let overlay = decode(&r.body);
    // The photo, then a legend strip below it.
    assert_eq!(overlay.width(), original.width());
    assert!(overlay.height() > original.height());

    // Every detection of the photo, dilated by the outline's width and the labels' reach.
    let dets = app
        .get(&format!("/v1/images/{image_id}/detections"))
        .await
        .json();
    let boxes: Vec<[i64; 4]> = dets["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            let b: Vec<i64> = d["bbox"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_i64().unwrap())
                .collect();
            [b[0], b[1], b[2], b[3]]
        })
        .collect();
    let near_any = |x: i64, y: i64| {
        boxes.iter().any(|b| {
            // A detection's number lies beside one of its ends.
            x >= b[0] - 40 && x <= b[0] + b[2] + 40 && y >= b[1] - 40 && y <= b[1] + b[3] + 40
        })
    };
    let (mut changed_inside, mut inside) = (0, 0);
    let (mut changed_outside, mut outside) = (0, 0);
    for y in (0..original.height()).step_by(3) {
        for x in (0..original.width()).step_by(3) {
            let differs = overlay.get_pixel(x, y) != original.get_pixel(x, y);
            if mask.get(x, y) {
                inside += 1;
                changed_inside += usize::from(differs);
            } else if !near_any(i64::from(x), i64::from(y)) {
                outside += 1;
                changed_outside += usize::from(differs);
            }
        }
    }
    assert!(inside > 0 && outside > 1000);
    assert!(
        changed_inside * 10 >= inside * 9,
        "only {changed_inside} of {inside} mask pixels are drawn on"
    );
    assert_eq!(
        changed_outside, 0,
        "pixels away from every detection changed"
    );
    // Inside the crack: tinted towards red.
    let (x, y) = (0..mask.height)
        .flat_map(|y| (0..mask.width).map(move |x| (x, y)))
        .find(|&(x, y)| mask.get(x, y))
        .unwrap();
    let (o, p) = (original.get_pixel(x, y), overlay.get_pixel(x, y));
    assert!(
        i32::from(p[0]) - i32::from(p[2]) > i32::from(o[0]) - i32::from(o[2]),
        "{o:?} -> {p:?}"
    );

    // A resized JPEG keeps the aspect ratio.
    let r = app
        .get(&format!("/v1/images/{image_id}/overlay.jpg?width=300"))
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.headers[header::CONTENT_TYPE], "image/jpeg");
    let small = decode(&r.body);
    assert_eq!(small.width(), 300);
    let expect_h = (f64::from(original.height()) * 300.0 / f64::from(original.width())).round();
    assert!(
        f64::from(small.height()) > expect_h,
        "the photo and its legend strip"
    );
}

#[tokio::test]
async fn chain_and_pair_views_are_cached_and_refuse_bad_requests() {
    let app = TestApp::start().await;
    let (asset, _, _sim) = simulated_asset(&app, 5, 12).await;
    let chains = app
        .get(&format!("/v1/assets/{asset}/chains?min_size=2"))
        .await
        .json();
    let chain = chains["items"][0]["id"].as_i64().expect("a chain of two");

    let r = app.get(&format!("/v1/chains/{chain}/view.png")).await;
    assert_eq!(r.status, StatusCode::OK);
    let view = decode(&r.body);
    let cells = chains["items"][0]["size"].as_u64().unwrap().min(4) as u32;
    assert_eq!(view.width(), cells * 360 + (cells + 1) * 8);
    let etag = r.headers[header::ETAG].to_str().unwrap().to_string();
    // Drawn once: the second answer is the cached file, and a revalidation is a 304.
    let again = app.get(&format!("/v1/chains/{chain}/view.png")).await;
    assert_eq!(again.headers[header::ETAG].to_str().unwrap(), etag);
    assert_eq!(again.body, r.body);
    let mut req = axum::http::Request::builder()
        .uri(format!("/v1/chains/{chain}/view.png"))
        .header(header::AUTHORIZATION, format!("Bearer {}", app.admin))
        .header(header::IF_NONE_MATCH, &etag)
        .body(axum::body::Body::empty())
        .unwrap();
    let not_modified = app.send(req).await;
    assert_eq!(not_modified.status, StatusCode::NOT_MODIFIED);
    let small = app
        .get(&format!("/v1/chains/{chain}/view.png?width=200"))
        .await;
    assert_eq!(decode(&small.body).width(), 200);
    // The chain's thumbnail: its largest occurrence in a square, 200 px unless asked otherwise.
    let thumb = app.get(&format!("/v1/chains/{chain}/thumbnail.jpg")).await;
    assert_eq!(thumb.status, StatusCode::OK);
    assert_eq!(thumb.headers[header::CONTENT_TYPE], "image/jpeg");
    let t = decode(&thumb.body);
    assert_eq!((t.width(), t.height()), (200, 200));
    let t = decode(
        &app.get(&format!("/v1/chains/{chain}/thumbnail.jpg?width=96"))
            .await
            .body,
    );
    assert_eq!((t.width(), t.height()), (96, 96));

    // The verified pairs keep their inlier points, and the pair view draws them.
    let overlaps = app
        .get(&format!("/v1/assets/{asset}/overlaps?verified=true"))
        .await
        .json();
    let (a, b) = (
        overlaps["items"][0]["image_a"].as_i64().unwrap(),
        overlaps["items"][0]["image_b"].as_i64().unwrap(),
    );
    let stored: Option<Vec<u8>> =
        sqlx::query_scalar("SELECT points FROM overlaps WHERE image_a = ? AND image_b = ?")
            .bind(a)
            .bind(b)
            .fetch_one(app.service.state.app.db.sqlite())
            .await
            .unwrap();
    let inliers = overlaps["items"][0]["inliers"].as_u64().unwrap() as usize;
    assert_eq!(
        stored.unwrap().len() / 16,
        inliers.min(300),
        "every inlier (up to 300) is kept for drawing"
    );
    let voted: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM defect_matches WHERE length(points) = 16 * votes")
            .fetch_one(app.service.state.app.db.sqlite())
            .await
            .unwrap();
    assert!(voted > 0, "defect matches keep the keypoints that voted");
    for (x, y) in [(a, b), (b, a)] {
        let r = app
            .get(&format!("/v1/assets/{asset}/overlaps/{x}/{y}/view.png"))
            .await;
        assert_eq!(r.status, StatusCode::OK);
        let pair = decode(&r.body);
        assert_eq!(
            pair.height(),
            600 + 34,
            "two 800x600 photos at their height"
        );
        assert_eq!(pair.width(), 800 + 8 + 800);
    }

    // Bad requests.
    for (uri, status, code) in [
        (
            format!("/v1/chains/{chain}/view.png?width=5"),
            400,
            "invalid_parameter",
        ),
        (
            format!("/v1/chains/{chain}/view.png?width=99999"),
            400,
            "invalid_parameter",
        ),
        (
            format!("/v1/chains/{chain}/view.png?width=wide"),
            400,
            "invalid_parameter",
        ),
        (
            "/v1/chains/999999/view.png".to_string(),
            404,
            "chain_not_found",
        ),
        (
            "/v1/chains/999999/thumbnail.jpg".to_string(),
            404,
            "chain_not_found",
        ),
        (
            format!("/v1/chains/{chain}/thumbnail.jpg?width=5"),
            400,
            "invalid_parameter",
        ),
        (
            "/v1/images/999999/overlay.png".to_string(),
            404,
            "image_not_found",
        ),
        (
            format!("/v1/assets/{asset}/overlaps/{a}/999999/view.png"),
            404,
            "overlap_not_found",
        ),
        (
            format!("/v1/assets/{asset}/overlaps/{a}/{a}/view.png"),
            404,
            "overlap_not_found",
        ),
        (
            format!("/v1/assets/999999/overlaps/{a}/{b}/view.png"),
            404,
            "asset_not_found",
        ),
    ] {
        let r = app.get(&uri).await;
        assert_eq!(r.status.as_u16(), status, "{uri}: {:?}", r.json());
        assert_eq!(r.code(), code, "{uri}");
    }
    // Another asset's key sees nothing of this one's pictures.
    let other = app
        .post("/v1/assets", serde_json::json!({"name": "other"}))
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let key = app.key_with(&["assets.read"], Some(vec![other])).await;
    for picture in ["view.png", "thumbnail.jpg"] {
        let uri = format!("/v1/chains/{chain}/{picture}");
        let r = app.call(Method::GET, &uri, Some(&key), None).await;
        assert_eq!(r.status, StatusCode::NOT_FOUND, "{uri}");
    }
    req = axum::http::Request::builder()
        .uri(format!("/v1/assets/{asset}/overlaps/{a}/{b}/view.png"))
        .header(header::AUTHORIZATION, format!("Bearer {key}"))
        .body(axum::body::Body::empty())
        .unwrap();
    assert_eq!(app.send(req).await.status, StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn the_viewer_is_served_from_the_binary() {
    let app = TestApp::start().await;
    let r = app.call(Method::GET, "/ui", None, None).await;
    assert_eq!(r.status, StatusCode::PERMANENT_REDIRECT);
    let r = app.call(Method::GET, "/ui/", None, None).await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.headers[header::CONTENT_TYPE]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    assert!(r.headers[header::CONTENT_SECURITY_POLICY]
        .to_str()
        .unwrap()
        .contains("default-src 'self'"));
    let html = String::from_utf8(r.body).unwrap();
    assert!(html.contains("app.js") && !html.contains("http"));
    for (path, kind) in [
        ("/ui/app.js", "text/javascript"),
        ("/ui/app.css", "text/css"),
    ] {
        let r = app.call(Method::GET, path, None, None).await;
        assert_eq!(r.status, StatusCode::OK, "{path}");
        assert!(r.headers[header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with(kind));
    }
}
