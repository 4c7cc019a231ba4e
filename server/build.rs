//! Compiles the gRPC API with protox (pure Rust: no system protoc) and records the code revision.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // Read at run time, not compile time: a build script compiled in another checkout that shares
    // the target directory must not look for the proto there.
    let proto_dir = format!("{}/../proto", std::env::var("CARGO_MANIFEST_DIR")?);
    let proto = format!("{proto_dir}/skilldiffuser/v1/policy.proto");
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([&proto], [&proto_dir])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("skilldiffuser_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure().compile_fds(fds)?;

    let rev = std::process::Command::new("git")
        .args(["describe", "--always", "--dirty", "--tags"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=SKILLDIFFUSER_GIT_REV={rev}");
    println!("cargo:rerun-if-changed=../.git/HEAD");
    Ok(())
}
