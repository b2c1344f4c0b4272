//! The native benchmark as an [`EnvPool`]: one [`NativeEnv`] per slot, in-process, and the
//! calibration oracles that extend its observation.

use super::{record, NativeEnv, Observation, Oracle, Split, Task, World, WorldVersion, ACTION_DIM, NUM_VARIANTS};
use crate::env::{Benchmark, EnvPool, TaskInstance};
use sdvt_core::checkpoint::BenchmarkRecord;
use sdvt_core::config::BenchmarkName;

/// The native benchmark of composed subtasks (pure Rust, in-process).
pub struct NativePool {
    benchmark: Benchmark,
    world: World,
    tasks: Vec<Task>,
    envs: Vec<NativeEnv>,
    /// The world's floats and what the oracle appends (docs/native-benchmark.md,
    /// "Calibration oracles").
    observation: Observation,
    /// The task index each slot runs.
    slot_tasks: Vec<usize>,
}

impl NativePool {
    pub fn new(world: World, split: Split, seed: u64, slots: usize) -> anyhow::Result<Self> {
        Self::with_observation(world, split, seed, slots, None)
    }

    /// As [`NativePool::new`]; with an oracle, every observation also holds what it tells
    /// ([`Oracle`]). The world version and the oracle are recorded in the benchmark record, so
    /// resume and eval rebuild the same observation.
    pub fn with_observation(
        world: World,
        split: Split,
        seed: u64,
        slots: usize,
        oracle: Option<Oracle>,
    ) -> anyhow::Result<Self> {
        let record = BenchmarkRecord {
            name: BenchmarkName::Native.to_string(),
            seed,
            train_tasks: split.train.iter().map(|t| t.name.clone()).collect(),
            test_tasks: split.test.iter().map(|t| t.name.clone()).collect(),
            versions: record::versions(&world, &split, oracle),
        };
        let tasks: Vec<Task> = split.train.into_iter().chain(split.test).collect();
        anyhow::ensure!(!tasks.is_empty(), "the split has no tasks");
        for task in &tasks {
            world.check_task(task)?;
        }
        let observation = Observation::new(&world, &tasks, oracle);
        let envs = (0..slots).map(|_| NativeEnv::new(&world, &tasks[0], 0, seed)).collect();
        let benchmark =
            Benchmark { record, obs_dim: observation.dim(), action_dim: ACTION_DIM, num_variants: NUM_VARIANTS };
        Ok(Self { benchmark, world, tasks, envs, observation, slot_tasks: vec![0; slots] })
    }

    /// The default world and split.
    pub fn default_benchmark(seed: u64, slots: usize) -> anyhow::Result<Self> {
        Self::new(World::default_world()?, Split::default_split()?, seed, slots)
    }

    /// The world version a benchmark record names (v1 for records from before v2 existed).
    pub fn recorded_world(record: &BenchmarkRecord) -> anyhow::Result<WorldVersion> {
        Ok(record::world_version(&record.versions)?)
    }

    /// The recorded world version with the tasks a benchmark record lists (the split a run
    /// was trained with, default or not); the record is kept as it is, split name and hash
    /// included.
    pub fn for_record(record: &BenchmarkRecord, slots: usize) -> anyhow::Result<Self> {
        let world = World::builtin(Self::recorded_world(record)?)?;
        let split = record::split(&record.train_tasks, &record.test_tasks, &record.versions)?;
        let oracle = record::oracle(&record.versions)?;
        if !record::same_world(&world, &record.versions) {
            eprintln!("warning: the native world file differs from the one this model was trained on");
        }
        let mut pool = Self::with_observation(world, split, record.seed, slots, oracle)?;
        pool.benchmark.record = record.clone();
        Ok(pool)
    }
}

impl EnvPool for NativePool {
    fn benchmark(&self) -> &Benchmark {
        &self.benchmark
    }

    fn num_slots(&self) -> usize {
        self.envs.len()
    }

    fn set_task(&mut self, slot: usize, instance: TaskInstance) -> anyhow::Result<()> {
        let task = self.tasks.get(instance.task).ok_or_else(|| anyhow::anyhow!("no task {}", instance.task))?;
        anyhow::ensure!(instance.variant < NUM_VARIANTS, "variant {} out of range", instance.variant);
        self.envs[slot] = NativeEnv::new(&self.world, task, instance.variant, self.benchmark.record.seed);
        self.slot_tasks[slot] = instance.task;
        Ok(())
    }

    fn reset(&mut self, slot: usize, obs: &mut [f32]) -> anyhow::Result<()> {
        self.envs[slot].reset(obs);
        self.observation.write_extras(&self.envs[slot], self.slot_tasks[slot], obs);
        Ok(())
    }

    fn step(
        &mut self,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        success: &mut [bool],
    ) -> anyhow::Result<()> {
        let (s, a) = (self.benchmark.obs_dim, ACTION_DIM);
        for i in 0..self.envs.len() {
            let obs = &mut obs[i * s..(i + 1) * s];
            let (r, ok) = self.envs[i].step(&actions[i * a..(i + 1) * a], obs);
            self.observation.write_extras(&self.envs[i], self.slot_tasks[i], obs);
            rewards[i] = r;
            success[i] = ok;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::{scripted_action, Subtask, V1_OBS_DIM};
    use super::*;

    fn pool(oracle: Option<Oracle>) -> NativePool {
        NativePool::with_observation(World::default_world().unwrap(), Split::default_split().unwrap(), 3, 2, oracle)
            .unwrap()
    }

    /// Runs `press-reach` (variant 7) in slot 1 of each pool with the scripted policy for
    /// `steps` steps, checking that every pool steps the same world; returns the pools'
    /// observations of slot 1, one per step.
    fn step_press_reach(pools: &mut [&mut NativePool], steps: usize) -> Vec<Vec<Vec<f32>>> {
        let obs_dim = World::default_world().unwrap().obs_dim();
        let task = pools[0].benchmark().task_names().iter().position(|n| n == "press-reach").unwrap();
        let mut obs: Vec<Vec<f32>> = pools.iter().map(|p| vec![0.0; 2 * p.benchmark().obs_dim]).collect();
        for (p, o) in pools.iter_mut().zip(&mut obs) {
            p.set_task(1, TaskInstance { task, variant: 7 }).unwrap();
            p.reset_all(o).unwrap();
        }
        let mut seen = vec![Vec::new(); pools.len()];
        for _ in 0..steps {
            let mut actions = [0.3, -0.7, 1.0, 0.0, 0.0, 0.0];
            actions[3..].copy_from_slice(&scripted_action(&pools[0].envs[1]));
            let mut outcomes = Vec::new();
            for (p, o) in pools.iter_mut().zip(&mut obs) {
                let (mut r, mut ok) = ([0.0; 2], [false; 2]);
                p.step(&actions, o, &mut r, &mut ok).unwrap();
                outcomes.push((r, ok));
            }
            let d0 = pools[0].benchmark().obs_dim;
            for (k, (p, o)) in pools.iter().zip(&obs).enumerate() {
                let d = p.benchmark().obs_dim;
                assert_eq!(o[..obs_dim], obs[0][..obs_dim], "pool {k}: slot 0 differs");
                assert_eq!(o[d..d + obs_dim], obs[0][d0..d0 + obs_dim], "pool {k}: slot 1 differs");
                seen[k].push(o[d..2 * d].to_vec());
            }
            assert!(outcomes.windows(2).all(|w| w[0] == w[1]), "rewards or success differ between pools");
        }
        seen
    }

    #[test]
    fn oracle_observations_append_the_goal_and_what_they_tell_to_the_same_steps() {
        let (mut plain, mut full, mut current) = (pool(None), pool(Some(Oracle::Full)), pool(Some(Oracle::Current)));
        let w = World::default_world().unwrap().obs_dim();
        // Two positions (the longest default task has two subtasks) of six subtasks each.
        let (df, dc) = (w + 2 + 2 * 6, w + 2 + 6);
        assert_eq!([plain.benchmark().obs_dim, full.benchmark().obs_dim, current.benchmark().obs_dim], [w, df, dc]);
        let seen = step_press_reach(&mut [&mut plain, &mut full, &mut current], 60);
        let goal = full.envs[1].goal();
        let at = |position: usize, subtask: Subtask| position * 6 + subtask.index();
        for (full_obs, current_obs) in seen[1].iter().zip(&seen[2]) {
            assert_eq!(full_obs[w..w + 2], goal);
            assert_eq!(current_obs[w..w + 2], goal);
            // The full code: press at position 0, reach at position 1, nothing after.
            let code = &full_obs[w + 2..];
            let hot: Vec<usize> = (0..code.len()).filter(|&i| code[i] == 1.0).collect();
            assert_eq!(hot, [at(0, Subtask::Press), at(1, Subtask::Reach)]);
        }
        // The current subtask follows the progress lamps: press until the first lamp is lit,
        // then reach (and reach still once both are done).
        let lamp0 = w - 4;
        let due: Vec<usize> = seen[2].iter().map(|o| o[w + 2..].iter().position(|&x| x == 1.0).unwrap()).collect();
        assert!(seen[2].iter().all(|o| o[w + 2..].iter().sum::<f32>() == 1.0));
        let pressed_at = seen[2].iter().position(|o| o[lamp0] == 1.0).expect("the scripted policy presses");
        assert!(due[..pressed_at].iter().all(|&i| i == Subtask::Press.index()), "{due:?}");
        assert!(due[pressed_at..].iter().all(|&i| i == Subtask::Reach.index()), "{due:?}");
        assert!(seen[2].last().unwrap()[lamp0 + 1] == 1.0, "the scripted policy reaches within 60 steps");

        // A record keeps the oracle; an unknown oracle value is refused by name.
        for (pool, d) in [(&full, df), (&current, dc)] {
            let record = pool.benchmark().record.clone();
            assert_eq!(NativePool::for_record(&record, 1).unwrap().benchmark().obs_dim, d);
        }
        let mut bad = full.benchmark().record.clone();
        bad.versions.insert(record::ORACLE_KEY.into(), "goal".into());
        let err = NativePool::for_record(&bad, 1).err().unwrap().to_string();
        assert!(err.contains("unknown native oracle `goal`"), "{err}");
    }

    #[test]
    fn records_name_their_world_and_records_from_before_v2_ran_on_v1() {
        let record = pool(None).benchmark().record.clone();
        assert_eq!(record.versions[record::WORLD_KEY], "v2");
        assert_eq!(NativePool::for_record(&record, 1).unwrap().world.version(), WorldVersion::V2);
        // A v1 record written before the key existed: the v1 world, its 10-float observation.
        let v1 = NativePool::new(
            World::builtin(WorldVersion::V1).unwrap(),
            Split::default_for(WorldVersion::V1).unwrap(),
            3,
            1,
        )
        .unwrap();
        let mut old = v1.benchmark().record.clone();
        old.versions.remove(record::WORLD_KEY);
        let rebuilt = NativePool::for_record(&old, 1).unwrap();
        assert_eq!((rebuilt.world.version(), rebuilt.benchmark().obs_dim), (WorldVersion::V1, V1_OBS_DIM));
        assert_eq!(rebuilt.benchmark().record, old);
        let mut bad = record;
        bad.versions.insert(record::WORLD_KEY.into(), "v9".into());
        let err = NativePool::for_record(&bad, 1).err().unwrap().to_string();
        assert!(err.contains("unknown native world `v9`"), "{err}");
        // A task longer than v2's progress bar is refused by name.
        let long =
            Split::from_toml("long", "train = [\"reach-press-home-push-grasp\"]\ntest = [\"press-reach\"]").unwrap();
        let err = NativePool::new(World::default_world().unwrap(), long, 0, 1).err().unwrap().to_string();
        assert!(err.contains("reach-press-home-push-grasp") && err.contains("progress.lamps"), "{err}");
    }
}
