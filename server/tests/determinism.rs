//! Determinism independent of load (docs/serving.md, "Determinism"): a session's actions and
//! beliefs for a given seed and inputs are the same bits whether its steps ran alone on an
//! idle server (inline, at rest) or in large batches beside many busy sessions. A control run
//! with libtorch allowed for the large batches shows that the test tells the two apart.
mod common;

use common::*;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use tokio_stream::wrappers::ReceiverStream;

const HORIZON: u64 = 25;
const ROLLOUTS: u64 = 4;
const SEED: u64 = 42;
/// Busy sessions beside the measured one: enough that batches exceed the dense copy's old
/// limit of 16 steps.
const BUSY: u64 = 47;

fn serve(extra: &[&str]) -> (tempfile::TempDir, Server) {
    let (tmp, ckpt) = small_checkpoint();
    let model = format!("m={}", ckpt.display());
    // A long fixed wait gathers every queued step into one batch.
    let mut args = vec!["--model", model.as_str(), "--max-wait-us", "3000", "--adaptive-wait", "false"];
    args.extend(extra);
    (tmp, Server::start(&args))
}

/// One whole meta-episode of unary steps; every value a client sees, as bits.
async fn meta_episode(client: &mut Client, deterministic: bool) -> Vec<Vec<u32>> {
    let created = create(client, SEED, deterministic).await;
    let mut seen = Vec::new();
    for t in 0..=HORIZON * ROLLOUTS {
        let request = scripted_step(&created.session_id, created.epoch, t, HORIZON, ROLLOUTS, DIMS.obs_dim);
        let r = client.step(request).await.expect("step").into_inner();
        let belief = r.belief.expect("belief");
        let values =
            r.action.iter().chain(&r.action_raw).chain(&belief.omega_y).chain(&belief.mu_z).chain(&belief.logvar_z);
        seen.push(values.map(|v| v.to_bits()).collect());
    }
    seen
}

/// Busy sessions, each stepping on its own StepStream in a closed loop until `stop`.
fn busy_sessions(client: &Client, stop: &Arc<AtomicBool>, done: &Arc<AtomicU64>) -> Vec<tokio::task::JoinHandle<()>> {
    (0..BUSY)
        .map(|seed| {
            let (mut c, stop, done) = (client.clone(), stop.clone(), done.clone());
            tokio::spawn(async move {
                let created = create(&mut c, 1000 + seed, false).await;
                let (tx, rx) = tokio::sync::mpsc::channel(2);
                let request =
                    |t: u64| ordinary(&created.session_id, created.epoch, t, obs(DIMS.obs_dim, t as usize), 0.5);
                tx.send(first(&created.session_id, created.epoch, obs(DIMS.obs_dim, 0))).await.unwrap();
                let mut responses = c.step_stream(ReceiverStream::new(rx)).await.expect("stream").into_inner();
                let mut t = 1;
                while responses.message().await.expect("busy step").is_some() {
                    done.fetch_add(1, Ordering::Relaxed);
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                    tx.send(request(t)).await.unwrap();
                    t += 1;
                }
            })
        })
        .collect()
}

/// Steps in batches larger than 16, from the server's batch-size histogram.
async fn steps_in_large_batches(server: &Server) -> f64 {
    let text = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    let count = |le: &str| metric(&text, &format!("sdvt_batch_size_bucket{{le=\"{le}\"}}")).unwrap();
    count("+Inf") - count("16.0")
}

/// The measured session's meta-episode idle, then under load, on a server started with `extra`.
async fn idle_and_loaded(extra: &[&str], deterministic: bool) -> (Vec<Vec<u32>>, Vec<Vec<u32>>, f64) {
    let (_tmp, server) = serve(extra);
    let mut client = server.client().await;
    let idle = meta_episode(&mut client, deterministic).await;
    let (stop, done) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)));
    let busy = busy_sessions(&client, &stop, &done);
    while done.load(Ordering::Relaxed) < 20 * BUSY {
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    let loaded = meta_episode(&mut client, deterministic).await;
    stop.store(true, Ordering::Relaxed);
    for task in busy {
        task.await.unwrap();
    }
    let large = steps_in_large_batches(&server).await;
    (idle, loaded, large)
}

fn first_difference(a: &[Vec<u32>], b: &[Vec<u32>]) -> Option<usize> {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).position(|(x, y)| x != y)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_session_under_load_gives_the_bits_of_its_idle_twin() {
    for deterministic in [false, true] {
        let (idle, loaded, large) = idle_and_loaded(&[], deterministic).await;
        assert!(large > 0.0, "the load made batches of more than 16 steps");
        assert_eq!(
            first_difference(&idle, &loaded),
            None,
            "deterministic={deterministic}: the loaded twin differs from the idle one at that step"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn with_libtorch_for_large_batches_the_twins_differ() {
    let (idle, loaded, large) = idle_and_loaded(&["--dense-max-batch", "16"], false).await;
    assert!(large > 0.0, "the load made batches of more than 16 steps");
    assert!(
        first_difference(&idle, &loaded).is_some(),
        "libtorch and the dense copy round differently, so a step in a large batch shows it"
    );
}
