"""`FakeOpenAIServer`: an OpenAI-compatible chat-completions server on 127.0.0.1 for tests.

It answers ``POST /v1/chat/completions`` from a script (texts, `Reply` objects, or a callable of
the request body), records every request body, and can fail the ways real servers do: HTTP 500,
429 with ``Retry-After``, a hang, a body that is not JSON or has no ``choices``, empty or null
content, a huge reply, a reply naming objects that do not exist. It binds an ephemeral loopback
port and serves from a thread; use it as a context manager. It knows nothing of the agent or the
backends (``ive.models.OpenAIChatModel`` is what tests point at it).
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

HOST = "127.0.0.1"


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
    ) -> None:
        self.bodies: list[dict] = []
        self.headers: list[dict[str, str]] = []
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

    def _answer(self, body: dict, headers: dict[str, str]) -> tuple[Reply, int]:
        """The reply to the request numbered (from 1) as returned, recorded first."""
        with self._lock:
            self.bodies.append(body)
            self.headers.append(headers)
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
        httpd = ThreadingHTTPServer((HOST, 0), _Handler)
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
        return json.dumps(completion).encode()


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
        reply, number = fake._answer(body, {k.lower(): v for k, v in self.headers.items()})
        if reply.hang:
            fake._closing.wait()
            self.close_connection = True
            return
        if reply.delay_s and fake._closing.wait(reply.delay_s):
            return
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

    def log_message(self, *args: object) -> None:
        pass

    def handle(self) -> None:
        with contextlib.suppress(ConnectionError):  # a client that timed out and hung up
            super().handle()
