"""What the evaluator needs to know about a wasd TOML config: id, parts, model hashes."""
from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path


def file_hash(p: Path) -> str:
    """sha256 of one file's contents, hex."""
    with open(p, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def model_dir_hash(d: Path) -> str:
    """sha256 over the model dir's ``manifest.json`` and ``*.onnx`` files (names and contents,
    sorted by name; top level only, so a target's hash does not include its drafter subfolder)."""
    d = Path(d)
    files = [d / "manifest.json"] if (d / "manifest.json").is_file() else []
    files += sorted(p for p in d.glob("*.onnx") if p.is_file())
    if not files:
        raise FileNotFoundError(f"{d}: no manifest.json or *.onnx to hash")
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode() + b"\0")
        h.update(bytes.fromhex(file_hash(p)))
    return h.hexdigest()


@dataclass
class ConfigInfo:
    """One decoding configuration (a wasd TOML file)."""

    path: Path
    id: str
    name: str
    target_dir: Path
    drafter_dir: Path | None
    world_bias_dir: Path | None
    world_bias: str
    drafter: dict
    verifier: dict
    model_hashes: dict = field(default_factory=dict)
    prefill_reuse: dict | None = None  # [target.prefill_reuse] (lossy), None when off

    @property
    def autoregressive(self) -> bool:
        """Plain AR decoding: no drafter and no prefill drafting."""
        return self.drafter.get("kind", "none") == "none" and self.drafter.get("prefill_draft", "none") == "none"

    @property
    def rho(self) -> float | None:
        if self.autoregressive:
            return None
        if self.drafter.get("kind", "none") == "none":  # prefill drafting alone: its tolerance
            return float(self.drafter.get("prefill_draft_rho", 0.0))
        if self.verifier.get("kind", "exact") == "exact":
            return 0.0
        r = self.verifier.get("rho")
        return float(r) if r is not None else None

    def as_record(self) -> dict:
        return {
            "config": self.id,
            "config_name": self.name,
            "config_path": str(self.path),
            "world_bias": self.world_bias,
            "drafter": self.drafter,
            "verifier": self.verifier,
            "autoregressive": self.autoregressive,
            "rho": self.rho,
            "prefill_reuse": self.prefill_reuse,
            "model_hashes": self.model_hashes,
        }


def _label(cfg: dict) -> str:
    # Mirrors PolicyConfig::label (crates/adapters/src/config.rs) for configs without `name`.
    if cfg.get("name"):
        return cfg["name"]
    wb = "" if cfg.get("world_bias", {}).get("kind", "none") == "none" else "WA "
    d = cfg.get("drafter", {})
    v = cfg.get("verifier", {})
    vk = v.get("kind", "exact")
    vs = f"rho={v['rho']}" if vk == "rho" and "rho" in v else vk
    pr = d.get("prefill_draft_rho") or 0
    prior = "" if d.get("prefill_draft", "none") == "none" else (f" + prefill draft rho={pr}" if pr > 0 else " + prefill draft exact")
    if d.get("kind", "none") == "none":
        return f"{wb}AR{prior}"
    return f"{wb}{d.get('kind')} {d.get('shape', 'tree')} {vs}{prior}"


def load_config(path: str | Path, config_id: str | None = None) -> ConfigInfo:
    path = Path(path).resolve()
    with open(path, "rb") as f:
        cfg = tomllib.load(f)
    base = path.parent

    def res(p):
        p = Path(p)
        return (p if p.is_absolute() else base / p).resolve()

    tdir = res(cfg["target"]["dir"])
    d = dict(cfg.get("drafter", {}))
    d.setdefault("kind", "none")
    ddir = res(d["dir"]) if d.get("dir") else None
    wbk = cfg.get("world_bias", {}).get("kind", "none")
    wdir = res(cfg["world_bias"]["dir"]) if cfg.get("world_bias", {}).get("dir") else None
    v = dict(cfg.get("verifier", {}))
    v.setdefault("kind", "exact")
    hashes = {"target": model_dir_hash(tdir)}
    if ddir is not None and d["kind"] != "none":
        hashes["drafter"] = model_dir_hash(ddir)
    if d.get("store") and d["kind"] != "none":  # retrieval / hybrid drafters (HeiSD)
        store = res(d["store"])
        hashes["retrieval_store"] = file_hash(store)
        d["store"] = str(store)
    if wdir is not None and wbk != "none":
        hashes["world_bias"] = model_dir_hash(wdir)
    if "dir" in d:
        d["dir"] = str(ddir)
    return ConfigInfo(
        path=path,
        id=config_id or path.stem,
        name=_label(cfg),
        target_dir=tdir,
        drafter_dir=ddir,
        world_bias_dir=wdir,
        world_bias=wbk,
        drafter=d,
        verifier=v,
        model_hashes=hashes,
        prefill_reuse=cfg["target"].get("prefill_reuse"),
    )
