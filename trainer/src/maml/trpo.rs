//! MAML's outer update: one TRPO step on the meta-objective (docs/method.md, "MAML"), as
//! garage's MAMLTRPO with its conjugate-gradient optimiser takes it:
//! * L(θ) = mean over tasks of L_inner(θ'_i; post-adaptation episodes), θ'_i = adapt(θ; pre),
//!   differentiated through the adaptation;
//! * KL(θ) = mean over tasks of the mean over steps of KL(π_old'_i || π_θ'_i) on the
//!   post-adaptation observations, π_old'_i being the adapted policy that collected them;
//! * the direction x solves (H + damping I) x = ∇L by conjugate gradients, H the Hessian of KL
//!   (Hessian-vector products by differentiating ∇KL · v once more);
//! * the step sqrt(2 δ / xᵀHx) x is shrunk by the backtrack ratio until L decreases and
//!   KL ≤ δ; if no try does, θ stays as it was.

use sdvt_core::maml::{adapt, distribution, inner_loss, Gaussian, InnerBatch};
use sdvt_core::Config;
use tch::{Kind, Tensor};

/// One task's share of the meta-objective.
pub struct TaskBatches {
    /// One batch per inner step, each collected by the parameters of the step before.
    pub pre: Vec<InnerBatch>,
    /// Collected by the fully adapted parameters.
    pub post: InnerBatch,
    /// π_old'(· | s) on the post-adaptation observations (no graph).
    pub old: Gaussian,
}

impl TaskBatches {
    /// `acted` are the adapted parameters that collected `post`.
    pub fn new(pre: Vec<InnerBatch>, post: InnerBatch, acted: &[Tensor]) -> Self {
        let obs = post.episodes.obs.reshape([-1, post.episodes.obs.size()[2]]);
        let old = tch::no_grad(|| {
            let d = distribution(acted, &obs);
            Gaussian { mean: d.mean.detach(), log_std: d.log_std.detach() }
        });
        Self { pre, post, old }
    }

    fn adapted(&self, params: &[Tensor], config: &Config, differentiable: bool) -> Vec<Tensor> {
        let pre: Vec<&InnerBatch> = self.pre.iter().collect();
        adapt(params, &pre, config.maml.maml_inner_lr, differentiable)
    }
}

/// The figures of one outer step.
#[derive(Debug, Clone, Copy, Default)]
pub struct TrpoStats {
    pub loss_before: f64,
    pub loss_after: f64,
    pub kl_after: f64,
    /// Line-search tries taken (the accepted one included).
    pub backtracks: usize,
    pub accepted: bool,
}

/// L and KL at `params`, adapting each task once for both.
fn objectives(params: &[Tensor], tasks: &[TaskBatches], config: &Config, differentiable: bool) -> (Tensor, Tensor) {
    let (losses, kls): (Vec<Tensor>, Vec<Tensor>) = tasks
        .iter()
        .map(|task| {
            let adapted = task.adapted(params, config, differentiable);
            let obs = task.post.episodes.obs.reshape([-1, task.post.episodes.obs.size()[2]]);
            let kl = distribution(&adapted, &obs).kl_from(&task.old).mean(None::<Kind>);
            (inner_loss(&adapted, &task.post.episodes, &task.post.advantages), kl)
        })
        .unzip();
    (Tensor::stack(&losses, 0).mean(None::<Kind>), Tensor::stack(&kls, 0).mean(None::<Kind>))
}

fn flat(tensors: &[Tensor]) -> Tensor {
    Tensor::cat(&tensors.iter().map(|t| t.reshape([-1])).collect::<Vec<_>>(), 0)
}

fn dot(a: &Tensor, b: &Tensor) -> f64 {
    f64::try_from(a.dot(b)).expect("a scalar")
}

/// Solve A x = b for symmetric positive definite A given as products, in `iters` steps.
pub fn conjugate_gradient(product: impl Fn(&Tensor) -> Tensor, b: &Tensor, iters: usize) -> Tensor {
    let mut x = b.zeros_like();
    let (mut r, mut p) = (b.copy(), b.copy());
    let mut r_dot_r = dot(&r, &r);
    for _ in 0..iters {
        let z = product(&p);
        let alpha = r_dot_r / dot(&p, &z);
        x += &p * alpha;
        r -= &z * alpha;
        let next = dot(&r, &r);
        p = &r + &p * (next / r_dot_r);
        r_dot_r = next;
        if r_dot_r < 1e-10 {
            break;
        }
    }
    x
}

/// Write the flat vector `values` into `params` (in place, outside the graph).
fn assign(params: &[Tensor], values: &Tensor) {
    tch::no_grad(|| {
        let mut offset = 0;
        for p in params {
            let n = p.numel() as i64;
            p.shallow_clone().copy_(&values.narrow(0, offset, n).view_as(p));
            offset += n;
        }
    });
}

/// One TRPO step of `params` (θ, updated in place) on the tasks' meta-objective.
pub fn trpo_step(params: &[Tensor], tasks: &[TaskBatches], config: &Config) -> TrpoStats {
    let (loss, kl) = objectives(params, tasks, config, true);
    let loss_before = f64::try_from(&loss).expect("a scalar");
    let gradient = flat(&Tensor::run_backward(&[loss], params, true, false));
    // ∇KL stays in the graph, so H v is the gradient of ∇KL · v.
    let kl_gradient = flat(&Tensor::run_backward(&[kl], params, true, true));
    let damping = config.maml.maml_cg_damping;
    let hessian_product =
        |v: &Tensor| flat(&Tensor::run_backward(&[kl_gradient.dot(v)], params, true, false)) + v * damping;
    let direction = conjugate_gradient(hessian_product, &gradient, config.maml.maml_cg_iters);
    let curvature = dot(&direction, &hessian_product(&direction));
    let mut scale = (2.0 * config.maml.maml_max_kl / (curvature + 1e-8)).sqrt();
    if !scale.is_finite() {
        scale = 1.0;
    }
    let step = direction * scale;
    let before = tch::no_grad(|| flat(params).copy());
    let mut stats = TrpoStats { loss_before, ..Default::default() };
    for k in 0..config.maml.maml_max_backtracks {
        assign(params, &(&before - &step * config.maml.maml_backtrack_ratio.powi(k as i32)));
        stats.backtracks = k + 1;
        let (loss, kl) = objectives(params, tasks, config, false);
        stats.loss_after = f64::try_from(loss).expect("a scalar");
        stats.kl_after = f64::try_from(kl).expect("a scalar");
        if stats.loss_after < loss_before && stats.kl_after <= config.maml.maml_max_kl {
            stats.accepted = true;
            return stats;
        }
    }
    assign(params, &before);
    stats.loss_after = loss_before;
    stats.kl_after = 0.0;
    stats
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conjugate_gradient_solves_a_small_spd_system() {
        let a = Tensor::from_slice(&[4.0f32, 1.0, 0.0, 1.0, 3.0, 0.5, 0.0, 0.5, 2.0]).reshape([3, 3]);
        let b = Tensor::from_slice(&[1.0f32, 2.0, 3.0]);
        let x = conjugate_gradient(|v| a.mv(v), &b, 10);
        let residual = f64::try_from((a.mv(&x) - &b).abs().max()).unwrap();
        assert!(residual < 1e-5, "{residual}");
    }
}
