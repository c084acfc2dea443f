"""Net2WiderNet widening (``wasd_train.warm_start.widen_weights``): a wide model started from a
narrow one computes the narrow one's logits until the noise breaks the copies apart."""
from __future__ import annotations

from dataclasses import replace

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from wasd_train.models import TinyDims, TinyVLA, prefill_and_greedy  # noqa: E402
from wasd_train.warm_start import WarmStartError, widen_factor, widen_weights  # noqa: E402

NARROW = TinyDims(hidden=32, layers=2, heads=4, kv_heads=2, head_dim=8, intermediate=64, image=32, patch=8,
                  vision_width=16, wab_width=16)


def wide_dims(f: int, **kw) -> TinyDims:
    return replace(NARROW, hidden=f * 32, heads=f * 4, kv_heads=f * 2, intermediate=f * 64, **kw)


def prefill(model: TinyVLA, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    pv = torch.randn(1, 3, model.d.image, model.d.image, generator=g)
    ids = torch.randint(0, model.d.vocab, (1, 9), generator=g)
    with torch.no_grad():
        o, toks, _ = prefill_and_greedy(model, model.prefill_embeds(pv, ids, use_wab=False), 7)
    return o[0][0], o[1][0], toks


def trained_like(d: TinyDims, seed: int) -> TinyVLA:
    """A model whose weights are all far from their initial values (norm weights included), so
    that a widening which mishandled any of them would show in the logits."""
    torch.manual_seed(seed)
    m = TinyVLA(d)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return m


@pytest.mark.parametrize("f,merge", [(2, 1), (3, 1), (2, 2)])
def test_widening_keeps_the_logits_and_the_hidden_states_tiled(f, merge):
    narrow = trained_like(replace(NARROW, token_merge=merge), 0)
    torch.manual_seed(1)
    wide = TinyVLA(replace(wide_dims(f), token_merge=merge))
    before = prefill(wide)[0]
    n = widen_weights(wide, narrow)
    assert n == sum(1 for k, _ in wide.named_parameters() if not k.startswith("wab."))
    lo_n, hid_n, toks_n = prefill(narrow)
    lo_w, hid_w, toks_w = prefill(wide)
    assert float((lo_w - lo_n).abs().max()) < 1e-4 * max(1.0, float(lo_n.abs().max()))
    assert toks_w == toks_n
    assert torch.allclose(hid_w, hid_n.repeat(1, f), atol=1e-5)  # the residual stream, f copies
    assert float((before - lo_n).abs().max()) > 1e-2  # the wide model's own init computed something else


def test_widening_noise_breaks_the_copies_and_stays_close():
    narrow = trained_like(NARROW, 0)
    wide = TinyVLA(wide_dims(2))
    widen_weights(wide, narrow, noise=0.01, seed=3)
    q = dict(wide.named_parameters())["lm.model.layers.0.self_attn.q_proj.weight"]
    a = q.shape[0] // 2
    assert not torch.equal(q[:a], q[a:])
    lo_n, _, _ = prefill(narrow)
    lo_w, _, _ = prefill(wide)
    err = float((lo_w - lo_n).abs().max())
    assert 0 < err < 0.2 * float(lo_n.abs().max())
    again = TinyVLA(wide_dims(2))
    widen_weights(again, narrow, noise=0.01, seed=3)  # seeded: the same weights
    assert all(torch.equal(p, dict(again.named_parameters())[k]) for k, p in wide.named_parameters()
               if not k.startswith("wab."))


@pytest.mark.parametrize("wide,match", [
    (replace(NARROW, hidden=48, heads=6, kv_heads=3, intermediate=96), "integer multiple"),
    (replace(NARROW, hidden=32), "integer multiple"),
    (replace(NARROW, hidden=64, heads=8, kv_heads=4, head_dim=8, intermediate=64), "intermediate: 64 x 2 != 64"),
    (replace(wide_dims(2), layers=3), "layers: this run 3 vs export 2"),
    (replace(wide_dims(2), heads=4, head_dim=16), "heads: 4 x 2 != 4"),
    (replace(wide_dims(2), vision_width=32), "vision_width"),
])
def test_widen_factor_refuses_what_is_not_one_integer_widening(wide, match):
    with pytest.raises(WarmStartError, match=match):
        widen_factor(NARROW, wide)


def test_widen_factor_accepts_a_uniform_integer_factor():
    assert widen_factor(NARROW, wide_dims(2)) == 2
    assert widen_factor(NARROW, wide_dims(4)) == 4
