//! A run directory:
//! * `run.json`: the resolved configuration, where it came from, and the benchmark;
//! * `checkpoints/iter-NNNNNN/`: checkpoints in the core format (servable as they are);
//! * `resume/iter-NNNNNN/`: beside each checkpoint, what resume needs besides the model:
//!   `state.json` (iteration, frames, p_v, RNG stream, reward normaliser, ...) and
//!   `tensors.safetensors` (both optimisers' moments and the VAE buffer); for MAML only
//!   `state.json` (iteration, frames, RNG stream); for PEARL the optimisers' moments and every
//!   buffer, kept for the newest iteration only;
//! * `metrics.jsonl`, TensorBoard event files, and `eval/` with tables and plots.
//!
//! Both directories of an iteration are written atomically (temporary name + rename), the
//! resume state first; `resume` takes the newest iteration that has both, so a run killed
//! while saving continues from the previous complete checkpoint.

use crate::maml::MamlTrainer;
use crate::pearl::PearlTrainer;
use crate::sampler::BaselineState;
use crate::train::{TrainState, Trainer};
use anyhow::Context;
use sdvt_core::checkpoint::{self, BenchmarkRecord, CheckpointInfo};
use sdvt_core::{maml, pearl};
use sdvt_core::{Config, ConfigSource, Dims};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};
use tch::Tensor;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    #[serde(deserialize_with = "Config::deserialize_stored")]
    pub config: Config,
    pub source: ConfigSource,
    pub benchmark: BenchmarkRecord,
    pub dims: Dims,
}

/// `state.json`: a trainer's state and the checkpoint it belongs to.
#[derive(Debug, Serialize, Deserialize)]
struct ResumeFile<S> {
    state: S,
    checkpoint_sha256: String,
}

fn write_resume_file<S: Serialize + Clone>(dir: &Path, state: &S, sha: String) -> anyhow::Result<()> {
    let resume = ResumeFile { state: state.clone(), checkpoint_sha256: sha };
    Ok(fs::write(dir.join("state.json"), serde_json::to_vec_pretty(&resume)?)?)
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
        self.save_iteration(
            trainer.state.iteration,
            |staged| {
                Ok(checkpoint::save(
                    &trainer.model,
                    &self.checkpoint_info(info, trainer.state.frames, trainer.state.wall_time_s),
                    staged,
                )?)
            },
            |dir, sha| {
                let mut tensors = trainer.policy_optimiser.state("policy_optimiser");
                if let Some(vae) = &trainer.vae_optimiser {
                    tensors.extend(vae.state("vae_optimiser"));
                }
                tensors.extend(trainer.vae_buffer.state());
                Tensor::write_safetensors(&tensors, dir.join("tensors.safetensors"))?;
                write_resume_file(dir, &trainer.state, sha)
            },
        )
    }

    /// Save θ and MAML's resume state (no tensors besides θ: TRPO keeps no optimiser state).
    pub fn save_maml(&self, trainer: &MamlTrainer, info: &RunInfo) -> anyhow::Result<PathBuf> {
        let state = &trainer.state;
        self.save_iteration(
            state.iteration,
            |staged| {
                Ok(maml::save_checkpoint(
                    &trainer.policy,
                    &self.checkpoint_info(info, state.frames, state.wall_time_s),
                    staged,
                )?)
            },
            |dir, sha| write_resume_file(dir, state, sha),
        )
    }

    /// Save the PEARL agent and its resume state (optimiser moments and every buffer). Only the
    /// newest resume state is kept: the buffers make each one large (older checkpoints stay,
    /// servable but not resumable).
    pub fn save_pearl(&self, trainer: &PearlTrainer, info: &RunInfo) -> anyhow::Result<PathBuf> {
        let state = &trainer.state;
        let saved = self.save_iteration(
            state.iteration,
            |staged| {
                Ok(pearl::save_checkpoint(
                    &trainer.agent,
                    &self.checkpoint_info(info, state.frames, state.wall_time_s),
                    staged,
                )?)
            },
            |dir, sha| {
                Tensor::write_safetensors(&trainer.resume_tensors(), dir.join("tensors.safetensors"))?;
                write_resume_file(dir, state, sha)
            },
        )?;
        for older in self.complete_iterations().into_iter().filter(|&i| i < state.iteration) {
            fs::remove_dir_all(self.resume_dir(older))?;
        }
        Ok(saved)
    }

    fn checkpoint_info(&self, info: &RunInfo, frames: u64, wall_time_s: f64) -> CheckpointInfo {
        CheckpointInfo {
            source: info.source.clone(),
            benchmark: info.benchmark.clone(),
            frames,
            wall_time_s,
            git_commit: git_commit(),
        }
    }

    /// Both directories of one iteration: `write_checkpoint(staged dir)` returns the
    /// checkpoint's sha256, then `write_resume(dir, sha)` fills the resume directory.
    fn save_iteration(
        &self,
        iteration: u64,
        write_checkpoint: impl FnOnce(&Path) -> anyhow::Result<String>,
        write_resume: impl FnOnce(&Path, String) -> anyhow::Result<()>,
    ) -> anyhow::Result<PathBuf> {
        let checkpoint_dir = self.checkpoint_dir(iteration);
        let resume_dir = self.resume_dir(iteration);
        if checkpoint_dir.exists() && resume_dir.exists() {
            return Ok(checkpoint_dir);
        }
        // The checkpoint's sha256 is known only after writing it: write it to a scratch
        // name first, then the resume state that names it, then move the checkpoint in place.
        let parent = checkpoint_dir.parent().expect("checkpoint dirs have a parent");
        fs::create_dir_all(parent)?;
        let staged = parent.join(format!(".staged-{}", iteration_name(iteration)));
        if staged.exists() {
            fs::remove_dir_all(&staged)?;
        }
        let sha = write_checkpoint(&staged)?;

        let resume_parent = resume_dir.parent().expect("resume dirs have a parent");
        fs::create_dir_all(resume_parent)?;
        let tmp = resume_parent.join(format!(".{}.tmp-{}", iteration_name(iteration), std::process::id()));
        if tmp.exists() {
            fs::remove_dir_all(&tmp)?;
        }
        fs::create_dir(&tmp)?;
        write_resume(&tmp, sha)?;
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

    /// The newest complete iteration, and its resume state file read as `R`.
    fn newest_resume<R: serde::de::DeserializeOwned>(&self) -> anyhow::Result<(u64, R)> {
        let iteration = *self
            .complete_iterations()
            .last()
            .ok_or_else(|| anyhow::anyhow!("{}: no complete checkpoint to resume from", self.root.display()))?;
        let state_path = self.resume_dir(iteration).join("state.json");
        let resume: R = serde_json::from_slice(
            &fs::read(&state_path).with_context(|| format!("cannot read {}", state_path.display()))?,
        )
        .with_context(|| format!("{}: malformed", state_path.display()))?;
        Ok((iteration, resume))
    }

    fn ensure_same_checkpoint(&self, iteration: u64, resume_sha: &str, checkpoint_sha: &str) -> anyhow::Result<()> {
        anyhow::ensure!(
            resume_sha == checkpoint_sha,
            "{} belongs to another checkpoint than {}",
            self.resume_dir(iteration).join("state.json").display(),
            self.checkpoint_dir(iteration).display()
        );
        Ok(())
    }

    /// Restore MAML's `trainer` (freshly built from run.json) from the newest complete iteration.
    pub fn restore_maml(&self, trainer: &mut MamlTrainer) -> anyhow::Result<u64> {
        let (iteration, resume): (u64, ResumeFile<BaselineState>) = self.newest_resume()?;
        let (loaded, _, sha) = maml::load_checkpoint(&self.checkpoint_dir(iteration), trainer.policy.device())?;
        self.ensure_same_checkpoint(iteration, &resume.checkpoint_sha256, &sha)?;
        trainer.policy.vs.copy(&loaded.vs)?;
        trainer.rng = sdvt_core::noise::NoiseStream::from_position(resume.state.rng);
        trainer.state = resume.state;
        Ok(iteration)
    }

    /// Restore PEARL's `trainer` (freshly built from run.json) from the newest complete iteration.
    pub fn restore_pearl(&self, trainer: &mut PearlTrainer) -> anyhow::Result<u64> {
        let (iteration, resume): (u64, ResumeFile<BaselineState>) = self.newest_resume()?;
        let (loaded, _, sha) = pearl::load_checkpoint(&self.checkpoint_dir(iteration), trainer.agent.device())?;
        self.ensure_same_checkpoint(iteration, &resume.checkpoint_sha256, &sha)?;
        trainer.agent.vs.copy(&loaded.vs)?;
        let tensors: HashMap<String, Tensor> =
            Tensor::read_safetensors(self.resume_dir(iteration).join("tensors.safetensors"))?.into_iter().collect();
        trainer.load_resume_tensors(&tensors)?;
        trainer.rng = sdvt_core::noise::NoiseStream::from_position(resume.state.rng);
        trainer.state = resume.state;
        Ok(iteration)
    }

    /// Restore `trainer` (freshly built from run.json) from the newest complete iteration.
    pub fn restore(&self, trainer: &mut Trainer) -> anyhow::Result<u64> {
        let (iteration, resume): (u64, ResumeFile<TrainState>) = self.newest_resume()?;
        let loaded = checkpoint::load(&self.checkpoint_dir(iteration), trainer.model.device())?;
        self.ensure_same_checkpoint(iteration, &resume.checkpoint_sha256, &loaded.sha256)?;
        let resume_dir = self.resume_dir(iteration);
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
