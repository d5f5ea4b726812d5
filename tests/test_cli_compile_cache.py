"""The command line's persistent compilation cache (dtvsfm_jax.cli.compile_cache)."""

import os
import subprocess
import sys

import dtvsfm_jax.cli.main as cli_main
from dtvsfm_jax.cli.compile_cache import (CACHE_DIR_ENV, DISABLE_ENV, compile_cache_dir, compile_cache_disabled,
                                          configure_compile_cache)

#: A fresh process: the CLI's cache setup, then one tiny jitted function; prints the folder
#: used, that of the exported programs and how many programs came from the cache.
TINY_PROGRAM = """
import jax, jax.numpy as jnp
from jax import monitoring
from dtvsfm_jax.cli.compile_cache import configure_compile_cache
from dtvsfm_jax.program_cache import program_cache_folder
hits = []
monitoring.register_event_listener(
    lambda event, **_: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None)
print(configure_compile_cache())
print(program_cache_folder())
jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)(jnp.ones(8)).block_until_ready()
print(len(hits))
"""


def _run_tiny_program(**environment):
    env = {key: value for key, value in os.environ.items() if key not in (CACHE_DIR_ENV, DISABLE_ENV)}
    env.update(environment)
    completed = subprocess.run([sys.executable, "-c", TINY_PROGRAM], env=env, capture_output=True, text=True,
                               check=True)
    folder, exported, hits = completed.stdout.split()
    return folder, exported, int(hits)


def test_cache_folder_follows_the_environment(tmp_path, monkeypatch):
    assert compile_cache_dir({CACHE_DIR_ENV: str(tmp_path / "mine")}) == tmp_path / "mine"
    assert compile_cache_dir({"XDG_CACHE_HOME": str(tmp_path / "xdg")}) == tmp_path / "xdg" / "dtvsfm-jax" / "jax"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    home_default = tmp_path / "home" / ".cache" / "dtvsfm-jax" / "jax"
    assert compile_cache_dir({}) == home_default
    assert compile_cache_dir({CACHE_DIR_ENV: "", "XDG_CACHE_HOME": ""}) == home_default  # empty is unset


def test_option_or_environment_turns_it_off(tmp_path):
    assert compile_cache_disabled(True, {})
    for word in ("1", "true", "Yes", "on"):
        assert compile_cache_disabled(False, {DISABLE_ENV: word})
    for word in ("0", "", "no"):
        assert not compile_cache_disabled(False, {DISABLE_ENV: word})
    folder = tmp_path / "cache"
    assert configure_compile_cache(True, {CACHE_DIR_ENV: str(folder)}) is None
    assert configure_compile_cache(False, {CACHE_DIR_ENV: str(folder), DISABLE_ENV: "1"}) is None
    assert not folder.exists()


def test_a_folder_that_cannot_be_made_leaves_it_off_with_a_note(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert configure_compile_cache(False, {CACHE_DIR_ENV: str(blocker / "cache")}) is None
    assert "compilation cache off" in capsys.readouterr().err


def test_main_hands_the_global_option_to_the_setup(tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(cli_main, "configure_compile_cache", calls.append)
    missing = str(tmp_path / "missing.png")
    run = ["run", missing, missing, "--intrinsics", "100", "100", "32", "24"]
    assert cli_main.main(["--no-compile-cache", *run]) == 2
    assert cli_main.main(run) == 2
    assert calls == [True, False]


def test_a_second_process_loads_what_the_first_compiled(tmp_path):
    folder = tmp_path / "cache"
    used, exported, hits = _run_tiny_program(**{CACHE_DIR_ENV: str(folder)})
    assert used == str(folder) and hits == 0 and exported == str(folder / "exported")
    written = sorted(path.name for path in folder.iterdir())
    assert any(name.startswith("jit__lambda") for name in written)  # compiled in milliseconds, cached anyway
    used, exported, hits = _run_tiny_program(**{CACHE_DIR_ENV: str(folder)})
    assert hits == len(written) and sorted(path.name for path in folder.iterdir()) == written


def test_turned_off_nothing_is_written(tmp_path):
    folder = tmp_path / "cache"
    used, exported, hits = _run_tiny_program(**{CACHE_DIR_ENV: str(folder), DISABLE_ENV: "1"})
    assert used == "None" and exported == "None" and hits == 0 and not folder.exists()
