//! Defect chains: connected components of defect matches (union-find), with chain ids that
//! stay stable as chains grow, merge or split.

use std::collections::{BTreeMap, HashMap, HashSet};

/// Union-find over the items 0..n: which are joined, directly or through others.
pub struct Joined {
    parent: Vec<usize>,
}

impl Joined {
    pub fn new(n: usize) -> Self {
        Self {
            parent: (0..n).collect(),
        }
    }

    /// The representative of `i`'s group: the same for every member, the smallest index of it.
    pub fn root(&mut self, mut i: usize) -> usize {
        while self.parent[i] != i {
            self.parent[i] = self.parent[self.parent[i]];
            i = self.parent[i];
        }
        i
    }

    /// Joins the groups of `i` and `j`; false where they were one group already.
    pub fn join(&mut self, i: usize, j: usize) -> bool {
        let (ri, rj) = (self.root(i), self.root(j));
        if ri == rj {
            return false;
        }
        self.parent[ri.max(rj)] = ri.min(rj);
        true
    }
}

/// Connected components of the graph with these edges; each sorted, ordered by first member.
pub fn components(edges: &[(i64, i64)]) -> Vec<Vec<i64>> {
    let mut parent: HashMap<i64, i64> = HashMap::new();
    fn find(parent: &mut HashMap<i64, i64>, x: i64) -> i64 {
        let p = *parent.entry(x).or_insert(x);
        if p == x {
            return x;
        }
        let root = find(parent, p);
        parent.insert(x, root);
        root
    }
    for &(a, b) in edges {
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        if ra != rb {
            // The smaller id becomes the root: deterministic whatever the edge order.
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            parent.insert(hi, lo);
        }
    }
    let nodes: Vec<i64> = parent.keys().copied().collect();
    let mut groups: BTreeMap<i64, Vec<i64>> = BTreeMap::new();
    for n in nodes {
        let r = find(&mut parent, n);
        groups.entry(r).or_default().push(n);
    }
    let mut out: Vec<Vec<i64>> = groups.into_values().collect();
    for g in &mut out {
        g.sort_unstable();
    }
    out.sort_by_key(|g| g[0]);
    out
}

/// For each component, the existing chain id it keeps (None: a new chain). Larger components
/// choose first, each taking the chain most of its members belonged to (the older id on ties).
pub fn keep_ids(components: &[Vec<i64>], previous: &HashMap<i64, i64>) -> Vec<Option<i64>> {
    let mut order: Vec<usize> = (0..components.len()).collect();
    order.sort_by(|&a, &b| {
        components[b]
            .len()
            .cmp(&components[a].len())
            .then(components[a][0].cmp(&components[b][0]))
    });
    let mut taken = HashSet::new();
    let mut out = vec![None; components.len()];
    for i in order {
        let mut counts: BTreeMap<i64, usize> = BTreeMap::new();
        for d in &components[i] {
            if let Some(&c) = previous.get(d) {
                *counts.entry(c).or_default() += 1;
            }
        }
        let best = counts
            .into_iter()
            .filter(|(c, _)| !taken.contains(c))
            .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)));
        if let Some((c, _)) = best {
            taken.insert(c);
            out[i] = Some(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_of_edges() {
        let c = components(&[(5, 3), (3, 9), (1, 2), (9, 5)]);
        assert_eq!(c, vec![vec![1, 2], vec![3, 5, 9]]);
        assert!(components(&[]).is_empty());
    }

    #[test]
    fn ids_survive_growth_merge_and_split() {
        let previous: HashMap<i64, i64> = [(1, 100), (2, 100), (3, 200), (4, 200), (5, 200)]
            .into_iter()
            .collect();
        // Growth: chain 100 gains detection 6.
        assert_eq!(keep_ids(&[vec![1, 2, 6]], &previous), vec![Some(100)]);
        // Merge: the merged chain keeps the id most of its members had.
        assert_eq!(keep_ids(&[vec![1, 2, 3, 4, 5]], &previous), vec![Some(200)]);
        // Split: the larger part keeps the id, the rest is new.
        assert_eq!(
            keep_ids(&[vec![3], vec![4, 5]], &previous),
            vec![None, Some(200)]
        );
        // Brand new.
        assert_eq!(keep_ids(&[vec![7, 8]], &previous), vec![None]);
    }
}
