"""The app's ASGI middleware: request counting and timing (``GET /metrics``), and the body
limits (413 over ``max_bytes``, 408 for a body not received within ``timeout`` seconds)."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from pydantic_core import to_json

BODY_TIMEOUT_S = 10.0


class _HttpMiddleware:
    """An ASGI middleware that acts on HTTP requests (``handle``) and passes the rest
    (lifespan, websockets) to the app untouched."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        await self.handle(scope, receive, send)

    async def handle(self, scope, receive, send) -> None:
        raise NotImplementedError


class RequestMetrics(_HttpMiddleware):
    """ASGI middleware: count every answered request and time it, per route and status."""

    def __init__(self, app: Any, metrics: Any) -> None:
        super().__init__(app)
        self.metrics = metrics

    async def handle(self, scope, receive, send) -> None:
        start = time.perf_counter()
        status = {"code": 500}

        async def counting_send(message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, counting_send)
        finally:
            self.metrics.observe_request(scope.get("path", ""), status["code"],
                                         time.perf_counter() - start)


class BodyLimit(_HttpMiddleware):
    """ASGI middleware: 413 for bodies over ``max_bytes`` (by header, or while streaming),
    408 for a body not received within ``timeout`` seconds (slow trickle)."""

    def __init__(self, app: Any, max_bytes: int, timeout: float = BODY_TIMEOUT_S) -> None:
        super().__init__(app)
        self.max_bytes = max_bytes
        self.timeout = timeout

    async def handle(self, scope, receive, send) -> None:
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    too_large = int(value) > self.max_bytes
                except ValueError:
                    too_large = False
                if too_large:
                    await _too_large(send, self.max_bytes)
                    return
                break
        if scope.get("method") in ("POST", "PUT", "PATCH"):
            # read it all here: bounded by max_bytes (chunked bodies too) and by the deadline
            try:
                body = await asyncio.wait_for(self._read_limited(receive), self.timeout)
            except TimeoutError:
                await _reply(send, 408, f"request body not received within {self.timeout:g} s")
                return
            if body is None:
                await _too_large(send, self.max_bytes)
                return
            await self.app(scope, _replay(body, receive), send)
            return
        await self.app(scope, receive, send)

    async def _read_limited(self, receive) -> bytes | None:
        """The whole request body, or None once it exceeds ``max_bytes``."""
        body = bytearray()
        more = True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return bytes(body)
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_bytes:
                return None
        return bytes(body)


def _replay(body: bytes, receive):
    """An ASGI ``receive`` that first hands out the already-read ``body``."""
    sent = False

    async def replay():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


async def _too_large(send, max_bytes: int) -> None:
    await _reply(send, 413, f"request body is larger than {max_bytes} bytes")


async def _reply(send, status: int, detail: str) -> None:
    body = to_json({"detail": detail})
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})
