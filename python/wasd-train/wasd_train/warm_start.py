"""Warm start: read an exported target's weights back out of its ONNX files into a ``TinyVLA``.

The pipeline keeps no PyTorch checkpoint: what it leaves (and what ``models/`` bundles) is the
ONNX export. ``load_target_weights`` recovers the parameters from it, so that a DAgger round or a
longer run can continue from a trained target instead of starting from scratch:

1. each exported module (vision encoder, token embedding, decoder, and the world bias where the
   export has one) is exported again from the fresh model with every parameter set to distinct
   random values, by the same code and dimensions that wrote the saved file, so the two graphs
   name their initializers alike;
2. each initializer of that fresh export is matched to the one parameter whose values it holds,
   as stored or transposed (the TorchScript exporter stores ``Linear`` weights transposed for its
   ``MatMul``); an initializer that matches no parameter must be a constant the two files share;
3. the saved file's initializer of the same name is copied into that parameter;
4. the loaded model must reproduce the export's own ``reference.safetensors`` (prefill logits
   and the greedy action tokens); otherwise nothing is returned and the error says by how much.

Every step refuses rather than guesses: other dimensions, a parameter no file holds, an
initializer that maps to nothing, or a reference mismatch raise ``WarmStartError``.

``load_widened_weights`` starts a wider model from a narrower export (Net2WiderNet, Chen et al.
2016): the export is loaded into a model of its own dimensions as above, then every parameter is
tiled ``f`` times along each dimension that grew by the factor ``f`` (the decoder's hidden size,
MLP width, query and key/value heads; the head size, depth and vision encoder stay), and the
weights that read a tiled input are divided by ``f``. The wide model's residual stream is then the
narrow one's repeated ``f`` times, RMSNorm sees the same mean square, every new head copies an old
head with its own key/value group, and the logits are the narrow model's: checked against the
export's reference before a small relative noise (``noise`` times each tiled tensor's standard
deviation) breaks the copies' symmetry, without which they would train as one.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch

from .export_fixtures import export, target_exports
from torch import nn

from .models import TinyDims, TinyVLA, prefill_and_greedy

REFERENCE_TOL = 1e-4


class WarmStartError(ValueError):
    """The export cannot be loaded into this model (dimensions, files, weights or reference)."""


def saved_dims(tdir: Path) -> TinyDims:
    """The dimensions an exported target was trained with (its ``training_config.json``)."""
    cfg = Path(tdir) / "training_config.json"
    if not cfg.is_file():
        raise WarmStartError(f"{tdir}: no training_config.json (not a wasd_train.pipeline export)")
    try:
        dims = json.loads(cfg.read_text()).get("dims")
    except (OSError, ValueError, AttributeError) as e:
        raise WarmStartError(f"{cfg}: not a readable training config ({e})") from e
    if not isinstance(dims, dict):
        raise WarmStartError(f"{cfg}: no 'dims' object")
    known = {f.name for f in fields(TinyDims)}
    unknown = sorted(set(dims) - known)
    if unknown:
        raise WarmStartError(f"{cfg}: unknown dims {unknown}")
    return TinyDims(**dims)


def check_dims(want: TinyDims, tdir: Path) -> None:
    """Raise naming every dimension where ``tdir``'s export differs from ``want``. One difference is
    allowed: a model with a proprio input may start from an image-only export (``proprio_dim`` 0
    there): its proprio encoder starts as built (output layer zero), the rest is loaded."""
    have = saved_dims(tdir)
    diff = {k: (v, getattr(have, k)) for k, v in asdict(want).items() if getattr(have, k) != v
            and not (k == "proprio_dim" and getattr(have, k) == 0)}
    if diff:
        pretty = ", ".join(f"{k}: this run {a!r} vs export {b!r}" for k, (a, b) in sorted(diff.items()))
        raise WarmStartError(f"{tdir} was trained with other model dimensions ({pretty}); "
                             "pass the same model-size options as its training_config.json")


def manifest_norm_stats(tdir: Path, key: str | None = None) -> tuple[str, dict]:
    """(key, norm_stats) from the export's manifest: the warm-started model keeps the action
    normalization it was trained with, so its action tokens keep their meaning."""
    path = Path(tdir) / "manifest.json"
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise WarmStartError(f"{path}: cannot read the export's manifest ({e})") from e
    act = m.get("action", {}) if isinstance(m, dict) else {}
    key = key or act.get("default_unnorm_key")
    st = act.get("norm_stats", {}).get(key)
    if st is None:
        raise WarmStartError(f"{tdir}/manifest.json has no norm_stats for {key!r} "
                             f"(has {sorted(act.get('norm_stats', {}))})")
    return key, st


def _initializers(path: Path) -> dict[str, np.ndarray]:
    import onnx
    from onnx import numpy_helper

    if not path.is_file():
        raise WarmStartError(f"missing {path}")
    try:
        m = onnx.load(str(path))
    except Exception as e:  # noqa: BLE001 - onnx raises several types for a bad file
        raise WarmStartError(f"{path}: not a readable ONNX file ({e})") from e
    return {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}


# world_bias.onnx holds every world-bias parameter; its three parts are not needed to load them
LOAD_FILES = ("vision_encoder.onnx", "embed_tokens.onnx", "decoder_model_merged.onnx", "world_bias.onnx")


def load_target_weights(model: TinyVLA, tdir: Path, log=print, world_bias: bool = False) -> dict:
    """Load the exported target at ``tdir`` into ``model`` (same dimensions); returns a report.

    The vision encoder, token embedding and decoder are always loaded. ``world_bias=True`` loads
    ``world_bias.onnx`` too (a WA export), into a ``model.wab`` built like the one exported (the
    pipeline's WA targets hold its trained VAE's encoder, ``pipeline.vae.VaeMean``); otherwise the
    model's world bias is left as it was (the AR target does not use it) and the reference check
    runs without it, so it needs an AR export."""
    tdir = Path(tdir)
    check_dims(model.d, tdir)
    with_wab = bool(world_bias)
    if with_wab and not (tdir / "world_bias.onnx").is_file():
        raise WarmStartError(f"missing {tdir / 'world_bias.onnx'}: not a world-aware export")
    from_proprio = saved_dims(tdir).proprio_dim > 0  # else a proprio model's encoder stays as built
    names = {id(p): n for n, p in model.named_parameters()}
    original = {n: p.detach().clone() for n, p in model.named_parameters()}
    loaded: dict[str, torch.Tensor] = {}
    gen = torch.Generator().manual_seed(12345)
    # an image-only export into a proprio model: re-export the vision encoder without its proprio
    # encoder (the saved graph's shape), which keeps the values it was built with
    detached = model.vision.proprio if (model.vision.proprio is not None and not from_proprio) else None
    try:
        if detached is not None:
            model.vision.proprio = None
        with torch.no_grad():
            for p in model.parameters():  # distinct values: every initializer names one parameter
                p.copy_(torch.randn(p.shape, generator=gen))
        with tempfile.TemporaryDirectory() as tmp:
            for f in target_exports(model, with_wab, proprio=from_proprio):
                if f.file not in LOAD_FILES:
                    continue
                fname, module = f.file, f.module
                fresh_path = Path(tmp) / fname
                export(module, f.args, fresh_path, f.inputs, f.outputs, f.dynamic_axes)
                fresh, saved = _initializers(fresh_path), _initializers(tdir / fname)
                params = [(names[id(p)], p.detach()) for p in module.parameters()]
                for iname, arr in fresh.items():
                    hit = []
                    for pname, p in params:
                        v = p.numpy()
                        if v.shape == arr.shape and np.array_equal(v, arr):
                            hit.append((pname, False))
                        elif v.ndim == 2 and v.T.shape == arr.shape and np.array_equal(v.T, arr):
                            hit.append((pname, True))
                    if iname not in saved:
                        raise WarmStartError(f"{tdir / fname}: no initializer {iname!r} (exported by other code?)")
                    if saved[iname].shape != arr.shape or saved[iname].dtype != arr.dtype:
                        raise WarmStartError(f"{tdir / fname}: initializer {iname!r} is {saved[iname].dtype}"
                                             f"{list(saved[iname].shape)}, expected {arr.dtype}{list(arr.shape)}")
                    if not hit:  # a constant of the graph: the two exports must agree on it
                        if not np.array_equal(saved[iname], arr):
                            raise WarmStartError(f"{tdir / fname}: initializer {iname!r} maps to no parameter "
                                                 "and differs from this code's export")
                        continue
                    if len(hit) > 1:
                        raise WarmStartError(f"{fname}: initializer {iname!r} matches several parameters {hit}")
                    pname, transposed = hit[0]
                    val = torch.from_numpy(saved[iname].copy())
                    loaded[pname] = val.T.contiguous() if transposed else val
        if detached is not None:
            model.vision.proprio = detached
        want = {n for n, _ in model.named_parameters() if (with_wab or not n.startswith("wab."))
                and (from_proprio or not n.startswith("vision.proprio."))}
        missing = sorted(want - set(loaded))
        if missing:
            raise WarmStartError(f"{tdir}: no initializer holds {len(missing)} parameters, e.g. {missing[:4]}")
        with torch.no_grad():
            for n, p in model.named_parameters():
                p.copy_(loaded.get(n, original[n]))
        report = check_reference(model, tdir, with_wab)
    except BaseException:  # the model is left as it was
        if detached is not None:
            model.vision.proprio = detached
        with torch.no_grad():
            for n, p in model.named_parameters():
                p.copy_(original[n])
        raise
    report.update(dir=str(tdir), parameters_loaded=len(loaded), world_bias_loaded=with_wab)
    log(f"warm start from {tdir}: {len(loaded)} parameters; reference prefill logits max abs "
        f"{report['max_abs_prefill_logits']:.2e}, greedy action tokens equal: {report['ar_tokens_equal']}")
    return report


def reference_error(model: TinyVLA, tdir: Path, with_wab: bool) -> tuple[float, list, list]:
    """(max abs prefill logits error, greedy tokens, the reference's tokens) of ``model`` on the
    export's reference inputs; nothing raised for a mismatch."""
    from safetensors.numpy import load_file

    tdir = Path(tdir)
    ref_path = tdir / "reference.safetensors"
    if not ref_path.is_file():
        raise WarmStartError(f"missing {ref_path}: the loaded weights cannot be checked")
    R = load_file(str(ref_path))
    ref_tokens = json.loads((tdir / "reference.json").read_text())["ar_tokens"]
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            pv, ids = torch.from_numpy(R["pixel_values"]), torch.from_numpy(R["input_ids"])
            pr = None
            if model.d.proprio_dim:  # an image-only export's reference: any state (the new encoder adds 0)
                pr = torch.from_numpy(R["proprio"]) if "proprio" in R else torch.zeros(1, model.d.proprio_dim)
            o, toks, _ = prefill_and_greedy(model, model.prefill_embeds(pv, ids, use_wab=with_wab, proprio=pr),
                                            len(ref_tokens))
            err = float((o[0] - torch.from_numpy(R["prefill.logits"])).abs().max())
    finally:
        model.train(was_training)
    return err, toks, ref_tokens


def check_reference(model: TinyVLA, tdir: Path, with_wab: bool) -> dict:
    """Run ``model`` on the export's reference inputs; raise unless it reproduces the reference."""
    err, toks, ref_tokens = reference_error(model, tdir, with_wab)
    ok = toks == ref_tokens
    if err > REFERENCE_TOL or not ok:
        raise WarmStartError(f"{tdir}: the loaded weights do not reproduce reference.safetensors "
                             f"(prefill logits max abs {err:.3e}, tolerance {REFERENCE_TOL}; "
                             f"greedy tokens {toks} vs {ref_tokens})")
    return {"max_abs_prefill_logits": err, "ar_tokens_equal": ok}


# the dimensions a widening multiplies by its factor; every other one must stay
WIDENED_DIMS = ("hidden", "intermediate", "heads", "kv_heads")


def widen_factor(narrow: TinyDims, wide: TinyDims) -> int:
    """The integer factor ``f >= 2`` by which ``wide`` multiplies every one of ``WIDENED_DIMS`` of
    ``narrow`` (all other dimensions equal); ``WarmStartError`` naming the dimensions otherwise."""
    f = wide.hidden // narrow.hidden if narrow.hidden > 0 else 0
    if f < 2 or wide.hidden != f * narrow.hidden:
        raise WarmStartError(f"cannot widen hidden {narrow.hidden} to {wide.hidden}: "
                             "the wide hidden size must be an integer multiple >= 2 of the export's")
    bad = [f"{k}: {getattr(narrow, k)} x {f} != {getattr(wide, k)}" for k in WIDENED_DIMS
           if getattr(wide, k) != f * getattr(narrow, k)]
    bad += [f"{k}: this run {getattr(wide, k)!r} vs export {getattr(narrow, k)!r} (must stay)"
            for k in asdict(wide) if k not in WIDENED_DIMS and getattr(wide, k) != getattr(narrow, k)]
    if bad:
        raise WarmStartError(f"cannot widen by {f}: every one of {', '.join(WIDENED_DIMS)} must grow by the "
                             f"same factor and the other dimensions stay ({'; '.join(bad)})")
    return f


def widen_weights(wide: TinyVLA, narrow: TinyVLA, noise: float = 0.0, seed: int = 0) -> int:
    """Copy ``narrow``'s parameters into ``wide`` (``widen_factor`` apart), tiled and rescaled so
    that ``wide`` computes the same logits (the module docstring); the world bias (``wab.*``) is
    left as it is. With ``noise > 0`` every tiled tensor then gets ``noise * std`` Gaussian noise
    (``add_widening_noise``, seeded by ``seed``). Returns how many parameters were copied."""
    copied, tiled = _tile_weights(wide, narrow)
    if noise > 0:
        add_widening_noise(wide, narrow, tiled, noise, seed)
    return copied


def _tile_weights(wide: TinyVLA, narrow: TinyVLA) -> tuple[int, list[str]]:
    """The noiseless copy of ``widen_weights``: (parameters copied, names of the tiled ones)."""
    f = widen_factor(narrow.d, wide.d)
    src = dict(narrow.named_parameters())
    linear = {f"{n}.weight" for n, m in wide.named_modules() if isinstance(m, nn.Linear)}
    n, tiled_names = 0, []
    with torch.no_grad():
        for name, p in wide.named_parameters():
            if name.startswith("wab."):
                continue
            v = src[name]
            if v.ndim != p.ndim:
                raise WarmStartError(f"{name}: {list(v.shape)} cannot be widened to {list(p.shape)}")
            tiled = False
            for dim, (a, b) in enumerate(zip(v.shape, p.shape)):
                if a == b:
                    continue
                if b != f * a:
                    raise WarmStartError(f"{name}: dimension {dim} is {a} in the export, {b} here (not x{f})")
                reps = [1] * v.ndim
                reps[dim] = f
                v = v.repeat(*reps)  # new index i holds old index i mod a
                if name in linear and dim == 1:  # reads f copies of each input: their sum must stay
                    v = v / f
                tiled = True
            if tiled:
                tiled_names.append(name)
            p.copy_(v)
            n += 1
    return n, tiled_names


def add_widening_noise(wide: TinyVLA, narrow: TinyVLA, names: list[str], noise: float, seed: int = 0) -> None:
    """Add ``noise * std`` Gaussian noise (the std of ``narrow``'s tensor of the same name) in place
    to each of ``wide``'s parameters ``names`` (the tiled ones, in ``named_parameters`` order),
    drawn from one generator seeded by ``seed``: it breaks the symmetry of the tiled copies."""
    src = dict(narrow.named_parameters())
    params = dict(wide.named_parameters())
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name in names:
            p = params[name]
            p.add_(noise * float(src[name].std()) * torch.randn(p.shape, generator=gen))


def load_widened_weights(model: TinyVLA, tdir: Path, log=print, noise: float = 0.001, seed: int = 0) -> dict:
    """Start ``model`` from the narrower AR export at ``tdir`` (``widen_weights``): the widened
    weights must reproduce the export's reference before the noise is added (else
    ``WarmStartError`` and the model is left as it was); returns a report with both errors."""
    tdir = Path(tdir)
    narrow_d = saved_dims(tdir)
    if narrow_d.proprio_dim or model.d.proprio_dim:
        raise WarmStartError(f"{tdir}: widening a model with a proprio input is not supported")
    f = widen_factor(narrow_d, model.d)
    if (tdir / "world_bias.onnx").exists():
        raise WarmStartError(f"{tdir}: a world-aware export; widening starts from an AR target")
    narrow = TinyVLA(narrow_d)
    load_target_weights(narrow, tdir, log=lambda *_: None)
    original = {n: p.detach().clone() for n, p in model.named_parameters()}
    try:
        n, tiled = _tile_weights(model, narrow)
        exact = check_reference(model, tdir, False)
        if noise > 0:
            add_widening_noise(model, narrow, tiled, noise, seed)
        err, toks, ref_tokens = reference_error(model, tdir, False)
    except BaseException:
        with torch.no_grad():
            for k, p in model.named_parameters():
                p.copy_(original[k])
        raise
    report = {**exact, "dir": str(tdir), "parameters_loaded": n, "widened_from": asdict(narrow_d), "factor": f,
              "noise": noise, "noise_seed": seed, "max_abs_prefill_logits_after_noise": err,
              "ar_tokens_equal_after_noise": toks == ref_tokens}
    log(f"warm start from {tdir}, widened x{f} (hidden {narrow_d.hidden} -> {model.d.hidden}): {n} parameters; "
        f"reference prefill logits max abs {exact['max_abs_prefill_logits']:.2e} before the noise, {err:.2e} after "
        f"(noise {noise} x std); greedy action tokens equal: {exact['ar_tokens_equal']} before, {toks == ref_tokens} after")
    return report
