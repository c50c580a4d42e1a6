"""B4 (LeRobot/RLDS windows) and B5 (unconditional generation) smoke runs, the JSD histogram, ``sfm plot``."""

import importlib.metadata
import importlib.util
import json
import math
import os
import platform
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import pytest
import torch

from lerobot_sfm import viz
from lerobot_sfm.cli import main as sfm
from lerobot_sfm.library import PrimitiveLibrary
from lerobot_sfm.metrics import histogram_edges, jsd, occupancy_histogram
from lerobot_sfm.primitives import PrimitiveDictionary

REPO = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
B4_METHODS = {"constant velocity", "sfm", "dense"}


def script(name: str):
    """A benchmark script as a module, to run its ``main`` in this process (no interpreter start)."""
    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(REPO / "scripts"))  # for its sibling imports, as when run as a script
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.pop(0)
    return module


def assert_records_its_environment(protocol: dict) -> None:
    """A results.json protocol names the installed torch and Python and the checkout's commit."""
    packages = protocol["packages"]
    assert packages["torch"] == importlib.metadata.version("torch")
    assert packages["python"] == platform.python_version()
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True)
    assert packages["commit"].removesuffix("+changes") == head.stdout.strip()


def run_script(name: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, str(REPO / "scripts" / f"{name}.py"), *args]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


def finite(row: dict, keys) -> bool:
    return all(isinstance(row[k], float) and math.isfinite(row[k]) for k in keys)


def test_b4_smoke_so101_state(shared_data, tmp_path):
    out = tmp_path / "b4"
    root = shared_data / "lerobot_v3_so101"
    proc = run_script(
        "bench_lerobot_windows", "--root", str(root), "--out", str(out), "--smoke", "--save-forecasts"
    )
    result = json.loads((out / "results.json").read_text())
    p = result["protocol"]
    assert_records_its_environment(p)
    assert p["benchmark"] == "B4" and p["smoke"] and p["obs"] == 8 and p["pred"] == 12 and p["stride"] == 20
    episodes = p["episodes"]
    assert all(episodes[s] for s in ("train", "val", "test")), "4 episodes still give a test episode"
    assert not set(episodes["train"]) & (set(episodes["val"]) | set(episodes["test"])), "split by episode"
    assert p["windows"]["test"] > 0 and p["source"]["channels"] == list(range(6))
    rows = {r["method"]: r for r in result["results"]}
    assert set(rows) == B4_METHODS
    for r in rows.values():
        assert finite(r, ("ade", "fde", "fde_ade", "min_ade", "min_fde", "min_fde_ade")), r
    cv = rows["constant velocity"]
    assert cv["min_ade"] == cv["ade"], "a deterministic method's best-of-K is its one forecast"
    md = (out / "results.md").read_text()
    assert md.strip() in proc.stdout and all(f"| {m} |" in md for m in B4_METHODS)
    assert (out / "forecasts.png").read_bytes()[:8] == PNG
    saved = viz.load_saved(out / "forecasts.npz")
    assert saved["kind"] == "forecasts" and saved["observed"].shape[1:] == (6, 8)
    assert saved["predictions"]["sfm (20 samples)"].shape == (p["windows"]["test"], 20, 6, 12)
    assert saved["info"]["names"][0] == "shoulder_pan.pos"


def test_b4_rlds_bridge_runs_through_the_same_script(shared_data, tmp_path):
    b4 = script("bench_lerobot_windows")
    argv = ["--rlds", str(shared_data / "bridge_debug"), "--obs", "4", "--pred", "6", "--smoke"]
    before = torch.get_num_threads()
    try:  # main() sets the thread count: one thread, as on CI, then this process's count back
        result = b4.main([*argv, "--out", str(tmp_path), "--methods", "constant velocity", "sfm"])
        with pytest.raises(SystemExit, match="lower --obs/--pred"):  # 10-step episodes, 20-step windows
            b4.main([*argv[:2], "--smoke", "--out", str(tmp_path / "no")])
    finally:
        torch.set_num_threads(before)
    p = result["protocol"]
    assert p["source"]["splits"] == ["train", "val"] and p["source"]["channels"] == [0, 1, 2]  # xyz
    assert p["windows"] == {"train": 40, "val": 5, "test": 5}  # 50 episodes of 10 steps, one window each
    assert all(finite(r, ("ade", "min_fde")) for r in result["results"])
    assert "ADE (m)" in result["table"]


def test_b5_smoke_lasa_jsd_at_three_fractions(tmp_path):
    out = tmp_path / "b5"
    proc = run_script("bench_unconditional", "--out", str(out), "--smoke", "--save-forecasts")
    result = json.loads((out / "results.json").read_text())
    p = result["protocol"]
    assert_records_its_environment(p)
    assert p["benchmark"] == "B5" and p["fractions"] == [0.05, 0.1, 0.2] and p["trajectories"] == 21
    rows = {r["method"]: r for r in result["results"]}
    methods = [f"{m} ({f})" for m in ("sfm", "dense") for f in ("displacement", "absolute")]
    recons = [f"sfm ({f}), reconstructions" for f in ("displacement", "absolute")]
    assert set(rows) == {*methods, *recons, "real subsample"}
    assert all(rows[r]["train_s"] is None for r in recons)  # no model of their own
    for r in rows.values():
        assert set(r["jsd"]) == {"0.05", "0.1", "0.2"}
        assert all(0.0 <= v <= math.log(2) + 1e-9 for v in r["jsd"].values()), r
    assert result["table"].strip() in proc.stdout
    assert (out / "generated.png").read_bytes()[:8] == PNG
    saved = viz.load_saved(out / "generated.npz")
    assert saved["kind"] == "generation" and len(saved["real"]) == 21
    assert [len(saved["generated"][m]) for m in methods] == [4] * 4  # 20 % of 21
    assert all(t.shape == (2, 100) for t in saved["generated"]["sfm (displacement)"]), (
        "cropped to drawn lengths"
    )


def test_b5_sfm_variants_build_the_options_they_name():
    b5 = script("bench_unconditional")
    sizes = Namespace(smoke=True, **dict.fromkeys(sys.modules["bench_args"].MODEL_ARGS))  # none given
    drawn = Namespace(**{**vars(sizes), "flow_draws": 3, "time_shift": 3.0, "self_condition": True})
    for method in (*b5.SFM_VARIANTS, "dense"):
        plain, given = (b5.build(method, 2, 20, "goal", a).config for a in (sizes, drawn))
        assert (plain.flow_draws, plain.time_shift, plain.self_condition) == (1, 1.0, False)
        assert (given.flow_draws, given.time_shift, given.self_condition) == (3, 3.0, True), (
            "--flow-draws, --time-shift and --self-condition reach every method"
        )
    for method, options in b5.SFM_VARIANTS.items():
        model = b5.build(method, 2, 20, "displacement", sizes)
        assert model.config.placement == options.get("placement", "encoder"), method
        assert model.config.energy.start == 20.0, "displacement: step 0 (the start) weighs the length"
        assert b5.build(method, 2, 20, "absolute", sizes).config.energy.start == 1.0
        assert b5.build(method, 2, 20, "goal", sizes).config.energy.start == 20.0, "goal: step 0 the end"
        assert model.config.time_tokens == options.get("time_tokens", False), method
        assert model.config.residual == options.get("residual", False), method
        assert model.config.detach_target == options.get("detach_target", False), method
        assert model.config.flow_output == options.get("flow_output", "velocity"), method
        assert (model.residual is not None) == model.config.residual, method


def test_b5_decode_continuity_and_sample_steps_add_rows_from_the_same_training(tmp_path):
    b5 = script("bench_unconditional")
    argv = ["--out", str(tmp_path), "--smoke", "--methods", "sfm-tiling", "dense", "--frames", "goal"]
    rows = {r["method"]: r for r in b5.main([*argv, "--decode-continuity", "0", "4"])["results"]}
    plain, smooth = rows["sfm-tiling (goal)"], rows["sfm-tiling (goal), continuity 4"]
    assert smooth["train_s"] == plain["train_s"], "one training, two ways of choosing its chains"
    assert smooth["jsd"] != plain["jsd"], "the continuity changes the generated chains"
    assert not any(name.startswith("dense") and "continuity" in name for name in rows), "tiling only"
    assert {"dense (goal)", "sfm-tiling (goal), reconstructions"} <= set(rows)

    stepped = {r["method"]: r for r in b5.main([*argv, "--sample-steps", "2", "10"])["results"]}
    for name in ("sfm-tiling (goal)", "dense (goal)"):  # 2 is the smoke models' own sample_steps
        assert stepped[f"{name}, 2 steps"]["jsd"] == rows[name]["jsd"], name
        assert stepped[f"{name}, 10 steps"]["train_s"] == stepped[f"{name}, 2 steps"]["train_s"]
    # the smoke's barely trained tiling lands on the same chains either way; the coordinates move
    assert stepped["dense (goal), 10 steps"]["jsd"] != rows["dense (goal)"]["jsd"]

    warm = {r["method"]: r for r in b5.main([*argv, "--temperature", "1", "0"])["results"]}
    for name in ("sfm-tiling (goal)", "dense (goal)"):  # 1 is the models' own
        assert warm[f"{name}, temperature 1"]["jsd"] == rows[name]["jsd"], name
    assert warm["dense (goal), temperature 0"]["jsd"] != rows["dense (goal)"]["jsd"]

    snapped = {r["method"]: r for r in b5.main([*argv, "--decode-each-step"])["results"]}
    assert snapped["sfm-tiling (goal)"]["jsd"] == rows["sfm-tiling (goal)"]["jsd"], "the plain row as before"
    each = snapped["sfm-tiling (goal), chain at each step"]
    assert each["train_s"] == snapped["sfm-tiling (goal)"]["train_s"], "from the same training"
    assert not any(name.startswith("dense") and "each step" in name for name in snapped), "tiling only"

    priced = {r["method"]: r for r in b5.main([*argv, "--decode-bigram", "0", "3"])["results"]}
    assert priced["sfm-tiling (goal)"]["jsd"] == rows["sfm-tiling (goal)"]["jsd"], "the plain row as before"
    prior = priced["sfm-tiling (goal), bigram prior 3"]
    assert prior["train_s"] == priced["sfm-tiling (goal)"]["train_s"], "from the same training"
    assert prior["jsd"] != rows["sfm-tiling (goal)"]["jsd"], "the prior changes the generated chains"
    assert not any(name.startswith("dense") and "bigram" in name for name in priced), "tiling only"

    sequenced = {r["method"]: r for r in b5.main([*argv, "--sequence-flow", "3", "5"])["results"]}
    assert sequenced["sfm-tiling (goal)"]["jsd"] == rows["sfm-tiling (goal)"]["jsd"], (
        "the plain row as before"
    )
    for steps in (3, 5):
        row = sequenced[f"sfm-tiling (goal), sequence flow ({steps} training steps)"]
        assert row["train_s"] > sequenced["sfm-tiling (goal)"]["train_s"], "the second stage's time added"
        assert all(0 <= v <= math.log(2) for v in row["jsd"].values())
    assert not any(name.startswith("dense") and "sequence" in name for name in sequenced), "tiling only"

    conditioned = b5.main([*argv, "--self-condition"])
    for name, config in conditioned["protocol"]["models"].items():
        assert config["self_condition"], f"--self-condition reaches {name}"


@pytest.mark.parametrize("name", ["displacement", "absolute", "goal"])
def test_b5_frames_round_trip_trajectories_of_different_lengths(name):
    b5 = script("bench_unconditional")
    x = torch.randn(3, 2, 12).cumsum(-1) + torch.tensor([30.0, -10.0])[:, None]
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[1, 8:] = False
    x = x * valid[:, None]
    frame = b5.Frame(name, x, valid)
    y = frame.to_model(x, valid)
    back = frame.to_physical(y, valid.sum(-1))
    torch.testing.assert_close(back * valid[:, None], x, rtol=1e-5, atol=1e-4)
    if name == "goal":  # step 0 holds each path's end, in the start's units
        torch.testing.assert_close(y[1, :, 0], (x[1, :, 7] - frame.mean) / frame.scales[0])


def test_jsd_histogram_known_answers():
    torch.manual_seed(0)
    a = torch.rand(5, 2, 30)  # positions in [0, 1]
    b = a + 10.0  # the same shapes far away: no cell in common
    valid = torch.ones(5, 30, dtype=torch.bool)
    edges = histogram_edges(a, valid, bins=8)
    assert len(edges) == 3, "x, y and speed"
    p = occupancy_histogram(a, valid, edges)
    assert p.numel() == 8**3 and float(p.sum()) == pytest.approx(1.0)
    assert jsd(p, occupancy_histogram(a.clone(), valid, edges)) == pytest.approx(0.0, abs=1e-12)
    both = torch.cat([a, b])
    edges = histogram_edges(both, torch.ones(10, 30, dtype=torch.bool), bins=8)
    disjoint = jsd(occupancy_histogram(a, valid, edges), occupancy_histogram(b, valid, edges))
    assert disjoint == pytest.approx(math.log(2)), "natural log: disjoint histograms give ln 2"
    # the script's wrapper: identical sets of different lengths give 0, outside values still count
    b5 = script("bench_unconditional")
    real = [torch.randn(2, n) for n in (12, 20, 31)]
    assert b5.histogram_jsd(real, [t.clone() for t in real], 16) == pytest.approx(0.0, abs=1e-12)
    far = b5.histogram_jsd(real, [t + 100 for t in real], 16)
    assert 0.0 < far <= math.log(2) + 1e-9


def test_sfm_plot_library_checkpoint_and_forecasts(tmp_path, capsys):
    d = PrimitiveDictionary(6, 2, 5)
    with torch.no_grad():
        d.atoms.normal_()
    lib = PrimitiveLibrary.from_dictionary(d, frame="displacement", usage=torch.arange(6.0))
    lib.save(tmp_path / "lib")
    assert sfm(["plot", str(tmp_path / "lib"), "--out", str(tmp_path / "lib.png")]) == 0
    assert (tmp_path / "lib.png").read_bytes()[:8] == PNG
    # a policy checkpoint folder: the library lives in pretrained_model/primitive_library/
    lib.save(tmp_path / "ckpt" / "pretrained_model" / "primitive_library")
    for source in (tmp_path / "ckpt", tmp_path / "ckpt" / "pretrained_model"):
        png = tmp_path / f"{source.name}.png"
        assert sfm(["plot", str(source), "--out", str(png)]) == 0 and png.read_bytes()[:8] == PNG
    # saved forecasts (2-D: paths) redrawn
    obs, fut = torch.randn(3, 2, 8), torch.randn(3, 2, 12)
    npz = viz.save_forecasts(
        tmp_path / "f.npz", obs, fut, {"cv": fut.clone(), "sfm": torch.randn(3, 5, 2, 12)}
    )
    assert sfm(["plot", str(npz), "--out", str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").read_bytes()[:8] == PNG
    # some of the saved sets, renamed; a name the file does not hold says which it does
    one = ["plot", str(npz), "--out", str(tmp_path / "one.png"), "--methods", "sfm", "--labels", "ours"]
    assert sfm(one) == 0 and (tmp_path / "one.png").read_bytes()[:8] == PNG
    assert sfm(["plot", str(npz), "--methods", "dense"]) == 2
    assert "['dense'] are not in this file; it holds ['cv', 'sfm']" in capsys.readouterr().err
    assert sfm([*one[:-1], "a", "b"]) == 2
    assert "2 labels for 1 sets" in capsys.readouterr().err
    # not a forecasts file: a clear error, no traceback
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert sfm(["plot", str(tmp_path / "junk.npz")]) == 2
    assert "--save-forecasts" in capsys.readouterr().err


def test_b5_refuses_the_sequence_flow_on_trajectories_of_different_lengths(pusht_dataset, tmp_path):
    b5 = script("bench_unconditional")
    argv = ["--dataset", "pusht", "--root", str(pusht_dataset), "--smoke", "--out", str(tmp_path / "b5")]
    with pytest.raises(SystemExit, match="use it on trajectories of one length"):
        b5.main([*argv, "--methods", "sfm-tiling", "--frames", "goal", "--sequence-flow"])
    assert not (tmp_path / "b5").exists(), "refused before any training"


def test_b5_refuses_an_ema_decay_outside_zero_to_one(tmp_path, capsys):
    b5 = script("bench_unconditional")
    with pytest.raises(SystemExit):
        b5.main(["--out", str(tmp_path), "--smoke", "--ema-decay", "1.0"])
    assert "--ema-decay must be in [0, 1)" in capsys.readouterr().err
    assert not any(tmp_path.iterdir()), "refused before anything is written"


def test_b5_saved_model_reloads_and_the_flow_diagnostics_score_it_as_the_b5_script_does(tmp_path):
    b5 = script("bench_unconditional")
    out = tmp_path / "b5"
    argv = [
        "--out",
        str(out),
        "--smoke",
        "--methods",
        "sfm-tiling-endpoint",
        "--frames",
        "goal",
        "--save-models",
    ]
    bench = b5.main(argv)
    saved = out / "models" / "sfm-tiling-endpoint_goal.pt"
    model, meta = b5.load_model(saved)
    assert meta == {"method": "sfm-tiling-endpoint", "frame": "goal"}
    assert model.config.to_dict() == bench["protocol"]["models"]["sfm-tiling-endpoint (goal)"]

    diag = script("b5_flow_diagnostics").main([str(saved), "--out", str(tmp_path / "diag"), "--smoke"])
    rows = {r["flow"]: r for r in diag["rows"]}
    assert set(rows) == {"joint", "atoms", "steps", "sequence"}
    sfm = next(r for r in bench["results"] if r["method"] == "sfm-tiling-endpoint (goal)")
    assert rows["joint"]["jsd"] == sfm["jsd"], "the saved model, scored as the B5 script scored it"
    for r in rows.values():
        assert 0 <= r["recovered"] <= 1 and 0 <= r["memorised"] <= 1 and math.isfinite(r["z1_on_chain"])
        assert r["atoms_from_nearest"] >= (1 if r["memorised"] == 0 else 0), "a new chain differs somewhere"
    assert rows["atoms"]["train_s"] > 0 and rows["joint"]["train_s"] is None
    assert (tmp_path / "diag" / "results.md").read_text().startswith("| flow |")

    broken = tmp_path / "broken.pt"
    broken.write_bytes(saved.read_bytes()[:100])
    with pytest.raises(SystemExit, match="train it again with --save-models"):
        b5.load_model(broken)
