"""The client side of the REST API, for every process that talks to the server: the control
process's link, the training workers, the autopilot.

Bearer token and base path in one place; requests retried with backoff on transport errors
and 5xx answers (the server restarting, a database briefly locked). A 4xx answer raises
`httpx.HTTPStatusError` at once, since repeating a refused request cannot help. A caller
with a retry loop of its own (the control link, whose heartbeat must notice a server gone
within its comms timeout) asks for one attempt. Imports nothing of the server itself.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import httpx

API = "/api/v1"
RETRIES = 5

log = logging.getLogger("robocopilot.client")


class ApiClient:
    def __init__(self, server: str, token: str, *, timeout: float = 30.0,
                 read_timeout: float | None = 300.0, retries: int = RETRIES,
                 transport: httpx.BaseTransport | None = None) -> None:
        """``timeout`` for connecting, writing and pooling; ``read_timeout`` for an answer
        (a checkpoint download or a claim can take a while); ``retries`` attempts in all."""
        if retries < 1:
            raise ValueError(f"retries must be >= 1, got {retries}")
        self.retries = retries
        self.http = httpx.Client(
            base_url=server.rstrip("/") + API,
            timeout=httpx.Timeout(timeout, read=timeout if read_timeout is None
                                  else read_timeout),
            headers={"Authorization": f"Bearer {token}"}, transport=transport)

    def request(self, method: str, path: str, *, retries: int | None = None,
                **kwargs: Any) -> httpx.Response:
        """One request (``path`` under /api/v1), retried with backoff on transport errors
        and 5xx; a 4xx, or the last 5xx, raises `httpx.HTTPStatusError`."""
        attempts = self.retries if retries is None else retries
        for attempt in range(attempts):
            try:
                response = self.http.request(method, path, **kwargs)
            except httpx.TransportError as e:
                if attempt == attempts - 1:
                    raise
                log.warning("%s %s: %s; retrying", method, path, e)
            else:
                if response.status_code < 500 or attempt == attempts - 1:
                    response.raise_for_status()
                    return response
                log.warning("%s %s: HTTP %d; retrying", method, path, response.status_code)
            time.sleep(min(0.5 * 2**attempt, 10.0))
        raise AssertionError("unreachable")

    def get(self, path: str, **params: Any) -> Any:
        """GET's JSON body."""
        return self.request("GET", path, params=params or None).json()

    def post(self, path: str, body: dict[str, Any] | None = None) -> Any:
        """POST a JSON body; the answer's JSON body."""
        return self.request("POST", path, json=body or {}).json()

    @contextmanager
    def stream(self, method: str, path: str, **kwargs: Any) -> Iterator[httpx.Response]:
        """A streamed answer (a large artifact), one attempt; an error answer raises
        `httpx.HTTPStatusError` before the body is read."""
        with self.http.stream(method, path, **kwargs) as response:
            if response.is_error:
                response.read()  # its text goes into the error
                response.raise_for_status()
            yield response

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> ApiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
