"""The peer benchmark's weight mapping (``wasd_train.peer_bench``): a target's ONNX initializers
rebuilt as the pipeline's PyTorch model (a ``transformers`` ``LlamaForCausalLM`` decoder) must
reproduce the export's ONNX Runtime outputs and its PyTorch references; a mapping that cannot name
a tensor must say which. The timing itself is not tested (speed claims come from one side-by-side
run, docs/results/peer-transformers.md)."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("onnxruntime")

from wasd_train import peer_bench  # noqa: E402
from wasd_train.models import TinyDims  # noqa: E402

REPO = peer_bench.REPO
TINY = REPO / "fixtures" / "tiny"
LIBERO_AR = REPO / "models" / "libero_object" / "ar_target"
TOL = 1e-4


@pytest.fixture(scope="module")
def tiny():
    torch.set_num_threads(1)
    return peer_bench.Peer(TINY)


def _reference(tdir):
    from safetensors import safe_open
    from safetensors.numpy import load_file

    with safe_open(str(tdir / "reference.safetensors"), "np") as f:
        meta = f.metadata()
    return load_file(str(tdir / "reference.safetensors")), meta


def test_tiny_dims_derived_from_manifest_and_shapes():
    # the fixture has no training_config.json: its dimensions come from the manifest and the graphs
    assert not (TINY / "training_config.json").exists()
    assert asdict(peer_bench.target_dims(TINY)) == asdict(TinyDims())


def test_tiny_mapping_covers_every_parameter(tiny):
    n_params = sum(1 for n, _ in tiny.model.named_parameters() if not n.startswith("wab."))
    assert tiny.report["parameters_loaded"] == n_params
    # Linear weights are anonymous (transposed MatMul inputs), the rest keep their module paths
    assert tiny.report["initializers"]["matmul"] > 0 and tiny.report["initializers"]["named"] > 0


def test_tiny_reproduces_the_pytorch_references(tiny):
    R, _ = _reference(TINY)
    with torch.no_grad():
        img = tiny.model.vision(torch.from_numpy(R["pixel_values"])).numpy()
        te = tiny.lm.model.embed_tokens(torch.from_numpy(R["input_ids"])).numpy()
        logits = tiny.lm(inputs_embeds=torch.from_numpy(R["prefill.inputs_embeds"])).logits.numpy()
        toks = tiny.generate_from_embeds(torch.from_numpy(R["prefill.inputs_embeds"]))
    assert np.abs(img - R["image_features"]).max() <= TOL
    assert np.abs(te - R["text_embeds"]).max() <= TOL
    assert np.abs(logits - R["prefill.logits"]).max() <= TOL
    # transformers' generate (KV cache, greedy) gives the export's greedy action tokens
    assert toks == R["ar.tokens"].tolist()


def test_tiny_matches_onnx_runtime_and_hand_loop(tiny):
    R, meta = _reference(TINY)
    frame = {"image": R["image"], "instruction": meta["instruction"], "proprio": [], "path": "reference", "step": 0}
    par = peer_bench.parity(tiny, frame)
    assert par["ok"], par
    assert par["max_abs.prefill_logits_last_row"] <= TOL
    with torch.inference_mode():
        assert tiny.generate(frame) == tiny.manual(frame)


def test_unmappable_initializer_is_named(monkeypatch):
    real = peer_bench.onnx_initializers

    def renamed(path):
        inits, cons = real(path)
        if path.name == "decoder_model_merged.onnx":
            name = next(n for n, c in cons.items() if any(nn.endswith("/lm_head/MatMul") for _, nn in c))
            cons[name] = [("MatMul", "/no_such_head/MatMul")]
            return inits, cons
        return inits, cons

    monkeypatch.setattr(peer_bench, "onnx_initializers", renamed)
    with pytest.raises(peer_bench.PeerLoadError, match=r"no_such_head.*no parameter.*lm\.lm_head\.weight"):
        peer_bench.load_peer(TINY)


def test_wrong_shape_is_named(monkeypatch):
    real = peer_bench.onnx_initializers

    def shrunk(path):
        inits, cons = real(path)
        if path.name == "vision_encoder.onnx":
            inits["pos"] = inits["pos"][:, :-1]
        return inits, cons

    monkeypatch.setattr(peer_bench, "onnx_initializers", shrunk)
    with pytest.raises(peer_bench.PeerLoadError, match=r"'pos'.*parameter vision\.pos"):
        peer_bench.load_peer(TINY)


@pytest.mark.slow
@pytest.mark.skipif(not LIBERO_AR.is_dir(), reason="bundled LIBERO-Object target not present")
def test_bundled_libero_object_target():
    peer = peer_bench.Peer(LIBERO_AR)
    R, meta = _reference(LIBERO_AR)
    frame = {"image": R["image"], "instruction": meta["instruction"], "proprio": R["proprio"][0].tolist(),
             "path": "reference", "step": 0}
    par = peer_bench.parity(peer, frame)
    assert par["ok"], par
    with torch.inference_mode():
        toks = peer.generate(frame)
    assert toks == json.loads((LIBERO_AR / "reference.json").read_text())["ar_tokens"]


@pytest.mark.skipif(not LIBERO_AR.is_dir(), reason="bundled LIBERO-Object target not present")
def test_bundled_target_maps_after_the_graph_rewrite():
    # the bundled graphs carry constant int64 shape operands (scripts/optimize-graphs.py): they
    # are not weights and must not stop the mapping
    model, report = peer_bench.load_peer(LIBERO_AR)
    assert report["parameters_loaded"] == sum(1 for n, _ in model.named_parameters() if not n.startswith("wab."))
