//! The episode loop: one episode of a [`Policy`] in an [`Env`], the same for `storm collect`
//! (expert demonstrations), `storm rollout` and `storm eval`.
//!
//! Success is latched within the horizon (paper §IV-B: binary success per rollout): the episode
//! counts as solved from the first step at which the simulator reports success, and with
//! `stop_at_success` it ends there, as LeRobot's and LIBERO's evaluations end it.

use std::path::PathBuf;
use std::time::Instant;

use serde_json::Value;

use super::EvalError;
use crate::data::episodes::{EpisodeBuffer, Image};
use crate::envs::{Env, EpisodeSpec, Frame};
use crate::policy::{Policy, SlotView};
use crate::viz::Recorder;

#[derive(Debug, Clone, Default)]
pub struct EpisodeOptions {
    /// End the episode at its first success (the success-rate protocol) instead of playing on
    /// to the horizon.
    pub stop_at_success: bool,
    /// Keep every frame with its action, reward and success flag (for a dataset).
    pub keep_frames: bool,
    /// Keep this camera's images, first observation included (for a video).
    pub video_camera: Option<String>,
    /// With `keep_frames`: also record each frame's instance masks (`collect/rollout --masks`).
    pub masks: bool,
    /// Write a rerun recording here (a `rerun` build): the video camera's frames with the
    /// policy's slot masks drawn over them ([`Policy::slot_view`]), and the success flag.
    pub recording: Option<PathBuf>,
}

/// What one episode gave.
#[derive(Debug)]
pub struct Outcome {
    pub spec: EpisodeSpec,
    /// What the reset drew (shift parameters, LIBERO's init state).
    pub params: Value,
    /// Actions applied.
    pub steps: usize,
    /// Latched success within the horizon.
    pub success: bool,
    /// Index of the step whose result was the first success.
    pub success_step: Option<usize>,
    pub wall_s: f64,
    /// The frames, when [`EpisodeOptions::keep_frames`].
    pub buffer: Option<EpisodeBuffer>,
    /// The video camera's images, when [`EpisodeOptions::video_camera`].
    pub video: Vec<Image>,
    /// The last observation (the frame after the last action).
    pub last: Frame,
}

/// Play one episode: reset `env` to `spec`, reset `policy` with the env's instruction and the
/// episode's seed, then act until the horizon (or the first success). `on_step(t)` is called
/// before action `t` is chosen.
pub fn play_episode(
    env: &mut dyn Env,
    policy: &mut dyn Policy,
    spec: &EpisodeSpec,
    opts: &EpisodeOptions,
    mut on_step: impl FnMut(usize),
) -> Result<Outcome, EvalError> {
    let t0 = Instant::now();
    let mut obs = env.reset(spec)?;
    let params = env.episode_params().clone();
    policy.reset(env.instruction(), spec.seed)?;
    let mut buffer = opts.keep_frames.then(EpisodeBuffer::new);
    let mut video = Vec::new();
    let keep_video = |frame: &Frame, video: &mut Vec<Image>| -> Result<(), EvalError> {
        if let Some(cam) = &opts.video_camera {
            let img = frame
                .images
                .iter()
                .find(|i| &i.camera == cam)
                .ok_or_else(|| {
                    EvalError::Usage(format!(
                        "video camera `{cam}` is not rendered (cameras: {})",
                        frame
                            .images
                            .iter()
                            .map(|i| i.camera.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                })?;
            video.push(img.clone());
        }
        Ok(())
    };
    keep_video(&obs.frame, &mut video)?;
    let mut rec = EpisodeRecording::open(opts)?;
    let entities = match (opts.masks, opts.keep_frames) {
        (true, true) => Some(env.mask_entities()?),
        (true, false) => {
            return Err(EvalError::Usage(
                "instance masks are recorded with the frames: set keep_frames".into(),
            ))
        }
        (false, _) => None,
    };
    let mut steps = 0;
    let mut success_step = None;
    loop {
        on_step(steps);
        // Rendered before the step: the masks belong to the frame the action is taken in.
        let masks = match &entities {
            Some(_) => Some(env.masks()?),
            None => None,
        };
        let action = policy.act(&obs)?;
        if let Some(r) = rec.as_mut() {
            r.frame(steps, &obs.frame, policy.slot_view())?;
        }
        let step = env.step(&action)?;
        if let Some(b) = buffer.as_mut() {
            b.push(&obs.frame, &action, step.reward, step.success_now)?;
            if let (Some(e), Some(m)) = (&entities, &masks) {
                b.push_masks(e, m)?;
            }
        }
        steps += 1;
        if step.success && success_step.is_none() {
            success_step = Some(steps - 1);
        }
        if let Some(r) = &rec {
            r.success(steps - 1, step.success)?;
        }
        obs = step.observation;
        keep_video(&obs.frame, &mut video)?;
        if step.done || (opts.stop_at_success && step.success) {
            break;
        }
    }
    if let Some(r) = &rec {
        r.rec.flush()?;
    }
    Ok(Outcome {
        spec: spec.clone(),
        params,
        steps,
        success: success_step.is_some(),
        success_step,
        wall_s: t0.elapsed().as_secs_f64(),
        buffer,
        video,
        last: obs.frame,
    })
}

/// The policy that `policy` names, for the task of `sim`: one of the fixed policies (`expert`,
/// `zero`, `random`; [`crate::policy::fixed::FIXED`]) or a `storm train-policy` folder, checked
/// against the simulator's action size.
pub fn policy_for(
    policy: &str,
    sim: &mut super::sim::Sim,
    device: &candle_core::Device,
) -> Result<Box<dyn Policy>, EvalError> {
    let env = match sim {
        super::sim::Sim::MetaWorld(_) => "metaworld",
        super::sim::Sim::Libero(_) => "libero",
    };
    let task = sim.task().to_string();
    let action_dim = sim.env().action_dim();
    Ok(crate::policy::rollout::load_policy(
        policy, env, &task, action_dim, device,
    )?)
}

/// A trained policy folder's description, or `None` for a fixed policy's name; an argument that
/// is neither is an error naming both.
pub fn learned_info(policy: &str) -> Result<Option<crate::policy::export::PolicyInfo>, EvalError> {
    if crate::policy::fixed::FIXED.contains(&policy) {
        return Ok(None);
    }
    let dir = std::path::Path::new(policy);
    if !crate::policy::export::PolicyInfo::path(dir).is_file() {
        return Err(EvalError::Usage(format!(
            "--policy `{policy}`: expected one of {} or a `storm train-policy` folder (no {} there)",
            crate::policy::fixed::FIXED.join(", "),
            crate::policy::export::PolicyInfo::path(dir).display()
        )));
    }
    Ok(Some(crate::policy::export::PolicyInfo::read(dir)?))
}

/// One episode's rerun recording: per step, the camera frame the action was chosen on
/// (`episode/<camera>`), the policy's slot masks resized onto it as a segmentation image whose
/// classes are the slots' nouns (`episode/<camera>/slots`, drawn over the frame in rerun's 2D
/// view), and the latched success flag (`episode/success`).
struct EpisodeRecording {
    rec: Recorder,
    camera: String,
    /// The step of the last slot view logged: a view is logged once, when the policy encodes.
    logged: Option<usize>,
}

impl EpisodeRecording {
    fn open(opts: &EpisodeOptions) -> Result<Option<Self>, EvalError> {
        let Some(path) = &opts.recording else {
            return Ok(None);
        };
        let camera = opts.video_camera.clone().ok_or_else(|| {
            EvalError::Usage("a recording draws the video camera: set video_camera".into())
        })?;
        let rec = Recorder::to_file(Some(path), "storm-eval")?;
        Ok(Some(Self {
            rec,
            camera,
            logged: None,
        }))
    }

    fn entity(&self) -> String {
        format!("episode/{}", self.camera)
    }

    fn frame(&mut self, t: usize, frame: &Frame, view: Option<&SlotView>) -> Result<(), EvalError> {
        let Some(img) = frame.images.iter().find(|i| i.camera == self.camera) else {
            return Ok(());
        };
        let (h, w) = (img.height, img.width);
        self.rec.image(&self.entity(), t as u64, &img.rgb, h, w)?;
        if let Some(v) = view.filter(|v| self.logged != Some(v.step)) {
            let slots = format!("{}/slots", self.entity());
            if self.logged.is_none() {
                self.rec.legend(&slots, &v.labels)?;
            }
            let masks = v.resized(h, w)?;
            self.rec
                .masks(&slots, v.step as u64, &masks, v.num_slots(), h, w)?;
            self.logged = Some(v.step);
        }
        Ok(())
    }

    fn success(&self, t: usize, success: bool) -> Result<(), EvalError> {
        self.rec
            .scalar("episode/success", t as u64, if success { 1.0 } else { 0.0 })?;
        Ok(())
    }
}
