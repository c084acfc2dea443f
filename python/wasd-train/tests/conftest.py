import pytest

def pytest_configure(config):
    config.addinivalue_line("markers", "slow: rebuilds the fixtures from the seed (~1 min)")


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory):
    """The whole pipeline once at tiny dims (pipeline_helpers.tiny_pipeline), shared by the test files."""
    pytest.importorskip("torch")
    pytest.importorskip("h5py")
    from pipeline_helpers import tiny_pipeline
    return tiny_pipeline(tmp_path_factory.mktemp("pipeline"))
