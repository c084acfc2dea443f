"""OpenVLA (Hugging Face layout) -> a ``wasd-model/1`` target directory.

The graphs (docs/MODEL_CONTRACT.md section 6), built from the checkpoint's own weights:

* ``vision_encoder.onnx``: ``pixel_values`` normalized with backbone 0's mean/std (the
  manifest's ``image``); inside, each backbone gets its own normalization (upstream feeds the two
  backbones differently normalized copies of one image), runs up to and including its
  second-to-last block (upstream's ``get_intermediate_layers(n={len(blocks) - 2})``; no final
  norm, prefix tokens dropped), the features are concatenated on the channel axis and go through
  the projector (``fc1 -> GELU -> fc2 [-> GELU -> fc3]``, the 3-layer form for fused backbones);
* ``embed_tokens.onnx``: ``language_model.model.embed_tokens``;
* ``decoder_model_merged.onnx``: the Llama's own decoder layers with the contract's additive 4-D
  ``attention_bias``, ``position_ids`` and concatenating key/value cache; outputs ``logits`` for
  every new row and ``hidden_states`` (after the final RMSNorm), so one graph serves prefill, AR
  steps, chain and tree scoring.

The manifest carries the prompt (upstream's ``"In: What action should the robot take to
{instruction}?\\nOut:"`` with the lower-cased instruction, BOS prepended, then the standalone
``"▁"`` piece appended when missing: Llama-2's 29871 rule of ``predict_action``), the
``openvla_bins`` codec with ``vocab_base = text_config.vocab_size - pad_to_multiple_of`` (32000 for
the 7B: action ids 31744..31999) and every dataset of ``norm_stats`` as an unnorm key.
"""

from __future__ import annotations

import gc
import json
import shutil
from pathlib import Path

import torch
import torch.nn as nn

from . import contract, streaming
from .checkpoint import Checkpoint, CheckpointError

PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
SYSTEM_V01 = ("A chat between a curious user and an artificial intelligence assistant. "
              "The assistant gives helpful, detailed, and polite answers to the user's questions.")
PROMPT_V01 = SYSTEM_V01 + " USER: What action should the robot take to {instruction}? ASSISTANT:"
SPACE_PIECE = "\u2581"


class SecondToLastBlock(nn.Module):
    """A timm ViT up to its second-to-last block; patch tokens only (prefix tokens dropped)."""

    def __init__(self, vit: nn.Module):
        super().__init__()
        self.vit = vit
        self.take = len(vit.blocks) - 2
        if self.take < 0:
            raise CheckpointError(f"a ViT with {len(vit.blocks)} block(s) has no second-to-last block")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v = self.vit
        x = v.norm_pre(v.patch_drop(v._pos_embed(v.patch_embed(x))))
        for blk in v.blocks[: self.take + 1]:
            x = blk(x)
        return x[:, v.num_prefix_tokens:]


class Projector(nn.Module):
    """Upstream's ``PrismaticProjector``: 2-layer GELU MLP, or 3-layer for fused backbones."""

    def __init__(self, fused: bool, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fused = fused
        mid = 4 * vision_dim if fused else llm_dim
        self.fc1 = nn.Linear(vision_dim, mid)
        self.fc2 = nn.Linear(mid, llm_dim)
        if fused:
            self.fc3 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.fc2(nn.functional.gelu(self.fc1(x)))
        return self.fc3(nn.functional.gelu(x)) if self.fused else x


class VisionEncoder(nn.Module):
    """pixel_values (normalized with backbone 0's mean/std) -> projected patch features."""

    def __init__(self, featurizers: list[nn.Module], norms: list[tuple[list[float], list[float]]],
                 projector: Projector):
        super().__init__()
        self.featurizers = nn.ModuleList(SecondToLastBlock(f) for f in featurizers)
        self.projector = projector
        (m0, s0) = norms[0]
        # backbone k's input from backbone 0's: (x * s0 + m0 - mk) / sk, as a per-channel affine
        scales, shifts = [], []
        for mk, sk in norms:
            scales.append([a / b for a, b in zip(s0, sk)])
            shifts.append([(a - c) / b for a, b, c in zip(m0, sk, mk)])
        self.register_buffer("scale", torch.tensor(scales, dtype=torch.float32)[:, None, :, None, None])
        self.register_buffer("shift", torch.tensor(shifts, dtype=torch.float32)[:, None, :, None, None])
        self.identity = [k == 0 for k in range(len(norms))]

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        feats = []
        for k, f in enumerate(self.featurizers):
            x = pixel_values if self.identity[k] else pixel_values * self.scale[k] + self.shift[k]
            feats.append(f(x))
        return self.projector(torch.cat(feats, dim=-1))


class ConcatCache:
    """The transformers ``Cache`` interface the Llama layers call: ``update`` concatenates on the
    sequence axis (the contract's ``present = concat(past, new)``)."""

    def __init__(self, past: list[tuple[torch.Tensor, torch.Tensor]]):
        self.layers = list(past)

    def update(self, key, value, layer_idx, *args, **kwargs):
        pk, pv = self.layers[layer_idx]
        self.layers[layer_idx] = (torch.cat([pk, key], dim=2), torch.cat([pv, value], dim=2))
        return self.layers[layer_idx]


class DecoderWrapper(nn.Module):
    """decoder_model_merged.onnx over a ``LlamaForCausalLM``: the bias is used verbatim."""

    def __init__(self, lm: nn.Module):
        super().__init__()
        self.lm = lm

    def forward(self, inputs_embeds, attention_bias, position_ids, *past_flat):
        m = self.lm.model
        cache = ConcatCache([(past_flat[2 * i], past_flat[2 * i + 1]) for i in range(len(past_flat) // 2)])
        pos = m.rotary_emb(inputs_embeds, position_ids)
        h = inputs_embeds
        for layer in m.layers:
            h = layer(h, attention_mask=attention_bias, position_ids=position_ids, cache=cache, position_embeddings=pos)
        hidden = m.norm(h)
        out = [self.lm.lm_head(hidden), hidden]
        for k, v in cache.layers:
            out += [k, v]
        return tuple(out)


class EmbedTokens(nn.Module):
    def __init__(self, lm: nn.Module):
        super().__init__()
        self.emb = lm.model.embed_tokens

    def forward(self, input_ids):
        return self.emb(input_ids)


def _weights(ckpt: Checkpoint, prefix: str, ph) -> dict[str, torch.Tensor]:
    """The tensors under ``prefix``: float32 from the shards, or placeholders when streaming."""
    return ckpt.tensors(prefix) if ph is None else ckpt.placeholders(prefix, ph)


def _no_meta(module: nn.Module, what: str) -> None:
    left = [n for n, t in list(module.named_parameters()) + list(module.named_buffers()) if t.is_meta]
    if left:
        raise CheckpointError(f"{what}: no checkpoint tensor for {left[:5]}")


def build_featurizer(ckpt: Checkpoint, k: int, ph=None) -> nn.Module:
    """Backbone ``k`` as upstream creates it (``timm.create_model(id, num_classes=0, img_size,
    act_layer)``) with the checkpoint's weights (LayerScale ``scale_factor`` back to ``gamma``).
    With ``ph`` (a ``streaming.Placeholders``) it is built on the meta device and gets placeholders."""
    import contextlib

    import timm

    cfg = ckpt.config
    acts = cfg.get("timm_override_act_layers") or [None] * ckpt.n_backbones
    tid = cfg["timm_model_ids"][k]
    try:
        with torch.device("meta") if ph is not None else contextlib.nullcontext():
            vit = timm.create_model(tid, pretrained=False, num_classes=0, img_size=int(cfg["image_sizes"][k]),
                                    act_layer=acts[k])
    except RuntimeError as e:
        raise CheckpointError(f"timm cannot build `{tid}`: {e}") from e
    if not hasattr(vit, "blocks") or not hasattr(vit, "_pos_embed"):
        raise CheckpointError(f"`{tid}` is not a timm VisionTransformer")
    prefix = "vision_backbone.featurizer." if k == 0 else "vision_backbone.fused_featurizer."
    sd = {(n[: -len("scale_factor")] + "gamma" if n.endswith(".scale_factor") else n): t
          for n, t in _weights(ckpt, prefix, ph).items()}
    missing, unexpected = vit.load_state_dict(sd, strict=False, assign=ph is not None)
    if missing or unexpected:
        raise CheckpointError(f"{prefix}*: weights do not fit timm `{tid}` (missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]})")
    _no_meta(vit, prefix + "*")
    return vit.eval()


def build_vision(ckpt: Checkpoint, ph=None) -> VisionEncoder:
    import contextlib

    feats = [build_featurizer(ckpt, k, ph) for k in range(ckpt.n_backbones)]
    grids = {tuple(f.patch_embed.grid_size) for f in feats}
    if len(grids) != 1:
        raise CheckpointError(f"backbones with different patch grids {sorted(grids)}")
    arch = ckpt.config["arch_specifier"]
    if not arch.endswith("gelu-mlp"):
        raise CheckpointError(f"arch_specifier `{arch}`: only the (fused-)gelu-mlp projectors are supported")
    fused = bool(ckpt.config["use_fused_vision_backbone"])
    llm_dim = int(ckpt.config["text_config"]["hidden_size"]) if "hidden_size" in ckpt.config["text_config"] else None
    w = _weights(ckpt, "projector.", ph)
    llm_dim = llm_dim or w["fc3.weight" if fused else "fc2.weight"].shape[0]
    with torch.device("meta") if ph is not None else contextlib.nullcontext():
        proj = Projector(fused, sum(f.embed_dim for f in feats), llm_dim)
    try:
        proj.load_state_dict(w, strict=True, assign=ph is not None)
    except RuntimeError as e:
        raise CheckpointError(f"projector.*: {e}") from e
    return VisionEncoder(feats, ckpt.normalization(), proj).eval()


def llama_config(ckpt: Checkpoint):
    from transformers import LlamaConfig

    tc = {k: v for k, v in ckpt.config["text_config"].items()
          if k not in ("model_type", "torch_dtype", "dtype", "architectures", "_name_or_path", "transformers_version")}
    if ckpt.config["text_config"].get("model_type", "llama") != "llama":
        raise CheckpointError(f"text_config.model_type `{ckpt.config['text_config']['model_type']}`: only Llama "
                              "backbones are supported")
    cfg = LlamaConfig(**tc)
    cfg._attn_implementation = "eager"
    return cfg


def build_lm(ckpt: Checkpoint, ph=None):
    """The ``LlamaForCausalLM`` with the checkpoint's ``language_model.*`` weights (float32),
    built on the meta device and filled by assignment (one copy of the weights in memory; with
    ``ph``, placeholders and no copy)."""
    from transformers import LlamaForCausalLM
    from transformers.models.llama.modeling_llama import LlamaRotaryEmbedding

    cfg = llama_config(ckpt)
    with torch.device("meta"):
        lm = LlamaForCausalLM(cfg)
    sd = _weights(ckpt, "language_model.", ph)
    missing, unexpected = lm.load_state_dict(sd, strict=False, assign=True)
    missing = [k for k in missing if not k.endswith("inv_freq")]
    if missing or unexpected:
        raise CheckpointError(f"language_model.*: missing {missing[:5]}, unexpected {unexpected[:5]}")
    lm.model.rotary_emb = LlamaRotaryEmbedding(cfg)
    _no_meta(lm, "language_model.*")
    return lm.eval()


def write_tokenizer(ckpt: Checkpoint, out: Path):
    """``tokenizer.json`` for the Rust ``tokenizers`` crate: the checkpoint's own when it has one,
    else transformers' conversion of ``tokenizer.model`` (sentencepiece). Returns the
    ``tokenizers.Tokenizer``."""
    from tokenizers import Tokenizer

    src = ckpt.dir / "tokenizer.json"
    if src.exists():
        shutil.copyfile(src, out)
    elif (ckpt.dir / "tokenizer.model").exists():
        from transformers import LlamaTokenizer

        LlamaTokenizer.from_pretrained(str(ckpt.dir)).backend_tokenizer.save(str(out))
    else:
        raise CheckpointError(f"{ckpt.dir}: neither tokenizer.json nor tokenizer.model")
    return Tokenizer.from_file(str(out))


def prompt_section(ckpt: Checkpoint, tok, template: str | None) -> dict:
    tcfg = json.loads((ckpt.dir / "tokenizer_config.json").read_text()) if (ckpt.dir / "tokenizer_config.json").exists() else {}

    def token_id(name: str, default: str) -> int:
        t = tcfg.get(name, default)
        t = t["content"] if isinstance(t, dict) else t
        i = tok.token_to_id(t)
        if i is None:
            raise CheckpointError(f"the tokenizer has no {name} `{t}`")
        return i

    append = tok.token_to_id(SPACE_PIECE)
    if template is None:
        template = PROMPT_V01 if ckpt.config.get("llm_backbone_id", "").startswith("vicuna") else PROMPT
    return {"template": template, "lowercase": True, "bos_token_id": token_id("bos_token", "<s>"),
            "eos_token_id": token_id("eos_token", "</s>"), "append_token_id": append,
            "layout": ["bos", "image", "text"]}


def action_section(ckpt: Checkpoint, unnorm_key: str | None) -> dict:
    cfg = ckpt.config
    vocab_base = int(cfg["text_config"]["vocab_size"]) - int(cfg.get("pad_to_multiple_of", 0))
    bins = int(cfg["n_action_bins"])
    stats = ckpt.action_stats()
    key = unnorm_key or next(iter(stats))
    if key not in stats:
        raise CheckpointError(f"unnorm key `{key}` is not in norm_stats ({sorted(stats)})")
    if bins < 2 or bins > vocab_base:
        raise CheckpointError(f"n_action_bins {bins} does not fit the vocabulary base {vocab_base}")
    return {"codec": "openvla_bins", "vocab_base": vocab_base, "bins": bins, "dims": len(stats[key]["q01"]),
            "token_range": [vocab_base - bins, vocab_base - 1], "norm_stats": stats, "default_unnorm_key": key}


def export(checkpoint_dir: Path, out_dir: Path, name: str | None = None, unnorm_key: str | None = None,
           template: str | None = None, external_data: bool | None = None, stream: bool = True,
           weights_dtype: str = "float32") -> dict:
    """Write the target directory; returns its manifest. ``external_data`` puts each graph's
    weights in a ``<file>.onnx.data`` beside it (default: when the checkpoint is over 1 GiB).
    ``stream`` (the default) traces on placeholders and writes the weights tensor by tensor
    (``streaming``); ``stream=False`` is the classic export with the float32 weights in memory.
    ``weights_dtype`` (streamed only): store the checkpoint's tensors as bfloat16 / float16, each
    cast to float32 inside the graph."""
    torch.set_num_threads(1)
    if weights_dtype not in streaming.WEIGHT_DTYPES or (weights_dtype != "float32" and not stream):
        raise CheckpointError(f"weights dtype `{weights_dtype}`: one of {sorted(streaming.WEIGHT_DTYPES)}, "
                              "and other than float32 only with the streamed export")
    ckpt = Checkpoint.load(Path(checkpoint_dir))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    size = ckpt.image_size()
    if external_data is None:
        external_data = sum((ckpt.dir / f).stat().st_size for f in set(ckpt.weight_map.values())) > 2 ** 30
    tok = write_tokenizer(ckpt, out / "tokenizer.json")
    prompt = prompt_section(ckpt, tok, template)
    action = action_section(ckpt, unnorm_key)

    ph = streaming.Placeholders() if stream else None
    if stream:
        streaming.release_large_frees()
    vision = build_vision(ckpt, ph)
    grid = list(vision.featurizers[0].vit.patch_embed.grid_size)
    n_patches = grid[0] * grid[1]
    cfg = llama_config(ckpt)
    hidden, layers, kvh = cfg.hidden_size, cfg.num_hidden_layers, cfg.num_key_value_heads
    head_dim = getattr(cfg, "head_dim", None) or hidden // cfg.num_attention_heads
    head = "language_model.lm_head.weight"
    vocab = ckpt.shape(head)[0] if head in ckpt.weight_map else cfg.vocab_size
    if tok.get_vocab_size(True) > vocab or action["vocab_base"] > vocab:
        raise CheckpointError(f"tokenizer ({tok.get_vocab_size(True)}) or action base ({action['vocab_base']}) "
                              f"beyond the LM's {vocab} logits")
    spec = contract.target_contract(size, n_patches, hidden, layers, kvh, head_dim, vocab)
    graphs: dict = {}

    def write(module, args, f, inputs, outputs, axes):
        if ph is None:
            contract.export_onnx(module, args, out / f, inputs, outputs, axes, external_data=external_data)
        else:
            graphs[f] = streaming.export_streamed(module, args, out / f, inputs, outputs, axes, ph, ckpt.read,
                                                  external_data, stamp=lambda m: contract.stamp_model(m, spec[f], f),
                                                  weights_dtype=weights_dtype)

    with torch.no_grad():
        write(vision, [torch.zeros(1, 3, size, size)], "vision_encoder.onnx", ["pixel_values"], ["image_features"],
              {"pixel_values": {0: "batch"}, "image_features": {0: "batch"}})
    del vision

    lm = build_lm(ckpt, ph)
    bt = {0: "batch", 1: "seq"}
    t, p = 3, 5
    past = [torch.zeros(1, kvh, p, head_dim)] * (2 * layers)
    with torch.no_grad():
        write(EmbedTokens(lm), [torch.zeros(1, t, dtype=torch.long)], "embed_tokens.onnx", ["input_ids"],
              ["inputs_embeds"], {"input_ids": bt, "inputs_embeds": bt})
        write(DecoderWrapper(lm), [torch.zeros(1, t, hidden), contract.causal_bias(t, p), torch.arange(p, p + t)[None]]
              + past, "decoder_model_merged.onnx",
              ["inputs_embeds", "attention_bias", "position_ids"] + contract.kv_names("past_key_values", layers),
              ["logits", "hidden_states"] + contract.kv_names("present", layers),
              {"inputs_embeds": bt, "attention_bias": {0: "batch", 2: "seq", 3: "total"}, "position_ids": bt,
               "logits": bt, "hidden_states": bt,
               **{n: {0: "batch", 2: "past"} for n in contract.kv_names("past_key_values", layers)},
               **{n: {0: "batch", 2: "total"} for n in contract.kv_names("present", layers)}})
    del lm  # free the weights (classic export) before re-reading the graphs
    gc.collect()
    if ph is None:
        for f, s in spec.items():
            contract.stamp_contract(out / f, s)

    (mean, std) = ckpt.normalization()[0]
    manifest = {
        "format": contract.FORMAT, "kind": "target", "name": name or ckpt.dir.name,
        "files": {"vision_encoder": "vision_encoder.onnx", "embed_tokens": "embed_tokens.onnx",
                  "decoder": "decoder_model_merged.onnx", "tokenizer": "tokenizer.json"},
        "image": {"height": size, "width": size, "channels": 3, "layout": "NCHW", "mean": mean, "std": std,
                  "rescale": 1.0 / 255.0, "source_layout": "HWC uint8 RGB"},
        "patch_grid": grid, "num_image_tokens": n_patches, "hidden_size": hidden,
        "decoder": {"num_layers": layers, "num_attention_heads": cfg.num_attention_heads, "num_kv_heads": kvh,
                    "head_dim": head_dim, "vocab_size": vocab, "max_positions": cfg.max_position_embeddings,
                    "attention": "bias", "hidden_states": True, "rope_theta": float(_rope_theta(cfg))},
        "prompt": prompt, "action": action,
        "source": {"format": "openvla-hf", "checkpoint": ckpt.dir.name,
                   "timm_model_ids": ckpt.config["timm_model_ids"],
                   "image_resize_strategy": ckpt.config.get("image_resize_strategy"),
                   "vision_layer": "second-to-last block, prefix tokens dropped",
                   "backbone_normalization": [{"mean": m, "std": s} for m, s in ckpt.normalization()],
                   "exporter": "wasd-export openvla",
                   **({"weights_dtype": weights_dtype} if weights_dtype != "float32" else {})},
        "tensors": {f: contract.onnx_tensors(graphs.get(f, out / f)) for f in spec},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def _rope_theta(cfg) -> float:
    theta = getattr(cfg, "rope_theta", None)
    if theta is None:
        rp = getattr(cfg, "rope_parameters", None) or {}
        theta = rp.get("rope_theta", 10000.0)
    return theta
