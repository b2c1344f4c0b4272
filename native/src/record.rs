//! What a benchmark record (a run's `run.json`, a checkpoint's manifest) keeps about the native
//! benchmark under `versions`, and how it is read back, so that the trainer's evaluation and the
//! Python environment rebuild the observation a model was trained on.

use std::collections::BTreeMap;

use crate::oracle::Oracle;
use crate::task::Split;
use crate::version::WorldVersion;
use crate::world::World;
use crate::NativeError;

/// The world version; a record without it predates version 2 and ran on v1.
pub const WORLD_KEY: &str = "native_world";
/// The SHA-256 of the world file's text.
pub const WORLD_SHA_KEY: &str = "native_world_sha256";
/// The split's name and the SHA-256 of its file.
pub const SPLIT_KEY: &str = "native_split";
pub const SPLIT_SHA_KEY: &str = "native_split_sha256";
/// Present only for calibration runs: the oracle observation ([`Oracle::record_value`]).
pub const ORACLE_KEY: &str = "native_oracle";

/// The `versions` a record keeps for `world`, `split` and `oracle`.
pub fn versions(world: &World, split: &Split, oracle: Option<Oracle>) -> BTreeMap<String, String> {
    let mut versions: BTreeMap<String, String> = [
        (WORLD_KEY, world.version().name().to_string()),
        (WORLD_SHA_KEY, world.sha256()),
        (SPLIT_KEY, split.name.clone()),
        (SPLIT_SHA_KEY, split.sha256()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    if let Some(o) = oracle {
        versions.insert(ORACLE_KEY.to_string(), o.record_value().to_string());
    }
    versions
}

/// The world version a record names.
pub fn world_version(versions: &BTreeMap<String, String>) -> Result<WorldVersion, NativeError> {
    versions.get(WORLD_KEY).map_or(Ok(WorldVersion::V1), |name| WorldVersion::from_name(name))
}

/// Whether `world`'s file is the one the record was made with.
pub fn same_world(world: &World, versions: &BTreeMap<String, String>) -> bool {
    versions.get(WORLD_SHA_KEY) == Some(&world.sha256())
}

/// The split of a record's task lists (named as recorded).
pub fn split(train: &[String], test: &[String], versions: &BTreeMap<String, String>) -> Result<Split, NativeError> {
    Split::from_lists(versions.get(SPLIT_KEY).map_or("recorded", String::as_str), train, test)
}

/// The oracle observation a record names, if any.
pub fn oracle(versions: &BTreeMap<String, String>) -> Result<Option<Oracle>, NativeError> {
    versions.get(ORACLE_KEY).map(|v| Oracle::from_record_value(v)).transpose()
}
