"""The generated gRPC code is what grpcio-tools makes of the vendored .proto, today."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROTO = ROOT / "app" / "api" / "proto"


def test_the_generated_code_matches_the_vendored_proto(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHON": sys.executable}
    subprocess.run(["bash", str(ROOT / "scripts" / "protoc.sh"), str(tmp_path)], check=True, env=env, cwd=ROOT)
    made = sorted(p.name for p in tmp_path.iterdir())
    assert made == sorted(p.name for p in PROTO.glob("*_pb2*"))
    for name in made:
        assert (tmp_path / name).read_bytes() == (PROTO / name).read_bytes(), name


def test_the_licence_travels_with_the_proto() -> None:
    assert "NVIDIA CORPORATION" in (PROTO / "LICENSE").read_text()
    assert "Redistribution and use in source and binary forms" in (PROTO / "grpc_service.proto").read_text()
