//! Generates the gRPC code and the reflection descriptor set from
//! `proto/pmg/v1/pmg.proto`, with the vendored `protoc` so builds need no
//! system protobuf compiler. Also checks that three.js is installed for the web
//! studio, which `src/api/studio.rs` embeds with `include_bytes!`: this script
//! runs no npm itself; `npm ci --prefix server/web` (scripts/web-deps.sh, which
//! scripts/test.sh and scripts/serve.sh run, and the Dockerfile's web stage)
//! installs the version pinned in `server/web/package-lock.json`.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let proto_root = manifest_dir.join("../proto");
    let proto = proto_root.join("pmg/v1/pmg.proto");
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);

    let three = manifest_dir.join("web/node_modules/three/package.json");
    // Naming any file here turns off Cargo's rerun-on-any-change: name every input.
    println!("cargo:rerun-if-changed={}", three.display());
    println!("cargo:rerun-if-changed={}", proto.display());
    println!("cargo:rerun-if-changed=build.rs");
    if !three.is_file() {
        eprintln!(
            "error: three.js for the web studio is missing ({} not found).\n\
             Install it from npm first: npm ci --prefix server/web",
            three.display()
        );
        std::process::exit(1);
    }

    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);

    tonic_prost_build::configure()
        .build_server(true)
        // The client is for the tests and for users of this crate as a library.
        .build_client(true)
        // prost's codec, with undecodable requests as INVALID_ARGUMENT (src/api/codec.rs)
        .codec_path("crate::api::codec::Codec")
        .file_descriptor_set_path(out_dir.join("pmg_v1_descriptor.bin"))
        .compile_with_config(config, &[proto], &[proto_root])?;
    Ok(())
}
