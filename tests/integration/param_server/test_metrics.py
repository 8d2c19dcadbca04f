"""The run's metrics on a real node's Prometheus endpoint, over the minutes between
evaluations: Ray's exporter drops a gauge series that is not recorded again within about
30 s (measured), so the test error is recorded again with every push."""

import os
import re
import time
import urllib.request

import pytest
import ray

from tests.ray_helpers import attached_cluster


@pytest.fixture(scope="module")
def cluster():
    with attached_cluster(num_cpus=1) as c:
        yield c


@ray.remote(num_cpus=0)
class Recorder:
    """The parameter server's RunMetrics, driven as the server drives it."""

    def __init__(self):
        from aec_dist.param_server.metrics import RunMetrics

        self.metrics = RunMetrics("metrics-test")

    def evaluation(self):
        self.metrics.on_test({j: {"mean": m, "ci_lo": m - 0.1, "ci_hi": m + 0.2, "within_1": 0.9}
                              for j, m in (("pan", 0.7), ("tilt", 0.8), ("vergence", 0.3))})

    def push(self):
        from aec_dist.interfaces import PushRecord

        self.metrics.on_push(PushRecord(step=5, values={}, worker=0, reason="applied", staleness=1, version=5,
                                        summary={"losses/ae_parvo": 0.01, "errors/train_pan": 1.0},
                                        rates={"episodes_per_s": 8.0, "updates_per_s": 8.0}, workers=2, bound=12))


def scrape() -> str:
    node = next(n for n in ray.nodes() if n["Alive"])
    token = open(os.path.expanduser("~/.ray/auth_token")).read().strip()
    request = urllib.request.Request(f"http://{node['NodeManagerAddress']}:{node['MetricsExportPort']}/metrics",
                                     headers={"Authorization": f"Bearer {token}"})
    return urllib.request.urlopen(request, timeout=10).read().decode()


@pytest.mark.slow  # 40 s of waiting on the exporter's clock, not the run's: no budget makes it shorter
def test_the_test_error_stays_on_the_endpoint_between_evaluations(cluster):
    recorder = Recorder.remote()
    ray.get([recorder.evaluation.remote(), recorder.push.remote()])
    start = time.time()
    seen_at, spread_seen_at = [], []
    while time.time() - start < 40:  # longer than the exporter keeps a series not recorded again (~30 s)
        ray.get(recorder.push.remote())  # training goes on; no evaluation
        text = scrape()
        if 'ray_aec_test_error_1{' in text and 'joint="vergence"' in text:
            seen_at.append(time.time() - start)
        # its 90 % interval and fraction within 1 beside it
        if re.search(r'ray_aec_test_error_interval_1\{[^}]*bound="hi"', text) and "ray_aec_test_within_one_1{" in text:
            spread_seen_at.append(time.time() - start)
        time.sleep(5)
    assert seen_at and max(seen_at) > 35, seen_at  # still there ~35-40 s after the evaluation
    assert spread_seen_at and max(spread_seen_at) > 35, spread_seen_at
