"""Only the page itself may use the server of `ive play` / `ive view`: another page the person has open cannot
drive or end the session (no text/plain POST, no foreign Origin, no request without the page's token), a
DNS-rebinding page reads nothing (the Host header must be the bound address), and an oversized, deep or
non-finite body is a 413 or a 400 with a message, never a 500 with a traceback. Loopback only.
"""

from __future__ import annotations

import http.client
import json
import logging
import re
import select
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ive.cli import app as cli
from ive.methods import config_for, explore
from ive.play import PlayServer, PlaySession, create_app
from ive.play.server import MAX_BODY
from ive.runs.store import RunStore

STACK = "move(green star, Stacked On, yellow block)"
EVIL = "http://evil.example"


@dataclass
class Served:
    """A page's server: its run directory, port, token (read from the page) and the session (None: ive view)."""

    out: Path
    server: PlayServer
    token: str
    session: PlaySession | None = None

    @property
    def host(self) -> str:
        return f"127.0.0.1:{self.server.port}"

    def request(self, method: str, path: str, body: bytes = b"", **headers: str | None) -> tuple[int, dict]:
        """The status and JSON answer of a request with exactly these headers (Host too; None: left out) and
        Content-Length; ``Content_Type`` names Content-Type."""
        connection = http.client.HTTPConnection("127.0.0.1", self.server.port, timeout=30)
        try:
            fields = {name.replace("_", "-"): value for name, value in {"Host": self.host, **headers}.items()}
            fields = {name: value for name, value in fields.items() if value is not None}
            connection.request(method, path, body=body or None, headers=fields)
            answer = connection.getresponse()
            data = answer.read()
            try:
                return answer.status, json.loads(data)
            except ValueError:
                return answer.status, {"page": data.decode(errors="replace")}
        finally:
            connection.close()

    def post(self, path: str, body: object, **headers: str | None) -> tuple[int, dict]:
        """A POST as the page makes it (JSON, the token, the page's Origin), headers overridden by `headers`."""
        page = {"Content_Type": "application/json", "X_IVE_Token": self.token, "Origin": f"http://{self.host}"}
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        return self.request("POST", path, data, **{**page, **headers})

    def steps(self) -> int:
        with RunStore.open(self.out / "run.sqlite") as store:
            return store.count_steps()


def token_of(port: int) -> str:
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    connection.request("GET", "/")
    page = connection.getresponse().read().decode()
    connection.close()
    found = re.search(r'<meta name="ive-token" content="([^"]*)">', page)
    return found.group(1) if found else ""


@pytest.fixture(scope="module")
def played(tmp_path_factory) -> Iterator[Served]:
    out = tmp_path_factory.mktemp("play") / "run"
    session = PlaySession.start(config_for("human-novice", steps=50), out)
    session.wait_ready()
    with session, PlayServer(create_app(out, session)) as server:
        yield Served(out, server, token_of(server.port), session)


@pytest.fixture(scope="module")
def viewed(tmp_path_factory) -> Iterator[Served]:
    out = tmp_path_factory.mktemp("view") / "run"
    explore(config_for("random", steps=2), out)
    app = create_app(out)
    with PlayServer(app) as server:
        yield Served(out, server, token_of(server.port))


# --- another page the person has open ---------------------------------------------------------------------

FOREIGN = {
    "a text/plain body (no preflight)": ({"Content_Type": "text/plain"}, 415, "Content-Type: application/json"),
    "a form body": ({"Content_Type": "application/x-www-form-urlencoded"}, 415, "application/json"),
    "no content type": ({"Content_Type": ""}, 415, "got 'none'"),
    "a foreign Origin": ({"Origin": EVIL}, 403, "requests from another page are refused"),
    "Origin null (a sandboxed frame)": ({"Origin": "null"}, 403, "requests from another page are refused"),
    "another local port's Origin": ({"Origin": "http://127.0.0.1:1"}, 403, "requests from another page"),
    "no token": ({"X_IVE_Token": ""}, 403, "no session token in X-IVE-Token"),
    "a wrong token": ({"X_IVE_Token": "guessed"}, 403, "a wrong session token"),
    "a rebinding Host": ({"Host": "evil.example:8765", "Origin": "http://evil.example:8765"}, 403, "Host header"),
}


@pytest.mark.parametrize("path", ["/api/skill", "/api/finish", "/api/start", "/api/rejected"])
@pytest.mark.parametrize("case", list(FOREIGN))
def test_another_page_can_neither_drive_nor_end_the_session(played: Served, path: str, case: str):
    headers, status, message = FOREIGN[case]
    before, started = played.steps(), played.session.channel.state().started
    answer = played.post(path, {"text": STACK, "consented": True, "input": "click", "error": "refused"}, **headers)
    assert answer[0] == status and message in answer[1]["errors"][0], answer
    assert played.steps() == before and played.session.channel.state().status == "waiting"
    assert played.session.channel.state().started == started  # nor begin the sitting for the person


def test_the_pages_own_requests_are_accepted_under_either_loopback_name(played: Served):
    before = played.steps()
    for name in ("127.0.0.1", "localhost"):
        host = f"{name}:{played.server.port}"
        status, answer = played.post("/api/skill", {"text": "arrange(blue ring)"}, Host=host, Origin=f"http://{host}")
        assert status == 200 and answer["reply"]["accepted"], answer
        assert played.request("GET", "/api/info", Host=host)[0] == 200
    status, answer = played.post("/api/skill", {"text": "arrange(red round)"}, Origin=None)  # as curl
    assert status == 200 and answer["reply"]["accepted"]
    charset = "application/json; charset=utf-8"
    status, _ = played.post("/api/locate", {"view": "top", "x": 1, "y": 1}, Content_Type=charset)
    assert status == 200
    assert played.steps() == before + 3


@pytest.mark.parametrize("page", ["played", "viewed"])
@pytest.mark.parametrize(
    "path",
    ["/", "/api/info", "/api/timeline?after=0&wait=0", "/frames/episode000_start_top.png",
     "/views/episode000_start_top.png"],
)  # fmt: skip
def test_a_dns_rebinding_page_reads_nothing_of_the_run(page: str, path: str, request):
    served: Served = request.getfixturevalue(page)
    assert served.request("GET", path)[0] == 200  # the page itself reads it
    for host in ("evil.example", f"evil.example:{served.server.port}", "127.0.0.1:1", "localhost.evil.example:80"):
        status, answer = served.request("GET", path, Host=host)
        assert status == 403 and "expected the page's own address" in answer["errors"][0], (host, answer)
    status, answer = served.request("GET", path, Origin=EVIL)
    assert status == 403 and "requests from another page are refused" in answer["errors"][0]


def test_the_view_page_refuses_another_pages_posts_too(viewed: Served):
    assert viewed.post("/api/locate", {"view": "top", "x": 1, "y": 1}, Content_Type="text/plain")[0] == 415
    assert viewed.post("/api/skill", {"text": STACK}, X_IVE_Token="")[0] == 403
    assert viewed.post("/api/start", {})[0] == 403
    assert viewed.post("/api/rejected", {"input": "click", "error": "refused"})[0] == 403
    status, answer = viewed.post("/api/skill", {"text": STACK})
    assert status == 403 and "only watches the run" in answer["errors"][0]


def test_the_token_is_the_sessions_own(played: Served, viewed: Served):
    assert re.fullmatch(r"[A-Za-z0-9_-]{40,}", played.token) and played.token != viewed.token
    assert played.post("/api/finish", {}, X_IVE_Token=viewed.token)[0] == 403


# --- bodies ------------------------------------------------------------------------------------------------


def answer_on(connection: socket.socket) -> tuple[int, dict]:
    response = http.client.HTTPResponse(connection)
    response.begin()
    return response.status, json.loads(response.read())


def test_an_announced_300_mb_body_is_refused_before_it_is_read(played: Served):
    with socket.create_connection(("127.0.0.1", played.server.port), timeout=10) as connection:
        head = (
            f"POST /api/skill HTTP/1.1\r\nHost: {played.host}\r\nContent-Type: application/json\r\n"
            f"X-IVE-Token: {played.token}\r\nContent-Length: {300 * 2**20}\r\n\r\n"
        )
        connection.sendall(head.encode())  # and not one byte of the body: the answer must come without it
        status, answer = answer_on(connection)
    assert status == 413 and f"expected a body of at most {MAX_BODY} bytes" in answer["errors"][0], answer


def test_a_streamed_300_mb_body_is_refused_when_it_passes_the_cap(played: Served):
    chunk = b"%x\r\n%s\r\n" % (65536, b" " * 65536)
    sent = 0
    with socket.create_connection(("127.0.0.1", played.server.port), timeout=10) as connection:
        head = (
            f"POST /api/skill HTTP/1.1\r\nHost: {played.host}\r\nContent-Type: application/json\r\n"
            f"X-IVE-Token: {played.token}\r\nTransfer-Encoding: chunked\r\n\r\n"
        )
        connection.sendall(head.encode())
        while sent < 300 * 2**20 and not select.select([connection], [], [], 0)[0]:  # until the server answers
            connection.sendall(chunk)
            sent += 65536
        status, answer = answer_on(connection)
    assert status == 413 and f"expected a body of at most {MAX_BODY} bytes" in answer["errors"][0], answer
    assert sent < 64 * 2**20  # what the socket buffers took before the answer came: a few MB, not 300


class ErrorLog(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


BAD_BODIES = {
    "JSON 100,000 levels deep": (b"[" * 100_000 + b"]" * 100_000, 413, "expected a body of at most"),
    "JSON 30,000 levels deep (under the cap)": (b'{"x": ' + b"[" * 30_000 + b"]" * 30_000 + b"}", 400, "too deeply"),
    "Infinity": (b'{"view": "top", "x": Infinity, "y": 1}', 400, "got Infinity"),
    "-Infinity": (b'{"view": "top", "x": -Infinity, "y": 1}', 400, "got -Infinity"),
    "NaN": (b'{"view": "top", "x": 1, "y": NaN}', 400, "got NaN"),
    "1e999": (b'{"view": "top", "x": 1e999, "y": 1}', 400, "out of range"),
    "a 4,000-digit number": (b'{"view": "top", "x": ' + b"9" * 4000 + b', "y": 1}', 400, "at most 16 digits"),
    "a 5,000-digit number": (b'{"view": "top", "x": 1, "y": -' + b"9" * 5000 + b"}", 400, "at most 16 digits"),
    "a huge finite number": (b'{"view": "top", "x": 1e300, "y": 1}', 400, "inside the"),
    "a click off the image": (b'{"view": "top", "x": -5, "y": 1}', 400, "inside the"),
    "not JSON": (b"not json", 400, "not JSON"),
    "not UTF-8": (b'{"text": "\xff"}', 400, "not UTF-8"),
    "a JSON array": (b"[1, 2]", 400, "got an array"),
    "JSON null": (b"null", 400, "got null"),
}


@pytest.mark.parametrize("case", list(BAD_BODIES))
def test_a_bad_body_is_a_400_or_413_with_a_message_and_no_traceback(played: Served, case: str):
    body, status, message = BAD_BODIES[case]
    log = ErrorLog()
    logging.getLogger("uvicorn.error").addHandler(log)
    try:
        answer = played.post("/api/locate", body)
    finally:
        logging.getLogger("uvicorn.error").removeHandler(log)
    assert answer[0] == status and message in answer[1]["errors"][0], answer
    assert not log.records, [record.getMessage() for record in log.records]


def test_a_bad_skill_body_records_nothing_and_the_session_goes_on(played: Served):
    before = played.steps()
    for body in (b'{"text": "' + STACK.encode() + b'", "known": Infinity}', b'{"text": 1e999}', b"[" * 50_000):
        assert played.post("/api/skill", body)[0] == 400
    assert played.steps() == before
    status, answer = played.post("/api/skill", {"text": "arrange(white heart)", "known": 0})
    assert status == 200 and answer["reply"]["accepted"] and played.steps() == before + 1


# --- the command line ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["view", "play"])
@pytest.mark.parametrize("port", ["-1", "70000"])
def test_a_port_outside_0_to_65535_is_a_one_line_error(viewed: Served, tmp_path: Path, command: str, port: str):
    args = [command, str(viewed.out)] if command == "view" else [command, "--out", str(tmp_path / "run")]
    result = CliRunner().invoke(cli, [*args, "--port", port])
    assert result.exit_code == 2, result.output
    assert " ".join(result.output.split()) == f"error: --port: expected a port 0-65535 (0: any free one), got {port}"
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()  # nothing was started
