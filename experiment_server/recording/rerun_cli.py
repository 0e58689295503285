"""The `rerun` command-line tool shipped inside rerun-sdk, with its usage analytics off, and the
viewers replay starts with it: the native viewer, and the web viewer with its gRPC server.

The viewer collects anonymous usage data unless told not to; comanip tells it not to
before it ever starts a viewer or CLI, unless COMANIP_RERUN_ANALYTICS=1 is set. The web
viewer (wasm, in the browser) does not read that setting: it posts its usage events to
rerun's server from the page. So comanip serves the page itself, in front of rerun's web
server, with a Content-Security-Policy that lets the page connect only to where it came from
and to the gRPC server holding the recordings (`WebViewer`).
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Callable

LOOPBACK = "127.0.0.1"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")  # rerun colours its log even into a file
START_TIMEOUT_S = 60.0  # a rerun process that has not opened its port by then is reported and stopped


def rerun_executable() -> str:
    local = Path(sys.executable).with_name("rerun")
    if local.exists():
        return str(local)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the `rerun` CLI (from rerun-sdk) is not installed")
    return found


def rerun_binary() -> str:
    """The rerun program itself. `rerun` on PATH is a Python wrapper that runs it as a child, so
    stopping the wrapper would leave a viewer or server running; replay starts the binary."""
    override = os.environ.get("RERUN_CLI_PATH")  # the wrapper's own override, honoured alike
    if override:
        return override
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).with_name("rerun")
        if binary.exists():
            return str(binary)
    return rerun_executable()


def ensure_analytics_disabled() -> None:
    if os.environ.get("COMANIP_RERUN_ANALYTICS") == "1":
        return
    exe = rerun_executable()
    try:
        out = subprocess.run([exe, "analytics", "config"], capture_output=True, text=True, timeout=30)
        enabled = json.loads(out.stdout).get("analytics_enabled", True) if out.returncode == 0 else True
    except (ValueError, OSError, subprocess.SubprocessError):
        enabled = True
    if enabled:
        try:
            subprocess.run([exe, "analytics", "disable"], capture_output=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            pass  # a rerun that cannot even be asked will not start a viewer either: that is reported there


def run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run `rerun ARGS...` (analytics off), capturing its output."""
    ensure_analytics_disabled()
    return subprocess.run([rerun_executable(), *args], capture_output=True, text=True, timeout=timeout)


class ViewerError(RuntimeError):
    """A viewer or server that did not start, with what it said."""


def free_port(host: str = LOOPBACK) -> int:
    """A port free on `host` now (the OS picks it; rerun is then told to listen there)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def ensure_free(host: str, port: int, what: str) -> None:
    """A port asked for must be free: else a client would find someone else's server there."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ViewerError(f"cannot serve {what} on {url_host(host)}:{port}: {exc.strerror or exc} "
                              "(another replay serving? port 0 picks a free one)") from exc


def connect_host(bind: str) -> str:
    """Where this machine reaches a server bound to `bind` (a wildcard bind is reached on loopback)."""
    return {"0.0.0.0": LOOPBACK, "::": "::1", "": LOOPBACK}.get(bind, bind)


def url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def grpc_url(host: str, port: int) -> str:
    return f"rerun+http://{url_host(host)}:{port}/proxy"


class RerunProcess:
    """One rerun program (viewer or server) started by replay, in its own process group, its log
    in a temporary file (read back when it fails)."""

    def __init__(self, what: str, args: list[str], *, env: dict[str, str] | None = None) -> None:
        self.what = what
        self._log = tempfile.NamedTemporaryFile(prefix="comanip-rerun-", suffix=".log", delete=False)
        environment = dict(os.environ if env is None else env)
        environment.setdefault("TELEMETRY_ENABLED", "false")
        self.started = time.monotonic()
        try:
            self.proc = subprocess.Popen([rerun_binary(), *args], stdin=subprocess.DEVNULL, stdout=self._log,
                                         stderr=subprocess.STDOUT, env=environment, start_new_session=True,
                                         preexec_fn=_end_with_parent if sys.platform.startswith("linux") else None)
        except OSError as exc:
            self._close_log()
            raise ViewerError(f"could not start {what}: {exc}") from exc

    @property
    def pid(self) -> int:
        return self.proc.pid

    def tail(self, lines: int = 6) -> str:
        """The last lines the process wrote (rerun's log), for an error message."""
        try:
            text = Path(self._log.name).read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        said = [_ANSI.sub("", ln).strip() for ln in text.splitlines()]
        said = [ln for ln in said if ln and " INFO " not in ln] or [ln for ln in said if ln]
        return "\n".join("    " + ln for ln in said[-lines:])

    def exited(self) -> int | None:
        return self.proc.poll()

    def wait_for_port(self, host: str, port: int, say: Callable[[str], None]) -> None:
        """Wait until the process accepts connections on host:port; it saying so every 5 s, and
        a process that exits or does not open the port within START_TIMEOUT_S is an error."""
        deadline = time.monotonic() + START_TIMEOUT_S
        next_note = time.monotonic() + 5.0
        while True:
            code = self.proc.poll()
            if code is not None:
                raise ViewerError(f"{self.what} exited at once (exit code {code}); it said:\n{self.tail()}")
            try:
                with socket.create_connection((host, port), timeout=0.5):
                    return
            except OSError:
                pass
            now = time.monotonic()
            if now > deadline:
                self.stop()
                raise ViewerError(f"{self.what} did not open {url_host(host)}:{port} within {START_TIMEOUT_S:.0f} s; "
                                  f"it said:\n{self.tail()}")
            if now > next_note:
                say(f"  still waiting for {self.what} to open {url_host(host)}:{port} ...")
                next_note = now + 5.0
            time.sleep(0.1)

    def stop(self) -> None:
        """Stop the process and its group (SIGTERM, then SIGKILL), and remove its log."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout=10)
        self._close_log()

    def _close_log(self) -> None:
        self._log.close()
        try:
            os.unlink(self._log.name)
        except OSError:
            pass


def _end_with_parent() -> None:
    """In the child before exec: SIGTERM when replay's process dies, even by SIGKILL, so that no
    server is left holding the recordings (Linux prctl PR_SET_PDEATHSIG)."""
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)


def display_problem() -> str | None:
    """Why no native viewer can open a window here, or None if one may (Linux needs X11 or Wayland)."""
    if not sys.platform.startswith("linux"):
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    return "there is no display here (neither DISPLAY nor WAYLAND_DISPLAY is set)"


class NativeViewer:
    """rerun's native viewer, listening on loopback for the recordings replay sends it."""

    def __init__(self, say: Callable[[str], None], *, port: int | None = None) -> None:
        ensure_analytics_disabled()
        self.port = port or free_port()
        self.url = grpc_url(LOOPBACK, self.port)
        # --hide-welcome-screen: the welcome screen would fetch rerun's examples from the internet
        self.process = RerunProcess("the rerun viewer", ["--bind", LOOPBACK, "--port", str(self.port),
                                                         "--hide-welcome-screen", "--expect-data-soon"])
        say(f"starting the rerun viewer (pid {self.process.pid}) ...")
        self.process.wait_for_port(LOOPBACK, self.port, say)

    def stop(self) -> None:
        self.process.stop()


def spawn_live_viewer(port: int) -> None:
    """The viewer `--live` streams to: one already listening on 127.0.0.1:`port` is used, else one is
    started there, detached (it stays open after the session). rr.spawn would listen on every
    interface and look for `rerun` on PATH only."""
    try:
        with socket.create_connection((LOOPBACK, port), timeout=1.0):
            return
    except OSError:
        pass
    ensure_analytics_disabled()
    try:
        proc = subprocess.Popen([rerun_binary(), "--bind", LOOPBACK, "--port", str(port), "--hide-welcome-screen",
                                 "--expect-data-soon"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
    except OSError as exc:
        raise ViewerError(f"could not start the rerun viewer: {exc}") from exc
    deadline = time.monotonic() + 10.0  # as rr.spawn does: the first messages find it listening
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ViewerError(f"the rerun viewer exited at once (exit code {proc.returncode}): no display?")
        try:
            with socket.create_connection((LOOPBACK, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)


def content_security_policy(grpc_origin: str) -> str:
    """What the served page may reach: itself and the recordings' gRPC server, nothing else
    (not rerun's usage-analytics endpoint, not the example manifests, not web fonts)."""
    return f"connect-src 'self' {grpc_origin}; font-src 'self' data:; style-src 'self' 'unsafe-inline'"


class WebViewer:
    """rerun's web viewer for a browser: rerun's gRPC server holding the recordings on
    `host:grpc_port`, rerun's web server on a private loopback port, and in front of it an HTTP
    server on `host:web_port` that adds the Content-Security-Policy (see the module docstring)."""

    def __init__(self, say: Callable[[str], None], *, host: str = LOOPBACK, web_port: int = 9090,
                 grpc_port: int = 9877, memory_limit: str = "1GiB") -> None:
        ensure_analytics_disabled()
        self.host = host
        if grpc_port:
            ensure_free(host, grpc_port, "the recordings (--grpc-port)")
        if web_port:
            ensure_free(host, web_port, "the viewer page (--web-port)")
        self.grpc_port = grpc_port or free_port(host)
        self.web_port = web_port or free_port(host)
        self.public_host = socket.gethostname() if host in ("0.0.0.0", "::") else host
        wildcard = host in ("0.0.0.0", "::")
        page_origin = f"http://*:{self.web_port}" if wildcard else f"http://{url_host(host)}:{self.web_port}"
        self.grpc_origin = f"http://*:{self.grpc_port}" if wildcard else f"http://{url_host(host)}:{self.grpc_port}"
        self.url = grpc_url(connect_host(host), self.grpc_port)  # where replay sends the recordings
        self._processes: list[RerunProcess] = []
        self._http: ThreadingHTTPServer | None = None
        try:
            grpc = RerunProcess("rerun's gRPC server", [
                "--serve-grpc", "--bind", host, "--port", str(self.grpc_port),
                "--server-memory-limit", memory_limit, "--cors-allow-origin", page_origin])
            self._processes.append(grpc)
            say(f"starting rerun's gRPC server (pid {grpc.pid}) on {url_host(host)}:{self.grpc_port} ...")
            grpc.wait_for_port(connect_host(host), self.grpc_port, say)
            assets_port, idle_grpc_port = free_port(), free_port()
            assets = RerunProcess("rerun's web server", [
                "--serve-web", "--bind", LOOPBACK, "--port", str(idle_grpc_port),
                "--web-viewer-port", str(assets_port), "--server-memory-limit", "16MiB"])
            self._processes.append(assets)
            assets.wait_for_port(LOOPBACK, assets_port, say)
            try:
                self._http = _page_server(host, self.web_port, f"http://{LOOPBACK}:{assets_port}",
                                          content_security_policy(self.grpc_origin))
            except OSError as exc:
                raise ViewerError(f"cannot serve the viewer page on {url_host(host)}:{self.web_port}: "
                                  f"{exc.strerror or exc} (another replay serving? port 0 picks a free one)") from exc
        except BaseException:
            self.stop()
            raise
        threading.Thread(target=self._http.serve_forever, name="web-viewer-page", daemon=True).start()

    @property
    def page_url(self) -> str:
        """The address to open in a browser: the viewer, told where the recordings are."""
        h = url_host(self.public_host)
        source = urllib.parse.quote(grpc_url(self.public_host, self.grpc_port), safe="")
        return f"http://{h}:{self.web_port}/?url={source}&hide_welcome_screen"

    def failed(self) -> str | None:
        """What went wrong, if a server has stopped."""
        for p in self._processes:
            code = p.exited()
            if code is not None:
                return f"{p.what} stopped (exit code {code}); it said:\n{p.tail()}"
        return None

    def stop(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
        for p in reversed(self._processes):
            p.stop()
        self._processes = []


def _page_server(host: str, port: int, upstream: str, csp: str) -> ThreadingHTTPServer:
    """An HTTP server passing GET/HEAD to rerun's web server at `upstream`, adding `csp`."""
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never through an http_proxy

    class Page(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the http.server hook
            self._pass(send_body=True)

        def do_HEAD(self) -> None:  # noqa: N802
            self._pass(send_body=False)

        def _pass(self, *, send_body: bool) -> None:
            request = urllib.request.Request(upstream + self.path, method="GET")
            try:
                response = opener.open(request, timeout=30)
            except urllib.error.HTTPError as exc:
                response = exc
            except OSError as exc:
                self.send_error(502, f"rerun's web server: {exc}")
                return
            with response:
                self.send_response(response.status)
                for name in ("Content-Type", "Content-Length", "Content-Encoding", "Cache-Control", "ETag",
                             "Last-Modified"):
                    value = response.headers.get(name)
                    if value is not None:
                        self.send_header(name, value)
                self.send_header("Content-Security-Policy", csp)
                self.end_headers()
                if send_body:
                    while chunk := response.read(1 << 16):
                        self.wfile.write(chunk)

        def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - quiet: no line per request
            return

    class Server(ThreadingHTTPServer):
        address_family = socket.AF_INET6 if ":" in host else socket.AF_INET
        daemon_threads = True

    return Server((host, port), Page)
