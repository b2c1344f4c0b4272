//! Build script: record libtorch's rpath and generate the gRPC code (and a descriptor set for
//! server reflection) from the one wire-format definition in `proto/`.
include!("../tools/build_support.rs");

fn main() {
    emit_libtorch_rpath();
    let protoc = protoc_bin_vendored::protoc_bin_path().expect("the vendored protoc is available for this platform");
    std::env::set_var("PROTOC", protoc);
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    println!("cargo:rerun-if-changed=../proto/sdvt/v1/policy.proto");
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("sdvt_v1_descriptor.bin"))
        .compile_protos(&["../proto/sdvt/v1/policy.proto"], &["../proto"])
        .expect("proto/sdvt/v1/policy.proto compiles");
}
