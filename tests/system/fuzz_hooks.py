"""Schemathesis hooks for the API fuzz run (loaded by the `schemathesis` command through
SCHEMATHESIS_HOOKS): how episode archives are sent, and the fuzzer's own admin token kept.
Revoking it would turn every later request into a 401 and the run would test nothing, so
a DELETE of it goes to an id that does not exist instead.
"""

from __future__ import annotations

import os
from typing import Any

import schemathesis

OWN_TOKEN_ID = os.environ.get("ROBOCOPILOT_FUZZ_TOKEN_ID", "")
NOWHERE = "00000000-0000-4000-8000-00000000dead"


@schemathesis.serializer("application/x-tar")
def _raw_bytes(ctx: Any, value: Any) -> bytes:
    """Episode archives go up as raw bytes: whatever was generated, sent as it is."""
    return value if isinstance(value, bytes) else str(value).encode()


@schemathesis.hook
def before_call(context: Any, case: Any, kwargs: dict[str, Any]) -> None:
    operation = case.operation
    if (operation.method.upper() == "DELETE" and operation.path.endswith("/tokens/{token_id}")
            and (case.path_parameters or {}).get("token_id") == OWN_TOKEN_ID):
        case.path_parameters["token_id"] = NOWHERE
