//! Cost of one protocol step (`sdvt_core::protocol::step`) against its bare counterpart: the
//! same networks (GRU cell, latent heads, policy mean) on tensors that are already built, in
//! the same run. The difference is what the protocol adds: validation, noise draws, moving rows
//! between the agents' vectors and tensors, and the state updates. The last columns are the same
//! step on the model's dense copy (`DenseModel`, the server's engine for small CPU batches),
//! alone and with its helper thread (as the server runs a step at rest). The last two say
//! whether the first agent of the batch gets the same bits as when it is stepped alone on the
//! dense copy (a session at rest), on the dense copy and on libtorch: the measurement behind
//! the server running every CPU batch on the dense copy (docs/serving.md, "Determinism").
//!
//!     cargo run --release -p sdvt-core --example step_bench [-- BATCH...]   (default: 1 16 256)

use sdvt_core::config::{BenchmarkSpec, Config};
use sdvt_core::model::Dims;
use sdvt_core::protocol::{step, AgentState, DenseModel, StepModel, StepRequest};
use sdvt_core::SdvtModel;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

fn time_per_call(mut f: impl FnMut(), min_seconds: f64) -> f64 {
    for _ in 0..20 {
        f();
    }
    let (start, mut calls) = (Instant::now(), 0u64);
    while start.elapsed().as_secs_f64() < min_seconds {
        f();
        calls += 1;
    }
    start.elapsed().as_secs_f64() / calls as f64
}

/// Steps of the bitwise comparison: the recurrent state carries a difference forward.
const COMPARED_STEPS: usize = 50;

/// The first agent's actions and beliefs, as bits, over [`COMPARED_STEPS`] steps of `n` agents
/// (agent i has seed i and its own observations, so that the rows differ).
fn first_agent_bits(model: &dyn StepModel, n: usize) -> Vec<u32> {
    let mut agents: Vec<AgentState> = (0..n).map(|i| AgentState::new(model, i as u64, false)).collect();
    let mut bits = Vec::new();
    for t in 0..COMPARED_STEPS {
        let obs: Vec<Vec<f32>> =
            (0..n).map(|i| (0..39).map(|j| ((j * 7 + t * 3 + i) % 11) as f32 / 11.0).collect()).collect();
        let requests: Vec<StepRequest> = obs
            .iter()
            .map(|o| if t == 0 { StepRequest::First { obs: o } } else { StepRequest::Ordinary { obs: o, reward: 0.5 } })
            .collect();
        let mut refs: Vec<&mut AgentState> = agents.iter_mut().collect();
        let outcomes = step(model, &mut refs, &requests, false).expect("valid steps");
        bits.extend(outcomes[0].value_bits());
    }
    bits
}

fn same(a: &[u32], b: &[u32]) -> &'static str {
    if a == b {
        "same"
    } else {
        "DIFFER"
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    tch::set_num_threads(1);
    let batches: Vec<usize> = std::env::args().skip(1).map(|a| a.parse()).collect::<Result<_, _>>()?;
    let batches = if batches.is_empty() { vec![1, 16, 256] } else { batches };
    let spec = BenchmarkSpec { name: "metaworld:ML10".into(), num_train_tasks: 10 };
    let (config, _) = Config::resolve("sdvt-lw", Some("paper"), &spec, &[])?;
    let dims = Dims { obs_dim: 39, action_dim: 4 };
    let model = SdvtModel::new(&config, dims, Device::Cpu, 0);
    let (k, l, hd) = (model.encoder.num_subtasks, model.encoder.latent_dim, model.encoder.hidden_size);
    println!("SDVT-LW paper model (K = {k}, L = {l}, GRU {hd}, S = 40, A = 4), one libtorch thread");
    let dense = DenseModel::new(&model);
    let (alone, torch_alone) = (first_agent_bits(&dense.with_helper(), 1), first_agent_bits(&model, 1));
    println!("bits: agent 0 against itself alone on the dense copy (and, last, alone on libtorch)");
    println!(
        "{:>6} {:>14} {:>14} {:>7} {:>15} {:>15} {:>10} {:>13} {:>13}",
        "batch",
        "step us/call",
        "bare us/call",
        "ratio",
        "dense us/call",
        "+helper us/call",
        "dense",
        "libtorch",
        "vs libtorch"
    );
    for &n in &batches {
        let mut agents: Vec<AgentState> = (0..n).map(|i| AgentState::new(&model, i as u64, false)).collect();
        let obs = vec![0.1f32; 39];
        {
            let mut refs: Vec<&mut AgentState> = agents.iter_mut().collect();
            let first: Vec<StepRequest> = (0..n).map(|_| StepRequest::First { obs: &obs }).collect();
            step(&model, &mut refs, &first, false).map_err(|(i, e)| format!("agent {i}: {e}"))?;
        }
        let requests: Vec<StepRequest> = (0..n).map(|_| StepRequest::Ordinary { obs: &obs, reward: 0.5 }).collect();
        let protocol = time_per_call(
            || {
                let mut refs: Vec<&mut AgentState> = agents.iter_mut().collect();
                step(&model, &mut refs, &requests, false).expect("valid steps");
            },
            1.0,
        );
        let mut copies = agents.clone();
        let mut dense_time = |model: &dyn StepModel| {
            time_per_call(
                || {
                    let mut refs: Vec<&mut AgentState> = copies.iter_mut().collect();
                    step(model, &mut refs, &requests, false).expect("valid steps");
                },
                1.0,
            )
        };
        let (dense_alone, helped) = (dense_time(&dense), dense_time(&dense.with_helper()));
        let torch_bits = first_agent_bits(&model, n);
        let f = |shape: &[i64]| Tensor::rand(shape, (Kind::Float, Device::Cpu));
        let (hidden, action, state, reward) =
            (f(&[n as i64, hd as i64]), f(&[n as i64, 4]), f(&[n as i64, 40]), f(&[n as i64, 1]));
        let (gumbel, latent_noise) = (f(&[n as i64, k as i64]), f(&[n as i64, l as i64]));
        let bare = time_per_call(
            || {
                tch::no_grad(|| {
                    let h = model.encoder.gru_step(&hidden, &action, &state, &reward);
                    let post = model.encoder.heads(&h, &gumbel, &latent_noise);
                    let latent = Tensor::cat(&[&post.mu, &post.logvar], -1);
                    let input = sdvt_core::policy::PolicyInput { state: &state, latent: &latent, omega: &post.omega };
                    let _ = model.policy.action_mean(&input);
                })
            },
            1.0,
        );
        println!(
            "{n:>6} {:>14.1} {:>14.1} {:>7.2} {:>15.1} {:>15.1} {:>10} {:>13} {:>13}",
            protocol * 1e6,
            bare * 1e6,
            protocol / bare,
            dense_alone * 1e6,
            helped * 1e6,
            same(&first_agent_bits(&dense, n), &alone),
            same(&torch_bits, &alone),
            same(&torch_bits, &torch_alone),
        );
    }
    Ok(())
}
