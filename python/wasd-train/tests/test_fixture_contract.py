"""The committed tiny fixtures against their manifest and references.

Needs only numpy, onnxruntime, safetensors (and tokenizers for the prompt test): no torch. This is
what the Rust loader and runtime must reproduce too (docs/MODEL_CONTRACT.md).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("safetensors")

from fixture_utils import (  # noqa: E402
    FIXTURES,
    TOL,
    causal_bias,
    load_drafter_manifest,
    load_manifest,
    load_reference,
    max_abs,
    openvla_decode,
    openvla_encode,
    session,
    spatial_align,
    tree_bias,
)

ORT_DTYPES = {"tensor(float)": "float32", "tensor(int64)": "int64"}


@pytest.fixture(scope="module")
def manifest():
    return load_manifest()


@pytest.fixture(scope="module")
def ref():
    return load_reference()


@pytest.fixture(scope="module")
def sessions(manifest):
    f = manifest["files"]
    s = {k: session(FIXTURES / v) for k, v in f.items() if v.endswith(".onnx")}
    s["drafter"] = session(FIXTURES / "drafter" / "drafter.onnx")
    return s


def kv(prefix, n):
    return [f"{prefix}.{i}.{kind}" for i in range(n) for kind in ("key", "value")]


def run_decoder(sess, r, prefix, past, layers):
    feeds = {"inputs_embeds": r[f"{prefix}.inputs_embeds"], "attention_bias": r[f"{prefix}.attention_bias"],
             "position_ids": r[f"{prefix}.position_ids"]}
    feeds.update(dict(zip(kv("past_key_values", layers), past)))
    return sess.run(None, feeds)


def test_manifest_schema(manifest):
    m = manifest
    assert m["format"] == "wasd-model/1" and m["kind"] == "target"
    for key in ("vision_encoder", "embed_tokens", "decoder", "tokenizer"):
        assert (FIXTURES / m["files"][key]).is_file(), key
    for key in ("world_bias", "vae_encoder", "wab_encoder", "wab_head"):
        assert (FIXTURES / m["files"][key]).is_file(), key
    img = m["image"]
    assert (img["height"], img["width"], img["channels"], img["layout"]) == (64, 64, 3, "NCHW")
    assert len(img["mean"]) == 3 and len(img["std"]) == 3
    assert m["patch_grid"] == [8, 8] and m["hidden_size"] == 64
    dec = m["decoder"]
    assert (dec["num_layers"], dec["num_kv_heads"], dec["head_dim"], dec["vocab_size"]) == (2, 2, 16, 512)
    assert dec["attention"] == "bias" and dec["hidden_states"] is True
    p = m["prompt"]
    assert p["layout"] == ["bos", "image", "text"] and p["lowercase"] is True
    assert (p["bos_token_id"], p["eos_token_id"]) == (1, 2)
    assert "{instruction}" in p["template"]
    a = m["action"]
    assert (a["codec"], a["vocab_base"], a["bins"], a["dims"]) == ("openvla_bins", 512, 256, 7)
    st = a["norm_stats"][a["default_unnorm_key"]]
    assert len(st["q01"]) == len(st["q99"]) == len(st["mask"]) == 7
    dm = load_drafter_manifest()
    assert dm["format"] == "wasd-model/1" and dm["kind"] == "drafter" and dm["target"] == m["name"]
    assert dm["vocab_size"] == dec["vocab_size"] and dm["hidden_size"] == m["hidden_size"]


def test_tokenizer_layout(manifest):
    tokenizers = pytest.importorskip("tokenizers")
    tok = tokenizers.Tokenizer.from_file(str(FIXTURES / manifest["files"]["tokenizer"]))
    assert tok.get_vocab_size() == 512
    assert [tok.token_to_id(t) for t in ("<unk>", "<s>", "</s>")] == [0, 1, 2]
    assert tok.token_to_id("\u2581") == manifest["prompt"]["append_token_id"] < 256
    assert [tok.token_to_id(f"<act_{k}>") for k in (0, 255)] == [256, 511]


def test_prompt_ids_follow_openvla_rule(manifest, ref):
    tokenizers = pytest.importorskip("tokenizers")
    r, meta = ref
    tok = tokenizers.Tokenizer.from_file(str(FIXTURES / manifest["files"]["tokenizer"]))
    p = manifest["prompt"]
    prompt = p["template"].format(instruction=meta["instruction"].lower())
    assert prompt == meta["prompt"]
    ids = tok.encode(prompt).ids  # post-processor adds BOS
    if ids[-1] != p["append_token_id"]:
        ids.append(p["append_token_id"])
    assert ids[0] == p["bos_token_id"]
    assert ids == r["input_ids"][0].tolist()


@pytest.mark.parametrize("which", ["target", "drafter"])
def test_onnx_io_matches_manifest(which, manifest, sessions):
    if which == "target":
        tensors, files = manifest["tensors"], {v: k for k, v in manifest["files"].items()}
        items = [(sessions[files[fname]], spec) for fname, spec in tensors.items()]
        assert set(tensors) == {v for v in manifest["files"].values() if v.endswith(".onnx")}
    else:
        spec = load_drafter_manifest()["tensors"]["drafter.onnx"]
        items = [(sessions["drafter"], spec)]
    for sess, spec in items:
        for got, want in ((sess.get_inputs(), spec["inputs"]), (sess.get_outputs(), spec["outputs"])):
            assert [g.name for g in got] == [w["name"] for w in want]
            for g, w in zip(got, want):
                assert ORT_DTYPES[g.type] == w["dtype"], (g.name, g.type)
                assert list(g.shape) == w["shape"], (g.name, g.shape, w["shape"])


def test_decoder_names_follow_contract(manifest):
    spec = manifest["tensors"][manifest["files"]["decoder"]]
    n = manifest["decoder"]["num_layers"]
    assert [t["name"] for t in spec["inputs"]] == ["inputs_embeds", "attention_bias", "position_ids"] + kv("past_key_values", n)
    assert [t["name"] for t in spec["outputs"]] == ["logits", "hidden_states"] + kv("present", n)
    shapes = {t["name"]: t["shape"] for t in spec["inputs"] + spec["outputs"]}
    assert shapes["attention_bias"] == ["batch", 1, "seq", "total"]
    assert shapes["past_key_values.0.key"] == ["batch", 2, "past", 16]
    assert shapes["present.0.key"] == ["batch", 2, "total", 16]
    assert shapes["logits"] == ["batch", "seq", 512]


def test_reference_json_matches_safetensors(ref):
    r, meta = ref
    rj = json.loads((FIXTURES / "reference.json").read_text())
    assert set(rj["tensors"]) == set(r)
    for k, v in rj["tensors"].items():
        assert list(r[k].shape) == v["shape"], k
        assert str(r[k].dtype) == v["dtype"], k
    assert rj["metadata"] == meta
    worst = max(v for k, v in rj["parity"].items() if k.startswith("max_abs"))
    assert worst <= rj["parity_tolerance"]


def test_preprocessing(manifest, ref):
    r, _ = ref
    img = manifest["image"]
    x = r["image"].astype(np.float32) / 255.0
    x = (x - np.array(img["mean"], np.float32)) / np.array(img["std"], np.float32)
    assert max_abs(x.transpose(2, 0, 1)[None], r["pixel_values"]) <= 1e-6


def test_vision_embed_and_prefill_layout(sessions, ref):
    r, _ = ref
    feats = sessions["vision_encoder"].run(None, {"pixel_values": r["pixel_values"]})[0]
    assert max_abs(feats, r["image_features"]) <= TOL
    emb = sessions["embed_tokens"].run(None, {"input_ids": r["input_ids"]})[0]
    assert max_abs(emb, r["text_embeds"]) <= TOL
    wb = sessions["world_bias"].run(None, {"pixel_values": r["pixel_values"]})[0]
    pre = np.concatenate([emb[:, :1], feats + wb, emb[:, 1:]], axis=1)
    assert max_abs(pre, r["prefill.inputs_embeds"]) <= TOL


def test_world_bias_split_form_with_host_spatial_align(manifest, sessions, ref):
    r, _ = ref
    wb = sessions["world_bias"].run(None, {"pixel_values": r["pixel_values"]})[0]
    assert max_abs(wb, r["world_bias"]) <= TOL
    z = sessions["vae_encoder"].run(None, {"pixel_values": r["pixel_values"]})[0]
    assert max_abs(z, r["vae.latent"]) <= TOL
    u = sessions["wab_encoder"].run(None, {"latent": z})[0]
    assert max_abs(u, r["wab.world_tokens"]) <= TOL
    gh, gw = manifest["patch_grid"]
    aligned = spatial_align(u, gh, gw)
    assert max_abs(aligned, r["wab.aligned_tokens"]) <= TOL
    wb2 = sessions["wab_head"].run(None, {"aligned_tokens": aligned})[0]
    assert max_abs(wb2, r["world_bias"]) <= TOL


def test_prefill_chain_and_tree_scoring(manifest, sessions, ref):
    r, meta = ref
    n = manifest["decoder"]["num_layers"]
    dec = sessions["decoder"]
    P = r["prefill.inputs_embeds"].shape[1]
    assert np.array_equal(r["prefill.attention_bias"], causal_bias(P, 0))
    o = run_decoder(dec, r, "prefill", [np.zeros((1, 2, 0, 16), np.float32)] * (2 * n), n)
    assert max_abs(o[0], r["prefill.logits"]) <= TOL
    assert max_abs(o[1], r["prefill.hidden_states"]) <= TOL
    for got, name in zip(o[2:], kv("present", n)):
        assert max_abs(got, r[f"prefill.{name}"]) <= TOL
    assert int(o[0][0, -1].argmax()) == int(r["prefill.next_token"][0])
    past = o[2:]
    assert np.array_equal(r["chain.attention_bias"], causal_bias(4, P))
    oc = run_decoder(dec, r, "chain", past, n)
    assert max_abs(oc[0], r["chain.logits"]) <= TOL and max_abs(oc[1], r["chain.hidden_states"]) <= TOL
    # Chain logits reproduce the greedy continuation.
    assert oc[0][0, :3].argmax(-1).tolist() == r["ar.tokens"][1:4].tolist()
    parents = r["tree.parents"].tolist()
    assert parents == json.loads(meta["tree_parents"])
    assert np.array_equal(r["tree.attention_bias"], tree_bias(parents, P))
    depth = []
    for p in parents:
        depth.append(0 if p < 0 else depth[p] + 1)
    assert r["tree.position_ids"][0].tolist() == [P + x for x in depth]
    ot = run_decoder(dec, r, "tree", past, n)
    assert max_abs(ot[0], r["tree.logits"]) <= TOL and max_abs(ot[1], r["tree.hidden_states"]) <= TOL
    # A root-to-node path of the tree carries the same tokens as the chain: same logits.
    assert r["tree.input_ids"][0, [0, 1, 3]].tolist() == r["chain.input_ids"][0, :3].tolist()
    assert max_abs(ot[0][0, [0, 1, 3]], oc[0][0, :3]) <= TOL
    # KV compaction after a tree verification: gathering the accepted path's cache columns gives
    # the chain's cache (depth positions make the RoPE'd keys position-correct).
    for t_kv, c_kv in zip(ot[2:], oc[2:]):
        assert max_abs(t_kv[:, :, P + np.array([0, 1, 3])], c_kv[:, :, P : P + 3]) <= TOL
        assert max_abs(t_kv[:, :, :P], c_kv[:, :, :P]) == 0.0


def test_greedy_ar_token_for_token(manifest, sessions, ref):
    r, _ = ref
    n = manifest["decoder"]["num_layers"]
    dec, emb = sessions["decoder"], sessions["embed_tokens"]
    o = run_decoder(dec, r, "prefill", [np.zeros((1, 2, 0, 16), np.float32)] * (2 * n), n)
    past, p = o[2:], r["prefill.inputs_embeds"].shape[1]
    toks, logits = [int(o[0][0, -1].argmax())], [o[0][0, -1]]
    for _ in range(manifest["action"]["dims"] - 1):
        feeds = {"inputs_embeds": emb.run(None, {"input_ids": np.array([[toks[-1]]], np.int64)})[0],
                 "attention_bias": np.zeros((1, 1, 1, p + 1), np.float32), "position_ids": np.array([[p]], np.int64)}
        feeds.update(dict(zip(kv("past_key_values", n), past)))
        oo = dec.run(None, feeds)
        past, p = oo[2:], p + 1
        toks.append(int(oo[0][0, -1].argmax()))
        logits.append(oo[0][0, -1])
    assert toks == r["ar.tokens"].tolist()
    assert max_abs(np.stack(logits), r["ar.logits"]) <= TOL
    lo, hi = manifest["action"]["token_range"]
    assert all(lo <= t <= hi for t in toks), "the fixture policy emits action tokens"


def test_action_codec(manifest, ref):
    r, _ = ref
    a = manifest["action"]
    norm = openvla_decode(r["ar.tokens"], a["vocab_base"])
    assert max_abs(norm, r["ar.actions_norm"]) == 0.0
    st = a["norm_stats"][a["default_unnorm_key"]]
    q01, q99, mask = (np.array(st[k]) for k in ("q01", "q99", "mask"))
    un = np.where(mask.astype(bool), 0.5 * (norm + 1) * (q99 - q01) + q01, norm)
    assert max_abs(un, r["ar.actions"]) <= 1e-12
    assert openvla_encode([-1.0, 0.0, 1.0], 512).tolist() == [511, 384, 256]


def test_drafter_prefill_and_step(sessions, ref):
    r, _ = ref
    dr = sessions["drafter"]

    def run(prefix, pk, pv):
        return dr.run(None, {"inputs_embeds": r[f"{prefix}.inputs_embeds"], "target_hidden": r[f"{prefix}.target_hidden"],
                             "attention_bias": r[f"{prefix}.attention_bias"], "position_ids": r[f"{prefix}.position_ids"],
                             "past_key_values.0.key": pk, "past_key_values.0.value": pv})

    # Inputs follow the EAGLE alignment documented in the contract.
    assert max_abs(r["drafter.prefill.inputs_embeds"][:, :-1], r["prefill.inputs_embeds"][:, 1:]) == 0.0
    assert max_abs(r["drafter.prefill.target_hidden"], r["prefill.hidden_states"]) == 0.0
    emp = np.zeros((1, 2, 0, 16), np.float32)
    o = run("drafter.prefill", emp, emp)
    assert max_abs(o[0], r["drafter.prefill.logits"]) <= TOL
    assert max_abs(o[1], r["drafter.prefill.hidden_states"]) <= TOL
    assert max_abs(o[2], r["drafter.prefill.present.0.key"]) <= TOL
    assert int(o[0][0, -1].argmax()) == int(r["drafter.draft_tokens"][0])
    assert max_abs(r["drafter.step.target_hidden"], o[1][:, -1:]) <= TOL
    s = run("drafter.step", o[2], o[3])
    assert max_abs(s[0], r["drafter.step.logits"]) <= TOL
    assert max_abs(s[1], r["drafter.step.hidden_states"]) <= TOL
    assert int(s[0][0, -1].argmax()) == int(r["drafter.draft_tokens"][1])


def test_symbolic_batch(sessions, ref):
    r, _ = ref
    pv2 = np.concatenate([r["pixel_values"], r["pixel_values"][:, :, ::-1].copy()])
    for name, out in (("vision_encoder", "image_features"), ("world_bias", "world_bias")):
        y = sessions[name].run(None, {"pixel_values": pv2})[0]
        assert max_abs(y[:1], r[out]) <= TOL
        assert y.shape[0] == 2
    e = r["chain.inputs_embeds"]
    pk = [np.concatenate([r[f"prefill.present.{i}.{k}"]] * 2) for i in range(2) for k in ("key", "value")]
    feeds = {"inputs_embeds": np.concatenate([e, e]), "attention_bias": np.concatenate([r["chain.attention_bias"]] * 2),
             "position_ids": np.concatenate([r["chain.position_ids"]] * 2)}
    feeds.update(dict(zip(kv("past_key_values", 2), pk)))
    o = sessions["decoder"].run(None, feeds)
    assert max_abs(o[0][1:], r["chain.logits"]) <= TOL
