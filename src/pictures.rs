//! Pictures for people, assembled: what a photo's overlay, a chain's view and thumbnail and a
//! photo pair's view show is read from the store here, keyed by everything drawn, and drawn by
//! `render` through its cache (`render::cache`: once per content, on the pool of the work a
//! client waits on, within a deadline). No HTTP here.

use std::collections::HashMap;

use opencv::prelude::*;

use crate::defects::AssetDefects;
use crate::jobs::{App, CpuPool};
use crate::render::cache::{self, CacheError};
use crate::render::{self, Cell, Drawn, Encoding, Link};
use crate::store::blobs::{Blob, LocalFile};
use crate::store::chains::{self, Chain};
use crate::store::detections::{self, Detection};
use crate::store::images::{self, Image};
use crate::store::{matches, StoreError};
use trestle_core::coco::Mask;
use trestle_vision::geometry::{inverse, Mat3};

/// Occurrences drawn in one chain view at most; the heading counts the rest.
const MAX_CELLS: usize = 12;
/// Height of each photo in a pair view before `width` applies.
const PAIR_HEIGHT: i32 = 720;
/// Bumped whenever the drawing changes, so cached pictures are redrawn.
const STYLE: &str = "v2";

#[derive(Debug, thiserror::Error)]
pub enum PictureError {
    /// What the picture would show is not there (a chain with no occurrence left, a photo
    /// pair never matched).
    #[error("nothing to draw")]
    NotFound,
    /// A stored mask that cannot be read.
    #[error("stored mask: {0}")]
    Mask(String),
    #[error(transparent)]
    Drawing(#[from] CacheError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// A picture in the cache.
pub struct Picture {
    key: String,
    pub encoding: Encoding,
}

impl Picture {
    /// Where it is kept.
    pub fn blob(&self) -> Blob<'_> {
        cache::blob(&self.key, self.encoding)
    }

    /// Its entity tag: it changes whenever anything drawn in it does.
    pub fn etag(&self) -> String {
        format!("render-{}", self.key)
    }
}

async fn draw(
    app: &App,
    pool: &CpuPool,
    parts: &[String],
    encoding: Encoding,
    photos: Vec<String>,
    draw: impl FnOnce(Vec<LocalFile>) -> Result<opencv::core::Mat, render::RenderError> + Send + 'static,
) -> Result<Picture, PictureError> {
    let key = cache::ensure(app, pool, parts, encoding, photos, draw).await?;
    Ok(Picture { key, encoding })
}

fn mask_of(d: &Detection) -> Result<Mask, PictureError> {
    Mask::from_rle([d.mask_height as u32, d.mask_width as u32], &d.rle)
        .map_err(|e| PictureError::Mask(e.to_string()))
}

/// A file name short enough for a chain view's caption: its end kept, where the photos of one
/// survey usually differ.
fn short_name(name: &str) -> String {
    const MAX: usize = 24;
    let chars: Vec<char> = name.chars().collect();
    if chars.len() <= MAX {
        name.to_string()
    } else {
        format!(
            "..{}",
            chars[chars.len() - (MAX - 2)..].iter().collect::<String>()
        )
    }
}

/// An occurrence's measured size for a caption: length (and widest width) in mm where a ruler
/// gave the scale, else the length in photo pixels.
fn measured_size(d: &Detection) -> String {
    match (d.length_mm(), d.max_width_mm()) {
        (Some(l), Some(w)) => format!("length {l:.0} mm, widest {w:.1} mm"),
        (Some(l), None) => format!("length {l:.0} mm"),
        _ => format!("length {:.0} px, area {} px", d.length_px, d.area),
    }
}

fn detection_label(d: &Detection) -> String {
    let mut label = d.class.clone();
    if let Some(s) = d.score {
        label.push_str(&format!(" {s:.2}"));
    }
    if d.length_px > 0.0 && !crate::jobs::NOT_DEFECTS.contains(&d.class.as_str()) {
        label.push_str(&format!(" L {:.0} px", d.length_px));
    }
    label
}

/// The photo with its detections drawn, `width` wide (at most 4× the photo) or as it is.
pub async fn overlay(
    app: &App,
    pool: &CpuPool,
    image: &Image,
    width: Option<u32>,
    encoding: Encoding,
) -> Result<Picture, PictureError> {
    let dets = detections::for_image(&app.db, image.id).await?;
    let mut parts = vec![
        STYLE.into(),
        "overlay".into(),
        image.sha256.clone(),
        format!("{:?}", image.orientation),
        format!("{width:?}"),
    ];
    parts.extend(dets.iter().map(|d| format!("{}:{}", d.id, d.created_at)));
    let drawn = dets
        .iter()
        .map(|d| {
            Ok(Drawn {
                class: d.class.clone(),
                mask: mask_of(d)?,
                label: detection_label(d),
            })
        })
        .collect::<Result<Vec<_>, PictureError>>()?;
    let orientation = image.orientation.map(|o| o as u16);
    let max_pixels = app.config.limits.max_pixels;
    let photos = vec![image.sha256.clone()];
    draw(app, pool, &parts, encoding, photos, move |files| {
        let photo = render::photo(files[0].path(), orientation, max_pixels)?;
        let width = width.map(|w| w.min(photo.cols() as u32 * 4));
        render::overlay(&photo, &drawn, width)
    })
    .await
}

/// The chain's occurrences side by side, oldest survey first (the first `MAX_CELLS`), with
/// the keypoint matches that voted, and each later occurrence's nearest earlier one carried
/// onto it faintly where a homography joins their photos.
pub async fn chain_view(
    app: &App,
    pool: &CpuPool,
    chain: &Chain,
    width: Option<u32>,
) -> Result<Picture, PictureError> {
    let db = &app.db;
    let id = chain.id;
    let defects = AssetDefects::load(db, chain.asset_id).await?;
    let occurrences = defects.occurrences(id);
    let shown: Vec<_> = occurrences.iter().take(MAX_CELLS).collect();
    let more = occurrences.len() - shown.len();
    let links_rows = matches::within_chain(db, id).await?;

    let mut parts = vec![
        STYLE.into(),
        "chain".into(),
        id.to_string(),
        format!("{width:?}"),
        occurrences.len().to_string(),
    ];
    let mut inputs = Vec::new();
    let mut photos = Vec::new();
    for o in &shown {
        let (d, image) = (o.detection, o.image);
        parts.push(format!(
            "{}:{}:{}:{}",
            d.id, d.created_at, image.sha256, o.survey.captured_on
        ));
        photos.push(image.sha256.clone());
        inputs.push((
            image.orientation.map(|v| v as u16),
            mask_of(d)?,
            d.class.clone(),
            vec![
                format!("{}  {}", o.survey.captured_on, short_name(&image.file_name)),
                measured_size(d),
            ],
        ));
    }
    // Each occurrence's nearest earlier occurrence of an earlier survey whose photo a
    // homography carries onto its own: its outline is drawn faintly on the later crop.
    let ids: Vec<i64> = shown.iter().map(|o| o.image.id).collect();
    let homographies: HashMap<(i64, i64), Mat3> = matches::verified_among(db, &ids)
        .await?
        .into_iter()
        .filter_map(|(a, b, h)| Some(((a, b), serde_json::from_str(h.as_deref()?).ok()?)))
        .collect();
    let carry = |from: i64, to: i64| -> Option<Mat3> {
        if from < to {
            homographies.get(&(from, to)).copied()
        } else {
            homographies.get(&(to, from)).and_then(inverse)
        }
    };
    let earlier: Vec<Option<(usize, Mat3)>> = shown
        .iter()
        .enumerate()
        .map(|(i, o)| {
            (0..i).rev().find_map(|j| {
                let e = shown[j];
                (e.survey.captured_on < o.survey.captured_on)
                    .then(|| carry(e.image.id, o.image.id).map(|h| (j, h)))
                    .flatten()
            })
        })
        .collect();
    for (i, e) in earlier.iter().enumerate() {
        if let Some((j, h)) = e {
            parts.push(format!("carried {j}-{i}:{h:?}"));
        }
    }
    let position = |det: i64| shown.iter().position(|o| o.detection.id == det);
    let mut links = Vec::new();
    for m in &links_rows {
        parts.push(format!(
            "{}-{}:{}",
            m.detection_a, m.detection_b, m.created_at
        ));
        if let (Some(a), Some(b)) = (position(m.detection_a), position(m.detection_b)) {
            links.push(Link {
                a,
                b,
                votes: m.votes,
                points: m
                    .points
                    .as_deref()
                    .map(matches::decode_points)
                    .unwrap_or_default(),
            });
        }
    }
    let surveys = {
        let mut s: Vec<i64> = occurrences.iter().map(|o| o.survey.id).collect();
        s.sort_unstable();
        s.dedup();
        s.len()
    };
    let title = format!(
        "chain {id}: {}, {} occurrence{} in {} survey{}",
        chain.class,
        occurrences.len(),
        if occurrences.len() == 1 { "" } else { "s" },
        surveys,
        if surveys == 1 { "" } else { "s" }
    );
    let max_pixels = app.config.limits.max_pixels;
    draw(app, pool, &parts, Encoding::Png, photos, move |files| {
        let mut cells = Vec::with_capacity(inputs.len());
        for (((orientation, mask, class, caption), earlier), file) in
            inputs.into_iter().zip(earlier).zip(files)
        {
            // Only the crop is kept: a dozen full drone photos would not fit in memory.
            let photo = render::photo(file.path(), orientation, max_pixels)?;
            cells.push(Cell::of_photo(&photo, mask, class, caption, earlier)?);
        }
        let (view, _) = render::chain_view(&title, &cells, &links, more)?;
        render::fit_width(view, width)
    })
    .await
}

/// The chain's largest occurrence, its photo cropped around it: a square `side` wide.
pub async fn chain_thumbnail(
    app: &App,
    pool: &CpuPool,
    chain_id: i64,
    side: u32,
) -> Result<Picture, PictureError> {
    let db = &app.db;
    // The largest occurrence only: not the whole asset's results, for every row of a table.
    let d = chains::largest_member(db, chain_id)
        .await?
        .ok_or(PictureError::NotFound)?;
    let image = images::get(db, d.image_id)
        .await?
        .ok_or(PictureError::NotFound)?;
    let parts = [
        STYLE.into(),
        "chain-thumbnail".into(),
        side.to_string(),
        format!("{}:{}:{}", d.id, d.created_at, image.sha256),
    ];
    let orientation = image.orientation.map(|v| v as u16);
    let mask = mask_of(&d)?;
    let class = d.class.clone();
    let max_pixels = app.config.limits.max_pixels;
    let photos = vec![image.sha256.clone()];
    draw(app, pool, &parts, Encoding::Jpeg, photos, move |files| {
        let photo = render::photo(files[0].path(), orientation, max_pixels)?;
        let cell = Cell::of_photo(&photo, mask, class, Vec::new(), None)?;
        render::thumbnail(&cell, side)
    })
    .await
}

/// Photos `a` and `b` of the asset side by side (in that order) with the pair's inlier
/// matches, `width` wide or as laid out.
pub async fn overlap_view(
    app: &App,
    pool: &CpuPool,
    asset_id: i64,
    (a, b): (i64, i64),
    width: Option<u32>,
) -> Result<Picture, PictureError> {
    let db = &app.db;
    let (Some(ia), Some(ib)) = (images::get(db, a).await?, images::get(db, b).await?) else {
        return Err(PictureError::NotFound);
    };
    if ia.asset_id != asset_id || ib.asset_id != asset_id {
        return Err(PictureError::NotFound);
    }
    let o = matches::overlap(db, a, b)
        .await?
        .ok_or(PictureError::NotFound)?;
    let stored = o
        .points
        .as_deref()
        .map(matches::decode_points)
        .unwrap_or_default();
    // Stored with image_a < image_b; drawn in the order asked for.
    let points = if a < b {
        stored
    } else {
        matches::swap_points(&stored)
    };
    let caption = if o.verified {
        format!(
            "images {a} | {b}: verified, {} inliers ({}), S {}",
            o.inliers,
            o.model.as_deref().unwrap_or("-"),
            o.s.map_or("-".into(), |s| format!("{s:.3}"))
        )
    } else {
        format!(
            "images {a} | {b}: not verified ({} tentative matches)",
            o.tentative
        )
    };
    let parts = vec![
        STYLE.into(),
        "pair".into(),
        ia.sha256.clone(),
        ib.sha256.clone(),
        format!("{a}:{b}:{}", o.created_at),
        format!("{width:?}"),
    ];
    let photos = vec![ia.sha256.clone(), ib.sha256.clone()];
    let (oa, ob) = (
        ia.orientation.map(|v| v as u16),
        ib.orientation.map(|v| v as u16),
    );
    let max_pixels = app.config.limits.max_pixels;
    draw(app, pool, &parts, Encoding::Png, photos, move |files| {
        let photo_a = render::photo(files[0].path(), oa, max_pixels)?;
        let photo_b = render::photo(files[1].path(), ob, max_pixels)?;
        let height = PAIR_HEIGHT.min(photo_a.rows().max(photo_b.rows()));
        render::fit_width(
            render::pair_view(&photo_a, &photo_b, &points, &caption, height)?,
            width,
        )
    })
    .await
}
