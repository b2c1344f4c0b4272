//! The world versions (docs/native-benchmark.md, "Versions"), apart from the world file so that
//! tasks, splits and worlds can all name them.

use crate::NativeError;

/// A version of the world (docs/native-benchmark.md, "Versions"). Each has its own world file
/// and default split, compiled in; every run records which it used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum WorldVersion {
    /// The first world: the stage reached within a rollout is not observed, so tasks are not
    /// Markov given the task. Kept so archived results can be reproduced.
    V1,
    /// The stage is shown by a progress bar, the held puck by a flag, and tolerances are
    /// wider: Markov given the task, calibrated for learnability and recombination.
    V2,
}

impl WorldVersion {
    /// Every version, oldest first.
    pub const ALL: [WorldVersion; 2] = [WorldVersion::V1, WorldVersion::V2];
    /// The version used when none is named.
    pub const DEFAULT: WorldVersion = WorldVersion::V2;

    /// The name used on the command line and in run records: `v1`, `v2`.
    pub fn name(self) -> &'static str {
        match self {
            WorldVersion::V1 => "v1",
            WorldVersion::V2 => "v2",
        }
    }

    /// The version with this name.
    pub fn from_name(name: &str) -> Result<WorldVersion, NativeError> {
        WorldVersion::ALL
            .into_iter()
            .find(|v| v.name() == name)
            .ok_or_else(|| NativeError::UnknownWorld { name: name.to_string() })
    }

    /// The number a world file gives in its `version` key (absent means 1).
    pub(crate) fn number(self) -> u32 {
        match self {
            WorldVersion::V1 => 1,
            WorldVersion::V2 => 2,
        }
    }
}

impl std::fmt::Display for WorldVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
