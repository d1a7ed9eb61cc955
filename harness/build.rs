//! Records the compiler version for the archive manifest, and gives this package's binaries,
//! tests and benches an rpath to the MuJoCo library folder (MUJOCO_DYNAMIC_LINK_DIR, set by
//! .cargo/config.toml) and, with the `libtorch` feature, to libtorch's (FLOWDISTILL_LIBTORCH_LIB).
fn main() {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let version = std::process::Command::new(rustc)
        .arg("--version")
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=FLOWDISTILL_RUSTC={version}");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    // The libtorch backend: an rpath to the torch wheel's lib/ (the launcher sets this).
    println!("cargo:rerun-if-env-changed=FLOWDISTILL_LIBTORCH_LIB");
    if std::env::var_os("CARGO_FEATURE_LIBTORCH").is_some()
        && let Ok(dir) = std::env::var("FLOWDISTILL_LIBTORCH_LIB")
    {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
