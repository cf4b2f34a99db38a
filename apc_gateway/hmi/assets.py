"""The pages, scripts and stylesheets of the HMI (package data, served from memory).

Everything is served from ``apc_gateway/hmi/static/`` by name: no directory listing, no
path outside that folder, no CDN (the machines of a plant rarely reach the internet). The
trend charts are the HMI's own canvas code (``trend.js``), no third-party library.
"""

from __future__ import annotations

import functools
from importlib import resources
from typing import Final

from starlette.responses import JSONResponse, Response

__all__ = ["TYPES", "files", "page", "static"]

TYPES: Final = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
"""Content types of the served files, by suffix."""


@functools.cache
def files() -> dict[str, bytes]:
    """Every servable file of the static folder, by name."""
    root = resources.files("apc_gateway.hmi").joinpath("static")
    out = {}
    for entry in root.iterdir():
        name = entry.name
        suffix = name[name.rfind(".") :] if "." in name else ""
        if entry.is_file() and suffix in TYPES:
            out[name] = entry.read_bytes()
    return out


def _response(name: str) -> Response:
    body = files().get(name)
    if body is None:
        return JSONResponse({"error": f"no such file {name!r}"}, status_code=404)
    return Response(body, media_type=TYPES[name[name.rfind(".") :]])


def page(name: str) -> Response:
    """An HTML page of the static folder."""
    return _response(name)


def static(name: str) -> Response:
    """A script, stylesheet or image (not the pages themselves)."""
    if name.endswith(".html"):
        return JSONResponse({"error": f"no such file {name!r}"}, status_code=404)
    return _response(name)
