"""Fixture checks that need the export toolchain (torch); skipped where torch is not installed.

* ONNX Runtime on the committed fixtures reproduces reference.safetensors (the exporter's own
  parity routine, the one whose numbers are written into reference.json);
* rebuilding from the seed reproduces the committed fixtures (bytes where the platform allows,
  tokens and tensors within tolerance otherwise).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("onnx")

from fixture_utils import FIXTURES, TOL, load_reference  # noqa: E402
from wasd_train import export_fixtures as ef  # noqa: E402
from wasd_train.models import TinyDims  # noqa: E402


def test_onnxruntime_reproduces_committed_references():
    r, _ = load_reference()
    res = ef.check_parity(FIXTURES, {k: torch.from_numpy(v) for k, v in r.items()}, TinyDims())
    assert res["ar_tokens_equal"]
    for k, v in res.items():
        if k.startswith("max_abs"):
            assert v <= TOL, (k, v)


def test_committed_onnx_files_carry_the_contract():
    m = json.loads((FIXTURES / "manifest.json").read_text())
    d = json.loads((FIXTURES / "drafter" / "manifest.json").read_text())
    tensors = {**m["tensors"], **{"drafter/" + k: v for k, v in d["tensors"].items()}}
    for rel, spec in ef.contract(TinyDims()).items():
        want = {io: [{"name": n, "dtype": t, "shape": s} for n, t, s in spec[io]] for io in ("inputs", "outputs")}
        assert tensors[rel] == want, rel
        assert ef.onnx_tensors(FIXTURES / rel) == want, rel


@pytest.mark.slow
def test_rebuild_from_seed_reproduces_committed_fixtures(tmp_path):
    out = tmp_path / "tiny"
    ef.build(out, seed=0, log=lambda *_: None)
    for name in ("tokenizer.json", "manifest.json", "drafter/manifest.json"):
        assert (out / name).read_text() == (FIXTURES / name).read_text(), name
    new, _ = load_reference(out)
    old, _ = load_reference()
    assert set(new) == set(old)
    for k in old:
        if old[k].dtype.kind in "iu":
            assert np.array_equal(new[k], old[k]), k
        else:
            # relative to the tensor's scale: the drafter's prefill logits (scale 10.9) came back
            # 1.33e-3 apart when rebuilt with torch 2.15.0 on an AMD EPYC (AVX2) VM (2026-12-17):
            # CPU kernels that sum in another order drift that much through the build's training steps
            # (attention-bias masks hold float32's extremes: those entries must match exactly)
            mask = ~(np.abs(old[k]) < 1e30)
            assert np.array_equal(new[k][mask], old[k][mask]), k
            values = np.abs(old[k][~mask])
            scale = max(1.0, float(values.max(initial=0.0)))
            assert np.max(np.abs(new[k] - old[k])[~mask], initial=0.0) <= 1e-3 * scale, k
    same = [p.relative_to(FIXTURES).as_posix() for p in sorted(FIXTURES.rglob("*"))
            if p.is_file() and (out / p.relative_to(FIXTURES)).read_bytes() == p.read_bytes()]
    print(f"byte-identical on rebuild: {len(same)} files: {same}")
