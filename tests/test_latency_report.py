"""The latency report over eval.py sim.json files (no simulator: synthetic results with the seam metrics)."""

import json

import pytest

from pointvla_jax.eval import compare, latency

SEEDS = (900_000, 900_001, 900_002)


def delay_result(method: str, delay: int, successes: list[bool], jump: float, seeds=SEEDS) -> dict:
    episodes = [{"seed": seed, "success": success, "max_seam_jump": jump, "mean_seam_jump": jump / 2,
                 "median_chunk_step": 0.01, "waiting_steps": delay if method == "sync" else 0}
                for seed, success in zip(seeds, successes)]
    return {"mode": "sim", "complete": True, "seeds": list(seeds), "execution": method, "inference_delay": delay,
            "scenes": {"transfer_cube/standard": {"episodes": episodes}}}


def write(directory, result):
    directory.mkdir(parents=True)
    (directory / "sim.json").write_text(json.dumps(result))


def test_cells_pair_methods_by_seed_and_the_report_has_json_table_and_plot(tmp_path):
    write(tmp_path / "rtc" / "delay_0", delay_result("rtc", 0, [True, True, False], 0.02))
    write(tmp_path / "rtc" / "delay_10", delay_result("rtc", 10, [True, False, False], 0.03))
    write(tmp_path / "sync", delay_result("sync", 10, [True, True, True], 0.05))

    latency.main([str(tmp_path / "rtc"), str(tmp_path / "sync" / "sim.json"), "--output_dir", str(tmp_path / "out")])
    report = json.loads((tmp_path / "out" / "latency.json").read_text())
    cells = report["cells"]["transfer_cube/standard"]
    assert report["seeds"] == list(SEEDS) and set(cells) == {"rtc", "sync"} and set(cells["rtc"]) == {"0", "10"}
    rtc = cells["rtc"]["10"]
    assert rtc["successes"] == 1 and rtc["episodes"] == 3
    assert rtc["success_interval"] == pytest.approx(list(compare.wilson_interval(1, 3)))
    assert rtc["seam_to_step"] == pytest.approx(3.0) and rtc["mean_seam_jump"] == pytest.approx(0.015)
    assert rtc["success_by_seed"] == {"900000": True, "900001": False, "900002": False}
    assert cells["sync"]["10"]["waiting_steps"] == 10 and cells["rtc"]["10"]["waiting_steps"] == 0
    table = (tmp_path / "out" / "latency.md").read_text()
    assert "| sync | 10 | 3/3 (100%) |" in table and "| rtc | 0 | 2/3 (67%) |" in table
    assert (tmp_path / "out" / "latency.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unpaired_or_repeated_cells_are_refused(tmp_path):
    write(tmp_path / "a", delay_result("rtc", 10, [True] * 3, 0.02))
    write(tmp_path / "b", delay_result("async", 10, [True] * 3, 0.02, seeds=(1, 2, 3)))
    with pytest.raises(ValueError, match="seeds differ"):
        latency.collect([str(tmp_path / "a"), str(tmp_path / "b")])
    with pytest.raises(ValueError, match="rtc at delay 10 given twice"):
        latency.collect([str(tmp_path / "a"), str(tmp_path / "a" / "sim.json")])
    with pytest.raises(FileNotFoundError, match="no sim.json"):
        latency.run_files(str(tmp_path))
