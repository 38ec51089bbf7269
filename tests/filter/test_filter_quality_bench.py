"""The filter-quality benchmark runs and the default filter meets the issue's quality targets."""

from __future__ import annotations

from benchmarks.filter_quality import run


def test_benchmark_reports_all_keys_and_default_filter_meets_targets() -> None:
    """Seeded simulation: jitter >= 3x lower than raw, lag <= one 30 Hz frame, at 0.3 and 1 mm."""
    r = run(quick=True)
    for key in (
        "jitter_raw_mm",
        "jitter_filtered_mm",
        "jitter_reduction",
        "lag_ms_100mm_s",
        "rms_reach_mm",
        "filter_updates_per_s",
    ):
        assert isinstance(r[key], float), key
    assert r["filter_updates_per_s"] > 0
    for name, q in r["per_sigma"].items():
        assert q["jitter_reduction"] >= 3.0, name
        assert abs(q["lag_ms_100mm_s"]) <= 1000.0 / 30.0, name
        assert q["rms_reach_mm"] < q["rms_reach_raw_mm"], name
    assert "plain_cv_kf" not in r
