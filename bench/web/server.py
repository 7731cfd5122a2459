"""What both pages share: the bind and token policy, the token check, the change feed (server-sent
events) and running uvicorn in a thread of its own or in the foreground."""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import math
import secrets
import socket
import threading
import urllib.parse
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.errors import ExitCode

STATIC_DIR = Path(__file__).with_name("static")
TOKEN_COOKIE = "compass_bench_token"
DEFAULT_BIND = "127.0.0.1:8080"


class WebUnavailable(RuntimeError):
    """The web extra is not installed."""

    exit_code = ExitCode.USAGE


def require_web() -> None:
    """Starlette and uvicorn, or one line saying how to install them."""
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError:
        raise WebUnavailable("the browser pages need the web extra: pip install 'kmz-compass-bench[web]'") from None


@dataclass(frozen=True)
class Bind:
    host: str
    port: int

    @property
    def loopback(self) -> bool:
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def url(self, port: int | None = None) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port if port is None else port}/"


def parse_bind(text: str) -> Bind:
    """HOST:PORT ([v6]:PORT too); ValueError saying what would be right."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--bind {text!r}: expected HOST:PORT, e.g. {DEFAULT_BIND} (loopback) or 0.0.0.0:8080 "
                         f"(every interface, with a token)")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise ValueError(f"--bind {text!r}: {host!r} is not an IP address of this machine (or localhost)") \
                from None
    return Bind(host, int(port))


def token_for(bind: Bind, token: str | None) -> tuple[str | None, bool]:
    """The token to check (None: none, loopback only) and whether it was generated here."""
    if token is not None:
        if len(token) < 8 or not token.isprintable() or " " in token:
            raise ValueError("--token: at least 8 printable characters without spaces")
        return token, False
    if bind.loopback:
        return None, False
    return secrets.token_urlsafe(18), True


def listen(bind: Bind) -> socket.socket:
    """The listening socket (port 0: any free one); OSError as one line (in use, not this machine's)."""
    family = socket.AF_INET6 if ":" in bind.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((bind.host, bind.port))
    except OSError as exc:
        sock.close()
        raise OSError(f"--bind {bind.host}:{bind.port}: cannot listen there: {exc.strerror or exc}") from None
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


def token_middleware(app: Any, token: str | None) -> Any:
    """Every request carries the token (Bearer header, cookie, or ?token= which sets the cookie), else 401.

    POSTs must be JSON and, if the browser names an Origin, from this server: another site open
    in the same browser cannot press a fixture's buttons.
    """
    from starlette.requests import Request
    from starlette.responses import PlainTextResponse, RedirectResponse

    async def asgi(scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await app(scope, receive, send)
            return
        request = Request(scope)
        if token is not None:
            given = request.query_params.get("token")
            header = request.headers.get("authorization", "")
            offered = [header[7:]] if header.lower().startswith("bearer ") else []
            offered += [t for t in (given, request.cookies.get(TOKEN_COOKIE)) if t]
            if not any(hmac.compare_digest(t.encode(), token.encode()) for t in offered):
                await PlainTextResponse("this station page needs its token: open the address the server printed "
                                        "(it ends in ?token=...)\n", status_code=401)(scope, receive, send)
                return
            if given and request.method == "GET" and not request.url.path.startswith("/api/"):
                query = urllib.parse.urlencode([(k, v) for k, v in request.query_params.multi_items() if k != "token"])
                response = RedirectResponse(request.url.path + (f"?{query}" if query else ""), status_code=303)
                response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict")
                await response(scope, receive, send)
                return
        if request.method == "POST":
            origin = request.headers.get("origin")
            if origin and urllib.parse.urlsplit(origin).netloc != request.headers.get("host"):
                await PlainTextResponse("refused: a request from another site\n", status_code=403)(scope, receive,
                                                                                                     send)
                return
            if not request.headers.get("content-type", "").startswith("application/json"):
                await PlainTextResponse("refused: POST a JSON body\n", status_code=415)(scope, receive, send)
                return
        await app(scope, receive, send)

    return asgi


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinity made null (JSON has neither)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


class ChangeFeed:
    """Versioned topics written by worker threads, read by any number of event streams.

    A writer replaces a topic's whole value (a fixture's state, the history); each stream sends
    the topics that changed since it last looked, at most every ``coalesce_s``, so a burst of
    progress costs one message and a slow browser never makes a run wait.
    """

    def __init__(self, coalesce_s: float = 0.1) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, Any] = {}
        self._versions: dict[str, int] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wakers: set[asyncio.Event] = set()
        self.coalesce_s = coalesce_s
        self.closed = False

    def attach(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def put(self, topic: str, value: Any) -> None:
        text = json.dumps(json_safe(value), allow_nan=False)
        with self._lock:
            self._values[topic] = text
            self._versions[topic] = self._versions.get(topic, 0) + 1
        self._wake()

    def _wake(self) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        for waker in list(self._wakers):
            loop.call_soon_threadsafe(waker.set)

    def close(self) -> None:
        self.closed = True
        self._wake()

    def changed_since(self, seen: dict[str, int]) -> list[tuple[str, str]]:
        with self._lock:
            out = [(t, self._values[t]) for t, v in self._versions.items() if seen.get(t) != v]
            seen.update({t: self._versions[t] for t, _ in out})
        return out

    async def stream(self, hello: dict[str, Any], on_close: Callable[[], None] | None = None) -> AsyncIterator[str]:
        """The server-sent events of one browser: hello, every topic, then each change; a comment every 15 s."""
        waker = asyncio.Event()
        self._wakers.add(waker)
        seen: dict[str, int] = {}
        try:
            yield f"event: hello\ndata: {json.dumps(hello)}\n\n"
            while not self.closed:
                for topic, text in self.changed_since(seen):
                    yield f"event: {topic.split(':', 1)[0]}\ndata: {text}\n\n"
                waker.clear()
                try:
                    await asyncio.wait_for(waker.wait(), 15.0)
                except TimeoutError:
                    yield ": keep-alive\n\n"
                await asyncio.sleep(self.coalesce_s)
            for topic, text in self.changed_since(seen):  # closed: what changed last (the final verdicts), then the end
                yield f"event: {topic.split(':', 1)[0]}\ndata: {text}\n\n"
        finally:
            self._wakers.discard(waker)
            if on_close is not None:
                on_close()


def static_page(name: str, **values: str) -> str:
    """A page from static/ with its {{NAME}} placeholders filled (values HTML-escaped)."""
    import html
    text = (STATIC_DIR / name).read_text(encoding="utf-8")
    for key, value in values.items():
        text = text.replace("{{" + key + "}}", html.escape(value))
    return text


class ServerThread:
    """uvicorn serving ``app`` on an already listening socket, in a thread (tests, screenshots, capture --live)."""

    def __init__(self, app: Any, sock: socket.socket, graceful_s: int = 2) -> None:
        import uvicorn
        self.sock = sock
        self.port = int(sock.getsockname()[1])
        config = uvicorn.Config(app, log_level="warning", lifespan="on", timeout_graceful_shutdown=graceful_s)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, name="web", daemon=True)

    def start(self) -> ServerThread:
        self.thread.start()
        import time
        deadline = time.monotonic() + 20
        while not self.server.started and self.thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        if not self.server.started:
            raise RuntimeError("the web server did not start")
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_foreground(app: Any, sock: socket.socket) -> None:
    """uvicorn in this thread until Ctrl-C (its own signal handling: the app's shutdown runs)."""
    import uvicorn
    config = uvicorn.Config(app, log_level="warning", lifespan="on", timeout_graceful_shutdown=3)
    uvicorn.Server(config).run(sockets=[sock])
