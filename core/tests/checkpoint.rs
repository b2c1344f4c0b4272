//! Checkpoints round-trip bit-identically and refuse corrupt, truncated or mismatched files.
mod common;
use common::{ml10, model};
use sdvt_core::checkpoint::{
    self, BenchmarkRecord, CheckpointError, CheckpointInfo, MANIFEST_FILE, MANIFEST_HASH_FILE, WEIGHTS_FILE,
};
use sdvt_core::noise::NoiseStream;
use sdvt_core::policy::PolicyInput;
use sdvt_core::{ConfigSource, ParamGroup};
use std::fs;
use std::path::Path;
use tch::{Device, Kind};

fn info() -> CheckpointInfo {
    CheckpointInfo {
        source: ConfigSource {
            preset: "sdvt-lw".into(),
            profile: "paper".into(),
            benchmark: ml10().name,
            overrides: vec![],
        },
        benchmark: BenchmarkRecord {
            name: "metaworld:ML10".into(),
            seed: 20,
            train_tasks: vec!["reach".into(), "push".into()],
            test_tasks: vec!["door-close".into()],
            versions: [("metaworld".to_string(), "3.1.1".to_string())].into(),
        },
        frames: 12_345,
        wall_time_s: 1.5,
        git_commit: Some("abc".into()),
    }
}

fn trained_looking_model() -> sdvt_core::SdvtModel {
    let mut m = model("sdvt-lw", "paper", &[]);
    // Non-trivial normaliser statistics (they live in the manifest).
    // Our own seeded stream: libtorch's global generator is shared by tests running in parallel.
    let mut stream = NoiseStream::new(1);
    let state = stream.normal_tensor(&[50, 40]);
    let latent = stream.normal_tensor(&[50, 10]) * 3.0;
    let omega = stream.normal_tensor(&[50, 5]).softmax(-1, Kind::Float);
    m.policy.update_normalisers(&PolicyInput { state: &state, latent: &latent, omega: &omega });
    m
}

#[test]
fn round_trip_is_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let m = trained_looking_model();
    let first = dir.path().join("ckpt-a");
    let sha = checkpoint::save(&m, &info(), &first).unwrap();
    let loaded = checkpoint::load(&first, Device::Cpu).unwrap();
    assert_eq!(loaded.sha256, sha);
    assert_eq!(loaded.manifest.info, info());
    assert_eq!(loaded.model.policy.normalisers(), m.policy.normalisers());
    assert_eq!(loaded.manifest.composition_mean.as_ref(), m.policy.normalisers().prob.as_ref().map(|p| &p.mean));
    for group in ParamGroup::ALL {
        for ((na, a), (nb, b)) in m.variables(group).iter().zip(loaded.model.variables(group).iter()) {
            assert_eq!(na, nb);
            assert!(a.equal(b), "{na} differs after loading");
        }
    }
    // Saving the loaded model again gives the same bytes, manifest included.
    let second = dir.path().join("ckpt-b");
    let sha2 = checkpoint::save(&loaded.model, &info(), &second).unwrap();
    assert_eq!(sha, sha2);
    for file in [WEIGHTS_FILE, MANIFEST_FILE, MANIFEST_HASH_FILE] {
        assert_eq!(fs::read(first.join(file)).unwrap(), fs::read(second.join(file)).unwrap(), "{file}");
    }
    // No temporary directory is left behind and checkpoints are never overwritten.
    let names: Vec<_> = fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 2, "{names:?}");
    assert!(matches!(checkpoint::save(&m, &info(), &first), Err(CheckpointError::Exists { .. })));
}

fn copy_dir(from: &Path, to: &Path) {
    fs::create_dir_all(to).unwrap();
    for entry in fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

#[test]
fn any_flipped_byte_or_truncation_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good");
    checkpoint::save(&model("sdvt-lw", "cpu", &[]), &info(), &good).unwrap();
    for file in [WEIGHTS_FILE, MANIFEST_FILE, MANIFEST_HASH_FILE] {
        let len = fs::metadata(good.join(file)).unwrap().len() as usize;
        for (i, position) in [0, len / 2, len - 2].into_iter().enumerate() {
            let bad = dir.path().join(format!("flip-{file}-{i}"));
            copy_dir(&good, &bad);
            let mut bytes = fs::read(bad.join(file)).unwrap();
            bytes[position] ^= 0x20;
            fs::write(bad.join(file), &bytes).unwrap();
            let err = checkpoint::load(&bad, Device::Cpu).expect_err("corrupt checkpoint loads").to_string();
            // A flipped byte in manifest.json or in its hash file fails the manifest hash check.
            let named = if file == WEIGHTS_FILE {
                err.contains(WEIGHTS_FILE)
            } else {
                err.contains(MANIFEST_FILE) || err.contains(MANIFEST_HASH_FILE)
            };
            assert!(named, "flip in {file} at {position}: {err}");
        }
        let truncated = dir.path().join(format!("trunc-{file}"));
        copy_dir(&good, &truncated);
        let bytes = fs::read(truncated.join(file)).unwrap();
        fs::write(truncated.join(file), &bytes[..bytes.len() / 3]).unwrap();
        let err = checkpoint::load(&truncated, Device::Cpu).expect_err("truncated checkpoint loads").to_string();
        assert!(err.contains(file), "truncated {file}: {err}");
    }
    let missing = dir.path().join("missing");
    copy_dir(&good, &missing);
    fs::remove_file(missing.join(WEIGHTS_FILE)).unwrap();
    let err = checkpoint::load(&missing, Device::Cpu).unwrap_err();
    assert!(matches!(err, CheckpointError::Missing { .. }) && err.to_string().contains(WEIGHTS_FILE), "{err}");
}

#[test]
fn weights_that_do_not_match_the_manifest_are_refused() {
    // A consistent checkpoint (all hashes right) whose weights belong to another model shape.
    let dir = tempfile::tempdir().unwrap();
    let lw = dir.path().join("lw");
    let full = dir.path().join("full");
    checkpoint::save(&model("sdvt-lw", "cpu", &[]), &info(), &lw).unwrap();
    checkpoint::save(&model("sdvt", "cpu", &[]), &info(), &full).unwrap();
    let mixed = dir.path().join("mixed");
    copy_dir(&lw, &mixed);
    fs::copy(full.join(WEIGHTS_FILE), mixed.join(WEIGHTS_FILE)).unwrap();
    // Re-seal the manifest so that only the shapes disagree.
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&fs::read(mixed.join(MANIFEST_FILE)).unwrap()).unwrap();
    let bytes = fs::read(mixed.join(WEIGHTS_FILE)).unwrap();
    use sha2::Digest;
    manifest["files"][WEIGHTS_FILE] =
        serde_json::json!({"sha256": hex::encode(sha2::Sha256::digest(&bytes)), "bytes": bytes.len()});
    let text = serde_json::to_vec_pretty(&manifest).unwrap();
    fs::write(mixed.join(MANIFEST_FILE), &text).unwrap();
    fs::write(mixed.join(MANIFEST_HASH_FILE), format!("{}  manifest.json\n", hex::encode(sha2::Sha256::digest(&text))))
        .unwrap();
    let err = checkpoint::load(&mixed, Device::Cpu).unwrap_err().to_string();
    assert!(err.contains(WEIGHTS_FILE) && err.contains("shape"), "{err}");
}
