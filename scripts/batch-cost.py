"""What cross-client batching can gain at most on this machine: the cost of the bundled target's
ONNX Runtime calls at batch 1 and batch B, on one thread (as `wasd serve` runs each call).

For an AR action (vision, a prefill of the prompt, six decode steps) it prints the time per request
alone and as one row of a batch of B, and their ratio: the most any batcher (ours or another) can
gain per core when B requests with prompts of one length arrive together, before any waiting,
copying or scheduling. Medians of REPEAT timed calls after a warm-up, on random inputs of the
contract's shapes (the cost does not depend on the values).

    .venv-train/bin/python scripts/batch-cost.py [models/libero_object/ar_target] [--batch 8]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


def session(path: Path) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.use_deterministic_compute = True
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def median_ms(fn, repeat: int) -> float:
    fn()
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def feeds_for(dec: ort.InferenceSession, batch: int, new: int, past: int, hidden: int, rng) -> dict:
    """Decoder inputs for `batch` rows of `new` positions after `past` cached ones."""
    feeds = {}
    for i in dec.get_inputs():
        if i.name == "inputs_embeds":
            feeds[i.name] = rng.standard_normal((batch, new, hidden)).astype(np.float32)
        elif i.name == "attention_bias":
            feeds[i.name] = np.zeros((batch, 1, new, past + new), np.float32)
        elif i.name == "position_ids":
            feeds[i.name] = np.broadcast_to(np.arange(past, past + new), (batch, new)).astype(np.int64).copy()
        elif i.name.startswith("past_key_values."):
            kv_heads, head_dim = i.shape[1], i.shape[3]
            feeds[i.name] = rng.standard_normal((batch, kv_heads, past, head_dim)).astype(np.float32)
        else:
            raise SystemExit(f"unexpected decoder input {i.name}")
    return feeds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("target", nargs="?", default="models/libero_object/ar_target", type=Path)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--decode-steps", type=int, default=6)
    a = ap.parse_args()
    manifest = json.loads((a.target / "manifest.json").read_text())
    reference = json.loads((a.target / "reference.json").read_text())
    prefill_len = int(reference["prefill_len"])
    rng = np.random.default_rng(0)
    vis = session(a.target / "vision_encoder.onnx")
    dec = session(a.target / "decoder_model_merged.onnx")
    hidden = int(manifest["hidden_size"])

    def vision_feeds(batch: int) -> dict:
        feeds = {}
        for i in vis.get_inputs():
            shape = [batch] + [d if isinstance(d, int) else 1 for d in i.shape[1:]]
            feeds[i.name] = rng.uniform(0, 1, shape).astype(np.float32)
        return feeds

    rows = {}
    for batch in (1, a.batch):
        vf = vision_feeds(batch)
        pf = feeds_for(dec, batch, prefill_len, 0, hidden, rng)
        sf = feeds_for(dec, batch, 1, prefill_len, hidden, rng)
        rows[batch] = {
            "vision": median_ms(lambda: vis.run(None, vf), a.repeat),
            "prefill": median_ms(lambda: dec.run(None, pf), a.repeat),
            "step": median_ms(lambda: dec.run(None, sf), a.repeat),
        }
    steps = a.decode_steps
    print(f"{a.target}: prompt of {prefill_len} positions, {steps} decode steps, one thread, "
          f"median of {a.repeat} calls")
    print(f"| call | batch 1 ms | batch {a.batch} ms | per row at {a.batch} ms | alone / per row |")
    print("| --- | --- | --- | --- | --- |")
    for name in ("vision", "prefill", "step"):
        one, many = rows[1][name], rows[a.batch][name]
        print(f"| {name} | {one:.3f} | {many:.3f} | {many / a.batch:.3f} | {one / (many / a.batch):.2f}x |")
    alone = rows[1]["vision"] + rows[1]["prefill"] + steps * rows[1]["step"]
    batched = (rows[a.batch]["vision"] + rows[a.batch]["prefill"] + steps * rows[a.batch]["step"]) / a.batch
    print(f"| AR action | {alone:.3f} | {batched * a.batch:.3f} | {batched:.3f} | {alone / batched:.2f}x |")
    print(f"\nat most {alone / batched:.2f}x the requests per second per core from batching {a.batch} "
          "AR requests of one prompt length (no waiting, copying or scheduling counted)")


if __name__ == "__main__":
    main()
