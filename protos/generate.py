"""Generate the Python gRPC code from protos/ into the package (never edit the output).

    python protos/generate.py [--out DIR]

The proto package path is the Python import path: protos/aec_dist/v1/status.proto ->
aec_dist/v1/status_pb2.py, status_pb2_grpc.py (and .pyi stubs). The generated files
are committed; tests/test_protos.py regenerates into a temporary folder and checks
that nothing changes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROTOS = ROOT / "protos"


def generate(out: Path) -> list[Path]:
    from grpc_tools import protoc

    protos = sorted(PROTOS.rglob("*.proto"))
    include = Path(protoc.__file__).parent / "_proto"
    args = ["protoc", f"-I{PROTOS}", f"-I{include}", f"--python_out={out}", f"--pyi_out={out}",
            f"--grpc_python_out={out}", *map(str, protos)]
    if protoc.main(args) != 0:
        raise RuntimeError("protoc failed: " + " ".join(args))
    stems = [p.relative_to(PROTOS).with_suffix("") for p in protos]
    return [out / f"{stem}{suffix}" for stem in stems for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT)
    args = parser.parse_args()
    for path in generate(args.out):
        print("wrote", path.relative_to(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
