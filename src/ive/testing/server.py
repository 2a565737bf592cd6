"""`FakeOpenAIServer`: an OpenAI-compatible chat-completions server on 127.0.0.1 for tests.

It answers ``POST /v1/chat/completions`` from a script (texts, `Reply` objects, or a callable of
the request body), records every request body, and can fail the ways real servers do: HTTP 500,
429 with ``Retry-After``, a hang, a body that is not JSON or has no ``choices``, empty or null
content, a huge reply, a reply naming objects that do not exist; and the ways hostile ones do: a
reply trickled one byte at a time (`Reply.drip`), a body of many megabytes (`Reply.flood`), a small
gzip body that inflates to a huge one (`Reply.gzip_bomb`), a completion of the wrong shape
(`Reply.reshaped`, catalogued in `WRONG_SHAPES`). It binds an ephemeral loopback
port and serves from a thread; use it as a context manager. It knows nothing of the agent or the
backends (``ive.models.OpenAIChatModel`` is what tests point at it).
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

HOST = "127.0.0.1"

MISSING: Any = type("Missing", (), {"__repr__": lambda self: "MISSING"})()
"""A `Reply.reshaped` value that removes the field instead of setting it."""

_PIECE = 64 * 1024
"""How much of a `Reply.flood` or `Reply.gzip_bomb` body is made and written at a time."""
_FILL = "<ive-fill>"


@dataclass(frozen=True)
class Reply:
    """One scripted answer of `FakeOpenAIServer`; the class methods build its failure modes.

    Attributes:
        text: the assistant message's content; None sends ``"content": null``.
        status: the HTTP status; a status other than 200 without a `body` sends an OpenAI-style
            ``{"error": {"message": text, "type": ...}}``.
        body: a body to send instead of a chat completion (bytes as they are, else JSON-encoded).
        headers: extra response headers (``retry-after``...).
        delay_s: seconds to wait before answering (cut short when the server closes).
        hang: never answer; the connection stays open until the client gives up or the server closes.
        model: the completion's ``model`` (default: the server's, else the request's).
        prompt_tokens, completion_tokens: the ``usage`` (default: the server's).
        finish_reason: the choice's ``finish_reason``.
        drip_s: send the answer one byte every `drip_s` seconds (0: at once), for at most `drip_for_s`
            seconds, then the rest at once; `drip_headers`: the status line and headers trickle too.
        content_bytes: a content of this many bytes of filler instead of `text`, made and written a
            piece at a time (the server never holds it whole).
        encoding: ``"gzip"`` compresses a `content_bytes` body as it is written, and says so in
            ``Content-Encoding``; ``"identity"`` sends it as it is; either way with no length, so the body
            ends when the connection closes.
        reshape: ``(dotted path, value)`` pairs set on the completion's JSON before it is sent
            (``"choices.0.message"``; the value `MISSING` removes the field).
    """

    text: str | None = ""
    status: int = 200
    body: bytes | Mapping[str, Any] | None = None
    headers: Mapping[str, str] = field(default_factory=dict)
    delay_s: float = 0.0
    hang: bool = False
    model: str | None = None
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    finish_reason: str = "stop"
    drip_s: float = 0.0
    drip_for_s: float = 60.0
    drip_headers: bool = False
    content_bytes: int = 0
    encoding: str | None = None
    reshape: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def error(cls, status: int = 500, message: str = "server overloaded", kind: str = "server_error") -> Reply:
        """An HTTP error with an OpenAI-style error body (500 and other 5xx are retried by clients)."""
        return cls(body={"error": {"message": message, "type": kind}}, status=status)

    @classmethod
    def rate_limited(cls, retry_after: float | str | None = 0, message: str = "rate limited") -> Reply:
        """HTTP 429, with a ``Retry-After`` of `retry_after` seconds (None: no such header)."""
        headers = {} if retry_after is None else {"retry-after": str(retry_after)}
        return cls(body={"error": {"message": message, "type": "rate_limit"}}, status=429, headers=headers)

    @classmethod
    def hanging(cls) -> Reply:
        """No answer at all, until the client's timeout (or the server's close) ends the request."""
        return cls(hang=True)

    @classmethod
    def not_json(cls, body: bytes = b'{"choices": [') -> Reply:
        """A 200 whose body is not JSON (a truncated chat completion by default)."""
        return cls(body=body)

    @classmethod
    def no_choices(cls) -> Reply:
        """A 200 with JSON that is no chat completion (a model list: what a wrong base URL gives)."""
        return cls(body=b'{"object": "list", "data": []}')

    @classmethod
    def empty(cls) -> Reply:
        """A chat completion whose content is the empty string."""
        return cls(text="")

    @classmethod
    def null(cls) -> Reply:
        """A chat completion whose content is null."""
        return cls(text=None)

    @classmethod
    def huge(cls, size: int = 200_000, line: str = "The scene holds many objects on a table.\n") -> Reply:
        """A chat completion of exactly `size` characters (`line` repeated), with ``finish_reason`` length."""
        text = (line * (size // len(line) + 1))[:size]
        return cls(text=text, finish_reason="length")

    @classmethod
    def drip(cls, every_s: float = 0.5, text: str = "a reply, slowly", *, headers: bool = False,
             for_s: float = 60.0) -> Reply:  # fmt: skip
        """A chat completion sent one byte every `every_s` seconds, its status line and headers too when
        `headers`; after `for_s` seconds the rest comes at once, so a client that only bounds each read
        finishes late (and a test can tell it from one that bounds the whole request)."""
        return cls(text=text, drip_s=every_s, drip_for_s=for_s, drip_headers=headers)

    @classmethod
    def flood(cls, size: int = 20_000_000, *, declared: bool = True) -> Reply:
        """A chat completion whose content is `size` bytes, written 64 KiB at a time, its length declared
        up front (or, not `declared`, a body that ends when the connection closes); what a server that
        ignores ``max_tokens``, or a wrong URL serving a file, sends."""
        return cls(content_bytes=size, finish_reason="length", encoding=None if declared else "identity")

    @classmethod
    def gzip_bomb(cls, size: int = 100_000_000) -> Reply:
        """A chat completion whose content is `size` bytes that gzip squeezes about a thousandfold
        (100 MB in about 100 KB), sent with ``Content-Encoding: gzip`` and no length: the body ends when
        the connection closes."""
        return cls(content_bytes=size, encoding="gzip", finish_reason="length")

    @classmethod
    def reshaped(cls, changes: Mapping[str, Any], text: str = "a reply") -> Reply:
        """A chat completion with the fields at `changes`' dotted paths set to their values (`MISSING`
        removes one): ``Reply.reshaped({"choices.0.message": [1, 2], "usage.prompt_tokens": 1e300})``."""
        return cls(text=text, reshape=tuple(changes.items()))

    @classmethod
    def ghost_objects(cls, ghosts: Sequence[str] = ("purple dragon", "silver key")) -> Reply:
        """An Explorer reply in the paper's format whose graph and skills name objects that do not exist."""
        a, b = ghosts[0], ghosts[-1]
        text = (
            "<start_scratch_pad>\nThe dragon has never held the key.\n<end_scratch_pad>\n"
            f"<start_desired_scene_graph>\nNodes: {', '.join(ghosts)}\nRelations: <{a}, Stacked On, {b}>\n"
            "<end_desired_scene_graph>\n"
            f"<start_action_sequence>\nmove({a}, Stacked On, {b})\n<end_action_sequence>"
        )
        return cls(text=text)


WRONG_SHAPES: dict[str, Reply] = {
    "message-list": Reply.reshaped({"choices.0.message": ["assistant", "a reply"]}),
    "message-number": Reply.reshaped({"choices.0.message": 42}),
    "message-missing": Reply.reshaped({"choices.0.message": MISSING}),
    "content-object": Reply.reshaped({"choices.0.message.content": {"text": "a reply"}}),
    "content-number": Reply.reshaped({"choices.0.message.content": 7}),
    "choices-object": Reply.reshaped({"choices": {"0": {"message": {"content": "a reply"}}}}),
    "choice-string": Reply.reshaped({"choices": ["a reply"]}),
    "finish-reason-number": Reply.reshaped({"choices.0.finish_reason": 1}),
    "model-object": Reply.reshaped({"model": {"id": "m"}}),
    "usage-list": Reply.reshaped({"usage": [11, 3]}),
    "usage-negative": Reply.reshaped({"usage.prompt_tokens": -5}),
    "usage-float": Reply.reshaped({"usage.completion_tokens": 2.5}),
    "usage-string": Reply.reshaped({"usage.prompt_tokens": "11"}),
    "usage-1e300": Reply.reshaped({"usage.prompt_tokens": 1e300}),
    "usage-huge-int": Reply.reshaped({"usage.completion_tokens": 10**30}),
    "usage-boolean": Reply.reshaped({"usage.prompt_tokens": True}),
    "cached-tokens-negative": Reply.reshaped({"usage.prompt_tokens_details": {"cached_tokens": -1}}),
}
"""Chat completions of the wrong shape, by name: each is a failed call for a client, never a traceback
(`Reply.reshaped` makes more)."""

ODD_BUT_USABLE: dict[str, Reply] = {
    "extra-fields": Reply.reshaped(
        {
            "system_fingerprint": "fp_0",
            "service_tier": "default",
            "choices.0.logprobs": None,
            "choices.0.message.reasoning_content": "thinking...",
            "choices.0.message.tool_calls": [],
            "usage.completion_tokens_details": {"reasoning_tokens": 0},
            "x_vendor": {"queue_ms": 3},
        }
    ),
    "usage-missing": Reply.reshaped({"usage": MISSING}),
    "usage-null": Reply.reshaped({"usage": None}),
    "model-missing": Reply.reshaped({"model": MISSING}),
    "finish-reason-missing": Reply.reshaped({"choices.0.finish_reason": MISSING}),
    "content-missing": Reply.reshaped({"choices.0.message.content": MISSING}),
    "content-text-parts": Reply.reshaped({"choices.0.message.content": [{"type": "text", "text": "a reply"}]}),
}
"""Chat completions that are unusual but well-formed, by name: a client keeps working on each (a missing
usage counts no tokens; a missing content is an empty reply)."""


Answer = str | Reply | Callable[[dict], "str | Reply"]
"""A scripted answer: a text (a chat completion with that content), a `Reply`, or a callable of the
request body (the parsed JSON) returning either."""


def free_port(host: str = HOST) -> int:
    """A TCP port nobody listens on at the moment (bound and released; another process may take it)."""
    with socket.socket() as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def refuses_connections(port: int, host: str = HOST) -> bool:
    """Whether nothing accepts a TCP connection at `host`:`port` (a server that is gone)."""
    with socket.socket() as probe:
        probe.settimeout(2.0)
        return probe.connect_ex((host, port)) != 0


class FakeOpenAIServer:
    """An OpenAI-compatible chat-completions server on 127.0.0.1, answering from a script.

    Args:
        replies: answers for the first requests, in order (each an `Answer`); or one callable of
            the request body, which then answers every request.
        default: the answer once `replies` are used up; None repeats the last answer given (and,
            before any, fails the request with HTTP 400 "nothing scripted").
        model: the ``model`` of every completion (default: the one the request names).
        usage: (prompt_tokens, completion_tokens) of every completion, unless a `Reply` says otherwise.
        keep_alive: speak HTTP/1.1 and keep connections open between requests, as real servers do
            (default: HTTP/1.0, a connection per request); ``peers`` says which connection each came on.

    Use::

        with FakeOpenAIServer(["first", Reply.error(500)], default="ok") as server:
            model = OpenAIChatModel("m", base_url=server.url, max_retries=1, backoff_s=0)
            ...
            server.bodies  # every request body, parsed (``headers`` their headers)

    A callable answer that raises fails its request with HTTP 400 and leaves the exception in
    ``errors``. ``script(...)`` replaces the queue while it runs; ``GET /v1/models`` lists one model, so
    readiness probes work too. `close()` ends hanging and delayed requests and frees the port.
    """

    def __init__(
        self,
        replies: Iterable[Answer] | Callable[[dict], str | Reply] = (),
        *,
        default: Answer | None = None,
        model: str | None = None,
        usage: tuple[int, int] = (11, 3),
        keep_alive: bool = False,
    ) -> None:
        self.bodies: list[dict] = []
        self.headers: list[dict[str, str]] = []
        self.peers: list[tuple[str, int]] = []
        self.keep_alive = keep_alive
        self.errors: list[Exception] = []
        self.model = model
        self.usage = usage
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._queue: deque[Answer] = deque()
        self._last: Answer | None = None
        self.default: Answer | None = None
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        if callable(replies):
            if default is not None:
                raise ValueError("FakeOpenAIServer: a callable answers every request, so it takes no default")
            self.script(default=replies)
        else:
            self.script(*replies, default=default)

    # --- the script -----------------------------------------------------------------------------

    def script(self, *replies: Answer, default: Answer | None = None) -> None:
        """Answer the next requests with `replies` in order, then with `default` (None: the last one again)."""
        with self._lock:
            self._queue = deque(replies)
            self.default = default

    @property
    def pending(self) -> int:
        """How many scripted answers are still queued."""
        with self._lock:
            return len(self._queue)

    def _answer(self, body: dict, headers: dict[str, str], peer: tuple[str, int]) -> tuple[Reply, int]:
        """The reply to the request numbered (from 1) as returned, recorded first."""
        with self._lock:
            self.bodies.append(body)
            self.headers.append(headers)
            self.peers.append(peer)
            number = len(self.bodies)
            if self._queue:
                answer: Answer | None = self._queue.popleft()
            else:
                answer = self.default if self.default is not None else self._last
            if answer is None:
                message = f"FakeOpenAIServer: nothing scripted for request {number}"
                return Reply.error(400, message, "test_error"), number
            self._last = answer
        if callable(answer):
            try:
                answer = answer(body)
            except Exception as error:  # a broken script: fail the request, keep the error for the test
                self.errors.append(error)
                return Reply.error(400, f"FakeOpenAIServer: the reply callable raised {error!r}", "test_error"), number
        return (answer if isinstance(answer, Reply) else Reply(text=answer)), number

    # --- lifecycle ------------------------------------------------------------------------------

    def start(self) -> FakeOpenAIServer:
        """Bind an ephemeral port on 127.0.0.1 and serve from a daemon thread (once)."""
        if self._httpd is not None:
            return self
        self._closing.clear()
        httpd = ThreadingHTTPServer((HOST, 0), _KeptAliveHandler if self.keep_alive else _Handler)
        httpd.daemon_threads = True
        httpd.fake = self  # type: ignore[attr-defined]
        self._httpd = httpd
        self._thread = threading.Thread(
            target=httpd.serve_forever, kwargs={"poll_interval": 0.02}, name="FakeOpenAIServer", daemon=True
        )
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving: hanging and delayed requests end unanswered, the port is released."""
        if self._httpd is None:
            return
        self._closing.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._httpd = self._thread = None

    def __enter__(self) -> FakeOpenAIServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def port(self) -> int:
        if self._httpd is None:
            raise RuntimeError("FakeOpenAIServer is not started: use it as a context manager, or call start()")
        return self._httpd.server_address[1]

    @property
    def url(self) -> str:
        """The server's ``/v1`` base URL (what ``OpenAIChatModel(base_url=...)`` takes)."""
        return f"http://{HOST}:{self.port}/v1"

    def __repr__(self) -> str:
        where = self.url if self._httpd is not None else "not started"
        return f"FakeOpenAIServer({where}, {len(self.bodies)} requests)"

    # --- the wire -------------------------------------------------------------------------------

    def _payload(self, reply: Reply, body: dict, number: int) -> bytes:
        """The reply's whole body (a `Reply.flood` or `Reply.gzip_bomb` is written by `_pieces` instead)."""
        if reply.body is not None:
            return reply.body if isinstance(reply.body, bytes) else json.dumps(reply.body).encode()
        if reply.status != 200:
            return json.dumps({"error": {"message": reply.text or "", "type": "error"}}).encode()
        prompt_tokens = self.usage[0] if reply.prompt_tokens is None else reply.prompt_tokens
        completion_tokens = self.usage[1] if reply.completion_tokens is None else reply.completion_tokens
        completion = {
            "id": f"chatcmpl-fake-{number}",
            "object": "chat.completion",
            "created": 1700000000,
            "model": reply.model or self.model or body.get("model") or "fake-model",
            "choices": [
                {
                    "index": 0,
                    "message": {"role": "assistant", "content": reply.text},
                    "finish_reason": reply.finish_reason,
                }
            ],
            "usage": {
                "prompt_tokens": prompt_tokens,
                "completion_tokens": completion_tokens,
                "total_tokens": prompt_tokens + completion_tokens,
            },
        }
        for path, value in reply.reshape:
            _set_path(completion, path, value)
        return json.dumps(completion).encode()

    def _pieces(self, reply: Reply, body: dict, number: int) -> tuple[int | None, Iterator[bytes]]:
        """The length (None when compressed) and the pieces of a reply with `content_bytes`."""
        head, tail = self._payload(replace(reply, text=_FILL), body, number).split(_FILL.encode())
        whole, part = divmod(reply.content_bytes, _PIECE)
        filler = b"a" * _PIECE
        pieces = [head, *([filler] * whole), filler[:part], tail]  # the same 64 KiB object, many times
        if reply.encoding is None:
            return len(head) + reply.content_bytes + len(tail), iter(pieces)
        return None, _gzipped(pieces) if reply.encoding == "gzip" else iter(pieces)


def _gzipped(pieces: Iterable[bytes]) -> Iterator[bytes]:
    squeeze = zlib.compressobj(9, zlib.DEFLATED, zlib.MAX_WBITS | 16)
    for piece in pieces:
        if out := squeeze.compress(piece):
            yield out
    yield squeeze.flush()


def _set_path(document: Any, path: str, value: Any) -> None:
    """Set (or, for `MISSING`, remove) the field at a dotted `path` (``choices.0.message``) of `document`."""
    *parents, last = path.split(".")
    for parent in parents:
        document = document[int(parent)] if isinstance(document, list) else document[parent]
    key: Any = int(last) if isinstance(document, list) else last
    if value is MISSING:
        del document[key]
    else:
        document[key] = value


class _Handler(BaseHTTPRequestHandler):
    server: ThreadingHTTPServer

    @property
    def fake(self) -> FakeOpenAIServer:
        return self.server.fake  # type: ignore[attr-defined]

    def do_POST(self) -> None:  # noqa: N802 (http.server's name)
        raw = self.rfile.read(int(self.headers.get("content-length", 0) or 0))
        if not self.path.rstrip("/").endswith("/chat/completions"):
            self._send(404, json.dumps({"error": {"message": f"no route {self.path}", "type": "not_found"}}).encode())
            return
        try:
            body = json.loads(raw or b"{}")
        except ValueError:
            self._send(400, b'{"error": {"message": "request body is not JSON", "type": "invalid_request_error"}}')
            return
        fake = self.fake
        reply, number = fake._answer(body, {k.lower(): v for k, v in self.headers.items()}, self.client_address[:2])
        if reply.hang:
            fake._closing.wait()
            self.close_connection = True
            return
        if reply.delay_s and fake._closing.wait(reply.delay_s):
            return
        if reply.content_bytes:
            self._send_pieces(reply, *fake._pieces(reply, body, number))
        elif reply.drip_s:
            self._drip(reply, fake._payload(reply, body, number))
        else:
            self._send(reply.status, fake._payload(reply, body, number), reply.headers)

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        if not self.path.rstrip("/").endswith("/models"):
            self._send(404, json.dumps({"error": {"message": f"no route {self.path}", "type": "not_found"}}).encode())
            return
        name = self.fake.model or "fake-model"
        self._send(200, json.dumps({"object": "list", "data": [{"id": name, "object": "model"}]}).encode())

    def _send(self, status: int, payload: bytes, headers: Mapping[str, str] | None = None) -> None:
        self.send_response(status)
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    def _send_pieces(self, reply: Reply, length: int | None, pieces: Iterator[bytes]) -> None:
        self.send_response(reply.status)
        for name, value in reply.headers.items():
            self.send_header(name, value)
        self.send_header("content-type", "application/json")
        if length is None:  # compressed as it goes: no length, the body ends when the connection closes
            self.send_header("content-encoding", reply.encoding or "")
            self.send_header("connection", "close")
            self.close_connection = True
        else:
            self.send_header("content-length", str(length))
        self.end_headers()
        for piece in pieces:
            if self.fake._closing.is_set():
                return
            self.wfile.write(piece)

    def _drip(self, reply: Reply, payload: bytes) -> None:
        """Send `payload` one byte every ``reply.drip_s`` seconds (after the headers, or with them)."""
        headers = {**reply.headers, "content-type": "application/json", "content-length": str(len(payload))}
        self.close_connection = True  # an HTTP/1.0 answer: the connection ends with it
        head = f"HTTP/1.0 {reply.status} OK\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n"
        trickled = head.encode() + payload if reply.drip_headers else payload
        if not reply.drip_headers:
            self.wfile.write(head.encode())
        until = time.monotonic() + reply.drip_for_s
        for at in range(len(trickled)):
            if time.monotonic() >= until:
                self.wfile.write(trickled[at:])
                return
            self.wfile.write(trickled[at : at + 1])
            if self.fake._closing.wait(reply.drip_s):
                return

    def log_message(self, *args: object) -> None:
        pass

    def handle(self) -> None:
        with contextlib.suppress(ConnectionError):  # a client that timed out and hung up
            super().handle()


class _KeptAliveHandler(_Handler):
    protocol_version = "HTTP/1.1"
