//! The `sdvt-train` binary: errors, `init`, `eval`, split files, and a run killed while writing a
//! checkpoint (held at a test-only pause point, so the kill cannot miss).
mod common;
use sdvt_core::checkpoint;
use sdvt_core::ParamGroup;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_sdvt-train"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("sdvt-train runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The shared tiny configuration with rollouts of 6 steps.
const EXTRA: &[&str] = &["max_episode_steps=6", "num_vae_updates=1", "ppo_num_epochs=1", "num_frames=120"];

#[test]
fn bad_input_is_a_clear_error() {
    let out = run(&["--preset", "sdvtt", "--out", "/tmp/never"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("unknown preset `sdvtt`"), "{}", stderr(&out));
    let out = run(&["--out", "/tmp/never-a", "--set", "no_such_key=1"]);
    assert!(!out.status.success() && stderr(&out).contains("`no_such_key`"), "{}", stderr(&out));
    let out = run(&["--out", "/tmp/never-b", "--set", "policy_num_steps=10"]);
    assert!(!out.status.success() && stderr(&out).contains("max_rollouts_per_task"), "{}", stderr(&out));
    let out = run(&["--benchmark", "atari", "--out", "/tmp/never-c"]);
    assert!(!out.status.success() && stderr(&out).contains("`atari`"), "{}", stderr(&out));
    let out = run(&["--frobnicate"]);
    assert!(!out.status.success() && stderr(&out).contains("--frobnicate"), "{}", stderr(&out));
    let out = run(&["resume", "/nonexistent/run"]);
    assert!(!out.status.success() && stderr(&out).contains("/nonexistent/run"), "{}", stderr(&out));
    let out = run(&["eval", "/nonexistent/ckpt"]);
    assert!(!out.status.success() && stderr(&out).contains("/nonexistent/ckpt"), "{}", stderr(&out));
    let help = run(&["--help"]);
    let text = String::from_utf8_lossy(&help.stdout);
    for word in ["--preset", "--benchmark", "--profile", "--set", "--out", "resume", "eval", "init"] {
        assert!(text.contains(word), "--help lacks {word}");
    }
}

#[test]
fn init_writes_an_untrained_checkpoint_of_any_shape() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("untrained");
    // Run from outside the checkout: the manifest names the commit the trainer was built from.
    let out = bin()
        .args(["init", "--obs-dim", "39", "--action-dim", "4", "--out", out_dir.to_str().unwrap()])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let loaded = checkpoint::load(&out_dir, tch::Device::Cpu).unwrap();
    assert_eq!(loaded.model.dims.state_dim(), 40);
    assert_eq!(loaded.model.parameter_count(ParamGroup::Encoder), 1_047_455);
    assert_eq!(loaded.manifest.info.source.preset, "sdvt-lw");
    let head = std::process::Command::new("git")
        .args(["-C", env!("CARGO_MANIFEST_DIR"), "rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned());
    assert_eq!(loaded.manifest.info.git_commit, head, "the build's commit");
    let small = dir.path().join("small");
    let out = run(&[
        "init",
        "--obs-dim",
        "7",
        "--action-dim",
        "2",
        "--preset",
        "varibad",
        "--profile",
        "cpu",
        "--out",
        small.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(checkpoint::load(&small, tch::Device::Cpu).unwrap().model.dims.obs_dim, 7);
    let again = run(&["init", "--obs-dim", "7", "--action-dim", "2", "--out", small.to_str().unwrap()]);
    assert!(!again.status.success() && stderr(&again).contains("already exists"), "{}", stderr(&again));
    // SDVT's K is N_train of the benchmark's own split, for the native benchmark too.
    let native = dir.path().join("native");
    let args = ["init", "--obs-dim", "9", "--action-dim", "2", "--preset", "sdvt", "--benchmark", "native"];
    let out = run(&[&args[..], &["--profile", "cpu", "--out", native.to_str().unwrap()]].concat());
    assert!(out.status.success(), "{}", stderr(&out));
    let train = sdvt_trainer::native::Split::default_for(sdvt_trainer::native::WorldVersion::DEFAULT).unwrap().train;
    let k = checkpoint::load(&native, tch::Device::Cpu).unwrap().model.encoder.num_subtasks;
    assert_eq!(k, train.len(), "K = N_train of the default split");
    // MAML and PEARL checkpoints, read back by their own reader.
    for preset in ["maml", "pearl"] {
        let path = dir.path().join(preset);
        let args = ["init", "--obs-dim", "9", "--action-dim", "2", "--preset", preset, "--profile", "cpu"];
        let out = run(&[&args[..], &["--out", path.to_str().unwrap()]].concat());
        assert!(out.status.success(), "{}", stderr(&out));
        let (model, manifest, _) = sdvt_core::baselines::BaselineModel::load(&path, tch::Device::Cpu).unwrap();
        assert_eq!((manifest.info.source.preset.as_str(), model.actor().dims().obs_dim), (preset, 9));
        assert!(checkpoint::load(&path, tch::Device::Cpu).is_err(), "not an SDVT-family checkpoint");
    }
    let bad = run(&["init", "--obs-dim", "9", "--action-dim", "2", "--benchmark", "atari", "--out", "/tmp/never-d"]);
    assert!(!bad.status.success() && stderr(&bad).contains("--benchmark atari"), "{}", stderr(&bad));
}

fn wait_for(path: &Path, timeout: Duration) {
    let start = Instant::now();
    while !path.exists() {
        assert!(start.elapsed() < timeout, "the trainer never reached the pause point");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_run_killed_while_saving_resumes_from_the_previous_checkpoint() {
    for point in ["checkpoint-before-rename", "resume-before-rename"] {
        let dir = tempfile::tempdir().unwrap();
        let run_dir = dir.path().join("run");
        let marker = dir.path().join("paused");
        let mut args = vec!["--preset", "sdvt", "--no-progress", "--out", run_dir.to_str().unwrap()];
        let tiny = common::tiny_args(EXTRA);
        args.extend(tiny.iter().map(String::as_str));
        let mut child = bin()
            .args(&args)
            .env("SDVT_TEST_PAUSE_AT", point)
            .env("SDVT_TEST_PAUSE_SKIP", "2")
            .env("SDVT_TEST_PAUSE_MARKER", &marker)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        wait_for(&marker, Duration::from_secs(120));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let ckpt = |i: u32| run_dir.join("checkpoints").join(format!("iter-{i:06}"));
        assert!(!ckpt(3).exists(), "{point}: the interrupted checkpoint appeared");
        checkpoint::load(&ckpt(2), tch::Device::Cpu)
            .unwrap_or_else(|e| panic!("{point}: previous checkpoint unusable: {e}"));
        let out = run(&["resume", run_dir.to_str().unwrap(), "--no-progress"]);
        assert!(out.status.success(), "{point}: {}", stderr(&out));
        assert!(stderr(&out).contains("at iteration 2"), "{}", stderr(&out));
        // 120 frames / (2 slots x 12 steps) = 5 iterations; the run finished and evaluated.
        checkpoint::load(&ckpt(5), tch::Device::Cpu).unwrap();
        assert!(run_dir.join("eval").join("final.md").exists());
        let out = run(&["eval", ckpt(5).to_str().unwrap(), "--split", "test", "--variants", "3", "--deterministic"]);
        assert!(out.status.success(), "{}", stderr(&out));
        let table = String::from_utf8_lossy(&out.stdout);
        assert!(table.contains("test mean") && table.contains("deterministic"), "{table}");
        assert!(run_dir.join("eval").join("eval-test-deterministic-seed0-composition.png").exists());
    }
}

/// Writes `split_text` to `dir/two-tasks.toml` and trains two tiny iterations on it with
/// `args` into `dir/run`, which it returns.
fn train_two_iterations_on_split(dir: &Path, split_text: &str, args: &[&str]) -> std::path::PathBuf {
    let split = dir.join("two-tasks.toml");
    std::fs::write(&split, split_text).unwrap();
    let run_dir = dir.join("run");
    let mut all = args.to_vec();
    all.extend(["--no-progress", "--max-iterations", "2"]);
    all.extend(["--split-file", split.to_str().unwrap(), "--out", run_dir.to_str().unwrap()]);
    let tiny = common::tiny_args(EXTRA);
    all.extend(tiny.iter().map(String::as_str));
    let out = run(&all);
    assert!(out.status.success(), "{}", stderr(&out));
    run_dir
}

#[test]
fn an_evaluation_trace_holds_every_step_and_adds_up_to_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let text = "train = [\"reach\", \"press\"]\ntest = [\"press-reach\"]\n";
    let run_dir = train_two_iterations_on_split(dir.path(), text, &["--preset", "sdvt-lw", "--oracle"]);
    let ckpt = run_dir.join("checkpoints").join("iter-000002");
    let out = run(&["eval", ckpt.to_str().unwrap(), "--variants", "2", "--trace"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run_dir.join("eval").join("eval-all-stochastic-seed0.json")).unwrap())
            .unwrap();
    let csv = std::fs::read_to_string(run_dir.join("eval").join("eval-all-stochastic-seed0-trace.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    // v2's 15 observation floats, the oracle's goal (2) and its one-hot of the subtask at each
    // position of the split's longest task (2 x 6).
    let obs_dim = 15 + 2 + 2 * 6;
    assert_eq!(header.len(), 4 + obs_dim + 3 + 2, "{header:?}");
    assert_eq!(&header[..5], ["task", "variant", "rollout", "step", "obs_0"]);
    assert_eq!(&header[header.len() - 3..], ["action_2", "reward", "success"]);
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // 3 tasks x 2 variants x 2 rollouts x 6 steps.
    assert_eq!(rows.len(), 3 * 2 * 2 * 6);
    for task in report["tasks"].as_array().unwrap() {
        for episode in task["episodes"].as_array().unwrap() {
            for (rollout, expected) in episode["rollout_returns"].as_array().unwrap().iter().enumerate() {
                let steps: Vec<&Vec<&str>> = rows
                    .iter()
                    .filter(|r| {
                        r[0] == task["task"].as_str().unwrap()
                            && r[1].parse::<u64>().ok() == episode["variant"].as_u64()
                            && r[2].parse::<usize>() == Ok(rollout)
                    })
                    .collect();
                let in_order: Vec<String> = (0..6).map(|t| t.to_string()).collect();
                assert_eq!(steps.iter().map(|r| r[3].to_owned()).collect::<Vec<_>>(), in_order);
                let total: f64 = steps.iter().map(|r| r[r.len() - 2].parse::<f32>().unwrap() as f64).sum();
                assert!((total - expected.as_f64().unwrap()).abs() < 1e-3, "{total} against {expected}");
                let succeeded = steps.iter().any(|r| r[r.len() - 1] == "1");
                assert_eq!(succeeded, episode["rollout_success"][rollout].as_bool().unwrap());
            }
        }
    }
    let out = run(&["eval", ckpt.to_str().unwrap(), "--protocol", "metaworld-v3", "--trace"]);
    assert!(!out.status.success() && stderr(&out).contains("--trace is for the paper protocol"), "{}", stderr(&out));
}

#[test]
fn a_split_file_is_trained_resumed_and_evaluated_on_its_own_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let text = "train = [\"reach\", \"press\"]\ntest = [\"press-reach\"]\n";
    let run_dir = train_two_iterations_on_split(dir.path(), text, &["--preset", "sdvt"]);
    let ckpt = |i: u32| run_dir.join("checkpoints").join(format!("iter-{i:06}"));
    let manifest = checkpoint::load(&ckpt(2), tch::Device::Cpu).unwrap().manifest;
    let benchmark = &manifest.info.benchmark;
    assert_eq!(benchmark.train_tasks, ["reach", "press"]);
    assert_eq!(benchmark.test_tasks, ["press-reach"]);
    assert_eq!(benchmark.versions["native_split"], "two-tasks");
    let sha = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(text.as_bytes()))
    };
    assert_eq!(benchmark.versions["native_split_sha256"], sha);
    // SDVT's K is the number of train tasks of the split.
    assert_eq!(manifest.num_subtasks, 2);

    // Resume and eval rebuild the split from the record, not from the default split.
    let out = run(&["resume", run_dir.to_str().unwrap(), "--no-progress"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = run(&["eval", ckpt(5).to_str().unwrap(), "--variants", "2"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let table = String::from_utf8_lossy(&out.stdout);
    for task in ["| reach | train", "| press | train", "| press-reach | test"] {
        assert!(table.contains(task), "{task} missing from\n{table}");
    }
    assert!(!table.contains("grasp-place"), "{table}");

    // Bad split files and misuse are clear errors.
    let out = run(&["--split-file", "/nonexistent/split.toml", "--out", dir.path().join("a").to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("/nonexistent/split.toml"), "{}", stderr(&out));
    let seen = dir.path().join("seen.toml");
    std::fs::write(&seen, "train = [\"reach\"]\ntest = [\"reach\"]\n").unwrap();
    let out = run(&["--split-file", seen.to_str().unwrap(), "--out", dir.path().join("b").to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("`reach` is also a train task"), "{}", stderr(&out));
    let mw = ["--benchmark", "metaworld:ML10", "--split-file", seen.to_str().unwrap()];
    let out = run(&[&mw[..], &["--out", dir.path().join("c").to_str().unwrap()]].concat());
    assert!(
        !out.status.success() && stderr(&out).contains("--split-file is for the native benchmark"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn an_oracle_run_records_its_observation_and_is_evaluated_with_it() {
    let dir = tempfile::tempdir().unwrap();
    let text = "train = [\"reach\", \"press-reach\"]\ntest = [\"reach-press\"]\n";
    let run_dir = train_two_iterations_on_split(dir.path(), text, &["--preset", "varibad", "--oracle"]);
    let ckpt = run_dir.join("checkpoints").join("iter-000002");
    let manifest = checkpoint::load(&ckpt, tch::Device::Cpu).unwrap().manifest;
    assert_eq!(manifest.info.benchmark.versions["native_oracle"], "goal+subtasks");
    assert_eq!(manifest.info.benchmark.versions["native_world"], "v2");
    // v2's 15 world floats (10 arena, held, 4 lamps), the goal, and two positions of six subtasks.
    assert_eq!(manifest.dims.obs_dim, 15 + 2 + 2 * 6);
    let out = run(&["eval", ckpt.to_str().unwrap(), "--variants", "2"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("| reach-press | test"));

    // The current-subtask oracle, on world v1: recorded, and rebuilt by eval.
    let current = tempfile::tempdir().unwrap();
    let args = ["--preset", "varibad", "--oracle", "current", "--native-world", "v1"];
    let run_dir = train_two_iterations_on_split(current.path(), text, &args);
    let ckpt = run_dir.join("checkpoints").join("iter-000002");
    let manifest = checkpoint::load(&ckpt, tch::Device::Cpu).unwrap().manifest;
    assert_eq!(manifest.info.benchmark.versions["native_oracle"], "goal+current-subtask");
    assert_eq!(manifest.info.benchmark.versions["native_world"], "v1");
    // v1's 10 arena floats, the goal, and a one-hot of the six subtasks.
    assert_eq!(manifest.dims.obs_dim, 10 + 2 + 6);
    let out = run(&["eval", ckpt.to_str().unwrap(), "--variants", "2"]);
    assert!(out.status.success(), "{}", stderr(&out));

    let misuse: [(&[&str], &str); 3] = [
        (&["--oracle", "goal"], "unknown --oracle `goal` (full or current)"),
        (&["--native-world", "v9"], "unknown native world `v9` (known: v1, v2)"),
        (&["--benchmark", "metaworld:ML10", "--native-world", "v1"], "--native-world is for the native benchmark"),
    ];
    for (k, (args, expected)) in misuse.into_iter().enumerate() {
        let out_dir = dir.path().join(format!("misuse-{k}"));
        let out = run(&[args, &["--out", out_dir.to_str().unwrap()]].concat());
        assert!(!out.status.success() && stderr(&out).contains(expected), "{args:?}: {}", stderr(&out));
    }

    let elsewhere = dir.path().join("c");
    let out = run(&["--benchmark", "metaworld:ML10", "--oracle", "--out", elsewhere.to_str().unwrap()]);
    assert!(!out.status.success() && stderr(&out).contains("--oracle is for the native benchmark"), "{}", stderr(&out));
}
