//! Compiles `hexgait/v1/*.proto` with protox (pure Rust, no system `protoc`) and generates the
//! tonic services; writes the descriptor set for server reflection.
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from("hexgait/v1");
    let mut protos: Vec<PathBuf> = std::fs::read_dir(&dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "proto"))
        .collect();
    protos.sort();
    let fds = protox::compile(&protos, ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    // `compile_fds` does not write `file_descriptor_set_path`: write the reflection set here.
    std::fs::write(
        out.join("hexgait_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure()
        // The transition arrays decode without a copy.
        .bytes(".hexgait.v1.TransitionBatch")
        .build_server(true)
        .build_client(true)
        .compile_fds(fds)?;
    println!("cargo:rerun-if-changed=hexgait");
    Ok(())
}
