"""The tiny OpenVLA-layout checkpoint, exported with ``wasd-export openvla``, checked against the
contract (``wasd inspect``), against a PyTorch forward of the checkpoint (prefill, chain and tree
logits within 1e-4; greedy AR tokens and actions equal, also through the Rust runtime) and for the
tokenizer (tokenizer.json ids equal sentencepiece's)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from wasd_export import contract, tiny_checkpoint
from wasd_export.checkpoint import CheckpointError
from wasd_export.cli import main as cli_main

from conftest import wasd_bin
from openvla_reference import Reference

TOL = 1e-4
INSTRUCTION = "Put the bowl on the stove"
TREE = [-1, 0, 0, 1, 1, 2]
MEASURED: dict[str, float] = {}


@pytest.fixture(scope="session", autouse=True)
def _threads():
    torch.set_num_threads(1)
    yield
    if MEASURED:
        print("\nparity (max abs, ONNX Runtime vs PyTorch):", json.dumps(MEASURED, sort_keys=True))


@pytest.fixture(scope="session")
def manifest(target) -> dict:
    return json.loads((target / "manifest.json").read_text())


@pytest.fixture(scope="session")
def ref(ckpt) -> Reference:
    return Reference(ckpt)


@pytest.fixture(scope="session")
def image() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)


class Ort:
    """The exported graphs driven as the Rust runtime drives them (docs/MODEL_CONTRACT.md)."""

    def __init__(self, target: Path, manifest: dict):
        self.m = manifest
        self.vision = contract.ort_session(target / "vision_encoder.onnx")
        self.embed = contract.ort_session(target / "embed_tokens.onnx")
        self.decoder = contract.ort_session(target / "decoder_model_merged.onnx")
        self.layers = manifest["decoder"]["num_layers"]

    def pixel_values(self, image: np.ndarray) -> np.ndarray:
        im = self.m["image"]
        x = image.astype(np.float32) * np.float32(im["rescale"])
        x = (x - np.array(im["mean"], np.float32)) / np.array(im["std"], np.float32)
        return x.transpose(2, 0, 1)[None].astype(np.float32)

    def emb(self, ids: list[int]) -> np.ndarray:
        return self.embed.run(None, {"input_ids": np.array([ids], np.int64)})[0]

    def prefill_embeds(self, image: np.ndarray, ids: list[int]) -> np.ndarray:
        feats = self.vision.run(None, {"pixel_values": self.pixel_values(image)})[0]
        e = self.emb(ids)
        return np.concatenate([e[:, :1], feats, e[:, 1:]], axis=1)

    def decode(self, embeds: np.ndarray, bias: torch.Tensor, positions, past):
        feed = {"inputs_embeds": embeds, "attention_bias": bias.numpy(),
                "position_ids": np.asarray(positions, np.int64)[None]}
        for i in range(self.layers):
            feed[f"past_key_values.{i}.key"], feed[f"past_key_values.{i}.value"] = past[i]
        out = self.decoder.run(None, feed)
        return out[0][0], out[1][0], [(out[2 + 2 * i], out[3 + 2 * i]) for i in range(self.layers)]

    def empty_cache(self):
        d = self.m["decoder"]
        z = np.zeros((1, d["num_kv_heads"], 0, d["head_dim"]), np.float32)
        return [(z, z)] * self.layers

    def prefill(self, image, ids):
        x = self.prefill_embeds(image, ids)
        n = x.shape[1]
        return self.decode(x, contract.causal_bias(n, 0), range(n), self.empty_cache())

    def greedy(self, image, ids, n: int) -> list[int]:
        logits, _, cache = self.prefill(image, ids)
        toks = [int(logits[-1].argmax())]
        pos = logits.shape[0]
        while len(toks) < n:
            lg, _, cache = self.decode(self.emb(toks[-1:]), torch.zeros(1, 1, 1, pos + 1), [pos], cache)
            toks.append(int(lg[-1].argmax()))
            pos += 1
        return toks


@pytest.fixture(scope="session")
def ort(target, manifest) -> Ort:
    return Ort(target, manifest)


def max_abs(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def test_checkpoint_layout(ckpt):
    cfg = json.loads((ckpt / "config.json").read_text())
    index = json.loads((ckpt / "model.safetensors.index.json").read_text())
    shards = sorted(set(index["weight_map"].values()))
    assert shards == ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
    keys = set(index["weight_map"])
    for prefix in ("vision_backbone.featurizer.", "vision_backbone.fused_featurizer.", "projector.fc3.",
                   "language_model.model.embed_tokens.", "language_model.lm_head."):
        assert any(k.startswith(prefix) for k in keys), prefix
    assert any(k.endswith(".ls1.scale_factor") for k in keys) and not any(k.endswith(".gamma") for k in keys)
    assert cfg["use_fused_vision_backbone"] and len(cfg["timm_model_ids"]) == 2
    for f in ("preprocessor_config.json", "tokenizer.model", "tokenizer_config.json", "special_tokens_map.json"):
        assert (ckpt / f).exists(), f


def test_build_is_seeded(ckpt, tmp_path):
    again = tiny_checkpoint.build(tmp_path / "again", seed=0)
    for f in ("config.json", "tokenizer.model", "model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"):
        assert (again / f).read_bytes() == (ckpt / f).read_bytes(), f


def test_manifest_codec_prompt_and_stats(ckpt, manifest, ref):
    a = manifest["action"]
    sp_vocab = ref.sp.get_piece_size()
    # the action bins are the last 256 ids of the sentencepiece vocabulary (31744..31999 for the 7B)
    assert a["codec"] == "openvla_bins" and a["vocab_base"] == sp_vocab == ref.vocab_size
    assert a["token_range"] == [sp_vocab - 256, sp_vocab - 1] == [31744, 31999] and a["bins"] == 256 and a["dims"] == 7
    assert manifest["decoder"]["vocab_size"] == ref.cfg["text_config"]["vocab_size"]
    assert sorted(a["norm_stats"]) == sorted(ref.cfg["norm_stats"])
    for key, s in a["norm_stats"].items():
        want = ref.cfg["norm_stats"][key]["action"]
        assert s["q01"] == want["q01"] and s["q99"] == want["q99"] and s["mask"] == want["mask"]
    assert a["default_unnorm_key"] == "libero_object_no_noops"
    p = manifest["prompt"]
    assert p["template"] == "In: What action should the robot take to {instruction}?\nOut:" and p["lowercase"]
    assert p["append_token_id"] == ref.sp.piece_to_id("\u2581") == 29871  # Llama-2's, as predict_action hard-codes
    assert (p["bos_token_id"], p["eos_token_id"]) == (ref.sp.bos_id(), ref.sp.eos_id())
    assert manifest["patch_grid"] == [14, 14] and manifest["image"]["mean"] == [0.485, 0.456, 0.406]


def test_wasd_inspect_accepts_the_export(target):
    exe = wasd_bin()
    if exe is None:
        pytest.skip("no wasd binary (cargo build -p wasd, or set WASD_BIN)")
    r = subprocess.run([str(exe), "inspect", str(target)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "target loads" in r.stdout and "does not match" not in r.stdout


@pytest.mark.parametrize("instruction", [
    INSTRUCTION, "pick up the black bowl next to the cookie box and place it on the plate",
    "Open the TOP drawer, then put 2 bowls inside", "déplacer la tasse vers la gauche", "put the mug on 一丁"])
def test_tokenizer_json_matches_sentencepiece(target, manifest, ref, instruction):
    from tokenizers import Tokenizer

    tok = Tokenizer.from_file(str(target / "tokenizer.json"))
    p = manifest["prompt"]
    text = p["template"].format(instruction=instruction.lower())
    want = ref.input_ids(instruction)
    # what the Rust Prompter does: encode without special tokens, BOS first, the append rule last
    ids = [p["bos_token_id"]] + tok.encode(text, add_special_tokens=False).ids
    if ids[-1] != p["append_token_id"]:
        ids.append(p["append_token_id"])
    assert ids == want
    # and the post-processor prepends BOS, nothing else
    assert tok.encode(text).ids == want[: len(tok.encode(text).ids)] and tok.encode(text).ids[0] == p["bos_token_id"]


def test_the_rust_prompter_gives_sentencepiece_s_ids(target, ref):
    # the runtime's own prompt ids (wasd_adapters::Prompter through `wasd inspect --prompt-ids`),
    # not a Python re-implementation of its rules
    exe = wasd_bin()
    if exe is None:
        pytest.skip("no wasd binary (cargo build -p wasd, or set WASD_BIN)")
    instructions = [INSTRUCTION, "pick up the black bowl next to the cookie box and place it on the plate",
                    "Open the TOP drawer, then put 2 bowls inside", "déplacer la tasse vers la gauche",
                    "put the mug on 一丁"]
    cmd = [str(exe), "inspect", str(target)] + [a for i in instructions for a in ("--prompt-ids", i)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    got = [json.loads(line) for line in r.stdout.splitlines()]
    assert [g["instruction"] for g in got] == instructions
    for g in got:
        assert g["ids"] == ref.input_ids(g["instruction"]), g["instruction"]


def test_prefill_logits_match_pytorch(ort, ref, image):
    ids = ref.input_ids(INSTRUCTION)
    feats = ort.vision.run(None, {"pixel_values": ort.pixel_values(image)})[0]
    MEASURED["image_features"] = max_abs(feats, ref.image_features(image))
    prefill = ref.prefill_embeds(image, ids)
    logits, hidden, _ = ort.prefill(image, ids)
    want = ref.logits(prefill, [])
    assert logits.shape == tuple(want.shape) and logits.shape[0] == len(ids) + 196
    MEASURED["prefill_logits"] = max_abs(logits, want)
    assert MEASURED["image_features"] < TOL and MEASURED["prefill_logits"] < TOL
    with torch.no_grad():
        h = ref.lm.model(inputs_embeds=prefill).last_hidden_state[0]
    MEASURED["prefill_hidden_states"] = max_abs(hidden, h)
    assert MEASURED["prefill_hidden_states"] < TOL


def test_chain_and_tree_scoring_match_pytorch(ort, ref, image):
    ids = ref.input_ids(INSTRUCTION)
    prefill = ref.prefill_embeds(image, ids)
    logits, _, cache = ort.prefill(image, ids)
    L = logits.shape[0]
    chain = ref.greedy(prefill, 4)
    lg, _, _ = ort.decode(ort.emb(chain), contract.causal_bias(4, L), range(L, L + 4), cache)
    MEASURED["chain_logits"] = max_abs(lg, ref.logits(prefill, chain)[L:])
    assert MEASURED["chain_logits"] < TOL
    # a tree over the top action candidates: node i's logits = a plain forward over its path
    top = [int(t) for t in np.argsort(-logits[-1])[:3]]
    tokens = [top[0], top[0], top[1], top[1], top[2], top[0]]
    bias, depth = contract.tree_bias(TREE, L)
    lg, _, _ = ort.decode(ort.emb(tokens), bias, (L + depth).tolist(), cache)
    worst = 0.0
    for i in range(len(TREE)):
        path, j = [], i
        while j >= 0:
            path.insert(0, tokens[j])
            j = TREE[j]
        worst = max(worst, max_abs(lg[i], ref.logits(prefill, path)[-1]))
    MEASURED["tree_logits"] = worst
    assert worst < TOL


def test_ar_actions_equal_pytorch_and_rust(target, manifest, ort, ref, image, tmp_path):
    ids = ref.input_ids(INSTRUCTION)
    want = ref.greedy(ref.prefill_embeds(image, ids), 7)
    assert ort.greedy(image, ids, 7) == want
    lo, hi = manifest["action"]["token_range"]
    assert all(lo <= t <= hi for t in want), want  # the seeded head favours action tokens
    key = manifest["action"]["default_unnorm_key"]
    actions = ref.actions(want, key)
    exe = wasd_bin()
    if exe is None:
        pytest.skip("no wasd binary for the Rust half (cargo build -p wasd, or set WASD_BIN)")
    from PIL import Image

    Image.fromarray(image).save(tmp_path / "image.png")
    (tmp_path / "ar.toml").write_text(f'name = "exported AR"\n[target]\ndir = "{target}"\nunnorm_key = "{key}"\n'
                                      '[world_bias]\nkind = "none"\n')
    r = subprocess.run([str(exe), "act", "--config", str(tmp_path / "ar.toml"), "--image", str(tmp_path / "image.png"),
                        "--instruction", INSTRUCTION, "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["tokens"] == want
    assert max_abs(out["action"], actions) < 1e-9


def test_refuses_what_it_cannot_read(ckpt, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(ckpt, bad)
    cfg = json.loads((bad / "config.json").read_text())
    del cfg["timm_model_ids"]
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="timm_model_ids"):
        from wasd_export.openvla import export

        export(bad, tmp_path / "out")
    assert cli_main(["openvla", str(bad), str(tmp_path / "out2")]) == 2
    cfg["timm_model_ids"] = tiny_checkpoint.TIMM_IDS
    (bad / "config.json").write_text(json.dumps(cfg))
    (bad / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(CheckpointError, match="missing"):
        from wasd_export.openvla import export

        export(bad, tmp_path / "out3")


def test_external_data_export_is_the_same_model(ckpt, target, manifest, ort, ref, image, tmp_path):
    """``--external-data`` (the large-checkpoint form): weights in ``<graph>.onnx.data`` beside
    each graph; the contract check passes and the logits are the embedded export's, bit for bit."""
    out = tmp_path / "ext"
    assert cli_main(["openvla", str(ckpt), str(out), "--unnorm-key", "libero_object_no_noops", "--external-data"]) == 0
    for f in ("vision_encoder.onnx", "embed_tokens.onnx", "decoder_model_merged.onnx"):
        assert (out / f"{f}.data").stat().st_size > (out / f).stat().st_size, f
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["manifest.json", "tokenizer.json"] + [f"{f}{s}" for f in ("vision_encoder.onnx", "embed_tokens.onnx",
                                                                   "decoder_model_merged.onnx") for s in ("", ".data")])
    ids = ref.input_ids(INSTRUCTION)
    ext = Ort(out, json.loads((out / "manifest.json").read_text()))
    assert np.array_equal(ext.prefill(image, ids)[0], ort.prefill(image, ids)[0])
    exe = wasd_bin()
    if exe is None:
        pytest.skip("no wasd binary (cargo build -p wasd, or set WASD_BIN)")
    r = subprocess.run([str(exe), "inspect", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "target loads" in r.stdout, r.stdout + r.stderr


def test_streamed_export_equals_the_classic_one(ckpt, target, manifest, ort, image, tmp_path):
    """The default export (traced on placeholders, weights streamed from the shards tensor by
    tensor) against the classic one (``--no-stream``: float32 weights in memory, written by
    ``torch.onnx.export``): the same manifest and nodes, and every graph's outputs bit for bit."""
    out = tmp_path / "classic"
    assert cli_main(["openvla", str(ckpt), str(out), "--unnorm-key", "libero_object_no_noops", "--no-stream"]) == 0
    assert json.loads((out / "manifest.json").read_text()) == manifest
    import onnx

    for f in ("vision_encoder.onnx", "embed_tokens.onnx", "decoder_model_merged.onnx"):
        a, b = onnx.load(str(target / f)), onnx.load(str(out / f))
        assert a.graph.input == b.graph.input and a.graph.output == b.graph.output, f
        # the classic export shares equal initializers through Identity nodes; otherwise the same nodes
        assert [n.op_type for n in a.graph.node] == [n.op_type for n in b.graph.node if n.op_type != "Identity"], f
    classic = Ort(out, manifest)
    feats = ort.vision.run(None, {"pixel_values": ort.pixel_values(image)})[0]
    assert np.array_equal(feats, classic.vision.run(None, {"pixel_values": classic.pixel_values(image)})[0])
    ids = [1, 5, 29871, 31744, 31999]
    assert np.array_equal(ort.emb(ids), classic.emb(ids))
    logits, hidden, cache = ort.prefill(image, ids)
    logits2, hidden2, cache2 = classic.prefill(image, ids)
    assert np.array_equal(logits, logits2) and np.array_equal(hidden, hidden2)
    assert all(np.array_equal(x, y) for c, c2 in zip(cache, cache2) for x, y in zip(c, c2))


def test_bfloat16_weights_export_is_the_same_model(ckpt, target, manifest, ort, image, tmp_path):
    """``--weights-dtype bfloat16`` (with external data): the shards' bfloat16 tensors stored as
    they are, each cast to float32 in the graph; half the file size, and since the float32 export
    is exactly their upcast, the same outputs bit for bit; ``wasd inspect`` and the drafter's
    ``lm_head`` reader (through the Cast) accept it."""
    from wasd_export.distill import OnnxTarget, head_weights

    out = tmp_path / "bf16"
    assert cli_main(["openvla", str(ckpt), str(out), "--unnorm-key", "libero_object_no_noops", "--external-data",
                     "--weights-dtype", "bfloat16"]) == 0
    size = sum(f.stat().st_size for f in out.glob("*.onnx*"))
    assert size < 0.55 * sum(f.stat().st_size for f in target.glob("*.onnx*"))
    ids = [1, 5, 29871, 31744]
    bf = Ort(out, json.loads((out / "manifest.json").read_text()))
    assert np.array_equal(bf.prefill(image, ids)[0], ort.prefill(image, ids)[0])
    w, norm = head_weights(OnnxTarget(out))
    w0, norm0 = head_weights(OnnxTarget(target))
    assert np.array_equal(w, w0) and np.array_equal(norm, norm0)
    with pytest.raises(CheckpointError, match="streamed"):
        from wasd_export.openvla import export

        export(ckpt, tmp_path / "no", stream=False, weights_dtype="float16")
    exe = wasd_bin()
    if exe is None:
        pytest.skip("no wasd binary (cargo build -p wasd, or set WASD_BIN)")
    r = subprocess.run([str(exe), "inspect", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "target loads" in r.stdout, r.stdout + r.stderr


def test_streaming_refuses_weights_computed_during_folding(tmp_path):
    """A constant folded *from* a weight (not a permutation of it) cannot be streamed: refused
    with a message rather than written with placeholder values; a transposed weight is found."""
    from wasd_export import streaming

    class Scaled(torch.nn.Module):
        def __init__(self, w):
            super().__init__()
            self.w = torch.nn.Parameter(w, requires_grad=False)

        def forward(self, x):
            return x @ (self.w * 2.0).t()

    ph = streaming.Placeholders()
    w = ph.make("w", (4, 3))
    assert ph.source(w) == ("w", [0, 1]) and ph.source(w.t()) == ("w", [1, 0])
    assert ph.source(torch.zeros(4, 3)) is None
    with pytest.raises(streaming.StreamingError, match="computed from weights"):
        streaming.export_streamed(Scaled(w), [torch.zeros(2, 3)], tmp_path / "s.onnx", ["x"], ["y"], {}, ph,
                                  lambda k, d: torch.ones(4, 3), external_data=False)


def test_sparse_7b_text_config_resolves_to_llama2_7b(ckpt):
    """The released 7B's config.json lists little more than the vocabulary in ``text_config``;
    the rest must come from transformers' Llama defaults, which are Llama-2-7B's shapes."""
    from wasd_export.checkpoint import Checkpoint
    from wasd_export.openvla import _rope_theta, action_section, llama_config

    c = Checkpoint.load(ckpt)
    c.config = {**c.config, "text_config": {"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16",
                                            "vocab_size": 32064}}
    cfg = llama_config(c)
    assert (cfg.hidden_size, cfg.intermediate_size, cfg.num_hidden_layers, cfg.num_attention_heads,
            cfg.num_key_value_heads, cfg.vocab_size) == (4096, 11008, 32, 32, 32, 32064)
    assert _rope_theta(cfg) == 10000.0 and cfg.max_position_embeddings == 2048
    a = action_section(c, None)
    assert a["vocab_base"] == 32000 and a["token_range"] == [31744, 31999]
