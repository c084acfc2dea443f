"""Shared by the export and distillation tests: the seeded tiny OpenVLA-layout checkpoint, its
export with ``wasd-export openvla`` (built once per session) and the ``wasd`` binary."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from wasd_export import tiny_checkpoint
from wasd_export.cli import main as cli_main

REPO = Path(__file__).resolve().parents[3]


def wasd_bin() -> Path | None:
    """``$WASD_BIN``, else a release or debug build in ``target/``, else ``wasd`` on the PATH."""
    env = os.environ.get("WASD_BIN")
    if env:
        return Path(env)
    for p in (REPO / "target" / "release" / "wasd", REPO / "target" / "debug" / "wasd"):
        if p.exists():
            return p
    return shutil.which("wasd") and Path(shutil.which("wasd"))


@pytest.fixture(scope="session")
def ckpt(tmp_path_factory) -> Path:
    return tiny_checkpoint.build(tmp_path_factory.mktemp("ckpt") / "tiny-openvla", seed=0)


@pytest.fixture(scope="session")
def target(ckpt, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "target"
    assert cli_main(["openvla", str(ckpt), str(out), "--unnorm-key", "libero_object_no_noops"]) == 0
    return out
