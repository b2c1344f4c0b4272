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

use anyhow::Context;
use sdvt_core::checkpoint::{BenchmarkRecord, CheckpointInfo};
use sdvt_core::{Config, ConfigSource, Dims};
use serde::de::DeserializeOwned;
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

/// The resume state's tensors, beside `state.json`.
const RESUME_TENSORS: &str = "tensors.safetensors";

/// What one algorithm's learner saves at an iteration and restores from it: its servable
/// checkpoint, its resume state (`state.json`) and the tensors resume needs besides the
/// weights. [`RunDir`] owns the files and the order that makes saving atomic; the learner owns
/// what is in them.
pub trait Persist {
    /// Everything besides tensors that resume restores (counters, RNG position, ...).
    type State: Serialize + DeserializeOwned;
    /// Keep only the newest resume state (for learners whose buffers make each one large;
    /// older checkpoints stay, servable but not resumable).
    const NEWEST_RESUME_ONLY: bool = false;
    /// The iteration, frames and wall seconds the learner is at.
    fn saved_progress(&self) -> (u64, u64, f64);
    fn resume_state(&self) -> &Self::State;
    /// Writes the servable checkpoint into `dir`; returns its sha256.
    fn write_checkpoint(&self, info: &CheckpointInfo, dir: &Path) -> anyhow::Result<String>;
    /// The resume state's tensors (optimiser moments, buffers); None writes no tensor file.
    fn resume_tensors(&self) -> Option<Vec<(String, Tensor)>>;
    /// Loads the weights of the checkpoint in `dir` (verified as it loads; [`RunDir::restore`]
    /// has checked beforehand that it is the resume state's).
    fn load_checkpoint(&mut self, dir: &Path) -> anyhow::Result<()>;
    /// Takes the saved resume state and its tensors (none where none were written).
    fn load_resume(&mut self, state: Self::State, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()>;
}

/// `state.json`: a trainer's state and the checkpoint it belongs to.
#[derive(Debug, Serialize, Deserialize)]
struct ResumeFile<S> {
    state: S,
    checkpoint_sha256: String,
}

fn write_resume_file<S: Serialize>(dir: &Path, state: &S, sha: String) -> anyhow::Result<()> {
    let resume = ResumeFile { state, checkpoint_sha256: sha };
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

    /// Save `learner` at its current iteration: its checkpoint, then its resume state (and
    /// with [`Persist::NEWEST_RESUME_ONLY`] the older resume states removed).
    pub fn save<P: Persist>(&self, learner: &P, info: &RunInfo) -> anyhow::Result<PathBuf> {
        let (iteration, frames, wall_time_s) = learner.saved_progress();
        let saved = self.save_iteration(
            iteration,
            |staged| learner.write_checkpoint(&self.checkpoint_info(info, frames, wall_time_s), staged),
            |dir, sha| {
                if let Some(tensors) = learner.resume_tensors() {
                    Tensor::write_safetensors(&tensors, dir.join(RESUME_TENSORS))?;
                }
                write_resume_file(dir, learner.resume_state(), sha)
            },
        )?;
        if P::NEWEST_RESUME_ONLY {
            for older in self.complete_iterations().into_iter().filter(|&i| i < iteration) {
                fs::remove_dir_all(self.resume_dir(older))?;
            }
        }
        Ok(saved)
    }

    /// Restore `learner` (freshly built from run.json) from the newest complete iteration;
    /// returns that iteration.
    pub fn restore<P: Persist>(&self, learner: &mut P) -> anyhow::Result<u64> {
        let (iteration, resume): (u64, ResumeFile<P::State>) = self.newest_resume()?;
        // Compared before any weight moves, so that a mismatch leaves the learner as it was;
        // loading then verifies the manifest against this recorded hash.
        let checkpoint_dir = self.checkpoint_dir(iteration);
        let recorded = sdvt_core::checkpoint::recorded_sha256(&checkpoint_dir)?;
        self.ensure_same_checkpoint(iteration, &resume.checkpoint_sha256, &recorded)?;
        learner.load_checkpoint(&checkpoint_dir)?;
        let tensors_path = self.resume_dir(iteration).join(RESUME_TENSORS);
        let tensors: HashMap<String, Tensor> = if tensors_path.exists() {
            Tensor::read_safetensors(&tensors_path)?.into_iter().collect()
        } else {
            HashMap::new()
        };
        learner.load_resume(resume.state, &tensors)?;
        Ok(iteration)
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
}
