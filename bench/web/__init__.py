"""Operator views in the browser: the station page (``station serve``) and the live capture (``capture --live``).

Starlette for the routes, uvicorn to serve them, server-sent events for the live updates; the pages
draw their charts with a small hand-written script (inline SVG and a canvas), nothing from a CDN.
The web stack is the optional extra ``web`` (``pip install 'kmz-compass-bench[web]'``, included in ``dev``).

Every request is checked against a token when one is set; binding anywhere but the loopback
interface always sets one (given with ``--token`` or generated and printed).
"""
