"""robofft's simulator protocol served over TCP, for simulator actors on other machines (the Ray backend).

The same protocol as the local worker processes (libero_bridge/src/protocol.rs and worker.rs): a frame is
`[u32 LE header length][JSON header][u32 LE blob length][blob]`; requests are `hello`, `call` and `exit`; a reply
carries the function's result as JSON and the byte arrays it returned under `_blob` as the blob. This file is the
Python copy of that frame code and of the worker's request loop; the Rust side stays the reference.

What TCP adds: a connection must first prove the per-run secret (an HMAC of a fresh nonce) before a single frame is
read, and a bad connection (wrong proof, corrupt frame) is closed with one logged line while the process, its loaded
module and the module's env slots serve the next connection as before.

Standard library and numpy only (numpy only if a result holds arrays), so ray_driver.py can ship this file's source to
actors on nodes that have the venv but not the repository.
"""

import hashlib
import hmac
import json
import math
import os
import socket
import struct
import sys
import threading
import time
import traceback
import types

MAX_FRAME = 64 * 1024 * 1024 * 3  # the same limit as protocol.rs: a corrupt length must not allocate gigabytes
BLOB_KEY = "_blob"
AUTH_GREETING = b"ROBOFFT-SIM-1"
AUTH_CONTEXT = b"robofft-sim-auth"
AUTH_NONCE_BYTES = 32
AUTH_TIMEOUT_S = 10.0
AUTH_OK = b"OK"
_I64 = (-(2**63), 2**63 - 1)
_U64_MAX = 2**64 - 1


class CorruptFrame(Exception):
    """The peer sent something that is not a frame of this protocol: the connection is closed, nothing else."""


class PeerClosed(Exception):
    """The peer closed the connection in the middle of a frame."""


# ---- frames --------------------------------------------------------------------------------------------------

def _read_exact(stream, n, what):
    buf = stream.read(n)
    if buf is None or len(buf) < n:
        raise PeerClosed(f"the connection ended while reading the {what} ({0 if not buf else len(buf)} of {n} bytes)")
    return buf


def _read_len(stream, what, first=None):
    b = first + _read_exact(stream, 3, f"{what} length") if first is not None else _read_exact(stream, 4, f"{what} length")
    n = struct.unpack("<I", b)[0]
    if n > MAX_FRAME:
        raise CorruptFrame(f"corrupt frame: {what} of {n} bytes (the limit is {MAX_FRAME})")
    return n


def read_frame(stream):
    """One frame from a binary stream as (header dict, blob bytes); None on a clean end before a frame starts."""
    first = stream.read(1)
    if not first:
        return None
    n = _read_len(stream, "header", first)
    raw = _read_exact(stream, n, "header")
    try:
        header = json.loads(raw.decode("utf-8"), parse_int=_parse_int, parse_constant=_no_constant)
    except (UnicodeDecodeError, ValueError) as e:
        raise CorruptFrame(f"bad frame header ({e}): {raw[:200]!r}") from None
    if not isinstance(header, dict):
        raise CorruptFrame(f"bad frame header: a JSON {type(header).__name__}, not an object")
    m = _read_len(stream, "blob")
    return header, _read_exact(stream, m, "blob")


def frame_bytes(header, blob=b""):
    # One buffer, sent with one sendall: the header and blob lengths never go out as separate tiny TCP segments.
    h = json.dumps(header, allow_nan=False, separators=(",", ":")).encode("utf-8")
    if len(h) > MAX_FRAME or len(blob) > MAX_FRAME:
        raise ValueError(f"a frame over the protocol's limit of {MAX_FRAME} bytes (header {len(h)}, blob {len(blob)})")
    return b"".join((struct.pack("<I", len(h)), h, struct.pack("<I", len(blob)), blob))


def write_frame(sock, header, blob=b""):
    sock.sendall(frame_bytes(header, blob))


def _no_constant(name):
    raise ValueError(f"{name} is not JSON")  # Python's json would read NaN/Infinity; serde_json does not


def _parse_int(s):
    # The Rust worker reads a JSON integer as u64 or i64 and any other number as a float; so does this.
    i = int(s)
    return i if _I64[0] <= i <= _U64_MAX else float(s)


# ---- JSON values out -----------------------------------------------------------------------------------------

def to_json(x):
    """A function's result as plain JSON values, by the Rust worker's rules: floats exactly (json.dumps writes their
    repr, which reads back to the same double), numpy scalars and arrays through tolist(), no NaN or infinity."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, int):
        if not _I64[0] <= x <= _U64_MAX:
            raise TypeError(f"an integer {x} outside 64 bits cannot cross the protocol")
        return int(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            raise TypeError(f"a non-finite float {x} cannot cross the protocol")
        return float(x)
    if isinstance(x, dict):
        return {str(k): to_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_json(v) for v in x]
    if hasattr(x, "tolist"):
        return to_json(x.tolist())
    raise TypeError(f"a {type(x).__name__} cannot cross the protocol (use JSON-like values; byte arrays go under `{BLOB_KEY}`)")


def result_reply(result):
    """(reply header, blob) for a function's result: the `_blob` list of a dict result becomes the blob."""
    if isinstance(result, dict) and BLOB_KEY in result:
        parts, arrays = [], []
        items = result[BLOB_KEY]
        if not isinstance(items, (list, tuple)):
            raise TypeError(f"`{BLOB_KEY}` must be a list of byte arrays, not a {type(items).__name__}")
        for a in items:
            if isinstance(a, (bytes, bytearray)):
                arrays.append([len(a)])
                parts.append(bytes(a))
            elif getattr(a, "dtype", None) is not None and str(a.dtype) == "uint8":
                arrays.append([int(d) for d in a.shape])
                parts.append(a.tobytes())  # C order, whatever the array's own layout
            else:
                raise TypeError(f"`{BLOB_KEY}` holds a {type(a).__name__} {getattr(a, 'dtype', '')}: only bytes and uint8 arrays travel as the blob")
        rest = {k: v for k, v in result.items() if k != BLOB_KEY}
        return {"ok": True, "error": None, "value": to_json(rest), "arrays": arrays}, b"".join(parts)
    return {"ok": True, "error": None, "value": to_json(result), "arrays": []}, b""


def error_reply(msg):
    return {"ok": False, "error": msg, "value": None, "arrays": []}


def python_error(e):
    tb = "".join(traceback.format_tb(e.__traceback__))
    return f"{type(e).__name__}: {e}\n" + (f"Traceback (most recent call last):\n{tb}" if tb else "")


# ---- requests in ---------------------------------------------------------------------------------------------

def parse_request(h):
    """A request header checked as serde would read it into protocol.rs's Request; anything else is corrupt."""
    op = h.get("op")
    if op == "hello":
        module, source, sys_path, site = h.get("module"), h.get("source"), h.get("sys_path"), h.get("site")
        if not isinstance(module, str) or not module:
            raise CorruptFrame("corrupt frame: a hello without a module name")
        if source is not None and not isinstance(source, str):
            raise CorruptFrame("corrupt frame: a hello whose source is not a string")
        if not isinstance(sys_path, list) or not all(isinstance(p, str) for p in sys_path):
            raise CorruptFrame("corrupt frame: a hello whose sys_path is not a list of strings")
        if site is not None and not isinstance(site, str):
            raise CorruptFrame("corrupt frame: a hello whose site is not a string")
        return ("hello", module, source, sys_path, site)
    if op == "call":
        method, args = h.get("method"), h.get("args")
        if not isinstance(method, str) or not isinstance(args, list):
            raise CorruptFrame("corrupt frame: a call needs a method name and a list of args")
        return ("call", method, args)
    if op == "exit":
        return ("exit",)
    raise CorruptFrame(f"corrupt frame: unknown op {op!r}")


# ---- the module, once per process ----------------------------------------------------------------------------

class ModuleHost:
    """The simulator module of this process and the lock that serialises calls into it.

    One module per process, loaded by the first hello that succeeds, kept across connections: a reconnect after a
    dropped connection finds the module (and its env slots) as it left them. Calls from several connections never
    run at once (simulators such as robosuite are not thread-safe), as in a worker process that reads one pipe."""

    def __init__(self):
        self.lock = threading.Lock()
        self.module = None
        self.name = None
        self.source_digest = None

    def hello(self, name, source, sys_path, site):
        """The hello reply's versions dict, or raises with the reason."""
        digest = hashlib.sha256(source.encode("utf-8")).hexdigest() if source is not None else None
        with self.lock:
            if self.module is None:
                if site:
                    import site as site_mod

                    site_mod.addsitedir(site)
                for k, p in enumerate(sys_path):
                    sys.path.insert(k, p)
                if source is not None:
                    m = types.ModuleType(name)
                    m.__file__ = f"{name}.py"
                    # Registered before exec, as an import would, so the module's own dataclasses/pickling resolve.
                    sys.modules[name] = m
                    try:
                        exec(compile(source, f"{name}.py", "exec"), m.__dict__)
                    except BaseException:
                        del sys.modules[name]
                        raise
                else:
                    import importlib

                    m = importlib.import_module(name)
                self.module, self.name, self.source_digest = m, name, digest
            elif name != self.name or digest != self.source_digest:
                what = "module" if name != self.name else "source of the module"
                raise RuntimeError(f"this simulator server already serves `{self.name}`; a session asked for a different {what} `{name}`")
            versions = self.module.versions() if hasattr(self.module, "versions") else {}
            v = to_json(versions)
            if not isinstance(v, dict):
                v = {"versions": v}
            vi = sys.version_info
            v["python"] = f"{vi.major}.{vi.minor}.{vi.micro}"
            return v

    def call(self, method, args):
        with self.lock:
            f = getattr(self.module, method)
            return result_reply(f(*args))


# ---- authentication ------------------------------------------------------------------------------------------

def auth_proof(secret, nonce):
    return hmac.new(secret, AUTH_CONTEXT + nonce, hashlib.sha256).digest()


def _recv_exact_by(sock, n, deadline):
    buf = b""
    while len(buf) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"no answer within {AUTH_TIMEOUT_S:g} s ({len(buf)} of {n} bytes)")
        sock.settimeout(left)
        try:
            chunk = sock.recv(n - len(buf))
        except socket.timeout:
            raise TimeoutError(f"no answer within {AUTH_TIMEOUT_S:g} s ({len(buf)} of {n} bytes)") from None
        if not chunk:
            raise PeerClosed(f"the peer closed the connection after {len(buf)} of {n} bytes of its proof")
        buf += chunk
    return buf


def server_auth(sock, secret):
    """The server's side of the challenge; raises with the reason when the peer does not prove the secret."""
    nonce = os.urandom(AUTH_NONCE_BYTES)
    deadline = time.monotonic() + AUTH_TIMEOUT_S
    sock.settimeout(AUTH_TIMEOUT_S)
    sock.sendall(AUTH_GREETING + nonce)
    proof = _recv_exact_by(sock, hashlib.sha256().digest_size, deadline)
    if not hmac.compare_digest(proof, auth_proof(secret, nonce)):
        raise PermissionError("wrong proof of the run's secret (HMAC mismatch)")
    sock.sendall(AUTH_OK)
    sock.settimeout(None)


def client_auth(sock, secret, timeout=AUTH_TIMEOUT_S):
    """The client's side (tests, tools): answers the challenge; raises if the server does not accept."""
    deadline = time.monotonic() + timeout
    greeting = _recv_exact_by(sock, len(AUTH_GREETING) + AUTH_NONCE_BYTES, deadline)
    if not greeting.startswith(AUTH_GREETING):
        raise ConnectionError(f"not a robofft simulator server (greeting {greeting[:len(AUTH_GREETING)]!r})")
    sock.sendall(auth_proof(secret, greeting[len(AUTH_GREETING):]))
    ok = _recv_exact_by(sock, len(AUTH_OK), deadline)
    if ok != AUTH_OK:
        raise ConnectionError(f"the server did not accept the proof (answered {ok!r})")
    sock.settimeout(None)


# ---- the server ----------------------------------------------------------------------------------------------

_ALL_INTERFACES = ("", "0.0.0.0", "::")


class SimServer:
    """Listens on `host` (an ephemeral port), authenticates each connection and serves it in its own thread."""

    def __init__(self, host, secret, host_module=None, allow_all_interfaces=False, log=None):
        if host in _ALL_INTERFACES and not allow_all_interfaces:
            raise ValueError(f"refusing to listen on all interfaces ({host!r}) unless asked explicitly; give the node's cluster address")
        if not isinstance(secret, (bytes, bytearray)) or len(secret) < 16:
            raise ValueError("the run's secret must be at least 16 bytes")
        self.secret = bytes(secret)
        self.modules = host_module or ModuleHost()
        self.log = log or (lambda line: print(f"[sim_server pid {os.getpid()}] {line}", file=sys.stderr, flush=True))
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        if host == "::":
            # Every interface means IPv4 too: the actor is advertised at its node's (often IPv4) cluster address,
            # whatever net.ipv6.bindv6only says.
            self.sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
        self.sock.bind((host, 0))
        self.sock.listen(64)
        self.host, self.port = self.sock.getsockname()[:2]
        self.connections = 0
        threading.Thread(target=self._accept_loop, name="sim-server-accept", daemon=True).start()

    def _accept_loop(self):
        while True:
            try:
                conn, peer = self.sock.accept()
            except OSError:
                return  # the listening socket was closed
            self.connections += 1
            threading.Thread(target=self._serve, args=(conn, peer), name=f"sim-conn-{self.connections}", daemon=True).start()

    def close(self):
        try:
            self.sock.close()
        except OSError:
            pass

    def _serve(self, conn, peer):
        who = f"{peer[0]}:{peer[1]}"
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                server_auth(conn, self.secret)
            except (PermissionError, TimeoutError, PeerClosed, OSError) as e:
                self.log(f"closed the connection from {who} before any frame: {e}")
                return
            reason = self._session(conn)
            if reason:
                self.log(f"closed the connection from {who}: {reason}")
        except Exception as e:  # a bug here must cost this connection only, never the server
            self.log(f"closed the connection from {who} after an internal error: {python_error(e)}")
        finally:
            conn.close()

    def _session(self, conn):
        """Serves one authenticated connection; returns why it was closed abnormally, or None."""
        stream = conn.makefile("rb", buffering=1 << 16)
        hello_error = None  # a failed hello answers every later request of this session the same way
        greeted = False
        while True:
            try:
                frame = read_frame(stream)
                if frame is None:
                    return None
                req = parse_request(frame[0])
            except CorruptFrame as e:
                return str(e)
            except PeerClosed as e:
                return str(e)
            op = req[0]
            if op == "exit":
                return None
            if hello_error is not None:
                write_frame(conn, error_reply(hello_error))
                continue
            if not greeted:
                if op != "hello":
                    write_frame(conn, error_reply("the first request to a simulator worker must be its handshake"))
                    return "the first request was not a handshake"
                greeted = True
                try:
                    write_frame(conn, {"ok": True, "error": None, "value": self.modules.hello(*req[1:]), "arrays": []})
                except Exception as e:
                    hello_error = f"the worker could not load its Python module `{req[1]}`: {python_error(e)}"
                    write_frame(conn, error_reply(hello_error))
                continue
            if op == "hello":
                write_frame(conn, error_reply("a second handshake: this worker already serves a module"))
                continue
            try:
                header, blob = self.modules.call(req[1], req[2])
                data = frame_bytes(header, blob)
            except Exception as e:
                data = frame_bytes(error_reply(python_error(e)))
            conn.sendall(data)


class Client:
    """A minimal client of a SimServer (tests and tools; robofft's own client is the Rust pool)."""

    def __init__(self, host, port, secret, timeout=60.0):
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client_auth(self.sock, secret)
        self.sock.settimeout(timeout)
        self.stream = self.sock.makefile("rb", buffering=1 << 16)

    def request(self, header, blob=b""):
        write_frame(self.sock, header, blob)
        frame = read_frame(self.stream)
        if frame is None:
            raise ConnectionError("the server closed the connection instead of replying")
        return frame

    def hello(self, module, source=None, sys_path=(), site=None):
        return self.request({"op": "hello", "module": module, "source": source, "sys_path": list(sys_path), "site": site})

    def call(self, method, *args):
        return self.request({"op": "call", "method": method, "args": list(args)})

    def close(self):
        try:
            write_frame(self.sock, {"op": "exit"})
        except OSError:
            pass
        self.sock.close()
