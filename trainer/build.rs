//! Build script of sdvt-trainer: libtorch's rpath (shared with the other crates), and for the
//! Meta-World workers the Python they embed: libpython's directory as an rpath and the venv's
//! site-packages and its base prefix, recorded as SDVT_PYTHON_SITE_PACKAGES and
//! SDVT_PYTHON_HOME, so the binaries find the right standard library and metaworld without
//! activation, PYTHONHOME or PYTHONPATH. The commit the trainer is built from is recorded as
//! SDVT_GIT_COMMIT for checkpoint manifests.
include!("../tools/build_support.rs");

use std::process::Command;

fn python() -> String {
    if let Ok(p) = std::env::var("PYO3_PYTHON") {
        return p;
    }
    if let Ok(venv) = std::env::var("VIRTUAL_ENV") {
        return format!("{venv}/bin/python");
    }
    "python3".into()
}

/// Record the checkout's HEAD commit, rebuilding when HEAD or the branch it names moves.
fn emit_git_commit() {
    let dir = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| ".".into());
    let args = ["-C", &dir, "rev-parse", "--path-format=absolute", "--git-dir", "--git-common-dir", "HEAD"];
    let out = Command::new("git").args(args).output();
    let Some(out) = out.ok().filter(|o| o.status.success()) else {
        return;
    };
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let mut lines = text.lines();
    let (Some(git_dir), Some(common), Some(commit)) = (lines.next(), lines.next(), lines.next()) else {
        return;
    };
    // A worktree's HEAD is in its own git dir, the refs it names in the repository's.
    let (git_dir, common) = (std::path::Path::new(git_dir), std::path::Path::new(common));
    let head = git_dir.join("HEAD");
    let mut watched = vec![head.clone(), common.join("packed-refs")];
    if let Some(branch) = std::fs::read_to_string(&head).ok().and_then(|h| h.strip_prefix("ref: ").map(str::to_owned)) {
        // The branch's loose ref, or while it has none (it is a line of packed-refs) the nearest
        // folder above it, where a commit writes it (cargo watches every file in a folder).
        let loose = common.join(branch.trim());
        watched.extend(loose.ancestors().find(|p| p.exists()).map(std::path::Path::to_path_buf));
    }
    // Cargo reruns a build script at every build while a path it watches does not exist
    // (`packed-refs` in a checkout whose refs were never packed), so only existing ones are named.
    for path in watched.iter().filter(|p| p.exists()) {
        println!("cargo:rerun-if-changed={}", path.display());
    }
    // Checkouts that share a target directory share this script's output, and cargo checks
    // only the files the last run named (another checkout's HEAD): a build started from
    // another directory runs it again.
    println!("cargo:rerun-if-env-changed=PWD");
    println!("cargo:rustc-env=SDVT_GIT_COMMIT={commit}");
}

fn main() {
    emit_libtorch_rpath();
    emit_git_commit();
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    println!("cargo:rerun-if-env-changed=VIRTUAL_ENV");
    println!("cargo:rerun-if-changed=python/sdvt_metaworld_worker.py");
    let script = "import site, sys, sysconfig; print(sysconfig.get_config_var('LIBDIR')); \
                  print(site.getsitepackages()[0]); print(sys.base_prefix)";
    println!("cargo:rustc-env=SDVT_PYTHON={}", python());
    let out = Command::new(python()).args(["-c", script]).output();
    match out {
        Ok(out) if out.status.success() => {
            let text = String::from_utf8_lossy(&out.stdout).to_string();
            let mut lines = text.lines();
            if let Some(libdir) = lines.next().filter(|l| !l.is_empty() && *l != "None") {
                println!("cargo:rustc-link-arg=-Wl,-rpath,{libdir}");
            }
            if let Some(site) = lines.next() {
                println!("cargo:rustc-env=SDVT_PYTHON_SITE_PACKAGES={site}");
            }
            if let Some(home) = lines.next() {
                println!("cargo:rustc-env=SDVT_PYTHON_HOME={home}");
            }
        }
        _ => println!("cargo:warning=could not ask {} for its paths; Meta-World workers need SDVT_PYTHON_SITE_PACKAGES at run time", python()),
    }
}
