"""Regenerates the committed gRPC stubs in src/vla_serve/_proto from proto/ (repository root).

    python clients/python/generate_stubs.py [OUT_DIR]

Needs grpcio-tools (the `dev` extra). The stubs are committed so that installing the
package needs no code generation; tests/test_stubs.py fails when they drift from proto/.
"""

import pathlib
import shutil
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent.parent / "proto"
PROTO = "vla/v1/policy.proto"
DEFAULT_OUT = HERE / "src" / "vla_serve" / "_proto"


def generate(out: pathlib.Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(
            [
                sys.executable, "-m", "grpc_tools.protoc",
                f"-I{PROTO_ROOT}",
                f"--python_out={tmp}",
                f"--pyi_out={tmp}",
                f"--grpc_python_out={tmp}",
                PROTO,
            ],
            check=True,
        )
        generated = pathlib.Path(tmp) / "vla" / "v1"
        for name in ("policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py"):
            text = (generated / name).read_text()
            # protoc writes an absolute import of the proto package; the stubs live
            # inside vla_serve._proto, so make it relative.
            text = text.replace(
                "from vla.v1 import policy_pb2 as", "from . import policy_pb2 as"
            )
            (out / name).write_text(text)


if __name__ == "__main__":
    generate(pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_OUT)
