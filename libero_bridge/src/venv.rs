//! Finding the venv a simulator's workers load. Order: an explicit path (config / `--libero-venv`), the
//! simulator's environment variable, then its venv directory above the executable (a checkout's
//! `target/release/robofft` finds the checkout's venv). Never the working directory: a venv's `.pth` files
//! run code at start-up, so a venv planted wherever the user happens to run `eval` would execute in every worker.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Where a simulator's venv is looked for and what it must hold.
#[derive(Debug, Clone, Copy)]
pub struct VenvRule {
    /// Environment variable naming the venv (`ROBOFFT_LIBERO_VENV`).
    pub env_var: &'static str,
    /// The venv's directory name, looked for above the executable (`.venv-libero`).
    pub dir_name: &'static str,
    /// A directory inside site-packages that proves the simulator is installed (`libero/libero`).
    pub installed: &'static str,
    /// The simulator's name, for messages.
    pub name: &'static str,
    /// How to make the venv.
    pub setup_hint: &'static str,
}

#[derive(Debug, Clone)]
pub struct PyVenv {
    pub root: PathBuf,
    pub site_packages: PathBuf,
    /// `major.minor` of the venv's interpreter, from `pyvenv.cfg`.
    pub python: String,
}

impl PyVenv {
    pub fn locate(rule: &VenvRule, explicit: Option<&Path>) -> Result<Self> {
        if let Some(p) = explicit {
            return Self::open(rule, p);
        }
        if let Ok(p) = std::env::var(rule.env_var) {
            return Self::open(rule, Path::new(&p)).with_context(|| format!("from ${}", rule.env_var));
        }
        let exe = std::env::current_exe().with_context(|| format!("locating the robofft binary (the {} venv is looked for above it)", rule.name))?;
        Self::locate_above(rule, &exe)
    }

    /// The first venv directory of the rule in a directory above `exe`.
    pub fn locate_above(rule: &VenvRule, exe: &Path) -> Result<Self> {
        for c in exe.ancestors().skip(1).map(|d| d.join(rule.dir_name)) {
            if c.join("pyvenv.cfg").is_file() {
                return Self::open(rule, &c);
            }
        }
        bail!(
            "no {} venv found (looked for {} above the robofft binary {}, never in the working directory; ${} is not set, and no venv was configured): {}",
            rule.name,
            rule.dir_name,
            exe.display(),
            rule.env_var,
            rule.setup_hint
        )
    }

    pub fn open(rule: &VenvRule, root: &Path) -> Result<Self> {
        let cfg = root.join("pyvenv.cfg");
        let hint = rule.setup_hint;
        let text = robofft_model::fsio::read_text(&cfg, 1 << 20)
            .with_context(|| format!("{} is not a Python venv (no readable pyvenv.cfg): {hint}", root.display()))?;
        let version = text
            .lines()
            .filter_map(|l| l.split_once('='))
            .find(|(k, _)| matches!(k.trim(), "version" | "version_info"))
            .map(|(_, v)| v.trim().to_string())
            .with_context(|| format!("{} names no Python version", cfg.display()))?;
        let python: String = version.split('.').take(2).collect::<Vec<_>>().join(".");
        let site_packages = root.join("lib").join(format!("python{python}")).join("site-packages");
        if !site_packages.join(rule.installed).is_dir() {
            bail!("{} is not installed in {} (no {} in {}): {hint}", rule.name, root.display(), rule.installed, site_packages.display());
        }
        Ok(Self { root: root.to_path_buf(), site_packages, python })
    }
}
