"""Typed exceptions: everything a `canopy.Client` call raises derives from `CanopyError`.

A status from the server (or the gRPC transport) is an `RpcError` subclass named after its
code (`InvalidArgument`, `ResourceExhausted`, `Unauthenticated`, ...) carrying the RPC's
name, the `grpc.StatusCode` and the server's message (which names the field at fault).
An argument refused before anything is sent is an `ArgumentError` (also a `ValueError`).
"""

from __future__ import annotations

import grpc


class CanopyError(Exception):
    """Base of every error this package raises. `acks`: for an error that ended
    `Client.ingest_frames`, the acknowledgements received before it (else empty)."""

    acks: tuple | list = ()


class ArgumentError(CanopyError, ValueError):
    """An argument is unusable (wrong shape, dtype, type); nothing was sent."""

    def __init__(self, argument: str, reason: str) -> None:
        super().__init__(f"invalid argument {argument}: {reason}")
        self.argument = argument
        self.reason = reason


class BadResponse(CanopyError):
    """The server's answer breaks the API's contract (a missing field, an unknown enum
    value, a count that does not match the request)."""

    def __init__(self, rpc: str, reason: str) -> None:
        super().__init__(f"{rpc}: bad response from the server: {reason}")
        self.rpc = rpc
        self.reason = reason


class NotServing(CanopyError, TimeoutError):
    """`Client.wait_until_serving` ran out of time; `last` is the last health answer (or
    why the health call failed)."""

    def __init__(self, address: str, waited_s: float, last: str) -> None:
        super().__init__(f"{address}: not SERVING after {waited_s:g} s (last: {last})")
        self.address = address
        self.waited_s = waited_s
        self.last = last


class RpcError(CanopyError):
    """A call ended with a gRPC status other than OK.

    Attributes: `rpc` (the method, as named in the proto), `code` (a `grpc.StatusCode`),
    `message` (the status message: the server's words), and `acks` (for `IngestScans`: the
    acknowledgements received before the failure, each for a frame that stays applied).
    """

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, rpc: str, message: str, code: grpc.StatusCode | None = None) -> None:
        if code is not None:
            self.code = code
        super().__init__(f"{rpc}: {self.code.name}: {message}")
        self.rpc = rpc
        self.message = message


class Cancelled(RpcError):
    code = grpc.StatusCode.CANCELLED


class Unknown(RpcError):
    code = grpc.StatusCode.UNKNOWN


class InvalidArgument(RpcError):
    code = grpc.StatusCode.INVALID_ARGUMENT


class DeadlineExceeded(RpcError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED


class NotFound(RpcError):
    code = grpc.StatusCode.NOT_FOUND


class AlreadyExists(RpcError):
    code = grpc.StatusCode.ALREADY_EXISTS


class PermissionDenied(RpcError):
    code = grpc.StatusCode.PERMISSION_DENIED


class ResourceExhausted(RpcError):
    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class FailedPrecondition(RpcError):
    code = grpc.StatusCode.FAILED_PRECONDITION


class Aborted(RpcError):
    code = grpc.StatusCode.ABORTED


class OutOfRange(RpcError):
    code = grpc.StatusCode.OUT_OF_RANGE


class Unimplemented(RpcError):
    code = grpc.StatusCode.UNIMPLEMENTED


class Internal(RpcError):
    code = grpc.StatusCode.INTERNAL


class Unavailable(RpcError):
    code = grpc.StatusCode.UNAVAILABLE


class DataLoss(RpcError):
    code = grpc.StatusCode.DATA_LOSS


class Unauthenticated(RpcError):
    code = grpc.StatusCode.UNAUTHENTICATED


BY_CODE: dict[grpc.StatusCode, type[RpcError]] = {
    cls.code: cls
    for cls in (
        Cancelled,
        Unknown,
        InvalidArgument,
        DeadlineExceeded,
        NotFound,
        AlreadyExists,
        PermissionDenied,
        ResourceExhausted,
        FailedPrecondition,
        Aborted,
        OutOfRange,
        Unimplemented,
        Internal,
        Unavailable,
        DataLoss,
        Unauthenticated,
    )
}


def from_grpc(rpc: str, error: grpc.RpcError) -> RpcError:
    """The typed exception for a failed call (`grpc.RpcError` raised by a stub)."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    message = error.details() if hasattr(error, "details") else str(error)
    cls = BY_CODE.get(code, Unknown)
    return cls(rpc, message or "", code)
