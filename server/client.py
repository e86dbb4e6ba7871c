"""The client side of the REST API for tools that drive the server (training workers, the
autopilot): bearer token, base path, and requests retried with backoff on transport errors
and 5xx answers (the server restarting, a database briefly locked); 4xx answers raise at
once, since repeating a refused request cannot help. Imports nothing of the server itself."""

from __future__ import annotations

import logging
import time
from typing import Any

import httpx

API = "/api/v1"
RETRIES = 5

log = logging.getLogger("robocopilot.client")


def make_client(server: str, token: str, read_timeout: float = 300.0) -> httpx.Client:
    return httpx.Client(base_url=server.rstrip("/") + API,
                        timeout=httpx.Timeout(30.0, read=read_timeout),
                        headers={"Authorization": f"Bearer {token}"})


def request(client: httpx.Client, method: str, path: str, retries: int = RETRIES,
            **kwargs: Any) -> httpx.Response:
    """One request, retried with backoff on transport errors and 5xx; 4xx raise."""
    for attempt in range(retries):
        try:
            response = client.request(method, path, **kwargs)
        except httpx.TransportError as e:
            if attempt == retries - 1:
                raise
            log.warning("%s %s: %s; retrying", method, path, e)
        else:
            if response.status_code < 500 or attempt == retries - 1:
                response.raise_for_status()
                return response
            log.warning("%s %s: HTTP %d; retrying", method, path, response.status_code)
        time.sleep(min(0.5 * 2**attempt, 10.0))
    raise AssertionError("unreachable")
