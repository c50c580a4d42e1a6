"""The main job end to end, shortened: it writes the library, the pictures and the metrics."""

import json

from lerobot_sfm.cli import main
from lerobot_sfm.demo import DemoConfig, run, table
from lerobot_sfm.library import load_library


def test_demo_writes_library_pictures_and_table(tmp_path):
    out = tmp_path / "demo"
    cfg = DemoConfig(shapes=("CShape", "Sine"), steps=5, samples=3, dim=32, depth=1)
    result = run(out, cfg, progress=False)
    text = table(result)
    assert "| constant velocity |" in text and "| sfm, medoid of 3 |" in text
    for name in ("library.png", "decomposition.png", "forecasts.png", "losses.png", "metrics.json"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["guidance"] in cfg.guidance_grid and metrics["test_windows"] == len(range(0, 81, 4)) * 2
    lib = load_library(out / "library")
    assert lib.atoms.shape == (32, 2, 8) and lib.frame == "displacement" and lib.usage is not None


def test_demo_bad_option_is_a_clear_error(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--steps", "0"]) == 2
    assert "steps must be >= 1" in capsys.readouterr().err
