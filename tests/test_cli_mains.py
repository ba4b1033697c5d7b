"""The command-line mains called in this process: their refusals before any work, and the dispatch of `pointvla-data`.

The e2e tests run the same mains as users do, in subprocesses (test_configs, test_serve, test_training, ...); these
keep the mains in the fast tier (`-m "not e2e"`, docs/development.md#test-tiers). The compilation cache is off
(POINTVLA_JAX_CACHE_DIR=off) so that no main changes this process's JAX config, and the logging settings a main
makes are put back after it.
"""

import importlib
import logging
import os
import re
import sys

import numpy as np
import pytest
from absl import app as absl_app
from absl import flags
from absl import logging as absl_logging

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")  # ml_collections' loader
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(REPO, "configs", "tiny.py")
MAIN_FLAGS: dict[str, dict[str, flags.Flag]] = {}  # module → the absl flags its import defined
absl_app.define_help_flags()  # absl's own flags (at its import and its first app.run) belong to no main


def main_module(name: str):
    """The main module `name`, imported with only its own absl flags registered.

    train.py and eval.py both define --config at import; one process runs one of them, these tests run both.
    """
    registry = flags.FLAGS
    for other in MAIN_FLAGS.values():
        for flag_name in other:
            if flag_name in registry:
                delattr(registry, flag_name)
    if name not in MAIN_FLAGS:
        before = set(registry)
        module = importlib.import_module(name)
        MAIN_FLAGS[name] = {flag_name: registry[flag_name] for flag_name in set(registry) - before}
    else:
        module = importlib.import_module(name)
        for flag_name, flag in MAIN_FLAGS[name].items():
            registry[flag_name] = flag
    return module


def absl_main(name: str, *args: str) -> None:
    """Parses `args` into the absl flags of main module `name` and calls its `main`, as `app.run` would.

    ml_collections reads the --config.KEY overrides from sys.argv and registers a flag for each: sys.argv is
    the command's while it parses, and those flags are removed after.
    """
    module = main_module(name)
    registry = flags.FLAGS
    registered = set(registry)
    argv = [os.path.basename(name.replace(".", "/")) + ".py", *args]
    saved_argv = sys.argv
    try:
        sys.argv = argv
        registry(argv)
        module.main(argv[:1])
    finally:
        sys.argv = saved_argv
        registry.unparse_flags()
        for flag_name in set(registry) - registered:
            delattr(registry, flag_name)


@pytest.fixture
def main_env(monkeypatch):
    """No compilation cache, and the logging levels, filters and absl verbosity as they were before the main."""
    monkeypatch.setenv("POINTVLA_JAX_CACHE_DIR", "off")
    loggers = [logging.getLogger(), *(logging.getLogger(n) for n in list(logging.Logger.manager.loggerDict))]
    saved = [(logger, logger.level, list(logger.filters)) for logger in loggers]
    verbosity = absl_logging.get_verbosity()
    yield
    absl_logging.set_verbosity(verbosity)
    for logger, level, filters in saved:
        logger.setLevel(level)
        logger.filters[:] = filters


def test_train_main_refuses_a_bad_config_before_any_work(main_env, tmp_path):
    workdir = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        absl_main("pointvla_jax.cli.train", "--config", TINY, f"--config.workdir={workdir}", "--config.num_steps=0")
    assert str(exit_info.value.code).startswith("train.py: bad config: config.num_steps=0: must be an integer >= 1")
    assert not workdir.exists()  # no synthetic data, no statistics


def test_train_main_refuses_stray_arguments(main_env):
    from absl import app

    with pytest.raises(app.UsageError, match=r"unexpected arguments: \['extra'\]"):
        main_module("pointvla_jax.cli.train").main(["train.py", "extra"])


def test_eval_main_refuses_a_missing_checkpoint_before_loading(main_env, tmp_path):
    missing = tmp_path / "missing"
    with pytest.raises(SystemExit) as exit_info:
        absl_main("pointvla_jax.cli.eval", "--config", TINY, f"--config.checkpoint={missing}",
                  f"--config.output_dir={tmp_path / 'out'}")
    message = str(exit_info.value.code)
    assert message.startswith("eval.py: bad config: ") and str(missing) in message
    assert not (tmp_path / "out").exists()


def test_serve_main_refuses_a_missing_checkpoint_in_one_line(main_env, tmp_path):
    from pointvla_jax.cli import serve
    from pointvla_jax.serve import __main__ as serve_module

    assert serve_module.main is serve.main  # `python -m pointvla_jax.serve` is this main
    with pytest.raises(SystemExit) as exit_info:
        serve.main(["--checkpoint", str(tmp_path / "missing")])
    assert str(exit_info.value.code).startswith("python -m pointvla_jax.serve: ")
    assert "missing" in str(exit_info.value.code)


def test_serve_main_names_an_unusable_cache_folder(main_env, tmp_path, monkeypatch):
    from pointvla_jax.cli import serve

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setenv("POINTVLA_JAX_CACHE_DIR", str(blocker / "cache"))
    with pytest.raises(SystemExit) as exit_info:
        serve.main(["--checkpoint", str(tmp_path)])
    message = str(exit_info.value.code)
    assert message.startswith("python -m pointvla_jax.serve: ") and "cannot be created" in message
    assert "POINTVLA_JAX_CACHE_DIR" in message


def test_data_main_dispatches_to_each_tool(capsys, monkeypatch):
    from pointvla_jax.cli import data

    monkeypatch.setattr("sys.argv", ["pointvla-data"])
    assert data.main([]) == 2 and "usage: pointvla-data {convert-hdf5," in capsys.readouterr().out
    assert data.main(["--help"]) == 0 and "pointvla-data inspect DIR/NAME/1.0.0" in capsys.readouterr().out
    assert data.main(["convert"]) == 2
    assert "unknown command 'convert'; expected one of ['convert-hdf5'," in capsys.readouterr().err
    for command in data.COMMANDS:
        with pytest.raises(SystemExit) as exit_info:
            data.main([command, "--help"])
        assert exit_info.value.code == 0
        assert f"usage: pointvla-data {command}" in capsys.readouterr().out  # argparse names the command


@pytest.mark.parametrize("public, home", [("pointvla_jax.diffusion", "pointvla_jax.core.diffusion"),
                                          ("pointvla_jax.points", "pointvla_jax.core.points")])
def test_public_import_paths_give_the_core_objects(public, home):
    public_module, home_module = importlib.import_module(public), importlib.import_module(home)
    assert public_module.__all__
    for name in public_module.__all__:
        assert getattr(public_module, name) is getattr(home_module, name), name


def command_run(name: str, *args: str) -> SystemExit:
    """`name`'s console entry point `run()` with argv `args`, in this process; the SystemExit it ends with.

    Only `name`'s absl flags are registered while it runs (those of the other mains are put aside), and the flags
    it defines or parses are removed after.
    """
    registry = flags.FLAGS
    module = importlib.import_module(name)
    own = MAIN_FLAGS.get(name, {})
    aside = {flag_name: registry[flag_name] for main, other in MAIN_FLAGS.items() if main != name
             for flag_name, flag in other.items()
             if flag_name in registry and registry[flag_name] is flag and own.get(flag_name) is not flag}
    for flag_name in aside:
        delattr(registry, flag_name)
    before = set(registry)
    saved_argv = sys.argv
    try:
        sys.argv = [name, *args]
        with pytest.raises(SystemExit) as exit_info:
            module.run()
        return exit_info.value
    finally:
        sys.argv = saved_argv
        registry.unparse_flags()
        for flag_name in set(registry) - before:
            if name in MAIN_FLAGS and flag_name in MAIN_FLAGS[name]:
                continue
            delattr(registry, flag_name)
        for flag_name, flag in aside.items():
            if flag_name not in registry:
                registry[flag_name] = flag


@pytest.mark.parametrize("name, usage, example", [
    ("pointvla_jax.cli.train", "usage: python train.py --config FILE[:ARG]", "python train.py --config configs/"),
    ("pointvla_jax.cli.eval", "usage: python eval.py --config FILE[:ARG]", "python eval.py --config configs/"),
    ("pointvla_jax.cli.skip_blocks", "usage: pointvla-skip-blocks --config FILE[:ARG]", "pointvla-skip-blocks --"),
    ("pointvla_jax.cli.learning_curve", "usage: pointvla-learning-curve --config", "pointvla-learning-curve --"),
])
@pytest.mark.parametrize("help_flag", ["--help", "-h"])
def test_help_says_what_the_command_does_with_its_flags_and_an_example(main_env, capsys, name, usage, example,
                                                                        help_flag):
    if name in ("pointvla_jax.cli.train", "pointvla_jax.cli.eval"):
        main_module(name)  # their flags are defined at import
    assert command_run(name, help_flag).code in (0, None)
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].startswith(usage), out
    assert "--config.KEY=VALUE" in out and "flags:" in out
    assert lines[lines.index("example:") + 1].strip().startswith(example), out
    if name.endswith("skip_blocks"):
        assert "--max_consecutive" in out  # the command's own flags, with their help


def test_no_library_module_imports_the_command_layer():
    """`pointvla_jax.cli` imports the library; nothing below it imports `pointvla_jax.cli` (no import circles).
    `serve/__main__.py` is a script that nothing imports."""
    import ast

    package = os.path.join(REPO, "pointvla_jax")
    offenders = []
    for folder, _, files in os.walk(package):
        for file in files:
            path = os.path.join(folder, file)
            relative = os.path.relpath(path, package)
            if not file.endswith(".py") or relative.startswith("cli" + os.sep) or relative == "serve/__main__.py":
                continue
            for node in ast.walk(ast.parse(open(path).read())):
                names = ([alias.name for alias in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                offenders += [f"{relative}: {n}" for n in names if n == "pointvla_jax.cli" or
                              n.startswith("pointvla_jax.cli.")]
    assert not offenders, offenders


def _eval_args(output_dir, *extra):
    # Through a policy server: validated without an export; nothing connects (evaluate is replaced).
    return ("--config", TINY, "--config.eval.policy_server=ws://127.0.0.1:9", f"--config.output_dir={output_dir}",
            *extra)


def _snapshot(directory) -> dict:
    return {path.name: path.read_bytes() for path in directory.iterdir()} if directory.exists() else {}


def test_eval_refuses_an_output_dir_that_holds_results_and_changes_nothing(main_env, tmp_path, monkeypatch):
    import pointvla_jax.cli.eval as cli_eval

    out = tmp_path / "out"
    out.mkdir()
    (out / "sim.json").write_text('{"scenes": {}}')
    before = _snapshot(out)
    monkeypatch.setattr(cli_eval, "evaluate", lambda config: pytest.fail("evaluated into a folder with results"))
    with pytest.raises(SystemExit) as exit_info:
        absl_main("pointvla_jax.cli.eval", *_eval_args(out))
    message = str(exit_info.value.code)
    assert message.startswith(f"eval.py: {out} already holds results (sim.json)"), message
    assert "--config.overwrite=true" in message and "--config.output_dir" in message
    assert _snapshot(out) == before  # not even a lock file


def test_eval_holds_the_output_dir_lock_until_its_results_are_written(main_env, tmp_path, monkeypatch):
    import pointvla_jax.cli.eval as cli_eval
    from pointvla_jax.core.run_lock import DirectoryBusyError, DirectoryLock

    out = tmp_path / "out"
    out.mkdir()
    (out / "sim.json").write_text('{"scenes": {}}')
    seen = []

    def evaluate(config):  # a second evaluation into `out` while this one runs is refused
        with pytest.raises(DirectoryBusyError, match="in use by eval.py"):
            DirectoryLock.for_workdir(str(out), "probe").acquire()
        seen.append(config.overwrite)
        return {"mode": "sim", "scenes": {}, "json": str(out / "sim.json")}

    monkeypatch.setattr(cli_eval, "evaluate", evaluate)
    absl_main("pointvla_jax.cli.eval", *_eval_args(out, "--config.overwrite=true"))
    assert seen == [True]
    DirectoryLock.for_workdir(str(out), "probe").acquire().release()  # released at the end


def test_eval_into_a_directory_another_run_holds_is_refused(main_env, tmp_path, monkeypatch):
    import pointvla_jax.cli.eval as cli_eval
    from pointvla_jax.core.run_lock import DirectoryLock

    out = tmp_path / "out"
    monkeypatch.setattr(cli_eval, "evaluate", lambda config: pytest.fail("evaluated into a busy folder"))
    with DirectoryLock.for_workdir(str(out), "eval.py"):
        with pytest.raises(SystemExit) as exit_info:
            absl_main("pointvla_jax.cli.eval", *_eval_args(out))
    assert "is in use by eval.py" in str(exit_info.value.code)


def test_skip_blocks_refuses_an_output_dir_with_its_results(main_env, tmp_path, monkeypatch):
    import pointvla_jax.cli.skip_blocks as cli_skip

    out = tmp_path / "out"
    out.mkdir()
    (out / "skip_blocks.json").write_text("{}")
    before = _snapshot(out)
    monkeypatch.setattr(cli_skip, "run_analysis", lambda *a: pytest.fail("analysed into a folder with results"))
    exit_info = command_run("pointvla_jax.cli.skip_blocks", "--config", TINY, "--checkpoint", str(tmp_path),
                            "--output_dir", str(out))
    assert str(exit_info.code).startswith(f"skip_blocks: {out} already holds results (skip_blocks.json)")
    assert _snapshot(out) == before


# Issue 37 item 4: every flag and config value is checked when it is parsed, in one line naming what was typed.
@pytest.mark.parametrize("args, start", [
    (("--config", os.path.join(REPO, "configs", "pointvla.py") + ":inject_only,nonsense"),
     "train.py: bad config: configs/pointvla.py: 'nonsense' is neither one of its options"),
    (("--config", TINY, "--config.num_steps=abc"), "train.py: bad flag: --config.num_steps=abc: invalid literal"),
    (("--config", TINY, "--verbose=maybe"), "train.py: bad flag: --verbose=maybe"),
    (("--config", os.path.join(REPO, "configs", "nope.py")), "train.py: bad config: cannot load the config file"),
])
def test_train_flags_are_refused_while_parsed_in_one_line(main_env, args, start):
    main_module("pointvla_jax.cli.train")
    message = str(command_run("pointvla_jax.cli.train", *args).code)
    assert message.startswith(start) and "\n" not in message, message


def test_lora_rank_zero_with_lora_freeze_patterns_is_a_config_error():
    from configs import pointvla, tiny
    from pointvla_jax.cli.config import validate_config

    config = pointvla.apply_recipe(tiny.get_config(), "lora")
    config.model.lora_rank = 0
    with pytest.raises(ValueError, match=r"config.model.lora_rank=0 \(no LoRA adapters\) but config.freeze names "
                                         r"LoRA parameters \['vlm/\*lora_\*'\]"):
        validate_config(config, "train", check_data=False)


def test_a_dry_run_that_cannot_fit_device_memory_exits_non_zero(main_env, tmp_path, monkeypatch):
    import pointvla_jax.training.dry_run as dry_run_module

    report = {"fits": {"device_memory_gib": 0.001, "fits": False, "advice": ["--config.batch_size=1"]},
              "per_device_bytes": {"total": 3 << 30}}
    monkeypatch.setattr(dry_run_module, "dry_run", lambda config: report)
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # the dry run adds its flags: put back
    with pytest.raises(SystemExit) as exit_info:
        absl_main("pointvla_jax.cli.train", "--config", TINY, "--config.dry_run=true",
                  "--config.device_memory_gib=0.001", f"--config.workdir={tmp_path / 'run'}")
    assert str(exit_info.value.code).startswith("train.py: dry run: config.device_memory_gib=0.001: the train step "
                                                "does not fit: 3.00 GiB per device > 0.001 GiB; try: --config.batch")


@pytest.mark.parametrize("execution, delay, words", [
    ("async", 8, "config.eval.sim.inference_delay=8: not below the action horizon 8 (config.model.expert.horizon)"),
    ("rtc", 9, "config.eval.sim.inference_delay=9: not below the action horizon 8"),
])
def test_an_inference_delay_past_the_horizon_names_inference_delay(execution, delay, words):
    from configs import tiny
    from pointvla_jax.cli.config import validate_config

    config = tiny.get_config()
    config.model.expert.horizon = 8
    config.eval.policy_server = "ws://127.0.0.1:9"  # no export needed
    config.eval.sim.execution, config.eval.sim.inference_delay = execution, (delay,)
    with pytest.raises(ValueError, match=re.escape(words)):
        validate_config(config, "eval")
    config.eval.sim.inference_delay = (7,)
    validate_config(config, "eval")


def test_previous_actions_as_long_as_the_horizon_are_named_not_execute_horizon():
    from pointvla_jax.models.sampling import RealtimeChunking

    guidance = RealtimeChunking(np.zeros((8, 14), np.float32), delay=1, execute_horizon=0)  # the server's default
    with pytest.raises(ValueError, match=r"RealtimeChunking.previous_actions: 8 rows, the whole action horizon 8"):
        guidance.checked(8, 14)


@pytest.mark.parametrize("value, words", [("-5", "expected a value >= 0, got '-5'"),
                                          ("nan", "expected a finite number, got 'nan'")])
def test_serve_refuses_a_bad_max_frame_mb_while_parsing(capsys, value, words):
    from pointvla_jax.cli import serve

    with pytest.raises(SystemExit) as exit_info:
        serve.parse_args(["--checkpoint", "EXPORT", "--max_frame_mb", value])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err == f"python -m pointvla_jax.serve: error: argument --max_frame_mb: {words} (--help lists the flags)\n"


def test_latency_report_names_a_bad_run_in_one_line(tmp_path, capsys):
    from pointvla_jax.eval import latency

    (tmp_path / "bad.json").write_text("{")
    for run, words in ((str(tmp_path / "missing"), "no sim.json and no delay_*/sim.json"),
                       (str(tmp_path / "bad.json"), "not an eval.py sim.json (not JSON")):
        with pytest.raises(SystemExit) as exit_info:
            latency.main([run, "--output_dir", str(tmp_path / "out")])
        assert exit_info.value.code == 1
        err = capsys.readouterr().err
        assert err.startswith("python -m pointvla_jax.eval.latency: ") and words in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
