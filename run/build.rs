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
    // Whether the binary's sources differ from that commit (a build of uncommitted changes records a commit it is
    // not): tracked changes under what the binary is built from. `git status` prints nothing for a clean tree.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace root").to_path_buf();
    // What the binary is compiled from: each crate's src/ and Cargo.toml, the bridge's Python, the lock file.
    let crates = ["model", "env", "policy", "rl", "libero_bridge", "run", "bench", "robofft"];
    let mut sources: Vec<String> = vec!["Cargo.toml".into(), "Cargo.lock".into()];
    for c in crates {
        for sub in ["src", "python", "Cargo.toml"] {
            if root.join(c).join(sub).exists() {
                sources.push(format!("{c}/{sub}"));
            }
        }
    }
    // --no-optional-locks: `git status` would otherwise refresh (rewrite) the index, and a build must not touch the
    // repository it describes.
    let mut status = vec!["--no-optional-locks", "-C", root.to_str().unwrap_or("."), "status", "--porcelain", "--untracked-files=no", "--"];
    status.extend(sources.iter().map(String::as_str));
    let dirty = match git(&status) {
        Some(_) => "true",
        None if commit == "unknown" => "unknown",
        None => "false",
    };
    println!("cargo:rustc-env=ROBOFFT_GIT_DIRTY={dirty}");
    // A new commit or checkout changes HEAD or a ref; packed refs move on gc; an edit of a source (cargo scans a
    // directory's files) may make the tree dirty or clean again. (Staging changes neither: status counts staged
    // changes too.)
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        // Only paths that exist: cargo counts a missing one as changed, and would rerun this script (and rebuild
        // every crate above it) on every build of a repository without packed refs.
        for p in ["HEAD", "refs/heads", "packed-refs"] {
            if std::path::Path::new(&dir).join(p).exists() {
                println!("cargo:rerun-if-changed={dir}/{p}");
            }
        }
    }
    for s in &sources {
        println!("cargo:rerun-if-changed={}", root.join(s).display());
    }
    println!("cargo:rerun-if-changed=build.rs");
}
