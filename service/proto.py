"""Generated gRPC code, built from ``protos/cddm/v1/predictor.proto`` with
grpcio-tools into ``service/_generated/`` (git-ignored, never edited).

``python -m service.proto`` runs the generator (``make`` and the Docker build
do it at install time); ``load()`` regenerates when the output is missing or
older than the .proto, and uses the generated files as they are where the
.proto is not shipped (an installed image). The include path is the proto's
own folder, so the modules are top-level ``predictor_pb2*`` (an include of
``protos/`` would make them ``cddm.v1.*`` and shadow this project's package).
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

RELATIVE = Path("protos") / "cddm" / "v1" / "predictor.proto"
OUT = Path(__file__).resolve().parent / "_generated"


def proto_path() -> Path | None:
    """The .proto in the source tree (next to this package, else the working directory)."""
    for base in (Path(__file__).resolve().parent.parent, Path.cwd()):
        if (base / RELATIVE).is_file():
            return base / RELATIVE
    return None


def generate(proto: Path | None = None) -> None:
    from grpc_tools import protoc

    proto = proto or proto_path()
    if proto is None:
        raise FileNotFoundError(f"{RELATIVE} not found; run from the repository root")
    OUT.mkdir(exist_ok=True)
    args = [
        "grpc_tools.protoc",
        f"-I{proto.parent}",
        f"--python_out={OUT}",
        f"--grpc_python_out={OUT}",
        f"--pyi_out={OUT}",
        str(proto),
    ]
    if protoc.main(args) != 0:
        raise RuntimeError(f"protoc failed on {proto}")


def load() -> tuple[ModuleType, ModuleType]:
    """(predictor_pb2, predictor_pb2_grpc), generating them first if needed."""
    pb2 = OUT / "predictor_pb2.py"
    proto = proto_path()
    if proto is not None and (not pb2.is_file() or pb2.stat().st_mtime < proto.stat().st_mtime):
        generate(proto)
    elif not pb2.is_file():
        raise RuntimeError(
            f"generated gRPC code missing in {OUT} and {RELATIVE} not found; "
            "run `python -m service.proto` from the repository root"
        )
    if str(OUT) not in sys.path:
        sys.path.insert(0, str(OUT))
    return importlib.import_module("predictor_pb2"), importlib.import_module("predictor_pb2_grpc")


if __name__ == "__main__":
    generate()
    print(f"generated {sorted(p.name for p in OUT.glob('predictor_pb2*'))} in {OUT}")
