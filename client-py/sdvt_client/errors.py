"""Server errors as Python exceptions carrying the server's code and message."""

from __future__ import annotations

from typing import Any

import grpc


class SdvtError(Exception):
    """An error answered by sdvt-server (or the transport to it).

    `code` is the gRPC status name (INVALID_ARGUMENT, NOT_FOUND, FAILED_PRECONDITION,
    RESOURCE_EXHAUSTED, UNAUTHENTICATED, UNAVAILABLE, ...), the same on both transports;
    `field` names the offending request field when the server said which; `http_status` is set
    for REST answers."""

    def __init__(self, code: str, message: str, *, field: str | None = None, http_status: int | None = None):
        self.code = code
        self.message = message
        self.field = field
        self.http_status = http_status
        where = f" (field `{field}`)" if field else ""
        super().__init__(f"{code}: {message}{where}")


# The trailer in which the server names the offending request field (docs/serving.md, "Error messages").
FIELD_METADATA_KEY = "sdvt-error-field"


def _field_of(error: grpc.RpcError) -> str | None:
    trailing = getattr(error, "trailing_metadata", None)
    metadata = (trailing() if callable(trailing) else None) or ()
    return next((value for key, value in metadata if key == FIELD_METADATA_KEY), None)


def from_rpc_error(error: grpc.RpcError, context: str) -> SdvtError:
    """Wrap a grpc error; `context` says what the client was doing."""
    code = error.code() if hasattr(error, "code") else None
    details = error.details() if hasattr(error, "details") else str(error)
    name = code.name if code is not None else "UNKNOWN"
    if name == "UNAVAILABLE":
        details = f"the server is unreachable or went away while {context}: {details}"
    elif name == "DEADLINE_EXCEEDED":
        details = f"no answer in time while {context}: {details}"
    return SdvtError(name, details or context, field=_field_of(error))


def from_http_response(response: Any) -> SdvtError:
    """Wrap a REST error answer `{error: {code, message, field}}` (a requests.Response)."""
    try:
        body = response.json()["error"]
        return SdvtError(body["code"], body["message"], field=body.get("field"), http_status=response.status_code)
    except (ValueError, KeyError, TypeError):
        return SdvtError(
            "UNKNOWN", f"HTTP {response.status_code}: {response.text[:500]}", http_status=response.status_code
        )
