//! Build script of the crates that link libtorch and need nothing else at build time.
include!("build_support.rs");

fn main() {
    emit_libtorch_rpath();
}
