//! Compiles `proto/` into Rust, with the descriptor set that gRPC reflection serves.

fn main() -> std::io::Result<()> {
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("detarnet_descriptor.bin"))
        .compile_protos(&["proto/detarnet.proto"], &["proto"])
}
