//! A trained stage-2 run as the policy folder `storm rollout`, `eval` and `serve` load
//! ([`crate::policy::export`]).

use std::collections::BTreeMap;
use std::path::Path;

use super::{Demos, Error, Result, Trainer};
use crate::backbones::Weights;
use crate::checkpoint::varmap_tensors;
use crate::pipeline::{export_module, FrozenModels, ModuleInfo};
use crate::policy::export::{PolicyInfo, POLICY_FORMAT};

/// The folder of a `dinov2-ft` policy's fine-tuned DINOv2 (Hugging Face layout).
pub const FINETUNED_DINOV2: &str = "dinov2-ft";

impl Trainer {
    pub fn info(&self, demos: &Demos, models: &FrozenModels, step: u64) -> Result<PolicyInfo> {
        let mut tasks: Vec<String> = demos.episodes.iter().map(|e| e.0.clone()).collect();
        tasks.sort();
        tasks.dedup();
        let mut demo_seeds: BTreeMap<String, Vec<u64>> = BTreeMap::new();
        let mut instructions = BTreeMap::new();
        for (task, instr, seed) in &demos.episodes {
            demo_seeds.entry(task.clone()).or_default().push(*seed);
            instructions.insert(task.clone(), instr.clone());
        }
        Ok(PolicyInfo {
            format: POLICY_FORMAT,
            policy: self.cfg.policy.clone(),
            widths: self.net.widths,
            models: self.models_cfg.portable(),
            fingerprints: models.fingerprints()?,
            precision: self.cfg.run.precision,
            slots: self.slots_cfg.clone(),
            loss: self.slots_cfg.as_ref().map(|_| self.loss_cfg.clone()),
            env: demos.env.clone(),
            tasks,
            instructions,
            nouns: self.nouns.clone(),
            camera: demos.camera.clone(),
            frame_hw: demos.frame_hw,
            image_size: demos.frame_hw.0,
            action_dim: self.net.widths.action_dim,
            cameras: vec![demos.camera.clone()],
            action_norm: self.action_norm.clone(),
            proprio_norm: self.proprio_norm.clone(),
            demo_seeds,
            demos: demos.root.clone(),
            step,
            seed: Some(self.cfg.run.seed),
        })
    }

    /// Write the policy folder into `dir` (see [`crate::policy::export`]).
    pub fn export(
        &self,
        dir: &Path,
        demos: &Demos,
        models: &FrozenModels,
        step: u64,
    ) -> Result<()> {
        crate::util::fs::save_safetensors(
            &dir.join("policy.safetensors"),
            &varmap_tensors(&self.policy_map),
        )?;
        if let Some(s) = &self.slots_cfg {
            export_module(
                dir,
                &self.module_map,
                &ModuleInfo {
                    slots: s.clone(),
                    models: self.models_cfg.clone(),
                    step,
                    loss: Some(self.loss_cfg.clone()),
                    fingerprints: Some(models.fingerprints()?),
                },
            )?;
        }
        let mut info = self.info(demos, models, step)?;
        if let Some((map, _)) = &self.backbone {
            let src = &models.dinov2_weights;
            // dinov2-ft: the fine-tuned DINOv2 as a checkpoint of its own (the source's
            // config files, these weights), which the policy then names as its DINOv2.
            let out = dir.join(FINETUNED_DINOV2);
            let io = |path: &Path| {
                let path = path.to_path_buf();
                move |e: std::io::Error| Error::File {
                    path,
                    message: e.to_string(),
                }
            };
            std::fs::create_dir_all(&out).map_err(io(&out))?;
            for name in ["config.json", "preprocessor_config.json"] {
                let (from, to) = (src.dir.join(name), out.join(name));
                if from.is_file() {
                    let bytes = std::fs::read(&from).map_err(io(&from))?;
                    crate::util::fs::atomic_write(&to, &bytes).map_err(io(&to))?;
                }
            }
            crate::util::fs::save_safetensors(
                &out.join("model.safetensors"),
                &varmap_tensors(map),
            )?;
            let w = Weights::from_path(&out)?;
            info.fingerprints.dinov2 = w.fingerprint()?;
            info.models.dinov2 = out
                .canonicalize()
                .unwrap_or_else(|_| out.clone())
                .display()
                .to_string();
        }
        info.write(dir)?;
        Ok(())
    }
}
