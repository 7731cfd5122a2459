"""The web routes of both pages, over :class:`~bench.web.station.StationApp` and
:class:`~bench.web.live_capture.LiveCapture`."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from bench.web.server import STATIC_DIR, json_safe, static_page, token_middleware


def _common_routes() -> list[Any]:
    from starlette.routing import Mount
    from starlette.staticfiles import StaticFiles
    return [Mount("/static", StaticFiles(directory=STATIC_DIR), name="static")]


def _sse(stream: AsyncIterator[str]) -> Any:
    from starlette.responses import StreamingResponse
    return StreamingResponse(stream, media_type="text/event-stream",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


def station_asgi(station: Any, token: str | None, reports_dir: Path) -> Any:
    """The station page's application: the page, its event stream, the fixtures' buttons, the board reports."""
    import asyncio

    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse
    from starlette.routing import Route

    from bench.web.station import Refused, new_client_id

    async def page(request: Request) -> HTMLResponse:
        return HTMLResponse(static_page("station.html", STATION=station.station_id))

    async def events(request: Request) -> Any:
        client = new_client_id()
        return _sse(station.feed.stream({"client": client, "station_id": station.station_id,
                                         "limits_version": station.limits.version},
                                        on_close=lambda: station.release_all(client)))

    async def state(request: Request) -> JSONResponse:
        return JSONResponse(json_safe(station.state()))

    async def action(request: Request) -> Any:
        name, verb = request.path_params["name"], request.path_params["verb"]
        try:
            body = await request.json()
        except ValueError:
            return PlainTextResponse("the body is not JSON", status_code=400)
        if not isinstance(body, dict):
            return PlainTextResponse("the body is a JSON object", status_code=400)
        client, operator = str(body.get("client", "")), str(body.get("operator", ""))
        try:
            if verb == "claim":
                station.claim(name, client, operator)
            elif verb == "release":
                station.release(name, client)
            elif verb == "start":
                await asyncio.to_thread(station.start, name, client, str(body.get("serial", "")), operator)
            elif verb == "abort":
                station.abort(name, client)
            elif verb == "turned":
                station.turned(name, client)
            else:
                return PlainTextResponse(f"no such action {verb!r}", status_code=404)
        except KeyError:
            return PlainTextResponse(f"no fixture {name!r}", status_code=404)
        except Refused as exc:
            return PlainTextResponse(str(exc), status_code=409)
        return JSONResponse({"ok": True})

    async def report(request: Request) -> Any:
        name = request.path_params["file"]
        path = reports_dir / name
        if "/" in name or name.startswith(".") or not name.endswith(".html") or not path.is_file():
            return PlainTextResponse("no such report", status_code=404)
        return FileResponse(path, media_type="text/html")

    @contextlib.asynccontextmanager
    async def lifespan(app: Any) -> AsyncIterator[None]:
        station.feed.attach(asyncio.get_running_loop())
        yield
        await asyncio.to_thread(station.shutdown)

    app = Starlette(routes=[Route("/", page), Route("/events", events), Route("/api/state", state),
                            Route("/api/fixtures/{name}/{verb}", action, methods=["POST"]),
                            Route("/reports/{file}", report), *_common_routes()], lifespan=lifespan)
    return token_middleware(app, token)


def capture_asgi(live: Any, token: str | None) -> Any:
    """The live capture page's application."""
    import asyncio

    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import HTMLResponse, JSONResponse
    from starlette.routing import Route

    async def page(request: Request) -> HTMLResponse:
        return HTMLResponse(static_page("capture.html", TITLE=live.title))

    async def events(request: Request) -> Any:
        live.viewer_connected()
        return _sse(live.feed.stream({"title": live.title}))

    async def state(request: Request) -> JSONResponse:
        return JSONResponse(json_safe(live.snapshot()))

    async def stop(request: Request) -> JSONResponse:
        live.stop("stopped from the page")
        return JSONResponse({"ok": True})

    async def write(request: Request) -> Any:
        """Write the passing fit into the board: JSON from this server's own page (token_middleware: the
        Origin and the content type), with the one-time code the terminal printed."""
        from starlette.responses import PlainTextResponse

        from bench.web.live_capture import WriteRefused
        try:
            body = await request.json()
        except ValueError:
            return PlainTextResponse("the body is not JSON", status_code=400)
        code = str(body.get("code", "")) if isinstance(body, dict) else ""
        try:
            message = await asyncio.to_thread(live.write, code)
        except WriteRefused as exc:
            return PlainTextResponse(str(exc), status_code=403 if "code" in str(exc) else 409)
        return JSONResponse({"ok": True, "message": message})

    @contextlib.asynccontextmanager
    async def lifespan(app: Any) -> AsyncIterator[None]:
        live.feed.attach(asyncio.get_running_loop())
        yield
        live.feed.close()

    app = Starlette(routes=[Route("/", page), Route("/events", events), Route("/api/state", state),
                            Route("/api/stop", stop, methods=["POST"]), Route("/api/write", write, methods=["POST"]),
                            *_common_routes()], lifespan=lifespan)
    return token_middleware(app, token)
