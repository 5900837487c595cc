//! Compiles `proto/` into Rust, with the descriptor set that gRPC reflection serves, and
//! passes on the pinned onnxruntime version (`ONNXRUNTIME_VERSION`, the one place it is set).

fn main() -> std::io::Result<()> {
    let version = std::fs::read_to_string("ONNXRUNTIME_VERSION")?;
    println!("cargo:rerun-if-changed=ONNXRUNTIME_VERSION");
    // Naming any file turns off cargo's rerun on every change, so the schema is named too.
    println!("cargo:rerun-if-changed=proto/detarnet.proto");
    println!("cargo:rustc-env=ONNXRUNTIME_VERSION={}", version.trim());
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("detarnet_descriptor.bin"))
        .compile_protos(&["proto/detarnet.proto"], &["proto"])
}
