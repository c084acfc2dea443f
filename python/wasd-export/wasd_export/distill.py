"""``wasd-distill-drafter TARGET_DIR DATA OUT_DIR``: an EAGLE-style drafter for any target
directory of the model contract (``wasd-export openvla``'s output included), from its ONNX graphs
alone, on the user's own frames and instructions (``wasd_export.frames``: an ``observations.json``
folder or LIBERO-layout HDF5 demonstrations). No labels: self-distillation.

1. **Data from the target** (ONNX Runtime, driven as the Rust runtime drives it): per frame the
   prompt ids (the manifest's template and append rule), the runtime's resize and normalization,
   the prefill ``[BOS] ++ image features (+ world bias) ++ text``, then the target's own greedy
   action tokens one step at a time with the KV cache; kept are the input embeddings of the whole
   sequence, the target's ``hidden_states`` and its next-token distributions on the action rows.
2. **The drafter** is ``wasd_train.models.Drafter`` (``fc(cat[embed; target hidden])``, one
   ``LlamaDecoderLayer``, RMSNorm, a frozen copy of the target's ``lm_head``); the lm_head and the
   final norm are read from the decoder graph (the initializers of the ``logits`` MatMul and of the
   ``hidden_states`` Mul). Trained with the training pipeline's loss (``drafter_kl``: KL from the
   target's distribution on the action rows) and learning-rate schedule (``set_lr``, ``Clock``).
3. **Export** with the pipeline's ``export_drafter`` (``drafter.onnx``, manifest naming the
   target, ``reference.safetensors`` and an ONNX Runtime parity check against the PyTorch module),
   plus ``exact-chain.toml``: exact verification of the drafter's chains, lossless by construction.

``distill_report.json`` holds the held-out KL and top-1 agreement of the trained drafter and of
the same drafter at its random initialisation."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn.functional as F

from . import contract
from .frames import Frame, resize_bilinear


class DistillError(ValueError):
    """A target or data set the distiller cannot use."""


class OnnxTarget:
    """A contract target directory run through ONNX Runtime the way ``wasd`` runs it
    (docs/MODEL_CONTRACT.md): prompt, image preprocessing, prefill and greedy decoding."""

    def __init__(self, target_dir: Path, world_bias: bool | None = None):
        from tokenizers import Tokenizer

        self.dir = Path(target_dir)
        try:
            self.m = m = json.loads((self.dir / "manifest.json").read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DistillError(f"{self.dir}: cannot read manifest.json ({e})") from e
        if m.get("kind") != "target":
            raise DistillError(f"{self.dir}: manifest kind is {m.get('kind')!r}, expected 'target'")
        files, dec, self.prompt = m["files"], m["decoder"], m["prompt"]
        if not dec.get("hidden_states"):
            raise DistillError(f"{self.dir}: the decoder has no hidden_states output, which an EAGLE drafter reads")
        if self.prompt.get("layout", ["bos", "image", "text"]) != ["bos", "image", "text"]:
            raise DistillError(f"{self.dir}: prompt layout {self.prompt.get('layout')} (only bos, image, text)")
        act = m["action"]
        self.horizon = int(act.get("tokens_per_action") or act["dims"])
        self.name, self.hidden = m["name"], int(m["hidden_size"])
        self.layers, self.kv_heads, self.head_dim = dec["num_layers"], dec["num_kv_heads"], dec["head_dim"]
        self.heads, self.vocab, self.max_positions = dec["num_attention_heads"], dec["vocab_size"], dec["max_positions"]
        self.proprio_dim = int(m["proprio"]["dim"]) if "proprio" in m else 0
        has_wab = "world_bias" in files
        if world_bias and not has_wab:
            raise DistillError(f"{self.dir}: --world-bias, but the target has no world_bias graph")
        self.world_bias = has_wab if world_bias is None else bool(world_bias)
        self.files = files
        self.vision = contract.ort_session(self.dir / files["vision_encoder"])
        self.embed_s = contract.ort_session(self.dir / files["embed_tokens"])
        self.decoder = contract.ort_session(self.dir / files["decoder"])
        self.wab = contract.ort_session(self.dir / files["world_bias"]) if self.world_bias else None
        self.tok = Tokenizer.from_file(str(self.dir / files["tokenizer"]))

    # -------------------------------------------------------------- what the runtime feeds
    def prompt_ids(self, instruction: str) -> list[int]:
        """BOS, the templated text without special tokens, the append rule (``prompt.rs``)."""
        p = self.prompt
        text = p["template"].replace("{instruction}", instruction.lower() if p.get("lowercase") else instruction)
        bos = p["bos_token_id"]
        ids = self.tok.encode(text, add_special_tokens=False).ids
        while ids and ids[0] == bos:
            ids = ids[1:]
        ids = [bos] + ids
        a = p.get("append_token_id")
        if a is not None and ids[-1] != a:
            ids.append(a)
        return ids

    def pixel_values(self, image: np.ndarray) -> np.ndarray:
        im = self.m["image"]
        x = resize_bilinear(image, im["height"], im["width"]) * np.float32(im["rescale"])
        x = (x - np.array(im["mean"], np.float32)) / np.array(im["std"], np.float32)
        return x.transpose(2, 0, 1)[None].astype(np.float32)

    def embed(self, ids) -> np.ndarray:
        return self.embed_s.run(None, {"input_ids": np.asarray([ids], np.int64)})[0]

    def embed_table(self, chunk: int = 4096) -> np.ndarray:
        """``[vocab, hidden]``: every token's input embedding."""
        return np.concatenate([self.embed(list(range(s, min(s + chunk, self.vocab))))[0]
                               for s in range(0, self.vocab, chunk)])

    def prefill_embeds(self, frame: Frame) -> np.ndarray:
        ids = self.prompt_ids(frame.instruction)
        pv = self.pixel_values(frame.image)
        feed = {"pixel_values": pv}
        if self.proprio_dim:
            if frame.proprio is None or frame.proprio.size != self.proprio_dim:
                raise DistillError(f"{frame.source}: the target takes {self.proprio_dim} proprio values, the frame has "
                                   f"{None if frame.proprio is None else frame.proprio.size}")
            feed["proprio"] = frame.proprio.reshape(1, -1).astype(np.float32)
        feats = self.vision.run(None, feed)[0]
        if self.wab is not None:
            feats = feats + self.wab.run(None, {"pixel_values": pv})[0]
        e = self.embed(ids)
        return np.concatenate([e[:, :1], feats, e[:, 1:]], axis=1)

    def decode(self, embeds, bias, positions, past):
        feed = {"inputs_embeds": embeds, "attention_bias": np.asarray(bias, np.float32),
                "position_ids": np.asarray(positions, np.int64)[None]}
        for i in range(self.layers):
            feed[f"past_key_values.{i}.key"], feed[f"past_key_values.{i}.value"] = past[i]
        out = self.decoder.run(None, feed)
        return out[0][0], out[1][0], [(out[2 + 2 * i], out[3 + 2 * i]) for i in range(self.layers)]

    def rollout(self, frame: Frame) -> dict:
        """Prefill, then the target's greedy tokens one by one (each fed back, the last one too, so
        that the distribution after it is known). Returns the sequence's input embeddings ``x``
        ``[P+H, hidden]``, the target hidden states ``[P+H-1, hidden]`` of rows 0..P+H-2, the
        logits of rows P-1..P+H-1 and the tokens (H = tokens per action)."""
        pre = self.prefill_embeds(frame)
        n = pre.shape[1]
        z = np.zeros((1, self.kv_heads, 0, self.head_dim), np.float32)
        logits, hidden, cache = self.decode(pre, contract.causal_bias(n, 0).numpy(), range(n), [(z, z)] * self.layers)
        rows_logits, rows_hidden, xs = [logits[-1]], [hidden], [pre[0]]
        toks = [int(logits[-1].argmax())]
        pos = n
        for k in range(self.horizon):
            e = self.embed(toks[-1:])
            xs.append(e[0])
            lg, hs, cache = self.decode(e, np.zeros((1, 1, 1, pos + 1), np.float32), [pos], cache)
            pos += 1
            rows_logits.append(lg[-1])
            if k < self.horizon - 1:
                rows_hidden.append(hs)
                toks.append(int(lg[-1].argmax()))
        return {"x": np.concatenate(xs), "hidden": np.concatenate(rows_hidden), "logits": np.stack(rows_logits),
                "tokens": toks, "npre": n, "prefill_hidden": hidden}


def head_weights(target: OnnxTarget) -> tuple[np.ndarray, np.ndarray | None]:
    """The target's ``lm_head`` ``[vocab, hidden]`` and final-norm weight ``[hidden]`` (None when the
    graph does not show it as one ``Mul`` by a constant), read from the decoder graph: ``logits`` is
    ``MatMul(hidden_states, W)`` (or ``Gemm``) with ``W`` an initializer (or a ``Cast`` of one:
    ``--weights-dtype``). Only those tensors are loaded (external data included), not the whole graph."""
    import onnx
    from onnx import numpy_helper
    from onnx.external_data_helper import load_external_data_for_tensor, uses_external_data

    path = target.dir / target.files["decoder"]
    m = onnx.load(str(path), load_external_data=False)
    inits = {t.name: t for t in m.graph.initializer}
    prod = {o: n for n in m.graph.node for o in n.output}

    def array(name):
        t = inits[name]
        if uses_external_data(t):
            load_external_data_for_tensor(t, str(path.parent))
        return numpy_helper.to_array(t).astype(np.float32)

    for c in [n for n in m.graph.node if n.op_type == "Cast" and n.input[0] in inits]:
        inits[c.output[0]] = inits[c.input[0]]  # weights stored in half precision, cast in the graph
    n = prod.get("logits")
    h, v = target.hidden, target.vocab
    w = None
    if n is not None and n.op_type == "MatMul" and n.input[0] == "hidden_states" and n.input[1] in inits:
        w = array(n.input[1])
        w = w.T if w.shape == (h, v) else None
    elif n is not None and n.op_type == "Gemm" and n.input[0] == "hidden_states" and n.input[1] in inits:
        trans_b = next((a.i for a in n.attribute if a.name == "transB"), 0)
        w = array(n.input[1])
        w = w if trans_b else w.T
        if len(n.input) > 2 and n.input[2]:
            w = None  # an lm_head with a bias: not the drafter's frozen bias-free copy
    if w is None or w.shape != (v, h):
        raise DistillError(f"{path.name}: `logits` is not a MatMul of `hidden_states` by a [{h}, {v}] weight; "
                           "cannot copy the target's lm_head into the drafter")
    norm = None
    hn = prod.get("hidden_states")
    if hn is not None and hn.op_type == "Mul":
        for i in hn.input:
            if i in inits and tuple(inits[i].dims) == (h,):
                norm = array(i)
    return np.ascontiguousarray(w), norm


def drafter_dims(target: OnnxTarget, intermediate: int | None):
    from wasd_train.models import TinyDims

    return TinyDims(hidden=target.hidden, layers=1, heads=target.heads, kv_heads=target.kv_heads,
                    head_dim=target.head_dim, intermediate=intermediate or 2 * target.hidden, vocab=target.vocab,
                    max_positions=target.max_positions)


def new_drafter(d, lm_head: np.ndarray, norm: np.ndarray | None, seed: int):
    """``wasd_train.models.Drafter`` with the target's lm_head (frozen) and final norm (trained)."""
    from transformers.models.llama.modeling_llama import LlamaRMSNorm
    from wasd_train.models import Drafter

    torch.manual_seed(seed)
    nm = LlamaRMSNorm(d.hidden, eps=1e-6)
    if norm is not None:
        nm.weight.data.copy_(torch.from_numpy(norm))
    head = torch.nn.Linear(d.hidden, d.vocab, bias=False)
    head.weight.data.copy_(torch.from_numpy(lm_head))
    return Drafter(d, SimpleNamespace(model=SimpleNamespace(norm=nm), lm_head=head))


def cache_entry(r: dict, window: int | None) -> dict:
    """A rollout in the pipeline's drafter cache layout (``pipeline.drafter.target_cache``): drafter
    row j holds (embed of token j+1, target hidden j) and is scored against the target's
    distribution at row j+1 on the rows npre-2 .. t-2; ``window`` keeps the prompt's last rows."""
    n, t = r["npre"], r["npre"] + len(r["tokens"])
    s0 = 0 if window is None else max(0, n - window)
    return {"embeds": torch.from_numpy(r["x"][1 + s0:t].copy()), "hidden": torch.from_numpy(r["hidden"][s0:t - 1].copy()),
            "rows": (n - 2 - s0, t - 1 - s0), "p": F.softmax(torch.from_numpy(r["logits"]), -1)}


def evaluate(drafter, d, cache: list[dict], bs: int = 16) -> dict:
    """Held-out KL and top-1 agreement with the target on the rows that produce drafts (tokens
    2..H given the target's own earlier tokens: the chance that a one-token draft is accepted);
    the pipeline's ``heldout_kl``."""
    from wasd_train.pipeline.drafter import heldout_kl

    if not cache:
        return {"frames": 0}
    return heldout_kl(drafter, d, cache, bs)


def fit(drafter, d, cache: list[dict], steps: int, seconds: float, bs: int, lr: float, seed: int, log) -> dict:
    """The pipeline's drafter optimisation on a ready cache (``wasd_train.pipeline.drafter.fit_drafter``,
    the loop its drafter stage runs): AdamW, warm-up + cosine ``set_lr``, gradient clipping at 1,
    batches drawn with replacement."""
    from wasd_train.pipeline.drafter import fit_drafter
    from wasd_train.pipeline.training import Clock

    return fit_drafter(drafter, d, cache, Clock(seconds, steps), np.random.default_rng(seed), bs, lr, log, log_every=50)


def target_reference(target: OnnxTarget, r: dict, table: np.ndarray) -> dict:
    """What ``export_drafter`` checks the drafter on: one frame's prefill and AR tokens."""
    n = r["npre"]
    chain = table[r["tokens"][:4]]
    return {"prefill": {"prefill.inputs_embeds": torch.from_numpy(r["x"][None, :n].copy()),
                        "prefill.hidden_states": torch.from_numpy(r["prefill_hidden"][None].copy()),
                        "prefill.next_token": torch.tensor([r["tokens"][0]]),
                        "chain.inputs_embeds": torch.from_numpy(chain[None].copy())},
            "embed_table": table, "ar_tokens": r["tokens"]}


def write_config(out: Path, target: OnnxTarget, gamma: int) -> Path:
    """``OUT_DIR/exact-chain.toml``: the target with this drafter, chains of ``gamma``, exact
    verification (paths relative to the file, as ``wasd`` resolves them)."""
    rel = os.path.relpath(target.dir.resolve(), out.resolve())
    key = target.m["action"].get("default_unnorm_key")
    lines = [f"# Lossless speculative decoding for {target.name}: the distilled drafter proposes chains of",
             f"# {gamma} tokens, exact verification (actions identical to the target's AR decoding).",
             f"name = {json.dumps(target.name + ' exact chain' + str(gamma))}", "[target]", f"dir = {json.dumps(rel)}"]
    if key:
        lines.append(f"unnorm_key = {json.dumps(key)}")
    lines += ["[world_bias]", f'kind = "{"onnx" if target.world_bias else "none"}"', "[drafter]", 'kind = "eagle"',
              'dir = "."', 'shape = "chain"', f"gamma = {gamma}", "[verifier]", 'kind = "exact"', ""]
    path = out / "exact-chain.toml"
    path.write_text("\n".join(lines))
    return path


def rollouts(target: OnnxTarget, frames: list[Frame], log, what: str) -> list[dict]:
    t0, out = time.time(), []
    for i, f in enumerate(frames):
        out.append(target.rollout(f))
        if (i + 1) % 100 == 0:
            log(f"{what}: {i + 1}/{len(frames)} frames through the target ({time.time() - t0:.0f} s)")
    log(f"{what}: {len(frames)} frames through the target in {time.time() - t0:.1f} s")
    return out


def distill(target_dir: Path, train: list[Frame], held: list[Frame], out: Path, name: str | None = None,
            steps: int = 2000, seconds: float = 3600.0, batch: int = 32, lr: float = 2e-3, window: int | None = 8,
            intermediate: int | None = None, gamma: int = 3, seed: int = 0, world_bias: bool | None = None,
            log=None, data_desc: dict | None = None) -> dict:
    """Distil and export; returns the report (also ``OUT_DIR/distill_report.json``) with the
    trained ``drafter`` module under ``"module"`` and its ``TinyDims`` under ``"tiny_dims"`` (not written)."""
    from wasd_train.pipeline.export import export_drafter

    log = log or (lambda s: print(s, file=sys.stderr))
    if not train:
        raise DistillError("no training frames")
    if window is not None and window < 1:
        raise DistillError("the prompt window must be at least 1 row (None: the whole prompt)")
    torch.set_num_threads(max(1, min(torch.get_num_threads(), 2)))
    t_start = time.time()
    target = OnnxTarget(target_dir, world_bias)
    lm_head, norm = head_weights(target)
    d = drafter_dims(target, intermediate)
    tr = rollouts(target, train, log, "training frames")
    hr = rollouts(target, held, log, "held-out frames") if held else []
    cache, hcache = [cache_entry(r, window) for r in tr], [cache_entry(r, window) for r in hr]
    drafter = new_drafter(d, lm_head, norm, seed)
    at_init = evaluate(drafter, d, hcache)
    log(f"held-out at initialisation: {at_init}")
    res = fit(drafter, d, cache, steps, seconds, batch, lr, seed, log)
    held_res = evaluate(drafter, d, hcache)
    log(f"held-out after {res['steps']} steps: {held_res}")
    table = target.embed_table()
    ref = target_reference(target, (hr or tr)[0], table)
    out.mkdir(parents=True, exist_ok=True)
    dname = name or f"{target.name}-drafter"
    parity = export_drafter(drafter, d, out, dname, target.name, ref, None, log, window=window)
    cfg = write_config(out, target, gamma)
    from wasd_train.onnx_contract import versions

    report = {
        "format": "wasd-distill-drafter/1", "target": target.name, "target_dir": str(target.dir), "drafter": dname,
        "method": "self-distillation: KL(p_target || q_draft) on the action rows of the target's own greedy "
                  "decoding (no labels), wasd_train.pipeline.drafter.drafter_kl",
        "data": data_desc or {}, "train_frames": len(tr), "heldout_frames": len(hr),
        "prompt_window": window, "world_bias": target.world_bias,
        "dims": {"hidden": d.hidden, "intermediate": d.intermediate, "heads": d.heads, "kv_heads": d.kv_heads,
                 "head_dim": d.head_dim, "vocab": d.vocab},
        "lm_head_from": "decoder graph (logits MatMul)", "final_norm_from": "decoder graph" if norm is not None else "ones",
        "lr": lr, "batch": batch, "seed": seed, "training": res,
        "heldout": {"trained": held_res, "initialisation": at_init},
        "target_token_agreement_across_frames": _constant_share(tr),
        "parity": parity, "config": cfg.name, "seconds": round(time.time() - t_start, 1), "versions": versions(),
    }
    (out / "distill_report.json").write_text(json.dumps(report, indent=2) + "\n")
    return {**report, "module": drafter, "tiny_dims": d}


def _constant_share(rs: list[dict]) -> float:
    """How often the target's token at a position equals that position's most common token over
    the training frames (1.0: the target ignores its inputs; a drafter then has nothing to learn
    beyond a constant)."""
    if not rs:
        return 0.0
    toks = np.array([r["tokens"] for r in rs])
    same = [np.max(np.unique(toks[:, j], return_counts=True)[1]) for j in range(toks.shape[1])]
    return float(np.sum(same) / toks.size)
