"""Where the repository's reference data and reference implementations are: the tests
run from a clone (`scripts/test-python`), against the wheel installed in a fresh venv."""

import os
import pathlib
import sys

REPO = pathlib.Path(__file__).resolve().parents[2]
TESTDATA = REPO / "testdata"
EVAL_FIXTURE = REPO / "crates" / "eval" / "tests" / "fixtures" / "omni3d_eval.json"

# pycocotools' COCOeval set up as Omni3D's evaluator with an exact half-space 3D IoU
# (scripts/eval_vs_pycocotools.py), and the random case generator of its fixture.
sys.path.insert(0, str(REPO / "scripts"))
sys.path.insert(0, str(REPO / "scripts" / "fixtures"))


def la3d_binary() -> pathlib.Path:
    path = pathlib.Path(os.environ.get("LA3D_BIN", REPO / "target" / "debug" / "la3d"))
    if not path.exists():
        raise FileNotFoundError(f"{path}: the la3d binary (cargo build -p la3d, or set LA3D_BIN)")
    return path


def pytest_sessionstart(session):
    import la3d

    # The wheel under test, not the source folder beside these tests (which has no
    # native module).
    if pathlib.Path(la3d.__file__).resolve().is_relative_to(REPO / "python"):
        raise RuntimeError(f"la3d imported from the source tree ({la3d.__file__}), not the installed wheel")
