//! The VAE's ring buffer of real meta-episodes (docs/method.md, "VAE buffer"). Each entry is one
//! meta-episode as a [T, 2S + A + 1] tensor of rows (s_t, a_t, s_{t+1}, r_{t+1}); virtual
//! meta-episodes never enter. Unlike the reference, the newest entries can be sampled at once
//! (docs/method.md, "Departures from the reference implementation", 5).

use sdvt_core::losses::VaeBatch;
use sdvt_core::noise::NoiseStream;
use std::collections::HashMap;
use tch::Tensor;

pub struct VaeBuffer {
    capacity: usize,
    episodes: Vec<Tensor>,
    next: usize,
    state_dim: i64,
    action_dim: i64,
}

impl VaeBuffer {
    pub fn new(capacity: usize, state_dim: usize, action_dim: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            episodes: Vec::new(),
            next: 0,
            state_dim: state_dim as i64,
            action_dim: action_dim as i64,
        }
    }

    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    pub fn row_width(&self) -> usize {
        (2 * self.state_dim + self.action_dim + 1) as usize
    }

    pub fn insert(&mut self, episode: Tensor) {
        if self.episodes.len() < self.capacity {
            self.episodes.push(episode);
        } else {
            self.episodes[self.next] = episode;
        }
        self.next = (self.next + 1) % self.capacity;
    }

    /// `count` distinct meta-episodes drawn uniformly (fewer if the buffer holds fewer), time-major.
    pub fn sample(&self, count: usize, rng: &mut NoiseStream) -> VaeBatch {
        let mut indices: Vec<usize> = (0..self.episodes.len()).collect();
        let count = count.min(indices.len());
        for i in 0..count {
            let j = i + rng.below(indices.len() - i);
            indices.swap(i, j);
        }
        let picked: Vec<&Tensor> = indices[..count].iter().map(|&i| &self.episodes[i]).collect();
        let rows = Tensor::stack(&picked, 1); // [T, B, width]
        let (s, a) = (self.state_dim, self.action_dim);
        VaeBatch {
            prev_states: rows.narrow(-1, 0, s),
            actions: rows.narrow(-1, s, a),
            next_states: rows.narrow(-1, s + a, s),
            rewards: rows.narrow(-1, 2 * s + a, 1),
        }
    }

    /// Named tensors for the resume state.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("vae_buffer.next".to_string(), Tensor::from_slice(&[self.next as i64]))];
        for (i, e) in self.episodes.iter().enumerate() {
            out.push((format!("vae_buffer.episode.{i:06}"), e.shallow_clone()));
        }
        out
    }

    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        let next =
            tensors.get("vae_buffer.next").ok_or_else(|| anyhow::anyhow!("resume state lacks the VAE buffer"))?;
        self.next = next.int64_value(&[0]) as usize;
        self.episodes.clear();
        while let Some(e) = tensors.get(&format!("vae_buffer.episode.{:06}", self.episodes.len())) {
            self.episodes.push(e.shallow_clone());
        }
        anyhow::ensure!(
            self.episodes.len() <= self.capacity && self.next < self.capacity,
            "VAE buffer state does not fit its capacity"
        );
        Ok(())
    }
}
