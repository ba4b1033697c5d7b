"""The comparison report over eval.py sim.json files (no simulator: synthetic results)."""

import json

import pytest

from pointvla_jax.eval import compare


def sim_result(successes_per_scene: dict[str, list[bool]], uses_points: bool, seeds=(900_000, 900_001, 900_002),
               complete=True) -> dict:
    scenes = {}
    for scene, successes in successes_per_scene.items():
        episodes = [{"success": s, "stages_completed": 4 if s else 1, "length": 400} for s in successes]
        scenes[scene] = {"task": scene.split("/")[0], "variant": scene.split("/")[1], "num_episodes": len(episodes),
                         "success_rate": sum(successes) / len(successes), "average_length": 400.0,
                         "average_stages_completed": sum(e["stages_completed"] for e in episodes) / len(episodes),
                         "episodes": episodes}
        if scene.endswith("photo"):
            scenes[scene]["photo"] = {"criterion_met_rate": scenes[scene]["success_rate"], "average_reaches": 1.5,
                                      "average_grasp_attempts": 0.5}
    return {"mode": "sim", "seeds": list(seeds), "uses_point_cloud": uses_points, "complete": complete,
            "scenes": scenes}


@pytest.mark.parametrize("successes, trials, expected", [
    (0, 20, (0.0, 0.1611)), (10, 20, (0.2993, 0.7007)), (20, 20, (0.8389, 1.0)), (3, 10, (0.1078, 0.6032))])
def test_wilson_interval_matches_published_values(successes, trials, expected):
    low, high = compare.wilson_interval(successes, trials)
    assert low == pytest.approx(expected[0], abs=1e-4) and high == pytest.approx(expected[1], abs=1e-4)


def test_compare_writes_table_json_and_plot_over_shared_scenes(tmp_path):
    two_d = sim_result({"transfer_cube/standard": [True, False, False], "transfer_cube/photo": [False] * 3,
                        "insertion/standard": [False] * 3}, uses_points=False)
    point = sim_result({"transfer_cube/standard": [True, True, False], "transfer_cube/photo": [True, True, True]},
                       uses_points=True)
    for name, result in (("2d", two_d), ("pointvla", point)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "sim.json").write_text(json.dumps(result))

    compare.main([f"2D={tmp_path / '2d'}", f"PointVLA={tmp_path / 'pointvla' / 'sim.json'}",
                  "--output_dir", str(tmp_path / "out")])
    comparison = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert comparison["models"] == ["2D", "PointVLA"]
    assert list(comparison["scenes"]) == ["transfer_cube/standard", "transfer_cube/photo"]  # insertion: 2D only
    row = comparison["scenes"]["transfer_cube/standard"]["PointVLA"]
    assert row["successes"] == 2 and row["num_episodes"] == 3 and row["success_rate"] == pytest.approx(2 / 3)
    assert row["success_interval"] == pytest.approx(list(compare.wilson_interval(2, 3)))
    assert comparison["scenes"]["transfer_cube/photo"]["2D"]["average_grasp_attempts"] == 0.5
    table = (tmp_path / "out" / "compare.md").read_text()
    assert "| transfer_cube/photo | PointVLA | 3/3 (100%) |" in table
    assert table.splitlines()[2 + 4:] == [
        "", "Paired by seed against 2D:", "",
        "| scene | model | both | only 2D | only the model | neither | McNemar p |",
        "| --- | --- | --- | --- | --- | --- | --- |",
        "| transfer_cube/standard | PointVLA | 1 | 0 | 1 | 1 | 1.000 |",
        "| transfer_cube/photo | PointVLA | 0 | 0 | 3 | 0 | 0.250 |"]
    assert comparison["reference"] == "2D" and list(comparison["paired"]["transfer_cube/photo"]) == ["PointVLA"]
    assert (tmp_path / "out" / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_refuses_mismatched_seeds_incomplete_runs_and_bad_arguments(tmp_path):
    a = sim_result({"transfer_cube/standard": [True] * 3}, uses_points=False)
    b = sim_result({"transfer_cube/standard": [True] * 3}, uses_points=True, seeds=(1, 2, 3))
    with pytest.raises(ValueError, match="different seeds"):
        compare.compare({"a": a, "b": b})
    with pytest.raises(ValueError, match="share no scene"):
        compare.compare({"a": a, "b": sim_result({"insertion/standard": [True] * 3}, uses_points=True)})
    path = tmp_path / "sim.json"
    path.write_text(json.dumps(sim_result({"transfer_cube/standard": [True]}, False, complete=False)))
    with pytest.raises(ValueError, match=r"did not finish .*transfer_cube/standard"):
        compare.load_sim_results(str(path))
    with pytest.raises(FileNotFoundError, match="no such file"):
        compare.load_sim_results(str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="expected NAME=PATH"):
        compare.parse_named_paths(["no_name"])
    with pytest.raises(ValueError, match="given twice"):
        compare.parse_named_paths(["a=x", "a=y"])


@pytest.mark.parametrize("only_reference, only_model", [(0, 0), (0, 3), (5, 5), (12, 3), (2, 19), (40, 61)])
def test_mcnemar_p_value_matches_scipys_binomial_test(only_reference, only_model):
    scipy_stats = pytest.importorskip("scipy.stats")
    expected = 1.0 if only_reference + only_model == 0 else scipy_stats.binomtest(
        only_reference, only_reference + only_model, 0.5, alternative="two-sided").pvalue
    assert compare.mcnemar_exact_p_value(only_reference, only_model) == pytest.approx(expected, rel=1e-9)
    assert compare.mcnemar_exact_p_value(only_model, only_reference) == pytest.approx(expected, rel=1e-9)


def test_paired_counts_follow_the_seeds_and_refuse_other_episodes():
    reference = sim_result({"transfer_cube/standard": [True, True, False, False]}, False, seeds=(1, 2, 3, 4))
    model = sim_result({"transfer_cube/standard": [True, False, True, True]}, True, seeds=(1, 2, 3, 4))
    for result in (reference, model):
        for seed, episode in zip(result["seeds"], result["scenes"]["transfer_cube/standard"]["episodes"]):
            episode["seed"] = seed
    row = compare.compare({"control": reference, "PointVLA": model})["paired"]["transfer_cube/standard"]["PointVLA"]
    assert (row["both"], row["only_reference"], row["only_model"], row["neither"]) == (1, 1, 2, 0)
    assert row["p_value"] == pytest.approx(1.0)
    model["scenes"]["transfer_cube/standard"]["episodes"].reverse()
    with pytest.raises(ValueError, match="not the same seeds in the same order"):
        compare.compare({"control": reference, "PointVLA": model})


def test_shards_of_one_run_merge_and_disagreeing_shards_are_refused(tmp_path):
    def shard(name, scenes, **header):
        result = {**sim_result(scenes, uses_points=True), "checkpoint": "/x/export", "execute_steps": 8, **header}
        (tmp_path / name).mkdir()
        (tmp_path / name / "sim.json").write_text(json.dumps(result))
        return str(tmp_path / name)

    first = shard("a", {"push/standard": [True, False, False]})
    second = shard("b", {"hammer/standard": [True, True, False], "soccer/standard": [False] * 3})
    merged = compare.load_run(f"{first},{second}")
    assert sorted(merged["scenes"]) == ["hammer/standard", "push/standard", "soccer/standard"]
    assert merged["shards"] == [first, second] and merged["seeds"] == [900_000, 900_001, 900_002]
    reference = shard("ref", {"push/standard": [False] * 3, "hammer/standard": [False] * 3,
                              "soccer/standard": [False] * 3})
    compare.main([f"2D={reference}", f"PointVLA={first},{second}", "--output_dir", str(tmp_path / "out")])
    paired = json.loads((tmp_path / "out" / "compare.json").read_text())["paired"]
    assert [paired[s]["PointVLA"]["only_model"] for s in ("push/standard", "hammer/standard")] == [1, 2]

    other_checkpoint = shard("c", {"basketball/standard": [True] * 3}, checkpoint="/y/export")
    with pytest.raises(ValueError, match=r"not shards of one evaluation: their 'checkpoint' differ"):
        compare.load_run(f"{first},{other_checkpoint}")
    other_steps = shard("d", {"basketball/standard": [True] * 3}, execute_steps=4)
    with pytest.raises(ValueError, match="'execute_steps' differ"):
        compare.load_run(f"{first},{other_steps}")
    with pytest.raises(ValueError, match=r"repeats scene\(s\) \['push/standard'\]"):
        compare.load_run(f"{first},{shard('e', {'push/standard': [True] * 3})}")
    with pytest.raises(ValueError, match="named twice"):
        compare.load_run(f"{first},{first}")
