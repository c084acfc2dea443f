"""What the training stages share: the budget split and each stage's clock, the learning-rate
schedule, the teacher-forced batches of a target (``seq_batch``), the action loss and metrics, the
held-out evaluation of a target (``eval_target``: teacher-forced and free-running), the input-token
noise, the weight moving average and the autocast switch."""

from __future__ import annotations

import math
import time

import numpy as np
import torch
import torch.nn.functional as F

from .. import codec
from ..models import DecoderWrapper, TinyVLA, causal_bias
from ..tiny_tokenizer import EOS, VOCAB_BASE
from . import common
from .common import ABLATION_PAIR, ACTION_DIMS, AUTOCAST_CHOICES, SHARES, STAGES, TRAIN_FRACTION
from .data import Frames, libero_gripper, pixel_values


class Clock:
    """A stage's stopping rule and schedule position: it ends at ``seconds`` of wall clock or at
    ``max_steps`` steps, whichever comes first, and ``frac`` (the LR schedule's position) follows
    the same limit, so a run capped by steps still decays its learning rate to the end."""

    def __init__(self, seconds: float, max_steps: int | None):
        self.t0 = time.time()
        self.seconds = seconds
        self.max_steps = max_steps
        self.step = 0

    def frac(self) -> float:
        f = (time.time() - self.t0) / max(self.seconds, 1e-6)
        if self.max_steps:
            f = max(f, self.step / self.max_steps)
        return min(1.0, f)

    def done(self, step: int) -> bool:
        self.step = step
        if self.max_steps is not None and step >= self.max_steps:
            return True
        return step > 0 and time.time() - self.t0 >= self.seconds


def stage_shares(frozen_ar: bool = False, drafters_only: bool = False) -> dict:
    """The budget share of each stage: ``SHARES``, or, when the AR target is taken as is
    (``--ar-target-from``: no AR training), the AR share handed to the other stages in proportion
    to theirs; with every target taken as is (``--targets-from``: ``drafters_only``) the drafters
    share the whole budget. The loading reserve stays as it is."""
    if not (frozen_ar or drafters_only):
        return dict(SHARES)
    frozen = {"ar_target"} if not drafters_only else {k for k in SHARES if not k.startswith("drafter_")}
    total, rest = sum(SHARES.values()), sum(v for k, v in SHARES.items() if k not in frozen)
    return {k: 0.0 if k in frozen else v * total / rest for k, v in SHARES.items()}


def stage_seconds(stage: str, budget_s: float, elapsed_s: float, paired_s: float | None = None,
                  shares: dict | None = None) -> float:
    """Training seconds for ``stage``: up to the end of its slot in the budget (the stages run in
    ``STAGES`` order after the loading reserve), less its evaluation/export slack. A stage that
    starts early (the ones before it finished sooner) gets the time they left; one that starts
    late still gets half of its own share. The two arms of ``ABLATION_PAIR`` split their joint
    slot evenly: the first gets half of what is left of it, the second (``paired_s`` = the first
    arm's seconds) exactly as much, so the ablation stays compute-matched. ``shares``: the split in
    use (``stage_shares``; default ``SHARES``)."""
    if stage == ABLATION_PAIR[1] and paired_s is not None:
        return paired_s
    shares = SHARES if shares is None else shares
    reserve = 1.0 - sum(shares.values())
    slot = list(ABLATION_PAIR) if stage == ABLATION_PAIR[0] else [stage]
    end = budget_s * (reserve + sum(shares[k] for k in STAGES[: STAGES.index(slot[-1]) + 1]))
    own = TRAIN_FRACTION * shares[stage] * budget_s
    slack = (1.0 - TRAIN_FRACTION) * sum(shares[k] for k in slot) * budget_s
    return max(0.5 * own, (end - elapsed_s - slack) / len(slot))



def set_lr(opt, base: float, step: int, frac: float, warmup: int | None = None):
    warmup = common.WARMUP_STEPS if warmup is None else warmup
    lr = base * min(1.0, (step + 1) / warmup) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))
    for g in opt.param_groups:
        g["lr"] = lr
    return lr


def proprio_rows(model: TinyVLA, data: Frames, idx: np.ndarray) -> torch.Tensor | None:
    """The robot state of ``data``'s frames ``idx`` for a proprio model (None for an image-only one)."""
    if not model.d.proprio_dim:
        return None
    if data.proprio.shape[1] != model.d.proprio_dim:
        raise ValueError(f"the model takes proprio [{model.d.proprio_dim}], the data hold {data.proprio.shape[1]} values per frame")
    return torch.from_numpy(data.proprio[idx])


def image_rows(model: TinyVLA, pv: torch.Tensor, use_wab: bool, world_bias=None, proprio=None) -> torch.Tensor:
    """The image rows of the prefill: patch embeddings (with the proprio embedding of a proprio
    model), plus the world bias for WA targets."""
    img = model.vision(pv, proprio)
    return img + (model.wab(pv) if world_bias is None else world_bias) if use_wab else img


def seq_batch(model: TinyVLA, data: Frames, idx: np.ndarray, use_wab: bool, world_bias=None, pv=None, inputs=None,
              image_features=None):
    """Teacher-forced batch: [emb(BOS); image(+bias); emb(prompt[1:]); emb(actions)], right-padded;
    labels = -100 outside the 7 action tokens + EOS; also the prefill length per row.
    ``pv`` overrides the pixel values of ``data.images[idx]`` (augmented training images);
    ``inputs`` ([B, 7] token ids) overrides the action tokens fed as inputs (labels stay the data's);
    ``image_features`` (the image rows, world bias included) skips the vision pass."""
    d = model.d
    pv = pixel_values(data.images[idx]) if pv is None else pv
    img = (image_rows(model, pv, use_wab, world_bias, proprio_rows(model, data, idx)) if image_features is None
           else image_features)
    emb = model.lm.model.embed_tokens
    rows, labels, n_pre = [], [], []
    for b, i in enumerate(idx):
        prompt = data.prompts[data.prompt_idx[i]]
        act = [int(t) for t in data.tokens[i]]
        fed = act if inputs is None else [int(t) for t in inputs[b]]
        e = emb(torch.tensor([prompt + fed]))[0]
        rows.append(torch.cat([e[:1], img[b], e[1:]], 0))
        npre = len(prompt) + d.num_patches
        labels.append([-100] * (npre - 1) + act + ([EOS] if common.EOS_LOSS else [-100]))
        n_pre.append(npre)
    t = max(r.shape[0] for r in rows)
    x = torch.stack([F.pad(r, (0, 0, 0, t - r.shape[0])) for r in rows])
    lab = torch.full((len(idx), t), -100, dtype=torch.long)
    for b, l in enumerate(labels):
        lab[b, : len(l)] = torch.tensor(l)
    return x, lab, n_pre, pv


def decoder_forward(lm, x):
    b, t = x.shape[:2]
    d_layers = lm.config.num_hidden_layers
    kvh = lm.config.num_key_value_heads
    hd = lm.config.head_dim
    past = [torch.zeros(b, kvh, 0, hd)] * (2 * d_layers)
    out = DecoderWrapper(lm)(x, causal_bias(t, 0, b), torch.arange(t)[None].expand(b, t), *past)
    return out[0], out[1]


def action_loss(logits: torch.Tensor, labels: torch.Tensor, sigma_bins: float | None = None) -> torch.Tensor:
    """Training loss on the labelled rows (labels != -100). ``sigma_bins`` > 0: cross-entropy
    against a Gaussian over the action-token ids around each action label (restricted to the 256
    action tokens and normalized); other labels (EOS) stay one-hot. 0: plain token CE."""
    sigma = common.LABEL_SIGMA_BINS if sigma_bins is None else sigma_bins
    flat, lab = logits.reshape(-1, logits.shape[-1]), labels.reshape(-1)
    if sigma <= 0:
        return F.cross_entropy(flat, lab, ignore_index=-100)
    keep = lab != -100
    lg, y = flat[keep], lab[keep]
    ids = torch.arange(lg.shape[-1])
    lo = VOCAB_BASE - codec.N_BINS
    in_range = ((ids >= lo) & (ids < VOCAB_BASE)).float()
    soft = torch.exp(-0.5 * ((ids[None] - y[:, None]).float() / sigma) ** 2) * in_range[None]
    is_action = (y >= lo) & (y < VOCAB_BASE)
    target = torch.where(is_action[:, None], soft, F.one_hot(y, lg.shape[-1]).float())
    target = target / target.sum(-1, keepdim=True)
    return -(target * F.log_softmax(lg, -1)).sum(-1).mean()


def action_metrics(logits, labels):
    m = labels != -100
    pred = logits.argmax(-1)
    act = m & (labels != EOS)
    acc = (pred[act] == labels[act]).float().mean().item() if act.any() else float("nan")
    bins = (pred[act] - labels[act]).abs().float().mean().item() if act.any() else float("nan")
    return acc, bins


def per_dim_metrics(pred: np.ndarray, want: np.ndarray) -> dict:
    """|bin error| of each of the 7 tokens, their xyz mean and the gripper's open/close agreement
    after LIBERO's binarization, from [N, 7] predicted and wanted token ids."""
    err = np.abs(pred - want).astype(np.float64).mean(0)
    grip = [libero_gripper(codec.decode(np.clip(t[:, 6], VOCAB_BASE - codec.N_BINS, VOCAB_BASE - 1), VOCAB_BASE))
            for t in (pred, want)]
    return {"mean_abs_bin_err": [round(float(v), 2) for v in err], "xyz_mean_abs_bin_err": float(err[:3].mean()),
            "gripper_agreement": float(np.mean(grip[0] == grip[1]))}


def action_rows(n_pre) -> torch.Tensor:
    """[B, 7] sequence positions whose logits predict the 7 action tokens."""
    return torch.tensor(n_pre)[:, None] - 1 + torch.arange(ACTION_DIMS)[None]


@torch.no_grad()
def greedy_action_tokens(model: TinyVLA, data: Frames, idx: np.ndarray, use_wab: bool, pv=None, first_logits=None) -> np.ndarray:
    """[B, 7] action tokens decoded greedily, each after the model's own earlier tokens (unrestricted
    argmax, as the Rust policy decodes). One vision pass, seven decoder passes; ``first_logits`` (a
    teacher-forced pass over the same rows) saves the first. The result is a fixed point: fed back as inputs,
    every position's argmax is the token itself."""
    free = data.tokens[idx].copy()  # position k's logits only see inputs before k: the tail is never read
    pv = pixel_values(data.images[idx]) if pv is None else pv
    img = image_rows(model, pv, use_wab, proprio=proprio_rows(model, data, idx))  # once: only the fed-back tokens change
    x, _, n_pre, _ = seq_batch(model, data, idx, use_wab, pv=pv, image_features=img)
    rows = action_rows(n_pre)
    logits = first_logits if first_logits is not None else decoder_forward(model.lm, x)[0]
    for k in range(1, ACTION_DIMS + 1):
        free[:, k - 1] = logits.argmax(-1).gather(1, rows[:, k - 1: k]).numpy()[:, 0]
        if k < ACTION_DIMS:
            x, _, _, _ = seq_batch(model, data, idx, use_wab, pv=pv, inputs=free, image_features=img)
            logits, _ = decoder_forward(model.lm, x)
    return free


@torch.no_grad()
def eval_target(model: TinyVLA, data: Frames, use_wab: bool, bs: int = 32, max_n: int = 192) -> dict:
    """Held-out metrics on ``max_n`` evenly spaced rows.

    Teacher-forced (each action token sees the true tokens before it): one-hot CE, greedy token
    accuracy and mean |bin error|, and ``per_dim`` (``per_dim_metrics``: the numbers that decide a
    grasp, which the all-token mean hides). ``free_running``: the same metrics when each token is
    decoded greedily after the model's *own* earlier tokens (unrestricted argmax, as the Rust
    policy decodes): what the policy does at run time. The gap between the two is the in-step
    exposure bias (a gripper token that copies the z token's phase looks perfect teacher-forced)."""
    if len(data) == 0:
        return {}
    model.eval()
    n = min(len(data), max_n)
    idx_all = np.linspace(0, len(data) - 1, n).astype(np.int64)
    ce, acc, dist, cnt = 0.0, 0.0, 0.0, 0
    pred_rows, want_rows, free_rows = [], [], []
    for s in range(0, n, bs):
        idx = idx_all[s: s + bs]
        x, lab, n_pre, pv = seq_batch(model, data, idx, use_wab)
        logits, _ = decoder_forward(model.lm, x)
        ce += F.cross_entropy(logits.reshape(-1, logits.shape[-1]), lab.reshape(-1), ignore_index=-100).item() * len(idx)
        a, b = action_metrics(logits, lab)
        acc += a * len(idx)
        dist += b * len(idx)
        cnt += len(idx)
        rows = action_rows(n_pre)
        pred_rows.append(logits.argmax(-1).gather(1, rows).numpy())
        want_rows.append(lab.gather(1, rows).numpy())
        free_rows.append(greedy_action_tokens(model, data, idx, use_wab, pv=pv, first_logits=logits))
    pred, want, free = np.concatenate(pred_rows), np.concatenate(want_rows), np.concatenate(free_rows)
    return {"action_ce": ce / cnt, "token_acc": acc / cnt, "mean_abs_bin_err": dist / cnt, "frames": cnt,
            "per_dim": per_dim_metrics(pred, want),
            "free_running": {"token_acc": float(np.mean(free == want)),
                             "mean_abs_bin_err": float(np.abs(free - want).mean()),
                             "per_dim": per_dim_metrics(free, want)}}


def corrupt_action_inputs(rng: np.random.Generator, tokens: np.ndarray, p: float) -> np.ndarray | None:
    """The action tokens fed as decoder *inputs* (labels stay the data's), each replaced with
    probability ``p`` by a uniformly random action token. Greedy decoding feeds the model its own
    earlier tokens, errors included; trained only on the true ones, a late token (the gripper)
    learns to copy the earlier tokens' phase and flips when one of them is wrong (teacher-forced
    vs free-running gripper agreement 0.99 vs 0.84-0.88 on training frames in the
    single-task fitting runs, docs/RESULTS.md). ``p`` = 0: None (the data's tokens)."""
    if p <= 0:
        return None
    lo = VOCAB_BASE - codec.N_BINS
    noise = rng.integers(lo, VOCAB_BASE, size=tokens.shape)
    return np.where(rng.random(tokens.shape) < p, noise, tokens)


class WeightEma:
    """An exponential moving average (Polyak average) of ``params``, updated after each optimizer
    step: ``shadow = r * shadow + (1 - r) * param`` with ``r = min(decay, (1 + n) / (10 + n))`` after
    ``n`` updates (the usual warm-up, so the first steps' random weights fade out fast). ``swap``
    exchanges the live weights and the average in place (twice = no-op), so one module evaluates and
    exports either. Behaviour-cloning policies are usually deployed from such an average: a single
    late checkpoint carries the last mini-batches' noise into every closed-loop step."""

    @staticmethod
    def check_decay(decay: float) -> float:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"--ema must be a decay in (0, 1) (0 turns it off), got {decay}")
        return float(decay)

    def __init__(self, params, decay: float):
        self.decay = self.check_decay(decay)
        self.params = list(params)
        self.shadow = [p.detach().clone() for p in self.params]
        self.updates = 0

    def rate(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self):
        r = self.rate()
        for s, p in zip(self.shadow, self.params):
            s.mul_(r).add_(p.detach(), alpha=1.0 - r)
        self.updates += 1

    @torch.no_grad()
    def swap(self):
        for s, p in zip(self.shadow, self.params):
            live = p.detach().clone()
            p.copy_(s)
            s.copy_(live)



def autocast(kind: str):
    """The training forward passes' precision (``--autocast``): ``"bf16"`` runs them under
    ``torch.autocast`` on the CPU with bfloat16 (matmuls and convolutions in bf16, which CPUs with
    AMX or AVX-512 BF16 run faster; the weights, their gradients, the optimizer state, the losses and
    every evaluation and export stay float32); ``"off"`` is plain float32."""
    if kind not in AUTOCAST_CHOICES:
        raise ValueError(f"--autocast must be one of {', '.join(AUTOCAST_CHOICES)}, got {kind!r}")
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=kind == "bf16")
