//! Seeded random streams the project owns. Every random number the model consumes at a step
//! (Gumbel noise for y, Gaussian noise for z and for the action) is drawn here, per session or
//! per environment slot, and enters the networks as tensors: a row's noise never depends on
//! what else is in its batch, and a stream's position can be saved and restored exactly.

use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The session seed of one meta-episode: a pure function of (benchmark seed, task, variant,
/// meta-episode index). The trainer's evaluation, the server and the Python client all use it
/// (the client reimplements it from this definition):
/// `u64::from_le_bytes(sha256("sdvt-session-v1\0" || le64(seed) || task || "\0" || le32(variant) || le64(index))[..8])`.
pub fn session_seed(benchmark_seed: u64, task: &str, variant: u32, meta_episode: u64) -> u64 {
    let mut hasher = Sha256::new();
    hasher.update(b"sdvt-session-v1\0");
    hasher.update(benchmark_seed.to_le_bytes());
    hasher.update(task.as_bytes());
    hasher.update([0u8]);
    hasher.update(variant.to_le_bytes());
    hasher.update(meta_episode.to_le_bytes());
    let digest = hasher.finalize();
    let mut first = [0u8; 8];
    first.copy_from_slice(&digest[..8]);
    u64::from_le_bytes(first)
}

/// The position of a stream: enough to recreate it exactly (snapshots, resume).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamPosition {
    pub seed: u64,
    /// ChaCha8 word position (a u128, kept as two halves for JSON).
    pub word_pos_hi: u64,
    pub word_pos_lo: u64,
}

/// One random stream (ChaCha8, seekable).
#[derive(Debug, Clone)]
pub struct NoiseStream {
    seed: u64,
    rng: ChaCha8Rng,
}

/// The noise one agent consumes at one protocol step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepNoise {
    /// Gumbel(0, 1) noise for the soft sample of y, K values.
    pub gumbel: Vec<f32>,
    /// N(0, 1) noise for the reparameterised z sample, L values.
    pub latent: Vec<f32>,
    /// N(0, 1) noise for the Gaussian action, A values.
    pub action: Vec<f32>,
}

impl NoiseStream {
    pub fn new(seed: u64) -> Self {
        Self { seed, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    pub fn position(&self) -> StreamPosition {
        let pos = self.rng.get_word_pos();
        StreamPosition { seed: self.seed, word_pos_hi: (pos >> 64) as u64, word_pos_lo: pos as u64 }
    }

    pub fn from_position(position: StreamPosition) -> Self {
        let mut stream = Self::new(position.seed);
        stream.rng.set_word_pos(((position.word_pos_hi as u128) << 64) | position.word_pos_lo as u128);
        stream
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        self.rng.random::<f32>()
    }

    pub fn normal(&mut self) -> f32 {
        self.rng.sample(StandardNormal)
    }

    /// Gumbel(0, 1) as the reference draws it: -log(-log(U + 1e-20) + 1e-20).
    pub fn gumbel(&mut self) -> f32 {
        let u = self.uniform();
        -(-(u + 1e-20).ln() + 1e-20).ln()
    }

    /// A draw from any `rand` distribution (Gamma for Dirichlet samples, ...).
    pub fn sample<T, D: rand::distr::Distribution<T>>(&mut self, distribution: D) -> T {
        self.rng.sample(distribution)
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        self.rng.random_range(0..n)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.rng.next_u64()
    }

    /// The noise of one step, always drawn in the same order and amount (whatever the step
    /// kind), so streams stay aligned between the trainer, the server and replays.
    pub fn step_noise(&mut self, num_subtasks: usize, latent_dim: usize, action_dim: usize) -> StepNoise {
        StepNoise {
            gumbel: (0..num_subtasks).map(|_| self.gumbel()).collect(),
            latent: (0..latent_dim).map(|_| self.normal()).collect(),
            action: (0..action_dim).map(|_| self.normal()).collect(),
        }
    }

    /// `len` N(0, 1) draws as a tensor of `shape`.
    pub fn normal_tensor(&mut self, shape: &[i64]) -> tch::Tensor {
        let len = shape.iter().product::<i64>() as usize;
        let values: Vec<f32> = (0..len).map(|_| self.normal()).collect();
        tch::Tensor::from_slice(&values).reshape(shape)
    }

    /// Gumbel(0, 1) draws as a tensor of `shape`.
    pub fn gumbel_tensor(&mut self, shape: &[i64]) -> tch::Tensor {
        let len = shape.iter().product::<i64>() as usize;
        let values: Vec<f32> = (0..len).map(|_| self.gumbel()).collect();
        tch::Tensor::from_slice(&values).reshape(shape)
    }

    /// Uniform integers in [0, n) as an i64 tensor of `shape`.
    pub fn index_tensor(&mut self, n: usize, shape: &[i64]) -> tch::Tensor {
        let len = shape.iter().product::<i64>() as usize;
        let values: Vec<i64> = (0..len).map(|_| self.below(n) as i64).collect();
        tch::Tensor::from_slice(&values).reshape(shape)
    }

    /// Inverted-dropout keep-masks as a tensor of `shape`.
    pub fn dropout_tensor(&mut self, shape: &[i64], rate: f64) -> tch::Tensor {
        let len = shape.iter().product::<i64>() as usize;
        tch::Tensor::from_slice(&self.dropout_mask(len, rate)).reshape(shape)
    }

    /// A keep-mask for inverted dropout: 1/(1-p) with probability 1-p, else 0.
    pub fn dropout_mask(&mut self, len: usize, rate: f64) -> Vec<f32> {
        let scale = (1.0 / (1.0 - rate)) as f32;
        (0..len).map(|_| if self.uniform() as f64 >= rate { scale } else { 0.0 }).collect()
    }
}
