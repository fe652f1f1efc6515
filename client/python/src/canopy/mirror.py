"""`MapMirror`: a local copy of a box of the server's map, kept current by `SubscribeChanges`.

    mirror = canopy.MapMirror(client, (-20, -20, -3), (20, 20, 3))
    mirror.wait_for_version(ack.map_version, timeout_s=5)
    states = mirror.query_boxes(boxes_n_by_6)     # answered locally, no call to the server
    points = mirror.query_points(points_n_by_3)

The mirror holds the bricks (8 x 8 x 8 voxels, keys `>> 3`) that overlap its box, each as a
float32 array of 512 log-odds (NaN: unknown), with exactly the server's values at the map
version it reports (`version`). A background thread reads the stream: the messages of one
version are gathered and applied at once, so a query never sees half a version; a full
state (at the start, after a reset, an import, a box clear, or a resubscription) replaces
everything. When the stream ends (the server restarts, the mirror fell behind and got
ABORTED), the thread subscribes again for the full state, waiting 50 ms and doubling up to
2 s between failed tries; `resyncs` counts that, `last_error` says why.

Queries follow the server's: a box covers the voxels overlapping its interior, and is
occupied if one is, else unknown if one is, else free; a voxel is occupied when its
log-odds is >= the server's threshold. Voxels outside the mirrored bricks are unknown. The
Python package has no planner: plan through `Client.plan`, or with the Rust `MapMirror`
(feature `mirror`), which holds an engine map and runs the planner locally.
"""

from __future__ import annotations

import math
import threading
import time

import grpc
import numpy as np

from . import errors
from .records import Occupancy, PointStates
from .v1 import map_pb2 as pb

_RPC = "SubscribeChanges"
_FIRST_RETRY_S = 0.05
_LAST_RETRY_S = 2.0


def _brick_values(b: pb.VoxelBrick) -> np.ndarray | None:
    """The 512 log-odds of a brick (NaN unknown), or None when every voxel is unknown."""
    kind = b.WhichOneof("content")
    if kind == "uniform_logodds":
        return np.full(512, b.uniform_logodds, dtype=np.float32)
    if kind is None:
        return None
    mask = b.voxels.known_mask
    if len(mask) != 64 or len(b.voxels.logodds_f32) % 4:
        raise errors.BadResponse(_RPC, "bricks.voxels: a 64-byte mask and f32 values expected")
    known = np.unpackbits(np.frombuffer(mask, dtype=np.uint8), bitorder="little").astype(bool)
    values = np.frombuffer(b.voxels.logodds_f32, dtype="<f4")
    if int(known.sum()) != len(values):
        raise errors.BadResponse(
            _RPC, f"bricks.voxels: {int(known.sum())} voxels known, {len(values)} values"
        )
    out = np.full(512, np.nan, dtype=np.float32)
    out[known] = values
    return out


class _State:
    """What one full state and the changes after it build."""

    def __init__(self, start: pb.FullStateStart, version: int) -> None:
        self.resolution_m = start.resolution_m
        self.inv = 1.0 / start.resolution_m
        self.threshold = np.float32(start.occupancy_threshold_logodds)
        self.bricks: dict[tuple[int, int, int], np.ndarray] = {}
        self.version = version

    def apply(self, parts: list[pb.MapChange]) -> None:
        for m in parts:
            for b in m.bricks:
                c = (b.coord.x, b.coord.y, b.coord.z)
                v = _brick_values(b)
                if v is None:
                    self.bricks.pop(c, None)
                else:
                    self.bricks[c] = v
            for blk in m.blocks:
                value = np.float32(blk.logodds)
                for z in range(blk.min.z, blk.max.z + 1):
                    for y in range(blk.min.y, blk.max.y + 1):
                        for x in range(blk.min.x, blk.max.x + 1):
                            self.bricks[(x, y, z)] = np.full(512, value, dtype=np.float32)
        self.version = parts[0].map_version

    def logodds(self, key: tuple[int, int, int]) -> float:
        brick = self.bricks.get((key[0] >> 3, key[1] >> 3, key[2] >> 3))
        if brick is None:
            return math.nan
        i = (key[0] & 7) | (key[1] & 7) << 3 | (key[2] & 7) << 6
        return float(brick[i])

    def box(self, lo: list[int], hi: list[int]) -> Occupancy:
        unknown = False
        for bz in range(lo[2] >> 3, (hi[2] >> 3) + 1):
            for by in range(lo[1] >> 3, (hi[1] >> 3) + 1):
                for bx in range(lo[0] >> 3, (hi[0] >> 3) + 1):
                    brick = self.bricks.get((bx, by, bz))
                    if brick is None:
                        unknown = True
                        continue
                    cube = brick.reshape(8, 8, 8)  # [z][y][x]
                    sl = tuple(
                        slice(max(lo[a] - 8 * b, 0), min(hi[a] - 8 * b, 7) + 1)
                        for a, b in ((2, bz), (1, by), (0, bx))
                    )
                    part = cube[sl]
                    if np.any(part >= self.threshold):
                        return Occupancy.OCCUPIED
                    unknown = unknown or bool(np.isnan(part).any())
        return Occupancy.UNKNOWN if unknown else Occupancy.FREE


class MapMirror:
    """A local copy of the box `[min_m, max_m]` of `client`'s map (see the module docs).
    Blocks until the full state is applied; `close()` (or `with`) stops it."""

    def __init__(self, client, min_m, max_m, *, timeout_s: float = 30.0) -> None:
        box = np.asarray([*min_m, *max_m], dtype=np.float64)
        if box.shape != (6,):
            raise errors.ArgumentError("min_m, max_m", "three coordinates each")
        self._request = pb.SubscribeChangesRequest(
            box=pb.Box(
                min_m=pb.Vec3(x=box[0], y=box[1], z=box[2]),
                max_m=pb.Vec3(x=box[3], y=box[4], z=box[5]),
            ),
            full_state=pb.FullState(),
        )
        self._stub = client.map_stub
        self._cond = threading.Condition()
        self._state: _State | None = None
        self._closed = False
        self._call = None
        self.resyncs = 0
        self.last_error: str | None = None
        self._failure: errors.CanopyError | None = None
        self._thread = threading.Thread(target=self._follow, daemon=True)
        self._thread.start()
        with self._cond:
            self._cond.wait_for(lambda: self._state is not None or self._failure, timeout_s)
            if self._failure is not None:
                self.close()
                raise self._failure
            if self._state is None:
                self.close()
                raise errors.DeadlineExceeded(_RPC, f"no full state within {timeout_s} s")

    # -- the stream ------------------------------------------------------------------

    def _follow(self) -> None:
        retry = _FIRST_RETRY_S
        first = True
        while not self._closed:
            try:
                self._call = self._stub.SubscribeChanges(self._request)
                parts: list[pb.MapChange] = []
                for m in self._call:
                    parts.append(m)
                    if m.more:
                        continue
                    self._apply(parts)
                    parts = []
                    retry = _FIRST_RETRY_S
                    first = False
                raise errors.BadResponse(_RPC, "the stream ended")
            except grpc.RpcError as e:
                failure = errors.from_grpc(_RPC, e)
            except errors.CanopyError as e:
                failure = e
            if self._closed:
                return
            with self._cond:
                self.last_error = str(failure)
                if first and isinstance(failure, errors.InvalidArgument):
                    self._failure = failure
                    self._cond.notify_all()
                    return
                self.resyncs += 0 if first else 1
            time.sleep(retry)
            retry = min(retry * 2, _LAST_RETRY_S)

    def _apply(self, parts: list[pb.MapChange]) -> None:
        if parts[0].HasField("full_state"):
            fresh = _State(parts[0].full_state, parts[0].map_version)
            fresh.apply(parts)
            with self._cond:
                self._state = fresh
                self._cond.notify_all()
            return
        with self._cond:
            if self._state is None:
                return
            self._state.apply(parts)
            self._cond.notify_all()

    def close(self) -> None:
        """Stops following the server."""
        self._closed = True
        if self._call is not None:
            self._call.cancel()
        self._thread.join(5)

    def __enter__(self) -> MapMirror:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- what it holds ---------------------------------------------------------------

    @property
    def version(self) -> int:
        """The map version held."""
        with self._cond:
            return self._state.version if self._state else 0

    @property
    def resolution_m(self) -> float:
        with self._cond:
            return self._state.resolution_m if self._state else math.nan

    def wait_for_version(self, version: int, *, timeout_s: float = 10.0) -> int:
        """Waits until the mirror holds `version` or later; returns the version held.
        Raises `DeadlineExceeded` naming both versions."""
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._state is not None and self._state.version >= version, timeout_s
            )
            held = self._state.version if self._state else 0
        if not ok:
            raise errors.DeadlineExceeded(
                _RPC, f"the mirror holds map version {held}, not yet {version}"
            )
        return held

    def _keys(self, c: np.ndarray, inv: float) -> np.ndarray:
        return np.floor(inv * c).astype(np.int64)

    def query_points(self, points) -> PointStates:
        """The state and log-odds of the voxel holding each of the (N, 3) points (log-odds
        0 where unknown, as the server answers)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(p).all():
            raise errors.ArgumentError("points", "coordinates must be finite")
        with self._cond:
            s = self._state
            assert s is not None
            keys = self._keys(p, s.inv)
            values = np.array([s.logodds(tuple(k)) for k in keys], dtype=np.float32)
            threshold, version = s.threshold, s.version
        known = ~np.isnan(values)
        states = np.where(
            known,
            np.where(values >= threshold, Occupancy.OCCUPIED, Occupancy.FREE),
            Occupancy.UNKNOWN,
        ).astype(np.uint8)
        return PointStates(states, np.where(known, values, 0).astype(np.float32), version)

    def query_boxes(self, boxes) -> np.ndarray:
        """The state of each box of the (N, 6) array [min_x, min_y, min_z, max_x, max_y,
        max_z]: a uint8 array of `Occupancy` values, as `Client.query_boxes` answers."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 6)
        if not np.isfinite(b).all():
            raise errors.ArgumentError("boxes", "coordinates must be finite")
        if (b[:, :3] > b[:, 3:]).any():
            raise errors.ArgumentError("boxes", "min must not exceed max on any axis")
        out = np.empty(len(b), dtype=np.uint8)
        with self._cond:
            s = self._state
            assert s is not None
            for i, row in enumerate(b):
                lo = [math.floor(s.inv * row[a]) for a in range(3)]
                hi = [
                    lo[a]
                    if row[a] == row[a + 3]
                    else max(math.ceil(s.inv * row[a + 3]) - 1, lo[a])
                    for a in range(3)
                ]
                out[i] = s.box(lo, hi)
        return out
