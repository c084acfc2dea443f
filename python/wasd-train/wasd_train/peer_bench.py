"""The peer benchmark: a bundled target's own weights through Hugging Face ``transformers``, side by
side with ``wasd bench`` on the same recorded frames, threads and machine, in one run.

``python -m wasd_train.peer_bench`` (from ``python/wasd-train``, the repository's ``.venv-train``):

1. **Rebuild the PyTorch model** of a target export from its ``training_config.json`` dimensions
   (or, for a fixture without one, from its manifest and the ONNX shapes) with the pipeline's own
   classes (``models.TinyVLA``: the patch encoder + projector and a ``transformers``
   ``LlamaForCausalLM``), and load its weights from the ONNX initializers (``load_peer``). The
   TorchScript exporter keeps the module path as the name of every initializer it stores as is
   (norms, biases, the patch conv, ``pos``, the token table) but stores each ``Linear`` weight
   transposed under an anonymous ``onnx::MatMul_N`` name; the module path of those is the name of
   the ``MatMul`` node that reads it (``/layers.3/mlp/up_proj/MatMul``). Every initializer must
   map to exactly one parameter and every parameter of the vision encoder, token table and decoder
   must be covered; otherwise ``PeerLoadError`` names the tensors.
2. **Check it against ONNX Runtime** on one recorded frame (image features, prefill logits, last
   row and all rows) and against the export's ``reference.safetensors`` (``parity``).
3. **Time** per action (7 action tokens, greedy) on every frame, ``torch.set_num_threads(1)``:
   ``transformers`` ``generate`` with its KV cache (``inputs_embeds`` = ``[emb(BOS)] ++ image
   features ++ emb(text)``, the manifest's prompt layout), with the SDPA and the eager attention,
   and a hand-written greedy loop over the same ``LlamaForCausalLM`` forward with a
   ``DynamicCache`` (what remains without ``generate``'s own overhead). Each action's time starts
   from the decoded uint8 frame, as ``wasd bench``'s does: pixel normalization, tokenization,
   vision encoder, embedding, decoding. The first pass over the frames is a warm-up.
4. **In the same run**, ``wasd bench`` (1 intra-op ONNX Runtime thread) on the AR config and the
   speculative configs, in paired rounds: each round is one torch pass over the frames and then
   one short ``wasd bench`` over the same frames, so that a loaded machine's drift falls on both
   sides of a round alike. The headline ratio ``transformers AR / wasd config`` is the median
   over rounds of the two round medians' ratio (per action; the medians are over frames, the
   statistic ``wasd bench`` reports as ``median_ms``); the pooled ratio is printed beside it.
5. Before timing, the 7 tokens of ``generate`` are checked against ``wasd act --json`` of the AR
   config on a few frames.

Assisted generation (``generate(assistant_model=...)``) needs a standalone causal LM with the
target's tokenizer; the bundled drafters are EAGLE heads (they read the target's last hidden state
and have no embedding or vision input of their own), so it does not apply to these models and is
not run (``ASSISTED_NOTE``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch

from .models import TinyDims, TinyVLA, causal_bias
from .tiny_tokenizer import encode_prompt

REPO = Path(__file__).resolve().parents[3]
ACTION_TOKENS = 7
PARITY_TOL = 1e-4
ASSISTED_NOTE = ("not run: transformers' assisted generation needs a standalone causal LM as the assistant "
                 "(its own embeddings and forward over the same inputs); the bundled drafters are EAGLE "
                 "heads that read the target's last hidden state each step, so no drafter of this project "
                 "is an assistant_model")
# the files a target's PyTorch model is rebuilt from (the world bias is not: the peer runs AR targets)
PEER_FILES = ("vision_encoder.onnx", "embed_tokens.onnx", "decoder_model_merged.onnx")
# the speculative configs of the bundled LIBERO-Object AR target: lossy Spec-VLA rho=10 and lossless exact
DEFAULT_SPEC_CONFIGS = [REPO / "configs" / f"libero-object-{n}.toml"
                        for n in ("specvla-rho10-chain2", "specvla-rho10-auto", "exact-chain3", "exact-auto")]


class PeerLoadError(ValueError):
    """The export cannot be rebuilt as a PyTorch model (dimensions, names or values)."""


# ---------------------------------------------------------------------------------------------- loading


def target_dims(tdir: Path) -> TinyDims:
    """The export's model dimensions: ``training_config.json``'s ``dims`` (a pipeline export), else
    derived from the manifest and the ONNX initializer shapes (the committed fixtures)."""
    tdir = Path(tdir)
    cfg = tdir / "training_config.json"
    if cfg.is_file():
        dims = json.loads(cfg.read_text()).get("dims")
        known = {f.name for f in fields(TinyDims)}
        if not isinstance(dims, dict) or set(dims) - known:
            raise PeerLoadError(f"{cfg}: no usable 'dims' (unknown: {sorted(set(dims or {}) - known)})")
        return TinyDims(**dims)
    m = json.loads((tdir / "manifest.json").read_text())
    dec = m["decoder"]
    vis, _ = onnx_initializers(tdir / "vision_encoder.onnx")
    decw, cons = onnx_initializers(tdir / "decoder_model_merged.onnx")
    if "patchify.weight" not in vis or "pos" not in vis:
        raise PeerLoadError(f"{tdir}: vision_encoder.onnx has no patchify.weight / pos (not a patch-stem encoder)")
    gate = [n for n, c in cons.items() if any(name.endswith("/mlp/gate_proj/MatMul") for _, name in c)]
    if not gate:
        raise PeerLoadError(f"{tdir}: no gate_proj MatMul in the decoder: cannot tell the MLP width")
    patch = int(vis["patchify.weight"].shape[-1])
    grid = int(m["patch_grid"][0])
    image = int(m["image"]["height"])
    return TinyDims(hidden=int(m["hidden_size"]), layers=int(dec["num_layers"]), heads=int(dec["num_attention_heads"]),
                    kv_heads=int(dec["num_kv_heads"]), head_dim=int(dec["head_dim"]),
                    intermediate=int(decw[gate[0]].shape[1]), vocab=int(dec["vocab_size"]),
                    max_positions=int(dec["max_positions"]), image=image, patch=patch,
                    vision_width=int(vis["pos"].shape[-1]), vision_stem="patch", token_merge=image // patch // grid,
                    proprio_dim=int(m.get("proprio", {}).get("dim", 0)))


def onnx_initializers(path: Path) -> tuple[dict[str, np.ndarray], dict[str, list[tuple[str, str]]]]:
    """(initializer name -> value, initializer name -> [(op type, node name)] of the nodes reading it)."""
    import onnx
    from onnx import numpy_helper

    if not Path(path).is_file():
        raise PeerLoadError(f"missing {path}")
    m = onnx.load(str(path))
    inits = {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}
    cons: dict[str, list[tuple[str, str]]] = {n: [] for n in inits}
    for node in m.graph.node:
        for i in node.input:
            if i in cons:
                cons[i].append((node.op_type, node.name))
    return inits, cons


def _file_module(model: TinyVLA, fname: str) -> tuple[torch.nn.Module, str]:
    """The module an export file was traced from (``onnx_contract.target_exports``) and the prefix
    of its parameters' names inside ``TinyVLA``."""
    if fname == "vision_encoder.onnx":
        return model.vision, "vision."
    if fname == "embed_tokens.onnx":
        return torch.nn.ModuleDict({"emb": model.lm.model.embed_tokens}), "lm.model.embed_tokens."
    return torch.nn.ModuleDict({"lm": model.lm}), ""


def map_initializers(model: TinyVLA, fname: str, inits: dict, cons: dict) -> tuple[dict[str, np.ndarray], list[str]]:
    """Map one file's initializers to ``model``'s parameter names: (name -> value in the parameter's
    layout, problems). Named initializers are module paths of the traced wrapper (``lm.model.norm.weight``,
    ``emb.weight``, ``block.ln1.bias``); ``onnx::MatMul_N`` ones are transposed ``Linear`` weights
    named by their ``MatMul`` node's scope (exact path first, else the one parameter whose path ends
    with it)."""
    module, _ = _file_module(model, fname)
    canon = {id(p): n for n, p in model.named_parameters()}
    local = {n: p for n, p in module.named_parameters()}
    out: dict[str, np.ndarray] = {}
    problems: list[str] = []
    for iname, arr in inits.items():
        transposed = False
        if arr.dtype.kind in "iu" and iname not in local:
            continue  # a shape operand (scripts/optimize-graphs.py makes them constant), not a weight
        if iname in local:
            pname = iname
        else:
            scopes = {name.rsplit("/", 1)[0].strip("/").replace("/", ".") for op, name in cons.get(iname, [])
                      if op == "MatMul" and name.endswith("/MatMul")}
            if len(scopes) != 1:
                problems.append(f"{fname}: initializer {iname!r} {list(arr.shape)} has no module path "
                                f"(read by {cons.get(iname)})")
                continue
            scope = scopes.pop()
            hits = [n for n in local if n == f"{scope}.weight"] or [n for n in local if n.endswith(f".{scope}.weight")]
            if len(hits) != 1:
                problems.append(f"{fname}: initializer {iname!r} (MatMul scope {scope!r}) matches {hits or 'no parameter'}")
                continue
            pname, transposed = hits[0], True
        p = local[pname]
        cname = canon[id(p)]
        val = arr.T if transposed else arr
        if tuple(val.shape) != tuple(p.shape) or val.dtype != np.float32:
            problems.append(f"{fname}: initializer {iname!r} is {val.dtype}{list(val.shape)}{' (transposed)' * transposed}, "
                            f"parameter {cname} is {list(p.shape)}")
            continue
        if cname in out:
            problems.append(f"{fname}: parameter {cname} is held by two initializers")
            continue
        out[cname] = np.array(val, dtype=np.float32, order="C", copy=True)
    return out, problems


def load_peer(tdir: Path, dims: TinyDims | None = None) -> tuple[TinyVLA, dict]:
    """The target export at ``tdir`` as a ``TinyVLA`` (vision encoder, token table, decoder loaded;
    the world bias, if any, left as built and unused) and a report: parameters loaded, the mapping
    (``named`` / ``matmul`` counts) and the parameters no file holds. Raises ``PeerLoadError`` naming
    the tensors when a mapping fails."""
    tdir = Path(tdir)
    d = dims or target_dims(tdir)
    torch.manual_seed(0)
    model = TinyVLA(d).eval()
    loaded: dict[str, np.ndarray] = {}
    problems: list[str] = []
    kinds = {"named": 0, "matmul": 0}
    for fname in PEER_FILES:
        inits, cons = onnx_initializers(tdir / fname)
        got, bad = map_initializers(model, fname, inits, cons)
        problems += bad
        kinds["matmul"] += sum(1 for n in inits if n.startswith("onnx::"))
        kinds["named"] += sum(1 for n in inits if not n.startswith("onnx::"))
        for k, v in got.items():
            if k in loaded:
                problems.append(f"{fname}: parameter {k} also held by an earlier file")
            loaded[k] = v
    want = [n for n, _ in model.named_parameters() if not n.startswith("wab.")]
    missing = [n for n in want if n not in loaded]
    if missing:
        problems.append(f"no initializer holds {len(missing)} parameters: {missing}")
    if problems:
        raise PeerLoadError(f"{tdir}: " + "; ".join(problems))
    with torch.no_grad():
        for n, p in model.named_parameters():
            if n in loaded:
                p.copy_(torch.from_numpy(loaded[n]))
    model.requires_grad_(False)
    return model, {"dir": str(tdir), "dims": asdict(d), "parameters_loaded": len(loaded), "initializers": kinds}


# ---------------------------------------------------------------------------------------------- inputs


def load_frames(obs_dir: Path) -> list[dict]:
    """The recorded observations (``wasd-observations/1``): decoded uint8 HWC frames, instruction, proprio."""
    from PIL import Image

    obs_dir = Path(obs_dir)
    doc = json.loads((obs_dir / "observations.json").read_text())
    frames = []
    for o in doc["observations"]:
        img = np.array(Image.open(obs_dir / o["image"]).convert("RGB"), dtype=np.uint8)
        frames.append({"image": img, "path": str(obs_dir / o["image"]), "instruction": o["instruction"],
                       "step": int(o.get("step", 0)), "proprio": [float(x) for x in o.get("proprio", [])]})
    return frames


class Peer:
    """A rebuilt target with its tokenizer: the prompt embeddings of one frame as the manifest lays
    them out, and the 7 action tokens by each decoding path."""

    def __init__(self, tdir: Path, dims: TinyDims | None = None):
        from tokenizers import Tokenizer

        self.tdir = Path(tdir)
        self.manifest = json.loads((self.tdir / "manifest.json").read_text())
        layout = self.manifest["prompt"]["layout"]
        if layout != ["bos", "image", "text"]:
            raise PeerLoadError(f"{tdir}: prompt layout {layout} (the peer implements [bos, image, text])")
        self.model, self.report = load_peer(self.tdir, dims)
        self.d = self.model.d
        self.tok = Tokenizer.from_file(str(self.tdir / "tokenizer.json"))
        im = self.manifest["image"]
        self.mean = torch.tensor(im["mean"], dtype=torch.float32)
        self.std = torch.tensor(im["std"], dtype=torch.float32)
        self.rescale = float(im["rescale"])
        self.lm = self.model.lm
        from transformers import GenerationConfig

        # exactly 7 new tokens, greedy, as the runtime decodes them (no EOS stop: the policy needs 7)
        self.lm.generation_config = GenerationConfig(bos_token_id=self.manifest["prompt"]["bos_token_id"], pad_token_id=0,
                                                     eos_token_id=None, do_sample=False, max_new_tokens=ACTION_TOKENS)

    def pixel_values(self, image_u8: np.ndarray) -> torch.Tensor:
        if image_u8.shape != (self.d.image, self.d.image, 3):
            raise ValueError(f"frame is {image_u8.shape}, the target takes {self.d.image}x{self.d.image}x3")
        x = torch.from_numpy(image_u8).float().mul_(self.rescale)
        return ((x - self.mean) / self.std).permute(2, 0, 1)[None].contiguous()

    def proprio(self, frame: dict) -> torch.Tensor | None:
        if not self.d.proprio_dim:
            return None
        if len(frame["proprio"]) != self.d.proprio_dim:
            raise ValueError(f"{frame['path']}: proprio has {len(frame['proprio'])} values, the target takes {self.d.proprio_dim}")
        return torch.tensor([frame["proprio"]], dtype=torch.float32)

    def input_ids(self, instruction: str) -> list[int]:
        return encode_prompt(self.tok, instruction)

    def prefill_embeds(self, frame: dict) -> torch.Tensor:
        """``[emb(BOS)] ++ image_features ++ emb(text)`` ([1, P, hidden])."""
        ids = torch.tensor([self.input_ids(frame["instruction"])])
        img = self.model.vision(self.pixel_values(frame["image"]), self.proprio(frame))
        emb = self.lm.model.embed_tokens(ids)
        return torch.cat([emb[:, :1], img, emb[:, 1:]], dim=1)

    def generate(self, frame: dict) -> list[int]:
        """``transformers`` ``generate``: greedy, KV cache, ``inputs_embeds`` (only new tokens come back)."""
        return self.generate_from_embeds(self.prefill_embeds(frame))

    def generate_from_embeds(self, pre: torch.Tensor) -> list[int]:
        """``generate`` on prompt embeddings already laid out ([1, P, hidden])."""
        out = self.lm.generate(inputs_embeds=pre, attention_mask=torch.ones(pre.shape[:2], dtype=torch.long),
                               max_new_tokens=ACTION_TOKENS, do_sample=False)
        return out[0, -ACTION_TOKENS:].tolist()

    def manual(self, frame: dict) -> list[int]:
        """A hand-written greedy loop over the same ``LlamaForCausalLM`` forward and a ``DynamicCache``."""
        from transformers import DynamicCache

        pre = self.prefill_embeds(frame)
        cache = DynamicCache(config=self.lm.config)
        out = self.lm(inputs_embeds=pre, cache=cache, use_cache=True, logits_to_keep=1)
        toks = [int(out.logits[0, -1].argmax())]
        p = pre.shape[1]
        while len(toks) < ACTION_TOKENS:
            out = self.lm(input_ids=torch.tensor([[toks[-1]]]), cache=cache, use_cache=True,
                          position_ids=torch.tensor([[p]]))
            p += 1
            toks.append(int(out.logits[0, -1].argmax()))
        return toks


# ---------------------------------------------------------------------------------------------- parity


def _ort(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def parity(peer: Peer, frame: dict) -> dict:
    """The rebuilt model against ONNX Runtime on ``frame`` (image features, prefill logits: last row
    and all rows, greedy tokens of both) and against ``reference.safetensors`` where it has the
    prefill (decoder on the reference's own ``prefill.inputs_embeds``)."""
    d, t = peer.d, peer.tdir
    res: dict = {}
    ids = np.array([peer.input_ids(frame["instruction"])], np.int64)
    pv = peer.pixel_values(frame["image"])
    pr = peer.proprio(frame)
    feed = {"pixel_values": pv.numpy()} | ({"proprio": pr.numpy()} if pr is not None else {})
    img_o = _ort(t / "vision_encoder.onnx").run(None, feed)[0]
    emb_o = _ort(t / "embed_tokens.onnx").run(None, {"input_ids": ids})[0]
    pre_o = np.concatenate([emb_o[:, :1], img_o, emb_o[:, 1:]], 1)
    P = pre_o.shape[1]
    dec = _ort(t / "decoder_model_merged.onnx")
    kvn = [f"past_key_values.{i}.{k}" for i in range(d.layers) for k in ("key", "value")]
    empty = np.zeros((1, d.kv_heads, 0, d.head_dim), np.float32)
    logits_o = dec.run(None, {"inputs_embeds": pre_o, "attention_bias": causal_bias(P, 0).numpy(),
                              "position_ids": np.arange(P, dtype=np.int64)[None], **{n: empty for n in kvn}})[0]
    with torch.no_grad():
        img_t = peer.model.vision(pv, pr).numpy()
        pre_t = peer.prefill_embeds(frame)
        logits_t = peer.lm(inputs_embeds=pre_t).logits.numpy()
    res["max_abs.image_features"] = float(np.abs(img_t - img_o).max())
    res["max_abs.prefill_embeds"] = float(np.abs(pre_t.numpy() - pre_o).max())
    res["max_abs.prefill_logits_last_row"] = float(np.abs(logits_t[0, -1] - logits_o[0, -1]).max())
    res["max_abs.prefill_logits_all_rows"] = float(np.abs(logits_t - logits_o).max())
    ref = t / "reference.safetensors"
    if ref.is_file():
        from safetensors.numpy import load_file

        R = load_file(str(ref))
        if "prefill.inputs_embeds" in R and "prefill.logits" in R:
            with torch.no_grad():
                lr = peer.lm(inputs_embeds=torch.from_numpy(R["prefill.inputs_embeds"])).logits.numpy()
            res["max_abs.reference_prefill_logits"] = float(np.abs(lr - R["prefill.logits"]).max())
    res["worst"] = max(v for k, v in res.items() if k.startswith("max_abs"))
    res["ok"] = res["worst"] <= PARITY_TOL
    return res


# ---------------------------------------------------------------------------------------------- wasd


def wasd_bin() -> Path:
    return Path(os.environ.get("WASD_BIN", REPO / "target" / "release" / "wasd"))


def wasd_act_tokens(config: Path, frame: dict) -> list[int]:
    cmd = [str(wasd_bin()), "act", "--config", str(config), "--image", frame["path"], "--instruction",
           frame["instruction"], "--step", str(frame["step"]), "--json"]
    if frame["proprio"]:
        cmd += ["--proprio", ",".join(repr(x) for x in frame["proprio"])]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=True)
    return [int(x) for x in json.loads(out.stdout)["tokens"]]


def exact_chain_config(tmp: Path, target: Path, drafter: Path, gamma: int) -> Path:
    """A lossless chain config for the AR target, written for this run (``--exact-chain-drafter``)."""
    p = tmp / f"peer-exact-chain{gamma}.toml"
    p.write_text(f'name = "LIBERO-Object exact chain{gamma} (peer_bench)"\n[target]\ndir = "{target}"\n'
                 f'unnorm_key = "libero_object"\n[world_bias]\nkind = "none"\n[drafter]\nkind = "eagle"\n'
                 f'dir = "{drafter}"\nshape = "chain"\ngamma = {gamma}\n[verifier]\nkind = "exact"\n')
    return p


def run_wasd_bench(configs: list[Path], obs: Path, repeat: int, json_out: Path) -> tuple[list[dict], str]:
    cmd = [str(wasd_bin()), "bench", "--config", *map(str, configs), "--observations", str(obs),
           "--repeat", str(repeat), "--json", str(json_out)]
    print("+", " ".join(cmd), flush=True)
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"wasd bench failed ({out.returncode}):\n{out.stderr}")
    return json.loads(json_out.read_text()), out.stdout


# ---------------------------------------------------------------------------------------------- timing


def _timed(fn, frame) -> tuple[float, list[int]]:
    t0 = time.perf_counter()
    with torch.inference_mode():
        toks = fn(frame)
    return (time.perf_counter() - t0) * 1e3, toks


def torch_variants(target: Path, peer: Peer) -> dict:
    """The transformers paths timed: ``generate`` with SDPA (transformers' default attention) and
    with eager attention (what the export traced), and the hand loop (SDPA)."""
    eager = Peer(target)
    eager.lm.set_attn_implementation("eager")
    peer.lm.set_attn_implementation("sdpa")
    return {"transformers generate (sdpa)": peer.generate,
            "transformers hand loop, DynamicCache (sdpa)": peer.manual,
            "transformers generate (eager)": eager.generate}


HF_AR = "transformers generate (sdpa)"


def stage_breakdown(peer: Peer, frames: list[dict]) -> dict:
    """Where transformers' time per action goes (the hand loop's stages, SDPA; one pass, medians in
    ms): pixels + tokens + vision encoder + embedding, the prefill forward, one decode step."""
    from transformers import DynamicCache

    st = {"vision_and_embed": [], "prefill": [], "decode_step": []}
    with torch.inference_mode():
        for f in frames:
            t0 = time.perf_counter()
            pre = peer.prefill_embeds(f)
            t1 = time.perf_counter()
            cache = DynamicCache(config=peer.lm.config)
            out = peer.lm(inputs_embeds=pre, cache=cache, use_cache=True, logits_to_keep=1)
            tok, p = int(out.logits[0, -1].argmax()), pre.shape[1]
            t2 = time.perf_counter()
            st["vision_and_embed"].append((t1 - t0) * 1e3)
            st["prefill"].append((t2 - t1) * 1e3)
            for _ in range(ACTION_TOKENS - 1):
                t3 = time.perf_counter()
                out = peer.lm(input_ids=torch.tensor([[tok]]), cache=cache, use_cache=True, position_ids=torch.tensor([[p]]))
                tok, p = int(out.logits[0, -1].argmax()), p + 1
                st["decode_step"].append((time.perf_counter() - t3) * 1e3)
    return {k: statistics.median(v) for k, v in st.items()}


def measure_rounds(variants: dict, frames: list[dict], configs: list[Path], obs: Path, rounds: int,
                   bench_repeat: int, tmp: Path) -> tuple[dict, dict, list[str]]:
    """``rounds`` paired rounds, each one torch pass over the frames (every variant per frame) and
    then one ``wasd bench --repeat bench_repeat`` over the same frames: the two sides of a round
    run within seconds of each other, so a loaded machine's drift falls on both. Returns
    (torch latencies per variant per round, wasd bench rows per round, the bench outputs);
    tokens of every torch path are checked equal to ``generate``'s on every frame."""
    for f in frames:  # warm-up pass
        for fn in variants.values():
            _timed(fn, f)
    lat = {k: [[] for _ in range(rounds)] for k in variants}
    wasd: dict[str, list[dict]] = {}
    outs = []
    for r in range(rounds):
        for f in frames:
            toks = {}
            for k, fn in variants.items():
                ms, toks[k] = _timed(fn, f)
                lat[k][r].append(ms)
            if any(t != toks[HF_AR] for t in toks.values()):
                raise RuntimeError(f"{f['path']}: the torch paths disagree: {toks}")
        rows, out = run_wasd_bench(configs, obs, bench_repeat, tmp / f"bench-{r}.json")
        outs.append(out)
        for row in rows:
            wasd.setdefault(row["name"], []).append(row)
        print(f"round {r + 1}/{rounds}: {HF_AR} {statistics.median(lat[HF_AR][r]):.2f} ms; "
              + ", ".join(f"{row['name']} {row['median_ms']:.2f} ms" for row in rows), flush=True)
    return lat, wasd, outs


def summarize(lat: dict, wasd: dict) -> dict:
    """Per-action medians and the ratios: ``paired`` = the median over rounds of (transformers AR's
    round median / the wasd config's round median), the headline; ``pooled`` = transformers AR's
    median over all its queries / the median of the config's round medians."""
    torch_rows = {}
    for k, per_round in lat.items():
        allq = [x for r in per_round for x in r]
        torch_rows[k] = {"median_ms": statistics.median(allq), "p90_ms": float(np.percentile(allq, 90)),
                         "queries": len(allq), "round_medians_ms": [statistics.median(r) for r in per_round]}
    hf = torch_rows[HF_AR]
    wasd_rows = []
    for name, rows in wasd.items():
        med = [r["median_ms"] for r in rows]
        wasd_rows.append({"name": name, "config": rows[0]["config"], "lossless": rows[0]["lossless"],
                          "autoregressive": rows[0]["autoregressive"], "median_ms": statistics.median(med),
                          "round_medians_ms": med,
                          "speedup_vs_own_ar": statistics.median(r["speedup_vs_baseline"] for r in rows),
                          "tokens_differing_from_ar": rows[-1]["tokens_differing_from_baseline"],
                          "transformers_ar_over_this_per_round": [a / b for a, b in zip(hf["round_medians_ms"], med)],
                          "transformers_ar_over_this_paired": statistics.median(
                              a / b for a, b in zip(hf["round_medians_ms"], med)),
                          "transformers_ar_over_this_pooled": hf["median_ms"] / statistics.median(med)})
    ar = [r for r in wasd_rows if r["autoregressive"]]
    spec = [r for r in wasd_rows if not r["autoregressive"]]
    best = min(spec, key=lambda r: r["median_ms"], default=None)
    best_ll = min((r for r in spec if r["lossless"]), key=lambda r: r["median_ms"], default=None)

    def ratio(row):
        return None if row is None else row["transformers_ar_over_this_paired"]

    return {"torch": torch_rows, "wasd": wasd_rows,
            "ratios": {"transformers_ar_over_wasd_ar": ratio(ar[0] if ar else None),
                       "transformers_ar_over_wasd_best": ratio(best), "wasd_best": best and best["name"],
                       "transformers_ar_over_wasd_best_lossless": ratio(best_ll),
                       "wasd_best_lossless": best_ll and best_ll["name"], "goal": 5.0}}


def print_summary(s: dict) -> None:
    print("\nms per action (torch: median over frames x rounds; wasd: median of the rounds' bench medians), 1 thread each:")
    for k, r in s["torch"].items():
        print(f"  {k:48s} {r['median_ms']:8.2f}  (p90 {r['p90_ms']:.2f}, n={r['queries']})")
    for r in s["wasd"]:
        print(f"  wasd: {r['name']:42s} {r['median_ms']:8.2f}  transformers AR / this: paired {r['transformers_ar_over_this_paired']:.2f}x,"
              f" pooled {r['transformers_ar_over_this_pooled']:.2f}x, rounds {min(r['transformers_ar_over_this_per_round']):.2f}-"
              f"{max(r['transformers_ar_over_this_per_round']):.2f}x; vs its own AR {r['speedup_vs_own_ar']:.2f}x")
    print("\nratios (paired):", json.dumps(s["ratios"], indent=1))
    print("assisted generation:", ASSISTED_NOTE)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m wasd_train.peer_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default=str(REPO / "models/libero_object/ar_target"))
    ap.add_argument("--observations", default=str(REPO / "fixtures/observations/libero_object"))
    ap.add_argument("--ar-config", default=str(REPO / "configs/libero-object-ar.toml"))
    ap.add_argument("--spec-config", nargs="*", default=[str(c) for c in DEFAULT_SPEC_CONFIGS if c.is_file()],
                    help="speculative configs of the same target (default: the bundled LIBERO-Object ones that exist)")
    ap.add_argument("--exact-chain-drafter", default="",
                    help="also bench a lossless chain with this drafter, from a config written for the run (default: none)")
    ap.add_argument("--exact-chain-gamma", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=10, help="paired rounds: one torch pass, then one wasd bench (after a warm-up pass)")
    ap.add_argument("--bench-repeat", type=int, default=2, help="wasd bench --repeat of each round")
    ap.add_argument("--check-frames", type=int, default=3, help="frames whose generate tokens are checked against wasd act")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)

    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    target, obs = Path(args.target).resolve(), Path(args.observations).resolve()
    frames = load_frames(obs)
    peer = Peer(target)
    print(f"rebuilt {target}: {peer.report['parameters_loaded']} parameters from {peer.report['initializers']} initializers")
    par = parity(peer, frames[0])
    print("parity vs ONNX Runtime / reference:", json.dumps(par))
    if not par["ok"]:
        raise SystemExit(f"parity failed: {par}")
    check = []  # the same 7 tokens as wasd's AR
    for f in frames[: args.check_frames]:
        with torch.inference_mode():
            g = peer.generate(f)
        w = wasd_act_tokens(Path(args.ar_config), f)
        check.append({"image": Path(f["path"]).name, "transformers": g, "wasd": w, "equal": g == w})
        print(f"tokens {Path(f['path']).name}: transformers {g} wasd {w} {'==' if g == w else '!='}")
    if not all(c["equal"] for c in check):
        raise SystemExit("transformers generate and wasd act disagree on the AR tokens")
    variants = torch_variants(target, peer)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        configs = [Path(args.ar_config).resolve()] + [Path(c).resolve() for c in args.spec_config]
        if args.exact_chain_drafter:
            configs.append(exact_chain_config(tmp, target, Path(args.exact_chain_drafter).resolve(), args.exact_chain_gamma))
        load0 = os.getloadavg()
        lat, wasd, outs = measure_rounds(variants, frames, configs, obs, args.rounds, args.bench_repeat, tmp)
    print("\nlast round's wasd bench:\n" + outs[-1])
    s = summarize(lat, wasd)
    s["torch_stages_ms"] = stage_breakdown(peer, frames)
    print_summary(s)
    print("transformers hand loop stages (ms, medians of one pass):", json.dumps(s["torch_stages_ms"]))
    if args.json:
        import transformers

        result = {"target": str(target), "observations": str(obs), "frames": len(frames), "rounds": args.rounds,
                  "bench_repeat": args.bench_repeat, "load": peer.report, "parity": par, "token_check": check, **s,
                  "assisted_generation": ASSISTED_NOTE, "threads": {"torch": torch.get_num_threads(), "ort_intra_op": 1},
                  "versions": {"torch": torch.__version__, "transformers": transformers.__version__},
                  "loadavg_start": load0, "loadavg_end": os.getloadavg(), "wasd_bench_stdout": outs}
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
