"""The fit's path (compiled kernels or the numpy path while they compile) is a Prometheus gauge."""

from prometheus_client import generate_latest

from mocapd.daemon.metrics import PipelineMetrics


def scrape_text(stats):
    return generate_latest(PipelineMetrics(lambda: stats).registry).decode()


def test_fit_path_gauge_follows_the_fitter():
    assert "mocapd_fit_compiled 0.0" in scrape_text({"fit_path": "numpy"})
    assert "mocapd_fit_compiled 1.0" in scrape_text({"fit_path": "compiled"})
    assert "mocapd_fit_compiled" not in scrape_text({"fit_path": None})  # a fitter without paths
