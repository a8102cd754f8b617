"""robofft's Ray driver: places simulator actors on a Ray cluster and tells robofft where they listen.

robofft starts this file with the simulator venv's interpreter (`<venv>/bin/python ray_driver.py`), the run's
secret in ROBOFFT_SIM_SECRET (hex), and one JSON line on stdin:
    {"address", "actors", "resources", "max_restarts", "host": "node"|"loopback"|IP, "env", "venv", "namespace",
     "startup_timeout_s", "requires", "setup_hint"}  ("requires": the package the venv must hold, e.g. "libero" or
     "robosuite"; "setup_hint": how a node gets that venv)  (and optionally "sim_server_source", the text of sim_server.py, when this file is run
     through `python -c` and has no directory of its own)
Once connected it says which cluster it joined, {"progress": "joined", "address", "gcs", "nodes"} (not an answer), then
answers ONE JSON line: {"ok": true, "actors": [{"actor", "host", "port", "pid", "node_ip", "node_id"}, ...]} or
{"ok": false, "error": ...} (then exits 1), and then one JSON reply line per command line:
    {"op": "endpoint", "actor": i, "timeout_s": T}   wait until actor i answers (Ray restarts a dead one)
    {"op": "restart", "actor": i, "timeout_s": T}    kill a hung actor i so Ray restarts it, then as endpoint
    {"op": "shutdown"}                               kill every actor, leave the cluster, exit 0
End of stdin, SIGTERM and SIGINT shut down the same way: robofft gone means no actor of this run stays. robofft starts
the driver in a process group of its own, so a Ctrl-C in robofft's terminal (which reaches the terminal's whole
foreground group) stops robofft at its next safe point and not the actors under it.

An actor listens where `host` says; a wildcard (0.0.0.0, ::) listens on every interface of its node and is advertised
as the node's cluster address (robofft must reach that node, not its own machine).

Ray does placement, restarts and lifecycle only: each actor runs a sim_server (the frame protocol over TCP, behind an
HMAC challenge) that robofft drives directly, so observations never pass through Ray's object store. The driver
sends sim_server.py's source to the actors, so a simulator node needs the venv (scripts/setup_libero.sh) and Ray
started from it, not a copy of the repository.
"""

import ipaddress
import json
import logging
import math
import os
import re
import signal
import socket
import struct
import sys
import threading
import time

# The class name is what `ray list actors` and the cluster's actor table show for this run's actors.
# Markers that let the driver pick an actor's own explanation out of Ray's error text (which wraps it in a traceback).
INIT_MARK = "ROBOFFT-ACTOR-INIT:"
ANSI = re.compile(r"\x1b\[[0-9;]*m")


# Ray's limits on a resource request (Ray 2.60: ray/_private/ray_constants.py, ray/_common/ray_option_utils.py). Ray
# keeps amounts as fixed-point integers of 1/10000 (RESOURCE_UNIT_SCALING) in an int64, so an amount above ~9.2e14
# wraps around and the request asks for nothing; Ray caps what a node may offer at MAX_RESOURCE_QUANTITY = 1e14, so
# a request above it could never be met either. The same checks as factory.rs (RaySection), which runs first: this
# copy keeps the driver safe when it is started by hand.
RESOURCE_GRANULARITY = 1e-4
RESOURCE_MAX = 1e14
# Names Ray manages itself: it refuses CPU and GPU (num_cpus/num_gpus instead) and memory/object_store_memory in an
# actor's `resources`; `*_group_*` names are the resources Ray makes for placement-group bundles.
RESERVED_RESOURCES = ("CPU", "GPU", "memory", "object_store_memory")


def resource_problem(name, amount):
    """Why `env.ray.resources.<name> = amount` is not a request Ray can honour, or None."""
    key = f"env.ray.resources.{name}"
    if not isinstance(name, str) or not name or not name.isascii() or not all(c.isprintable() and not c.isspace() for c in name):
        return (f"{key}: {name!r} is not a Ray resource name: Ray takes names of printable ASCII characters without spaces "
                "(e.g. sim), as `ray start --resources '{\"sim\": 2}'` gives them")
    if name in RESERVED_RESOURCES or "_group_" in name:
        return (f"{key}: `{name}` is one of Ray's own resources, not a custom one (each actor takes 1 CPU and no GPU); "
                "use a custom resource that the simulator nodes offer, e.g. { sim = 1 } with `ray start --resources '{\"sim\": N}'`")
    if isinstance(amount, bool) or not isinstance(amount, (int, float)) or not math.isfinite(amount):
        return f"{key} = {amount!r} must be a number from {RESOURCE_GRANULARITY:g} to {RESOURCE_MAX:g}"
    if not RESOURCE_GRANULARITY <= amount <= RESOURCE_MAX:
        return (f"{key} = {amount!r} is outside Ray's range {RESOURCE_GRANULARITY:g} to {RESOURCE_MAX:g} (Ray counts amounts in steps "
                f"of {RESOURCE_GRANULARITY:g} in a 64-bit integer; beyond that the request would be void)")
    units = amount / RESOURCE_GRANULARITY
    if abs(units - round(units)) > 1e-6 * max(1.0, units):
        return (f"{key} = {amount!r} is not a multiple of {RESOURCE_GRANULARITY:g}, the step Ray counts resources in "
                f"(it would ask for {round(units) * RESOURCE_GRANULARITY:g})")
    if name.startswith("node:") and amount > 1:
        return f"{key} = {amount!r}: Ray gives each node exactly 1 of its `{name}` resource, so ask for at most 1"
    return None


class DriverError(Exception):
    """A problem to report in words as {"ok": false, "error": ...}."""


class Interrupted(BaseException):
    """SIGTERM/SIGINT: leave through the same cleanup as a shutdown command."""


def _config(line):
    try:
        c = json.loads(line)
    except ValueError as e:
        raise DriverError(f"the driver's configuration line is not JSON ({e}): {line[:200]!r}") from None
    if not isinstance(c, dict):
        raise DriverError("the driver's configuration line must be a JSON object")

    def need(key, types, what):
        if key not in c:
            raise DriverError(f"the driver's configuration lacks `{key}` ({what})")
        v = c[key]
        if isinstance(v, bool) or not isinstance(v, types):  # no key takes a bool, and bool is an int to Python
            raise DriverError(f"the driver's configuration key `{key}` must be {what}, not {v!r}")
        return v

    out = {
        "address": need("address", str, "a Ray address such as 10.0.0.1:6379"),
        "actors": need("actors", int, "a positive number of actors"),
        "resources": need("resources", dict, "an object of custom Ray resources per actor, e.g. {\"sim\": 1}"),
        "max_restarts": need("max_restarts", int, "Ray's max_restarts for each actor (0 or more, -1 = unlimited)"),
        "host": need("host", str, "\"node\", \"loopback\" or an IP address to listen on"),
        "env": need("env", dict, "an object of environment variables for the actors"),
        "venv": need("venv", str, "the simulator venv's path, the same on every node"),
        "namespace": need("namespace", str, "a Ray namespace"),
        "startup_timeout_s": float(need("startup_timeout_s", (int, float), "seconds to wait for all actors to start")),
        "requires": need("requires", str, "the Python package the simulator venv must hold (e.g. \"robosuite\")"),
        "setup_hint": need("setup_hint", str, "how to make the simulator venv on a node"),
        "sim_server_source": c.get("sim_server_source"),
    }
    if out["actors"] < 1:
        raise DriverError(f"`actors` must be at least 1, not {out['actors']}")
    if out["max_restarts"] < -1:
        raise DriverError(f"`max_restarts` must be -1 (unlimited) or more, not {out['max_restarts']}")
    if not out["startup_timeout_s"] > 0:
        raise DriverError(f"`startup_timeout_s` must be positive, not {out['startup_timeout_s']}")
    for k, v in out["resources"].items():
        problem = resource_problem(k, v)
        if problem:
            raise DriverError(problem)
    for k, v in out["env"].items():
        if not isinstance(v, str):
            raise DriverError(f"environment variable `{k}` must be a string, not {v!r}")
    if out["host"] not in ("node", "loopback"):
        try:
            ipaddress.ip_address(out["host"])
        except ValueError:
            raise DriverError(f"`host` must be \"node\", \"loopback\" or an IP address, not {out['host']!r}") from None
    if out["sim_server_source"] is not None and not isinstance(out["sim_server_source"], str):
        raise DriverError("`sim_server_source` must be the text of sim_server.py")
    return out


def _secret():
    hexed = os.environ.get("ROBOFFT_SIM_SECRET")
    if not hexed:
        raise DriverError("ROBOFFT_SIM_SECRET is not set: the driver needs the run's secret (hex) for its actors")
    try:
        secret = bytes.fromhex(hexed)
    except ValueError:
        raise DriverError("ROBOFFT_SIM_SECRET is not hex") from None
    if len(secret) < 16:
        raise DriverError(f"ROBOFFT_SIM_SECRET holds {len(secret)} bytes; at least 16 are needed")
    return hexed


def _server_source(cfg):
    if cfg["sim_server_source"] is not None:
        return cfg["sim_server_source"]
    here = globals().get("__file__")
    if not here:
        raise DriverError("run through `python -c`, the driver cannot find sim_server.py: pass its text as `sim_server_source`")
    path = os.path.join(os.path.dirname(os.path.abspath(here)), "sim_server.py")
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except OSError as e:
        raise DriverError(f"cannot read {path}, which the actors serve: {e}") from None


class RobofftSimActor:
    """One env-pool actor: a sim_server in the simulator venv, listening on the node's address.

    The simulator module itself arrives later with robofft's hello, as for a local worker; the actor only checks that
    this node has the venv, sets the environment (MUJOCO_GL and the like must be set before MuJoCo is imported) and
    listens."""

    def __init__(self, index, server_source, host, env, venv, secret_hex, requires, setup_hint):
        import importlib.util
        import types

        import ray

        node_ip = ray.util.get_node_ip_address()
        if not os.path.isdir(venv):
            raise RuntimeError(f"{INIT_MARK} node {node_ip} has no simulator venv at {venv} (the same path on every node); on that node "
                               f"{setup_hint}, and start Ray there from that venv")
        if os.path.realpath(sys.prefix) != os.path.realpath(venv):
            raise RuntimeError(f"{INIT_MARK} node {node_ip} runs its Ray workers in {sys.prefix}, not in the simulator venv {venv}; "
                               f"start Ray there with {venv}/bin/ray")
        if importlib.util.find_spec(requires) is None:
            raise RuntimeError(f"{INIT_MARK} node {node_ip}: `{requires}` is not installed in {venv}; on that node {setup_hint}")
        os.environ.update(env)
        server = types.ModuleType("robofft_sim_server")
        exec(compile(server_source, "sim_server.py", "exec"), server.__dict__)
        bind = {"node": node_ip, "loopback": "127.0.0.1"}.get(host, host)
        try:
            self.server = server.SimServer(bind, bytes.fromhex(secret_hex), allow_all_interfaces=host not in ("node", "loopback"))
        except OSError as e:
            raise RuntimeError(f"{INIT_MARK} node {node_ip}: cannot listen on {bind}: {e}") from None
        # A wildcard (0.0.0.0, ::) is where to listen, not an address to reach: robofft would connect to its own
        # machine. Advertise the node's cluster address, which the wildcard listener also answers on.
        advertised = node_ip if _is_wildcard(self.server.host) else self.server.host
        self.info = {"actor": index, "host": advertised, "port": self.server.port, "pid": os.getpid(), "node_ip": node_ip,
                     "node_id": ray.get_runtime_context().get_node_id()}

    def endpoint(self):
        return self.info

    def ping(self):
        return os.getpid()


def _is_wildcard(host):
    try:
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        return host == ""


# An HTTP/2 exchange by hand (standard library only; the venv has no grpcio): the client preface, an empty SETTINGS
# frame, then one gRPC call of the GCS, NodeInfoGcsService.GetClusterId (an empty request). Ray's GCS answers with a
# DATA frame on stream 1; another gRPC server answers with trailers only (UNIMPLEMENTED); anything else (a web server,
# a database, a silent service) does not speak HTTP/2 at all. ray.init itself would retry such an address for
# minutes before it says anything.
H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
GCS_PROBE_S = 5.0


def _h2_frame(kind, flags, stream, payload=b""):
    return struct.pack(">I", len(payload))[1:] + bytes([kind, flags]) + struct.pack(">I", stream) + payload


def _hpack_literal(name, value):
    # A literal header field without indexing and with a new name, no Huffman coding (RFC 7541, 6.2.2).
    def string(b):
        return bytes([len(b)]) + b  # every string here is under 127 bytes: a one-byte length

    return b"\x00" + string(name) + string(value)


def _probe_gcs(host, port, wait):
    """None when a Ray GCS answers at host:port; else what was found there, in words."""
    s = socket.create_connection((host, port), timeout=wait)
    try:
        headers = b"".join(_hpack_literal(k, v) for k, v in (
            (b":method", b"POST"), (b":scheme", b"http"), (b":path", b"/ray.rpc.NodeInfoGcsService/GetClusterId"),
            (b":authority", f"{host}:{port}".encode()[:120]), (b"content-type", b"application/grpc"), (b"te", b"trailers")))
        # SETTINGS; HEADERS (END_HEADERS) and DATA (END_STREAM) of stream 1: a gRPC message of 0 bytes, uncompressed.
        s.sendall(H2_PREFACE + _h2_frame(4, 0, 0) + _h2_frame(1, 4, 1, headers) + _h2_frame(0, 1, 1, b"\0\0\0\0\0"))
        buf, http2 = b"", False
        deadline = time.monotonic() + min(wait, GCS_PROBE_S)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            s.settimeout(left)
            try:
                chunk = s.recv(65536)
            except socket.timeout:
                break
            except OSError as e:
                return f"it closed the connection ({e.strerror or e})" + (f" after answering {buf[:60]!r}" if buf and not http2 else "")
            if not chunk:
                break
            buf += chunk
            while len(buf) >= 9:
                n, kind, flags = int.from_bytes(buf[:3], "big"), buf[3], buf[4]
                stream = int.from_bytes(buf[5:9], "big") & 0x7FFFFFFF
                if kind > 9 or (not http2 and kind != 4):
                    return f"it does not speak HTTP/2 (gRPC), as a GCS does: it answered {buf[:60]!r}"
                http2 = True
                if len(buf) < 9 + n:
                    break
                payload, buf = buf[9:9 + n], buf[9 + n:]
                if kind == 4 and not flags & 1:
                    s.sendall(_h2_frame(4, 1, 0))  # acknowledge the server's settings
                if stream == 1 and kind == 0 and len(payload) >= 5:
                    return None  # the GCS's reply: a gRPC message
                if stream == 1 and (flags & 1 or kind == 3):
                    return "a gRPC service that is not Ray's GCS (it does not know NodeInfoGcsService/GetClusterId): a raylet's or Ray Client's port?"
        if http2:
            return f"an HTTP/2 server that did not answer a GCS call within {min(wait, GCS_PROBE_S):g} s"
        if buf:
            return f"it does not speak HTTP/2 (gRPC), as a GCS does: it answered {buf[:60]!r}"
        return f"it accepts connections but answered nothing within {min(wait, GCS_PROBE_S):g} s, as no GCS would"
    finally:
        s.close()


def _first_words(e):
    """The actor's own sentence from a Ray error, else Ray's first line (no colour codes, no traceback)."""
    text = ANSI.sub("", str(e))
    m = re.search(re.escape(INIT_MARK) + r"\s*(.*)", text)
    if m:
        return m.group(1).strip()
    lines = [l.strip() for l in text.splitlines() if l.strip()]
    last = lines[-1] if lines else type(e).__name__
    return f"{lines[0] if lines else ''} ... {last}" if len(lines) > 1 else last


class Driver:
    def __init__(self, cfg, secret_hex, reply):
        self.cfg, self.secret_hex, self.reply = cfg, secret_hex, reply
        self.server_source = _server_source(cfg)  # before connecting: a missing sim_server.py fails fast
        self.actors = []
        self.endpoints = {}
        self.ray = None

    def connect(self):
        import ray

        self.ray = ray
        addr, wait = self.cfg["address"], self.cfg["startup_timeout_s"]
        where = f"{addr} (env.ray.address)"
        # ray.init retries an address where nothing answers, or where something else listens, for minutes; probing the
        # GCS first says so at once, and a watchdog bounds the rest of the connection by the startup timeout.
        target = addr
        if "://" not in addr:
            try:
                # What ray.init would connect to: `auto` resolved (RAY_ADDRESS, the last `ray start`), 127.0.0.1 replaced.
                target = ray._private.services.canonicalize_bootstrap_address(addr) or addr
            except Exception as e:
                raise DriverError(f"cannot connect to the Ray cluster at {where}: {_first_words(e)}") from None
            if target != addr:
                where = f"{addr} (env.ray.address, here {target})"
        host, sep, port = target.rpartition(":")
        if sep and port.isdigit() and "://" not in target:
            host = host.strip("[]")
            try:
                socket.create_connection((host, int(port)), timeout=min(wait, 10.0)).close()
            except OSError as e:
                raise DriverError(f"cannot connect to the Ray cluster at {where}: {e.strerror or e} (is `ray start --head` running there?)") from None
            # With TLS (RAY_USE_TLS) the GCS speaks TLS first: the plain-text probe would misjudge it.
            if os.environ.get("RAY_USE_TLS", "0").lower() not in ("1", "true"):
                try:
                    found = _probe_gcs(host, int(port), wait)
                except OSError as e:
                    found = f"the probe failed ({e.strerror or e})"
                if found:
                    raise DriverError(f"cannot connect to the Ray cluster at {where}: something listens there but it is not a Ray GCS: {found}. "
                                      "Give the address `ray start --head` printed (its --port, 6379 by default), not the dashboard's or another service's")

        def too_slow():
            self.reply({"ok": False, "error": f"cannot connect to the Ray cluster at {addr}: ray.init did not finish within {wait:g} s"})
            os._exit(1)

        watchdog = threading.Timer(wait, too_slow)
        watchdog.daemon = True
        watchdog.start()
        try:
            ray.init(address=self.cfg["address"], namespace=self.cfg["namespace"], logging_level=logging.WARNING, log_to_driver=True)
        except Exception as e:
            raise DriverError(f"cannot connect to the Ray cluster at {where}: {_first_words(e)}") from None
        finally:
            watchdog.cancel()
        # Which cluster this is (`auto` joins whichever runs here): robofft prints it on its `[env] ray:` lines.
        try:
            gcs = ray.get_runtime_context().gcs_address
        except Exception:
            gcs = target
        try:
            nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        except Exception:
            nodes = None
        return {"address": addr, "gcs": gcs, "nodes": nodes}

    def _state(self, i):
        try:
            info = self.ray._private.state.actors(actor_id=self.actors[i]._actor_id.hex())
            return info or {}
        except Exception:
            return {}

    def start(self):
        ray, cfg = self.ray, self.cfg
        cls = ray.remote(RobofftSimActor)
        source = self.server_source
        opts = dict(num_cpus=1, resources=cfg["resources"], max_restarts=cfg["max_restarts"], max_task_retries=0)
        for i in range(cfg["actors"]):
            try:
                a = cls.options(**opts).remote(i, source, cfg["host"], cfg["env"], cfg["venv"], self.secret_hex, cfg["requires"],
                                                 cfg["setup_hint"])
            except (ValueError, TypeError, UnicodeError) as e:
                # Ray's own check of the options (a limit _config does not know of): name the setting, not a traceback.
                raise DriverError(f"Ray refused the actors' options (env.ray.resources = {json.dumps(cfg['resources'])}, env.ray.max_restarts = "
                                  f"{cfg['max_restarts']}): {_first_words(e)}") from None
            self.actors.append(a)
        refs = {a.endpoint.remote(): i for i, a in enumerate(self.actors)}
        deadline = time.monotonic() + cfg["startup_timeout_s"]
        pending = list(refs)
        while pending:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            done, pending = ray.wait(pending, num_returns=1, timeout=min(left, 1.0))
            for r in done:
                i = refs[r]
                try:
                    self.endpoints[i] = ray.get(r)
                except ray.exceptions.RayActorError as e:
                    node = self._state(i).get("Address", {}).get("IPAddress") or "an unknown node"
                    raise DriverError(f"actor {i} failed to start on {node}: {_first_words(e)}") from None
        if pending:
            waiting = sorted(refs[r] for r in pending)
            states = {i: self._state(i).get("State", "?") for i in waiting}
            unplaced = [i for i, s in states.items() if s in ("PENDING_CREATION", "DEPENDENCIES_UNREADY")]
            if unplaced:
                raise DriverError(
                    f"not enough resources to place {cfg['actors']} actors with {json.dumps(cfg['resources'])} and 1 CPU each within "
                    f"{cfg['startup_timeout_s']:g} s: {len(unplaced)} of them found no node with room; the cluster has {_resources(ray.cluster_resources())}, "
                    f"of which {_resources(ray.available_resources())} are free")
            raise DriverError(f"actors {waiting} did not start within {cfg['startup_timeout_s']:g} s (Ray states {states})")
        return [self.endpoints[i] for i in range(len(self.actors))]

    def wait_endpoint(self, i, timeout, not_pid=None):
        """Actor i's endpoint once it answers; `not_pid`: the process that was killed, whose answer does not count."""
        ray = self.ray
        deadline = time.monotonic() + timeout
        last = "no answer"
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                state = self._state(i).get("State", "?")
                hint = ""
                if state in ("RESTARTING", "PENDING_CREATION"):
                    hint = f"; Ray is restarting it but found no node with {json.dumps(self.cfg['resources'])} and a CPU free (a node gone?)"
                raise DriverError(f"actor {i} did not answer within {timeout:g} s (Ray state {state}, {last}){hint}")
            try:
                ep = ray.get(self.actors[i].endpoint.remote(), timeout=left)
            except ray.exceptions.GetTimeoutError:
                continue
            except ray.exceptions.RayActorError as e:
                st = self._state(i)
                if st.get("State") == "DEAD":
                    why = " ".join(ANSI.sub("", str(e)).split())
                    raise DriverError(f"actor {i} is gone: Ray will not restart it (restarted {st.get('NumRestarts', 0)} times, max_restarts "
                                      f"{self.cfg['max_restarts']}); Ray says: {why[:400]}") from None
                last = _first_words(e)
                time.sleep(0.1)  # Ray is restarting it; ask again
                continue
            if not_pid is not None and ep["pid"] == not_pid:
                time.sleep(0.05)  # the call reached the old process before its kill landed
                continue
            self.endpoints[i] = ep
            return ep

    def command(self, line):
        try:
            c = json.loads(line)
            if not isinstance(c, dict):
                raise ValueError("not an object")
        except ValueError as e:
            return {"ok": False, "error": f"a command must be one JSON object per line ({e}): {line[:200]!r}"}, False
        op = c.get("op")
        if op == "shutdown":
            return None, True
        if op not in ("endpoint", "restart"):
            return {"ok": False, "error": f"unknown command op {op!r}: the driver knows endpoint, restart and shutdown"}, False
        i, t = c.get("actor"), c.get("timeout_s", 60.0)
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(self.actors):
            return {"ok": False, "error": f"`actor` must be an actor index 0..{len(self.actors) - 1}, not {i!r}"}, False
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not t > 0:
            return {"ok": False, "error": f"`timeout_s` must be a positive number of seconds, not {t!r}"}, False
        try:
            old = None
            if op == "restart":
                old = self.endpoints.get(i, {}).get("pid")
                self.ray.kill(self.actors[i], no_restart=False)
            return {"ok": True, "endpoint": self.wait_endpoint(i, float(t), not_pid=old)}, False
        except DriverError as e:
            return {"ok": False, "error": str(e)}, False
        except Exception as e:
            return {"ok": False, "error": f"actor {i}: {type(e).__name__}: {_first_words(e)}"}, False

    def shutdown(self):
        if self.ray is None:
            return
        for a in self.actors:
            try:
                self.ray.kill(a, no_restart=True)
            except Exception:
                pass
        # ray.kill only asks: wait (briefly) until the cluster records every actor dead, so "no actor of this run
        # remains" holds when the reply says ok.
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and any(self._state(i).get("State") not in (None, "DEAD") for i in range(len(self.actors))):
            time.sleep(0.1)
        try:
            self.ray.shutdown()
        except Exception:
            pass


def _resources(r):
    return "{" + ", ".join(f"{k}: {v:g}" for k, v in sorted(r.items()) if not k.startswith("node:") and k != "memory" and "object_store" not in k) + "}"


def main():
    # Ray wraps the actors' forwarded log lines in colour codes, which robofft would show verbatim in an error's tail.
    os.environ["RAY_COLOR_PREFIX"] = "0"
    # The protocol owns the real stdout; everything else that writes to fd 1 (Ray's log forwarding of the actors'
    # prints, LIBERO's messages) lands on stderr, so a reply line can never be interleaved with stray text.
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr

    def reply(obj):
        try:
            proto.write(json.dumps(obj) + "\n")
            proto.flush()
        except (BrokenPipeError, ValueError, OSError):
            pass  # robofft is gone; the cleanup still runs

    def on_signal(signum, _frame):
        raise Interrupted(signal.Signals(signum).name)

    def install_handlers():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    install_handlers()
    driver = None
    code = 0
    try:
        line = sys.stdin.readline()
        if not line.strip():
            raise DriverError("no configuration line on stdin")
        cfg = _config(line)
        driver = Driver(cfg, _secret(), reply)
        joined = driver.connect()
        install_handlers()  # again: ray.init puts its own crash handler (a stack dump) on SIGTERM
        reply({"progress": "joined", **joined})  # not the answer: robofft prints it and waits on
        reply({"ok": True, "actors": driver.start()})
        for line in sys.stdin:
            if not line.strip():
                continue
            out, stop = driver.command(line)
            if stop:
                driver.shutdown()
                driver = None
                reply({"ok": True})
                break
            reply(out)
    except DriverError as e:
        reply({"ok": False, "error": str(e)})
        code = 1
    except Interrupted:
        pass
    except Exception as e:  # a bug of the driver: say it in one line, still clean up
        reply({"ok": False, "error": f"the Ray driver failed: {type(e).__name__}: {_first_words(e)}"})
        code = 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if driver is not None:
            driver.shutdown()
    sys.exit(code)


if __name__ == "__main__":
    main()
