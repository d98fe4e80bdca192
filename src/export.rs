//! An asset's results as a COCO file: every photo, every detection with its chain as
//! `defect_id`, the defect matches and the verified overlaps. The same shape as a truth file
//! (ARCHITECTURE.md), so `trestle-lab eval` compares the two.

use std::collections::HashMap;

use crate::store::{chains, detections, images, matches, Db, Page, StoreError};
use trestle_core::coco::{CocoAnnotation, CocoCategory, CocoFile, CocoImage, Segmentation};

/// The classes every export lists first, with these ids; other classes follow in the order
/// their first detection was stored.
const CATEGORIES: [&str; 3] = ["crack", "corrosion", "ruler"];

pub async fn asset(db: &Db, asset_id: i64) -> Result<CocoFile, StoreError> {
    let chain_of: HashMap<i64, i64> = chains::members(db, asset_id)
        .await?
        .into_iter()
        .flat_map(|(c, ds)| ds.into_iter().map(move |d| (d, c)))
        .collect();
    let dets = detections::for_asset(db, asset_id).await?;
    let photos = images::for_asset(db, asset_id).await?;

    let mut categories: Vec<CocoCategory> = CATEGORIES
        .iter()
        .enumerate()
        .map(|(i, n)| CocoCategory {
            id: i as i64 + 1,
            name: n.to_string(),
        })
        .collect();
    for d in &dets {
        if !categories.iter().any(|c| c.name == d.class) {
            categories.push(CocoCategory {
                id: categories.len() as i64 + 1,
                name: d.class.clone(),
            });
        }
    }
    let category_id = |class: &str| {
        categories
            .iter()
            .find(|c| c.name == class)
            .map_or(0, |c| c.id)
    };
    let annotations = dets
        .iter()
        .map(|d| CocoAnnotation {
            id: d.id,
            image_id: d.image_id,
            category_id: category_id(&d.class),
            bbox: Some([
                d.bbox_x as f64,
                d.bbox_y as f64,
                d.bbox_w as f64,
                d.bbox_h as f64,
            ]),
            segmentation: Segmentation::Rle {
                size: [d.mask_height as u32, d.mask_width as u32],
                counts: d.rle.clone(),
            },
            defect_id: chain_of.get(&d.id).copied(),
            score: d.score,
            iscrowd: u8::from(d.crowd),
        })
        .collect();
    let coco_images = photos
        .iter()
        .map(|i| {
            let (width, height) = images::oriented_size(i);
            CocoImage {
                id: i.id,
                file_name: i.file_name.clone(),
                width,
                height,
            }
        })
        .collect();
    let defect_matches = matches::defect_matches(db, asset_id)
        .await?
        .into_iter()
        .map(|m| (m.detection_a, m.detection_b, m.votes as f64))
        .collect();
    let overlaps = matches::overlaps(db, asset_id, true, Page::ALL)
        .await?
        .into_iter()
        .map(|o| (o.image_a, o.image_b))
        .collect();
    Ok(CocoFile {
        images: coco_images,
        categories,
        annotations,
        defect_matches: Some(defect_matches),
        defect_pairs: None,
        overlaps: Some(overlaps),
    })
}
