"""The committed gRPC code is exactly what protos/generate.py makes from the .proto."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_generated_code_is_up_to_date(tmp_path):
    spec = importlib.util.spec_from_file_location("generate", ROOT / "protos" / "generate.py")
    generate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(generate)
    fresh = generate.generate(tmp_path)
    assert fresh, "no .proto found"
    for path in fresh:
        committed = ROOT / path.relative_to(tmp_path)
        assert committed.is_file(), f"{committed} is missing: run python protos/generate.py"
        assert committed.read_bytes() == path.read_bytes(), \
            f"{committed} differs from the .proto's output: run python protos/generate.py (never edit it)"
