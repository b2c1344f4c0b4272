//! Build script shared by every crate that links libtorch: records libtorch's library
//! directory (reported by torch-sys) as an rpath, so binaries and tests run without the
//! user exporting LD_LIBRARY_PATH.
fn main() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
