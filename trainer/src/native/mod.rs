//! The native benchmark (the `sdvt-native` crate: world, tasks, splits, the environment and
//! its calibration oracles; docs/native-benchmark.md) and [`NativePool`], which serves it to
//! the trainer as an [`crate::env::EnvPool`].

mod pool;

pub use pool::NativePool;
pub use sdvt_native::*;
