"""Generate the gRPC/protobuf modules of `sdvt_client` from `proto/` (the only definition of the
wire format). Run by the project's setup and by every package build (setup.py); never edit the
output.

    python client-py/generate_stubs.py [--proto-root DIR]

The modules land flat in `sdvt_client/_proto/` with the generated cross-import made relative,
so the package needs no top-level `sdvt` module on `sys.path`.
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO_FILE = "sdvt/v1/policy.proto"
OUT = HERE / "sdvt_client" / "_proto"
STAMP = OUT / ".source-sha256"


def default_proto_root() -> Path:
    """`proto/` beside this file in an sdist (which carries a copy), else the repository's."""
    carried = HERE / "proto"
    return carried if (carried / PROTO_FILE).exists() else HERE.parent / "proto"


def generate(proto_root: Path | None = None, out: Path = OUT) -> bool:
    """Regenerate when the proto changed (or the output is missing); True if it wrote files."""
    root = (proto_root or default_proto_root()).resolve()
    source = root / PROTO_FILE
    if not source.exists():
        raise FileNotFoundError(f"{source} is missing: the stubs are generated from the repository's proto/")
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    stamp = out / STAMP.name
    if stamp.exists() and stamp.read_text().strip() == digest and (out / "policy_pb2_grpc.py").exists():
        return False
    from grpc_tools import protoc

    include = Path(protoc.__file__).parent / "_proto"
    with tempfile.TemporaryDirectory() as tmp:
        args = ["protoc", f"-I{root}", f"-I{include}", f"--python_out={tmp}", f"--pyi_out={tmp}"]
        args += [f"--grpc_python_out={tmp}", str(source)]
        if protoc.main(args) != 0:
            raise RuntimeError(f"grpc_tools.protoc failed on {source}")
        generated = Path(tmp) / "sdvt" / "v1"
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)
        for name in ["policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py"]:
            text = (generated / name).read_text()
            text = text.replace("from sdvt.v1 import policy_pb2", "from . import policy_pb2")
            (out / name).write_text(text)
    (out / "__init__.py").write_text(f'"""Generated from proto/{PROTO_FILE} by generate_stubs.py; do not edit."""\n')
    stamp.write_text(digest + "\n")
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--proto-root", type=Path, default=None, help="folder holding sdvt/v1/policy.proto")
    args = parser.parse_args()
    wrote = generate(args.proto_root)
    print(f"sdvt_client stubs {'generated' if wrote else 'up to date'} in {OUT}")


if __name__ == "__main__":
    main()
