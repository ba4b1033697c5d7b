"""Every config file builds, carries the keys every training config has, and sizes fit together; each
quantity is set in one key; the one validation boundary (pointvla_jax/cli/config.py) refuses bad configs
before any work, with a message that says how to fix them; the one-command quick start."""

import importlib
import json
import os
import re
import subprocess
import sys

import ml_collections
import pytest
from absl import flags
from command_helpers import xla_flags
from ml_collections import config_flags

from pointvla_jax.cli.config import validate_config
from pointvla_jax.models.scaledp import ScaleDPConfig

REQUIRED = ("workdir", "num_steps", "batch_size", "seed", "checkpoint_every", "log_every", "init_checkpoint")
EVAL_REQUIRED = ("checkpoint", "num_episodes", "output_dir", "eval")


CONFIGS = [("tiny", None), ("dexvla_2d", None), ("pointvla", "/ckpt/dexvla"), ("sim_2d", None),
           ("sim_pointvla", "/ckpt/sim_2d"), ("sim_pointvla", "/ckpt/sim_2d,top,control"), ("sim_state", None),
           ("sim_2d", "insertion"), ("sim_pointvla", "/ckpt/sim_2d_insertion,insertion,control"),
           ("sim_state", "insertion"), ("metaworld", "base"), ("metaworld", "/ckpt/mw_base"),
           ("metaworld", "/ckpt/mw_base,control")]


@pytest.mark.parametrize("name, arg", CONFIGS)
def test_config_builds(name, arg):
    config = importlib.import_module(f"configs.{name}").get_config(arg)
    for key in REQUIRED + EVAL_REQUIRED:
        assert key in config, key
    expert = ScaleDPConfig(**config.model.expert.to_dict(), cond_dim=config.model.vlm.text["hidden_size"])
    assert config.data.chunk_size == expert.horizon
    assert config.data.batch_size == config.batch_size
    for size in config.processor.camera_sizes.values():
        assert size is None or (size[0] % 28 == 0 and size[1] % 28 == 0)
    assert set(config.processor.camera_sizes) == set(config.data.cameras)


def test_pointvla_config_is_the_papers():
    config = importlib.import_module("configs.pointvla").get_config("/ckpt/dexvla")
    assert config.init_checkpoint == "/ckpt/dexvla"
    assert tuple(config.model.expert.inject_blocks) == (11, 12, 13, 14, 15)
    assert (config.model.expert.depth, config.model.expert.width) == (32, 1280)
    assert config.freeze == "pointvla" and config.data.chunk_size == 50
    assert config.optimizer.learning_rate == 2e-5


@pytest.mark.parametrize("name, arg", CONFIGS)
def test_eval_section_describes_valid_scenes(name, arg):
    from pointvla_jax.eval.config import camera_map, get_eval_config, sim_scenes

    config = importlib.import_module(f"configs.{name}").get_config(arg)
    assert set(config.eval.keys()) == set(get_eval_config().keys())
    assert list(camera_map(config)) == list(config.processor.camera_sizes)  # every policy camera is rendered
    uses_points = bool(config.model.expert.inject_blocks)
    scenes = sim_scenes(config, uses_points)
    assert scenes and all(s.sim.has_point_cloud == uses_points for s in scenes)


def test_sim_configs_are_the_papers_recipe_at_small_scale():
    two_d = importlib.import_module("configs.sim_2d").get_config()
    point = importlib.import_module("configs.sim_pointvla").get_config()
    assert two_d.model.expert.inject_blocks == () and two_d.freeze == "none"
    assert point.init_checkpoint == "/tmp/pointvla_sim_2d/export" and point.freeze == "pointvla"
    assert point.model.expert.inject_blocks and max(point.model.expert.inject_blocks) < two_d.model.expert.depth
    assert set(two_d.data.cameras) == {"top"} and two_d.data.chunk_size == 50
    three = importlib.import_module("configs.sim_2d").get_config("three_cameras")
    assert set(three.data.cameras) == set(three.eval.sim.cameras) == {"top", "left_wrist", "right_wrist"}
    assert two_d.model.expert.prediction_type == "sample"
    # The simulator renders what make_demos recorded; its crop is the training pipeline's.
    scenes = importlib.import_module("pointvla_jax.eval.config").sim_scenes(point, True)
    assert {s.name for s in scenes} == {f"transfer_cube/{v}" for v in ("standard", "height_26mm", "height_52mm",
                                                                       "photo")}
    assert scenes[0].sim.image_size == (120, 160) and scenes[0].sim.num_points == 1024
    assert scenes[0].sim.crop_low == tuple(point.data.point_cloud.crop_low)


def test_sim_control_differs_from_pointvla_only_by_the_point_branch():
    module = importlib.import_module("configs.sim_pointvla")
    point, control = module.get_config("/ckpt/sim_2d,top"), module.get_config("/ckpt/sim_2d,top,control")
    assert point.init_checkpoint == control.init_checkpoint == "/ckpt/sim_2d"
    assert point.model.expert.inject_blocks and control.model.expert.inject_blocks == ()
    assert set(point.data.cameras) == set(control.data.cameras) == {"top"}
    differing = {key for key in ("num_steps", "batch_size", "freeze", "optimizer", "data", "processor")
                 if point[key] != control[key]}
    assert differing == set()
    with pytest.raises(ValueError, match="one init_checkpoint expected"):
        module.get_config("/a,/b")


def test_sim_insertion_option_changes_the_task_and_nothing_of_the_recipe():
    from pointvla_jax.eval.config import sim_scenes

    transfer, insertion = (importlib.import_module("configs.sim_2d").get_config(arg) for arg in (None, "insertion"))
    assert insertion.model == transfer.model and insertion.optimizer == transfer.optimizer
    assert insertion.num_steps == transfer.num_steps and insertion.batch_size == transfer.batch_size
    assert "insertion" in insertion.data.datasets.main.path and insertion.workdir != transfer.workdir
    assert [scene.name for scene in sim_scenes(insertion, False)] == ["insertion/standard"]
    point = importlib.import_module("configs.sim_pointvla").get_config("insertion")
    assert point.init_checkpoint == os.path.join(insertion.workdir, "export")
    assert point.data.datasets.main.path == insertion.data.datasets.main.path
    state = importlib.import_module("configs.sim_state").get_config("insertion")
    assert state.model.expert.state_dim == 14 + 2 * 7 and tuple(state.eval.sim.tasks) == ("insertion",)
    assert state.workdir != importlib.import_module("configs.sim_state").get_config().workdir


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_command_line(name: str, *overrides: str) -> ml_collections.ConfigDict:
    """The config train.py and eval.py see for `--config configs/NAME.py OVERRIDES...` (absl's real parser)."""
    argv = ["train.py", f"--config={os.path.join(REPO, 'configs', name + '.py')}", *overrides]
    flag_values = flags.FlagValues()
    config_flags.DEFINE_config_file("config", None, "", flag_values=flag_values, lock_config=True, sys_argv=argv)
    flag_values(argv)
    return flag_values.config


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> str:
    """A folder with the file that marks an RLDS dataset (validation reads nothing else)."""
    path = tmp_path_factory.mktemp("data") / "task" / "1.0.0"
    path.mkdir(parents=True)
    (path / "dataset_info.json").write_text("{}")
    return str(path)


@pytest.mark.parametrize("name, arg", CONFIGS)
def test_every_config_passes_validation(name, arg, dataset_dir, tmp_path):
    # An existing folder in place of each /ckpt/ path: validation checks that init_checkpoint exists.
    arg = ",".join(str(tmp_path) if item.startswith("/ckpt/") else item for item in arg.split(",")) if arg else None
    config = importlib.import_module(f"configs.{name}").get_config(arg)
    config.data.datasets.main.path = dataset_dir
    validate_config(config, "train", num_devices=1)


@pytest.mark.parametrize("source, value, tied", [
    ("model.expert.horizon", 8, "data.chunk_size"),
    ("data.chunk_size", 12, "model.expert.horizon"),
    ("model.expert.point_dim", 6, "data.point_cloud.point_dim"),
    ("batch_size", 4, "data.batch_size"),
    ("seed", 3, "data.seed"),
])
@pytest.mark.parametrize("name", ["tiny", "pointvla", "sim_2d"])
def test_command_line_override_changes_the_tied_key(name, source, value, tied):
    config = parse_command_line(name, f"--config.{source}={value}")
    assert get_in(config, source) == value and get_in(config, tied) == value


def get_in(config, dotted: str):
    for part in dotted.split("."):
        config = config[part]
    return config


def test_cameras_follow_the_processor_camera_sizes():
    config = parse_command_line("tiny", "--config.processor.camera_sizes.top=(84, 84)")
    assert tuple(config.data.cameras) == ("top", "wrist") and tuple(config.processor.camera_sizes.top) == (84, 84)
    config.processor.camera_sizes = ml_collections.ConfigDict({"high": (28, 28)})  # a derived config's cameras
    assert tuple(config.data.cameras) == ("high",)
    sim = importlib.import_module("configs.sim_2d").get_config("three_cameras")
    assert tuple(sim.data.cameras) == tuple(sim.processor.camera_sizes) == ("left_wrist", "right_wrist", "top")


def test_configs_pickle_with_their_ties():
    import pickle

    config = pickle.loads(pickle.dumps(importlib.import_module("configs.tiny").get_config()))
    config.model.expert.horizon = 5
    config.processor.camera_sizes = ml_collections.ConfigDict({"high": (28, 28)})
    assert (config.data.chunk_size, tuple(config.data.cameras)) == (5, ("high",))


def test_derived_configs_keep_the_papers_numbers():
    paper = importlib.import_module("configs.pointvla").get_config()
    two_d = importlib.import_module("configs.dexvla_2d").get_config()
    assert two_d.model.expert.inject_blocks == () and two_d.freeze == "none" and paper.freeze == "pointvla"
    for config in (paper, two_d):
        assert config.optimizer.warmup_steps == 200 and config.optimizer.decay == "constant"
        # DexVLA stage 2 (scripts/stage2_train.sh, train_vla.py): no weight decay, betas 0.9/0.98.
        assert (config.optimizer.weight_decay, config.optimizer.b1, config.optimizer.b2) == (0.0, 0.9, 0.98)
        assert (config.batch_size, config.num_steps, config.export.dtype) == (32, 20_000, "bfloat16")
    # The 1% warm-up follows an overridden num_steps.
    assert parse_command_line("pointvla", "--config.num_steps=1000").optimizer.warmup_steps == 10
    tiny = importlib.import_module("configs.tiny").get_config()
    assert (tiny.model.expert.depth, tiny.model.expert.horizon, tiny.data.chunk_size) == (4, 16, 16)
    assert (tiny.optimizer.learning_rate, tiny.optimizer.warmup_steps, tiny.processor.max_length) == (1e-3, 2, 160)


def tiny_with(dataset_dir: str, **values) -> ml_collections.ConfigDict:
    config = importlib.import_module("configs.tiny").get_config()
    config.data.datasets.main.path = dataset_dir
    for key, value in values.items():
        *sections, leaf = key.split("__")
        (get_in(config, ".".join(sections)) if sections else config)[leaf] = value
    return config


BAD = [
    (dict(num_steps=0), "config.num_steps=0: must be an integer >= 1; an export needs at least one trained step"),
    (dict(num_steps=-3), "config.num_steps=-3: must be an integer >= 1"),
    (dict(checkpoint_every=0), "config.checkpoint_every=0: must be an integer >= 1; to save only at the end"),
    (dict(log_every=0), "config.log_every=0: must be an integer >= 1"),
    (dict(eval_every=-1), r"config.eval_every=-1: must be an integer >= 0 \(0: no validation\)"),
    (dict(keep_checkpoints=0), "config.keep_checkpoints=0"),
    (dict(parallel__mode="vmap"), r"config.parallel.mode='vmap': expected one of \('jit', 'pmap'\)"),
    (dict(parallel__grad_accum_steps=0), "config.parallel.grad_accum_steps=0"),
    (dict(parallel__mode="pmap", parallel__fsdp=2), "fsdp=2 with parallel.mode='pmap'"),
    (dict(freeze="expert"), r"config.freeze='expert': expected one of \('pointvla', 'none'\)"),
    (dict(export__dtype="float16"), r"config.export.dtype='float16': expected one of \('float32', 'bfloat16'\)"),
    (dict(optimizer__decay="step"), "config.optimizer.decay='step'"),
    (dict(optimizer__warmup_steps=-1), "config.optimizer.warmup_steps=-1"),
    (dict(model__expert__inject_blocks=(4,)),
     r"config.model.expert: inject_blocks \[4\] are outside the expert's blocks 0..3"),
    (dict(model__expert__num_heads=3), "config.model.expert: width 64 is not divisible by num_heads 3"),
    (dict(processor__camera_sizes__top=(30, 56)),
     r"config.processor.camera_sizes: camera 'top': size \(30, 56\) must be \(height, width\), positive multiples "
     "of 28"),
    (dict(model__vlm_dtype="fp8"), "config.model.vlm_dtype='fp8'"),
    (dict(model__remat="selective"), r"config.model.remat='selective': unknown rematerialisation policy; expected "
                                     r"one of \('none', 'full', 'dots'\)"),
    (dict(model__attention="flash"), r"config.model.attention='flash': unknown attention implementation; expected "
                                     r"one of \('xla', 'dot_product_attention'\)"),
    (dict(model__vision_per_image=True), r"config.model.vision_per_image=True needs one fixed size for every camera"),
    (dict(processor__max_length=0), "config.processor.max_length=0"),
    (dict(init_checkpoint="/nonexistent/ckpt"), "config.init_checkpoint: '/nonexistent/ckpt' is not a directory"),
    (dict(processor__path="/nonexistent/tok"), "config.processor.path: '/nonexistent/tok' is not a directory"),
]


@pytest.mark.parametrize("values, message", BAD, ids=[next(iter(v)) + "=" + str(next(iter(v.values())))
                                                     for v, _ in BAD])
def test_bad_values_are_named_with_the_fix(values, message, dataset_dir):
    with pytest.raises(ValueError, match=message):
        validate_config(tiny_with(dataset_dir, **values), "train", num_devices=1)


def test_batch_must_split_over_devices_and_accumulation(dataset_dir):
    config = tiny_with(dataset_dir, batch_size=8, parallel__grad_accum_steps=3)
    with pytest.raises(ValueError, match=r"batch_size=8 is not divisible by the 2 devices \(data x fsdp=1\) x "
                                         r"config.parallel.grad_accum_steps=3 = 6; use a multiple of 6"):
        validate_config(config, "train", num_devices=2)
    validate_config(config, "train")  # the device count is unknown before jax.distributed starts
    with pytest.raises(ValueError, match="config.parallel.fsdp=3 does not divide the 8 devices"):
        validate_config(tiny_with(dataset_dir, parallel__fsdp=3), "train", num_devices=8)
    with pytest.raises(ValueError, match="multiple of the 3 hosts"):
        validate_config(tiny_with(dataset_dir), "train", process_count=3)
    validate_config(tiny_with(dataset_dir, parallel__grad_accum_steps=2, parallel__fsdp=2), "train", num_devices=4)


def test_unknown_and_missing_keys_are_named(dataset_dir):
    config = tiny_with(dataset_dir)
    config.num_step = 5  # a typo in a config file
    with pytest.raises(ValueError, match=r"config: unknown keys \['num_step'\]"):
        validate_config(config, "train")
    config = tiny_with(dataset_dir)
    config.optimizer.lr = 1e-3
    with pytest.raises(ValueError, match=r"config.optimizer: unknown keys \['lr'\]"):
        validate_config(config, "train")
    config = tiny_with(dataset_dir)
    config.model.expert.heads = 2
    with pytest.raises(ValueError, match=r"config.model.expert: unknown keys \['heads'\]; ScaleDPConfig has"):
        validate_config(config, "train")
    config = tiny_with(dataset_dir)
    del config["stop_after_steps"]
    with pytest.raises(ValueError, match="config: missing key 'stop_after_steps'"):
        validate_config(config, "train")


def test_dataset_paths_are_checked_first(dataset_dir, tmp_path):
    with pytest.raises(ValueError, match=r"config.data.datasets.main.path /no/such/data does not exist; expected a "
                                         r"dataset folder NAME/VERSION .*; pass --config.data.datasets.main.path="):
        validate_config(tiny_with("/no/such/data"), "train")
    with pytest.raises(ValueError, match="has no dataset_info.json"):
        validate_config(tiny_with(str(tmp_path)), "train")
    with pytest.raises(ValueError, match="is not a dataset folder but holds datasets: use one of"):
        validate_config(tiny_with(os.path.dirname(os.path.dirname(dataset_dir))), "train")
    # The quick start: train.py checks the config before it writes the synthetic dataset.
    validate_config(tiny_with(str(tmp_path / "synthetic_data")), "train", check_paths=False)


def test_tied_keys_set_apart_must_agree(dataset_dir):
    config = tiny_with(dataset_dir)
    with pytest.raises(TypeError, match="cameras"):  # a reference to processor.camera_sizes takes no tuple
        config.data.cameras = ("top",)
    del config.data["cameras"]
    config.data.cameras = ("top",)  # the reference replaced by a value of its own
    with pytest.raises(ValueError, match=r"config.data.cameras=\('top',\) but config.processor.camera_sizes gives "
                                         r"\('top', 'wrist'\): set only config.processor.camera_sizes"):
        validate_config(config, "train")
    config = tiny_with(dataset_dir)
    config.model.expert = ml_collections.ConfigDict({**config.model.expert.to_dict(), "horizon": 10})  # untied
    with pytest.raises(ValueError, match="config.data.chunk_size=16 but config.model.expert.horizon gives 10"):
        validate_config(config, "train")


@pytest.fixture(scope="module")
def fake_tiny_export(tmp_path_factory) -> str:
    """An export directory as validation sees it: config.json and the tokenizer train.py builds for tiny."""
    from pointvla_jax.data.synthetic import INSTRUCTION, REASONING
    from pointvla_jax.data.tokenizer import build_tiny_processor_dir

    export = tmp_path_factory.mktemp("export")
    (export / "config.json").write_text("{}")
    tiny = importlib.import_module("configs.tiny").get_config()
    build_tiny_processor_dir(export / "processor", [INSTRUCTION, REASONING], vocab_size=tiny.processor.tiny_vocab_size)
    return str(export)


def test_tiny_eval_defaults_fit_and_long_prompts_are_refused(fake_tiny_export):
    config = importlib.import_module("configs.tiny").get_config()
    config.checkpoint = fake_tiny_export
    validate_config(config, "eval")  # the defaults work
    # With the tiny tokenizer TransferCube's prompt takes 84 tokens and Insertion's 110.
    config.eval.sim.tasks = ("transfer_cube", "insertion")
    config.processor.max_length = 90
    with pytest.raises(ValueError, match=r"the prompt of 'insertion' is 110 tokens .* over "
                                         r"config.processor.max_length=90; pass --config.processor.max_length=110"):
        validate_config(config, "eval")
    config.processor.max_length = 192  # what the tiny config's docstring says
    validate_config(config, "eval")
    config.checkpoint = os.path.dirname(fake_tiny_export)  # not an export
    with pytest.raises(ValueError, match="has no config.json"):
        validate_config(config, "eval")


def run_train(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env["XLA_FLAGS"] = xla_flags()  # one CPU device, as a user's laptop
    return subprocess.run([sys.executable, "train.py", "--config", "configs/tiny.py", *args], capture_output=True,
                          text=True, env=env, cwd=REPO, timeout=timeout)


@pytest.mark.e2e
def test_train_refuses_a_bad_config_before_any_work(tmp_path):
    workdir = tmp_path / "run"
    result = run_train(f"--config.workdir={workdir}", "--config.num_steps=0", timeout=120)
    assert result.returncode != 0
    assert "train.py: bad config: config.num_steps=0: must be an integer >= 1" in result.stderr
    assert "Traceback" not in result.stderr and not workdir.exists()  # no synthetic data, no statistics


@pytest.mark.e2e
def test_quick_start_is_one_command(tmp_path):
    """`python train.py --config configs/tiny.py` on a fresh machine: makes the synthetic data, trains, exports."""
    workdir = tmp_path / "run"
    result = run_train(f"--config.workdir={workdir}", "--config.num_steps=1", "--config.eval_every=0")
    assert result.returncode == 0, result.stderr[-3000:]
    dataset = workdir / "synthetic_data" / "synthetic_lift" / "1.0.0"
    assert f"writing the synthetic task to {dataset}" in result.stderr
    assert f"export {workdir / 'export'}" in result.stderr
    assert json.loads((workdir / "config.json").read_text())["data"]["datasets"]["main"]["path"] == str(dataset)
    assert (workdir / "export" / "config.json").is_file() and (dataset / "dataset_info.json").is_file()
    # The console is the progress bar and this project's few lines: no library's warning or deprecation notice
    # (absl's "W" lines, Python's warnings), and no line for the compilation cache being on, as by default.
    noisy = [line for line in result.stderr.splitlines()
             if re.search(r"warning|deprecat", line, re.IGNORECASE) or re.match(r"W\d{4} ", line)]
    assert not noisy, "\n".join(noisy)
    assert "persistent compilation cache" not in result.stderr
