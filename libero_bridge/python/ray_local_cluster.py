"""A two-node Ray cluster on this machine, for robofft's Ray tests and the README's walk-through.

    <venv>/bin/python ray_local_cluster.py K [--num-cpus N] [--ip 127.0.0.2] [--net private|host]

starts a head and a second node with Ray's own `ray start` (the venv's `ray`), each offering {"sim": K} and N CPUs,
prints one JSON line {"address": "IP:PORT", "temp_dir": ..., "netns": ...} once both nodes are in the cluster, and
stays until stdin ends or it gets SIGTERM/SIGINT; then it stops both nodes and every process they started, also after
an error.

Unreachable from outside (`--net private`, the default): Ray 2.60 has no setting that binds its services to one
address. `--node-ip-address` is only the address a node advertises: the GCS, each raylet (node manager and object
manager) and every worker process (its core-worker gRPC server) listen on every interface ([::]), whatever it says.
So this script first moves itself into a network namespace of its own, with nothing but a loopback interface
(unshare(CLONE_NEWNET), which needs root / CAP_SYS_ADMIN, as in CI), and starts the nodes there: nothing off this
namespace's loopback can reach any of them. A client joins the namespace to use the cluster: `"netns"` is its path
(/proc/PID/ns/net), for `nsenter --net=PATH <command>` or setns(2) (robofft's tests do that per test thread).
`--net host` starts the nodes in the machine's own network, where Ray's services are open on every interface.

Why 127.0.0.2 and not 127.0.0.1: Ray replaces 127.0.0.1 and localhost given as a node address by the machine's
outward address (ray._private.services.resolve_ip_for_localhost), so with `--net host` the nodes would register, and
be reached, on the network interface. Any other loopback address is kept as given.
Both nodes run `ray start --block`, so each node's services are children of a process this script owns and stop
with it; this script never runs `ray stop`, which would end every Ray cluster on the machine.
"""

import argparse
import ctypes
import fcntl
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time

OBJECT_STORE_BYTES = 100 * 1000 * 1000  # Ray's minimum is 75 MB; the default (30 % of RAM per node) is far more than a test needs


class Stop(BaseException):
    pass


CLONE_NEWNET = 0x40000000
SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1


def enter_private_network():
    """Moves this process (and all it starts from now on) into a new network namespace whose only interface is
    loopback, brought up here. Raises SystemExit with the reason when the kernel refuses."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.unshare(CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise SystemExit(f"ray_local_cluster: cannot make a private network namespace ({os.strerror(err)}): that needs root "
                         "(CAP_SYS_ADMIN). Run as root, or pass --net host to accept Ray's services listening on every interface")
    # A new namespace's loopback starts down: up it goes (the ioctls of `ip link set lo up`, with no iproute2 needed).
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        ifreq = struct.pack("16sH22x", b"lo", 0)
        flags = struct.unpack("16sH22x", fcntl.ioctl(s, SIOCGIFFLAGS, ifreq))[1]
        fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sH22x", b"lo", flags | IFF_UP))
    return f"/proc/{os.getpid()}/ns/net"


def free_port(ip):
    with socket.socket() as s:
        s.bind((ip, 0))
        return s.getsockname()[1]


def descendants(roots):
    """Every live process below `roots` (Ray's workers call setsid, so a process group would miss them)."""
    children = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = set(), list(roots)
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class LocalCluster:
    def __init__(self, sim_per_node, num_cpus, ip, log=sys.stderr):
        self.ip, self.log = ip, log
        ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
        if not os.access(ray_cli, os.X_OK):
            raise SystemExit(f"ray_local_cluster: no `ray` beside {sys.executable}; run this with the simulator venv's python "
                             "(scripts/setup_libero.sh installs Ray there)")
        self.ray_cli = ray_cli
        self.res = json.dumps({"sim": int(sim_per_node) if float(sim_per_node).is_integer() else sim_per_node})
        self.num_cpus = num_cpus
        self.temp_dir = tempfile.mkdtemp(prefix="rfray-", dir="/tmp")  # short: Ray's unix socket paths must fit 107 bytes
        self.procs = []
        self.port = None

    def _start_node(self, name, args):
        logf = open(os.path.join(self.temp_dir, f"{name}.log"), "wb")
        env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
        p = subprocess.Popen([self.ray_cli, "start", "--block", f"--node-ip-address={self.ip}", f"--num-cpus={self.num_cpus}",
                              f"--resources={self.res}", f"--object-store-memory={OBJECT_STORE_BYTES}", "--disable-usage-stats",
                              f"--dashboard-agent-listen-port={free_port(self.ip)}", *args],
                             stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        self.procs.append((name, p, logf.name))
        return p

    def _fail(self, what):
        tails = []
        for name, p, path in self.procs:
            with open(path, "rb") as f:
                tail = f.read()[-1500:].decode("utf-8", "replace")
            tails.append(f"--- {name} (exit {p.poll()}) ---\n{tail}")
        raise RuntimeError(f"{what}\n" + "\n".join(tails))

    def start(self, timeout=90.0):
        t0 = time.monotonic()
        self.port = free_port(self.ip)
        head = self._start_node("head", ["--head", f"--port={self.port}", "--include-dashboard=false", f"--temp-dir={self.temp_dir}"])
        while True:  # the GCS port answers once the head is far enough along for a second node to join
            if head.poll() is not None:
                self._fail("the Ray head node exited while starting")
            try:
                socket.create_connection((self.ip, self.port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() - t0 > timeout:
                    self._fail(f"the Ray head did not listen on {self.ip}:{self.port} within {timeout:g} s")
                time.sleep(0.2)
        second = self._start_node("node2", [f"--address={self.address}"])
        import ray

        while True:
            for name, p, _ in self.procs:
                if p.poll() is not None:
                    self._fail(f"the Ray {name} node exited while starting")
            if time.monotonic() - t0 > timeout:
                self._fail(f"the two Ray nodes did not both join within {timeout:g} s")
            ray.init(address=self.address, logging_level="ERROR", log_to_driver=False)
            try:
                up = sum(1 for n in ray.nodes() if n["Alive"])
            finally:
                ray.shutdown()
            if up >= 2:
                break
            time.sleep(0.5)
        del second
        return time.monotonic() - t0

    @property
    def address(self):
        return f"{self.ip}:{self.port}"

    def stop(self):
        """Stops both nodes and whatever they started: SIGTERM first (Ray drains and ends its services), then SIGKILL
        for any process of theirs still alive after a grace period."""
        family = descendants([p.pid for _, p, _ in self.procs]) | {p.pid for _, p, _ in self.procs}
        for _, p, _ in reversed(self.procs):  # the second node first, so it does not see its head vanish
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 40.0  # Ray's drain allows up to 30 s
        for _, p, _ in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and any(alive(q) for q in family):
            time.sleep(0.2)
        left = [q for q in family if alive(q)]
        for q in left:
            try:
                os.kill(q, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for _, p, _ in self.procs:
            if p.poll() is None:
                p.wait()
        shutil.rmtree(self.temp_dir, ignore_errors=True)
        return left


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sim", type=float, help="the `sim` resource each node offers (actors per node)")
    ap.add_argument("--num-cpus", type=int, default=2, help="CPUs each node offers to Ray (default 2)")
    ap.add_argument("--ip", default="127.0.0.2", help="the loopback address both nodes use (default 127.0.0.2; not 127.0.0.1, see the top of this file)")
    ap.add_argument("--net", choices=("private", "host"), default="private",
                    help="private (default): the nodes in a network namespace of their own with only loopback (needs root); "
                         "host: in this machine's network, where Ray's services listen on every interface")
    a = ap.parse_args()
    if not a.ip.startswith("127.") or a.ip == "127.0.0.1":
        ap.error(f"--ip must be a loopback address other than 127.0.0.1, not {a.ip}")
    netns = enter_private_network() if a.net == "private" else None

    def on_signal(signum, _frame):
        raise Stop()

    def install_handlers():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    install_handlers()
    c = LocalCluster(a.sim, a.num_cpus, a.ip)
    code = 0
    try:
        seconds = c.start()
        # Again: start()'s ray.init/ray.shutdown leave SIGTERM at its default, which would kill this script and
        # orphan both nodes (they run in sessions of their own).
        install_handlers()
        print(json.dumps({"address": c.address, "temp_dir": c.temp_dir, "netns": netns, "pid": os.getpid(), "start_s": round(seconds, 2)}), flush=True)
        sys.stdin.read()  # until robofft / the test closes our stdin
    except Stop:
        pass
    except Exception as e:
        print(f"ray_local_cluster: {e}", file=sys.stderr, flush=True)
        code = 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        left = c.stop()
        if left:
            print(f"ray_local_cluster: killed {len(left)} Ray processes that outlived SIGTERM: {sorted(left)}", file=sys.stderr, flush=True)
    sys.exit(code)


if __name__ == "__main__":
    main()
