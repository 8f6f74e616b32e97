//! Which objects of an image condition slots, as CTRL-O's `SelectConditioningInfoVG` chooses them
//! (docs/stage1.md#which-objects-condition-slots): with `n` named instances and `K` slots, all `n`
//! in order if `n ≤ K`, otherwise `K` drawn uniformly without replacement. Conditioned slots come
//! first; the remaining `K − n` are free (name "other", index −1, mask 0).
//!
//! The random draw comes from the caller's RNG, so that a training run decides its stream (and can
//! save and restore it) and the same seed gives the same selection.

use rand::Rng;

use super::FREE_NAME;

/// CTRL-O's and STORM's slot count.
pub const DEFAULT_SLOTS: usize = 7;

/// The conditioning of `num_slots` slots for one image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NounSelection {
    /// Per conditioned slot (the first `names.len()` slots), the instance it is bound to.
    pub instances: Vec<usize>,
    /// Per conditioned slot, that instance's name.
    pub names: Vec<String>,
    pub num_slots: usize,
}

impl NounSelection {
    pub fn num_conditioned(&self) -> usize {
        self.instances.len()
    }

    pub fn num_free(&self) -> usize {
        self.num_slots - self.instances.len()
    }

    /// Per slot 1 if conditioned (CTRL-O's `contrastive_loss_mask`).
    pub fn mask(&self) -> Vec<u8> {
        (0..self.num_slots)
            .map(|k| (k < self.instances.len()) as u8)
            .collect()
    }

    /// Per slot the bound instance, −1 for free slots (CTRL-O's `selected_indices`).
    pub fn selected_indices(&self) -> Vec<i64> {
        (0..self.num_slots)
            .map(|k| self.instances.get(k).map_or(-1, |&i| i as i64))
            .collect()
    }

    /// Per slot the name, [`FREE_NAME`] for free slots (CTRL-O's padded `name`).
    pub fn slot_names(&self) -> Vec<String> {
        (0..self.num_slots)
            .map(|k| {
                self.names
                    .get(k)
                    .map_or(FREE_NAME, String::as_str)
                    .to_string()
            })
            .collect()
    }
}

/// Select the conditioning nouns among the per-instance `names` (e.g. [`super::ImageRecord::names`]).
/// Instances named [`FREE_NAME`] (VG-COCO instances no annotation names) are never chosen.
pub fn select_nouns<R: Rng + ?Sized>(
    names: &[String],
    num_slots: usize,
    rng: &mut R,
) -> NounSelection {
    let candidates: Vec<usize> = (0..names.len())
        .filter(|&i| names[i] != FREE_NAME)
        .collect();
    let instances: Vec<usize> = if candidates.len() <= num_slots {
        candidates
    } else {
        // The draw's own order is kept, as `np.random.choice(n, K, replace=False)` keeps it.
        rand::seq::index::sample(rng, candidates.len(), num_slots)
            .into_iter()
            .map(|j| candidates[j])
            .collect()
    };
    let names = instances.iter().map(|&i| names[i].clone()).collect();
    NounSelection {
        instances,
        names,
        num_slots,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn few_objects_are_all_conditioned_in_order() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let s = select_nouns(&names(&["red cube", "other", "blue ball"]), 7, &mut rng);
        assert_eq!(s.instances, vec![0, 2]);
        assert_eq!(s.num_free(), 5);
        assert_eq!(s.mask(), vec![1, 1, 0, 0, 0, 0, 0]);
        assert_eq!(s.selected_indices(), vec![0, 2, -1, -1, -1, -1, -1]);
        assert_eq!(s.slot_names()[1], "blue ball");
        assert_eq!(s.slot_names()[2], FREE_NAME);
    }

    #[test]
    fn many_objects_fill_every_slot_without_repeats() {
        let many: Vec<String> = (0..20).map(|i| format!("thing {i}")).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let s = select_nouns(&many, 7, &mut rng);
        assert_eq!(s.num_conditioned(), 7);
        assert_eq!(s.num_free(), 0);
        let mut sorted = s.instances.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), 7);
        assert!(s.instances.iter().all(|&i| i < 20));
        for (k, &i) in s.instances.iter().enumerate() {
            assert_eq!(s.names[k], many[i]);
        }
    }
}
