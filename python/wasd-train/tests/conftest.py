def pytest_configure(config):
    config.addinivalue_line("markers", "slow: rebuilds the fixtures from the seed (~1 min)")
