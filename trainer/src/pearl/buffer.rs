//! PEARL's per-instance transition buffers: fixed-width rows (s, a, r, s') in a ring that
//! drops the oldest row when full, sampled uniformly with the trainer's stream, and saved
//! whole for exact resume.

use sdvt_core::noise::NoiseStream;
use std::collections::HashMap;
use tch::Tensor;

#[derive(Debug, Clone)]
pub struct TransitionBuffer {
    width: usize,
    capacity: usize,
    rows: Vec<f32>,
    /// Where the next row goes once the buffer is full.
    next: usize,
}

impl TransitionBuffer {
    pub fn new(width: usize, capacity: usize) -> Self {
        Self { width, capacity, rows: Vec::new(), next: 0 }
    }

    pub fn len(&self) -> usize {
        self.rows.len() / self.width
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    pub fn clear(&mut self) {
        self.rows.clear();
        self.next = 0;
    }

    pub fn push(&mut self, row: &[f32]) {
        debug_assert_eq!(row.len(), self.width);
        if self.len() < self.capacity {
            self.rows.extend_from_slice(row);
        } else {
            self.rows[self.next * self.width..(self.next + 1) * self.width].copy_from_slice(row);
            self.next = (self.next + 1) % self.capacity;
        }
    }

    /// `n` rows drawn uniformly with replacement, appended to `out` (the buffer must not be empty).
    pub fn sample_into(&self, n: usize, rng: &mut NoiseStream, out: &mut Vec<f32>) {
        let len = self.len();
        for _ in 0..n {
            let i = rng.below(len);
            out.extend_from_slice(&self.rows[i * self.width..(i + 1) * self.width]);
        }
    }

    /// The first `columns` of every row, in storage order.
    pub fn columns(&self, columns: usize) -> Vec<f32> {
        self.rows.chunks(self.width).flat_map(|row| row[..columns].iter().copied()).collect()
    }

    /// Named tensors for the resume state: the rows and the ring position.
    pub fn state(&self, name: &str) -> Vec<(String, Tensor)> {
        vec![
            (format!("{name}.rows"), Tensor::from_slice(&self.rows).reshape([-1, self.width as i64])),
            (format!("{name}.next"), Tensor::from_slice(&[self.next as i64])),
        ]
    }

    pub fn load_state(&mut self, name: &str, tensors: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        let get = |key: String| tensors.get(&key).ok_or_else(|| anyhow::anyhow!("resume state lacks `{key}`"));
        let rows = get(format!("{name}.rows"))?;
        anyhow::ensure!(rows.size().get(1) == Some(&(self.width as i64)), "`{name}.rows` has the wrong width");
        self.rows = Vec::try_from(rows.reshape([-1]))?;
        self.next = get(format!("{name}.next"))?.int64_value(&[0]) as usize;
        anyhow::ensure!(self.len() <= self.capacity, "`{name}` holds more rows than its capacity");
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_ring_drops_its_oldest_row_and_restores_exactly() {
        let mut buffer = TransitionBuffer::new(2, 3);
        for i in 0..5 {
            buffer.push(&[i as f32, -(i as f32)]);
        }
        assert_eq!(buffer.len(), 3);
        assert_eq!(buffer.columns(1), vec![3.0, 4.0, 2.0], "rows 0 and 1 were overwritten in turn");
        let tensors: HashMap<String, Tensor> = buffer.state("b").into_iter().collect();
        let mut restored = TransitionBuffer::new(2, 3);
        restored.load_state("b", &tensors).unwrap();
        restored.push(&[9.0, 9.0]);
        buffer.push(&[9.0, 9.0]);
        assert_eq!(restored.columns(2), buffer.columns(2));
        buffer.clear();
        assert!(buffer.is_empty());
    }
}
