"""End-to-end check of the Ray backend's Python side on real LIBERO and a real two-node Ray cluster (loopback).

    <venv>/bin/python libero_bridge/python/ray_selftest.py

Starts ray_local_cluster.py (two nodes, {"sim": 1} each, in a network namespace of their own: run as root), joins
that namespace, starts ray_driver.py with two actors, and drives each actor with the protocol's Python client; checks
that nothing of the cluster listens outside its namespace, placement on two nodes, LIBERO reset/step over TCP, refusal
of a connection without the secret and of a corrupt frame (with a good session on the same actor unharmed), the
restart of a killed and of a "hung" actor, the driver's errors (an address that is no GCS, resources Ray cannot
honour), a wildcard host advertised as the node's address, and that nothing of the run or the cluster is left
afterwards. Prints timings and memory; exits non-zero on the first failure.
"""

import ctypes
import json
import os
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import sim_server  # noqa: E402
from ray_local_cluster import alive, descendants  # noqa: E402

SUITE = "libero_spatial"
NOOP = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
RES = 128


class Failed(Exception):
    pass



def live_actors(address):
    """The cluster's live robofft actors, from its actor table (core Ray has no state API without the dashboard)."""
    import ray

    ray.init(address=address, logging_level="ERROR", log_to_driver=False)
    try:
        return [a for a in ray._private.state.actors().values() if a["ActorClassName"] == "RobofftSimActor" and a["State"] != "DEAD"]
    finally:
        ray.shutdown()

def join_netns(path):
    """Moves this process into the network namespace at `path` (setns(2); Python 3.11 has no os.setns)."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(path, os.O_RDONLY)
    try:
        if libc.setns(fd, 0x40000000) != 0:  # CLONE_NEWNET
            raise Failed(f"cannot join the cluster's network namespace {path}: {os.strerror(ctypes.get_errno())}")
    finally:
        os.close(fd)


def check(cond, what):
    if not cond:
        raise Failed(what)
    print(f"  ok  {what}", flush=True)


def read_line(proc, timeout, what):
    r, _, _ = select.select([proc.stdout], [], [], timeout)
    if not r:
        raise Failed(f"{what}: no line within {timeout:g} s")
    line = proc.stdout.readline()
    if not line:
        raise Failed(f"{what}: the process ended (exit {proc.wait()}) without a line")
    return json.loads(line)


def rss_mb(pids):
    total = 0
    for p in pids:
        try:
            with open(f"/proc/{p}/status") as f:
                for l in f:
                    if l.startswith("VmRSS:"):
                        total += int(l.split()[1])
        except OSError:
            pass
    return total / 1024


def listening_ports(pids):
    """TCP ports in LISTEN state held by any of `pids` (from /proc: socket inodes of their fds vs /proc/net/tcp*)."""
    inodes = set()
    for p in pids:
        try:
            for fd in os.listdir(f"/proc/{p}/fd"):
                try:
                    t = os.readlink(f"/proc/{p}/fd/{fd}")
                except OSError:
                    continue
                if t.startswith("socket:["):
                    inodes.add(t[8:-1])
        except OSError:
            pass
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                next(f)
                for l in f:
                    cols = l.split()
                    if cols[3] == "0A" and cols[9] in inodes:
                        ports.add(int(cols[1].rsplit(":", 1)[1], 16))
        except OSError:
            pass
    return ports


def session(ep, secret, source):
    c = sim_server.Client(ep["host"], ep["port"], secret, timeout=300)
    h, _ = c.hello("libero_worker", source)
    if not h["ok"]:
        raise Failed(f"hello on actor {ep['actor']}: {h['error']}")
    return c, h["value"]


def value(reply, what):
    h, blob = reply
    if not h["ok"]:
        raise Failed(f"{what}: {h['error']}")
    return h["value"], h["arrays"], blob


def closed(sock, timeout=5.0):
    """True when the server closed `sock` (EOF or reset) without sending anything more."""
    sock.settimeout(timeout)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True
    except socket.timeout:
        return False


def main():
    venv = sys.prefix
    py = sys.executable
    work = tempfile.mkdtemp(prefix="rfselftest-")
    secret = os.urandom(32)
    libero_source = open(os.path.join(HERE, "libero_worker.py"), encoding="utf-8").read()
    cluster = driver = None
    cluster_err = open(os.path.join(work, "cluster.err"), "wb")
    driver_err_path = os.path.join(work, "driver.err")
    driver_err = open(driver_err_path, "wb")
    times = {}
    ok = False
    try:
        print("[1] a two-node Ray cluster on loopback (ray start --head + ray start --address)", flush=True)
        t = time.monotonic()
        cluster = subprocess.Popen([py, os.path.join(HERE, "ray_local_cluster.py"), "1"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   stderr=cluster_err, text=True)
        info = read_line(cluster, 180, "ray_local_cluster.py")
        times["cluster start"] = time.monotonic() - t
        address = info["address"]
        check(address.startswith("127."), f"the cluster is up at {address} ({times['cluster start']:.1f} s)")
        host_ns = os.readlink("/proc/self/ns/net")
        family = descendants([cluster.pid]) | {cluster.pid}
        namespaces = {os.readlink(f"/proc/{q}/ns/net") for q in family if alive(q)}
        with open(f"/proc/{cluster.pid}/net/dev") as f:
            interfaces = [l.split(":")[0].strip() for l in f.readlines()[2:]]
        check(host_ns not in namespaces and len(namespaces) == 1 and interfaces == ["lo"],
              f"all {len(family)} processes of the cluster run in one network namespace with only {interfaces}")
        join_netns(info["netns"])
        time.sleep(1.0)  # the prestarted idle workers come up just after the nodes register
        times["RSS idle 2-node cluster MB"] = rss_mb(descendants([cluster.pid]))

        print("[2] the driver places 2 actors with {\"sim\": 1}", flush=True)
        cfg = {"address": address, "actors": 2, "resources": {"sim": 1}, "max_restarts": 3, "host": "node", "env": {"MUJOCO_GL": "egl"},
               "venv": venv, "namespace": f"robofft-selftest-{os.getpid()}", "startup_timeout_s": 120,
               "requires": "json", "setup_hint": "(the selftest's venv)"}
        t = time.monotonic()
        driver = subprocess.Popen([py, os.path.join(HERE, "ray_driver.py")], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=driver_err,
                                  text=True, env=dict(os.environ, ROBOFFT_SIM_SECRET=secret.hex()))
        driver.stdin.write(json.dumps(cfg) + "\n")
        driver.stdin.flush()
        joined = read_line(driver, 180, "ray_driver.py's first line")
        check(joined.get("progress") == "joined" and joined.get("gcs") == address and joined.get("nodes") == 2,
              f"the driver says which cluster it joined: {joined}")
        up = read_line(driver, 180, "ray_driver.py's answer")
        times["actors start"] = time.monotonic() - t
        check(up.get("ok") is True, f"the driver reports its actors ({times['actors start']:.1f} s): {up.get('error', '')}")
        eps = up["actors"]
        check(len(eps) == 2 and [e["actor"] for e in eps] == [0, 1], "two actors, numbered 0 and 1")
        check(eps[0]["node_id"] != eps[1]["node_id"], f"on different nodes ({eps[0]['node_id'][:8]}, {eps[1]['node_id'][:8]})")
        check(all(e["host"].startswith("127.") for e in eps), f"listening on loopback ({eps[0]['host']}:{eps[0]['port']}, {eps[1]['host']}:{eps[1]['port']})")

        def command(c, timeout=120):
            driver.stdin.write(json.dumps(c) + "\n")
            driver.stdin.flush()
            return read_line(driver, timeout, f"the driver's reply to {c}")

        print("[3] LIBERO over TCP on each actor", flush=True)
        sessions = []
        for ep in eps:
            t = time.monotonic()
            c, versions = session(ep, secret, libero_source)
            times[f"hello (LIBERO import) actor {ep['actor']}"] = time.monotonic() - t
            check(versions.get("pid") == ep["pid"] and versions.get("mujoco_gl") == "egl",
                  f"actor {ep['actor']}: hello answers from pid {versions.get('pid')}, MuJoCo {versions.get('mujoco')}, MUJOCO_GL={versions.get('mujoco_gl')}")
            tasks, _, _ = value(c.call("describe_suite", SUITE), "describe_suite")
            check(len(tasks) == 10 and all(t_["num_init_states"] > 0 for t_ in tasks), f"actor {ep['actor']}: {SUITE} has {len(tasks)} tasks")
            t = time.monotonic()
            obs, arrays, blob = value(c.call("reset", 0, SUITE, 0, 0, 10, RES, 7, True), "reset")
            times[f"reset actor {ep['actor']}"] = time.monotonic() - t
            check(arrays == [[RES, RES, 3], [RES, RES, 3]] and len(blob) == 2 * RES * RES * 3 and len(obs["eef_pos"]) == 3,
                  f"actor {ep['actor']}: reset gives two {RES}x{RES} RGB images and the state ({obs['language']!r})")
            step_s = []
            for _ in range(2):
                t = time.monotonic()
                out, arrays, blob = value(c.call("step", 0, NOOP), "step")
                step_s.append(time.monotonic() - t)
                check(arrays == [[RES, RES, 3], [RES, RES, 3]] and isinstance(out["reward"], float) and out["done"] is False,
                      f"actor {ep['actor']}: step ({step_s[-1] * 1000:.0f} ms, in Python {out['python_seconds'] * 1000:.0f} ms)")
            times[f"step actor {ep['actor']}"] = min(step_s)
            sessions.append(c)
        times["RSS cluster + 2 actors with LIBERO MB"] = rss_mb(descendants([cluster.pid]))
        # Determinism across nodes: both actors reset the same episode; their observations must agree exactly.
        a = value(sessions[0].call("raw_state", 0), "raw_state")[0]
        b = value(sessions[1].call("raw_state", 0), "raw_state")[0]
        check(a == b, "the same episode gives the same state on both nodes, to the last bit")
        # What TCP adds to a step: wall time at the client minus the time inside env.step (packing, JSON, socket).
        over = []
        for _ in range(10):
            t = time.monotonic()
            out, _, _ = value(sessions[0].call("step", 0, NOOP), "step")
            over.append(time.monotonic() - t - out["python_seconds"])
        times["TCP overhead per step, median of 10 (ms)"] = sorted(over)[5] * 1000

        print("[4] a connection without the secret and a corrupt frame are closed; the good session goes on", flush=True)
        ep0 = eps[0]
        s = socket.create_connection((ep0["host"], ep0["port"]), timeout=15)
        greeting = s.recv(64)
        check(greeting.startswith(sim_server.AUTH_GREETING), "the server greets with its challenge before reading anything")
        s.sendall(b"\0" * 32)
        check(closed(s), "a wrong HMAC: the connection is closed")
        s.close()
        s = socket.create_connection((ep0["host"], ep0["port"]), timeout=15)
        s.sendall(sim_server.frame_bytes({"op": "hello", "module": "libero_worker", "source": None, "sys_path": [], "site": None}))
        got = b""
        while True:  # the greeting (unread here) arrives first; after it, nothing but the close
            try:
                chunk = s.recv(4096)
            except ConnectionResetError:  # closed with our unread frame still in its buffer: the kernel resets
                break
            if not chunk:
                break
            got += chunk
        check(got.startswith(sim_server.AUTH_GREETING) and len(got) == len(sim_server.AUTH_GREETING) + sim_server.AUTH_NONCE_BYTES,
              "no handshake at all (a frame straight away): the connection is closed after the greeting, no OK, no reply")
        s.close()
        bad = sim_server.Client(ep0["host"], ep0["port"], secret)
        bad.sock.sendall(struct.pack("<I", sim_server.MAX_FRAME + 1) + b"x" * 64)
        check(closed(bad.sock), "a frame longer than the limit: the connection is closed")
        bad.sock.close()
        bad = sim_server.Client(ep0["host"], ep0["port"], secret)
        junk = b"{not json"
        bad.sock.sendall(struct.pack("<I", len(junk)) + junk + struct.pack("<I", 0))
        check(closed(bad.sock), "a header that is not JSON: the connection is closed")
        bad.sock.close()
        out, _, _ = value(sessions[0].call("step", 0, NOOP), "step after the bad connections")
        check(out["done"] is False, "the good session on the same actor still steps its env")
        c2, v2 = session(ep0, secret, libero_source)
        out, _, _ = value(c2.call("step", 0, NOOP), "step in a second session")
        check(v2["pid"] == ep0["pid"], "a new session on the same actor finds the module loaded and its env slot kept")
        c2.close()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            log = open(driver_err_path, encoding="utf-8", errors="replace").read()
            if log.count("closed the connection from") >= 4:
                break
            time.sleep(0.5)
        check(log.count("closed the connection from") >= 4 and "HMAC mismatch" in log and "corrupt frame" in log,
              "each refused connection is logged with its peer and reason (forwarded to the driver's stderr)")

        print("[5] an actor killed (SIGKILL) is restarted by Ray; a new session works", flush=True)
        for c in sessions:
            c.close()
        old = eps[1]
        t = time.monotonic()
        os.kill(old["pid"], signal.SIGKILL)
        r = command({"op": "endpoint", "actor": 1, "timeout_s": 120})
        times["restart after kill"] = time.monotonic() - t
        check(r.get("ok") and r["endpoint"]["pid"] != old["pid"], f"endpoint gives the restarted actor ({times['restart after kill']:.1f} s): {r}")
        new1 = r["endpoint"]
        c, v = session(new1, secret, libero_source)
        value(c.call("reset", 0, SUITE, 0, 0, 10, RES, 7, True), "reset on the restarted actor")
        out, _, _ = value(c.call("step", 0, NOOP), "step on the restarted actor")
        check(v["pid"] == new1["pid"] and out["done"] is False, "a session on the restarted actor resets and steps")
        c.close()
        # A hung actor (a stopped process answers nothing, as a render deadlock would): endpoint times out in words,
        # restart kills it and Ray starts a fresh one.
        os.kill(ep0["pid"], signal.SIGSTOP)
        r = command({"op": "endpoint", "actor": 0, "timeout_s": 3})
        check(r.get("ok") is False and "did not answer within 3 s" in r.get("error", ""), f"a hung actor: endpoint times out ({r.get('error')})")
        t = time.monotonic()
        r = command({"op": "restart", "actor": 0, "timeout_s": 120})
        times["restart of a hung actor"] = time.monotonic() - t
        check(r.get("ok") and r["endpoint"]["pid"] != ep0["pid"], f"restart of the hung actor gives a new process ({times['restart of a hung actor']:.1f} s)")
        new0 = r["endpoint"]
        check(not alive(ep0["pid"]) and not alive(old["pid"]), "the killed processes are gone")
        r = command({"op": "endpoint", "actor": 5, "timeout_s": 1})
        check(r.get("ok") is False and "actor index" in r.get("error", ""), f"a bad actor index is an error in words: {r.get('error')}")

        actor_pids = [new0["pid"], new1["pid"]]
        times["RSS driver MB"] = rss_mb([driver.pid])

        print("[6] shutdown: no actor and no listener of the run remain", flush=True)
        ports = listening_ports(actor_pids)
        check({new0["port"], new1["port"]} <= ports, f"before shutdown the actors listen on {sorted(ports)}")
        r = command({"op": "shutdown"}, timeout=60)
        check(r == {"ok": True} and driver.wait(timeout=30) == 0, "the driver shuts down and exits 0")
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(alive(p) for p in actor_pids):
            time.sleep(0.2)
        check(not any(alive(p) for p in actor_pids), "the actor processes are gone")
        check(not listening_ports(actor_pids), "no listening socket of the actors' pids")
        for ep in (new0, new1):
            try:
                socket.create_connection((ep["host"], ep["port"]), timeout=2).close()
                refused = False
            except OSError:
                refused = True
            check(refused, f"nothing accepts on {ep['host']}:{ep['port']} any more")
        check(not live_actors(address), "the cluster's actor table has no live RobofftSimActor")

        print("[7] the driver's errors are sentences; SIGTERM and end of stdin leave no actor", flush=True)

        def start_driver(**over):
            c = dict(cfg, **over)
            p = subprocess.Popen([py, os.path.join(HERE, "ray_driver.py")], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=driver_err,
                                 text=True, env=dict(os.environ, ROBOFFT_SIM_SECRET=secret.hex()))
            p.stdin.write(json.dumps(c) + "\n")
            p.stdin.flush()
            r = read_line(p, 120, "a driver's first line")
            return p, (read_line(p, 120, "a driver's answer") if r.get("progress") else r)

        p, r = start_driver(actors=3, startup_timeout_s=4)
        check(r.get("ok") is False and "not enough resources to place 3 actors" in r["error"] and "sim: 2" in r["error"] and p.wait(30) == 1,
              f"3 actors on 2 sim slots: {r.get('error')}")
        p, r = start_driver(venv="/nonexistent/venv")
        check(r.get("ok") is False and "has no simulator venv at /nonexistent/venv" in r["error"] and "(the selftest's venv)" in r["error"] and p.wait(30) == 1,
              f"a node without the venv: {r.get('error')}")
        p, r = start_driver(address="127.0.0.2:1")
        check(r.get("ok") is False and "cannot connect to the Ray cluster at 127.0.0.2:1" in r["error"] and p.wait(30) == 1, f"a wrong address: {r.get('error')}")
        silent = socket.socket()
        silent.bind(("127.0.0.2", 0))
        silent.listen(4)
        t = time.monotonic()
        p, r = start_driver(address="127.0.0.2:%d" % silent.getsockname()[1])
        check(r.get("ok") is False and "not a Ray GCS" in r["error"] and "env.ray.address" in r["error"] and time.monotonic() - t < 30 and p.wait(30) == 1,
              f"an address where a silent service listens, named within {time.monotonic() - t:.0f} s: {r.get('error')}")
        silent.close()
        for res, words in (({"s\u00efm": 1}, "env.ray.resources.s\u00efm"), ({"sim": 1e15}, "outside Ray's range"), ({"memory": 1}, "one of Ray's own")):
            p, r = start_driver(resources=res)
            check(r.get("ok") is False and words in r["error"] and p.wait(30) == 1, f"resources {res}: {r.get('error')}")
        p, r = start_driver(host="0.0.0.0")
        check(r.get("ok") is True and all(e["host"] == e["node_ip"] for e in r["actors"]),
              f"a wildcard host is advertised at the node's address: {[(e['host'], e['port']) for e in r.get('actors', [])]}")
        p.stdin.close()
        check(p.wait(timeout=60) == 0, "that driver shuts down cleanly")
        p, r = start_driver(actors=1, max_restarts=0)
        check(r.get("ok") is True, "a driver with max_restarts 0 is up")
        os.kill(r["actors"][0]["pid"], signal.SIGKILL)
        p.stdin.write(json.dumps({"op": "endpoint", "actor": 0, "timeout_s": 60}) + "\n")
        p.stdin.flush()
        r = read_line(p, 90, "the endpoint reply for an actor beyond max_restarts")
        check(r.get("ok") is False and r["error"].startswith("actor 0 is gone:"), f"killed beyond max_restarts: {r.get('error')}")
        p.stdin.close()
        check(p.wait(timeout=60) == 0, "that driver still shuts down cleanly")
        for how in ("SIGTERM", "end of stdin"):
            p, r = start_driver()
            check(r.get("ok") is True, f"a driver for the {how} check is up")
            pids = [e["pid"] for e in r["actors"]]
            if how == "SIGTERM":
                p.send_signal(signal.SIGTERM)
            else:
                p.stdin.close()
            code = p.wait(timeout=60)
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and any(alive(q) for q in pids):
                time.sleep(0.2)
            check(code == 0 and not any(alive(q) for q in pids), f"{how}: the driver exits 0 and its actors' processes are gone")
        check(not live_actors(address), "after all drivers: no live RobofftSimActor in the cluster")

        print("[8] the cluster stops and leaves no Ray process", flush=True)
        cluster_family = descendants([cluster.pid]) | {cluster.pid}
        t = time.monotonic()
        cluster.stdin.close()
        code = cluster.wait(timeout=90)
        times["cluster stop"] = time.monotonic() - t
        check(code == 0, f"ray_local_cluster.py exits 0 ({times['cluster stop']:.1f} s)")
        check(not any(alive(p) for p in cluster_family), f"none of its {len(cluster_family)} processes (gcs_server, raylets, workers) is left")
        check(not os.path.exists(info["temp_dir"]), "its temp dir is removed")
        ok = True
    except Failed as e:
        print(f"FAILED: {e}", flush=True)
    except Exception as e:
        print(f"FAILED with {type(e).__name__}: {e}", flush=True)
    finally:
        if driver is not None and driver.poll() is None:
            driver.send_signal(signal.SIGTERM)
            try:
                driver.wait(timeout=30)
            except subprocess.TimeoutExpired:
                driver.kill()
        if cluster is not None and cluster.poll() is None:
            try:
                cluster.stdin.close()
            except OSError:
                pass
            try:
                cluster.wait(timeout=90)
            except subprocess.TimeoutExpired:
                cluster.send_signal(signal.SIGTERM)
                cluster.wait(timeout=60)
        driver_err.close()
        cluster_err.close()
        if not ok:
            for name in ("driver.err", "cluster.err"):
                text = open(os.path.join(work, name), encoding="utf-8", errors="replace").read()
                print(f"--- {name} (last 3000 chars; all of it in {work}) ---\n{text[-3000:]}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    print("timings:")
    for k, v in times.items():
        print(f"  {k}: {v:.0f}" if "MB" in k else f"  {k}: {v:.2f}" if "ms" in k else f"  {k}: {v:.2f} s")
    print("selftest: " + ("1 passed, 0 failed" if ok else "0 passed, 1 failed"))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
