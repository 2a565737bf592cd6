"""The web app of `ive play` and `ive view` (Starlette, served by uvicorn on 127.0.0.1), and its endpoints.

`create_app(run_dir, session)` serves the page (``/``, the files of ``static/``), the run's frames and
a small JSON API; with a `PlaySession` a person's commands go through it, without one the page is
read-only and follows the store as it grows (`ive view`):

  GET  /api/info                  the run, its objects, the skill vocabulary and its forms, the grid of each view
  GET  /api/timeline?after=N&version=V&wait=S
                                  positions from N on (`RunReader`) and the live session's state; waits up
                                  to S seconds for something newer than N positions / state version V
  GET  /api/objectives?index=P    the expert's objectives and their status at position P
  GET  /frames/NAME.png           a saved frame (the simulator's size), or one rendered from the recorded poses
  GET  /views/NAME.png            the same scene at the size the person is shown (`HumanAgent.image_size`)
  POST /api/start {consented}     begin the person's sitting (the start screen's button)
  POST /api/skill {text, known, think_ms, via}
                                  execute a skill text; the reply, and the positions after `known`
  POST /api/rejected {input, error, think_ms, via}
                                  record an attempt the page refused itself (a click off the grid, say)
  POST /api/locate {view, x, y}   what a click on a view falls on: object, table point, cell
  POST /api/finish                end the person's session (the run is complete as it stands)

In a study session (`HumanAgent.shown` ``study``) nothing an evaluation oracle computes leaves the server:
the positions carry no evaluation graph, no new-graph flag and no unique-graph counts, and the perceived
graph only where the mode's protocol shows it (`ive.methods.human.PROTOCOLS`). `ive view` and ``--demo``
sessions show everything.

Bad input is a JSON answer with the parser's messages, never a crash of the server. Nothing is
fetched from the network: the page's scripts and styles are the package's own files.

Only the page itself may use the server (`PageGuard`, in front of every endpoint): the Host header must
name the bound address (127.0.0.1:PORT or localhost:PORT), so a DNS-rebinding page reads nothing; an
Origin header, when sent, must be the page's own; and a POST needs ``Content-Type: application/json``
and the session's token (``X-IVE-Token``, put in the page it serves), so another page the person has
open can neither drive nor end the session. A body is read up to `MAX_BODY` bytes, and its JSON must
be an object of finite numbers of at most `MAX_DIGITS` digits: 403, 413, 415 or 400 with a message.
"""

from __future__ import annotations

import json
import math
import re
import secrets
import socket
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.datastructures import Headers
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from ive.methods.human import (
    PROTOCOLS,
    VIEW_SIZE,
    HumanAgent,
    HumanState,
    Objective,
    expert_objectives,
    hand_point,
    hand_tools,
    objective_statuses,
)
from ive.tools import PAPER_TOOLS, CellParam, ChoiceParam, NumberParam, ObjectParam, tool_box
from ive.tools.skills import ToolRegistry
from ive.world import DEFAULT_WORKSPACE, Workspace

from .reader import RunReader
from .session import PlaySession
from .views import PoseRenderer, grid_geometry, locate, png

STATIC = Path(__file__).resolve().parent / "static"
"""The page's files: index.html, play.js, play.css (plain files, no build step)."""

MAX_WAIT = 20.0
"""The longest a timeline request waits for news (s)."""

MAX_BODY = 64 * 1024
"""The largest request body read (bytes); a skill, a click or a finish is a few hundred."""

MAX_DIGITS = 16
"""The most digits a JSON integer may have: JavaScript's safe integers have 16 at most."""

TOKEN_HEADER = "X-IVE-Token"
"""The request header that carries the session's token (the page's ``<meta name="ive-token">``)."""

LOOPBACK_NAMES = ("127.0.0.1", "localhost")
"""The host names the page is served under (the server binds 127.0.0.1 only)."""

_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_TOKEN_SLOT = "{ive_token}"

_FRAME_NAME = re.compile(r"^(step\d{5}|episode\d{3}_start)_(top|front)\.png$")

EVALUATION_FIELDS = ("eval_graph", "new", "unique_eval", "unique_agent")
"""What a position holds that an evaluation oracle computed (or that counts novelty): never sent in a study."""

PNG_KEPT = 64
"""How many encoded views at the person's size the server keeps (a scene is two)."""

_CSS_COLOURS = {
    "red": "#d92929", "green": "#33a640", "blue": "#2659d9", "yellow": "#f2d926", "orange": "#f2801a",
    "purple": "#8c40bf", "pink": "#f28cb3", "white": "#e6e6e6", "black": "#262626", "brown": "#8c5926",
    "cyan": "#26c6d9", "grey": "#8c8c8c", "gray": "#8c8c8c",
}  # fmt: skip


class Refused(Exception):
    """A request answered with `status` and `message` (JSON ``{"errors": [message]}``), before or while it is read."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


class PageGuard:
    """Who may use the server: the page it serves, and nobody else (no other page, no DNS-rebinding one).

    `token` is made at start (``secrets.token_urlsafe``) and written into the page; `serve_on(port)` is
    called by `PlayServer` once bound, and from then on the Host header must name that port too (before,
    as under a test client, any port of 127.0.0.1 or localhost passes). `check(method, headers)` raises
    `Refused`: 403 for a foreign Host or Origin or a missing or wrong token, 413 for an announced body
    over `MAX_BODY`, 415 for a POST whose body is not ``application/json``.
    """

    def __init__(self, token: str | None = None) -> None:
        self.token = token or secrets.token_urlsafe(32)
        self.port: int | None = None

    def serve_on(self, port: int) -> None:
        self.port = port

    def check(self, method: str, headers: Headers) -> None:
        host = headers.get("host", "").strip().lower()
        if not self._own_host(host):
            expected = " or ".join(f"{name}:{self.port or 'PORT'}" for name in LOOPBACK_NAMES)
            raise Refused(403, f"expected the page's own address {expected} in the Host header, got {host!r}")
        origin = headers.get("origin")
        if origin is not None and origin.strip().lower() != f"http://{host}":
            raise Refused(403, f"requests from another page are refused: Origin {origin!r} is not http://{host}")
        if method in _SAFE_METHODS:
            return
        length = headers.get("content-length", "")
        if _digits(length) and int(length) > MAX_BODY:
            raise Refused(413, f"expected a body of at most {MAX_BODY} bytes, got one of {length} bytes")
        media_type = headers.get("content-type", "").split(";")[0].strip().lower()
        if media_type != "application/json":
            raise Refused(415, f"expected Content-Type: application/json, got {media_type or 'none'!r}")
        given = headers.get(TOKEN_HEADER, "")
        if not secrets.compare_digest(given.encode(), self.token.encode()):
            what = "no" if not given else "a wrong"
            raise Refused(403, f"{what} session token in {TOKEN_HEADER}: reload the page this server serves")

    def _own_host(self, host: str) -> bool:
        name, colon, port = host.rpartition(":")
        if not colon or name not in LOOPBACK_NAMES or not _digits(port):
            return False
        return self.port is None or int(port) == self.port


def _digits(text: str) -> bool:
    return text.isascii() and text.isdigit() and len(text) < 100


class GuardMiddleware:
    """ASGI middleware that answers a request `PageGuard.check` refuses, before any endpoint sees it."""

    def __init__(self, app, guard: PageGuard) -> None:
        self.app = app
        self.guard = guard

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http":
            try:
                self.guard.check(scope["method"], Headers(scope=scope))
            except Refused as refused:
                await _error(refused.status, refused.message)(scope, receive, send)
                return
        await self.app(scope, receive, send)


class PlayApp:
    """What the endpoints share: the run's reader, the session (None for `ive view`), a renderer, the page info."""

    def __init__(self, run_dir: Path, session: PlaySession | None = None, workspace: Workspace = DEFAULT_WORKSPACE):
        self.run_dir = Path(run_dir)
        self.session = session
        self.workspace = workspace
        self.reader = RunReader(self.run_dir)
        self.renderer = PoseRenderer(self.reader.config)
        self.stopping = threading.Event()  # set when the server shuts down: waiting requests answer at once
        agent = self.reader.config.agent
        self.human = agent if isinstance(agent, HumanAgent) else None
        self.study = session is not None and self.human is not None and self.human.shown == "study"
        self.shows_graph = self.human is None or not self.study or PROTOCOLS[self.human.mode].perceived_graph
        self.view_size = self.human.image_size if self.human is not None else VIEW_SIZE
        self._pngs: OrderedDict[tuple[str, str], bytes] = OrderedDict()
        self._pngs_lock = threading.Lock()
        self.info = self._info()

    # --- what the page is told once -------------------------------------------------------------------

    def _info(self) -> dict[str, Any]:
        config = self.reader.config
        agent = config.agent
        mode = agent.mode if isinstance(agent, HumanAgent) else None
        observation = self._live_observation() or self.renderer.observation()
        objects = list(observation.objects) if observation is not None else self._objects_from_store()
        registry = self._vocabulary(agent, mode)
        objectives: tuple[Objective, ...] = ()
        if isinstance(agent, HumanAgent) and mode == "expert":
            objectives = expert_objectives(objects, agent, config.world)
        views = {}
        if observation is not None:
            views = {name: grid_geometry(view, self.workspace) for name, view in observation.views.items()}
        human = self.human
        return {
            "run": str(self.run_dir),
            "name": self.run_dir.name,
            "method": self.reader.method,
            "mode": mode,
            "readonly": self.session is None,
            "shown": ("study" if self.study else "demo") if self.session is not None else "all",
            "protocol": PROTOCOLS[mode].to_dict() if mode else None,
            "perceived_graph": self.shows_graph,
            "participant": human.participant if human is not None else "",
            "consent": human.consent if human is not None else "",
            "time_limit": human.time_limit if human is not None else None,
            "examples": [f"{spec.verb}({', '.join(spec.example)})" for spec in registry.specs if spec.example],
            "objects": objects,
            "colours": {name: _CSS_COLOURS.get(name.split()[0], "#999999") for name in objects},
            "vocabulary": registry.action_types_block(),
            "forms": [_form(spec) for spec in registry.specs],
            "cells": list(self.workspace.cells()),
            "views": views,
            "cap": config.steps,
            "episode_length": config.episode_length,
            "objectives": [o.to_dict() for o in objectives],
            "render_error": self.renderer.error,
        }

    def _vocabulary(self, agent: Any, mode: str | None) -> ToolRegistry:
        if mode == "hand":
            return hand_tools(self.workspace)
        try:
            return tool_box(getattr(agent, "tools", PAPER_TOOLS), self.workspace)
        except ValueError:  # a run with a tool this installation does not know: show the paper's
            return tool_box(PAPER_TOOLS, self.workspace)

    def _objects_from_store(self) -> list[str]:
        self.reader.refresh()
        first = self.reader.position(0)
        return sorted(first.poses) if first is not None else []

    def _live_observation(self):
        state = self.live_state()
        return state.observation if state is not None else None

    def live_state(self) -> HumanState | None:
        return self.session.channel.state() if self.session is not None else None

    # --- what the page asks -----------------------------------------------------------------------------

    def timeline(self, after: int, version: int, wait: float) -> dict[str, Any]:
        deadline = time.monotonic() + max(0.0, min(wait, MAX_WAIT))
        while True:
            total = self.reader.refresh()
            live = self.live_state()
            news = total > after or (live is not None and live.version > version)
            left = deadline - time.monotonic()
            if news or left <= 0 or self.stopping.is_set():
                break
            if self.session is not None:
                self.session.channel.wait(live.version if live is not None else 0, min(left, 0.2))
            else:
                self.stopping.wait(min(left, 0.1))
        return self._timeline_answer(after)

    def _timeline_answer(self, after: int) -> dict[str, Any]:
        positions = self.reader.after(after)
        return {
            "positions": [self._position_record(p) for p in positions],
            "total": len(self.reader.positions),
            "live": _state_record(self.live_state()),
            "finished": self.reader.finished(),
        }

    def _position_record(self, position) -> dict[str, Any]:
        """A position as the page gets it: in a study, without what an evaluation oracle computed, and without
        the perceived graph where the mode's protocol does not show it."""
        record = position.to_dict()
        if self.study:
            for key in EVALUATION_FIELDS:
                record.pop(key, None)
        if not self.shows_graph:
            record.pop("agent_graph", None)
        return record

    def objectives(self, index: int) -> list[dict[str, Any]]:
        if not self.info["objectives"] or self.human is None:
            return []
        live = self.live_state()
        position = self.reader.position(index)
        if live is not None and (position is None or index == len(self.reader.positions) - 1):
            return [s.to_dict() for s in live.objectives]
        objectives = expert_objectives(self.info["objects"], self.human, self.reader.config.world)
        if position is None or position.cycle is None:
            return objective_statuses(objectives, {})
        return objective_statuses(objectives, self.reader.cycle_record(position.cycle))

    def frame(self, name: str) -> Response:
        match = _FRAME_NAME.match(name)
        if match is None:
            return _error(404, f"no frame {name!r}: expected step00012_top.png or episode000_start_front.png")
        path = self.reader.frames / name
        if path.is_file():
            return FileResponse(path, media_type="image/png", headers={"Cache-Control": "no-cache"})
        stem, view = match.groups()
        self.reader.refresh()
        position = next((p for p in reversed(self.reader.positions) if p.frame == stem), None)
        if position is None:
            return _error(404, f"the run has no scene {stem!r} yet")
        observation = self.renderer.observation(position.poses)
        if observation is None or view not in observation.views:
            return _error(404, f"no frame was saved for {stem!r} and none can be rendered: {self.renderer.error}")
        return Response(png(observation.view(view).rgb), media_type="image/png", headers={"Cache-Control": "no-cache"})

    def view(self, name: str) -> Response:
        """A scene's view at the size the person is shown: the live session's render of a latest scene, else
        one rendered from the recorded poses, else (a world this machine cannot build) the saved frame."""
        match = _FRAME_NAME.match(name)
        if match is None:
            return _error(404, f"no view {name!r}: expected step00012_top.png or episode000_start_front.png")
        stem, view = match.groups()
        with self._pngs_lock:
            cached = self._pngs.get((stem, view))
        if cached is None:
            rgb = self._view_rgb(stem, view)
            if rgb is None:
                return self.frame(name)
            cached = png(rgb)
            with self._pngs_lock:
                self._pngs[(stem, view)] = cached
                while len(self._pngs) > PNG_KEPT:
                    self._pngs.popitem(last=False)
        return Response(cached, media_type="image/png", headers={"Cache-Control": "no-cache"})

    def _view_rgb(self, stem: str, view: str):
        live = self.live_state()
        if live is not None and view in live.display.get(stem, {}):
            return live.display[stem][view]
        self.reader.refresh()
        position = next((p for p in reversed(self.reader.positions) if p.frame == stem), None)
        if position is None:
            return None
        views = self.renderer.views(position.poses, self.view_size)
        return views[view].rgb if views is not None and view in views else None

    def close(self) -> None:
        self.reader.close()
        self.renderer.close()


def _form(spec) -> dict[str, Any]:
    """A tool's call form for the page's completion: its verb and each parameter's kind and choices."""
    params: list[dict[str, Any]] = []
    for param in spec.params:
        if isinstance(param, ObjectParam):
            params.append({"name": param.name, "kind": "object"})
        elif isinstance(param, ChoiceParam):
            params.append({"name": param.name, "kind": "choice", "choices": list(param.choices)})
        elif isinstance(param, CellParam):
            params.append({"name": param.name, "kind": "cell"})
        elif isinstance(param, NumberParam):
            params.append({"name": param.name, "kind": "number", "low": param.low, "high": param.high})
        else:
            params.append({"name": param.name, "kind": "text"})
    return {"tool": spec.name, "verb": spec.verb, "signature": spec.signature, "params": params}


def _state_record(state: HumanState | None) -> dict[str, Any] | None:
    if state is None:
        return None
    return {
        "version": state.version,
        "status": state.status,
        "steps_done": state.steps_done,
        "cap": state.cap,
        "episode": state.episode,
        "mode": state.mode,
        "objectives": [s.to_dict() for s in state.objectives],
        "message": state.message,
        "started": state.started,
        "time_left": state.time_left,
        "record": dict(state.record),
    }


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"errors": [message]}, status_code=status)


def _integer(request: Request, name: str, default: int) -> int:
    try:
        return int(request.query_params.get(name, default))
    except ValueError:
        return default


async def _body(request: Request) -> dict[str, Any]:
    """The request's JSON object (``{}`` for an empty body), read up to `MAX_BODY` bytes; raises `Refused`."""
    data = bytearray()
    async for chunk in request.stream():
        data += chunk
        if len(data) > MAX_BODY:
            raise Refused(413, f"expected a body of at most {MAX_BODY} bytes; this one is longer")
    return json_object(bytes(data))


def json_object(data: bytes) -> dict[str, Any]:
    """`data` read as a JSON object of finite numbers with at most `MAX_DIGITS` digits; raises `Refused` (400)."""
    if not data.strip():
        return {}
    try:
        body = json.loads(data, parse_constant=_no_constant, parse_int=_bounded_int, parse_float=_finite_float)
    except RecursionError:
        raise Refused(400, "expected a JSON object, got JSON nested too deeply to read") from None
    except UnicodeDecodeError:
        raise Refused(400, "expected a JSON object in UTF-8, got bytes that are not UTF-8") from None
    except json.JSONDecodeError as error:
        raise Refused(400, f"expected a JSON object, got a body that is not JSON ({error})") from None
    if not isinstance(body, dict):
        raise Refused(400, f'expected a JSON object, e.g. {{"text": ...}}, got {_json_kind(body)}')
    return body


def _json_kind(value: Any) -> str:
    if value is None or isinstance(value, bool):
        return json.dumps(value)
    names = {list: "an array", str: "a string", int: "a number", float: "a number"}
    return names.get(type(value), type(value).__name__)


def _no_constant(name: str) -> float:
    raise Refused(400, f"expected finite numbers, got {name} (which JSON does not have)")


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_DIGITS:
        raise Refused(400, f"expected numbers of at most {MAX_DIGITS} digits, got one of {len(text.lstrip('-'))}")
    return int(text)


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise Refused(400, f"expected finite numbers, got {text[:24]!r}, out of range")
    return value


async def _refused(request: Request, refused: Exception) -> Response:
    if not isinstance(refused, Refused):  # Starlette calls this handler for Refused only
        raise refused
    return _error(refused.status, refused.message)


def _number(value: object) -> float | None:
    """A JSON number as a float (None for anything else, booleans included)."""
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def create_app(run_dir: Path, session: PlaySession | None = None) -> Starlette:
    """The page's web app over the run in `run_dir`: a person plays through `session`, or (None) the run is
    only watched, finished or still being written."""
    play = PlayApp(run_dir, session)
    guard = PageGuard()
    page = (STATIC / "index.html").read_text(encoding="utf-8").replace(_TOKEN_SLOT, guard.token)

    def index(request: Request) -> Response:
        return HTMLResponse(page, headers={"Cache-Control": "no-store"})

    def info(request: Request) -> Response:
        return JSONResponse(play.info)

    def timeline(request: Request) -> Response:
        wait = request.query_params.get("wait", "0")
        try:
            seconds = float(wait)
        except ValueError:
            seconds = 0.0
        after, version = _integer(request, "after", 0), _integer(request, "version", -1)
        return JSONResponse(play.timeline(max(0, after), version, seconds))

    def objectives(request: Request) -> Response:
        return JSONResponse({"objectives": play.objectives(_integer(request, "index", -1))})

    def frame(request: Request) -> Response:
        return play.frame(request.path_params["name"])

    def view(request: Request) -> Response:
        return play.view(request.path_params["name"])

    async def skill(request: Request) -> Response:
        if play.session is None:
            return _error(403, "this page only watches the run (ive view): nothing can be issued here")
        body = await _body(request)
        text = body.get("text")
        if not isinstance(text, str) or not text.strip():
            return _error(400, "expected a skill, e.g. move(red round, B3), in the JSON field 'text'")
        known = body.get("known", 0) if isinstance(body.get("known", 0), int) else 0
        think_s, via = _think_s(body), body.get("via")
        reply = await _in_thread(lambda: play.session.channel.submit(text, think_s=think_s, via=via))
        return JSONResponse({"reply": reply.to_dict(), **play._timeline_answer(max(0, known))})

    async def rejected(request: Request) -> Response:
        if play.session is None:
            return _error(403, "this page only watches the run (ive view): nothing is recorded here")
        body = await _body(request)
        text, error = body.get("input"), body.get("error")
        if not isinstance(text, str) or not isinstance(error, str) or not error.strip():
            return _error(400, "expected what the person did in 'input' and what the page told them in 'error'")
        reply = await _in_thread(
            lambda: play.session.channel.reject(text, error, think_s=_think_s(body), via=body.get("via"))
        )
        return JSONResponse({"reply": reply.to_dict()})

    async def start_(request: Request) -> Response:
        if play.session is None:
            return _error(403, "this page only watches the run (ive view)")
        body = await _body(request)
        consented = body.get("consented", False)
        if not isinstance(consented, bool):
            return _error(400, "expected 'consented' true or false")
        reply = await _in_thread(play.session.channel.start, consented)
        return JSONResponse({"reply": reply.to_dict(), **play._timeline_answer(0)})

    async def locate_(request: Request) -> Response:
        body = await _body(request)
        observation = play._live_observation()
        view = body.get("view", "top")
        x, y = _number(body.get("x")), _number(body.get("y"))
        if not isinstance(view, str) or observation is None or view not in observation.views:
            return _error(404, f"no live view {view!r} to locate a click in")
        if x is None or y is None:
            return _error(400, "expected the click's image point as numbers 'x' and 'y'")
        height, width = observation.view(view).shape
        if not (0 <= x <= width and 0 <= y <= height):
            return _error(400, f"expected the click's image point inside the {width}x{height} view, got ({x:g}, {y:g})")
        try:
            found = locate(observation, view, x, y, play.workspace)
        except ValueError as error:
            return _error(400, str(error))
        ground_x, ground_y = found["xy"]
        return JSONResponse({**found, "hand": list(hand_point(ground_x, ground_y, play.workspace))})

    async def finish(request: Request) -> Response:
        if play.session is None:
            return _error(403, "this page only watches the run (ive view)")
        reply = await _in_thread(play.session.channel.finish)
        return JSONResponse({"reply": reply.to_dict(), **play._timeline_answer(0)})

    routes = [
        Route("/", index),
        Route("/api/info", info),
        Route("/api/timeline", timeline),
        Route("/api/objectives", objectives),
        Route("/frames/{name}", frame),
        Route("/views/{name}", view),
        Route("/api/start", start_, methods=["POST"]),
        Route("/api/skill", skill, methods=["POST"]),
        Route("/api/rejected", rejected, methods=["POST"]),
        Route("/api/locate", locate_, methods=["POST"]),
        Route("/api/finish", finish, methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(
        routes=routes,
        middleware=[Middleware(GuardMiddleware, guard=guard)],
        exception_handlers={Refused: _refused},
    )
    app.state.play = play
    app.state.guard = guard
    return app


def _think_s(body: dict[str, Any]) -> float | None:
    """The think time the page measured (its ``think_ms``) in seconds, or None (the session checks it)."""
    think = body.get("think_ms")
    return think / 1000 if isinstance(think, int | float) and not isinstance(think, bool) else None


async def _in_thread(function, *args):
    from starlette.concurrency import run_in_threadpool

    return await run_in_threadpool(function, *args)


# --- serving ----------------------------------------------------------------------------------------------


def check_port(port: int) -> None:
    """Raise ValueError unless `port` is one a server can bind: 0 (any free one) to 65535."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"expected a port 0-65535 (0: any free one), got {port!r}")


def listen(port: int = 0) -> socket.socket:
    """A socket bound to 127.0.0.1:`port` (0: any free one) and listening: connections made before a server
    serves it wait in the backlog. `ive play` takes one before it creates anything, so a busy port leaves
    no half-made run behind. OSError when the port is taken, ValueError outside 0-65535."""
    check_port(port)
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        listener.bind((PlayServer.host, port))
        listener.listen(128)
    except OSError:
        listener.close()
        raise
    return listener


class PlayServer:
    """`app` served on 127.0.0.1:`port` (0: any free port) by uvicorn: `run()` here (Ctrl-C stops it), or
    `start()` in a background thread and `stop()`. The socket is bound at construction (or is `sock`, one
    `listen` made), so `url` is known before serving, a port in use fails at once (OSError), a port outside
    0-65535 is a ValueError, and a request made before `run()` serves waits. The app's `PageGuard`, if it
    has one, learns the port."""

    host = "127.0.0.1"

    def __init__(self, app: Starlette, port: int = 0, sock: socket.socket | None = None) -> None:
        import uvicorn

        self.app = app
        self.socket = sock if sock is not None else listen(port)
        self.port = self.socket.getsockname()[1]
        guard = getattr(app.state, "guard", None)
        if guard is not None:
            guard.serve_on(self.port)
        config = uvicorn.Config(app, log_level="warning", lifespan="off", timeout_graceful_shutdown=2)
        play = getattr(app.state, "play", None)

        class Server(uvicorn.Server):
            def handle_exit(self, sig, frame) -> None:  # Ctrl-C: answer the waiting requests, then stop
                if play is not None:
                    play.stopping.set()
                super().handle_exit(sig, frame)

        self.server = Server(config)
        self._play = play
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def run(self) -> None:
        """Serve until Ctrl-C or `stop()`."""
        try:
            self.server.run(sockets=[self.socket])
        finally:
            self.socket.close()

    def start(self, timeout: float = 10.0) -> PlayServer:
        self._thread = threading.Thread(target=self.run, name="ive-play-server", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started and time.monotonic() < deadline:
            time.sleep(0.01)
        if not self.server.started:
            raise TimeoutError(f"the server on {self.url} did not start within {timeout:g} s")
        return self

    def request_stop(self) -> None:
        """Ask the server to stop (from any thread): waiting requests are answered, then it shuts down."""
        if self._play is not None:
            self._play.stopping.set()
        self.server.should_exit = True

    def stop(self) -> None:
        self.request_stop()
        if self._thread is not None:
            self._thread.join(10)

    def wait(self, timeout: float | None = None) -> bool:
        """Wait up to `timeout` seconds for a server `start()`ed in the background to stop; whether it has."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self._thread is None or not self._thread.is_alive()

    def __enter__(self) -> PlayServer:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        play = getattr(self.app.state, "play", None)
        if play is not None:
            play.close()
