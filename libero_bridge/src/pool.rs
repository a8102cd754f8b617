//! Worker processes of a Python simulator: each runs the robofft binary's hidden worker subcommand, one
//! embedded interpreter serving one module (see `worker`). The parent writes requests to a worker's stdin
//! and a reader thread turns its stdout into a channel, so a reply is awaited with a timeout: a crashed
//! worker (EOF) is seen at once, a hung one (render deadlock, stopped process) when its timeout expires.
//! Either way [`Pool`] kills it and starts a fresh one in its place. A simulator is described to the pool by
//! a [`SimSpec`]; nothing here knows LIBERO.

use crate::protocol::{read_frame, write_frame, Reply, Request};
use anyhow::{anyhow, bail, Context, Result};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The hidden subcommand of the robofft binary that serves a simulator module (every simulator uses it).
pub const WORKER_SUBCOMMAND: &str = "sim-worker";

/// A Python simulator as the pool starts it: which executable serves the worker subcommand, which module
/// (and where it comes from), which venv, which environment variables.
#[derive(Debug, Clone)]
pub struct SimSpec {
    /// The simulator's name, for messages ("LIBERO").
    pub name: String,
    /// The executable that serves [`WORKER_SUBCOMMAND`] (the robofft binary).
    pub exe: PathBuf,
    /// The Python module the workers serve.
    pub module: String,
    /// The module's source, when it is compiled into robofft (else it is imported by name).
    pub source: Option<String>,
    /// Directories put first on `sys.path`.
    pub sys_path: Vec<PathBuf>,
    /// A venv's site-packages, added as a site dir.
    pub site_packages: Option<PathBuf>,
    /// `major.minor` of the venv's interpreter: checked against the embedded one (compiled modules do not mix).
    pub python: Option<String>,
    pub env: Vec<(String, String)>,
    /// Forward the workers' stderr (simulator warnings, Python tracebacks) to ours.
    pub verbose: bool,
    /// How to fix a worker that cannot start (the simulator's setup script).
    pub setup_hint: String,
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
    pub fn spawn(spec: &SimSpec, startup_timeout: Duration) -> Result<Self> {
        let mut child = Command::new(&spec.exe)
            .arg(WORKER_SUBCOMMAND)
            .envs(spec.env.iter().map(|(k, v)| (k, v)))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting the {} worker {} {WORKER_SUBCOMMAND}", spec.name, spec.exe.display()))?;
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
                    tracing::info!(target: "sim_worker", "[pid {pid}] {line}");
                }
                let mut t = tail.lock().expect("stderr tail");
                if t.len() == 40 {
                    t.pop_front();
                }
                t.push_back(line);
            }
        });
        let mut w = Worker { child, stdin, replies, stderr_tail, pid, versions: serde_json::Value::Null };
        let hello = Request::Hello {
            module: spec.module.clone(),
            source: spec.source.clone(),
            sys_path: spec.sys_path.iter().map(|p| p.display().to_string()).collect(),
            site: spec.site_packages.as_ref().map(|p| p.display().to_string()),
        };
        w.send(&hello).context("sending the handshake")?;
        let (name, hint) = (&spec.name, &spec.setup_hint);
        match w.recv(startup_timeout) {
            Ok((r, _)) => w.versions = r.value.unwrap_or_default(),
            Err(WorkerFailure::Python(m)) => bail!("the {name} worker could not start its Python side: {m}\n{hint}"),
            Err(WorkerFailure::Dead(m)) => bail!("the {name} worker died during start-up: {m}\n{hint}"),
        }
        let got = w.versions.get("python").and_then(|v| v.as_str()).unwrap_or("").to_string();
        if let (Some(want), Some(venv)) = (&spec.python, &spec.site_packages) {
            if !got.starts_with(&format!("{want}.")) {
                // site-packages is <venv>/lib/pythonX.Y/site-packages.
                let root = venv.ancestors().nth(3).unwrap_or(venv).display();
                bail!(
                    "robofft embeds Python {got}, but the venv {root} is Python {want}: their compiled modules do not mix. Rebuild robofft with PYO3_PYTHON={root}/bin/python, or recreate the venv from the interpreter robofft was built against"
                );
            }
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

/// A call's reply (value and blob), or why there is none.
pub type CallResult = std::result::Result<(Reply, Vec<u8>), WorkerFailure>;

/// The workers of one simulator. Env slot `i` lives in worker `i % len()`.
pub struct Pool {
    spec: SimSpec,
    workers: Vec<Worker>,
    startup_timeout: Duration,
    /// Workers restarted so far (crashed or hung).
    pub restarts: usize,
}

impl Pool {
    /// Starts `n` workers at once: start-up is mostly importing the simulator.
    pub fn start(spec: SimSpec, n: usize, startup_timeout: Duration) -> Result<Self> {
        let handles: Vec<_> = (0..n)
            .map(|_| {
                let spec = spec.clone();
                std::thread::spawn(move || Worker::spawn(&spec, startup_timeout))
            })
            .collect();
        let mut workers = Vec::new();
        for h in handles {
            workers.push(h.join().map_err(|_| anyhow!("worker start-up thread panicked"))??);
        }
        Ok(Self { spec, workers, startup_timeout, restarts: 0 })
    }

    pub fn len(&self) -> usize {
        self.workers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.workers.is_empty()
    }

    pub fn worker_of(&self, slot: usize) -> usize {
        slot % self.workers.len()
    }

    pub fn pids(&self) -> Vec<u32> {
        self.workers.iter().map(|w| w.pid).collect()
    }

    /// The interpreter's and simulator's versions, from the first worker's handshake.
    pub fn versions(&self) -> &serde_json::Value {
        &self.workers[0].versions
    }

    /// One request to the worker of `slot`; a dead worker is not restarted here (see [`Pool::batch`]).
    pub fn call(&mut self, slot: usize, req: &Request, timeout: Duration) -> CallResult {
        let w = self.worker_of(slot);
        self.workers[w].call(req, timeout)
    }

    /// Kills worker `w` and starts a fresh one in its place.
    pub fn restart(&mut self, w: usize, why: &str) -> Result<()> {
        tracing::warn!("{} worker {} (pid {}) failed, restarting it: {why}", self.spec.name, w, self.workers[w].pid);
        self.workers[w].kill();
        self.workers[w] = Worker::spawn(&self.spec, self.startup_timeout).with_context(|| format!("restarting a {} worker", self.spec.name))?;
        self.restarts += 1;
        Ok(())
    }

    /// Sends one request per (slot, request) and collects the replies, workers running in parallel; replies
    /// come back per worker in request order. A dead worker fails all its requests of this batch and is
    /// restarted afterwards; returns the replies and the restarted workers (whose slots lost their state).
    pub fn batch(&mut self, reqs: &[(usize, Request)], timeout: Duration) -> Result<(Vec<CallResult>, Vec<usize>)> {
        let n = self.workers.len();
        let mut dead: Vec<Option<String>> = vec![None; n];
        for (slot, req) in reqs {
            let w = slot % n;
            if dead[w].is_some() {
                continue;
            }
            if let Err(e) = self.workers[w].send(req) {
                dead[w] = Some(format!("{e:#}"));
            }
        }
        let mut out = Vec::with_capacity(reqs.len());
        for (slot, _) in reqs {
            let w = slot % n;
            if let Some(why) = &dead[w] {
                out.push(Err(WorkerFailure::Dead(why.clone())));
                continue;
            }
            match self.workers[w].recv(timeout) {
                Err(WorkerFailure::Dead(why)) => {
                    dead[w] = Some(why.clone());
                    out.push(Err(WorkerFailure::Dead(why)));
                }
                r => out.push(r),
            }
        }
        let mut restarted = Vec::new();
        for (w, why) in dead.iter().enumerate() {
            if let Some(why) = why {
                self.restart(w, why)?;
                restarted.push(w);
            }
        }
        Ok((out, restarted))
    }
}

/// Memory available to new processes, from /proc/meminfo (`MemAvailable`), in GiB.
pub fn available_memory_gib() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / (1024.0 * 1024.0))
}
