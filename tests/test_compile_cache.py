"""The persistent compilation cache the `mobody` command turns on (`mobody.compile_cache`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from mobody import compile_cache

PROGRAM = """
import json, sys
import jax, jax.numpy as jnp
hits = []
def listen(event, **kwargs):
    if event.endswith("cache_hits"):
        hits.append(event)
jax.monitoring.register_event_listener(listen)
from mobody.cli import main
main(["version"])  # the command turns the cache on before anything compiles
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # cache even this small program
f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum())
value = float(f(jnp.arange(64.0).reshape(8, 8) / 64))
print(json.dumps({"dir": jax.config.jax_compilation_cache_dir, "hits": len(hits), "value": value}))
"""


def _run(env: dict) -> dict:
    command = [sys.executable, "-c", PROGRAM]
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_what_the_first_compiled(tmp_path):
    env = dict(os.environ, **{compile_cache.ENV: str(tmp_path / "cache")})
    first, second = _run(env), _run(env)
    directory = Path(first["dir"])
    assert directory.parent == tmp_path / "cache" and directory.name == compile_cache.machine_key()
    assert any(p.name.endswith("-cache") for p in directory.iterdir())
    assert first["hits"] == 0 and second["hits"] >= 1
    assert first["value"] == second["value"]
    for entry in directory.glob("*-cache"):  # as a kill mid-write leaves them: compiled again
        entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])
    assert _run(env)["value"] == first["value"]


def test_off_leaves_jax_without_a_cache(tmp_path):
    off = _run(dict(os.environ, **{compile_cache.ENV: "off"}))
    assert off["dir"] is None and off["hits"] == 0


def test_an_unwritable_place_turns_the_cache_off_instead_of_failing(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    result = _run(dict(os.environ, **{compile_cache.ENV: str(blocker / "cache")}))
    assert result["dir"] is None and blocker.read_text() == "not a directory"


def test_the_default_place_is_outside_the_data_store(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("MOBODY_DATA", str(tmp_path / "store"))
    assert compile_cache.cache_dir() == tmp_path / "xdg" / "mobody-compile" / compile_cache.machine_key()
    assert not (tmp_path / "xdg").exists()  # nothing is made until JAX compiles
    for off in ("off", "0", "none", ""):
        monkeypatch.setenv(compile_cache.ENV, off)
        assert compile_cache.cache_dir() is None
