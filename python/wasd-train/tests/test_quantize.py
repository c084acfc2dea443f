"""scripts/quantize-graphs.py on fixtures/tiny: int8 graphs keep the model contract and stay close
to the float graphs (docs/results/int8.md)."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxruntime.quantization")
from safetensors.numpy import load_file  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
TINY = ROOT / "fixtures" / "tiny"
SCRIPT = ROOT / "scripts" / "quantize-graphs.py"
# Bound on the decoder's prefill logits on the recorded reference (|logits| up to ~11 there);
# measured 0.10 per-tensor and below that per-channel on the seeded tiny weights.
LOGIT_BOUND = 0.2
INT8_OPS = {"DynamicQuantizeLinear", "MatMulInteger", "DynamicQuantizeMatMul"}


def quantize(out, *extra, src=TINY):
    return subprocess.run([sys.executable, str(SCRIPT), str(src), str(out), "--per-channel",
                           "--greedy-cases", "1", *extra], capture_output=True, text=True)


def io(path):
    m = onnx.load(str(path))

    def sig(vs):
        return [(v.name, v.type.tensor_type.elem_type,
                 [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]) for v in vs]
    return sig(m.graph.input), sig(m.graph.output), {n.op_type for n in m.graph.node}


def prefill_logits(path, ref):
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {k: ref[f"prefill.{k}"] for k in ("inputs_embeds", "attention_bias", "position_ids")}
    for i in sess.get_inputs():
        if i.name.startswith("past_key_values"):
            feeds[i.name] = np.zeros([1, i.shape[1], 0, i.shape[3]], dtype=np.float32)
    return sess.run(["logits"], feeds)[0]


@pytest.fixture(scope="module")
def quantized(tmp_path_factory):
    out = tmp_path_factory.mktemp("q") / "tiny_int8"
    r = quantize(out, "--json", str(out.parent / "report.json"))
    assert r.returncode == 0, r.stderr[-2000:]
    return out, json.loads((out.parent / "report.json").read_text())["graphs"]


def test_int8_graphs_keep_the_contract(quantized):
    out, report = quantized
    graphs = sorted(p.relative_to(TINY) for p in TINY.rglob("*.onnx"))
    assert sorted(p.relative_to(out) for p in out.rglob("*.onnx")) == graphs
    assert (out / "manifest.json").read_text() == (TINY / "manifest.json").read_text()
    for rel in graphs:
        a, b = io(TINY / rel), io(out / rel)
        assert a[:2] == b[:2], rel  # same input/output names, dtypes and shapes
        assert report[str(rel)]["quantized"] == bool(b[2] & INT8_OPS), rel
    for rel in ("decoder_model_merged.onnx", "vision_encoder.onnx", "drafter/drafter.onnx",
                "world_bias.onnx"):
        assert report[rel]["quantized"] and report[rel]["contract_kept"], rel
        assert io(out / rel)[2] & INT8_OPS, rel
        assert (out / rel).stat().st_size < (TINY / rel).stat().st_size, rel
    assert not report["embed_tokens.onnx"]["quantized"]


def test_int8_decoder_is_close_to_the_float_decoder(quantized):
    out, report = quantized
    ref = load_file(str(TINY / "reference.safetensors"))
    a = prefill_logits(TINY / "decoder_model_merged.onnx", ref)
    b = prefill_logits(out / "decoder_model_merged.onnx", ref)
    assert 0 < np.abs(a - b).max() <= LOGIT_BOUND  # int8 is not the float graph, but close
    assert (a.argmax(-1) == b.argmax(-1)).mean() >= 0.9
    dec = report["decoder_model_merged.onnx"]
    agree, total = dec["greedy_agree"]
    assert total == 2 * 7 and agree >= total - 2
    assert dec["max_abs_diff"]["logits"] < 1.0


def test_the_parity_gate_and_the_overwrite_guard_can_fail(quantized, tmp_path):
    out, _ = quantized
    assert quantize(out).returncode != 0  # non-empty output directory
    assert quantize(TINY / "sub").returncode != 0  # inside the input directory
    src = tmp_path / "decoder_only"  # the decoder's files only, to keep the test fast
    src.mkdir()
    for f in ("manifest.json", "decoder_model_merged.onnx", "embed_tokens.onnx"):
        shutil.copyfile(TINY / f, src / f)
    r = quantize(tmp_path / "strict", "--max-logit-diff", "1e-6", "--greedy-cases", "0", src=src)
    assert r.returncode == 1 and "max|logits diff|" in r.stdout
