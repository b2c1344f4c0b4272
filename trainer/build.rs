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
    let out = Command::new("git").args(["-C", &dir, "rev-parse", "--absolute-git-dir", "HEAD"]).output();
    let Some(out) = out.ok().filter(|o| o.status.success()) else {
        return;
    };
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let mut lines = text.lines();
    let (Some(git_dir), Some(commit)) = (lines.next(), lines.next()) else {
        return;
    };
    let head = format!("{git_dir}/HEAD");
    println!("cargo:rerun-if-changed={head}");
    println!("cargo:rerun-if-changed={git_dir}/packed-refs");
    if let Some(branch) = std::fs::read_to_string(&head).ok().and_then(|h| h.strip_prefix("ref: ").map(str::to_owned)) {
        println!("cargo:rerun-if-changed={git_dir}/{}", branch.trim());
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
