//! Finding the LIBERO venv that worker processes load. Order: an explicit path (config / `--libero-venv`),
//! `$ROBOFFT_LIBERO_VENV`, then `.venv-libero` above the executable (a checkout's `target/release/robofft`
//! finds the checkout's venv). Never the working directory: a venv's `.pth` files run code at start-up, so a
//! `.venv-libero` planted wherever the user happens to run `eval` would execute in every worker.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

pub const VENV_ENV: &str = "ROBOFFT_LIBERO_VENV";
pub const SETUP_HINT: &str = "run `bash scripts/setup_libero.sh` from the robofft checkout (it installs the rendering libraries and the venv)";

#[derive(Debug, Clone)]
pub struct LiberoVenv {
    pub root: PathBuf,
    pub site_packages: PathBuf,
    /// `major.minor` of the venv's interpreter, from `pyvenv.cfg`.
    pub python: String,
}

impl LiberoVenv {
    pub fn locate(explicit: Option<&Path>) -> Result<Self> {
        if let Some(p) = explicit {
            return Self::open(p);
        }
        if let Ok(p) = std::env::var(VENV_ENV) {
            return Self::open(Path::new(&p)).with_context(|| format!("from ${VENV_ENV}"));
        }
        let exe = std::env::current_exe().context("locating the robofft binary (the LIBERO venv is looked for above it)")?;
        Self::locate_above(&exe)
    }

    /// The first `.venv-libero` in a directory above `exe`.
    pub fn locate_above(exe: &Path) -> Result<Self> {
        for c in exe.ancestors().skip(1).map(|d| d.join(".venv-libero")) {
            if c.join("pyvenv.cfg").is_file() {
                return Self::open(&c);
            }
        }
        bail!(
            "no LIBERO venv found (looked for .venv-libero above the robofft binary {}, never in the working directory; ${VENV_ENV} is not set, and no venv was configured): {SETUP_HINT}",
            exe.display()
        )
    }

    pub fn open(root: &Path) -> Result<Self> {
        let cfg = root.join("pyvenv.cfg");
        let text = std::fs::read_to_string(&cfg).with_context(|| format!("{} is not a Python venv (no readable pyvenv.cfg): {SETUP_HINT}", root.display()))?;
        let version = text
            .lines()
            .filter_map(|l| l.split_once('='))
            .find(|(k, _)| matches!(k.trim(), "version" | "version_info"))
            .map(|(_, v)| v.trim().to_string())
            .with_context(|| format!("{} names no Python version", cfg.display()))?;
        let python: String = version.split('.').take(2).collect::<Vec<_>>().join(".");
        let site_packages = root.join("lib").join(format!("python{python}")).join("site-packages");
        if !site_packages.join("libero").join("libero").is_dir() {
            bail!("LIBERO is not installed in {} (no libero/libero in {}): {SETUP_HINT}", root.display(), site_packages.display());
        }
        Ok(Self { root: root.to_path_buf(), site_packages, python })
    }
}
