//! The benchmark registry: the one place that turns a benchmark name ([`BenchmarkName`],
//! parsed only by `sdvt_core::config`) into what the trainer needs from it. The generic pool
//! (`crate::env`) and the backends (`crate::native`, `crate::metaworld`) do not know each
//! other; only this module names them all.

use crate::env::EnvPool;
use crate::metaworld::{self, MetaWorldPool, PoolOptions};
use crate::native::{self, NativePool, Split, WorldVersion};
use sdvt_core::checkpoint::BenchmarkRecord;
use sdvt_core::config::{BenchmarkName, BenchmarkSpec};

/// A pool of `slots` environments for a recorded benchmark (as in run.json or a checkpoint
/// manifest), so evaluation uses exactly the tasks and variants the model was trained on;
/// `options` say where Meta-World's workers run (the native benchmark has none).
pub fn pool_for(record: &BenchmarkRecord, slots: usize, options: &PoolOptions) -> anyhow::Result<Box<dyn EnvPool>> {
    Ok(match record.name.parse()? {
        BenchmarkName::Native => Box::new(NativePool::for_record(record, slots)?),
        BenchmarkName::MetaWorld(set) => Box::new(MetaWorldPool::for_record(&set, record, slots, options)?),
    })
}

/// The number of variants per task of a recorded benchmark, without starting its environments.
pub fn recorded_num_variants(record: &BenchmarkRecord) -> anyhow::Result<u32> {
    Ok(match record.name.parse()? {
        BenchmarkName::Native => native::NUM_VARIANTS,
        BenchmarkName::MetaWorld(_) => metaworld::NUM_VARIANTS,
    })
}

/// The configuration's view of a benchmark with its default split: N_train (which K takes for
/// SDVT and SD) comes from the benchmark itself.
pub fn default_spec(name: &BenchmarkName) -> anyhow::Result<BenchmarkSpec> {
    let num_train_tasks = match name {
        BenchmarkName::Native => Split::default_for(WorldVersion::DEFAULT)?.train.len(),
        BenchmarkName::MetaWorld(set) => metaworld::num_train_tasks(set)?,
    };
    Ok(BenchmarkSpec { name: name.to_string(), num_train_tasks })
}
