//! Worker processes of a Python simulator: each runs the robofft binary's hidden worker subcommand, one
//! embedded interpreter serving one module (see `worker`), or — with `env.backend = "ray"` — a Ray actor on
//! any node serving the same frames over an authenticated TCP connection (`ray`). The parent writes requests to
//! a worker's stdin (or socket) and a reader thread turns its replies into a channel, so a reply is awaited
//! with a timeout: a crashed worker (EOF) is seen at once, a hung one (render deadlock, stopped process) when
//! its timeout expires. Either way [`Pool`] kills it and starts a fresh one in its place (for an actor: Ray
//! restarts it and the pool reconnects). A simulator is described to the pool by a [`SimSpec`]; nothing here
//! knows LIBERO.

use crate::protocol::{read_frame, write_frame, Reply, Request};
use crate::ray::{Endpoint, RayCluster, RayConfig};
use anyhow::{anyhow, bail, Context, Result};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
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
    /// A top-level Python package the venv must hold (`libero`, `robosuite`): a Ray node whose venv lacks it
    /// is named at the actor's start, before any request.
    pub requires: String,
}

/// How a worker is reached: the pipes of a child process on this machine, or an authenticated TCP connection
/// to a remote env-pool actor (`ray`), which serves the same frames.
enum Link {
    Process(Child),
    Remote { stream: TcpStream },
}

pub struct Worker {
    link: Link,
    stdin: BufWriter<Box<dyn Write + Send>>,
    replies: Receiver<Result<(Reply, Vec<u8>)>>,
    stderr_tail: StderrTail,
    pub pid: u32,
    /// Where it runs, for messages: `pid 123`, or `Ray actor 1 (pid 123 on 10.0.0.2)`.
    pub place: String,
    /// The interpreter's and simulator's versions, from the handshake.
    pub versions: serde_json::Value,
}

/// The last 40 lines of a child process's stderr, kept by a reader thread for the message that reports its
/// failure (a worker's, the Ray driver's). A remote actor's stays empty: its output is Ray's.
#[derive(Clone, Default)]
pub struct StderrTail(Arc<Mutex<VecDeque<String>>>);

impl StderrTail {
    /// Reads `stderr` to its end in a thread, showing each line to `log` and keeping the last 40.
    pub fn follow(stderr: impl std::io::Read + Send + 'static, log: impl Fn(&str) + Send + 'static) -> Self {
        let tail = Self::default();
        let kept = tail.0.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(|l| l.ok()) {
                log(&line);
                let mut t = kept.lock().expect("stderr tail");
                if t.len() == 40 {
                    t.pop_front();
                }
                t.push_back(line);
            }
        });
        tail
    }

    /// The last 12 lines (Mesa's "No private macro file" noise left out) as `\nlast <what> stderr:\n  …`, or
    /// nothing when there are none.
    pub fn render(&self, what: &str) -> String {
        let t = self.0.lock().expect("stderr tail");
        let lines: Vec<&str> = t.iter().map(|l| l.as_str()).filter(|l| !l.contains("No private macro file")).collect();
        if lines.is_empty() {
            return String::new();
        }
        format!("\nlast {what} stderr:\n  {}", lines[lines.len().saturating_sub(12)..].join("\n  "))
    }
}

/// A thread that turns a worker's reply stream into a channel, so a reply can be awaited with a timeout.
fn reply_channel(mut stream: impl std::io::Read + Send + 'static) -> Receiver<Result<(Reply, Vec<u8>)>> {
    let (tx, replies) = channel();
    std::thread::spawn(move || loop {
        match read_frame::<_, Reply>(&mut stream) {
            Ok(Some(r)) => {
                if tx.send(Ok(r)).is_err() {
                    return;
                }
            }
            Ok(None) => {
                let _ = tx.send(Err(anyhow!("the worker closed its output (process exited or connection closed)")));
                return;
            }
            Err(e) => {
                let _ = tx.send(Err(e));
                return;
            }
        }
    });
    replies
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
        use std::os::unix::process::CommandExt;
        let mut child = Command::new(&spec.exe)
            .arg(WORKER_SUBCOMMAND)
            .envs(spec.env.iter().map(|(k, v)| (k, v)))
            // Its own process group, as the Ray driver's: a terminal's Ctrl-C reaches robofft only, whose learner
            // decides when to stop (at the next safe point); the worker still ends when its stdin closes.
            .process_group(0)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting the {} worker {} {WORKER_SUBCOMMAND}", spec.name, spec.exe.display()))?;
        let pid = child.id();
        let stdin: Box<dyn Write + Send> = Box::new(child.stdin.take().expect("piped"));
        let replies = reply_channel(BufReader::new(child.stdout.take().expect("piped")));
        let verbose = spec.verbose;
        let stderr_tail = StderrTail::follow(child.stderr.take().expect("piped"), move |line| {
            if verbose {
                tracing::info!(target: "sim_worker", "[pid {pid}] {line}");
            }
        });
        let mut w = Worker {
            link: Link::Process(child),
            stdin: BufWriter::new(stdin),
            replies,
            stderr_tail,
            pid,
            place: format!("pid {pid}"),
            versions: serde_json::Value::Null,
        };
        w.handshake(spec, startup_timeout)?;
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

    /// Connects to a remote env-pool actor at `ep`, proves the run's `secret` (`ray::client_auth`) before any
    /// frame, and loads the simulator's module there as a local worker would.
    pub fn connect(spec: &SimSpec, ep: &Endpoint, secret: &[u8], startup_timeout: Duration) -> Result<Self> {
        let place = ep.describe();
        let stream = crate::ray::connect_authenticated(ep, secret, startup_timeout).with_context(|| format!("connecting to the {} {place}", spec.name))?;
        let replies = reply_channel(BufReader::new(stream.try_clone().context("cloning the actor's socket")?));
        let writer: Box<dyn Write + Send> = Box::new(stream.try_clone().context("cloning the actor's socket")?);
        let mut w = Worker {
            link: Link::Remote { stream },
            stdin: BufWriter::new(writer),
            replies,
            stderr_tail: StderrTail::default(),
            pid: ep.pid,
            place,
            versions: serde_json::Value::Null,
        };
        w.handshake(spec, startup_timeout)?;
        Ok(w)
    }

    /// The first request: which module to serve; its reply carries the versions.
    fn handshake(&mut self, spec: &SimSpec, startup_timeout: Duration) -> Result<()> {
        let hello = Request::Hello {
            module: spec.module.clone(),
            source: spec.source.clone(),
            // A remote actor loads from its own node's venv (the same path on every node): only the module's
            // source travels, not this machine's site-packages.
            sys_path: spec.sys_path.iter().map(|p| p.display().to_string()).collect(),
            site: match self.link {
                Link::Process(_) => spec.site_packages.as_ref().map(|p| p.display().to_string()),
                Link::Remote { .. } => None,
            },
        };
        self.send(&hello).context("sending the handshake")?;
        let (name, hint, place) = (&spec.name, &spec.setup_hint, self.place.clone());
        match self.recv(startup_timeout) {
            Ok((r, _)) => self.versions = r.value.unwrap_or_default(),
            Err(WorkerFailure::Python(m)) => bail!("the {name} worker ({place}) could not start its Python side: {m}\n{hint}"),
            Err(WorkerFailure::Dead(m)) => bail!("the {name} worker ({place}) died during start-up: {m}\n{hint}"),
        }
        Ok(())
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
        self.stderr_tail.render("worker")
    }

    /// Ends the worker: kills a local process; closes a remote actor's connection (the actor itself is
    /// Ray's to restart or stop, through the pool's `RayCluster`).
    pub fn kill(&mut self) {
        match &mut self.link {
            Link::Process(child) => {
                let _ = child.kill();
                let _ = child.wait();
            }
            Link::Remote { stream } => {
                let _ = stream.shutdown(std::net::Shutdown::Both);
            }
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        if self.send(&Request::Exit).is_ok() {
            let _ = self.stdin.flush();
            if let Link::Process(child) = &mut self.link {
                for _ in 0..50 {
                    if let Ok(Some(_)) = child.try_wait() {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
        self.kill();
    }
}

/// A call's reply (value and blob), or why there is none.
pub type CallResult = std::result::Result<(Reply, Vec<u8>), WorkerFailure>;

/// The workers of one simulator. Env slot `i` lives in worker `i % len()`. The workers are processes on this
/// machine, or Ray actors anywhere in a cluster (`ray`), which Ray places and restarts; either way the same
/// frames, the same requests in the same order.
pub struct Pool {
    spec: SimSpec,
    workers: Vec<Worker>,
    startup_timeout: Duration,
    /// The Ray driver that owns the actors, when the workers are remote.
    cluster: Option<RayCluster>,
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
        Ok(Self { spec, workers, startup_timeout, cluster: None, restarts: 0 })
    }

    /// Starts `cfg.actors` env-pool actors on a Ray cluster (`ray::RayCluster`) and connects to each; the
    /// workers are then driven exactly as local ones.
    pub fn start_ray(spec: SimSpec, cfg: &RayConfig, venv: &Path, startup_timeout: Duration) -> Result<Self> {
        let cluster = RayCluster::start(cfg, venv, &spec, startup_timeout)?;
        let secret = cluster.secret().to_vec();
        let handles: Vec<_> = cluster
            .endpoints
            .iter()
            .cloned()
            .map(|ep| {
                let (spec, secret) = (spec.clone(), secret.clone());
                std::thread::spawn(move || Worker::connect(&spec, &ep, &secret, startup_timeout))
            })
            .collect();
        let mut workers = Vec::new();
        for h in handles {
            workers.push(h.join().map_err(|_| anyhow!("actor connection thread panicked"))??);
        }
        Ok(Self { spec, workers, startup_timeout, cluster: Some(cluster), restarts: 0 })
    }

    /// Where each worker runs (`pid …`, or the Ray actor's node and port).
    pub fn places(&self) -> Vec<String> {
        self.workers.iter().map(|w| w.place.clone()).collect()
    }

    /// The Ray actors' endpoints, when the workers are remote.
    pub fn endpoints(&self) -> Option<&[Endpoint]> {
        self.cluster.as_ref().map(|c| c.endpoints.as_slice())
    }

    /// The secret the Ray actors ask for, when the workers are remote.
    pub fn secret(&self) -> Option<&[u8]> {
        self.cluster.as_ref().map(|c| c.secret())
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
        tracing::warn!("{} worker {} ({}) failed, restarting it: {why}", self.spec.name, w, self.workers[w].place);
        self.workers[w].kill();
        self.workers[w] = match &mut self.cluster {
            None => Worker::spawn(&self.spec, self.startup_timeout).with_context(|| format!("restarting a {} worker", self.spec.name))?,
            // Ray restarts a dead actor itself; a live one that failed us (hung, or its connection broke) is
            // killed so that Ray restarts it. Then a fresh, authenticated connection.
            Some(c) => {
                let ep = c.recover(w, self.workers[w].pid, self.startup_timeout)?;
                let secret = c.secret().to_vec();
                Worker::connect(&self.spec, &ep, &secret, self.startup_timeout)
                    .with_context(|| format!("reconnecting to the restarted {} actor {w}", self.spec.name))?
            }
        };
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
    // The kernel's own file: neither a FIFO nor unbounded.
    #[allow(clippy::disallowed_methods)]
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / (1024.0 * 1024.0))
}
