"""The server's own web pages: ``/`` lists sessions, ``/view/{id}`` shows one live (three.js or a 2D canvas).

three.js comes from the project's npm step (``package.json`` at the repo root; ``make install`` runs
``npm install``) and is served from ``node_modules`` under ``/vendor/three/``: no CDN at run time. When
``node_modules`` is absent the pages say so.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).resolve().parent / "static"
MISSING = (
    "three.js is not installed: run <code>npm install</code> at the repository root (<code>make install</code>"
    " does it) and restart the server; the 3D view needs node_modules/three."
)


def mount_viewer(app: FastAPI, node_modules: Path | None) -> None:
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    three = node_modules / "three" if node_modules is not None else None
    if three is not None and (three / "build" / "three.module.js").is_file():
        app.mount("/vendor/three/build", StaticFiles(directory=three / "build"), name="three-build")
        app.mount("/vendor/three/jsm", StaticFiles(directory=three / "examples" / "jsm"), name="three-jsm")
        banner = ""
    else:
        banner = f'<div id="missing" class="missing">{MISSING}</div>'

    def page(name: str) -> str:
        return (STATIC / name).read_text(encoding="utf-8").replace("<!--THREE_MISSING-->", banner)

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    async def index() -> HTMLResponse:
        return HTMLResponse(page("index.html"))

    @app.get("/view/{sid}", response_class=HTMLResponse, include_in_schema=False)
    async def view(sid: str) -> HTMLResponse:
        return HTMLResponse(page("view.html"))
