"""Reading an OpenVLA checkpoint in its published Hugging Face layout.

What upstream's ``OpenVLAForActionPrediction`` is built from (our reading of
``prismatic/extern/hf/{configuration,modeling,processing}_prismatic.py``):

* ``config.json``: ``timm_model_ids`` / ``image_sizes`` / ``timm_override_act_layers`` (one entry
  per backbone), ``use_fused_vision_backbone``, ``arch_specifier``, ``text_config`` (overrides on
  transformers' ``LlamaConfig`` defaults; the real 7B lists little more than ``vocab_size: 32064``),
  ``pad_to_multiple_of`` (the action codec's base is ``text_config.vocab_size - pad_to_multiple_of``),
  ``n_action_bins`` and ``norm_stats[dataset]["action"]``;
* ``model.safetensors.index.json`` + shards (or a single ``model.safetensors``), read tensor by
  tensor so that only the part being built is in memory;
* ``preprocessor_config.json``: per-backbone ``input_sizes``, ``means`` / ``stds`` and the
  ``tvf_normalize_params`` the processor actually applies (they win when present, as they do in
  ``PrismaticImageProcessor``), ``image_resize_strategy``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch


class CheckpointError(ValueError):
    """The directory is not an OpenVLA checkpoint this exporter can read (the message says why)."""


@dataclass
class Checkpoint:
    """A checkpoint directory: its configs and where each tensor lives."""

    dir: Path
    config: dict
    preprocessor: dict
    weight_map: dict[str, str] = field(repr=False)

    @classmethod
    def load(cls, path: Path) -> "Checkpoint":
        path = Path(path)
        cfg = _json(path / "config.json")
        for key in ("timm_model_ids", "image_sizes", "use_fused_vision_backbone", "arch_specifier", "text_config",
                    "n_action_bins", "norm_stats"):
            if key not in cfg:
                raise CheckpointError(f"{path / 'config.json'}: missing `{key}` (is this an OpenVLA checkpoint?)")
        n_backbones = 2 if cfg["use_fused_vision_backbone"] else 1
        if len(cfg["timm_model_ids"]) != n_backbones or len(cfg["image_sizes"]) != n_backbones:
            raise CheckpointError(f"{path / 'config.json'}: use_fused_vision_backbone={cfg['use_fused_vision_backbone']} "
                                  f"needs {n_backbones} timm_model_ids and image_sizes")
        pre = _json(path / "preprocessor_config.json") if (path / "preprocessor_config.json").exists() else {}
        index = path / "model.safetensors.index.json"
        if index.exists():
            weight_map = _json(index)["weight_map"]
        elif (path / "model.safetensors").exists():
            from safetensors import safe_open

            with safe_open(str(path / "model.safetensors"), "pt") as f:
                weight_map = {k: "model.safetensors" for k in f.keys()}
        else:
            raise CheckpointError(f"{path}: neither model.safetensors.index.json nor model.safetensors")
        for shard in sorted(set(weight_map.values())):
            if not (path / shard).exists():
                raise CheckpointError(f"{path}: shard {shard} named by the index is missing")
        return cls(path, cfg, pre, weight_map)

    @property
    def n_backbones(self) -> int:
        return 2 if self.config["use_fused_vision_backbone"] else 1

    def tensors(self, prefix: str) -> dict[str, torch.Tensor]:
        """Every tensor whose key starts with ``prefix`` (prefix removed), as float32, read shard
        by shard."""
        return self._under(prefix, lambda f, k: f.get_tensor(k).to(torch.float32))

    def read(self, key: str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """One tensor, as ``dtype`` (the streamed export reads the weights this way, one at a time)."""
        from safetensors import safe_open

        if key not in self.weight_map:
            raise CheckpointError(f"{self.dir}: no tensor `{key}`")
        with safe_open(str(self.dir / self.weight_map[key]), "pt") as f:
            return f.get_tensor(key).to(dtype)

    def shape(self, key: str) -> list[int]:
        """A tensor's shape from its shard's header (no data read)."""
        from safetensors import safe_open

        with safe_open(str(self.dir / self.weight_map[key]), "pt") as f:
            return list(f.get_slice(key).get_shape())

    def placeholders(self, prefix: str, ph) -> dict[str, torch.Tensor]:
        """Like ``tensors`` but every tensor is a ``streaming.Placeholders`` stand-in of its shape
        (read from the shard headers; no data is loaded)."""
        return self._under(prefix, lambda f, k: ph.make(k, f.get_slice(k).get_shape()))

    def _under(self, prefix: str, value) -> dict[str, torch.Tensor]:
        """``{key without prefix: value(open shard, key)}`` for every key under ``prefix``, each
        shard opened once."""
        from safetensors import safe_open

        keys = [k for k in self.weight_map if k.startswith(prefix)]
        if not keys:
            raise CheckpointError(f"{self.dir}: no tensors under `{prefix}`")
        out: dict[str, torch.Tensor] = {}
        for shard in sorted({self.weight_map[k] for k in keys}):
            with safe_open(str(self.dir / shard), "pt") as f:
                for k in keys:
                    if self.weight_map[k] == shard:
                        out[k[len(prefix):]] = value(f, k)
        return out

    def normalization(self) -> list[tuple[list[float], list[float]]]:
        """(mean, std) per backbone, as the processor applies them."""
        pre, n = self.preprocessor, self.n_backbones
        if "tvf_normalize_params" in pre:
            params = [(p["mean"], p["std"]) for p in pre["tvf_normalize_params"]]
        elif "means" in pre and "stds" in pre:
            params = list(zip(pre["means"], pre["stds"]))
        else:
            raise CheckpointError(f"{self.dir}: preprocessor_config.json has no means/stds (tvf_normalize_params)")
        if len(params) != n:
            raise CheckpointError(f"{self.dir}: preprocessor_config.json normalizes {len(params)} images, the "
                                  f"config has {n} backbones")
        return [(list(map(float, m)), list(map(float, s))) for m, s in params]

    def image_size(self) -> int:
        sizes = set(int(s) for s in self.config["image_sizes"])
        for s in self.preprocessor.get("input_sizes", []):
            sizes.add(int(s[-1]))
            sizes.add(int(s[-2]))
        if len(sizes) != 1:
            raise CheckpointError(f"{self.dir}: backbones of different input sizes {sorted(sizes)}; the contract "
                                  "has one image input (not supported yet)")
        return sizes.pop()

    def action_stats(self) -> dict[str, dict]:
        """``{dataset: {q01, q99, mask}}`` for every dataset of ``norm_stats``."""
        out = {}
        for name, entry in self.config["norm_stats"].items():
            a = entry.get("action", entry)
            if "q01" not in a or "q99" not in a:
                raise CheckpointError(f"{self.dir}: norm_stats[{name!r}] has no action q01/q99")
            mask = a.get("mask", [True] * len(a["q01"]))
            if not (len(a["q01"]) == len(a["q99"]) == len(mask)):
                raise CheckpointError(f"{self.dir}: norm_stats[{name!r}] q01/q99/mask lengths differ")
            out[name] = {"q01": [float(x) for x in a["q01"]], "q99": [float(x) for x in a["q99"]],
                         "mask": [bool(x) for x in mask]}
        if not out:
            raise CheckpointError(f"{self.dir}: norm_stats is empty")
        dims = {len(s["q01"]) for s in out.values()}
        if len(dims) != 1:
            raise CheckpointError(f"{self.dir}: datasets with different action dims {sorted(dims)}")
        return out


def _json(path: Path) -> dict:
    if not path.exists():
        raise CheckpointError(f"{path} is missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: not JSON ({e})") from e
