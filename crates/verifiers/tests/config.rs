//! Every verifier config is plain data: it deserializes from TOML, missing fields take the
//! spec's defaults, and it round-trips.

use wasd_verifiers::{
    Aggregator, HeiSdConfig, HybridConfig, KervConfig, KfAlignment, KfCadence, RetrievalConfig,
    ThresholdPolicy,
};

#[test]
fn an_empty_table_gives_the_defaults() {
    assert_eq!(
        toml::from_str::<KervConfig>("").unwrap(),
        KervConfig::default()
    );
    assert_eq!(
        toml::from_str::<HeiSdConfig>("").unwrap(),
        HeiSdConfig::default()
    );
    assert_eq!(
        toml::from_str::<RetrievalConfig>("").unwrap(),
        RetrievalConfig::default()
    );
    assert_eq!(
        toml::from_str::<HybridConfig>("").unwrap(),
        HybridConfig::default()
    );
}

#[test]
fn toml_sets_every_mode() {
    let k: KervConfig = toml::from_str(
        r#"
        history_window = 5
        alignment = "released_code"
        [kalman]
        q = 0.5
        [cadence]
        kind = "periodic"
        period = 4
        [threshold]
        kind = "schedule"
        r_start = 14.0
        r_min = 5.0
        "#,
    )
    .unwrap();
    assert_eq!(k.history_window, 5);
    assert_eq!(k.alignment, KfAlignment::ReleasedCode);
    assert_eq!((k.kalman.q, k.kalman.r), (0.5, 1e-3));
    assert_eq!(k.cadence, KfCadence::Periodic { period: 4 });
    let ThresholdPolicy::Schedule(s) = k.threshold else {
        panic!("schedule")
    };
    assert_eq!((s.r_start, s.r_min, s.horizon), (14.0, 5.0, 220.0));

    let h: HeiSdConfig = toml::from_str(
        r#"
        per_token = 10.0
        aggregator = "l2"
        [skip]
        enabled = false
        "#,
    )
    .unwrap();
    assert_eq!((h.per_token, h.per_group), (10.0, 30.0));
    assert_eq!(h.aggregator, Aggregator::L2);
    assert!(!h.skip.enabled);

    for cfg in [KervConfig::default(), KervConfig::released_code()] {
        let text = toml::to_string(&cfg).unwrap();
        assert_eq!(toml::from_str::<KervConfig>(&text).unwrap(), cfg);
    }
    let text = toml::to_string(&HeiSdConfig::default()).unwrap();
    assert_eq!(
        toml::from_str::<HeiSdConfig>(&text).unwrap(),
        HeiSdConfig::default()
    );
}
