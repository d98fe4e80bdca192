//! Bags of visual words and S_SIFT: the cosine of TF-IDF weighted word histograms.

use std::collections::{BTreeMap, HashMap};

/// Word -> count for one photo.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Bag(pub BTreeMap<u32, u32>);

impl Bag {
    pub fn from_words(words: &[u32]) -> Self {
        let mut counts = BTreeMap::new();
        for &w in words {
            *counts.entry(w).or_insert(0) += 1;
        }
        Self(counts)
    }

    /// Pairs of little-endian u32 (word, count).
    pub fn encode(&self) -> Vec<u8> {
        self.0
            .iter()
            .flat_map(|(w, c)| w.to_le_bytes().into_iter().chain(c.to_le_bytes()))
            .collect()
    }

    pub fn decode(bytes: &[u8]) -> Option<Self> {
        if !bytes.len().is_multiple_of(8) {
            return None;
        }
        let u = |b: &[u8]| u32::from_le_bytes(b.try_into().expect("4 bytes"));
        Some(Self(
            bytes
                .chunks_exact(8)
                .map(|c| (u(&c[..4]), u(&c[4..])))
                .collect(),
        ))
    }
}

/// TF-IDF over a set of photos (an asset's inverted file), rebuilt from their bags.
pub struct Weights {
    idf: HashMap<u32, f64>,
}

impl Weights {
    pub fn new<'a>(bags: impl IntoIterator<Item = &'a Bag>) -> Self {
        let mut df: HashMap<u32, usize> = HashMap::new();
        let mut n = 0usize;
        for bag in bags {
            n += 1;
            for &w in bag.0.keys() {
                *df.entry(w).or_default() += 1;
            }
        }
        let idf = df
            .into_iter()
            .map(|(w, d)| (w, ((n as f64 + 1.0) / (d as f64 + 0.5)).ln().max(0.0)))
            .collect();
        Self { idf }
    }

    /// L2-normalised TF-IDF vector.
    pub fn vector(&self, bag: &Bag) -> HashMap<u32, f64> {
        let total: u32 = bag.0.values().sum();
        let mut v: HashMap<u32, f64> = bag
            .0
            .iter()
            .map(|(w, &c)| {
                (
                    *w,
                    f64::from(c) / f64::from(total.max(1))
                        * self.idf.get(w).copied().unwrap_or(0.0),
                )
            })
            .collect();
        let norm = v.values().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 0.0 {
            v.values_mut().for_each(|x| *x /= norm);
        }
        v
    }
}

pub fn cosine(a: &HashMap<u32, f64>, b: &HashMap<u32, f64>) -> f64 {
    let (small, large) = if a.len() < b.len() { (a, b) } else { (b, a) };
    small
        .iter()
        .filter_map(|(w, x)| large.get(w).map(|y| x * y))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_rare_words_score_higher_than_common_ones() {
        let a = Bag::from_words(&[1, 2, 3, 3, 9]);
        let b = Bag::from_words(&[1, 2, 3, 9]);
        let c = Bag::from_words(&[1, 2, 4, 5]);
        let d = Bag::from_words(&[1, 2, 6, 7]);
        let w = Weights::new([&a, &b, &c, &d]);
        let (va, vb, vc) = (w.vector(&a), w.vector(&b), w.vector(&c));
        assert!(cosine(&va, &vb) > cosine(&va, &vc));
        assert!((cosine(&va, &va) - 1.0).abs() < 1e-9);
        assert_eq!(Bag::decode(&a.encode()), Some(a));
        assert_eq!(Bag::decode(&[1, 2, 3]), None);
    }
}
