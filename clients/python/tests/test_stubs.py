"""The committed stubs must match what generate_stubs.py makes from proto/ today."""

import importlib.util
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
COMMITTED = HERE.parent / "src" / "vla_serve" / "_proto"


def test_stubs_match_proto(tmp_path):
    spec = importlib.util.spec_from_file_location("generate_stubs", HERE.parent / "generate_stubs.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    gen.generate(tmp_path)
    for name in ("policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py"):
        fresh = (tmp_path / name).read_text()
        committed = (COMMITTED / name).read_text()
        assert fresh == committed, f"{name} is stale: run python clients/python/generate_stubs.py"
