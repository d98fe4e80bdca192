//! The truth/export contract: COCO with defect ids (see ARCHITECTURE.md), and binary masks
//! with COCO compressed RLE and polygons, bit-compatible with pycocotools.

mod mask;
#[cfg(test)]
mod tests;

use std::collections::HashMap;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub use mask::*;

/// OpenAPI schemas for the fixed-length arrays serde reads as tuples: `[id, id]`, `[id, id,
/// votes]`, `[height, width]`, `[x, y, w, h]` (utoipa alone would not state their lengths).
mod tuple_schemas {
    use utoipa::openapi::schema::{
        Array, ArrayBuilder, ArrayItems, Object, ObjectBuilder, SchemaType, Type,
    };

    fn of(t: Type) -> Object {
        ObjectBuilder::new().schema_type(t).build()
    }

    fn fixed(items: Vec<Object>, nullable: bool) -> Array {
        let n = items.len();
        let ty: SchemaType = if nullable {
            [Type::Array, Type::Null].into_iter().collect()
        } else {
            Type::Array.into()
        };
        // `items` says what every member is (client generators read it; `false`, JSON
        // Schema's "nothing after the prefix", they refuse), the lengths say how many.
        let common = if items.iter().all(|i| i == &items[0]) {
            items[0].clone()
        } else {
            of(Type::Number)
        };
        ArrayBuilder::new()
            .schema_type(ty)
            .prefix_items(items)
            .items(ArrayItems::RefOrSchema(Box::new(
                utoipa::openapi::Schema::Object(common).into(),
            )))
            .min_items(Some(n))
            .max_items(Some(n))
            .build()
    }

    fn list_of(item: Array) -> Array {
        ArrayBuilder::new()
            .schema_type(
                [Type::Array, Type::Null]
                    .into_iter()
                    .collect::<SchemaType>(),
            )
            .items(ArrayItems::RefOrSchema(Box::new(
                utoipa::openapi::Schema::Array(item).into(),
            )))
            .build()
    }

    pub fn id_pairs() -> Array {
        list_of(fixed(vec![of(Type::Integer), of(Type::Integer)], false))
    }

    pub fn id_pairs_with_votes() -> Array {
        list_of(fixed(
            vec![of(Type::Integer), of(Type::Integer), of(Type::Number)],
            false,
        ))
    }

    pub fn size() -> Array {
        let dim = ObjectBuilder::new()
            .schema_type(Type::Integer)
            .minimum(Some(0))
            .maximum(Some(u32::MAX))
            .build();
        fixed(vec![dim.clone(), dim], false)
    }

    pub fn bbox() -> Array {
        fixed(vec![of(Type::Number); 4], true)
    }
}

/// COCO with defect ids: the truth format and the asset export (ARCHITECTURE.md).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, ToSchema)]
#[schema(example = json!({
    "images": [{"id": 1, "file_name": "DJI_0001.JPG", "width": 4000, "height": 3000}],
    "categories": [{"id": 1, "name": "crack"}],
    "annotations": [{"id": 1, "image_id": 1, "category_id": 1,
        "segmentation": [[1200.0, 800.0, 1710.0, 960.0, 1712.0, 972.0, 1201.0, 812.0]], "iscrowd": 0}]
}))]
pub struct CocoFile {
    pub images: Vec<CocoImage>,
    #[serde(default)]
    pub categories: Vec<CocoCategory>,
    #[serde(default)]
    pub annotations: Vec<CocoAnnotation>,
    /// Export only: the direct matches, `[annotation_id, annotation_id, votes]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = tuple_schemas::id_pairs_with_votes)]
    pub defect_matches: Option<Vec<(i64, i64, f64)>>,
    /// Truth only (optional): occurrence pairs that share a visible part of their defect.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = tuple_schemas::id_pairs)]
    pub defect_pairs: Option<Vec<(i64, i64)>>,
    /// Export only (optional): verified overlapping image pairs, by image id.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = tuple_schemas::id_pairs)]
    pub overlaps: Option<Vec<(i64, i64)>>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, ToSchema)]
pub struct CocoImage {
    pub id: i64,
    pub file_name: String,
    pub width: u32,
    pub height: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, ToSchema)]
pub struct CocoCategory {
    pub id: i64,
    pub name: String,
}

/// The categories of a truth file, as ARCHITECTURE.md lists them: crack 1, corrosion 2, ruler 3.
pub fn truth_categories() -> Vec<CocoCategory> {
    ["crack", "corrosion", "ruler"]
        .iter()
        .zip(1..)
        .map(|(name, id)| CocoCategory {
            id,
            name: (*name).to_string(),
        })
        .collect()
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, ToSchema)]
pub struct CocoAnnotation {
    pub id: i64,
    pub image_id: i64,
    pub category_id: i64,
    #[serde(default)]
    #[schema(schema_with = tuple_schemas::bbox)]
    pub bbox: Option<[f64; 4]>,
    pub segmentation: Segmentation,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub defect_id: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
    /// COCO's crowd flag, 0 or 1. Imports keep it and the export gives it back. It does not keep
    /// a region out of matching: labelling tools write 1 for every mask they export as RLE
    /// (CVAT does), whatever it holds.
    #[serde(default)]
    pub iscrowd: u8,
}

/// Every form pycocotools reads: COCO compressed RLE (`counts` a string; `size` is
/// `[height, width]`), uncompressed RLE (`counts` the run lengths as integers, column-major,
/// starting with a run of zeros, summing to height × width), or polygons
/// (`[[x1, y1, x2, y2, …], …]`, one list per part).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(untagged)]
pub enum Segmentation {
    Rle {
        #[schema(schema_with = tuple_schemas::size)]
        size: [u32; 2],
        counts: String,
    },
    UncompressedRle {
        #[schema(schema_with = tuple_schemas::size)]
        size: [u32; 2],
        counts: Vec<u64>,
    },
    Polygons(Vec<Vec<f64>>),
}

impl CocoFile {
    pub fn image_by_id(&self) -> HashMap<i64, &CocoImage> {
        self.images.iter().map(|i| (i.id, i)).collect()
    }

    pub fn category_names(&self) -> HashMap<i64, &str> {
        self.categories
            .iter()
            .map(|c| (c.id, c.name.as_str()))
            .collect()
    }
}
