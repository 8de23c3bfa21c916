"""Shared fixtures and helpers: a small synthetic structured scene with exact normals (no simulator
needed), an exported small model, and the CLI run in-process."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass

import numpy as np
import pytest
from typer.testing import CliRunner

from snowlo.runtime.config import ModelConfig
from snowlo.runtime.geometry import prepare_frame
from snowlo.sim.synthetic import scene_points, se3  # noqa: F401  (re-exported to the tests)


def pair_frames(cfg: ModelConfig, motion: np.ndarray, seed: int = 0):
    """(source, target) prepared frames of the scene; source = scene seen after ``motion``.

    ``motion`` maps source coordinates into target coordinates (what the network estimates).
    """
    rng = np.random.default_rng(seed)
    n = cfg.points_per_level[0]
    tgt_xyz, tgt_n = scene_points(n, rng)
    src_world, src_n_world = scene_points(n, rng)
    inv = np.linalg.inv(motion)
    src_xyz = src_world @ inv[:3, :3].T + inv[:3, 3]
    src_n = src_n_world @ inv[:3, :3].T
    intensity = lambda: rng.uniform(0.05, 1.0, n)  # noqa: E731
    return (
        prepare_frame(src_xyz, src_n, intensity(), cfg),
        prepare_frame(tgt_xyz, tgt_n, intensity(), cfg),
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def small_cfg() -> ModelConfig:
    return ModelConfig.small()


@pytest.fixture(scope="session")
def exported_small(tmp_path_factory):
    """(checkpoint, model directory) of a small configuration with lively (non-trivial) scene flow."""
    import torch

    from snowlo.export import export_model
    from snowlo.model import SnowLO, save_checkpoint

    root = tmp_path_factory.mktemp("exported_small")
    torch.manual_seed(0)
    model = SnowLO(ModelConfig.small())
    with torch.no_grad():  # the initial flow outputs are near zero; scale them so poses really move
        for head in model.flow_heads:
            head.to_flow.weight.mul_(30.0)
        # and weights decayed to denormals, as in the shipped checkpoint's dead attention: every test
        # of this model (parity included) then runs the graphs with them exported as 0
        model.encoder.ppwp.mpwp.w_q2.weight.fill_(2.8e-37)
        model.flow_heads[0].to_flow.weight[0, 0] = 1e-33
    ckpt = save_checkpoint(model, root / "small.pt")
    return ckpt, export_model(ckpt, root / "model")


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str) -> CliResult:
    """``snowlo ARGS`` in-process through typer's CliRunner: the same app, exit codes and output as the
    console script (tests/test_cli.py runs the real script once), without a new interpreter each time.
    An exception that escapes is a bug, and is raised here with its traceback."""
    from snowlo.cli.main import app

    result = CliRunner().invoke(app, list(args))
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return CliResult(result.exit_code, result.stdout, result.stderr)


@pytest.fixture
def model_copy(exported_small, tmp_path):
    """A copy of the small export that a test may edit."""
    copy = tmp_path / "model"
    shutil.copytree(exported_small[1], copy)
    return copy


def edit_manifest(model_dir, edit) -> None:
    """Apply ``edit`` to the manifest.json of ``model_dir`` (a copy) and write it back."""
    path = model_dir / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))
