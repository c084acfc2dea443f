"""Tiny models with the real code families, and thin export wrappers for the ONNX contract.

* target: ``transformers`` ``LlamaForCausalLM`` + a Conv2d patch encoder (1 transformer block)
  + a 2-layer GELU projector (OpenVLA layout ``[BOS] ++ image ++ text``);
* World-Aware Bias (WAB): frozen-role conv VAE encoder -> ``phi_tok`` -> 4-layer VideoEncoder
  -> SpatialAlign (bilinear, ``align_corners=False``) -> ``f_bias``;
* drafter: EAGLE-style ``fc(cat[emb, target_hidden])`` + one ``LlamaDecoderLayer`` + RMSNorm +
  frozen copy of the target ``lm_head``.

The decoder wrappers call transformers' own ``LlamaDecoderLayer`` modules with eager attention,
so the additive ``attention_bias`` reaches ``softmax(QK^T/sqrt(d) + bias)`` verbatim; the KV cache
is a plain concatenation (``present = cat[past, new]`` on the sequence axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import torch
import torch.nn.functional as F
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM
from transformers.models.llama.modeling_llama import LlamaDecoderLayer, LlamaRMSNorm, LlamaRotaryEmbedding


@dataclass(frozen=True)
class TinyDims:
    hidden: int = 64
    layers: int = 2
    heads: int = 4
    kv_heads: int = 2
    head_dim: int = 16
    intermediate: int = 128
    vocab: int = 512
    max_positions: int = 256
    image: int = 64
    patch: int = 8
    vision_width: int = 64
    vision_stem: str = "patch"  # "patch": one patch-size conv; "conv": 3x3 stride-2 conv stack
    vae_channels: int = 4
    vae_grid: int = 4
    wab_width: int = 32
    wab_layers: int = 4
    wab_heads: int = 4
    token_merge: int = 1  # k: the vision encoder concatenates k x k neighbouring patches into one token
    proprio_dim: int = 0  # robot-state inputs of the vision encoder (2: the gripper's finger qpos); 0: image only

    @property
    def patch_grid(self) -> int:
        """Patches per side inside the vision encoder."""
        return self.image // self.patch

    @property
    def grid(self) -> int:
        """Image tokens per side, as the decoder (and the world bias) sees them."""
        return self.image // self.patch // self.token_merge

    @property
    def num_patches(self) -> int:
        """Image tokens the decoder sees (the ONNX contract's ``num_image_tokens``)."""
        return self.grid * self.grid


def llama_config(d: TinyDims) -> LlamaConfig:
    cfg = LlamaConfig(
        vocab_size=d.vocab,
        hidden_size=d.hidden,
        intermediate_size=d.intermediate,
        num_hidden_layers=d.layers,
        num_attention_heads=d.heads,
        num_key_value_heads=d.kv_heads,
        head_dim=d.head_dim,
        max_position_embeddings=d.max_positions,
        rms_norm_eps=1e-6,
        tie_word_embeddings=False,
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=None,
    )
    cfg._attn_implementation = "eager"
    return cfg


class Block(nn.Module):
    """Pre-LN transformer block (bidirectional), written out so it exports cleanly."""

    def __init__(self, width: int, heads: int, mlp: int):
        super().__init__()
        self.heads = heads
        self.ln1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.ln2 = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, mlp)
        self.fc2 = nn.Linear(mlp, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, s, w = x.shape
        hd = w // self.heads
        q, k, v = self.qkv(self.ln1(x)).reshape(b, s, 3, self.heads, hd).permute(2, 0, 3, 1, 4).unbind(0)
        att = torch.softmax(q @ k.transpose(-1, -2) * (hd**-0.5), dim=-1)
        y = (att @ v).transpose(1, 2).reshape(b, s, w)
        x = x + self.proj(y)
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x))))


class ProprioEncoder(nn.Module):
    """proprio [B,P] (raw robot state) -> [B,H], added to every image token by ``VisionEncoder``.

    The raw state is standardized by ``center`` / ``scale`` (the training frames' mean and standard
    deviation, set by ``set_stats``; frozen parameters, so the export carries them and a warm start
    reads them back), then a 2-layer GELU MLP whose output layer starts at zero: a model given
    this encoder computes exactly what it computed without it until training moves it."""

    def __init__(self, dim: int, hidden: int, width: int = 64):
        super().__init__()
        self.center = nn.Parameter(torch.zeros(dim), requires_grad=False)
        self.scale = nn.Parameter(torch.ones(dim), requires_grad=False)
        self.fc1 = nn.Linear(dim, width)
        self.fc2 = nn.Linear(width, hidden)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def set_stats(self, center, scale) -> None:
        with torch.no_grad():
            self.center.copy_(torch.as_tensor(center, dtype=torch.float32))
            self.scale.copy_(torch.as_tensor(scale, dtype=torch.float32).clamp_min(1e-6))

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1((proprio - self.center) / self.scale)))


class VisionEncoder(nn.Module):
    """pixel_values [B,3,64,64] (+ proprio [B,P] when ``d.proprio_dim``) -> image_features [B,64,H]
    (patchify, 1 block, GELU projector; the proprio embedding added to every token)."""

    def __init__(self, d: TinyDims):
        super().__init__()
        if d.vision_stem == "patch":  # ViT-style: one linear map per patch
            self.patchify = nn.Conv2d(3, d.vision_width, kernel_size=d.patch, stride=d.patch)
        elif d.vision_stem == "conv":  # log2(patch) 3x3 stride-2 convs: sub-patch detail survives
            n = int(round(math.log2(d.patch)))
            if 2 ** n != d.patch or n < 1:
                raise ValueError(f"conv stem needs a power-of-two patch size, got {d.patch}")
            widths = [max(8, d.vision_width >> max(0, n - 2 - i)) for i in range(n)]
            layers, c = [], 3
            for i, w in enumerate(widths):
                layers.append(nn.Conv2d(c, w, kernel_size=3, stride=2, padding=1))
                if i < n - 1:  # normalized (Xiao et al. 2021, "Early convolutions help transformers see better")
                    layers += [nn.GroupNorm(min(8, w), w), nn.GELU()]
                c = w
            self.patchify = nn.Sequential(*layers)
        else:
            raise ValueError(f"unknown vision stem {d.vision_stem!r} (patch | conv)")
        k = d.token_merge
        if k < 1 or d.patch_grid % k:
            raise ValueError(f"token merge {k} must divide the {d.patch_grid}x{d.patch_grid} patch grid")
        self.merge, self.patch_grid = k, d.patch_grid
        self.pos = nn.Parameter(torch.randn(1, d.patch_grid * d.patch_grid, d.vision_width) * 0.02)
        self.block = Block(d.vision_width, 4, 2 * d.vision_width)
        self.norm = nn.LayerNorm(d.vision_width)
        # OpenVLA-style GELU MLP projector (2 layers) to the LLM width; with token_merge k > 1 it
        # reads k*k neighbouring patches concatenated (Qwen2-VL's patch merger): k^2 fewer tokens.
        self.fc1 = nn.Linear(k * k * d.vision_width, 2 * d.hidden)
        self.fc2 = nn.Linear(2 * d.hidden, d.hidden)
        if d.proprio_dim < 0:
            raise ValueError(f"proprio_dim must be >= 0, got {d.proprio_dim}")
        self.proprio = ProprioEncoder(d.proprio_dim, d.hidden) if d.proprio_dim else None

    def forward(self, pixel_values: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        x = self.image_features(pixel_values)
        if self.proprio is None:
            if proprio is not None:
                raise ValueError("this vision encoder takes no proprio input")
            return x
        if proprio is None:
            raise ValueError(f"this vision encoder needs proprio [B, {self.proprio.center.numel()}]")
        return x + self.proprio(proprio)[:, None, :]

    def image_features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """The image tokens alone (what an encoder without proprio computes)."""
        x = self.patchify(pixel_values).flatten(2).transpose(1, 2)  # [B, P, Dv], row-major patches
        x = self.norm(self.block(x + self.pos))
        k, g = self.merge, self.patch_grid
        if k > 1:  # [B, g*g, C] -> [B, (g/k)^2, k*k*C], row-major over the merged grid
            b, _, c = x.shape
            x = x.reshape(b, g // k, k, g // k, k, c).permute(0, 1, 3, 2, 4, 5).reshape(b, (g // k) ** 2, k * k * c)
        return self.fc2(F.gelu(self.fc1(x)))


class VaeEncoder(nn.Module):
    """Frozen-role conv VAE encoder: pixel_values [B,3,64,64] -> latent mean [B,C_vae,4,4]."""

    def __init__(self, d: TinyDims):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 4, stride=2, padding=1), nn.SiLU(),   # 32
            nn.Conv2d(16, 32, 4, stride=2, padding=1), nn.SiLU(),  # 16
            nn.Conv2d(32, 32, 4, stride=2, padding=1), nn.SiLU(),  # 8
            nn.Conv2d(32, 2 * d.vae_channels, 4, stride=2, padding=1),  # 4: mean | logvar
        )
        self.c = d.vae_channels

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.net(pixel_values)[:, : self.c]


class WabEncoder(nn.Module):
    """latent [B,C_vae,Hz,Wz] -> world_tokens [B,Hz,Wz,C]: phi_tok + 4-layer VideoEncoder."""

    def __init__(self, d: TinyDims):
        super().__init__()
        s = d.vae_grid * d.vae_grid
        self.phi_tok = nn.Linear(d.vae_channels, d.wab_width)
        self.pos = nn.Parameter(torch.randn(1, s, d.wab_width) * 0.02)
        self.blocks = nn.ModuleList(Block(d.wab_width, d.wab_heads, 2 * d.wab_width) for _ in range(d.wab_layers))
        self.norm = nn.LayerNorm(d.wab_width)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        b, c, hz, wz = latent.shape
        x = self.phi_tok(latent.permute(0, 2, 3, 1).reshape(b, hz * wz, c)) + self.pos
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x).reshape(b, hz, wz, -1)


def spatial_align(world_tokens: torch.Tensor, grid: int) -> torch.Tensor:
    """[B,Hz,Wz,C] -> permute [B,C,Hz,Wz] -> bilinear (align_corners=False) to [B,C,g,g]
    -> flatten(2) [B,C,g*g] -> transpose [B,g*g,C] (patch p = row*g + col)."""
    x = world_tokens.permute(0, 3, 1, 2)
    x = F.interpolate(x, size=(grid, grid), mode="bilinear", align_corners=False)
    return x.flatten(2).transpose(1, 2)


class WabHead(nn.Module):
    """aligned_tokens [B,64,C] -> world_bias [B,64,H] (f_bias)."""

    def __init__(self, d: TinyDims):
        super().__init__()
        self.f_bias = nn.Linear(d.wab_width, d.hidden)

    def forward(self, aligned: torch.Tensor) -> torch.Tensor:
        return self.f_bias(aligned)


class WorldBias(nn.Module):
    def __init__(self, d: TinyDims):
        super().__init__()
        self.grid = d.grid
        self.vae = VaeEncoder(d)
        self.encoder = WabEncoder(d)
        self.head = WabHead(d)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.head(spatial_align(self.encoder(self.vae(pixel_values)), self.grid))


class ConcatCache:
    """Minimal transformers-Cache stand-in: ``update`` concatenates on the sequence axis."""

    def __init__(self, past: list[tuple[torch.Tensor, torch.Tensor]]):
        self.layers = list(past)

    def update(self, key, value, layer_idx, *args, **kwargs):
        pk, pv = self.layers[layer_idx]
        k = torch.cat([pk, key], dim=2)
        v = torch.cat([pv, value], dim=2)
        self.layers[layer_idx] = (k, v)
        return k, v


def run_layers(layers, rotary, inputs_embeds, attention_bias, position_ids, past):
    cache = ConcatCache(past)
    pos_emb = rotary(inputs_embeds, position_ids)
    h = inputs_embeds
    for layer in layers:
        h = layer(h, attention_mask=attention_bias, position_ids=position_ids, cache=cache,
                  position_embeddings=pos_emb)
    return h, cache.layers


class DecoderWrapper(nn.Module):
    """decoder_model_merged.onnx: the LlamaForCausalLM's own modules, additive bias, concat cache."""

    def __init__(self, lm: LlamaForCausalLM):
        super().__init__()
        self.lm = lm

    def forward(self, inputs_embeds, attention_bias, position_ids, *past_flat):
        m = self.lm.model
        past = [(past_flat[2 * i], past_flat[2 * i + 1]) for i in range(len(past_flat) // 2)]
        h, present = run_layers(m.layers, m.rotary_emb, inputs_embeds, attention_bias, position_ids, past)
        hidden = m.norm(h)
        logits = self.lm.lm_head(hidden)
        out = [logits, hidden]
        for k, v in present:
            out += [k, v]
        return tuple(out)


class EmbedWrapper(nn.Module):
    def __init__(self, lm: LlamaForCausalLM):
        super().__init__()
        self.emb = lm.model.embed_tokens

    def forward(self, input_ids):
        return self.emb(input_ids)


class Drafter(nn.Module):
    """EAGLE-style head: fc(cat[emb(token); target_hidden]) -> LlamaDecoderLayer -> RMSNorm ->
    frozen lm_head copy. ``hidden_states`` is the lm_head input (same convention as the target)."""

    def __init__(self, d: TinyDims, lm: LlamaForCausalLM):
        super().__init__()
        cfg = llama_config(d)
        self.fc = nn.Linear(2 * d.hidden, d.hidden, bias=True)
        self.layer = LlamaDecoderLayer(cfg, layer_idx=0)
        self.rotary = LlamaRotaryEmbedding(cfg)
        self.norm = LlamaRMSNorm(d.hidden, eps=cfg.rms_norm_eps)
        self.norm.load_state_dict(lm.model.norm.state_dict())
        self.lm_head = nn.Linear(d.hidden, d.vocab, bias=False)
        self.lm_head.load_state_dict(lm.lm_head.state_dict())
        self.lm_head.requires_grad_(False)

    def forward(self, inputs_embeds, target_hidden, attention_bias, position_ids, past_key, past_value):
        x = self.fc(torch.cat([inputs_embeds, target_hidden], dim=-1))
        h, present = run_layers([self.layer], self.rotary, x, attention_bias, position_ids, [(past_key, past_value)])
        hidden = self.norm(h)
        return self.lm_head(hidden), hidden, present[0][0], present[0][1]


class TinyVLA(nn.Module):
    def __init__(self, d: TinyDims):
        super().__init__()
        self.d = d
        self.vision = VisionEncoder(d)
        self.wab = WorldBias(d)
        self.lm = LlamaForCausalLM(llama_config(d))

    def prefill_embeds(self, pixel_values, input_ids, use_wab: bool = True, proprio=None):
        """OpenVLA layout: [emb(BOS)] ++ (image_features + world_bias) ++ emb(input_ids[1:])."""
        emb = self.lm.model.embed_tokens(input_ids)
        img = self.vision(pixel_values, proprio)
        if use_wab:
            img = img + self.wab(pixel_values)
        return torch.cat([emb[:, :1], img, emb[:, 1:]], dim=1)


def prefill_and_greedy(model: TinyVLA, pre: torch.Tensor, n_tokens: int):
    """Prefill the decoder with ``pre`` ([1, P, hidden]: ``TinyVLA.prefill_embeds``'s layout),
    then greedy-decode one token at a time with the KV cache, as the runtime's autoregressive loop
    does, until ``n_tokens`` tokens. Returns (the prefill's decoder outputs, the tokens, each
    token's logits). The export's references and the warm-start check both come from here."""
    d = model.d
    dec, emb = DecoderWrapper(model.lm).eval(), EmbedWrapper(model.lm).eval()
    P = pre.shape[1]
    empty = [torch.zeros(1, d.kv_heads, 0, d.head_dim)] * (2 * d.layers)
    o = dec(pre, causal_bias(P, 0), torch.arange(P)[None], *empty)
    toks, step_logits, past, p = [int(o[0][0, -1].argmax())], [o[0][0, -1]], list(o[2:]), P
    while len(toks) < n_tokens:
        oo = dec(emb(torch.tensor([[toks[-1]]])), causal_bias(1, p), torch.tensor([[p]]), *past)
        past, p = list(oo[2:]), p + 1
        toks.append(int(oo[0][0, -1].argmax()))
        step_logits.append(oo[0][0, -1])
    return o, toks, step_logits


NEG = torch.finfo(torch.float32).min


def causal_bias(t: int, past: int, batch: int = 1) -> torch.Tensor:
    """[B,1,T,P+T]: 0 where key j <= past + i, else finfo(float32).min."""
    i = torch.arange(t)[:, None]
    j = torch.arange(past + t)[None, :]
    bias = torch.where(j <= past + i, 0.0, NEG).to(torch.float32)
    return bias[None, None].expand(batch, 1, t, past + t).contiguous()


def tree_bias(parents: list[int], past: int) -> torch.Tensor:
    """Ancestor-or-self bias for a tree placed after ``past`` cached tokens: [1,1,N,P+N]."""
    n = len(parents)
    allow = torch.zeros(n, n, dtype=torch.bool)
    for i in range(n):
        j = i
        while j >= 0:
            allow[i, j] = True
            j = parents[j]
    bias = torch.full((n, past + n), NEG, dtype=torch.float32)
    bias[:, :past] = 0.0
    bias[:, past:][allow] = 0.0
    return bias[None, None]


def tree_depths(parents: list[int]) -> list[int]:
    depth = []
    for i, p in enumerate(parents):
        depth.append(0 if p < 0 else depth[p] + 1)
    return depth
