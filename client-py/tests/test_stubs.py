"""The committed gRPC stubs are the ones the proto generates (regenerate: scripts/gen_stubs.py)."""

import importlib.util
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
SCRIPT = HERE.parent / "scripts" / "gen_stubs.py"
COMMITTED = HERE.parent / "src" / "skilldiffuser_client" / "_pb"


def test_stubs_match_the_proto(tmp_path):
    spec = importlib.util.spec_from_file_location("gen_stubs", SCRIPT)
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    gen.generate(tmp_path)
    for name in ["policy_pb2.py", "policy_pb2_grpc.py", "policy_pb2.pyi"]:
        fresh, committed = (tmp_path / name).read_text(), (COMMITTED / name).read_text()
        assert fresh == committed, f"{name} is stale: run {SCRIPT}"
