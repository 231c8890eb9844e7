"""The Starlette app: the pages, their JSON and event stream, the commands and ``/metrics``.

| route | what |
|---|---|
| ``/`` | the bad-actor list: paged on the server, filtered by area, sorted by rank, severity or state |
| ``/loop/<loop id>`` | one loop: statistic and band, alarms with acknowledge and shelve, baseline, assessments |
| ``/alarms`` | the alarm list in ISA-18.2 states and the alarm rate against EEMUA 191 |
| ``/api/loops`` | the status maps in rank order (``area``, ``sort``, ``offset``, ``limit``) |
| ``/api/areas``, ``/api/loop/<id>``, ``/api/alarms``, ``/api/info`` | what the pages read |
| ``/api/events`` | server-sent events: ``alarm`` and ``event`` as they come, ``tick`` every second |
| ``POST /api/command/<ack, shelve or unshelve>/<loop id>`` | a command, through the command keys (with the header ``X-Loopwatch-Command: loopwatch``) |
| ``/metrics`` | Prometheus exposition |

The Zenoh identity decides the role: the user name of the configuration's
``transport/auth/usrpwd`` is the role the router's access control gives it (docs/security.md).
Only ``engineering``, or a site without an identity (no access control to defer to), may
command; any other identity (``hmi``) is read-only: the buttons are disabled and the commands
refused here before they would be refused by the router.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from pathlib import Path

import zenoh
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from loopwatch.spec import is_loop_id
from loopwatch.web.hub import CLOSE, Hub
from loopwatch.web.metrics import CONTENT_TYPE, exposition, make_registry
from loopwatch.web.plant_view import COMMANDS, SORTS, CommandFailed, PlantView

STATIC = Path(__file__).resolve().parent / "static"
#: the header a command must carry (what a cross-site form or fetch cannot send)
COMMAND_HEADER = "X-Loopwatch-Command"
#: the roles that may acknowledge and shelve (None: a site without identities)
COMMAND_ROLES = (None, "engineering")


def zenoh_identity(conf: zenoh.Config) -> str | None:
    """The user name this configuration authenticates as, or None."""
    try:
        user = json.loads(conf.get_json("transport/auth/usrpwd/user"))
    except Exception:  # the key is absent: zenoh raises, its type is not part of the API
        return None
    return user or None


def _clean(obj):
    """JSON cannot say NaN: a non-finite number becomes null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


class _JSON(JSONResponse):
    def render(self, content) -> bytes:
        try:
            return json.dumps(content, allow_nan=False, separators=(",", ":")).encode()
        except ValueError:
            return json.dumps(_clean(content), allow_nan=False, separators=(",", ":")).encode()


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _int(request: Request, name: str, default: int | None) -> int | None:
    text = request.query_params.get(name)
    if text is None or text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{name}={text!r} is not an integer") from None


def create_app(
    view: PlantView,
    *,
    role: str | None = None,
    read_only: bool | None = None,
    tick: float = 1.0,
    manage_view: bool = True,
) -> Starlette:
    """The app over ``view``. ``read_only`` defaults to what ``role`` allows; with
    ``manage_view`` the app starts and stops the view with itself."""
    read_only = role not in COMMAND_ROLES if read_only is None else read_only
    hub = Hub()
    registry = make_registry(view, hub)
    info = {"role": role, "read_only": read_only, "tick": tick}

    @contextlib.asynccontextmanager
    async def lifespan(app):
        hub.bind(asyncio.get_running_loop())
        if manage_view:
            await run_in_threadpool(view.start)
        remove = view.listen(hub.publish_threadsafe)

        async def ticker():
            while True:
                await asyncio.sleep(tick)
                hub.publish("tick", view.summary())

        task = asyncio.create_task(ticker())
        try:
            yield
        finally:
            task.cancel()
            remove()
            hub.close()
            if manage_view:
                await run_in_threadpool(view.stop)

    def page(name: str):
        async def endpoint(request: Request) -> Response:
            return FileResponse(STATIC / name, headers={"Cache-Control": "no-cache"})

        return endpoint

    async def api_info(request: Request) -> Response:
        return _JSON({**info, "summary": view.summary()})

    async def api_loops(request: Request) -> Response:
        try:
            offset = _int(request, "offset", 0)
            limit = _int(request, "limit", None)
            sort = request.query_params.get("sort", "rank")
            area = request.query_params.get("area") or None
            if area and "*" in area:
                zenoh.KeyExpr(area.strip("/"))  # a bad key expression is the caller's 400
            total, rows = view.ranking(area=area, sort=sort, offset=offset, limit=limit or 1 << 62)
        except (ValueError, zenoh.ZError) as exc:
            return _error(400, str(exc))
        return _JSON({"total": total, "offset": offset, "sort": sort, "area": area, "loops": rows})

    async def api_areas(request: Request) -> Response:
        return _JSON({"areas": view.areas()})

    async def api_loop(request: Request) -> Response:
        loop = request.path_params["loop"]
        found = view.loop(loop)
        if found is None:
            return _error(404, f"no loop {loop!r} is known to this server")
        return _JSON(found)

    async def api_alarms(request: Request) -> Response:
        return _JSON(view.alarms())

    async def api_events(request: Request) -> Response:
        q = hub.attach()

        async def stream():
            try:
                yield b"retry: 1000\n\n"
                while True:
                    message = await q.get()
                    if message is CLOSE:
                        return
                    yield message
            finally:
                hub.detach(q)

        return StreamingResponse(
            stream(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    async def api_command(request: Request) -> Response:
        command, loop = request.path_params["command"], request.path_params["loop"]
        if command not in COMMANDS:
            return _error(404, f"unknown command {command!r}: use one of {', '.join(COMMANDS)}")
        if not is_loop_id(loop):
            return _error(400, f"{loop!r} is not a loop id")
        if request.headers.get(COMMAND_HEADER) != "loopwatch":
            # a custom header needs a CORS preflight, which this server never grants: another
            # site's page in the operator's browser cannot acknowledge or shelve through it
            return _error(
                403, f"a command needs the header {COMMAND_HEADER}: loopwatch (the pages send it)"
            )
        if read_only:
            return _error(
                403,
                f"this server is read-only: its Zenoh identity ({role or 'none'}) may not "
                f"{command}; commands need the engineering role",
            )
        form = dict(request.query_params)
        params = {k: form[k] for k in ("test", "minutes") if form.get(k)}
        try:
            reply = await run_in_threadpool(view.command, loop, command, params)
        except CommandFailed as exc:
            return _error(502 if exc.answered else 504, str(exc))
        return _JSON(reply)

    async def metrics(request: Request) -> Response:
        body = await run_in_threadpool(exposition, registry)
        return Response(body, media_type=CONTENT_TYPE)

    routes = [
        Route("/", page("index.html")),
        Route("/alarms", page("alarms.html")),
        Route("/loop/{loop:path}", page("loop.html")),
        Route("/api/info", api_info),
        Route("/api/loops", api_loops),
        Route("/api/areas", api_areas),
        Route("/api/loop/{loop:path}", api_loop),
        Route("/api/alarms", api_alarms),
        Route("/api/events", api_events),
        Route("/api/command/{command}/{loop:path}", api_command, methods=["POST"]),
        Route("/metrics", metrics),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes, lifespan=lifespan)
    app.state.view, app.state.hub, app.state.info = view, hub, info
    return app


__all__ = ["create_app", "zenoh_identity", "SORTS"]
