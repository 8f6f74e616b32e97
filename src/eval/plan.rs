//! What an evaluation plays: the grid of (task, shift, episode) items in a fixed order, the seed
//! of each, the share of one `--shard I/N`, and the check that no evaluation seed was a
//! demonstration seed.
//!
//! Episode k of every task and shift is played from seed `seed_base + k`: a task's episodes are
//! the same initial states under every shift (a paired comparison), and a retried episode is the
//! same episode again.

use std::collections::BTreeMap;
use std::ops::Range;

use serde::{Deserialize, Serialize};

use super::EvalError;
use crate::envs::Shift;

/// One episode of the grid.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct GridItem {
    pub task: String,
    pub shift: Shift,
    pub episode: usize,
    pub seed: u64,
}

impl GridItem {
    /// The key records are matched on.
    pub fn key(&self) -> (String, Shift, usize) {
        (self.task.clone(), self.shift, self.episode)
    }
}

/// The full grid, task-major, then shift, then episode.
pub fn grid(tasks: &[String], shifts: &[Shift], episodes: usize, seed_base: u64) -> Vec<GridItem> {
    let mut v = Vec::with_capacity(tasks.len() * shifts.len() * episodes);
    for t in tasks {
        for &s in shifts {
            for k in 0..episodes {
                v.push(GridItem {
                    task: t.clone(),
                    shift: s,
                    episode: k,
                    seed: seed_base + k as u64,
                });
            }
        }
    }
    v
}

/// `--shard I/N`: item j of the grid belongs to shard j mod N. Round-robin rather than blocks,
/// so every shard gets a similar mix of tasks and shifts and the shards finish together.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    pub fn take(&self, grid: Vec<GridItem>) -> Vec<GridItem> {
        grid.into_iter()
            .enumerate()
            .filter(|(j, _)| j % self.count == self.index)
            .map(|(_, x)| x)
            .collect()
    }
}

impl std::str::FromStr for Shard {
    type Err = EvalError;
    fn from_str(s: &str) -> Result<Self, EvalError> {
        s.split_once('/')
            .and_then(|(i, n)| Some((i.parse().ok()?, n.parse().ok()?)))
            .filter(|&(i, n): &(usize, usize)| i < n)
            .map(|(index, count)| Shard { index, count })
            .ok_or_else(|| {
                EvalError::Usage(format!(
                    "bad --shard `{s}`: expected I/N with 0 <= I < N (e.g. 0/4)"
                ))
            })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// Refuse evaluation seeds that were demonstration seeds of the same task: a policy evaluated on
/// the initial states it was trained on measures memorisation. `demo_seeds` is the policy's
/// record (empty for the fixed policies).
pub fn check_seed_overlap(
    demo_seeds: &BTreeMap<String, Vec<u64>>,
    tasks: &[String],
    seeds: Range<u64>,
) -> Result<(), EvalError> {
    let mut clashes = Vec::new();
    for t in tasks {
        if let Some(demo) = demo_seeds.get(t) {
            let hit: Vec<u64> = demo.iter().copied().filter(|s| seeds.contains(s)).collect();
            if !hit.is_empty() {
                let shown: Vec<String> = hit.iter().take(5).map(u64::to_string).collect();
                clashes.push(format!(
                    "{t}: {} seed(s) ({}{})",
                    hit.len(),
                    shown.join(", "),
                    if hit.len() > 5 { ", …" } else { "" }
                ));
            }
        }
    }
    if clashes.is_empty() {
        return Ok(());
    }
    Err(EvalError::Usage(format!(
        "evaluation seeds {}..{} include demonstration seeds of the policy: {}; choose another \
         --seed-base, or pass --allow-seed-overlap to evaluate on them anyway",
        seeds.start,
        seeds.end,
        clashes.join("; ")
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_grid_in_order() {
        let tasks = vec!["a".to_string(), "b".to_string()];
        let g = grid(&tasks, &[Shift::None, Shift::Texture], 3, 100);
        assert_eq!(g.len(), 12);
        assert_eq!(
            (g[4].task.as_str(), g[4].shift, g[4].episode, g[4].seed),
            ("a", Shift::Texture, 1, 101)
        );
        let s: Shard = "1/3".parse().unwrap();
        let part = s.take(g.clone());
        assert_eq!(part.len(), 4);
        assert_eq!(part[0], g[1]);
        let mut all: Vec<GridItem> = (0..3)
            .flat_map(|i| Shard { index: i, count: 3 }.take(g.clone()))
            .collect();
        all.sort_by_key(|x| (x.task.clone(), x.shift.to_string(), x.episode));
        let mut want = g.clone();
        want.sort_by_key(|x| (x.task.clone(), x.shift.to_string(), x.episode));
        assert_eq!(all, want);
        assert!("3/3".parse::<Shard>().is_err());
        assert!("a/3".parse::<Shard>().is_err());
    }

    #[test]
    fn overlapping_demo_seeds_are_refused() {
        let mut demo = BTreeMap::new();
        demo.insert("reach-v3".to_string(), vec![0, 1000, 2000]);
        let tasks = vec!["reach-v3".to_string()];
        assert!(check_seed_overlap(&demo, &tasks, 1_000_000..1_000_050).is_ok());
        let e = check_seed_overlap(&demo, &tasks, 950..1050)
            .unwrap_err()
            .to_string();
        assert!(e.contains("reach-v3: 1 seed(s) (1000)"), "{e}");
        assert!(e.contains("--allow-seed-overlap"), "{e}");
    }
}
