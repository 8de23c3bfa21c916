"""The ``snowlo`` CLI on real files: in-process (typer's CliRunner), and the installed console script once."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from snowlo.model import ModelConfig, SnowLO, save_checkpoint

from .conftest import run_cli as run

SNOWLO = str(Path(sys.executable).with_name("snowlo"))


def run_script(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    """The installed console script, as a user runs it."""
    return subprocess.run([SNOWLO, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def exported(exported_small, tmp_path):
    ckpt, model_dir = exported_small
    torch.manual_seed(1)
    other = save_checkpoint(SnowLO(ModelConfig.small()), tmp_path / "b.pt")
    return ckpt, other, model_dir


def test_console_script_help_and_info():
    out = run_script("--help")
    assert out.returncode == 0
    for command in ("export", "parity", "info", "bench"):
        assert command in out.stdout
    info = run_script("info")
    assert info.returncode == 0
    assert "onnxruntime" in info.stdout and "points_per_level" in info.stdout and "(8192, 2048, 512, 128)" in info.stdout


def test_the_command_runs_on_jemalloc_where_installed_and_gives_its_children_the_users_environment(tmp_path):
    from snowlo.launcher import jemalloc_path

    if jemalloc_path() is None:
        pytest.skip("no jemalloc on this machine (scripts/setup.sh installs it with apt)")
    env = {**os.environ, "MALLOC_CONF": "narenas:2"}
    env.pop("LD_PRELOAD", None)
    for allocator, says in (("jemalloc", "jemalloc (decay off)"), ("system", "system (glibc)")):
        info = subprocess.run([SNOWLO, "info"], capture_output=True, text=True, timeout=120, env={**env, "SNOWLO_ALLOCATOR": allocator})
        assert info.returncode == 0 and says in info.stdout, info.stdout[-400:]
    # the restart's environment, and the one its children get back (snowlo bench's subprocesses, Ray's workers)
    from snowlo.launcher import _RESTARTED, _restore, restart_environment

    for user in ({"MALLOC_CONF": "narenas:2", "PATH": "/bin"}, {"LD_PRELOAD": "libfoo.so", "PATH": "/bin"}):
        restart = restart_environment(dict(user), jemalloc_path())
        assert restart["LD_PRELOAD"].startswith(jemalloc_path()) and restart["MALLOC_CONF"] == user.get("MALLOC_CONF", "dirty_decay_ms:-1,muzzy_decay_ms:-1")
        _restore(json.loads(restart[_RESTARTED]), restart)
        assert restart == user


def test_output_into_a_pipe_whose_reader_goes_away_stops_quietly():
    # snowlo bench --help | head -40: the reader closes after 40 of the ~45 lines, and the rest fails to be
    # written; no "error: [Errno 32] Broken pipe" line, no traceback, exit 1 (click's rule)
    read_end, write_end = os.pipe()
    child = subprocess.Popen([SNOWLO, "bench", "--help"], stdout=write_end, stderr=subprocess.PIPE)
    os.close(write_end)
    seen = b""
    while seen.count(b"\n") < 40 and (chunk := os.read(read_end, 4096)):
        seen += chunk
    os.close(read_end)
    _, stderr = child.communicate(timeout=120)
    assert stderr == b"" and child.returncode in (0, 1)  # 0: it wrote everything before the reader went


def test_parity_exit_codes_and_json(exported, tmp_path):
    ckpt, other, model_dir = exported
    report_file = tmp_path / "parity.json"
    good = run("parity", str(ckpt), str(model_dir), "--frames", "2", "--json", str(report_file))
    assert good.returncode == 0, good.stdout + good.stderr
    assert "PARITY OK" in good.stdout and "flow_head0.scene_flow" in good.stdout
    report = json.loads(report_file.read_text())
    assert report["ok"] is True and len(report["poses"]) == 5
    again = run("parity", str(ckpt), str(model_dir), "--frames", "2", "--json", str(report_file))
    assert again.returncode == 2 and "already exists" in again.stderr
    bad = run("parity", str(other), str(model_dir), "--frames", "2")
    assert bad.returncode == 1 and "PARITY FAILED" in bad.stdout


def test_unusable_input_exits_2_without_traceback(exported, tmp_path):
    ckpt, _, model_dir = exported
    junk = tmp_path / "junk.pt"
    junk.write_text("hello")
    out = run("export", str(junk), str(tmp_path / "out"))
    assert out.returncode == 2
    assert "junk.pt: not a snowlo checkpoint" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "out").exists()
    tampered = tmp_path / "tampered"
    shutil.copytree(model_dir, tampered)
    with open(tampered / "encoder.onnx", "ab") as f:
        f.write(b"\0")
    out = run("parity", str(ckpt), str(tampered), "--frames", "2")
    assert out.returncode == 2 and "encoder.onnx: sha256" in out.stderr and "Traceback" not in out.stderr
    debug = run_script("--debug", "parity", str(ckpt), str(tampered), "--frames", "2")
    assert debug.returncode != 0 and "Traceback" in debug.stderr


def test_the_command_reference_is_the_apps_own_help():
    from snowlo.cli.reference import reference

    text = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
    assert text == reference(), "docs/cli.md is out of step with the commands: python -m snowlo.cli.reference > docs/cli.md"
    for command in ("run", "export", "parity", "train", "bench stages", "bench points"):
        assert f"## snowlo {command}\n" in text
    assert "| `--no-refine` |" not in text and "| `--refine / --no-refine` | --refine |" in text  # a switch as --help shows it
