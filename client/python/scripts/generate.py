#!/usr/bin/env python3
"""Generates the checked-in gRPC code of the `canopy` package from the repository's protos.

    python3 client/python/scripts/generate.py           # rewrite src/canopy/**/*_pb2*.py(i)
    python3 client/python/scripts/generate.py --check   # fail if the checked-in code is stale

Every `proto/canopy/**/*.proto` is compiled with grpcio-tools GRPCIO_TOOLS (its bundled
protoc: no system protoc needed) into `src/`, so `canopy/v1/map.proto` becomes
`src/canopy/v1/map_pb2.py`, `map_pb2.pyi` and `map_pb2_grpc.py`, importing each other as
`canopy.v1.*`. When this interpreter lacks that exact grpcio-tools, the script makes a
virtual environment for it in `target/py-gen-venv` (pip, from PyPI) and runs itself there.
"""

from __future__ import annotations

import argparse
import difflib
import os
import subprocess
import sys
import tempfile
import venv
from pathlib import Path

# Keep in step with pyproject.toml: the `dev` extra, and the grpcio/protobuf floors (the
# generated code refuses older runtimes at import).
GRPCIO_TOOLS = "1.86.0"

PACKAGE = Path(__file__).resolve().parent.parent
REPO = PACKAGE.parent.parent
PROTO_ROOT = REPO / "proto"
OUT = PACKAGE / "src"
GEN_VENV = REPO / "target" / "py-gen-venv"
SUFFIXES = ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")


def protos() -> list[str]:
    """The proto files, relative to `proto/`, sorted."""
    found = sorted(
        p.relative_to(PROTO_ROOT).as_posix() for p in PROTO_ROOT.glob("canopy/**/*.proto")
    )
    if not found:
        sys.exit(f"generate.py: no .proto files under {PROTO_ROOT / 'canopy'}")
    return found


def generated_files(root: Path) -> dict[str, bytes]:
    """Every generated file under `root/canopy`, by path relative to `root`."""
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted((root / "canopy").rglob("*"))
        if p.is_file() and p.name.endswith(SUFFIXES)
    }


def have_tools() -> bool:
    try:
        from importlib.metadata import version

        return version("grpcio-tools") == GRPCIO_TOOLS
    except Exception:  # not installed
        return False


def reexec_in_gen_venv() -> None:
    """Runs this script again in a venv holding grpcio-tools GRPCIO_TOOLS (made if needed)."""
    python = GEN_VENV / "bin" / "python"
    if os.environ.get("CANOPY_GEN_REEXEC"):
        sys.exit(f"generate.py: {python} still lacks grpcio-tools=={GRPCIO_TOOLS}")
    if not python.exists():
        print(f"generate.py: making {GEN_VENV} for grpcio-tools=={GRPCIO_TOOLS}", file=sys.stderr)
        venv.EnvBuilder(with_pip=True, clear=True).create(GEN_VENV)
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", f"grpcio-tools=={GRPCIO_TOOLS}"],
        check=True,
    )
    env = dict(os.environ, CANOPY_GEN_REEXEC="1")
    os.execve(str(python), [str(python), __file__, *sys.argv[1:]], env)


def compile_into(out: Path) -> None:
    import grpc_tools
    from grpc_tools import protoc

    well_known = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{well_known}",
        f"--python_out={out}",
        f"--pyi_out={out}",
        f"--grpc_python_out={out}",
        *protos(),
    ]
    # protoc resolves the files against -I; run from proto/ so paths stay relative.
    cwd = os.getcwd()
    os.chdir(PROTO_ROOT)
    try:
        code = protoc.main(args)
    finally:
        os.chdir(cwd)
    if code != 0:
        sys.exit(f"generate.py: protoc failed with exit code {code}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--check",
        action="store_true",
        help="regenerate into a temporary folder and fail if it differs from the checked-in code",
    )
    check = parser.parse_args().check
    if not have_tools():
        reexec_in_gen_venv()
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        compile_into(tmp_path)
        fresh = generated_files(tmp_path)
        current = generated_files(OUT)
        if check:
            stale = sorted(
                k for k in fresh.keys() | current.keys() if fresh.get(k) != current.get(k)
            )
            if not stale:
                print(
                    f"generated code is current ({len(fresh)} files, grpcio-tools {GRPCIO_TOOLS})"
                )
                return 0
            for name in stale:
                old = current.get(name, b"").decode(errors="replace").splitlines(keepends=True)
                new = fresh.get(name, b"").decode(errors="replace").splitlines(keepends=True)
                diff = difflib.unified_diff(
                    old, new, f"checked-in/{name}", f"generated/{name}", n=1
                )
                sys.stderr.writelines(list(diff)[:40])
            print(
                f"generated code is stale: {', '.join(stale)}\n"
                "run: python3 client/python/scripts/generate.py",
                file=sys.stderr,
            )
            return 1
        for name in current.keys() - fresh.keys():
            (OUT / name).unlink()
        for name, data in fresh.items():
            path = OUT / name
            path.parent.mkdir(parents=True, exist_ok=True)
            init = path.parent / "__init__.py"
            if not init.exists():
                init.write_text('"""Generated gRPC code (scripts/generate.py)."""\n')
            path.write_bytes(data)
        print(f"wrote {len(fresh)} files under {OUT / 'canopy'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
