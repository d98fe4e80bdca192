//! A visual vocabulary: k-means centres of RootSIFT descriptors, and word assignment.

use std::path::Path;

use opencv::core::{DMatch, Mat, TermCriteria, TermCriteria_Type, Vector};
use opencv::features2d;
use opencv::prelude::*;

use trestle_vision::features::{FeatureError, Features, QUANT};

const MAGIC: &[u8; 8] = b"TRVOC001";

pub struct Vocabulary {
    /// Row-major centres, `len × 128`.
    centres: Vec<f32>,
    matcher: features2d::FlannBasedMatcher,
}

impl Vocabulary {
    pub fn len(&self) -> usize {
        self.centres.len() / 128
    }

    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    fn from_centres(centres: Vec<f32>) -> Result<Self, FeatureError> {
        let rows = centres.len() / 128;
        let mat = Mat::from_slice(&centres)?
            .reshape(1, rows as i32)?
            .try_clone()?;
        let mut matcher = features2d::FlannBasedMatcher::new_def()?;
        let mut train = Vector::<Mat>::new();
        train.push(mat);
        features2d::FlannBasedMatcherTrait::add(&mut matcher, &train)?;
        features2d::FlannBasedMatcherTrait::train(&mut matcher)?;
        Ok(Self { centres, matcher })
    }

    /// k-means (k-means++ seeding) over a sample of descriptors.
    pub fn build(samples: &[[u8; 128]], words: usize) -> Result<Self, FeatureError> {
        let flat: Vec<f32> = samples
            .iter()
            .flat_map(|d| d.iter().map(|&v| f32::from(v) / QUANT))
            .collect();
        let data = Mat::from_slice(&flat)?
            .reshape(1, samples.len() as i32)?
            .try_clone()?;
        let mut labels = Mat::default();
        let mut centres = Mat::default();
        let criteria = TermCriteria::new(
            TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
            25,
            1e-4,
        )?;
        opencv::core::kmeans(
            &data,
            words as i32,
            &mut labels,
            criteria,
            1,
            opencv::core::KMEANS_PP_CENTERS,
            &mut centres,
        )?;
        let mut out = Vec::with_capacity(words * 128);
        for r in 0..centres.rows() {
            out.extend_from_slice(centres.at_row::<f32>(r)?);
        }
        Self::from_centres(out)
    }

    /// Trains a vocabulary on photos: up to `per_image` descriptors from each, chosen evenly.
    pub fn train(
        photos: &[std::path::PathBuf],
        words: usize,
        per_image: usize,
    ) -> Result<Self, FeatureError> {
        let settings = trestle_vision::features::Settings {
            max_side: 1600,
            max_features: (per_image * 4) as i32,
            // OpenCV's default, as models/vocabulary.bin was made.
            contrast: 0.04,
        };
        let mut samples = Vec::new();
        for path in photos {
            let f = trestle_vision::features::extract(path, settings, |_, _| true)?;
            let step = (f.descriptors.len() / per_image.max(1)).max(1);
            samples.extend(f.descriptors.iter().step_by(step).take(per_image).copied());
        }
        if samples.len() < words {
            return Err(FeatureError::Format(format!(
                "{} descriptors cannot make {words} words",
                samples.len()
            )));
        }
        Self::build(&samples, words)
    }

    /// The word of each descriptor.
    pub fn assign(&mut self, features: &Features) -> Result<Vec<u32>, FeatureError> {
        if features.descriptors.is_empty() {
            return Ok(vec![]);
        }
        let query = features.descriptor_mat()?;
        let mut found = Vector::<DMatch>::new();
        self.matcher
            .match_(&query, &mut found, &opencv::core::no_array())?;
        Ok(found.iter().map(|m| m.train_idx as u32).collect())
    }

    /// `TRVOC001`, word count, then the centres (f32 LE).
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&(self.len() as u32).to_le_bytes());
        for v in &self.centres {
            out.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(path, out)
    }

    pub fn load(path: &Path) -> Result<Self, FeatureError> {
        let bytes = std::fs::read(path)
            .map_err(|e| FeatureError::Format(format!("{}: {e}", path.display())))?;
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            return Err(FeatureError::Format(format!(
                "{} is not a vocabulary file",
                path.display()
            )));
        }
        let n = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
        if n == 0 || bytes.len() != 12 + n * 128 * 4 {
            return Err(FeatureError::Format(format!(
                "{} is truncated",
                path.display()
            )));
        }
        let centres = bytes[12..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        Self::from_centres(centres)
    }
}
