#![allow(dead_code)]
use sdvt_core::{BenchmarkSpec, Config, Dims, SdvtModel};
use tch::Device;

pub const METAWORLD_DIMS: Dims = Dims { obs_dim: 39, action_dim: 4 };

pub fn ml10() -> BenchmarkSpec {
    BenchmarkSpec { name: "metaworld:ML10".into(), num_train_tasks: 10 }
}

pub fn config(preset: &str, profile: &str, overrides: &[&str]) -> Config {
    let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    Config::resolve(preset, Some(profile), &ml10(), &overrides).expect("config resolves").0
}

pub fn model(preset: &str, profile: &str, overrides: &[&str]) -> SdvtModel {
    SdvtModel::new(&config(preset, profile, overrides), METAWORLD_DIMS, Device::Cpu, 7)
}

/// Largest absolute difference between two equal-length slices.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}
