"""benchmarks.inference: runs in its measuring thread and writes every key (never speed)."""

from __future__ import annotations

import json
import threading

import pytest

from benchmarks import inference as bench


def test_main_writes_wall_cpu_and_cold_figures(tmp_path):
    out = tmp_path / "inf.json"
    assert bench.main(["--calls", "100", "--cold-calls", "3", "--no-rt", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for key in ("torchscript_us_median", "torchscript_us_p99", "torchscript_cpu_us_median",
                "torchscript_cpu_us_p99", "torchscript_cold_us_median", "torchscript_cold_us_p99",
                "hotswap_us_median", "eager_us_median", "numpy_us_median"):
        assert data[key] > 0.0, key
    assert data["torchscript_us_median"] <= data["torchscript_us_p99"]
    assert data["realtime"] is None and data["cold_calls"] == 3
    assert len(data["load_avg_before"]) == 3 and "torchscript_us_p99" in data["fnn"]


def test_in_thread_runs_elsewhere_and_surfaces_errors():
    main_id = threading.get_ident()
    res, rt = bench.in_thread(lambda: {"tid": threading.get_ident()}, 0)
    assert res["tid"] != main_id and rt is None
    with pytest.raises(ZeroDivisionError):
        bench.in_thread(lambda: {"x": 1 / 0}, 0)


def test_bad_arguments_refused():
    with pytest.raises(SystemExit):
        bench.main(["--calls", "10"])
    with pytest.raises(SystemExit):
        bench.main(["--priority", "0"])
    with pytest.raises(SystemExit):
        bench.main(["--cold-calls", "-1"])
