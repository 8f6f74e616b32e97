//! Training windows over demonstration episodes (paper §III-C: a 4-frame history, a chunk of 10
//! future actions), indexed as LeRobot's `delta_timestamps` are: window `i` is step `t` of one
//! episode; its frames are `t − h + 1 … t` and its actions `t … t + c − 1`, each index clamped
//! into the episode, with a pad flag where the clamp moved it (`observation_is_pad`,
//! `action_is_pad`). Padded history frames repeat the first frame; padded actions repeat the
//! last one and are masked out of the loss. Pure: no I/O.

/// History length and chunk size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowSpec {
    pub history: usize,
    pub chunk: usize,
}

/// One training sample's indices, relative to its episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Window {
    pub episode: usize,
    /// The current step.
    pub t: usize,
    /// `history` frame indices, oldest first, the last being `t`.
    pub frames: Vec<usize>,
    pub frame_is_pad: Vec<bool>,
    /// `chunk` action indices, the first being `t`.
    pub actions: Vec<usize>,
    pub action_is_pad: Vec<bool>,
}

/// Every (episode, step) of a dataset as one flat index.
#[derive(Debug, Clone)]
pub struct WindowIndex {
    spec: WindowSpec,
    lengths: Vec<usize>,
    /// `starts[e]`: the flat index of episode e's first step.
    starts: Vec<usize>,
    total: usize,
}

impl WindowIndex {
    /// Episodes of the given lengths (each at least 1 step).
    pub fn new(lengths: &[usize], spec: WindowSpec) -> Self {
        let mut starts = Vec::with_capacity(lengths.len());
        let mut total = 0;
        for &l in lengths {
            starts.push(total);
            total += l;
        }
        Self {
            spec,
            lengths: lengths.to_vec(),
            starts,
            total,
        }
    }

    pub fn len(&self) -> usize {
        self.total
    }

    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    pub fn spec(&self) -> WindowSpec {
        self.spec
    }

    /// The flat index of episode `e`'s step 0 (frames of all episodes laid end to end).
    pub fn start(&self, e: usize) -> usize {
        self.starts[e]
    }

    /// The flat indices of episode `e`'s windows (one per step), which are also its frames'.
    pub fn episode_windows(&self, e: usize) -> std::ops::Range<usize> {
        self.starts[e]..self.starts[e] + self.lengths[e]
    }

    /// Window `i` (`i < len()`).
    pub fn get(&self, i: usize) -> Window {
        assert!(i < self.total, "window {i} of {}", self.total);
        let episode = self.starts.partition_point(|&s| s <= i) - 1;
        let t = i - self.starts[episode];
        let len = self.lengths[episode] as i64;
        let clamp = |j: i64| -> (usize, bool) {
            if j < 0 {
                (0, true)
            } else if j >= len {
                ((len - 1) as usize, true)
            } else {
                (j as usize, false)
            }
        };
        let h = self.spec.history as i64;
        let (frames, frame_is_pad) = (0..h).map(|k| clamp(t as i64 - h + 1 + k)).unzip();
        let (actions, action_is_pad) = (0..self.spec.chunk as i64)
            .map(|k| clamp(t as i64 + k))
            .unzip();
        Window {
            episode,
            t,
            frames,
            frame_is_pad,
            actions,
            action_is_pad,
        }
    }
}

/// Episodes held out for validation, as a flag per episode: of each task, the last `per_task`
/// in the dataset's order (`storm collect` writes a task's episodes in seed order, so these are
/// its last seeds). Holding out per task keeps a multi-task run's validation covering every
/// task. Refused when a task would keep no training episode; the error names it.
pub fn held_out_episodes(tasks: &[&str], per_task: usize) -> Result<Vec<bool>, String> {
    let mut held = vec![false; tasks.len()];
    let mut seen: Vec<&str> = Vec::new();
    for &t in tasks {
        if !seen.contains(&t) {
            seen.push(t);
        }
    }
    for task in seen {
        let eps: Vec<usize> = (0..tasks.len()).filter(|&e| tasks[e] == task).collect();
        if per_task >= eps.len() {
            return Err(format!(
                "holding out {per_task} episode(s) per task leaves task {task} ({} episode(s)) none to train on",
                eps.len()
            ));
        }
        for &e in &eps[eps.len() - per_task..] {
            held[e] = true;
        }
    }
    Ok(held)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPEC: WindowSpec = WindowSpec {
        history: 4,
        chunk: 10,
    };

    #[test]
    fn the_last_episodes_of_each_task_are_held_out() {
        let tasks = ["a", "a", "b", "a", "b", "b"];
        assert_eq!(held_out_episodes(&tasks, 0).unwrap(), vec![false; 6]);
        assert_eq!(
            held_out_episodes(&tasks, 1).unwrap(),
            vec![false, false, false, true, false, true]
        );
        assert_eq!(
            held_out_episodes(&tasks, 2).unwrap(),
            vec![false, true, false, true, true, true]
        );
        let e = held_out_episodes(&tasks, 3).unwrap_err();
        assert!(e.contains("task a (3 episode(s))"), "{e}");
        let ix = WindowIndex::new(&[12, 5], SPEC);
        assert_eq!(ix.episode_windows(0), 0..12);
        assert_eq!(ix.episode_windows(1), 12..17);
    }

    #[test]
    fn first_step_pads_the_history_with_the_first_frame() {
        let ix = WindowIndex::new(&[12, 5], SPEC);
        let w = ix.get(0);
        assert_eq!((w.episode, w.t), (0, 0));
        assert_eq!(w.frames, vec![0, 0, 0, 0]);
        assert_eq!(w.frame_is_pad, vec![true, true, true, false]);
        assert_eq!(w.actions, (0..10).collect::<Vec<_>>());
        assert!(w.action_is_pad.iter().all(|p| !p));
    }

    #[test]
    fn last_steps_pad_the_chunk_with_the_last_action() {
        let ix = WindowIndex::new(&[12, 5], SPEC);
        let w = ix.get(11);
        assert_eq!((w.episode, w.t), (0, 11));
        assert_eq!(w.frames, vec![8, 9, 10, 11]);
        assert_eq!(w.frame_is_pad, vec![false; 4]);
        assert_eq!(w.actions, vec![11; 10]);
        let mut pad = vec![true; 10];
        pad[0] = false;
        assert_eq!(w.action_is_pad, pad);
    }

    #[test]
    fn windows_never_cross_into_the_next_episode() {
        let ix = WindowIndex::new(&[12, 5], SPEC);
        assert_eq!(ix.len(), 17);
        let w = ix.get(12);
        assert_eq!((w.episode, w.t), (1, 0));
        assert_eq!(w.frames, vec![0, 0, 0, 0]);
        let w = ix.get(14);
        assert_eq!(w.t, 2);
        assert_eq!(w.frames, vec![0, 0, 1, 2]);
        assert_eq!(w.frame_is_pad, vec![true, false, false, false]);
        assert_eq!(w.actions, vec![2, 3, 4, 4, 4, 4, 4, 4, 4, 4]);
        assert_eq!(w.action_is_pad.iter().filter(|p| **p).count(), 7);
        assert_eq!(ix.start(1), 12);
    }
}
