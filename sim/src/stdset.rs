//! Iteration order of GCC libstdc++'s `std::unordered_set<int>`.
//!
//! EvoGym stores each object's surface voxels and the neighbour sets used to build
//! its bounding-box tree in `std::unordered_set<int>` and iterates them. The
//! iteration order decides the tree's shape, and the tree decides the order in
//! which contact forces are summed, so reproducing EvoGym bit for bit needs the
//! same order. libstdc++ keeps all elements in one singly linked list, grouped
//! by bucket (`key % bucket_count` for `int`); a key inserted into an empty
//! bucket goes to the front of the list, otherwise in front of its bucket's
//! first element; a rehash rebuilds the list by the same rule. The bucket count
//! grows along the table below (measured from GCC 12's libstdc++, max load
//! factor 1). This emulation is only used at construction, on small sets.

/// Bucket counts libstdc++ moves through as a set grows by insertion
/// (`_Prime_rehash_policy`, max load factor 1.0).
const BUCKET_GROWTH: [usize; 15] = [
    13, 29, 59, 127, 257, 541, 1109, 2357, 5087, 10273, 20753, 42043, 85229, 172933, 351061,
];

/// A set of non-negative integers that iterates like libstdc++'s `unordered_set<int>`.
#[derive(Clone, Debug, Default)]
pub(crate) struct StdIntSet {
    /// Elements in iteration order.
    list: Vec<usize>,
    bucket_count: usize,
}

impl StdIntSet {
    pub(crate) fn new() -> StdIntSet {
        StdIntSet {
            list: Vec::new(),
            bucket_count: 1,
        }
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    pub(crate) fn contains(&self, key: usize) -> bool {
        self.list.contains(&key)
    }

    pub(crate) fn iter(&self) -> impl Iterator<Item = usize> + '_ {
        self.list.iter().copied()
    }

    pub(crate) fn insert(&mut self, key: usize) {
        if self.contains(key) {
            return;
        }
        if self.list.len() + 1 > self.capacity() {
            let next = BUCKET_GROWTH
                .iter()
                .copied()
                .find(|&b| b > self.bucket_count)
                .unwrap_or(self.bucket_count * 2 + 1);
            self.rehash(next);
        }
        let pos = self.insert_position(&self.list, key);
        self.list.insert(pos, key);
    }

    pub(crate) fn remove(&mut self, key: usize) {
        if let Some(p) = self.list.iter().position(|&k| k == key) {
            self.list.remove(p);
        }
    }

    /// Elements the current buckets hold before libstdc++ grows them.
    fn capacity(&self) -> usize {
        // A fresh set has one bucket and a resize threshold of 0.
        if self.bucket_count == 1 {
            0
        } else {
            self.bucket_count
        }
    }

    fn insert_position(&self, list: &[usize], key: usize) -> usize {
        let b = key % self.bucket_count;
        list.iter()
            .position(|&k| k % self.bucket_count == b)
            .unwrap_or(0)
    }

    fn rehash(&mut self, buckets: usize) {
        let old = std::mem::take(&mut self.list);
        self.bucket_count = buckets;
        let mut list = Vec::with_capacity(old.len() + 1);
        for k in old {
            let pos = self.insert_position(&list, k);
            list.insert(pos, k);
        }
        self.list = list;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_libstdcxx_order() {
        // Order printed by a GCC 12 program doing the same inserts and erase.
        let mut s = StdIntSet::new();
        for v in [5, 3, 17, 30, 2, 44, 1, 0, 13, 26, 39, 8, 9, 10, 11, 12] {
            s.insert(v);
        }
        s.remove(17);
        s.insert(100);
        s.insert(4);
        let got: Vec<usize> = s.iter().collect();
        assert_eq!(
            got,
            vec![4, 12, 11, 5, 44, 3, 2, 30, 1, 0, 100, 13, 26, 10, 39, 8, 9]
        );
        assert_eq!(s.bucket_count, 29);
    }
}
