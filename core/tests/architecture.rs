//! The networks have exactly the reference's shapes: the parameter counts of docs/method.md,
//! "Network shapes" (S = 40, A = 4, L = 5, paper sizes; paper Table 11), and the initialisations
//! of its "Inference network" and "Policy on the belief".
mod common;
use common::model;
use sdvt_core::ParamGroup;
use tch::Kind;

fn counts(preset: &str) -> (i64, i64, i64) {
    let m = model(preset, "paper", &[]);
    (
        m.parameter_count(ParamGroup::Encoder),
        m.parameter_count(ParamGroup::RewardDecoder) + m.parameter_count(ParamGroup::StateDecoder),
        m.parameter_count(ParamGroup::Policy),
    )
}

#[test]
fn parameter_counts_match_the_reference() {
    assert_eq!(counts("sdvt-lw"), (1_047_455, 174_821, 235_401));
    assert_eq!(counts("sd-lw"), (1_047_455, 25_637, 235_401));
    assert_eq!(counts("sdvt"), (1_052_580, 174_871, 235_721));
    assert_eq!(counts("sd"), (1_052_580, 25_687, 235_721));
    assert_eq!(counts("varibad"), (251_290, 25_577, 202_249));
    assert_eq!(counts("ldm"), (251_290, 25_577, 202_249));
    // RL2: VariBAD's encoder and policy, no decoders.
    assert_eq!(counts("rl2"), (251_290, 0, 202_249));
}

#[test]
fn state_decoder_and_dispersion_breakdown() {
    let m = model("sdvt-lw", "paper", &[]);
    assert_eq!(m.parameter_count(ParamGroup::StateDecoder), 12_408);
    assert_eq!(m.parameter_count(ParamGroup::RewardDecoder), 162_413);
    let dispersion: i64 = m
        .variables(ParamGroup::RewardDecoder)
        .iter()
        .filter(|(n, _)| n.contains("dispersion"))
        .map(|(_, t)| t.numel() as i64)
        .sum();
    assert_eq!(dispersion, 133_120);
}

#[test]
fn gru_is_orthogonal_with_zero_biases() {
    let m = model("sdvt-lw", "paper", &[]);
    let vars = m.variables(ParamGroup::Encoder);
    let get = |name: &str| vars.iter().find(|(n, _)| n.ends_with(name)).expect(name).1.shallow_clone();
    for name in ["gru.weight_ih_l0", "gru.weight_hh_l0"] {
        let w = get(name); // [768, in]: columns orthonormal
        let gram = w.transpose(0, 1).matmul(&w);
        let eye = tch::Tensor::eye(gram.size()[0], (Kind::Float, tch::Device::Cpu));
        let err = (gram - eye).abs().max().double_value(&[]);
        assert!(err < 1e-4, "{name} is not orthogonal: {err}");
    }
    for name in ["gru.bias_ih_l0", "gru.bias_hh_l0"] {
        assert_eq!(get(name).abs().sum(Kind::Float).double_value(&[]), 0.0);
    }
}

#[test]
fn policy_normc_init_and_soft_clipped_std() {
    let m = model("sdvt-lw", "paper", &[]);
    let vars = m.variables(ParamGroup::Policy);
    for (name, w) in
        vars.iter().filter(|(n, _)| (n.contains("actor") || n.contains("critic.")) && n.ends_with("weight"))
    {
        let norms = w.square().sum_dim_intlist(1, false, Kind::Float).sqrt();
        let err = (norms - 5.0 / 3.0).abs().max().double_value(&[]);
        assert!(err < 1e-5, "{name}: row norms differ from 5/3 by {err}");
    }
    let mean_head = &vars.iter().find(|(n, _)| n == "policy.mean_head.weight").unwrap().1;
    let norms = mean_head.square().sum_dim_intlist(1, false, Kind::Float).sqrt();
    assert!((norms - 1.0).abs().max().double_value(&[]) < 1e-5);
    let std = Vec::<f32>::try_from(m.policy.std()).unwrap();
    for s in &std {
        assert!((s - 0.9968).abs() < 1e-4, "std at init {s}");
    }
    // softclip keeps the std inside (0.5, 1.5) whatever logstd is.
    let logstd = &vars.iter().find(|(n, _)| n == "policy.logstd").unwrap().1;
    for value in [-50.0, -1.0, 0.7, 50.0] {
        let _ = tch::no_grad(|| logstd.shallow_clone().fill_(value));
        let s = Vec::<f32>::try_from(m.policy.std()).unwrap();
        assert!(s.iter().all(|x| (0.5..=1.5).contains(x)), "std {s:?} for logstd {value}");
    }
}
