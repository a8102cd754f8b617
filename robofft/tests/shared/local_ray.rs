//! A local two-node Ray cluster for the tests of simulator workers as Ray actors (LIBERO's and Robomimic's),
//! shared by their test binaries (`#[path]`-included).
#![allow(dead_code)]

use std::time::Duration;

// ---- Ray: simulator workers as Ray actors on a local two-node cluster (loopback only) --------------------

/// A local Ray cluster of two nodes (a head and a second raylet) on this machine, each offering `sim` units of
/// the custom resource `sim`; stopped when dropped, also when the test fails. It runs in a network namespace of
/// its own with nothing but loopback (`ray_local_cluster.py --net private`: Ray's services listen on every
/// interface whatever their address), so a test reaches it from inside that namespace: [`LocalRay::in_net`].
pub struct LocalRay {
    child: std::process::Child,
    pub address: String,
    /// The cluster script's pid: the root of the cluster's processes, and a process in its namespace.
    pub pid: u32,
}

impl LocalRay {
    /// The cluster's raylets run from `venv` (Ray runs its workers, so the actors, in the interpreter it was
    /// started with).
    pub fn start_in(venv: &robofft_libero_bridge::venv::PyVenv, sim: usize) -> Self {
        use std::io::BufRead;
        let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../libero_bridge/python/ray_local_cluster.py");
        let mut child = std::process::Command::new(venv.root.join("bin/python"))
            .arg(&script)
            .arg(sim.to_string())
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("starting the local Ray cluster");
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("the cluster script said {line:?}: {e}"));
        assert!(v["netns"].is_string(), "the cluster runs in a network namespace of its own: {v}");
        LocalRay { address: v["address"].as_str().expect("an address").to_string(), pid: child.id(), child }
    }

    pub fn ray(&self, actors: usize) -> robofft_libero_bridge::ray::RayConfig {
        robofft_libero_bridge::ray::RayConfig {
            address: self.address.clone(),
            actors,
            resources: [("sim".to_string(), 1.0)].into(),
            max_restarts: 3,
            host: "loopback".into(),
            namespace: robofft_libero_bridge::ray::run_namespace(),
        }
    }

    /// Runs `f` on a thread inside the cluster's network namespace (setns(2) moves the calling thread only):
    /// the processes it starts and the sockets it opens are there too. A panic in `f` is the caller's.
    pub fn in_net<T: Send>(&self, f: impl FnOnce() -> T + Send) -> T {
        use std::os::fd::AsRawFd;
        // A namespace file of /proc, not a file of a run: opened as it is.
        #[allow(clippy::disallowed_methods)]
        let ns = std::fs::File::open(format!("/proc/{}/ns/net", self.pid)).expect("the cluster's network namespace");
        std::thread::scope(|scope| {
            let t = scope.spawn(move || {
                assert_eq!(unsafe { libc::setns(ns.as_raw_fd(), libc::CLONE_NEWNET) }, 0, "setns: {}", std::io::Error::last_os_error());
                f()
            });
            t.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
        })
    }
}

impl Drop for LocalRay {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        for _ in 0..600 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
