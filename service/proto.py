"""Generated gRPC code, built from ``protos/cddm/v1/predictor.proto`` with
grpcio-tools into ``service/_generated/`` (git-ignored, never edited).

``python -m service.proto`` runs the generator (``make`` does it at install);
``load()`` regenerates when the output is missing or older than the .proto.
The include path is the proto's own folder so the generated modules are
top-level ``predictor_pb2*`` (an include of ``protos/`` would make them
``cddm.v1.*`` and shadow this project's ``cddm`` package).
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parent.parent
PROTO = ROOT / "protos" / "cddm" / "v1" / "predictor.proto"
OUT = Path(__file__).resolve().parent / "_generated"


def generate() -> None:
    from grpc_tools import protoc

    OUT.mkdir(exist_ok=True)
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO.parent}",
        f"--python_out={OUT}",
        f"--grpc_python_out={OUT}",
        f"--pyi_out={OUT}",
        str(PROTO),
    ]
    if protoc.main(args) != 0:
        raise RuntimeError(f"protoc failed on {PROTO}")


def load() -> tuple[ModuleType, ModuleType]:
    """(predictor_pb2, predictor_pb2_grpc), generating them first if needed."""
    pb2 = OUT / "predictor_pb2.py"
    if not pb2.is_file() or pb2.stat().st_mtime < PROTO.stat().st_mtime:
        generate()
    if str(OUT) not in sys.path:
        sys.path.insert(0, str(OUT))
    return importlib.import_module("predictor_pb2"), importlib.import_module("predictor_pb2_grpc")


if __name__ == "__main__":
    generate()
    print(f"generated {sorted(p.name for p in OUT.glob('predictor_pb2*'))} from {PROTO.name}")
