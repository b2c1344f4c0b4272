//! Cost of one protocol step (`sdvt_core::protocol::step`) against its bare counterpart: the
//! same networks (GRU cell, latent heads, policy mean) on tensors that are already built, in
//! the same run. The difference is what the protocol adds: validation, noise draws, moving rows
//! between the agents' vectors and tensors, and the state updates. The last columns are the same
//! step on the model's dense copy (`DenseModel`, the server's engine for small CPU batches),
//! alone and with its helper thread (as the server runs a step at rest).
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
    println!(
        "{:>6} {:>14} {:>14} {:>7} {:>15} {:>15}",
        "batch", "step us/call", "bare us/call", "ratio", "dense us/call", "+helper us/call"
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
        let (alone, helped) = (dense_time(&dense), dense_time(&dense.with_helper()));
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
            "{n:>6} {:>14.1} {:>14.1} {:>7.2} {:>15.1} {:>15.1}",
            protocol * 1e6,
            bare * 1e6,
            protocol / bare,
            alone * 1e6,
            helped * 1e6
        );
    }
    Ok(())
}
