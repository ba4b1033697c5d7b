"""The command-line mains called in this process: their refusals before any work, and the dispatch of `pointvla-data`.

The e2e tests run the same mains as users do, in subprocesses (test_configs, test_serve, test_training, ...); these
keep the mains in the fast tier (`-m "not e2e"`, docs/development.md#test-tiers). The compilation cache is off
(POINTVLA_JAX_CACHE_DIR=off) so that no main changes this process's JAX config, and the logging settings a main
makes are put back after it.
"""

import importlib
import logging
import os
import sys

import pytest
from absl import flags
from absl import logging as absl_logging

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")  # ml_collections' loader
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = os.path.join(REPO, "configs", "tiny.py")
MAIN_FLAGS: dict[str, dict[str, flags.Flag]] = {}  # module → the absl flags its import defined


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
