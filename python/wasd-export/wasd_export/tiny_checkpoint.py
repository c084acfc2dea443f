"""A tiny, seeded checkpoint in the published Hugging Face OpenVLA layout (for tests).

    python -m wasd_export.tiny_checkpoint OUT_DIR [--seed 0]

Written like ``openvla/openvla-7b`` is (our reading of upstream's ``prismatic/extern/hf``: an
``OpenVLAConfig`` saved with ``save_pretrained``), only small and with random weights:

* ``config.json``: ``model_type: "openvla"``, ``vision_backbone_id`` / ``llm_backbone_id`` as the
  7B's (``dinosiglip-vit-so-224px``, ``llama2-7b-pure``) but ``timm_model_ids`` naming timm's small
  test ViTs (``test_vit2``: register token + LayerScale, DINOv2-like; ``test_vit3``: attention-pool
  head, SigLIP-like), ``image_sizes``, ``timm_override_act_layers``, ``use_fused_vision_backbone``,
  ``arch_specifier: "no-align+fused-gelu-mlp"``, a small Llama ``text_config`` whose
  ``vocab_size`` is the tokenizer's (+ ``<PAD>``) padded to ``pad_to_multiple_of`` = 64,
  ``n_action_bins`` and per-dataset ``norm_stats`` (``action`` / ``proprio`` statistics);
* ``model-0000k-of-0000n.safetensors`` (bfloat16, like the release) with upstream's key names
  (``vision_backbone.featurizer.*``, ``vision_backbone.fused_featurizer.*`` with LayerScale's
  ``gamma`` stored as ``scale_factor``, ``projector.fc1/fc2/fc3.*``, ``language_model.model.*``,
  ``language_model.lm_head.weight``) and ``model.safetensors.index.json``;
* ``preprocessor_config.json`` (``PrismaticImageProcessor``: per-backbone sizes, means, stds,
  ``resize-naive``) and ``generation_config.json``;
* a Llama-style sentencepiece ``tokenizer.model`` (BPE, byte fallback, ``<unk>``/``<s>``/``</s>``
  = 0/1/2) trained on LIBERO-like instructions and laid out on Llama-2's 32000 ids: the standalone
  ``"▁"`` at 29871 (upstream's hard-coded append id) and 256 rare characters at 31744..31999 (the
  action bins), unused fillers in between; the LM vocabulary is 32064 as the 7B's;
  ``tokenizer_config.json``, ``special_tokens_map.json``, ``added_tokens.json`` (``<PAD>``). No
  ``tokenizer.json``: the exporter converts the sentencepiece model.

The LM head rows of the 256 action ids are drawn with a larger scale so that greedy decoding emits
action tokens, as a trained OpenVLA does; everything else is plain seeded noise.
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import numpy as np
import torch

SP_VOCAB = 32000  # Llama-2's vocabulary size and id layout
SPACE_ID = 29871  # Llama-2's standalone "\u2581" piece (predict_action's append id)
SPACE_PIECE = "\u2581"
N_BINS = 256
PAD_MULTIPLE = 64
IMAGE_SIZE = 224
TIMM_IDS = ["test_vit2", "test_vit3"]
PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"

INSTRUCTIONS = [
    "pick up the alphabet soup and place it in the basket",
    "pick up the cream cheese and place it in the basket",
    "pick up the ketchup and place it in the basket",
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl next to the cookie box and place it on the plate",
    "open the middle drawer of the cabinet",
    "put the bowl on the stove",
    "put the wine bottle on top of the cabinet",
    "open the top drawer and put the bowl inside",
    "push the plate to the front of the stove",
    "turn on the stove and put the moka pot on it",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
    "put both the alphabet soup and the tomato sauce in the basket",
    "put the yellow and white mug in the microwave and close it",
    "pick up the book and place it in the back compartment of the caddy",
]


def text_config(overrides: dict | None = None) -> dict:
    """The small Llama (GQA: 4 query heads, 2 key/value heads), with ``overrides`` (e.g. a
    mid-size LM for the export's memory measurement)."""
    vocab = -(-(SP_VOCAB + 1) // PAD_MULTIPLE) * PAD_MULTIPLE  # tokenizer + <PAD>, padded
    return {**{
        "model_type": "llama", "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
        "num_attention_heads": 4, "num_key_value_heads": 2, "max_position_embeddings": 1024,
        "rms_norm_eps": 1e-6, "rope_theta": 10000.0, "vocab_size": vocab, "pad_token_id": SP_VOCAB,
        "bos_token_id": 1, "eos_token_id": 2, "tie_word_embeddings": False, "torch_dtype": "bfloat16",
    }, **(overrides or {})}


def train_tokenizer() -> bytes:
    """A Llama-2-style sentencepiece BPE model with Llama-2's id layout (deterministic).

    Trained on the corpus (one thread) with 256 rare characters added, then laid out as Llama-2's
    32000 ids are: 0..2 specials, 3..258 byte pieces, the learned pieces, ``UNUSED`` fillers (never
    produced by encoding), the standalone ``"▁"`` at 29871 and the 256 rare characters at
    31744..31999, the ids OpenVLA reads as action bins. Segmentation depends on the pieces and
    their scores, not on their ids, so the re-layout encodes text exactly as the trained model."""
    import sentencepiece as spm
    from sentencepiece import sentencepiece_model_pb2 as pb

    rare = [chr(0x4E00 + k) for k in range(N_BINS)]
    corpus = [PROMPT_TEMPLATE.format(instruction=i) for i in INSTRUCTIONS] + INSTRUCTIONS + ["".join(rare)]
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(corpus), model_writer=buf, model_type="bpe", vocab_size=700,
        byte_fallback=True, split_digits=True, add_dummy_prefix=True, remove_extra_whitespaces=False,
        allow_whitespace_only_pieces=True, normalization_rule_name="identity", character_coverage=1.0,
        unk_id=0, bos_id=1, eos_id=2, pad_id=-1, num_threads=1, hard_vocab_limit=False, minloglevel=2,
    )
    m = pb.ModelProto()
    m.ParseFromString(buf.getvalue())
    pieces = list(m.pieces)
    head, rest = pieces[:259], pieces[259:]
    if [p.type for p in head[:3]] != [2, 3, 3] or any(p.type != pb.ModelProto.SentencePiece.BYTE for p in head[3:]):
        raise RuntimeError("unexpected sentencepiece layout (specials, then 256 byte pieces)")
    by_piece = {p.piece: p for p in rest}
    tail = [by_piece[c] for c in rare]
    space = by_piece[SPACE_PIECE]
    body = [p for p in rest if p.piece not in set(rare) | {SPACE_PIECE}]
    if len(head) + len(body) > SPACE_ID:
        raise RuntimeError("too many learned pieces for the Llama-2 layout")

    def fillers(start: int, stop: int) -> list:
        out = []
        for i in range(start, stop):
            f = pb.ModelProto.SentencePiece()
            f.piece, f.score, f.type = f"<unused{i}>", 0.0, pb.ModelProto.SentencePiece.UNUSED
            out.append(f)
        return out

    new = head + body
    new += fillers(len(new), SPACE_ID) + [space]
    new += fillers(len(new), SP_VOCAB - N_BINS) + tail
    assert len(new) == SP_VOCAB and new[SPACE_ID].piece == SPACE_PIECE
    del m.pieces[:]
    m.pieces.extend(new)
    m.trainer_spec.vocab_size = SP_VOCAB
    proto = m.SerializeToString()
    sp = spm.SentencePieceProcessor(model_proto=proto)
    if sp.get_piece_size() != SP_VOCAB or sp.piece_to_id(SPACE_PIECE) != SPACE_ID:
        raise RuntimeError("the re-laid-out tokenizer does not load as expected")
    return proto


def norm_stats(rng: np.random.Generator) -> dict:
    """Synthetic per-dataset statistics in upstream's shape (``action`` and ``proprio`` sections)."""
    out = {}
    for name, n_traj in (("bridge_orig", 60064), ("libero_object_no_noops", 454)):
        lo = -rng.uniform(0.2, 1.0, 7)
        hi = rng.uniform(0.2, 1.0, 7)
        lo[6], hi[6] = 0.0, 1.0
        stats = {"mask": [True] * 6 + [False], "max": (hi * 1.2).tolist(), "mean": ((lo + hi) / 2).tolist(),
                 "min": (lo * 1.2).tolist(), "q01": lo.tolist(), "q99": hi.tolist(), "std": ((hi - lo) / 4).tolist()}
        zeros = [0.0] * 7
        out[name] = {"action": stats, "num_trajectories": n_traj, "num_transitions": n_traj * 100,
                     "proprio": {"max": zeros, "mean": zeros, "min": zeros, "q01": zeros, "q99": zeros, "std": zeros}}
    return out


def config_json(stats: dict, text: dict) -> dict:
    return {
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                     "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
        "arch_specifier": "no-align+fused-gelu-mlp",
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [IMAGE_SIZE, IMAGE_SIZE],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": N_BINS,
        "norm_stats": stats,
        "output_projector_states": False,
        "pad_to_multiple_of": PAD_MULTIPLE,
        "pad_token_id": SP_VOCAB,
        "text_config": text,
        "timm_model_ids": list(TIMM_IDS),
        "timm_override_act_layers": [None, None],
        "torch_dtype": "bfloat16",
        "transformers_version": "4.40.1",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }


def preprocessor_json() -> dict:
    means = [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]]
    stds = [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]]
    size = [IMAGE_SIZE, IMAGE_SIZE]
    return {
        "auto_map": {"AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor",
                     "AutoProcessor": "processing_prismatic.PrismaticProcessor"},
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, *size], [3, *size]],
        "interpolations": ["bicubic", "bicubic"],
        "means": means,
        "processor_class": "PrismaticProcessor",
        "stds": stds,
        "tvf_crop_params": [{"output_size": size}, {"output_size": size}],
        "tvf_do_letterbox": False,
        "tvf_letterbox_fill": None,
        "tvf_normalize_params": [{"inplace": False, "mean": m, "std": s} for m, s in zip(means, stds)],
        "tvf_resize_params": [{"antialias": True, "interpolation": 3, "max_size": None, "size": size}] * 2,
        "use_fused_vision_backbone": True,
    }


def tokenizer_files(out: Path, proto: bytes) -> None:
    (out / "tokenizer.model").write_bytes(proto)
    pad = {"content": "<PAD>", "lstrip": False, "normalized": False, "rstrip": False, "single_word": False,
           "special": True}

    def special(s):
        return {**pad, "content": s}

    cfg = {
        "add_bos_token": True, "add_eos_token": False,
        "added_tokens_decoder": {"0": special("<unk>"), "1": special("<s>"), "2": special("</s>"), str(SP_VOCAB): pad},
        "bos_token": "<s>", "clean_up_tokenization_spaces": False, "eos_token": "</s>", "legacy": False,
        "model_max_length": 2048, "pad_token": "<PAD>", "padding_side": "right", "sp_model_kwargs": {},
        "tokenizer_class": "LlamaTokenizer", "unk_token": "<unk>", "use_default_system_prompt": False,
    }
    dump(out / "tokenizer_config.json", cfg)
    dump(out / "special_tokens_map.json", {"bos_token": special("<s>"), "eos_token": special("</s>"),
                                           "pad_token": pad, "unk_token": special("<unk>")})
    dump(out / "added_tokens.json", {"<PAD>": SP_VOCAB})


def dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def state_dict(seed: int, tc: dict) -> dict[str, torch.Tensor]:
    """Random weights under upstream's key names (float32 here; saved as bfloat16)."""
    import timm
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}
    dims = []
    for prefix, tid in zip(("featurizer", "fused_featurizer"), TIMM_IDS):
        vit = timm.create_model(tid, pretrained=False, num_classes=0, img_size=IMAGE_SIZE)
        dims.append(vit.embed_dim)
        for k, v in vit.state_dict().items():
            # upstream's ls_apply_patch renames LayerScale.gamma to scale_factor (HF mangles "gamma")
            k = k[: -len("gamma")] + "scale_factor" if k.endswith(".gamma") else k
            sd[f"vision_backbone.{prefix}.{k}"] = v
            if k.endswith("scale_factor"):  # timm inits LayerScale at 1e-5: make the blocks matter
                sd[f"vision_backbone.{prefix}.{k}"] = torch.rand_like(v) * 0.5 + 0.25
    h, vdim = tc["hidden_size"], sum(dims)
    for name, (fan_in, fan_out) in {"fc1": (vdim, 4 * vdim), "fc2": (4 * vdim, h), "fc3": (h, h)}.items():
        sd[f"projector.{name}.weight"] = torch.randn(fan_out, fan_in) / fan_in ** 0.5
        sd[f"projector.{name}.bias"] = torch.randn(fan_out) * 0.1
    cfg = LlamaConfig(**{k: v for k, v in tc.items() if k not in ("model_type", "torch_dtype")})
    lm = LlamaForCausalLM(cfg)
    with torch.no_grad():
        for p in lm.parameters():
            p.normal_(0.0, 0.08)
        for layer in lm.model.layers:
            layer.input_layernorm.weight.uniform_(0.8, 1.2)
            layer.post_attention_layernorm.weight.uniform_(0.8, 1.2)
        lm.model.norm.weight.uniform_(0.8, 1.2)
        lm.model.embed_tokens.weight.normal_(0.0, 1.0)
        lm.lm_head.weight.normal_(0.0, h ** -0.5)
        lm.lm_head.weight[SP_VOCAB - N_BINS: SP_VOCAB] *= 4.0  # trained VLAs emit action tokens
    for k, v in lm.state_dict().items():
        sd[f"language_model.{k}"] = v
    return sd


def save_shards(out: Path, sd: dict[str, torch.Tensor], n_shards: int = 2) -> None:
    """``model-0000k-of-0000n.safetensors`` + ``model.safetensors.index.json`` (bfloat16)."""
    from safetensors.torch import save_file

    keys = list(sd)
    sizes = [sd[k].numel() * 2 for k in keys]
    total, per = sum(sizes), sum(sizes) / n_shards
    groups: list[list[str]] = [[] for _ in range(n_shards)]
    acc = 0
    for k, s in zip(keys, sizes):
        groups[min(int(acc // per), n_shards - 1)].append(k)
        acc += s
    weight_map = {}
    for i, group in enumerate(groups):
        name = f"model-{i + 1:05d}-of-{n_shards:05d}.safetensors"
        save_file({k: sd[k].to(torch.bfloat16).contiguous() for k in group}, str(out / name), metadata={"format": "pt"})
        weight_map.update({k: name for k in group})
    dump(out / "model.safetensors.index.json", {"metadata": {"total_size": total}, "weight_map": weight_map})


def build(out: Path, seed: int = 0, text: dict | None = None) -> Path:
    """Write the tiny checkpoint into ``out`` (created); returns ``out``. ``text`` overrides
    ``text_config`` keys."""
    tc = text_config(text)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    dump(out / "config.json", config_json(norm_stats(rng), tc))
    dump(out / "preprocessor_config.json", preprocessor_json())
    dump(out / "generation_config.json", {"bos_token_id": 1, "eos_token_id": 2, "pad_token_id": SP_VOCAB,
                                          "transformers_version": "4.40.1"})
    tokenizer_files(out, train_tokenizer())
    save_shards(out, state_dict(seed, tc))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--text-config", type=json.loads, default=None,
                    help='JSON overrides of text_config, e.g. \'{"hidden_size": 1024, "num_hidden_layers": 16}\'')
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(build(a.out, a.seed, a.text_config))


if __name__ == "__main__":
    main()
