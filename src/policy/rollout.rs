//! A trained policy in the episode loop: [`LearnedPolicy`] loads an exported policy folder
//! ([`super::export`]) with its frozen backbones and (refined) slot module, and turns each
//! observation into an action, as LeRobot's `select_action` does: frames are kept for the
//! 4-frame history (the first frame repeated at the start of an episode, as in training), the
//! network is queried when the action queue is empty and its chunk's first `n_action_steps`
//! actions are queued; with temporal ensembling (ACT) it is queried every step and the
//! overlapping predictions for the current step are averaged with weights `exp(−k·i)`, i = 0 the
//! oldest. Frames are encoded lazily, only when a query needs them.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;

use super::export::PolicyInfo;
use super::mask_encoding::MaskEncoder;
use super::net::{PolicyInput, PolicyNet};
use super::visual::VisualKind;
use super::visual_model::{FrameInputs, TextEmbeddings, VisualModel};
use super::{Observation, Policy, PolicyError, SlotView};
use crate::checkpoint::load_varmap;
use crate::data::image::RgbImage;
use crate::data::nouns_select::select_nouns;
use crate::nn::init::trainable;
use crate::pipeline::{load_module, BackboneOverrides, FrozenModels, ModuleInfo};
use crate::slots::{noun_rng, SlotInit};
use crate::util::rng::Rng;

fn file_err(path: &Path, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// One frame of the history: what the policy saw, and its visual tokens once computed.
struct HistFrame {
    image: Option<RgbImage>,
    state: Vec<f64>,
    proprio: Vec<f32>,
    tokens: Option<Tensor>,
}

pub struct LearnedPolicy {
    dir: PathBuf,
    info: PolicyInfo,
    models: FrozenModels,
    visual: VisualModel,
    net: PolicyNet,
    text: TextEmbeddings,
    device: Device,
    // Per episode.
    task: Option<Tensor>,
    init: Option<SlotInit>,
    noise: Rng,
    history: VecDeque<HistFrame>,
    queue: VecDeque<Vec<f32>>,
    /// Temporal ensembling: predictions (normalised) for future steps, keyed by absolute step.
    ensemble: BTreeMap<usize, Vec<Vec<f32>>>,
    t: usize,
    /// Slot `k`'s name this episode (its noun, or `slot k`), and the masks of the newest frame.
    slot_labels: Vec<String>,
    view: Option<SlotView>,
    /// Network queries since the last reset (for tests and benchmarks).
    pub queries: usize,
    /// The inputs of the last query (what the policy network saw).
    pub last_input: Option<PolicyInput>,
}

impl LearnedPolicy {
    pub fn load(dir: &Path, device: &Device) -> Result<Self, PolicyError> {
        Self::load_with(dir, &BackboneOverrides::default(), device)
    }

    /// Load with the backbones at other locations (checked against the recorded fingerprints).
    pub fn load_with(
        dir: &Path,
        overrides: &BackboneOverrides,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        let info = PolicyInfo::read(dir)?;
        let minfo = ModuleInfo {
            slots: info.slots.clone().unwrap_or_default(),
            models: info.models.clone(),
            step: info.step,
            loss: info.loss.clone(),
            fingerprints: Some(info.fingerprints.clone()),
        };
        let models = FrozenModels::load_for(&minfo, overrides, device)
            .map_err(|e| file_err(&PolicyInfo::path(dir), e))?;
        let vk = info.policy.visual;
        let module = if vk.uses_slots() {
            Some(
                load_module(dir, device)
                    .map_err(|e| file_err(&dir.join("module.safetensors"), e))?
                    .0,
            )
        } else {
            None
        };
        let map = VarMap::new();
        let vb = trainable(&map, Rng::new(0), device);
        let mask_encoder = MaskEncoder::new(
            info.policy.mask_encoding,
            models.grid,
            vb.pp("mask_encoder"),
        )?;
        let net = PolicyNet::new(&info.policy, info.widths, vb.pp("net"))?;
        let wpath = dir.join("policy.safetensors");
        let tensors =
            candle_core::safetensors::load(&wpath, device).map_err(|e| file_err(&wpath, e))?;
        load_varmap(&map, &tensors, &wpath).map_err(|e| file_err(&wpath, e))?;
        let visual = VisualModel {
            kind: vk,
            grid: models.grid,
            pool_grid: info.policy.dinov2_grid,
            module,
            mask_encoder,
            finetuned: None,
            device: device.clone(),
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            info,
            models,
            visual,
            net,
            text: TextEmbeddings::default(),
            device: device.clone(),
            task: None,
            init: None,
            noise: Rng::new(0),
            history: VecDeque::new(),
            queue: VecDeque::new(),
            ensemble: BTreeMap::new(),
            t: 0,
            slot_labels: Vec::new(),
            view: None,
            queries: 0,
            last_input: None,
        })
    }

    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The nouns of `instruction`: recorded at training, else parsed now (spaCy).
    fn nouns(&self, instruction: &str) -> Result<Vec<String>, PolicyError> {
        match self.info.nouns.get(instruction) {
            Some(n) => Ok(n.clone()),
            None => Ok(crate::envs::nouns::nouns(instruction)?),
        }
    }

    fn frame_of(&self, obs: &Observation) -> Result<HistFrame, PolicyError> {
        let vk = self.info.policy.visual;
        let image = if vk.needs_features() {
            let cam = &self.info.camera;
            let img = obs
                .frame
                .images
                .iter()
                .find(|i| &i.camera == cam)
                .ok_or_else(|| {
                    PolicyError::Usage(format!(
                        "the policy sees camera `{cam}`; the observation has {}",
                        obs.frame
                            .images
                            .iter()
                            .map(|i| i.camera.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                })?;
            Some(RgbImage {
                width: img.width,
                height: img.height,
                data: img.rgb.clone(),
            })
        } else {
            None
        };
        if obs.frame.proprio.len() != self.info.proprio_norm.stats.dim() {
            return Err(PolicyError::Usage(format!(
                "the policy was trained on {}-d proprioception, the env gives {}",
                self.info.proprio_norm.stats.dim(),
                obs.frame.proprio.len()
            )));
        }
        Ok(HistFrame {
            image,
            state: obs.frame.state.clone(),
            proprio: self.info.proprio_norm.normalize(&obs.frame.proprio),
            tokens: None,
        })
    }

    /// Visual tokens `(1, V, C)` of one frame through the policy's [`VisualModel`], and for
    /// slot models its slot-attention masks `(1, K, N)`.
    fn encode(&mut self, f: &HistFrame) -> Result<(Option<Tensor>, Option<Tensor>), PolicyError> {
        let input = match self.info.policy.visual {
            VisualKind::None => FrameInputs::None,
            VisualKind::State => FrameInputs::State(vec![f.state.as_slice()]),
            _ => {
                let img = f.image.as_ref().expect("image kept for visual models");
                FrameInputs::Features(self.visual.features(&self.models, &[img], &self.device)?)
            }
        };
        let out = self
            .visual
            .tokens(&input, self.init.as_ref(), &mut self.noise)?;
        Ok((out.tokens, out.slots.map(|(_, m)| m)))
    }

    /// Query the network on the current history: the normalised chunk `(H, A)` as rows.
    fn query(&mut self) -> Result<Vec<Vec<f32>>, PolicyError> {
        for i in 0..self.history.len() {
            if self.history[i].tokens.is_none() && self.info.policy.visual != VisualKind::None {
                let f = std::mem::replace(
                    &mut self.history[i],
                    HistFrame {
                        image: None,
                        state: vec![],
                        proprio: vec![],
                        tokens: None,
                    },
                );
                let (tokens, masks) = self.encode(&f)?;
                // The newest frame is encoded at every query: its masks are the current view.
                if let (Some(m), true) = (masks, i + 1 == self.history.len()) {
                    let (gh, gw) = self.models.grid;
                    self.view = Some(SlotView {
                        step: self.t,
                        masks: m.flatten_all()?.to_vec1::<f32>()?,
                        grid_h: gh,
                        grid_w: gw,
                        labels: self.slot_labels.clone(),
                    });
                }
                self.history[i] = HistFrame { tokens, ..f };
            }
        }
        let t = self.info.policy.history;
        let p = self.info.proprio_norm.stats.dim();
        let prop: Vec<f32> = self
            .history
            .iter()
            .flat_map(|f| f.proprio.clone())
            .collect();
        let visual = match self.info.policy.visual {
            VisualKind::None => None,
            _ => {
                let rows: Vec<Tensor> = self
                    .history
                    .iter()
                    .map(|f| f.tokens.clone().expect("encoded"))
                    .collect();
                Some(Tensor::cat(&rows, 0)?.unsqueeze(0)?)
            }
        };
        let input = PolicyInput {
            visual,
            proprio: Tensor::from_vec(prop, (1, t, p), &self.device)?,
            task: self.task.clone().expect("reset first").unsqueeze(0)?,
        };
        self.queries += 1;
        let chunk = self.net.predict(&input)?.squeeze(0)?;
        self.last_input = Some(input);
        Ok(chunk.to_vec2::<f32>()?)
    }
}

impl Policy for LearnedPolicy {
    fn name(&self) -> String {
        self.info.policy.visual.to_string()
    }

    fn reset(&mut self, instruction: &str, seed: u64) -> Result<(), PolicyError> {
        self.task = Some(self.text.get(&self.models, instruction)?);
        if let Some(s) = &self.info.slots {
            let nouns = self.nouns(instruction)?;
            let chosen = select_nouns(&nouns, s.num_slots, &mut noun_rng(seed, 0)).names;
            self.slot_labels = (0..s.num_slots)
                .map(|k| {
                    chosen
                        .get(k)
                        .cloned()
                        .unwrap_or_else(|| format!("slot {k}"))
                })
                .collect();
            for n in &chosen {
                self.text.get(&self.models, n)?;
            }
            self.init =
                Some(
                    self.text
                        .slot_init(&[chosen], s.num_slots, s.text_dim, &self.device)?,
                );
        }
        self.noise = Rng::stream(seed, "policy-slot-noise");
        self.history.clear();
        self.queue.clear();
        self.ensemble.clear();
        self.t = 0;
        self.view = None;
        self.queries = 0;
        self.last_input = None;
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<Vec<f32>, PolicyError> {
        if self.task.is_none() {
            return Err(PolicyError::Usage("act before reset".into()));
        }
        let frame = self.frame_of(obs)?;
        self.push_frame(frame);
        let norm = self.info.action_norm.clone();
        let action = if let Some(k) = self.info.policy.temporal_ensemble {
            let chunk = self.query()?;
            for (i, a) in chunk.into_iter().enumerate() {
                self.ensemble.entry(self.t + i).or_default().push(a);
            }
            let preds = self
                .ensemble
                .remove(&self.t)
                .expect("this step was just predicted");
            self.ensemble.retain(|&s, _| s > self.t);
            let dim = preds[0].len();
            let mut sum = vec![0f64; dim];
            let mut wsum = 0f64;
            for (i, p) in preds.iter().enumerate() {
                let w = (-k * i as f64).exp();
                wsum += w;
                for (s, v) in sum.iter_mut().zip(p) {
                    *s += w * *v as f64;
                }
            }
            sum.iter().map(|s| (s / wsum) as f32).collect()
        } else {
            if self.queue.is_empty() {
                let chunk = self.query()?;
                self.queue
                    .extend(chunk.into_iter().take(self.info.policy.n_action_steps));
            }
            self.queue.pop_front().expect("queue just filled")
        };
        self.t += 1;
        Ok(norm.unnormalize(&action))
    }

    fn act_chunk(&mut self, frames: &[Observation]) -> Result<Vec<Vec<f32>>, PolicyError> {
        let (now, before) = frames
            .split_last()
            .ok_or_else(|| PolicyError::Usage("act_chunk without an observation".into()))?;
        if self.task.is_none() {
            return Err(PolicyError::Usage("act before reset".into()));
        }
        for obs in before {
            let f = self.frame_of(obs)?;
            self.push_frame(f);
        }
        // The caller executes the whole chunk before its next call, which starts a new one.
        self.queue.clear();
        let mut chunk = vec![self.act(now)?];
        while let Some(a) = self.queue.pop_front() {
            chunk.push(self.info.action_norm.unnormalize(&a));
            self.t += 1;
        }
        Ok(chunk)
    }

    fn slot_view(&self) -> Option<&SlotView> {
        self.view.as_ref()
    }
}

impl LearnedPolicy {
    /// Add the newest frame to the history (kept at `policy.history` frames).
    fn push_frame(&mut self, frame: HistFrame) {
        let h = self.info.policy.history;
        if self.history.is_empty() {
            // The first frame stands in for the frames before the episode, as in training.
            for _ in 0..h - 1 {
                self.history.push_back(HistFrame {
                    image: frame.image.clone(),
                    state: frame.state.clone(),
                    proprio: frame.proprio.clone(),
                    tokens: None,
                });
            }
        }
        self.history.push_back(frame);
        while self.history.len() > h {
            self.history.pop_front();
        }
    }
}

/// A policy by name or folder: `expert`, `zero`, `random`, or a `storm train-policy` run.
pub fn load_policy(
    spec: &str,
    env: &str,
    task: &str,
    action_dim: usize,
    device: &Device,
) -> Result<Box<dyn Policy>, PolicyError> {
    if super::fixed::FIXED.contains(&spec) {
        return super::fixed::fixed(spec, env, task, action_dim);
    }
    let dir = Path::new(spec);
    if !PolicyInfo::path(dir).is_file() {
        return Err(PolicyError::Usage(format!(
            "--policy `{spec}` is neither {} nor a policy folder ({} not found)",
            super::fixed::FIXED.join(", "),
            PolicyInfo::path(dir).display()
        )));
    }
    let p = LearnedPolicy::load(dir, device)?;
    let info = p.info();
    if info.env != env {
        return Err(PolicyError::Usage(format!(
            "{}: trained on {} demonstrations, asked to act in {env}",
            dir.display(),
            info.env
        )));
    }
    if info.action_dim != action_dim {
        return Err(PolicyError::Usage(format!(
            "{}: the policy outputs {}-d actions, {task} takes {action_dim}",
            dir.display(),
            info.action_dim
        )));
    }
    Ok(Box::new(p))
}
