//! A run directory:
//! * `run.json`: the resolved configuration, where it came from, and the benchmark;
//! * `checkpoints/iter-NNNNNN/`: checkpoints in the core format (servable as they are);
//! * `resume/iter-NNNNNN/`: beside each checkpoint, what resume needs besides the model:
//!   `state.json` (iteration, frames, p_v, RNG stream, reward normaliser, ...) and
//!   `tensors.safetensors` (both optimisers' moments and the VAE buffer);
//! * `metrics.jsonl`, TensorBoard event files, and `eval/` with tables and plots.
//!
//! Both directories of an iteration are written atomically (temporary name + rename), the
//! resume state first; `resume` takes the newest iteration that has both, so a run killed
//! while saving continues from the previous complete checkpoint.

use crate::train::{TrainState, Trainer};
use anyhow::Context;
use sdvt_core::checkpoint::{self, BenchmarkRecord, CheckpointInfo};
use sdvt_core::{Config, ConfigSource, Dims};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};
use tch::Tensor;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    pub config: Config,
    pub source: ConfigSource,
    pub benchmark: BenchmarkRecord,
    pub dims: Dims,
}

#[derive(Debug, Serialize, Deserialize)]
struct ResumeFile {
    state: TrainState,
    checkpoint_sha256: String,
}

pub struct RunDir {
    pub root: PathBuf,
}

fn iteration_name(iteration: u64) -> String {
    format!("iter-{iteration:06}")
}

/// The commit this trainer was built from (absent when built outside a git checkout).
pub fn git_commit() -> Option<String> {
    option_env!("SDVT_GIT_COMMIT").map(str::to_owned)
}

impl RunDir {
    /// Create a new run directory; refuses one that already holds a run.
    pub fn create(root: &Path, info: &RunInfo) -> anyhow::Result<Self> {
        let run_file = root.join("run.json");
        anyhow::ensure!(
            !run_file.exists(),
            "{} already holds a run; use `sdvt-train resume {}`",
            root.display(),
            root.display()
        );
        fs::create_dir_all(root).with_context(|| format!("cannot create {}", root.display()))?;
        fs::write(&run_file, serde_json::to_vec_pretty(info)?)
            .with_context(|| format!("cannot write {}", run_file.display()))?;
        Ok(Self { root: root.to_path_buf() })
    }

    pub fn open(root: &Path) -> anyhow::Result<(Self, RunInfo)> {
        let run_file = root.join("run.json");
        let text = fs::read(&run_file)
            .with_context(|| format!("{} is not a run directory (no readable run.json)", root.display()))?;
        let info: RunInfo =
            serde_json::from_slice(&text).with_context(|| format!("{}: malformed", run_file.display()))?;
        Ok((Self { root: root.to_path_buf() }, info))
    }

    pub fn checkpoint_dir(&self, iteration: u64) -> PathBuf {
        self.root.join("checkpoints").join(iteration_name(iteration))
    }

    fn resume_dir(&self, iteration: u64) -> PathBuf {
        self.root.join("resume").join(iteration_name(iteration))
    }

    /// Save the model and the resume state at the trainer's current iteration.
    pub fn save(&self, trainer: &Trainer, info: &RunInfo) -> anyhow::Result<PathBuf> {
        let iteration = trainer.state.iteration;
        let checkpoint_dir = self.checkpoint_dir(iteration);
        let resume_dir = self.resume_dir(iteration);
        if checkpoint_dir.exists() && resume_dir.exists() {
            return Ok(checkpoint_dir);
        }
        let checkpoint_info = CheckpointInfo {
            source: info.source.clone(),
            benchmark: info.benchmark.clone(),
            frames: trainer.state.frames,
            wall_time_s: trainer.state.wall_time_s,
            git_commit: git_commit(),
        };
        // The checkpoint's sha256 is known only after writing it: write it to a scratch
        // name first, then the resume state that names it, then move the checkpoint in place.
        let parent = checkpoint_dir.parent().expect("checkpoint dirs have a parent");
        fs::create_dir_all(parent)?;
        let staged = parent.join(format!(".staged-{}", iteration_name(iteration)));
        if staged.exists() {
            fs::remove_dir_all(&staged)?;
        }
        let sha = checkpoint::save(&trainer.model, &checkpoint_info, &staged)?;

        let resume_parent = resume_dir.parent().expect("resume dirs have a parent");
        fs::create_dir_all(resume_parent)?;
        let tmp = resume_parent.join(format!(".{}.tmp-{}", iteration_name(iteration), std::process::id()));
        if tmp.exists() {
            fs::remove_dir_all(&tmp)?;
        }
        fs::create_dir(&tmp)?;
        let mut tensors = trainer.policy_optimiser.state("policy_optimiser");
        if let Some(vae) = &trainer.vae_optimiser {
            tensors.extend(vae.state("vae_optimiser"));
        }
        tensors.extend(trainer.vae_buffer.state());
        Tensor::write_safetensors(&tensors, tmp.join("tensors.safetensors"))?;
        let resume = ResumeFile { state: trainer.state.clone(), checkpoint_sha256: sha };
        fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(&resume)?)?;
        sdvt_core::test_hooks::pause_if_requested("resume-before-rename");
        fs::rename(&tmp, &resume_dir)?;
        fs::rename(&staged, &checkpoint_dir)?;
        Ok(checkpoint_dir)
    }

    /// Iterations with a complete checkpoint and resume state, oldest first.
    pub fn complete_iterations(&self) -> Vec<u64> {
        let parse = |dir: PathBuf| -> Vec<u64> {
            fs::read_dir(dir)
                .map(|entries| {
                    entries.filter_map(|e| e.ok()?.file_name().to_str()?.strip_prefix("iter-")?.parse().ok()).collect()
                })
                .unwrap_or_default()
        };
        let resumable = parse(self.root.join("resume"));
        let mut done: Vec<u64> =
            parse(self.root.join("checkpoints")).into_iter().filter(|i| resumable.contains(i)).collect();
        done.sort_unstable();
        done
    }

    /// Restore `trainer` (freshly built from run.json) from the newest complete iteration.
    pub fn restore(&self, trainer: &mut Trainer) -> anyhow::Result<u64> {
        let iteration = *self
            .complete_iterations()
            .last()
            .ok_or_else(|| anyhow::anyhow!("{}: no complete checkpoint to resume from", self.root.display()))?;
        let loaded = checkpoint::load(&self.checkpoint_dir(iteration), trainer.model.device())?;
        let resume_dir = self.resume_dir(iteration);
        let state_path = resume_dir.join("state.json");
        let resume: ResumeFile = serde_json::from_slice(
            &fs::read(&state_path).with_context(|| format!("cannot read {}", state_path.display()))?,
        )
        .with_context(|| format!("{}: malformed", state_path.display()))?;
        anyhow::ensure!(
            resume.checkpoint_sha256 == loaded.sha256,
            "{} belongs to another checkpoint than {}",
            state_path.display(),
            self.checkpoint_dir(iteration).display()
        );
        tch::no_grad(|| -> anyhow::Result<()> {
            let target = trainer.model.vs.variables();
            for (name, var) in loaded.model.vs.variables() {
                let mut dst = target
                    .get(&name)
                    .ok_or_else(|| anyhow::anyhow!("checkpoint tensor {name} unknown"))?
                    .shallow_clone();
                dst.copy_(&var);
            }
            Ok(())
        })?;
        trainer.model.policy.set_normalisers(loaded.manifest.normalisers.clone());
        let tensors: HashMap<String, Tensor> =
            Tensor::read_safetensors(resume_dir.join("tensors.safetensors"))?.into_iter().collect();
        trainer.policy_optimiser.load_state("policy_optimiser", &tensors)?;
        if let Some(vae) = trainer.vae_optimiser.as_mut() {
            vae.load_state("vae_optimiser", &tensors)?;
        }
        trainer.vae_buffer.load_state(&tensors)?;
        trainer.rng = sdvt_core::noise::NoiseStream::from_position(resume.state.rng);
        trainer.state = resume.state;
        Ok(iteration)
    }
}
