"""robofft's Ray driver: places simulator actors on a Ray cluster and tells robofft where they listen.

robofft starts this file with the simulator venv's interpreter (`<venv>/bin/python ray_driver.py`), the run's
secret in ROBOFFT_SIM_SECRET (hex), and one JSON line on stdin:
    {"address", "actors", "resources", "max_restarts", "host": "node"|"loopback"|IP, "env", "venv", "namespace",
     "startup_timeout_s"}  (and optionally "sim_server_source", the text of sim_server.py, when this file is run
     through `python -c` and has no directory of its own)
It answers ONE JSON line: {"ok": true, "actors": [{"actor", "host", "port", "pid", "node_ip", "node_id"}, ...]} or
{"ok": false, "error": ...} (then exits 1), and then one JSON reply line per command line:
    {"op": "endpoint", "actor": i, "timeout_s": T}   wait until actor i answers (Ray restarts a dead one)
    {"op": "restart", "actor": i, "timeout_s": T}    kill a hung actor i so Ray restarts it, then as endpoint
    {"op": "shutdown"}                               kill every actor, leave the cluster, exit 0
End of stdin, SIGTERM and SIGINT shut down the same way: robofft gone means no actor of this run stays.

Ray does placement, restarts and lifecycle only: each actor runs a sim_server (the frame protocol over TCP, behind an
HMAC challenge) that robofft drives directly, so observations never pass through Ray's object store. The driver
sends sim_server.py's source to the actors, so a simulator node needs the venv (scripts/setup_libero.sh) and Ray
started from it, not a copy of the repository.
"""

import ipaddress
import json
import logging
import os
import re
import signal
import socket
import sys
import threading
import time

# The class name is what `ray list actors` and the cluster's actor table show for this run's actors.
# Markers that let the driver pick an actor's own explanation out of Ray's error text (which wraps it in a traceback).
INIT_MARK = "ROBOFFT-ACTOR-INIT:"
ANSI = re.compile(r"\x1b\[[0-9;]*m")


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
        "sim_server_source": c.get("sim_server_source"),
    }
    if out["actors"] < 1:
        raise DriverError(f"`actors` must be at least 1, not {out['actors']}")
    if out["max_restarts"] < -1:
        raise DriverError(f"`max_restarts` must be -1 (unlimited) or more, not {out['max_restarts']}")
    if not out["startup_timeout_s"] > 0:
        raise DriverError(f"`startup_timeout_s` must be positive, not {out['startup_timeout_s']}")
    for k, v in out["resources"].items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
            raise DriverError(f"resource `{k}` must be a non-negative number, not {v!r}")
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

    def __init__(self, index, server_source, host, env, venv, secret_hex):
        import importlib.util
        import types

        import ray

        node_ip = ray.util.get_node_ip_address()
        if not os.path.isdir(venv):
            raise RuntimeError(f"{INIT_MARK} node {node_ip} has no simulator venv at {venv}; run scripts/setup_libero.sh on that node "
                               f"(with ROBOFFT_LIBERO_VENV={venv}) and start Ray there from that venv")
        if os.path.realpath(sys.prefix) != os.path.realpath(venv):
            raise RuntimeError(f"{INIT_MARK} node {node_ip} runs its Ray workers in {sys.prefix}, not in the simulator venv {venv}; "
                               f"run scripts/setup_libero.sh on that node and start Ray there with {venv}/bin/ray")
        if importlib.util.find_spec("libero") is None:
            raise RuntimeError(f"{INIT_MARK} node {node_ip}: `libero` is not installed in {venv}; run scripts/setup_libero.sh on that node")
        os.environ.update(env)
        server = types.ModuleType("robofft_sim_server")
        exec(compile(server_source, "sim_server.py", "exec"), server.__dict__)
        bind = {"node": node_ip, "loopback": "127.0.0.1"}.get(host, host)
        try:
            self.server = server.SimServer(bind, bytes.fromhex(secret_hex), allow_all_interfaces=host not in ("node", "loopback"))
        except OSError as e:
            raise RuntimeError(f"{INIT_MARK} node {node_ip}: cannot listen on {bind}: {e}") from None
        self.info = {"actor": index, "host": self.server.host, "port": self.server.port, "pid": os.getpid(), "node_ip": node_ip,
                     "node_id": ray.get_runtime_context().get_node_id()}

    def endpoint(self):
        return self.info

    def ping(self):
        return os.getpid()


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
        # ray.init retries an address where nothing answers for minutes; a plain TCP probe of the GCS port says so
        # at once, and a watchdog bounds the rest of the connection by the startup timeout.
        host, sep, port = addr.rpartition(":")
        if sep and port.isdigit() and "://" not in addr:
            try:
                socket.create_connection((host.strip("[]"), int(port)), timeout=min(wait, 10.0)).close()
            except OSError as e:
                raise DriverError(f"cannot connect to the Ray cluster at {addr}: {e.strerror or e} (is `ray start --head` running there?)") from None

        def too_slow():
            self.reply({"ok": False, "error": f"cannot connect to the Ray cluster at {addr}: ray.init did not finish within {wait:g} s"})
            os._exit(1)

        watchdog = threading.Timer(wait, too_slow)
        watchdog.daemon = True
        watchdog.start()
        try:
            ray.init(address=self.cfg["address"], namespace=self.cfg["namespace"], logging_level=logging.WARNING, log_to_driver=True)
        except Exception as e:
            raise DriverError(f"cannot connect to the Ray cluster at {addr}: {_first_words(e)}") from None
        finally:
            watchdog.cancel()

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
            a = cls.options(**opts).remote(i, source, cfg["host"], cfg["env"], cfg["venv"], self.secret_hex)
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
        driver.connect()
        install_handlers()  # again: ray.init puts its own crash handler (a stack dump) on SIGTERM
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
