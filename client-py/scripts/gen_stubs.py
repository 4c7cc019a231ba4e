"""Regenerates the gRPC stubs in src/skilldiffuser_client/_pb from proto/ (needs grpcio-tools).

The generated `policy_pb2_grpc.py` imports its sibling by the proto's package path
(`from skilldiffuser.v1 import policy_pb2`), which is not an importable package here; the import
is rewritten to a relative one so the stubs work inside `skilldiffuser_client._pb`.
"""

from __future__ import annotations

import pathlib
import sys
import tempfile

from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "client-py" / "src" / "skilldiffuser_client" / "_pb"


def generate(out: pathlib.Path) -> None:
    """Writes policy_pb2.py, policy_pb2.pyi and policy_pb2_grpc.py into `out`."""
    with tempfile.TemporaryDirectory() as tmp:
        args = ["protoc", f"-I{ROOT / 'proto'}", f"--python_out={tmp}", f"--pyi_out={tmp}",
                f"--grpc_python_out={tmp}", "skilldiffuser/v1/policy.proto"]
        if protoc.main(args) != 0:
            sys.exit("protoc failed")
        gen = pathlib.Path(tmp) / "skilldiffuser" / "v1"
        out.mkdir(parents=True, exist_ok=True)
        for name in ["policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py"]:
            text = (gen / name).read_text()
            text = text.replace("from skilldiffuser.v1 import policy_pb2", "from . import policy_pb2")
            (out / name).write_text(text)
        (out / "__init__.py").write_text('"""Generated gRPC stubs (scripts/gen_stubs.py)."""\n')


if __name__ == "__main__":
    generate(pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else OUT)
