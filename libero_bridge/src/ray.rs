//! Simulator workers as Ray actors, anywhere in a Ray cluster (`env.backend = "ray"`). Ray does placement,
//! restarts and lifecycle only; the hot path stays off its object store. robofft starts a small Python driver
//! (`python/ray_driver.py`) in the simulator's venv, which connects to the cluster, creates the env-pool actors
//! (each serving `python/sim_server.py`: the same frames as a local worker, over TCP) and reports where each
//! one listens. robofft then connects to every actor directly and drives it as a local worker (`pool`).
//!
//! Security: every connection proves the run's secret before any frame is read (an HMAC-SHA256 challenge:
//! [`connect_authenticated`]); the secret reaches the driver through its environment, never its arguments.
//! Actors listen on their node's cluster address (`host = "node"`), or loopback, never on every interface
//! unless an address says so (a wildcard is then advertised as the node's address). Lifecycle: the actors
//! belong to the driver's Ray job, so they end with it; the driver ends when robofft shuts it down or when its
//! stdin closes (robofft gone, however it ended).
//!
//! Stopping: the driver runs in a process group of its own, so a Ctrl-C in robofft's terminal reaches robofft
//! alone, which stops at its next safe point (`robofft_env::interrupt`) with its actors still serving; every wait
//! on the driver polls that stop request, so a stop during the actors' start-up ends robofft within a second
//! with the interrupted exit status instead of after the start-up timeout.

use crate::pool::StderrTail;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

/// How often a wait on the driver looks for a stop request.
const STOP_POLL: Duration = Duration::from_millis(100);

/// The driver, run with the venv's interpreter; it sends the server's source to the actors, so a simulator
/// node needs the venv (the same path on every node), not a robofft checkout.
pub const DRIVER_PY: &str = include_str!("../python/ray_driver.py");
pub const SIM_SERVER_PY: &str = include_str!("../python/sim_server.py");

/// What a server sends first, then a 32-byte nonce; the client answers HMAC-SHA256(secret, AUTH_CONTEXT ‖ nonce)
/// and the server says `OK`. The context string keeps this MAC from meaning anything in another protocol.
const AUTH_GREETING: &[u8] = b"ROBOFFT-SIM-1";
const AUTH_CONTEXT: &[u8] = b"robofft-sim-auth";

/// How a run reaches its Ray actors: `[env.ray]`, resolved against the run (`factory`).
#[derive(Debug, Clone, PartialEq)]
pub struct RayConfig {
    /// The cluster (`ray.init(address=…)`): `host:port` of the head's GCS, or `auto`.
    pub address: String,
    pub actors: usize,
    /// Custom resources each actor needs (e.g. `{"sim": 1}` keeps actors on simulator nodes).
    pub resources: BTreeMap<String, f64>,
    /// Restarts Ray may make of each actor.
    pub max_restarts: u32,
    /// Where an actor listens: `node` (its node's cluster address), `loopback`, or an IP address.
    pub host: String,
    /// The Ray namespace of the run's actors (one per run, so nothing else can reach them by name).
    pub namespace: String,
}

/// Where one actor listens, as the driver reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Endpoint {
    pub actor: usize,
    pub host: String,
    pub port: u16,
    pub pid: u32,
    #[serde(default)]
    pub node_ip: String,
    #[serde(default)]
    pub node_id: String,
}

impl Endpoint {
    /// The endpoint as robofft must dial it: a wildcard host (an actor listening on every interface) is its
    /// node's address, never this machine's.
    fn reachable(mut self) -> Self {
        if self.host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_unspecified()) && !self.node_ip.is_empty() {
            self.host = self.node_ip.clone();
        }
        self
    }

    pub fn describe(&self) -> String {
        let id: String = self.node_id.chars().take(12).collect();
        format!(
            "Ray actor {} at {}:{} (pid {} on node {} {id})",
            self.actor,
            self.host,
            self.port,
            self.pid,
            if self.node_ip.is_empty() { "?" } else { &self.node_ip }
        )
    }
}

/// HMAC-SHA256 (RFC 2104) of `msg` under `key`.
fn hmac_sha256(key: &[u8], msg: &[u8]) -> [u8; 32] {
    use hmac::{Hmac, Mac};
    let mut mac = <Hmac<sha2::Sha256> as Mac>::new_from_slice(key).expect("HMAC takes a key of any length");
    mac.update(msg);
    mac.finalize().into_bytes().into()
}

/// A TCP connection to `ep` that has proved `secret`; frames may follow.
pub fn connect_authenticated(ep: &Endpoint, secret: &[u8], timeout: Duration) -> Result<TcpStream> {
    let addr = (ep.host.as_str(), ep.port).to_socket_addrs().with_context(|| format!("resolving {}:{}", ep.host, ep.port))?.next().context("no address")?;
    let wait = timeout.min(Duration::from_secs(30));
    let mut s = TcpStream::connect_timeout(&addr, wait).with_context(|| format!("connecting to {addr}"))?;
    s.set_nodelay(true)?;
    s.set_read_timeout(Some(wait))?;
    let mut greeting = [0u8; AUTH_GREETING.len()];
    s.read_exact(&mut greeting).context("reading the actor's greeting")?;
    if greeting != AUTH_GREETING {
        bail!("{addr} is not a robofft simulator actor (its greeting is {:?})", String::from_utf8_lossy(&greeting));
    }
    let mut nonce = [0u8; 32];
    s.read_exact(&mut nonce).context("reading the actor's challenge")?;
    let mut msg = AUTH_CONTEXT.to_vec();
    msg.extend_from_slice(&nonce);
    s.write_all(&hmac_sha256(secret, &msg))?;
    let mut ok = [0u8; 2];
    s.read_exact(&mut ok).context("the actor refused the run's secret (it closed the connection)")?;
    if &ok != b"OK" {
        bail!("the actor at {addr} refused the run's secret");
    }
    s.set_read_timeout(None)?;
    Ok(s)
}

/// A fresh per-run secret: 32 bytes from the kernel's CSPRNG.
fn new_secret() -> Result<Vec<u8>> {
    let mut b = vec![0u8; 32];
    // The kernel's CSPRNG device, read for 32 bytes: not a file robofft's reader would take.
    #[allow(clippy::disallowed_methods)]
    std::fs::File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut b)).context("reading /dev/urandom for the run's secret")?;
    Ok(b)
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// A Ray namespace for one run's actors: this process and the time, so two runs on one cluster never meet.
pub fn run_namespace() -> String {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis()).unwrap_or(0);
    format!("robofft-{}-{t}", std::process::id())
}

/// The driver process and the actors it owns.
pub struct RayCluster {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<String>,
    stderr_tail: StderrTail,
    secret: Vec<u8>,
    pub endpoints: Vec<Endpoint>,
}

impl RayCluster {
    /// Starts the driver with `venv`'s interpreter and waits until all `cfg.actors` actors listen (or says why
    /// not: no cluster at the address, resources the cluster lacks, a node without the venv).
    pub fn start(cfg: &RayConfig, venv: &Path, spec: &crate::pool::SimSpec, timeout: Duration) -> Result<Self> {
        let python = venv.join("bin").join("python");
        let secret = new_secret()?;
        let mut child = Command::new(&python)
            .arg("-c")
            .arg(DRIVER_PY)
            .env("ROBOFFT_SIM_SECRET", hex(&secret))
            // Plain text in the driver's log lines (its stderr tail is shown in robofft's errors).
            .env("RAY_COLOR_PREFIX", "0")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            // Its own process group: a terminal's Ctrl-C (sent to the whole foreground group) must not shut the
            // actors down under a run that stops at its next safe point and still uses them until then.
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting the Ray driver with {}", python.display()))?;
        let stdout = child.stdout.take().expect("piped");
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(|l| l.ok()) {
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
        let stderr_tail = StderrTail::follow(child.stderr.take().expect("piped"), |line| tracing::debug!(target: "ray_driver", "{line}"));
        let stdin = child.stdin.take();
        let mut c = RayCluster { child, stdin, lines, stderr_tail, secret, endpoints: vec![] };
        let env: BTreeMap<&str, &str> = spec.env.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
        let setup = serde_json::json!({
            "address": cfg.address,
            "actors": cfg.actors,
            "resources": cfg.resources,
            "max_restarts": cfg.max_restarts,
            "host": cfg.host,
            "env": env,
            "venv": venv.display().to_string(),
            "namespace": cfg.namespace,
            "startup_timeout_s": timeout.as_secs_f64(),
            "requires": spec.requires,
            "setup_hint": spec.setup_hint,
            // Run through `-c`, the driver has no directory to import the server from.
            "sim_server_source": SIM_SERVER_PY,
        });
        let reply = c.request(&setup, timeout + Duration::from_secs(30), true).context("starting the Ray actors")?;
        let endpoints: Vec<Endpoint> = serde_json::from_value(reply["actors"].clone()).context("the Ray driver's list of actors")?;
        c.endpoints = endpoints.into_iter().map(Endpoint::reachable).collect();
        if c.endpoints.len() != cfg.actors {
            bail!("the Ray driver reported {} actors, {} were asked for", c.endpoints.len(), cfg.actors);
        }
        Ok(c)
    }

    pub fn secret(&self) -> &[u8] {
        &self.secret
    }

    /// One JSON line to the driver, one back: its value when `ok`, else its error. An `interruptible` wait ends
    /// early on a stop request (`robofft_env::interrupt`), with the interruption as the error: the driver is
    /// then told to stop (SIGTERM: it ends its actors) and takes no more requests.
    fn request(&mut self, msg: &serde_json::Value, timeout: Duration, interruptible: bool) -> Result<serde_json::Value> {
        let stdin = self.stdin.as_mut().context("the Ray driver is shut down")?;
        writeln!(stdin, "{msg}").and_then(|_| stdin.flush()).map_err(|e| anyhow!("the Ray driver is gone ({e}){}", self.tail()))?;
        let deadline = Instant::now() + timeout;
        let line = loop {
            if let Some(signal) = robofft_env::interrupt::requested().filter(|_| interruptible) {
                self.stop_driver();
                return Err(anyhow::Error::new(robofft_env::interrupt::Interrupted { signal }).context("stopped while waiting for the Ray driver"));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                bail!("the Ray driver did not answer within {:.0} s{}", timeout.as_secs_f64(), self.tail());
            }
            match self.lines.recv_timeout(left.min(STOP_POLL)) {
                Ok(l) => match serde_json::from_str::<serde_json::Value>(&l) {
                    // What the driver says while it works: which cluster it joined.
                    Ok(v) if v["progress"] == "joined" => eprintln!("[env] ray: {}", joined(&v)),
                    _ => break l,
                },
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => bail!("the Ray driver exited{}", self.tail()),
            }
        };
        let v: serde_json::Value = serde_json::from_str(&line).with_context(|| format!("the Ray driver's reply {line:?}"))?;
        if v["ok"].as_bool() != Some(true) {
            bail!("{}", v["error"].as_str().unwrap_or("the Ray driver failed without saying why"));
        }
        Ok(v)
    }

    /// Asks the driver to end (SIGTERM: it kills its actors and leaves the cluster) without waiting for a reply;
    /// it takes no more requests. Dropping the cluster then waits for it to exit.
    fn stop_driver(&mut self) {
        self.stdin = None;
        if let Ok(None) = self.child.try_wait() {
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        }
    }

    fn tail(&self) -> String {
        strip_ansi(&self.stderr_tail.render("Ray driver"))
    }

    /// Actor `actor` answering again after a failure of its process `failed_pid`: Ray restarts a dead actor
    /// itself (a new pid); a live one (hung, or only its connection broke) is killed so that Ray restarts it.
    /// An error names the actor when Ray cannot bring it back (restarts used up, its node gone).
    pub fn recover(&mut self, actor: usize, failed_pid: u32, timeout: Duration) -> Result<Endpoint> {
        let t = timeout.as_secs_f64();
        let quick = serde_json::json!({"op": "endpoint", "actor": actor, "timeout_s": t.min(20.0)});
        let ep = match self.request(&quick, Duration::from_secs_f64(t.min(20.0) + 10.0), true) {
            Ok(v) => Some(serde_json::from_value::<Endpoint>(v["endpoint"].clone())?),
            Err(e) if robofft_env::interrupt::cause(&e).is_some() => return Err(e),
            Err(_) => None,
        };
        let ep = match ep {
            Some(ep) if ep.pid != failed_pid => ep,
            _ => {
                let v = self
                    .request(&serde_json::json!({"op": "restart", "actor": actor, "timeout_s": t}), timeout + Duration::from_secs(30), true)
                    .with_context(|| format!("Ray could not restore actor {actor} (it was pid {failed_pid}); the run stops here and can be resumed"))?;
                serde_json::from_value(v["endpoint"].clone())?
            }
        }
        .reachable();
        self.endpoints[actor] = ep.clone();
        Ok(ep)
    }

    /// Stops every actor and the driver (also what dropping does).
    pub fn shutdown(&mut self) {
        // Not interruptible: this is how a stopping run ends its actors.
        if self.stdin.is_some() {
            let _ = self.request(&serde_json::json!({"op": "shutdown"}), Duration::from_secs(30), false);
            self.stdin = None;
        }
        // A driver told to stop by SIGTERM may still be ending its actors (it waits up to 10 s for Ray to record them dead).
        for _ in 0..300 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for RayCluster {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The driver's `joined` progress line in words: the cluster's GCS and how many nodes are alive in it (with
/// `auto`, the cluster that happened to be found on this machine).
fn joined(v: &serde_json::Value) -> String {
    let gcs = v["gcs"].as_str().unwrap_or("?");
    let nodes = match v["nodes"].as_u64() {
        Some(1) => "1 node alive".to_string(),
        Some(n) => format!("{n} nodes alive"),
        None => "nodes unknown".to_string(),
    };
    let asked = v["address"].as_str().unwrap_or("");
    if asked == gcs {
        format!("joined the Ray cluster at {gcs} ({nodes})")
    } else {
        format!("joined the Ray cluster at {gcs} ({nodes}) for env.ray.address = {asked:?}")
    }
}

/// `text` without ANSI escape sequences (CSI `ESC [ … final`, and two-byte `ESC x`): Ray colours its log lines,
/// and a colour code shown in an error message is noise, or worse, recolours the user's terminal.
fn strip_ansi(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        if c != '\u{1b}' {
            out.push(c);
            continue;
        }
        match chars.next() {
            // Parameters and intermediates, then one final byte in @..~.
            Some('[') => {
                for d in chars.by_ref() {
                    if ('@'..='~').contains(&d) {
                        break;
                    }
                }
            }
            // OSC (`ESC ] … BEL` or `ESC ] … ESC \`), as a terminal title would be.
            Some(']') => {
                while let Some(d) = chars.next() {
                    if d == '\u{7}' || (d == '\u{1b}' && chars.next_if_eq(&'\\').is_some()) {
                        break;
                    }
                }
            }
            _ => {}
        }
    }
    out
}
