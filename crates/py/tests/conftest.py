"""Builds the wheel (maturin build --release) and installs it into the running interpreter's
virtualenv, once per session, unless WASD_PY_SKIP_BUILD=1 (then `import wasd` must already work).
Also locates (or builds) the `wasd` CLI for the comparison with `wasd act --json`."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
CRATE = ROOT / "crates" / "py"
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))


def _run(cmd, **kw):
    print("+", " ".join(map(str, cmd)), file=sys.stderr)
    subprocess.run([str(c) for c in cmd], check=True, **kw)


@pytest.fixture(scope="session", autouse=True)
def wheel():
    if os.environ.get("WASD_PY_SKIP_BUILD") == "1":
        return None
    if sys.prefix == sys.base_prefix:
        pytest.exit("run these tests from a virtualenv (the wheel is pip-installed into it)", 2)
    out = TARGET / "wheels"
    for old in out.glob("wasd_py-*.whl"):
        old.unlink()
    maturin = shutil.which("maturin", path=str(Path(sys.executable).parent)) or shutil.which("maturin")
    cmd = [maturin] if maturin else [sys.executable, "-m", "maturin"]
    _run(cmd + ["build", "--release", "--out", out, "-i", sys.executable], cwd=CRATE)
    whl = sorted(out.glob("wasd_py-*.whl"))[-1]
    _run([sys.executable, "-m", "pip", "install", "-q", "--force-reinstall", "--no-deps", whl])
    return whl


@pytest.fixture(scope="session")
def wasd_cli(wheel):
    exe = os.environ.get("WASD_BIN")
    if exe:
        return Path(exe)
    for t in (TARGET, ROOT / "target"):
        if (t / "release" / "wasd").is_file():
            return t / "release" / "wasd"
    _run(["cargo", "build", "--release", "-p", "wasd"], cwd=ROOT)
    return TARGET / "release" / "wasd"
