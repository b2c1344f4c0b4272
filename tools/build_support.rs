// Shared by the build scripts of every crate that links libtorch (included with `include!`).

/// Record libtorch's library directory (reported by torch-sys) as an rpath, so binaries and
/// tests run without the user exporting LD_LIBRARY_PATH.
#[allow(dead_code)]
fn emit_libtorch_rpath() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
