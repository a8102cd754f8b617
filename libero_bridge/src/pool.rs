//! Worker processes: each is `robofft libero-worker`, one embedded interpreter holding one or more envs.
//! The parent writes requests to a worker's stdin and a reader thread turns its stdout into a channel, so a
//! reply is awaited with a timeout: a crashed worker (EOF) is seen at once, a hung one (render deadlock,
//! stopped process) when its timeout expires. Either way it is killed and a fresh one takes its place.

use crate::protocol::{read_frame, write_frame, Reply, Request};
use crate::venv::{LiberoVenv, SETUP_HINT};
use crate::worker::SITE_ENV;
use anyhow::{anyhow, bail, Context, Result};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How a worker is started: which executable (the robofft binary), which venv, which GL backend.
#[derive(Debug, Clone)]
pub struct WorkerSpec {
    pub exe: PathBuf,
    pub venv: LiberoVenv,
    /// `egl` (default) or `osmesa`; both render the same pixels on Mesa's llvmpipe.
    pub mujoco_gl: String,
    /// Forward the workers' stderr (robosuite's warnings, Python tracebacks) to ours.
    pub verbose: bool,
}

pub struct Worker {
    child: Child,
    stdin: BufWriter<ChildStdin>,
    replies: Receiver<Result<(Reply, Vec<u8>)>>,
    stderr_tail: Arc<Mutex<VecDeque<String>>>,
    pub pid: u32,
    /// The interpreter's and simulator's versions, from the handshake.
    pub versions: serde_json::Value,
}

/// Why a reply did not come.
#[derive(Debug)]
pub enum WorkerFailure {
    /// The process is gone or stopped answering: restart it.
    Dead(String),
    /// Python raised: the worker is alive, the request failed.
    Python(String),
}

impl std::fmt::Display for WorkerFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WorkerFailure::Dead(m) => write!(f, "worker died: {m}"),
            WorkerFailure::Python(m) => write!(f, "Python error in the worker: {m}"),
        }
    }
}

impl Worker {
    pub fn spawn(spec: &WorkerSpec, startup_timeout: Duration) -> Result<Self> {
        let mut child = Command::new(&spec.exe)
            .arg("libero-worker")
            .env(SITE_ENV, &spec.venv.site_packages)
            .env("MUJOCO_GL", &spec.mujoco_gl)
            .env("PYOPENGL_PLATFORM", &spec.mujoco_gl)
            // One llvmpipe thread per env: more threads only fight over the two cores (libero.md §4).
            .env("LP_NUM_THREADS", std::env::var("LP_NUM_THREADS").unwrap_or_else(|_| "1".into()))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting the LIBERO worker {} libero-worker", spec.exe.display()))?;
        let pid = child.id();
        let stdin = BufWriter::new(child.stdin.take().expect("piped"));
        let mut stdout = BufReader::new(child.stdout.take().expect("piped"));
        let stderr = child.stderr.take().expect("piped");
        let (tx, replies) = channel();
        std::thread::spawn(move || loop {
            match read_frame::<_, Reply>(&mut stdout) {
                Ok(Some(r)) => {
                    if tx.send(Ok(r)).is_err() {
                        return;
                    }
                }
                Ok(None) => {
                    let _ = tx.send(Err(anyhow!("the worker closed its output (process exited)")));
                    return;
                }
                Err(e) => {
                    let _ = tx.send(Err(e));
                    return;
                }
            }
        });
        let stderr_tail = Arc::new(Mutex::new(VecDeque::new()));
        let tail = stderr_tail.clone();
        let verbose = spec.verbose;
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(|l| l.ok()) {
                if verbose {
                    tracing::info!(target: "libero_worker", "[pid {pid}] {line}");
                }
                let mut t = tail.lock().expect("stderr tail");
                if t.len() == 40 {
                    t.pop_front();
                }
                t.push_back(line);
            }
        });
        let mut w = Worker { child, stdin, replies, stderr_tail, pid, versions: serde_json::Value::Null };
        w.send(&Request::Hello).context("sending the handshake")?;
        match w.recv(startup_timeout) {
            Ok((r, _)) => w.versions = r.value.unwrap_or_default(),
            Err(WorkerFailure::Python(m)) => bail!("the LIBERO worker could not start Python/LIBERO: {m}\n{SETUP_HINT}"),
            Err(WorkerFailure::Dead(m)) => bail!("the LIBERO worker died during start-up: {m}\n{SETUP_HINT}"),
        }
        let got = w.versions.get("python").and_then(|v| v.as_str()).unwrap_or("").to_string();
        if !got.starts_with(&format!("{}.", spec.venv.python)) {
            bail!(
                "robofft embeds Python {got}, but the venv {} is Python {}: their compiled modules do not mix. Rebuild robofft with PYO3_PYTHON={}/bin/python, or recreate the venv from the interpreter robofft was built against",
                spec.venv.root.display(),
                spec.venv.python,
                spec.venv.root.display()
            );
        }
        Ok(w)
    }

    pub fn send(&mut self, req: &Request) -> Result<()> {
        write_frame(&mut self.stdin, req, &[]).context("writing to the worker")
    }

    pub fn recv(&mut self, timeout: Duration) -> std::result::Result<(Reply, Vec<u8>), WorkerFailure> {
        match self.replies.recv_timeout(timeout) {
            Ok(Ok((reply, blob))) => {
                if reply.ok {
                    Ok((reply, blob))
                } else {
                    Err(WorkerFailure::Python(reply.error.unwrap_or_else(|| "unknown error".into())))
                }
            }
            Ok(Err(e)) => Err(WorkerFailure::Dead(format!("{e:#}{}", self.tail()))),
            Err(RecvTimeoutError::Timeout) => Err(WorkerFailure::Dead(format!("no reply within {:.0} s{}", timeout.as_secs_f64(), self.tail()))),
            Err(RecvTimeoutError::Disconnected) => Err(WorkerFailure::Dead(format!("reply channel closed{}", self.tail()))),
        }
    }

    /// One request, one reply.
    pub fn call(&mut self, req: &Request, timeout: Duration) -> std::result::Result<(Reply, Vec<u8>), WorkerFailure> {
        self.send(req).map_err(|e| WorkerFailure::Dead(format!("{e:#}")))?;
        self.recv(timeout)
    }

    fn tail(&self) -> String {
        let t = self.stderr_tail.lock().expect("stderr tail");
        let lines: Vec<&String> = t.iter().filter(|l| !l.contains("No private macro file")).collect();
        if lines.is_empty() {
            String::new()
        } else {
            let start = lines.len().saturating_sub(12);
            format!("\nlast worker stderr:\n  {}", lines[start..].iter().map(|s| s.as_str()).collect::<Vec<_>>().join("\n  "))
        }
    }

    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        if self.send(&Request::Exit).is_ok() {
            let _ = self.stdin.flush();
            for _ in 0..50 {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        self.kill();
    }
}

/// Memory available to new processes, from /proc/meminfo (`MemAvailable`), in GiB.
pub fn available_memory_gib() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / (1024.0 * 1024.0))
}
