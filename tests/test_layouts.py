"""Every batch size gives every agent the reference's results: the engine's
padding rule (``min_agents_per_device``) is what makes it so, and
``experiments.layouts`` would see a size that breaks it."""

import json
import subprocess
import sys

import pytest

from cartq_jax.engine import step
from experiments import layouts
from tests._cli import ROOT, assert_one_error_line


def test_the_layouts_study_finds_every_size_identical(tmp_path):
    out = tmp_path / "layouts.json"
    argv = ["--features", "plain", "--sizes", "1", "2", "3", "9", "--episodes", "120", "--json", out]
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.layouts", *map(str, argv)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    measured = json.loads(out.read_text())
    plain = measured["sets"]["plain"]
    assert measured["identical"] and plain["differing"] == {} and plain["sizes"] == [1, 2, 3, 9]
    assert plain["minimum"] == step.MIN_AGENTS_PER_DEVICE and plain["reference"] == "trainer.run"
    assert "plain (padded to  8): every agent identical" in proc.stdout


def test_without_the_padding_two_agents_per_device_differ(monkeypatch):
    # The anomaly the padding rule exists for: compiled for exactly two agents,
    # the chunk gives the second one other numbers. The study must see it.
    monkeypatch.setattr(step, "MIN_AGENTS_PER_DEVICE", 1)
    monkeypatch.setattr(step, "min_agents_per_device", lambda shapes: 1)
    assert layouts.check("plain", (2,), 120)["differing"] == {"2": [1]}


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--sizes", "0", "4"], "--sizes must be >= 1, got [0, 4]"),
        (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    ],
)
def test_the_layouts_study_refuses_bad_input_in_one_line(args, expected):
    assert_one_error_line("experiments.layouts", args, expected)
