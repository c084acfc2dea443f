"""fixtures/tiny-proprio: ONNX Runtime reproduces its references, and the generator reproduces it."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from fixture_utils import FIXTURES, TOL, load_reference, session  # noqa: E402

PROPRIO = FIXTURES.parent / "tiny-proprio"


def test_onnxruntime_reproduces_the_proprio_references():
    r, meta = load_reference(PROPRIO)
    s = session(PROPRIO / "vision_encoder.onnx")
    got = {}
    for state in ("open", "closed"):
        got[state] = s.run(None, {"pixel_values": r["pixel_values"], "proprio": r[f"{state}.proprio"]})[0]
        assert np.max(np.abs(got[state] - r[f"{state}.image_features"])) <= TOL, state
    assert np.max(np.abs(got["open"] - got["closed"])) > 0.1  # the state moves the image tokens
    tiny, _ = load_reference(FIXTURES)
    assert np.array_equal(r["pixel_values"], tiny["pixel_values"]) and np.array_equal(r["input_ids"], tiny["input_ids"])
    m = json.loads((PROPRIO / "manifest.json").read_text())
    assert m["proprio"]["dim"] == 2 and "world_bias" not in m
    for role, f in m["files"].items():
        assert (PROPRIO / f).is_file(), role


@pytest.mark.slow
def test_the_generator_reproduces_the_committed_proprio_fixture(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    from wasd_train import export_proprio_fixture as epf

    out = tmp_path / "tiny-proprio"
    epf.build(FIXTURES, out, log=lambda *_: None)
    # the manifest's relative paths resolve beside fixtures/tiny only; the text must match
    assert (out / "manifest.json").read_text() == (PROPRIO / "manifest.json").read_text()
    new, _ = load_reference(out)
    old, _ = load_reference(PROPRIO)
    assert set(new) == set(old)
    for k in old:
        if old[k].dtype.kind in "iu":
            assert np.array_equal(new[k], old[k]), k
        else:
            assert np.max(np.abs(new[k] - old[k])) <= 1e-3 * max(1.0, float(np.abs(old[k]).max())), k
