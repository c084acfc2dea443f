"""A PyTorch forward of an OpenVLA checkpoint written for the parity tests, independent of the
exporter's modules: the shards read with ``safetensors.torch.load_file``, the backbones through
timm's own ``get_intermediate_layers`` (as upstream calls it), each fed its own normalization of
the image (as upstream's processor does), the projector as plain functional ops, and a stock
``LlamaForCausalLM`` with its own causal masking (no custom bias, no cache)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F


class Reference:
    def __init__(self, ckpt: Path):
        import sentencepiece as spm
        import timm
        from safetensors.torch import load_file
        from transformers import LlamaConfig, LlamaForCausalLM

        self.cfg = json.loads((ckpt / "config.json").read_text())
        pre = json.loads((ckpt / "preprocessor_config.json").read_text())
        index = json.loads((ckpt / "model.safetensors.index.json").read_text())
        sd: dict[str, torch.Tensor] = {}
        for shard in sorted(set(index["weight_map"].values())):
            sd.update({k: v.float() for k, v in load_file(str(ckpt / shard)).items()})
        self.norms = [(torch.tensor(p["mean"]), torch.tensor(p["std"])) for p in pre["tvf_normalize_params"]]
        self.vits = []
        for k, prefix in enumerate(["vision_backbone.featurizer.", "vision_backbone.fused_featurizer."]):
            vit = timm.create_model(self.cfg["timm_model_ids"][k], pretrained=False, num_classes=0,
                                    img_size=self.cfg["image_sizes"][k])
            w = {n[len(prefix):].replace(".scale_factor", ".gamma"): t for n, t in sd.items() if n.startswith(prefix)}
            vit.load_state_dict(w, strict=True)
            self.vits.append(vit.eval())
        self.proj = {n[len("projector."):]: t for n, t in sd.items() if n.startswith("projector.")}
        tc = {k: v for k, v in self.cfg["text_config"].items() if k not in ("model_type", "torch_dtype")}
        self.lm = LlamaForCausalLM(LlamaConfig(**tc)).eval()
        self.lm.load_state_dict({n[len("language_model."):]: t for n, t in sd.items()
                                 if n.startswith("language_model.")}, strict=True)
        self.sp = spm.SentencePieceProcessor(model_file=str(ckpt / "tokenizer.model"))
        self.vocab_size = self.cfg["text_config"]["vocab_size"] - self.cfg["pad_to_multiple_of"]
        stats = self.cfg["norm_stats"]
        self.stats = {k: v["action"] for k, v in stats.items()}

    def input_ids(self, instruction: str) -> list[int]:
        """BOS + sentencepiece ids of the prompt, then the standalone "▁" piece unless already last
        (``predict_action``'s 29871 rule with this vocabulary's id)."""
        prompt = f"In: What action should the robot take to {instruction.lower()}?\nOut:"
        ids = [self.sp.bos_id()] + self.sp.encode(prompt)
        space = self.sp.piece_to_id("\u2581")
        return ids if ids[-1] == space else ids + [space]

    def pixel_values(self, image: np.ndarray) -> list[torch.Tensor]:
        x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0
        return [(x - m[None, :, None, None]) / s[None, :, None, None] for m, s in self.norms]

    @torch.no_grad()
    def image_features(self, image: np.ndarray) -> torch.Tensor:
        feats = [vit.get_intermediate_layers(x, n=[len(vit.blocks) - 2])[0]
                 for vit, x in zip(self.vits, self.pixel_values(image))]
        p = self.proj
        h = F.gelu(F.linear(torch.cat(feats, dim=2), p["fc1.weight"], p["fc1.bias"]))
        h = F.linear(h, p["fc2.weight"], p["fc2.bias"])
        if "fc3.weight" in p:
            h = F.linear(F.gelu(h), p["fc3.weight"], p["fc3.bias"])
        return h

    @torch.no_grad()
    def prefill_embeds(self, image: np.ndarray, ids: list[int]) -> torch.Tensor:
        emb = self.lm.get_input_embeddings()(torch.tensor([ids]))
        return torch.cat([emb[:, :1], self.image_features(image), emb[:, 1:]], dim=1)

    @torch.no_grad()
    def logits(self, prefill: torch.Tensor, extra: list[int]) -> torch.Tensor:
        """Logits [L + len(extra), V] of a plain forward over the prefill followed by ``extra`` ids."""
        x = prefill
        if extra:
            x = torch.cat([x, self.lm.get_input_embeddings()(torch.tensor([extra]))], dim=1)
        return self.lm(inputs_embeds=x).logits[0]

    def greedy(self, prefill: torch.Tensor, n: int) -> list[int]:
        toks: list[int] = []
        for _ in range(n):
            toks.append(int(self.logits(prefill, toks)[-1].argmax()))
        return toks

    def actions(self, tokens: list[int], key: str) -> np.ndarray:
        """``predict_action``'s decoding and un-normalization."""
        bins = np.linspace(-1, 1, self.cfg["n_action_bins"])
        centers = (bins[:-1] + bins[1:]) / 2.0
        d = np.clip(self.vocab_size - np.array(tokens) - 1, 0, centers.shape[0] - 1)
        a = centers[d]
        s = self.stats[key]
        mask = np.array(s.get("mask", [True] * len(a)))
        hi, lo = np.array(s["q99"]), np.array(s["q01"])
        return np.where(mask, 0.5 * (a + 1) * (hi - lo) + lo, a)
