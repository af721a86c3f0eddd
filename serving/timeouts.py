"""A header read timeout for uvicorn: idle or slow-trickle connections are dropped.

uvicorn closes a keep-alive connection that stays silent after a response, but a
client that connects and sends nothing, or sends its request headers a byte at a
time, holds a connection (and its memory) as long as it likes. With
``http="flair_rec.serving.timeouts:HeaderTimeoutProtocol"`` a connection whose
request headers are not complete ``header_timeout`` seconds after it opened (or
after its previous response) is closed. The body has its own deadline in the app
(``flair_rec.serving.app``, 408).

The timeout is read from ``FLAIR_REC_HEADER_TIMEOUT`` (seconds, default
:data:`HEADER_TIMEOUT_S`) when a connection opens, so ``flair-rec serve --workers N``
passes it to its worker processes through their environment.
"""

from __future__ import annotations

import asyncio
from typing import Any

from uvicorn.protocols.http.auto import AutoHTTPProtocol

from flair_rec.utils import env_float

HEADER_TIMEOUT_S = 10.0
HEADER_TIMEOUT_ENV = "FLAIR_REC_HEADER_TIMEOUT"


def header_timeout() -> float:
    """The header read timeout in seconds (``FLAIR_REC_HEADER_TIMEOUT`` or the default)."""
    value = env_float(HEADER_TIMEOUT_ENV, HEADER_TIMEOUT_S)
    return value if value > 0 else HEADER_TIMEOUT_S


class HeaderTimeoutProtocol(AutoHTTPProtocol):  # type: ignore[misc, valid-type]
    """uvicorn's HTTP protocol (httptools or h11) plus a deadline on request headers."""

    _header_timer: asyncio.TimerHandle | None = None
    _header_cycle: Any = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_timer()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._arm_header_timer()  # the next request's headers get their own deadline

    def connection_lost(self, exc: Exception | None) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        super().connection_lost(exc)

    def _arm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
        self._header_cycle = self.cycle
        self._header_timer = self.loop.call_later(header_timeout(), self._headers_overdue)

    def _headers_overdue(self) -> None:
        self._header_timer = None
        cycle = self.cycle
        waiting = cycle is self._header_cycle and (cycle is None or cycle.response_complete)
        if waiting and not self.transport.is_closing():
            self.transport.close()
