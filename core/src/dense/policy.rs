//! The dense copy of the policy ([`crate::policy::Policy`]): its input normalisers, embeddings,
//! actor and critic on row-major slices.

use super::linear::{concat_rows, to_vec, DenseEmbedding, DenseLinear, DenseMlp};
use crate::policy::Policy;

/// The policy's weights, input normalisers and std copied out of libtorch; each method
/// computes what its namesake on [`Policy`] computes.
#[derive(Debug, Clone)]
pub(crate) struct DensePolicy {
    /// (embedding, mean, 1 / std) of the state, latent and (if seen) omega groups.
    features: Vec<(DenseEmbedding, Vec<f32>, Vec<f32>)>,
    actor: DenseMlp,
    mean_head: DenseLinear,
    critic: DenseMlp,
    critic_head: DenseLinear,
    std: Vec<f32>,
}

impl DensePolicy {
    pub(crate) fn new(policy: &Policy) -> Self {
        let features = policy
            .embeddings()
            .into_iter()
            .zip(&policy.cached)
            .map(|(e, n)| (DenseEmbedding::new(e), to_vec(&n.mean), to_vec(&n.inv_std)))
            .collect();
        Self {
            features,
            actor: DenseMlp::new(&policy.actor),
            mean_head: DenseLinear::new(&policy.mean_head),
            critic: DenseMlp::new(&policy.critic),
            critic_head: DenseLinear::new(&policy.critic_head),
            std: tch::no_grad(|| to_vec(&policy.std())),
        }
    }

    /// [`Policy::features`] of `rows` rows of state, latent [mu, logvar] and omega.
    fn features(&self, rows: usize, state: &[f32], latent: &[f32], omega: &[f32]) -> Vec<f32> {
        let blocks: Vec<Vec<f32>> = self
            .features
            .iter()
            .zip([state, latent, omega])
            .map(|((embedding, mean, inv_std), x)| {
                let normalised: Vec<f32> = x
                    .chunks_exact(mean.len())
                    .flat_map(|row| row.iter().zip(mean).zip(inv_std).map(|((v, m), s)| (v - m) * s))
                    .collect();
                embedding.forward(&normalised)
            })
            .collect();
        concat_rows(rows, &blocks.iter().map(Vec::as_slice).collect::<Vec<_>>())
    }

    /// [`Policy::action_mean`] and, with `with_value`, [`Policy::value`].
    pub(crate) fn forward(
        &self,
        rows: usize,
        state: &[f32],
        latent: &[f32],
        omega: &[f32],
        with_value: bool,
    ) -> (Vec<f32>, Option<Vec<f32>>) {
        let features = self.features(rows, state, latent, omega);
        let mean = self.mean_head.forward(&self.actor.forward(&features));
        let value = with_value.then(|| self.critic_head.forward(&self.critic.forward(&features)));
        (mean, value)
    }

    /// [`Policy::std`].
    pub(crate) fn std(&self) -> &[f32] {
        &self.std
    }
}
