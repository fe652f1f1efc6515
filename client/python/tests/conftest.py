"""Fixtures: a real `canopy-server serve` on 127.0.0.1:0, and the shared recordings.

The binary is `$CANOPY_SERVER`, else `target/release/canopy-server` of the repository
(`cargo build --release -p canopy-server` makes it). The recordings are `../shared/data`
from the repository root (`$CANOPY_DATA` overrides).
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

import canopy

REPO = Path(__file__).resolve().parents[3]
DATA = Path(os.environ.get("CANOPY_DATA", REPO.parent / "shared" / "data"))
SERVER = Path(os.environ.get("CANOPY_SERVER", REPO / "target" / "release" / "canopy-server"))
START_TIMEOUT_S = 30


class Server:
    """A `canopy-server serve` process; its output is kept in `output`."""

    def __init__(self, *args: str) -> None:
        if not SERVER.exists():
            raise RuntimeError(
                f"{SERVER} missing: cargo build --release -p canopy-server (or set CANOPY_SERVER)"
            )
        self.process = subprocess.Popen(
            [str(SERVER), "serve", "--listen", "127.0.0.1:0", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.output: list[str] = []
        self._listening = threading.Event()
        self.addr = ""
        # Drains the output all along (the server logs there too), noting the address.
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if not self._listening.wait(START_TIMEOUT_S) or not self.addr:
            self.stop()
            raise RuntimeError("canopy-server did not start:\n" + "".join(self.output))

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.output.append(line)
            if line.startswith("listening on ") and not self.addr:
                self.addr = line.split()[-1]
                self._listening.set()
        self._listening.set()

    @property
    def port(self) -> int:
        return int(self.addr.rsplit(":", 1)[1])

    def client(self, **kwargs) -> canopy.Client:
        return canopy.Client(self.addr, **kwargs)

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._reader.join(5)


@pytest.fixture
def start_server():
    """Starts servers with the given `serve` flags; stops them after the test."""
    servers: list[Server] = []

    def start(*args: str) -> Server:
        s = Server(*args)
        servers.append(s)
        return s

    yield start
    for s in servers:
        s.stop()


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    s.stop()


def kitti_frames(name: str) -> list[canopy.Frame]:
    """The KITTI layout of a recording: sensor-frame points (x, y, z of each .bin) and the
    sensor-to-world pose of its poses.txt row."""
    folder = DATA / name
    poses = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    frames = []
    for i, m in enumerate(poses):
        points = np.fromfile(folder / "velodyne" / f"{i:06d}.bin", dtype="<f4").reshape(-1, 4)[
            :, :3
        ]
        frames.append(canopy.Frame(points, pose=canopy.Pose.from_matrix(m)))
    return frames
