// The run links the LIBERO bridge, which embeds CPython: its unit-test binary needs the rpath to the
// interpreter's own LIBDIR as the `robofft` binary does, or the loader picks the system libpython.
// It also bakes in the git commit the binary was built from, for each run's provenance record.
fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
            .filter(|s| !s.is_empty())
    };
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=ROBOFFT_GIT_COMMIT={commit}");
    // A new commit or checkout changes HEAD or a ref; packed refs move on gc.
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        for p in ["HEAD", "refs/heads", "packed-refs"] {
            println!("cargo:rerun-if-changed={dir}/{p}");
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
