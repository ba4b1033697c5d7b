"""eval.py and the skip-block tool end to end on a random tiny export, plus their rules and input checks.

The closed-loop run renders with MuJoCo: like every evaluation it runs in its own process (here a subprocess),
which must not import TensorFlow (the pytest process does; test_lean_imports.py checks eval.py's imports).
"""

import json
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from command_helpers import xla_flags

from pointvla_jax.data.synthetic import write_synthetic_dataset

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(REPO, "configs", "tiny.py")


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    """The export of a random tiny PointVLA (one LM layer, a 4-block expert with points injected into block 2,
    its blocks moved off the adaLN-Zero identity so that skipping one changes the actions), written in process,
    and a runner. Training's own export is test_training's (and the sim smoke tests evaluate theirs)."""
    from policy_helpers import write_random_export

    from configs.tiny import get_config

    root = tmp_path_factory.mktemp("eval")
    dataset = write_synthetic_dataset(str(root / "data"), num_episodes=6, steps=20, num_points=128)
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(root / "jax_cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO}
    env["XLA_FLAGS"] = xla_flags()

    def run(*args, check=True):
        result = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=REPO,
                                timeout=600)
        if check:
            assert result.returncode == 0, result.stderr[-4000:]
        return result

    config = get_config()
    config.model.vlm.text.num_hidden_layers = 1  # the expert's depth is what the skip-block tests need
    directory = write_random_export(config, str(root / "export"), expert_noise=0.05)
    return dict(root=root, dir=directory, run=run, data_flag=f"--config.data.datasets.main.path={dataset}")


@pytest.mark.e2e
def test_eval_runs_short_closed_loop_episodes(export):
    out = export["root"] / "sim"
    export["run"]("eval.py", "--config", TINY, f"--config.checkpoint={export['dir']}", "--config.num_episodes=1",
                  f"--config.output_dir={out}", "--config.eval.sim.tasks=('transfer_cube',)",
                  "--config.eval.sim.variants=('standard', 'photo')", "--config.eval.sim.max_steps=6",
                  "--config.eval.sim.execute_steps=3", "--config.eval.max_new_tokens=4",
                  "--config.eval.sim.video=true", "--config.eval.sim.video_format=gif",
                  "--config.eval.sim.video_size=(48, 64)")
    result = json.loads((out / "sim.json").read_text())
    assert result["mode"] == "sim" and result["uses_point_cloud"] and result["seeds"] == [900_000]
    assert result["complete"] and not (out / "sim.json.tmp").exists()
    assert sorted(result["scenes"]) == ["transfer_cube/photo", "transfer_cube/standard"]
    standard = result["scenes"]["transfer_cube/standard"]
    assert standard["num_episodes"] == 1 and 0.0 <= standard["success_rate"] <= 1.0
    assert standard["average_length"] == 6 and 0 <= standard["average_stages_completed"] <= 4
    episode = standard["episodes"][0]
    assert episode["length"] == 6 and episode["num_queries"] == 2 and os.path.getsize(episode["video"]) > 0
    photo = result["scenes"]["transfer_cube/photo"]
    assert set(photo["photo"]) == {"criterion_met_rate", "average_reaches", "average_grasp_attempts"}


@pytest.mark.e2e
def test_eval_sweeps_inference_delays_and_reports_latency(export):
    """rtc and sync over d in (0, 2) on the same seeds: per-delay sim.json with the seam metrics, the sweep file,
    then the latency report (table and plot); sync waits d steps at each later chunk, rtc never."""
    runs = {}
    for method in ("rtc", "sync"):
        out = export["root"] / f"sweep_{method}"
        export["run"]("eval.py", "--config", TINY, f"--config.checkpoint={export['dir']}", "--config.num_episodes=1",
                      f"--config.output_dir={out}", "--config.eval.sim.tasks=('transfer_cube',)",
                      "--config.eval.sim.variants=('standard',)", "--config.eval.sim.max_steps=8",
                      "--config.eval.sim.execute_steps=3", "--config.eval.max_new_tokens=4",
                      f"--config.eval.sim.execution={method}", "--config.eval.sim.inference_delay=(0, 2)")
        sweep = json.loads((out / "sim_sweep.json").read_text())
        assert sweep["delays"] == [0, 2] and sorted(sweep["scenes"]) == ["transfer_cube/standard@d=0",
                                                                          "transfer_cube/standard@d=2"]
        runs[method] = out
    sync = json.loads((runs["sync"] / "delay_2" / "sim.json").read_text())
    episode = sync["scenes"]["transfer_cube/standard"]["episodes"][0]
    assert sync["inference_delay"] == 2 and sync["execution"] == "sync"
    assert episode["waiting_steps"] == 2  # queries at 0 and 3 (arrives at 5), 8 steps: one wait of d
    rtc = json.loads((runs["rtc"] / "delay_2" / "sim.json").read_text())
    episode = rtc["scenes"]["transfer_cube/standard"]["episodes"][0]
    assert episode["waiting_steps"] == 0 and episode["num_seams"] >= 1 and episode["max_seam_jump"] > 0
    report = export["root"] / "latency"
    export["run"]("-m", "pointvla_jax.eval.latency", "--output_dir", str(report), str(runs["rtc"]), str(runs["sync"]))
    table = json.loads((report / "latency.json").read_text())["cells"]["transfer_cube/standard"]
    assert sorted(table) == ["rtc", "sync"] and sorted(table["rtc"]) == ["0", "2"]
    assert (report / "latency.png").stat().st_size > 0 and "| rtc | 2 |" in (report / "latency.md").read_text()
    # A delay under the zero-delay "chunk" execution is refused before anything runs.
    result = export["run"]("eval.py", "--config", TINY, f"--config.checkpoint={export['dir']}",
                           "--config.eval.sim.inference_delay=2", check=False)
    assert result.returncode != 0 and "assumes inference takes no time" in result.stderr


@pytest.mark.e2e
def test_eval_offline_writes_per_step_and_per_dim_errors(export):
    out = export["root"] / "offline"
    export["run"]("eval.py", "--config", TINY, f"--config.checkpoint={export['dir']}", f"--config.output_dir={out}",
                  "--config.eval.mode=offline", export["data_flag"], "--config.batch_size=2",
                  "--config.eval.offline.max_batches=2", "--config.eval.reasoning=false")
    result = json.loads((out / "offline.json").read_text())
    assert result["num_samples"] == 4
    assert len(result["per_step_mse"]) == 16 and len(result["per_dim_mse"]) == 14
    values = result["per_step_mse"] + result["per_dim_mse"] + result["per_dim_mse_normalized"]
    assert all(v is not None and np.isfinite(v) and v >= 0 for v in values)
    # Every dimension has the same valid steps, so the overall MSE is the mean of the per-dimension ones.
    assert result["mse"] == pytest.approx(np.mean(result["per_dim_mse"]), rel=1e-6)
    assert (out / "offline_errors.png").stat().st_size > 0


@pytest.mark.e2e
def test_offline_eval_preprocesses_as_the_export_says(export):
    import configs.tiny
    from pointvla_jax.eval.offline import adopt_export_preprocessing

    spec = json.loads((Path(export["dir"]) / "policy.json").read_text())["point_cloud"]
    refused = export["run"]("eval.py", "--config", TINY, f"--config.checkpoint={export['dir']}",
                            f"--config.output_dir={export['root'] / 'offline_override'}", "--config.eval.mode=offline",
                            export["data_flag"], "--config.data.point_cloud.num_points=32", check=False)
    assert refused.returncode == 1, refused.stderr[-4000:]
    assert (f"--config.data.point_cloud.num_points=32 disagrees with the export's policy.json "
            f"({spec['num_points']} in") in refused.stderr and "Traceback" not in refused.stderr

    # A config file's own value (no flag) is replaced by the export's: offline sees what closed loop sees.
    config = configs.tiny.get_config()
    config.checkpoint = export["dir"]
    config.data.point_cloud.num_points = 32
    config.data.point_cloud.crop_high = (9.0, 9.0, 9.0)
    adopt_export_preprocessing(config)
    assert config.data.point_cloud.num_points == spec["num_points"]
    assert tuple(config.data.point_cloud.crop_high) == tuple(spec["crop_high"])


def test_offline_eval_names_a_dataset_of_another_width_before_reading_it(data_root):
    import ml_collections
    from data_helpers import ACTION_DIM, STATE_DIM

    from pointvla_jax.eval.offline import check_dataset_widths

    data = ml_collections.ConfigDict({"datasets": {"main": {"path": data_root["pc"]["dir"], "key_map": None}}})
    check_dataset_widths(types.SimpleNamespace(state_dim=STATE_DIM, action_dim=ACTION_DIM), data)
    with pytest.raises(ValueError, match=rf"dataset 'main' \(.*\) has state vectors of {STATE_DIM} values, the "
                                         rf"export's expert {STATE_DIM + 7}: evaluate on data of the robot"):
        check_dataset_widths(types.SimpleNamespace(state_dim=STATE_DIM + 7, action_dim=ACTION_DIM), data)


@pytest.mark.e2e
def test_skip_blocks_curves_and_recommendation(export):
    from pointvla_jax.eval.skip_blocks import recommend, skippable

    out = export["root"] / "skip"
    done = export["run"]("-m", "pointvla_jax.cli.skip_blocks", "--config", TINY, "--checkpoint", export["dir"],
                         "--output_dir", str(out), "--max_consecutive", "2", export["data_flag"],
                         "--config.batch_size=2", "--config.eval.offline.max_batches=1",
                         "--config.eval.reasoning=false")
    result = json.loads((out / "skip_blocks.json").read_text())
    assert (out / "skip_blocks.png").stat().st_size > 0
    assert result["dropped_injector"] == [2] and result["depth"] == 4
    assert [s["skip_blocks"] for s in result["single"]] == [[0], [1], [2], [3]]
    start = result["start_block"]
    assert [c["skip_blocks"] for c in result["consecutive"]] == [list(range(start, start + k))
                                                                 for k in range(1, min(2, 4 - start) + 1)]
    errors = [result["baseline"]["error"]] + [s["error"] for s in result["single"] + result["consecutive"]]
    assert all(np.isfinite(errors)) and len(set(errors[:5])) > 1  # skipping a block changes the actions
    # The recommendation follows from the JSON's numbers by the documented rule.
    e0, tol, slack = result["baseline"]["error"], result["tolerance"], result["slack"]
    first = next((i for i, s in enumerate(result["single"]) if skippable(s["error"], e0, tol, slack)), None)
    assert start == (first if first is not None else int(np.argmin([s["error"] for s in result["single"]])))
    expected = recommend(e0, start, [c["error"] for c in result["consecutive"]], tol, slack)
    assert result["recommended_inject_blocks"] == list(expected)
    assert f'inject_blocks="{expected}"' in done.stdout


@pytest.mark.e2e
def test_skip_blocks_sim_metric_refuses_a_model_that_never_succeeds(export):
    # The tiny random model cannot succeed in 6 steps: the baseline is scored first and stops the run.
    out = export["root"] / "skip_sim"
    done = export["run"]("-m", "pointvla_jax.cli.skip_blocks", "--config", TINY, "--checkpoint", export["dir"],
                         "--output_dir", str(out), "--metric", "sim", "--config.num_episodes=1",
                         "--config.eval.sim.tasks=('transfer_cube',)", "--config.eval.sim.variants=('standard',)",
                         "--config.eval.sim.max_steps=6", "--config.eval.sim.execute_steps=3",
                         "--config.eval.max_new_tokens=2", check=False)
    assert done.returncode != 0
    assert "succeeds in none of the 1 episode(s) of each of ['transfer_cube/standard']" in done.stderr
    assert not (out / "skip_blocks.json").exists()


def test_skip_rule_on_paper_like_curves():
    from pointvla_jax.eval.skip_blocks import analyse

    # 32 blocks: 0-10 critical, 11-20 harmless alone; together only up to 5 from block 11.
    def score(blocks):
        if any(b <= 10 for b in blocks):
            return {"error": 5.0}
        return {"error": 1.0 + (0.05 if len(blocks) <= 5 else 1.0) * len(blocks)}

    result = analyse(score, depth=32, max_consecutive=8, tolerance=1.3, slack=0.0, progress=False)
    assert result["start_block"] == 11 and result["critical_prefix"] == list(range(11))
    assert result["recommended_inject_blocks"] == [11, 12, 13, 14, 15]
    assert [c["k"] for c in result["consecutive"]] == list(range(1, 9))
    none = analyse(lambda blocks: {"error": 1.0 + 2 * len(blocks) + (blocks[0] != 7 if blocks else 0)}, depth=8,
                   max_consecutive=3, tolerance=1.2, slack=0.0, progress=False)
    assert not none["start_found"] and none["recommended_inject_blocks"] == [7]


def _tiny(**eval_sim):
    import configs.tiny

    config = configs.tiny.get_config()
    for key, value in eval_sim.items():
        setattr(config.eval.sim, key, value)
    return config


def test_bad_evaluation_inputs(tmp_path):
    from pointvla_jax.eval.config import camera_map, sim_scenes, validate_eval_config
    from pointvla_jax.eval.policy import VLAPolicy

    with pytest.raises(ValueError, match="unknown aloha tasks \\['fold_towel'\\]"):
        sim_scenes(_tiny(tasks=("fold_towel",)), use_points=True)
    with pytest.raises(ValueError, match="unknown variant 'mirror'"):
        sim_scenes(_tiny(variants=("standard", "mirror")), use_points=False)
    config = _tiny()
    config.eval.sim.cameras.wrist = "belly_cam"
    with pytest.raises(ValueError, match="policy camera 'wrist' has no scene camera: 'belly_cam'"):
        camera_map(config)
    config = _tiny()
    config.checkpoint = str(tmp_path / "missing")
    with pytest.raises(ValueError, match="does not exist"):
        validate_eval_config(config)
    config.checkpoint = str(tmp_path)  # exists, but is no export
    with pytest.raises(ValueError, match="has no config.json"):
        validate_eval_config(config)
    config.eval.mode = "real_robot"
    with pytest.raises(ValueError, match="config.eval.mode"):
        validate_eval_config(config)
    with config.eval.offline.unlocked():
        config.eval.offline.stride = 3
    with pytest.raises(ValueError, match="config.eval.offline: unknown keys \\['stride'\\]"):
        validate_eval_config(config)
    config = _tiny()  # through a server: no checkpoint to check, but the sim keys are
    config.eval.mode, config.eval.policy_server, config.eval.sim.empty_point_cloud = "sim", "ws://localhost:1", "skip"
    with pytest.raises(ValueError, match=r"config.eval.sim.empty_point_cloud: expected one of \('error', 'no_"):
        validate_eval_config(config)
    # An observation without one of the policy's cameras.
    policy = types.SimpleNamespace(metadata={"cameras": {"top": None, "wrist": None}}, seed=0, use_points=False)
    adapter = VLAPolicy(policy, camera_map(_tiny()))
    observation = types.SimpleNamespace(images={"top": np.zeros((8, 8, 3), np.uint8)}, state=np.zeros(14, np.float32),
                                        instruction="x", point_cloud=None, point_mask=None, step=0)
    with pytest.raises(ValueError, match="observation camera 'left_wrist', which the observation lacks"):
        adapter.observation(observation)
    with pytest.raises(ValueError, match="no observation camera for the policy's camera\\(s\\) \\['wrist'\\]"):
        VLAPolicy(policy, {"top": "top"})


@pytest.mark.e2e
def test_learning_curve_evaluates_each_step_export_once(export):
    import shutil

    exports = export["root"] / "curve_run" / "exports"
    for step in (2, 4):
        shutil.copytree(export["dir"], exports / f"step_{step}")
    (exports / "not_a_step").mkdir()
    out = export["root"] / "curve"
    args = ("-m", "pointvla_jax.cli.learning_curve", "--config", TINY, f"--exports={exports}",
            f"--output_dir={out}", "--config.num_episodes=1", "--config.eval.sim.max_steps=4",
            "--config.eval.sim.execute_steps=2", "--config.eval.max_new_tokens=2")
    first = export["run"](*args)
    result = json.loads((out / "learning_curve.json").read_text())
    assert result["steps"] == [2, 4] and result["seeds"] == [900_000]
    (row_2, row_4), = result["scenes"].values()
    assert row_2 == row_4 and row_2["num_episodes"] == 1  # the same export, the same seed
    assert os.path.getsize(out / "learning_curve.png") > 0 and "transfer_cube/standard: 2: " in first.stdout
    stamp = os.path.getmtime(out / "step_4" / "sim.json")
    second = export["run"](*args)
    assert os.path.getmtime(out / "step_4" / "sim.json") == stamp and "already complete" in second.stderr


def test_learning_curve_refuses_steps_evaluated_on_other_seeds(tmp_path):
    from pointvla_jax.eval.learning_curve import curve, step_exports

    with pytest.raises(FileNotFoundError, match="no step_N export"):
        step_exports(str(tmp_path))
    files = {}
    for step, seeds in ((1, [0]), (2, [1])):
        episode = {"success": False, "stages_completed": 1, "length": 4}
        scene = {"episodes": [episode], "average_stages_completed": 1.0, "average_length": 4.0}
        files[step] = str(tmp_path / f"{step}.json")
        with open(files[step], "w") as handle:
            json.dump({"mode": "sim", "complete": True, "seeds": seeds, "checkpoint": "x",
                       "scenes": {"transfer_cube/standard": scene}}, handle)
    with pytest.raises(ValueError, match="step 2 was evaluated on other seeds"):
        curve(files)
