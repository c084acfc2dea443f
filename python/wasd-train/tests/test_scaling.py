"""The scaling study's random-weight models and its report (scripts/scaling-study.sh)."""

import json

import pytest

from wasd_train import scaling_models, scaling_report


def test_a_random_model_exports_in_the_contract_and_decodes_action_tokens(tmp_path):
    s = scaling_models.build(tmp_path / "m", hidden=64, layers=1, log=lambda *_: None)
    target = json.loads((tmp_path / "m/target/manifest.json").read_text())
    drafter = json.loads((tmp_path / "m/drafter/manifest.json").read_text())
    assert target["hidden_size"] == 64 and target["decoder"]["num_layers"] == 1
    assert target["num_image_tokens"] == scaling_models.BUNDLED.num_patches
    assert drafter["target"] == target["name"] and drafter["prompt_window"] == 8
    # only action tokens can win the argmax, so a random target still emits an action
    ref = json.loads((tmp_path / "m/target/reference.json").read_text())
    lo, hi = target["action"]["token_range"]
    assert all(lo <= t <= hi for t in ref["ar_tokens"]) and len(ref["ar_tokens"]) == 7
    assert s["target_parity"]["ar_tokens_equal"]


def test_decoder_parameters_count_the_decoder():
    d = scaling_models.dims(128, 2)
    lm = scaling_models.random_model(d, 0).lm
    assert scaling_models.decoder_parameters(d) == sum(p.numel() for p in lm.parameters())
    with pytest.raises(ValueError):
        scaling_models.dims(100, 2)


def row(name, ms, ar=False, differ=0.0, speedup=1.0):
    return {"name": name, "autoregressive": ar, "median_ms": ms, "prefill_ms": 2.0, "score_ms_per_round": 0.5,
            "stage_median_ms": [["vision", 0.5], ["draft", 0.1]], "tokens_differing_from_baseline": differ,
            "speedup_vs_baseline": speedup, "speedup_paired": speedup, "accepted_length": 2.0, "target_passes_per_action": 4.0,
            "queries": 30, "agreement_delivered": [0.8] * 6}


def write_size(tmp_path, rows):
    d = tmp_path / "h128-l2"
    d.mkdir()
    (d / "scaling_model.json").write_text(json.dumps(
        {"dims": {"hidden": 128, "layers": 2}, "decoder_parameters": 10**6}))
    (d / "bench.json").write_text(json.dumps(rows))
    return d


def test_the_report_picks_the_fastest_lossless_config_and_bounds_it(tmp_path):
    d = write_size(tmp_path, [row("s ar", 5.5, ar=True), row("s chain2", 5.0, speedup=1.1),
                              row("s auto", 4.4, speedup=1.25)])
    s = scaling_report.summarize_size(d)
    assert s["best"] == "s auto" and s["best_speedup"] == 1.25
    # 6 decode steps of 0.5 ms in a 5.5 ms action
    assert s["decode_share"] == pytest.approx(3.0 / 5.5)
    assert s["speedup_bound"] == pytest.approx(5.5 / 2.5)
    text = scaling_report.report([s], "0.8", "abc")
    assert "not reached" in text and "1.25x" in text


def test_the_report_refuses_a_lossless_row_whose_tokens_differ(tmp_path):
    d = write_size(tmp_path, [row("s ar", 5.5, ar=True), row("s chain2", 5.0, differ=0.01)])
    with pytest.raises(ValueError, match="differ"):
        scaling_report.summarize_size(d)
