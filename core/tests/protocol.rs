//! The step protocol: the batched single-step API agrees with the sequence API, rows do not
//! depend on their batch, bad steps are refused without changing the agent.
mod common;
use common::{max_abs_diff, model, METAWORLD_DIMS};
use sdvt_core::noise::{session_seed, NoiseStream};
use sdvt_core::protocol::{replay, step, AgentState, ProtocolError, StepFields, StepRecord, StepRequest};
use tch::Tensor;

const OBS: usize = METAWORLD_DIMS.obs_dim;

fn random_obs(stream: &mut NoiseStream) -> Vec<f32> {
    (0..OBS).map(|_| stream.normal()).collect()
}

/// Drive one agent through `n_roll` rollouts of `horizon` steps on random observations and
/// rewards, returning the step records (with the raw actions taken) and the outcomes.
fn run_meta_episode(
    m: &sdvt_core::SdvtModel,
    agent: &mut AgentState,
    env: &mut NoiseStream,
    horizon: usize,
    n_roll: usize,
) -> (Vec<StepRecord>, Vec<sdvt_core::protocol::StepOutcome>) {
    let mut records = Vec::new();
    let mut outcomes = Vec::new();
    let mut push = |record: StepRecord, agent: &mut AgentState, records: &mut Vec<StepRecord>| {
        let request = StepRequest::from_record(&record, agent.started, OBS).expect("valid step");
        let out = step(m, &mut [agent], &[request], false).expect("step").remove(0);
        records.push(StepRecord { action: out.action.clone(), ..record });
        outcomes.push(out);
    };
    push(StepRecord { obs: Some(random_obs(env)), episode_start: true, ..Default::default() }, agent, &mut records);
    for rollout in 0..n_roll {
        for t in 0..horizon {
            let reward = Some(env.uniform() * 10.0);
            let last_step = t + 1 == horizon;
            let record = if !last_step {
                StepRecord { obs: Some(random_obs(env)), reward, ..Default::default() }
            } else if rollout + 1 < n_roll {
                StepRecord {
                    obs: Some(random_obs(env)),
                    reward,
                    terminal_obs: Some(random_obs(env)),
                    episode_start: true,
                    ..Default::default()
                }
            } else {
                StepRecord { reward, terminal_obs: Some(random_obs(env)), final_step: true, ..Default::default() }
            };
            push(record, agent, &mut records);
        }
    }
    (records, outcomes)
}

#[test]
fn single_steps_reproduce_the_sequence_api() {
    for preset in ["sdvt-lw", "sdvt", "varibad", "rl2"] {
        let m = model(preset, "paper", &[]);
        let mut agent = AgentState::new(&m, 42, false);
        let (horizon, n_roll) = (4, 3);
        let (records, outcomes) = run_meta_episode(&m, &mut agent, &mut NoiseStream::new(9), horizon, n_roll);
        assert!(agent.finished);
        assert_eq!(agent.steps as usize, horizon * n_roll);
        assert_eq!(agent.rollouts as usize, n_roll);

        // The same meta-episode as sequences: transition j encodes (a_{j-1}, s_j with flag, r_j).
        let t_len = records.len() - 1;
        let (mut actions, mut next_states, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
        for j in 1..records.len() {
            actions.extend(records[j - 1].action.clone().unwrap());
            let r = &records[j];
            let (obs, flag) = match &r.terminal_obs {
                Some(o) => (o.clone(), 1.0),
                None => (r.obs.clone().unwrap(), 0.0),
            };
            next_states.extend(obs);
            next_states.push(flag);
            rewards.push(r.reward.unwrap());
        }
        let seq = |v: &[f32], d: usize| Tensor::from_slice(v).reshape([t_len as i64, 1, d as i64]);
        let noise = |f: &dyn Fn(&sdvt_core::noise::StepNoise) -> Vec<f32>, d: usize| {
            let flat: Vec<f32> = outcomes.iter().flat_map(|o| f(&o.noise)).collect();
            Tensor::from_slice(&flat).reshape([t_len as i64 + 1, 1, d as i64])
        };
        let (k, l) = (m.encoder.num_subtasks, m.encoder.latent_dim);
        let post = tch::no_grad(|| {
            m.encoder.encode_sequence(
                &seq(&actions, 4),
                &seq(&next_states, OBS + 1),
                &seq(&rewards, 1),
                &noise(&|n| n.gumbel.clone(), k),
                &noise(&|n| n.latent.clone(), l),
                Some(3),
            )
        });
        for (j, out) in outcomes.iter().enumerate() {
            let at = |x: &Tensor| Vec::<f32>::try_from(x.get(j as i64).flatten(0, -1)).unwrap();
            assert!(max_abs_diff(&at(&post.omega), &out.belief.omega) < 1e-5, "{preset} omega at {j}");
            assert!(max_abs_diff(&at(&post.mu), &out.belief.mu) < 1e-5, "{preset} mu at {j}");
            assert!(max_abs_diff(&at(&post.logvar), &out.belief.logvar) < 1e-4, "{preset} logvar at {j}");
        }
        // Replaying the recorded trajectory with the same seed recomputes the same beliefs.
        let replayed = replay(&m, &records, 42).expect("replay");
        for (b, out) in replayed.iter().zip(&outcomes) {
            assert!(max_abs_diff(&b.mu, &out.belief.mu) < 1e-6);
            assert!(max_abs_diff(&b.omega, &out.belief.omega) < 1e-6);
        }
    }
}

#[test]
fn a_row_alone_equals_the_row_inside_a_batch_of_256() {
    let m = model("sdvt-lw", "paper", &[]);
    let n = 256;
    let mut env = NoiseStream::new(1);
    let observations: Vec<Vec<Vec<f32>>> = (0..3).map(|_| (0..n).map(|_| random_obs(&mut env)).collect()).collect();
    let rewards: Vec<Vec<f32>> = (0..3).map(|_| (0..n).map(|_| env.uniform()).collect()).collect();
    let requests = |t: usize| -> Vec<StepRequest> {
        (0..n)
            .map(|i| match t {
                0 => StepRequest::First { obs: &observations[0][i] },
                _ => StepRequest::Ordinary { obs: &observations[t][i], reward: rewards[t][i] },
            })
            .collect()
    };
    let mut batched: Vec<AgentState> = (0..n).map(|i| AgentState::new(&m, i as u64, i % 2 == 0)).collect();
    let mut alone = batched.clone();
    for t in 0..3 {
        let reqs = requests(t);
        let mut refs: Vec<&mut AgentState> = batched.iter_mut().collect();
        let out_batch = step(&m, &mut refs, &reqs, true).unwrap();
        for i in [0usize, 1, 77, 255] {
            let out = step(&m, &mut [&mut alone[i]], &reqs[i..i + 1], true).unwrap().remove(0);
            let b = &out_batch[i];
            assert!(
                max_abs_diff(out.action.as_ref().unwrap(), b.action.as_ref().unwrap()) < 1e-5,
                "action row {i} step {t}"
            );
            assert!(max_abs_diff(&out.belief.mu, &b.belief.mu) < 1e-5);
            assert!(max_abs_diff(&out.belief.logvar, &b.belief.logvar) < 1e-5);
            assert!(max_abs_diff(&out.belief.omega, &b.belief.omega) < 1e-5);
            assert!((out.value.unwrap() - b.value.unwrap()).abs() < 1e-5);
            assert!(max_abs_diff(&alone[i].hidden, &batched[i].hidden) < 1e-5);
        }
    }
}

#[test]
fn clipped_action_and_deterministic_mode() {
    let m = model("sdvt-lw", "paper", &[]);
    let obs = vec![0.1f32; OBS];
    let mut agent = AgentState::new(&m, 5, false);
    let out = step(&m, &mut [&mut agent], &[StepRequest::First { obs: &obs }], false).unwrap().remove(0);
    let raw = out.action.unwrap();
    let clipped = out.action_clipped.unwrap();
    for (r, c) in raw.iter().zip(&clipped) {
        assert_eq!(*c, r.clamp(-1.0, 1.0));
    }
    assert_eq!(agent.last_action, raw, "the raw action is what gets encoded next");
    // Deterministic: the action is the policy mean, whatever the action noise.
    let mut a = AgentState::new(&m, 5, true);
    let mut b = AgentState::new(&m, 5, true);
    b.noise = NoiseStream::new(5);
    let oa = step(&m, &mut [&mut a], &[StepRequest::First { obs: &obs }], false).unwrap().remove(0);
    let ob = step(&m, &mut [&mut b], &[StepRequest::First { obs: &obs }], false).unwrap().remove(0);
    assert_eq!(oa.action, ob.action);
    assert_ne!(oa.action, Some(raw), "stochastic and deterministic actions differ");
}

#[test]
fn invalid_steps_are_refused_and_change_nothing() {
    let m = model("sdvt-lw", "paper", &[]);
    let obs = vec![0.0f32; OBS];
    let short = vec![0.0f32; OBS - 1];
    let mut nan = obs.clone();
    nan[3] = f32::NAN;
    fn fields<'a>(
        o: Option<&'a [f32]>,
        r: Option<f32>,
        term: Option<&'a [f32]>,
        start: bool,
        fin: bool,
        started: bool,
    ) -> Result<StepRequest<'a>, ProtocolError> {
        let step = StepFields {
            obs: o,
            reward: r,
            terminal_obs: term,
            episode_start: start,
            final_step: fin,
            ..Default::default()
        };
        StepRequest::from_fields(step, started, OBS)
    }
    assert_eq!(
        fields(Some(&obs), None, None, false, false, false),
        Err(ProtocolError::MissingField { field: "episode_start", kind: "first" })
    );
    assert_eq!(
        fields(Some(&obs), Some(1.0), None, true, false, false),
        Err(ProtocolError::UnexpectedField { field: "reward", kind: "first" })
    );
    assert_eq!(
        fields(Some(&short), None, None, true, false, false),
        Err(ProtocolError::WrongLength { field: "obs", expected: OBS, got: OBS - 1 })
    );
    assert_eq!(fields(Some(&nan), None, None, true, false, false), Err(ProtocolError::NonFinite { field: "obs" }));
    assert_eq!(
        fields(Some(&obs), None, None, false, false, true),
        Err(ProtocolError::MissingField { field: "reward", kind: "ordinary" })
    );
    assert_eq!(
        fields(Some(&obs), Some(1.0), Some(&obs), false, false, true),
        Err(ProtocolError::UnexpectedField { field: "terminal_obs", kind: "ordinary" })
    );
    assert_eq!(
        fields(Some(&obs), Some(1.0), None, true, false, true),
        Err(ProtocolError::MissingField { field: "terminal_obs", kind: "rollout-end" })
    );
    assert_eq!(
        fields(Some(&obs), Some(1.0), Some(&obs), false, true, true),
        Err(ProtocolError::UnexpectedField { field: "obs", kind: "final" })
    );
    assert_eq!(
        fields(None, Some(f32::INFINITY), Some(&obs), false, true, true),
        Err(ProtocolError::NonFinite { field: "reward" })
    );

    // An act-only step carries an observation and nothing else, on a started agent.
    fn act(step: StepFields<'_>, started: bool) -> Result<StepRequest<'_>, ProtocolError> {
        StepRequest::from_fields(StepFields { act_only: true, ..step }, started, OBS)
    }
    assert_eq!(act(StepFields { obs: Some(&obs), ..Default::default() }, true), Ok(StepRequest::Act { obs: &obs }));
    assert_eq!(
        act(StepFields { obs: Some(&obs), reward: Some(1.0), ..Default::default() }, true),
        Err(ProtocolError::UnexpectedField { field: "reward", kind: "act-only" })
    );
    assert_eq!(
        act(StepFields { obs: Some(&obs), episode_start: true, ..Default::default() }, true),
        Err(ProtocolError::UnexpectedField { field: "episode_start", kind: "act-only" })
    );
    assert_eq!(act(StepFields::default(), true), Err(ProtocolError::MissingField { field: "obs", kind: "act-only" }));
    let unstarted = AgentState::new(&m, 3, false);
    let request = act(StepFields { obs: Some(&obs), ..Default::default() }, false).expect("fields valid");
    assert_eq!(unstarted.check(&request), Err(ProtocolError::ActBeforeStart));
    // A rollout end may say its s_H is missing instead of carrying it; no other step may.
    let lost = StepFields {
        obs: Some(&obs),
        reward: Some(1.0),
        episode_start: true,
        terminal_obs_missing: true,
        ..Default::default()
    };
    assert_eq!(
        StepRequest::from_fields(lost, true, OBS),
        Ok(StepRequest::RolloutEnd { obs: &obs, reward: 1.0, terminal_obs: &obs })
    );
    assert_eq!(
        StepRequest::from_fields(StepFields { terminal_obs: Some(&obs), ..lost }, true, OBS),
        Err(ProtocolError::UnexpectedField { field: "terminal_obs", kind: "rollout-end" })
    );
    assert_eq!(
        StepRequest::from_fields(StepFields { episode_start: false, ..lost }, true, OBS),
        Err(ProtocolError::UnexpectedField { field: "terminal_obs_missing", kind: "ordinary" })
    );

    // A batch with one bad row is refused as a whole, and no agent changes.
    let mut good = AgentState::new(&m, 1, false);
    let mut fresh = AgentState::new(&m, 2, false);
    let before = (good.noise.position(), fresh.noise.position());
    let err = step(
        &m,
        &mut [&mut good, &mut fresh],
        &[StepRequest::First { obs: &obs }, StepRequest::Ordinary { obs: &obs, reward: 0.0 }],
        false,
    )
    .unwrap_err();
    assert_eq!(err.0, 1);
    assert_eq!((good.noise.position(), fresh.noise.position()), before);
    assert!(!good.started && !fresh.started);

    // After the final step the agent refuses further steps.
    step(&m, &mut [&mut good], &[StepRequest::First { obs: &obs }], false).unwrap();
    let out =
        step(&m, &mut [&mut good], &[StepRequest::Final { reward: 1.0, terminal_obs: &obs }], false).unwrap().remove(0);
    assert!(out.action.is_none() && out.action_clipped.is_none());
    let err = step(&m, &mut [&mut good], &[StepRequest::Ordinary { obs: &obs, reward: 0.0 }], false).unwrap_err();
    assert_eq!(err.1, ProtocolError::Finished);
}

#[test]
fn session_seed_is_a_fixed_function() {
    // Golden value: the Python client reimplements this function and checks the same number.
    assert_eq!(session_seed(0, "reach", 0, 0), session_seed(0, "reach", 0, 0));
    let golden = session_seed(7, "pick-place", 3, 2);
    // Computed independently with Python: hashlib.sha256(...) as documented on `session_seed`.
    assert_eq!(golden, 4_505_362_016_042_228_034);
    let distinct = [
        session_seed(7, "pick-place", 3, 3),
        session_seed(7, "pick-place", 4, 2),
        session_seed(8, "pick-place", 3, 2),
        session_seed(7, "reach", 3, 2),
    ];
    assert!(distinct.iter().all(|&s| s != golden));
}

#[test]
fn stream_positions_restore_exactly() {
    let mut a = NoiseStream::new(123);
    for _ in 0..17 {
        a.normal();
    }
    let mut b = NoiseStream::from_position(a.position());
    let xs: Vec<f32> = (0..10).map(|_| a.gumbel()).collect();
    let ys: Vec<f32> = (0..10).map(|_| b.gumbel()).collect();
    assert_eq!(xs, ys);
}

/// The dense CPU copy (`DenseModel`) computes what the libtorch model computes, for every
/// preset, every step kind, mixed batches (rows that encode and rows that do not,
/// deterministic and stochastic rows) and batch sizes on both sides of its row blocks, with
/// input normalisers that are not the identity.
#[test]
fn dense_copy_computes_the_libtorch_step() {
    use sdvt_core::normaliser::RunningMeanStd;
    use sdvt_core::protocol::DenseModel;
    let mut env = NoiseStream::new(3);
    let stats = |dim: usize, env: &mut NoiseStream| RunningMeanStd {
        mean: (0..dim).map(|_| env.normal() as f64).collect(),
        var: (0..dim).map(|_| 0.1 + env.uniform() as f64 * 4.0).collect(),
        count: 100.0,
    };
    for preset in ["sdvt-lw", "sdvt", "sd-lw", "sd", "ldm", "varibad", "rl2"] {
        let mut m = model(preset, "paper", &[]);
        let mut normalisers = m.policy.normalisers().clone();
        normalisers.state = stats(normalisers.state.dim(), &mut env);
        normalisers.latent = stats(normalisers.latent.dim(), &mut env);
        normalisers.prob = normalisers.prob.as_ref().map(|p| stats(p.dim(), &mut env));
        m.policy.set_normalisers(normalisers);
        let dense = DenseModel::new(&m);
        for n in [1usize, 3, 8, 11] {
            let mut torch: Vec<AgentState> = (0..n).map(|i| AgentState::new(&m, i as u64, i % 3 == 0)).collect();
            let mut copy = torch.clone();
            // Row i starts at step i % 2, so most batches mix first steps with encoding ones;
            // the last step ends a rollout for some rows and the meta-episode for others.
            let obs: Vec<Vec<Vec<f32>>> = (0..5).map(|_| (0..n).map(|_| random_obs(&mut env)).collect()).collect();
            for t in 0..5 {
                let requests: Vec<StepRequest> = (0..n)
                    .filter(|i| t >= i % 2)
                    .map(|i| match (t - i % 2, t) {
                        (0, _) => StepRequest::First { obs: &obs[t][i] },
                        (_, 4) if i % 4 == 1 => StepRequest::Final { reward: 2.5, terminal_obs: &obs[t - 1][i] },
                        (_, 4) => {
                            StepRequest::RolloutEnd { obs: &obs[t][i], reward: 1.0, terminal_obs: &obs[t - 1][i] }
                        }
                        _ => StepRequest::Ordinary { obs: &obs[t][i], reward: i as f32 * 0.7 },
                    })
                    .collect();
                let rows: Vec<usize> = (0..n).filter(|i| t >= i % 2).collect();
                let pick = |agents: &mut Vec<AgentState>| -> Vec<sdvt_core::protocol::StepOutcome> {
                    let mut refs: Vec<&mut AgentState> =
                        agents.iter_mut().enumerate().filter(|(i, _)| rows.contains(i)).map(|(_, a)| a).collect();
                    step(&m, &mut refs, &requests, true).unwrap()
                };
                let expected = pick(&mut torch);
                let mut refs: Vec<&mut AgentState> =
                    copy.iter_mut().enumerate().filter(|(i, _)| rows.contains(i)).map(|(_, a)| a).collect();
                let got = if n % 2 == 1 {
                    step(&dense.with_helper(), &mut refs, &requests, true).unwrap()
                } else {
                    step(&dense, &mut refs, &requests, true).unwrap()
                };
                for (row, (e, g)) in expected.iter().zip(&got).enumerate() {
                    let what = format!("{preset} batch {n} step {t} row {row}");
                    assert_eq!(e.action.is_some(), g.action.is_some(), "{what}");
                    if let (Some(ea), Some(ga)) = (&e.action, &g.action) {
                        assert!(max_abs_diff(ea, ga) < 1e-5, "{what}: action");
                        let (ec, gc) = (e.action_clipped.as_ref().unwrap(), g.action_clipped.as_ref().unwrap());
                        assert!(max_abs_diff(ec, gc) < 1e-5, "{what}: clipped action");
                    }
                    assert!(max_abs_diff(&e.belief.omega, &g.belief.omega) < 1e-5, "{what}: omega");
                    assert!(max_abs_diff(&e.belief.mu, &g.belief.mu) < 1e-5, "{what}: mu");
                    assert!(max_abs_diff(&e.belief.logvar, &g.belief.logvar) < 1e-4, "{what}: logvar");
                    assert!((e.value.unwrap() - g.value.unwrap()).abs() < 1e-4, "{what}: value");
                    assert_eq!(e.noise, g.noise, "{what}: the same noise");
                }
                for (a, b) in torch.iter().zip(&copy) {
                    assert!(max_abs_diff(&a.hidden, &b.hidden) < 1e-5, "{preset} batch {n} step {t}: hidden");
                    assert_eq!((a.steps, a.rollouts, a.finished), (b.steps, b.rollouts, b.finished));
                }
            }
        }
    }
}

/// What makes a session's outputs independent of the server's load (docs/serving.md,
/// "Determinism"): on the dense copy a row gets the same bits in a batch of any size, beside
/// any other rows, as alone with the helper thread (a session at rest), for every row-block
/// size of the kernel. libtorch gives no such promise, so it is not asserted for it.
#[test]
fn a_dense_row_gets_the_same_bits_in_any_batch() {
    use sdvt_core::protocol::DenseModel;
    let m = model("sdvt-lw", "paper", &[]);
    let dense = DenseModel::new(&m);
    let mut env = NoiseStream::new(11);
    let obs: Vec<Vec<Vec<f32>>> = (0..4).map(|_| (0..20).map(|_| random_obs(&mut env)).collect()).collect();
    let bits_of = |model: &dyn sdvt_core::protocol::StepModel, n: usize| -> Vec<Vec<u32>> {
        let mut agents: Vec<AgentState> = (0..n).map(|i| AgentState::new(&m, 100 + i as u64, false)).collect();
        let mut bits = vec![Vec::new(); n];
        for (t, obs) in obs.iter().enumerate() {
            let requests: Vec<StepRequest> = (0..n)
                .map(|i| match t {
                    0 => StepRequest::First { obs: &obs[i] },
                    _ => StepRequest::Ordinary { obs: &obs[i], reward: 0.3 * t as f32 },
                })
                .collect();
            let mut refs: Vec<&mut AgentState> = agents.iter_mut().collect();
            for (row, outcome) in step(model, &mut refs, &requests, false).unwrap().iter().enumerate() {
                bits[row].extend(outcome.value_bits());
            }
        }
        bits
    };
    let batch = bits_of(&dense, 20);
    for n in 1..20 {
        assert_eq!(bits_of(&dense, n), batch[..n], "the first {n} rows of a batch of 20, and alone in a batch of {n}");
    }
    let alone = bits_of(&dense.with_helper(), 1);
    assert_eq!(alone[0], batch[0], "alone with the helper thread, as at rest");
}

/// The dense copy's helper thread (which takes a share of the large products of whichever
/// caller has it) changes nothing: steps from several threads at once, some with the helper and
/// some without, give bit for bit what the same steps give one after another.
#[test]
fn dense_steps_from_many_threads_match_sequential_ones() {
    use sdvt_core::protocol::{DenseModel, StepModel};
    let m = model("sdvt-lw", "paper", &[]);
    let dense = DenseModel::new(&m);
    let run = |seed: u64, helped: bool| -> Vec<f32> {
        let with_helper = dense.with_helper();
        let model: &dyn StepModel = if helped { &with_helper } else { &dense };
        let mut env = NoiseStream::new(seed);
        let mut agent = AgentState::new(model, seed, seed.is_multiple_of(2));
        let mut out = Vec::new();
        let first = random_obs(&mut env);
        step(model, &mut [&mut agent], &[StepRequest::First { obs: &first }], false).unwrap();
        for _ in 0..150 {
            let obs = random_obs(&mut env);
            let o =
                step(model, &mut [&mut agent], &[StepRequest::Ordinary { obs: &obs, reward: env.uniform() }], false)
                    .unwrap()
                    .remove(0);
            out.extend(o.action.unwrap());
            out.extend(o.belief.omega);
            out.extend(o.belief.mu);
        }
        out.extend(agent.hidden);
        out
    };
    let sequential: Vec<Vec<f32>> = (0..4).map(|seed| run(seed, false)).collect();
    let concurrent: Vec<Vec<f32>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4).map(|seed| s.spawn(move || run(seed, seed < 2))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (seed, (a, b)) in sequential.iter().zip(&concurrent).enumerate() {
        assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "agent {seed} differs");
    }
}

/// An act-only step acts from the current hidden state as a step that encodes nothing does,
/// draws one step's noise, and moves nothing else: the steps after it are those of an agent
/// whose stream was advanced by one step's draw instead.
#[test]
fn an_act_only_step_moves_nothing_but_the_noise_stream() {
    let m = model("sdvt-lw", "paper", &[]);
    let shape = sdvt_core::protocol::StepModel::shape(&m);
    let mut env = NoiseStream::new(11);
    let mut agent = AgentState::new(&m, 5, false);
    let s0 = random_obs(&mut env);
    step(&m, &mut [&mut agent], &[StepRequest::First { obs: &s0 }], false).unwrap();
    for _ in 0..3 {
        let s = random_obs(&mut env);
        step(&m, &mut [&mut agent], &[StepRequest::Ordinary { obs: &s, reward: 0.5 }], false).unwrap();
    }
    let (acted, next) = (random_obs(&mut env), random_obs(&mut env));

    // The reference: the same agent, its stream advanced by one step's draw, never told of `acted`.
    let mut skipped = agent.clone();
    skipped.noise.step_noise(shape.num_subtasks, shape.latent_dim, shape.action_dim);

    // What the act-only step returns: the non-encoding step's action and belief from this hidden state.
    let mut as_first = agent.clone();
    as_first.started = false;
    let expected = step(&m, &mut [&mut as_first], &[StepRequest::First { obs: &acted }], false).unwrap().remove(0);
    let before = agent.clone();
    let got = step(&m, &mut [&mut agent], &[StepRequest::Act { obs: &acted }], false).unwrap().remove(0);
    assert_eq!(got.value_bits(), expected.value_bits());
    assert_eq!(got.action_clipped, expected.action_clipped);
    assert_eq!(agent.hidden, before.hidden);
    assert_eq!(agent.last_action, before.last_action);
    assert_eq!(agent.belief, before.belief);
    assert_eq!((agent.steps, agent.rollouts, agent.started), (before.steps, before.rollouts, true));
    assert_eq!(agent.noise.position(), skipped.noise.position());

    let after = step(&m, &mut [&mut agent], &[StepRequest::Ordinary { obs: &next, reward: 1.0 }], false).unwrap();
    let reference = step(&m, &mut [&mut skipped], &[StepRequest::Ordinary { obs: &next, reward: 1.0 }], false).unwrap();
    assert_eq!(after[0].value_bits(), reference[0].value_bits());
    assert_eq!(agent.hidden, skipped.hidden);
}

/// The composition replay keeps act-only records in the stream (they draw noise) and does not
/// encode their actions: the beliefs equal the live session's.
#[test]
fn replays_of_trajectories_with_act_only_steps_match_the_live_steps() {
    let m = model("sdvt-lw", "paper", &[]);
    let mut env = NoiseStream::new(12);
    let mut agent = AgentState::new(&m, 9, true);
    let mut records = Vec::new();
    let mut beliefs = Vec::new();
    let mut push = |record: StepRecord, agent: &mut AgentState| {
        let request = StepRequest::from_record(&record, agent.started, OBS).expect("valid step");
        let out = step(&m, &mut [agent], &[request], false).unwrap().remove(0);
        beliefs.push(out.belief.clone());
        records.push(StepRecord { action: out.action, ..record });
    };
    push(StepRecord { obs: Some(random_obs(&mut env)), episode_start: true, ..Default::default() }, &mut agent);
    for t in 0..12 {
        let obs = Some(random_obs(&mut env));
        let record = match t % 4 {
            1 => StepRecord { obs, act_only: true, ..Default::default() },
            3 => StepRecord {
                obs,
                reward: Some(0.25),
                episode_start: true,
                terminal_obs_missing: true,
                ..Default::default()
            },
            _ => StepRecord { obs, reward: Some(t as f32), ..Default::default() },
        };
        push(record, &mut agent);
    }
    let replayed = replay(&m, &records, 9).expect("replay");
    assert_eq!(replayed, beliefs);
}
