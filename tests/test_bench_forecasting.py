"""The dense flow-matching ablation, Forecaster(method="dense"), and smoke runs of B2, B3 and B6.

The benchmark scripts are run end to end with ``--smoke`` (tiny models, 3 training steps, 4 windows
per scene): what is checked is that every method gets a finite row in ``results.json`` and in the
Markdown table, not the numbers themselves (those come from the full runs).
"""

import argparse
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_bench_generation import assert_records_its_environment, script

from lerobot_sfm.augment import with_symmetries
from lerobot_sfm.dense import DenseFlowConfig, DenseFlowModel
from lerobot_sfm.forecast import (
    PACE_FLOOR,
    Forecaster,
    NearestFutures,
    cluster_means,
    first_distinct,
    kmeans,
    representative_samples,
)
from lerobot_sfm.frames import rotate_plane
from lerobot_sfm.train import loss_rise

REPO = Path(__file__).resolve().parents[1]
C, L, OBS = 2, 20, 8


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread (the scripts default to one too): these tests share a small machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny(cond_dim: int = C * OBS, **kw) -> DenseFlowModel:
    return DenseFlowModel(DenseFlowConfig(C, L, cond_dim, dim=16, depth=1, heads=2, context_hidden=16, **kw))


def curves(n: int, seed: int = 0) -> torch.Tensor:
    """``(n, 2, 20)`` smooth arcs with random heading, speed and turn rate (physical windows)."""
    g = torch.Generator().manual_seed(seed)
    heading, speed, turn = (
        torch.rand(n, 1, generator=g) * 6.28,
        0.2 + torch.rand(n, 1, generator=g),
        0.3 * (torch.rand(n, 1, generator=g) - 0.5),
    )
    angle = heading + turn * torch.arange(L)
    steps = speed[..., None] * torch.stack([angle.cos(), angle.sin()], 1)
    return steps.cumsum(-1)


# --------------------------------------------------------------------------------------------- DenseFlowModel
def test_dense_loss_is_finite_and_trains_every_part():
    torch.manual_seed(0)
    model = tiny()
    x, cond = torch.randn(6, C, L), torch.randn(6, C * OBS)
    valid = torch.ones(6, L, dtype=torch.bool)
    valid[:, 0] = False
    loss, parts = model.loss(x, valid, cond)
    assert loss.shape == (6,) and torch.isfinite(loss).all()
    assert set(parts) == {"flow", "endpoint"} and all(v.shape == (6,) for v in parts.values())
    loss.mean().backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(g is None or torch.isfinite(g).all() for g in grads.values())
    assert grads["velocity.head.weight"].abs().sum() > 0  # AdaLN-zero: the head learns first
    # one optimiser step later the zero-initialised gates open and the blocks get gradient too
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    opt.step()
    opt.zero_grad()
    model.loss(x, valid, cond)[0].mean().backward()
    assert model.velocity.step_in.weight.grad.abs().sum() > 0


def test_dense_loss_ignores_invalid_steps():
    torch.manual_seed(0)
    model = tiny(cond_dim=0)
    x = torch.randn(3, C, L)
    valid = torch.ones(3, L, dtype=torch.bool)
    valid[:, -5:] = False
    y = x.clone()
    y[..., -5:] = 100.0
    torch.manual_seed(1)
    a, _ = model.loss(x, valid)
    torch.manual_seed(1)
    b, _ = model.loss(y, valid)
    assert torch.allclose(a, b)


def test_dense_generate_shapes_and_valid_length():
    torch.manual_seed(0)
    model = tiny().eval()
    cond = torch.randn(3, C * OBS)
    out = model.generate(cond, 4, steps=2)
    assert out.shape == (3, 4, C, L) and torch.isfinite(out).all()
    assert tiny(cond_dim=0).generate(None, 5, batch_size=2, steps=1).shape == (2, 5, C, L)
    short = model.generate(cond, 2, steps=2, valid_len=torch.full((6,), 12.0))
    assert (short[..., 12:] == 0).all()
    heun = model.generate(cond, 2, steps=2, sampler="heun", guidance=2.0)
    assert heun.shape == (3, 2, C, L)


def test_dense_known_prefix_is_kept_exactly():
    torch.manual_seed(0)
    model = tiny().eval()
    b, s = 3, 5
    known = torch.randn(b, C, L)
    mask = (torch.arange(L) < OBS)[None, None].expand(b, 1, -1)
    for sampler in ("euler", "heun"):
        out = model.generate(
            torch.randn(b, C * OBS), s, steps=3, sampler=sampler, known=known, known_mask=mask
        )
        assert torch.equal(out[..., :OBS], known[:, None, :, :OBS].expand(-1, s, -1, -1))
        assert not torch.equal(out[..., OBS:], known[:, None, :, OBS:].expand(-1, s, -1, -1))


def test_dense_bad_inputs_raise_value_errors():
    model = tiny()
    with pytest.raises(ValueError, match="coordinates"):
        model.loss(torch.randn(2, 3, L))
    with pytest.raises(ValueError, match="steps"):
        model.loss(torch.randn(2, C, L - 1))
    with pytest.raises(ValueError, match="rank"):
        model.loss(torch.randn(C, L))
    bad = torch.randn(2, C, L)
    bad[1, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        model.loss(bad)
    with pytest.raises(ValueError, match="valid must be"):
        model.loss(torch.randn(2, C, L), torch.ones(2, L - 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="context must be"):
        model.loss(torch.randn(2, C, L), cond=torch.randn(2, 5))
    with pytest.raises(ValueError, match="unconditional"):
        tiny(cond_dim=0).loss(torch.randn(2, C, L), cond=torch.randn(2, 4))
    cond = torch.randn(2, C * OBS)
    with pytest.raises(ValueError, match="noise must be"):
        model.generate(cond, 3, noise=torch.zeros(2, C, L))
    with pytest.raises(ValueError, match="known must be"):
        model.generate(
            cond, 1, known=torch.zeros(2, C, L - 1), known_mask=torch.ones(2, 1, L, dtype=torch.bool)
        )
    with pytest.raises(ValueError, match="both or neither"):
        model.generate(cond, 1, known=torch.zeros(2, C, L))
    with pytest.raises(ValueError, match="sampler"):
        DenseFlowConfig(C, L, sampler="rk4")
    with pytest.raises(ValueError, match="divisible"):
        DenseFlowConfig(C, L, dim=30, heads=4)


def test_dense_same_seed_same_result():
    outs = []
    for _ in range(2):
        torch.manual_seed(3)
        model = tiny()
        x, cond = torch.randn(4, C, L), torch.randn(4, C * OBS)
        loss, _ = model.loss(x, cond=cond)
        outs.append((loss, model.eval().generate(cond, 2, steps=2)))
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])


# --------------------------------------------------------------------------------------------- Forecaster
def dense_forecaster(**kw) -> Forecaster:
    return Forecaster(C, OBS, L - OBS, method="dense", dim=32, depth=1, heads=2, context_hidden=32, **kw)


def test_dense_forecaster_fit_lowers_the_loss_and_predicts():
    windows = curves(64)
    f = dense_forecaster(sample_steps=4)
    history = f.fit(windows, steps=100, batch_size=32, seed=0, progress=False)
    first = sum(h["loss"] for h in history[:10]) / 10
    last = sum(h["loss"] for h in history[-10:]) / 10
    assert last < 0.7 * first, (first, last)
    observed = windows[:5, :, :OBS]
    torch.manual_seed(0)
    samples = f.predict(observed, 3)
    assert samples.shape == (5, 3, C, L - OBS) and torch.isfinite(samples).all()
    a = f.predict(observed, 2, deterministic=True)
    b = f.predict(observed, 2, deterministic=True)
    assert torch.equal(a, b) and torch.equal(a[:, 0], a[:, 1])  # zero noise: every sample is the same
    assert f.predict(observed, 2, anchor_prefix=False).shape == (5, 2, C, L - OBS)


@pytest.mark.parametrize("frame", ["displacement", "position"])
def test_dense_forecaster_anchors_the_observed_prefix(frame, monkeypatch):
    windows = curves(16, seed=1)
    f = dense_forecaster(frame=frame, sample_steps=2)
    f.fit(windows, steps=2, batch_size=8, progress=False)
    seen = {}
    generate = f.model.generate

    def spy(*args, **kwargs):
        seen.update(kwargs)
        seen["out"] = generate(*args, **kwargs)
        return seen["out"]

    monkeypatch.setattr(f.model, "generate", spy)
    observed = windows[:3, :, :OBS]
    f.predict(observed, 2)
    y, _, _ = f.encode(torch.cat([observed, observed[..., -1:].expand(-1, -1, L - OBS)], -1))
    assert torch.equal(seen["out"][..., :OBS], y[:, None, :, :OBS].expand(-1, 2, -1, -1))
    assert seen["known_mask"].shape == (3, 1, L) and seen["known_mask"][..., :OBS].all()


def test_dense_forecaster_errors():
    with pytest.raises(ValueError, match="unknown method"):
        Forecaster(C, OBS, L - OBS, method="diffusion")
    with pytest.raises(ValueError, match="no primitives"):
        Forecaster(C, OBS, L - OBS, method="dense", num_atoms=16)
    f = dense_forecaster()
    with pytest.raises(ValueError, match="not fitted"):
        f.predict(curves(2)[..., :OBS])
    with pytest.raises(ValueError, match="primitive dictionary"):
        f.reconstruct(curves(2))


# --------------------------------------------------------------------------------------------- scripts
def run_script(name: str, out: Path, *extra: str, stdout: list | None = None) -> tuple[dict, str]:
    cmd = [
        sys.executable,
        str(REPO / "scripts" / name),
        "--smoke",
        "--no-progress",
        "--out",
        str(out),
        *extra,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    result = json.loads((out / "results.json").read_text())
    md = (out / "results.md").read_text()
    assert md.strip() in proc.stdout
    if stdout is not None:
        stdout.append(proc.stdout)
    assert result["protocol"]["smoke"] and result["protocol"]["samples"] == 20
    assert_records_its_environment(result["protocol"])
    for r in result["results"]:
        assert all(math.isfinite(r[k]) and r[k] >= 0 for k in ("ade", "fde", "fde_ade")), r
    for m in result["average"].values():
        assert all(math.isfinite(m[k]) for k in ("ade", "fde", "fde_ade"))
    return result, md


METHODS = {"constant velocity", "sfm", "dense"}
B2_METHODS = METHODS | {"nearest futures"}


def test_bench_eth_ucy_smoke(shared_data, tmp_path):
    result, md = run_script("bench_eth_ucy.py", tmp_path / "b2", "--root", str(shared_data / "eth_ucy"))
    scenes = ["eth", "hotel", "univ", "zara1", "zara2"]
    assert {(r["scene"], r["method"]) for r in result["results"]} == {
        (s, m) for s in scenes for m in B2_METHODS
    }
    assert all(r["test_windows"] == 4 for r in result["results"])
    for r in result["results"]:  # distinct forecasts per window: 1 for constant velocity, at most K
        assert r["distinct"] == 1.0 if r["method"] == "constant velocity" else 1.0 <= r["distinct"] <= 20.0
        assert r["spread_m"] == 0.0 if r["method"] == "constant velocity" else r["spread_m"] > 0.0
        assert r["mean_step_m"]["train"] > 0 and r["mean_step_m"]["test"] > 0
        if r["method"] == "nearest futures":  # its two settings picked on val from the 4 x 3 grid
            assert r["neighbours"] in (100, 200, 400, 800) and r["pace_floor"] in (0.2, 0.4, 0.6)
            assert len(r["val_min_ade"]) == 12 and r["train_s"] == 0.0
        if r["method"] == "sfm":  # the composition of each window's own placement, its future steps
            assert r["composition_ade"] > 0 and r["composition_fde"] > 0
    assert set(result["average"]) == B2_METHODS
    assert md.startswith("| method | eth ADE/FDE | hotel ADE/FDE |") and "average ADE/FDE | FDE/ADE |" in md
    assert all(f"| {m} |" in md for m in B2_METHODS)


def test_bench_eth_ucy_starts_the_flows_from_the_nearest_futures_with_a_time_picked_on_val(
    shared_data, tmp_path
):
    """``--from-nearest T ...``: sfm and dense sample from the lookup's forecasts, T picked on val with
    the guidance; it is a sampling setting, so another T re-scores the saved models, untrained."""
    out, root = tmp_path / "b2", ["--root", str(shared_data / "eth_ucy"), "--scenes", "eth"]
    flows = ["--methods", "sfm", "dense", "--reuse"]
    result, _ = run_script("bench_eth_ucy.py", out, *root, *flows, "--from-nearest", "0.5", "0.9")
    for r in result["results"]:
        assert r["init_time"] in (0.5, 0.9) and len(r["val_min_ade"]) == 4  # 2 guidance scales x 2 times
        assert r["from_nearest"]["neighbours"] in (100, 200, 400, 800)
        assert r["from_nearest"]["pace_floor"] in (0.2, 0.4, 0.6)
        picked = f"guidance {r['guidance']}, temperature 1.0, from the nearest futures at t={r['init_time']}"
        assert r["val_min_ade"][picked] == min(r["val_min_ade"].values())
    printed = []
    result, _ = run_script("bench_eth_ucy.py", out, *root, *flows, "--from-nearest", "0.7", stdout=printed)
    assert printed[0].count("re-scoring the model saved") == 2 and ": reused " not in printed[0]
    assert [r["init_time"] for r in result["results"]] == [0.7, 0.7]
    printed = []  # the fits read only the training windows: other validation windows re-score them too
    result, _ = run_script(
        "bench_eth_ucy.py", out, *root, *flows, "--from-nearest", "0.7", "--val-windows", "2", stdout=printed
    )
    assert printed[0].count("re-scoring the model saved") == 2 and ": reused " not in printed[0]
    assert "val 2 (for guidance)" in printed[0] and result["protocol"]["val_windows"] == 2
    for bad, says in (
        (["--from-nearest", "1"], "must be in (0, 1)"),
        (["--from-nearest", "0.5", "--pool", "40"], "--pool"),
        (["--nearest-first-step-weight", "0"], "must be in (0, 1]"),
        (["--nearest-frame-steps", "1"], f"must be in 2..{OBS}"),
    ):
        cmd = [sys.executable, str(REPO / "scripts" / "bench_eth_ucy.py"), "--smoke", "--out", str(out), *bad]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
        assert proc.returncode == 2 and says in proc.stderr, proc.stderr


def test_pictures_and_compositions_draw_the_lookup_as_a_bench_row_picked_it(shared_data, tmp_path):
    """``--nearest-row``: compose_nearest_eth_ucy.py and plot_b2_forecasts.py build the lookup of a
    saved ``nearest futures`` row (its setting, k-means start and training images), so the composed
    script scores the row's own test windows to the digit; another method's or scene's row is refused."""
    out, root = tmp_path / "b2", ["--root", str(shared_data / "eth_ucy"), "--scenes", "eth"]
    lookup = [
        "--nearest-neighbours",
        "40",
        "--nearest-first-step-weight",
        "0.3",
        "--nearest-frame-steps",
        "5",
    ]
    lookup += ["--nearest-init", "first", "--symmetries", "mirror"]  # a grid of one setting, none the default
    result, _ = run_script("bench_eth_ucy.py", out, *root, "--methods", "nearest futures", "sfm", *lookup)
    row = {r["method"]: r for r in result["results"]}["nearest futures"]
    assert (row["neighbours"], row["first_step_weight"], row["frame_steps"]) == (40, 0.3, 5)
    row_file, model = out / "rows" / "eth__nearest_futures.json", out / "models" / "eth__sfm.pt"
    compose = [sys.executable, str(REPO / "scripts" / "compose_nearest_eth_ucy.py"), "--scene", "eth"]
    compose += [*root[:2], "--windows", str(row["test_windows"]), "--model", str(model)]

    def composed(*flags: str) -> dict:
        proc = subprocess.run(
            [*compose, *flags, "--out", str(tmp_path / "c.json")],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=REPO,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        return json.loads((tmp_path / "c.json").read_text())

    as_row = composed("--nearest-row", str(row_file))
    assert as_row["rows"][0]["forecasts"] == "nearest futures" and as_row["init"] == "first"
    assert (as_row["neighbours"], as_row["first_step_weight"], as_row["frame_steps"]) == (40, 0.3, 5)
    assert math.isclose(as_row["rows"][0]["ade"], row["ade"], rel_tol=1e-5), (as_row["rows"], row)
    assert math.isclose(as_row["rows"][0]["fde"], row["fde"], rel_tol=1e-5)
    plain = composed("--neighbours", "40")  # the same neighbours without the rest of the row: another score
    assert not math.isclose(plain["rows"][0]["ade"], row["ade"], rel_tol=1e-5)
    plot = [sys.executable, str(REPO / "scripts" / "plot_b2_forecasts.py"), str(model), "--scene", "eth"]
    plot += [*root[:2], "--panels", "2", "--spread", "--out", str(tmp_path / "draws.png")]
    proc = subprocess.run(
        [*plot, "--nearest-row", str(row_file), "--init-time", "0.9"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "nearest futures: minADE" in proc.stdout and (tmp_path / "draws.png").stat().st_size > 0
    hotel = tmp_path / "hotel.json"  # the row's training windows are ETH's: HOTEL's are another set
    hotel.write_text(row_file.read_text())
    for flags, says in (
        (["--nearest-row", str(out / "rows" / "eth__sfm.json")], "is a row of sfm"),
        (["--nearest-row", str(hotel), "--scene", "hotel"], "made on other training windows"),
        (["--nearest-row", str(tmp_path / "nope.json")], "no row at"),
    ):
        proc = subprocess.run([*compose, *flags], capture_output=True, text=True, timeout=300, cwd=REPO)
        assert proc.returncode != 0 and says in proc.stderr, proc.stderr
    proc = subprocess.run(
        [*plot, "--nearest-row", str(row_file), "--nearest", "40", "0.4"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode != 0 and "pass one" in proc.stderr


def test_bench_eth_ucy_trains_every_method_on_the_windows_and_their_images(shared_data, tmp_path):
    """``--symmetries mirror reverse``: the lookup's database and the flows' training windows are the
    training windows and their three images; the saved model records it, and a row without them is
    never mixed in."""
    out, root = tmp_path / "b2", ["--root", str(shared_data / "eth_ucy"), "--scenes", "hotel"]
    args = [*root, "--methods", "nearest futures", "dense", "--reuse", "--symmetries", "mirror", "reverse"]
    result, _ = run_script("bench_eth_ucy.py", out, *args)
    for r in result["results"]:
        assert r["train_windows_with_images"] == 4 * r["train_windows"] > 0
    _, extra = Forecaster.load(out / "models" / "hotel__dense.pt")
    assert extra["training"]["cfg"]["symmetries"] == ["mirror", "reverse"]
    assert extra["training"]["windows"][0] == 4 * result["results"][1]["train_windows"]
    cmd = [sys.executable, str(REPO / "scripts" / "bench_eth_ucy.py"), "--smoke", "--no-progress"]
    cmd += ["--out", str(out), *args[:-3]]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode != 0 and "differ" in proc.stderr and "without --reuse" in proc.stderr
    proc = subprocess.run(
        [*cmd, "--symmetries", "mirror", "--neighbours", "2"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 2 and "drop --neighbours" in proc.stderr, proc.stderr


def test_bench_rows_are_reused_across_processes_and_only_with_the_same_settings(shared_data, tmp_path):
    """Scenes split over two processes, then one --reuse run assembles the table from their rows."""
    out, root = tmp_path / "b2", ["--root", str(shared_data / "eth_ucy")]
    alone = {}
    for scene in ("eth", "hotel"):
        result, _ = run_script("bench_eth_ucy.py", out, *root, "--scenes", scene, "--reuse")
        alone.update({(r["scene"], r["method"]): r for r in result["results"]})
    assert len(list((out / "rows").glob("*.json"))) == 8
    printed = []
    result, md = run_script(
        "bench_eth_ucy.py", out, *root, "--scenes", "eth", "hotel", "--reuse", stdout=printed
    )
    assert printed[0].count(": reused ") == 8 and "| method | eth ADE/FDE | hotel ADE/FDE |" in md
    assert {(r["scene"], r["method"]): r for r in result["results"]} == alone
    # a row made with other settings is never mixed in: the error names what differs
    cmd = [sys.executable, str(REPO / "scripts" / "bench_eth_ucy.py"), "--smoke", "--no-progress"]
    cmd += ["--out", str(out), *root, "--scenes", "eth", "--reuse", "--seed", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode != 0 and "seed differ" in proc.stderr and "without --reuse" in proc.stderr
    # an sfm-only option changes sfm's row, not the baselines': theirs are reused, sfm's is not
    printed = []
    baselines = ["--methods", "constant velocity", "dense"]
    run_script(
        "bench_eth_ucy.py", out, *root, "--scenes", "eth", "--reuse", "--residual", *baselines, stdout=printed
    )
    assert printed[0].count(": reused ") == 2
    # nearest futures' grid is a sampling setting: another grid computes the row again, no error
    printed = []
    nearest = ["--methods", "nearest futures", "--nearest-neighbours", "50", "--nearest-pace-floor", "0.3"]
    result, _ = run_script(
        "bench_eth_ucy.py", out, *root, "--scenes", "eth", "--reuse", *nearest, stdout=printed
    )
    assert ": reused " not in printed[0]
    assert (result["results"][0]["neighbours"], result["results"][0]["pace_floor"]) == (50, 0.3)
    for reused in (False, True):  # so is its k-means start: the first-seeded lookup is a row of its own
        printed = []
        first = [*nearest, "--nearest-init", "first"]
        run_script("bench_eth_ucy.py", out, *root, "--scenes", "eth", "--reuse", *first, stdout=printed)
        assert (": reused " in printed[0]) == reused
    # the prefix distance's step weights and the frame's last steps are grid axes too, recorded in the row
    recent = [*nearest, "--nearest-first-step-weight", "1", "0.1", "--nearest-frame-steps", str(OBS), "5"]
    printed = []
    result, _ = run_script(
        "bench_eth_ucy.py", out, *root, "--scenes", "eth", "--reuse", *recent, stdout=printed
    )
    row = result["results"][0]
    assert ": reused " not in printed[0] and len(row["val_min_ade"]) == 4
    picked = f"first step weight {row['first_step_weight']}, frame steps {row['frame_steps']}"
    assert min(row["val_min_ade"], key=row["val_min_ade"].get) == f"neighbours 50, pace floor 0.3, {picked}"
    proc = subprocess.run(
        [*cmd[:-2], "--residual", "--methods", "sfm"], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert proc.returncode != 0 and "cfg differ" in proc.stderr
    # a shared flow option changes both flows' rows and reaches their models
    proc = subprocess.run(
        [*cmd[:-2], "--time-shift", "3", "--methods", "dense"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode != 0 and "cfg differ" in proc.stderr
    bench = script("bench_eth_ucy")

    def settings(*flags):
        parser = argparse.ArgumentParser()
        bench.add_common_args(parser)
        return bench.settings(parser.parse_args(["--out", str(out), "--smoke", *flags]))

    assert "time_shift" not in settings()["net"], "rows saved before the option existed stay reusable"

    def made_by(*flags):
        parser = argparse.ArgumentParser()
        bench.add_common_args(parser)
        args = parser.parse_args(["--out", str(out), "--smoke", *flags])
        return bench.row_settings(args, bench.settings(args), "dense", None, {}, torch.zeros(1, 2, 20))

    means = made_by("--pool", "100", "--keep", "means")
    assert means["means_start"] == "distinct", "rows of means from the first draws are not reused"
    assert bench.training_settings(means) == bench.training_settings(made_by()), "nor is the model refitted"
    for method in ("sfm", "dense"):
        assert bench.build(method, 2, 8, 12, settings("--time-shift", "3")).config.time_shift == 3.0
    assert "flow_space" not in settings()["sfm"], "rows saved before the option existed stay reusable"
    sequence = bench.build("sfm", 2, 8, 12, settings("--placement", "tiling", "--flow-space", "sequence"))
    assert sequence.model.config.flow_space == "sequence" and sequence.source_rows == sequence.model.flow_rows


def test_bench_row_does_not_depend_on_the_rows_computed_before_it(shared_data, tmp_path):
    """HOTEL's sfm row is the same after ETH's sfm was trained in the same process as alone."""
    root = ["--root", str(shared_data / "eth_ucy"), "--methods", "sfm"]
    after, _ = run_script("bench_eth_ucy.py", tmp_path / "both", *root, "--scenes", "eth", "hotel")
    alone, _ = run_script("bench_eth_ucy.py", tmp_path / "alone", *root, "--scenes", "hotel")
    (row_after,) = [r for r in after["results"] if r["scene"] == "hotel"]
    (row_alone,) = alone["results"]
    assert (row_after["ade"], row_after["fde"], row_after["first_loss"]) == (
        row_alone["ade"],
        row_alone["fde"],
        row_alone["first_loss"],
    )


def test_representative_samples_cover_every_cluster_with_a_sample_of_it():
    """Three tight clusters of different sizes, three kept: one sample from each, the big cluster's
    the member nearest its centre, whatever the order; never an average, always a drawn path."""
    torch.manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    sizes = [10, 3, 1]
    points = torch.cat([c + 0.1 * torch.randn(n, 2) for c, n in zip(centres, sizes, strict=True)])
    paths = points[torch.randperm(len(points))].reshape(1, -1, 2, 1).repeat(2, 1, 1, 1)  # (B, S, C, T)
    kept = representative_samples(paths, 3)
    assert kept.shape == (2, 3, 2, 1)
    for row in kept:
        nearest = ((row[:, :, 0, None] - centres.T[None]) ** 2).sum(1).argmin(1)
        assert sorted(nearest.tolist()) == [0, 1, 2], "one from each cluster"
        assert all((paths[0] == p).all((1, 2)).any() for p in row), "each one of the samples"
    members = points[:10]
    middle = members[((members - members.mean(0)) ** 2).sum(1).argmin()]
    assert any(torch.equal(p[:, 0], middle) for p in kept[0])
    assert torch.equal(representative_samples(paths, 14), paths), "k = S keeps everything"
    with pytest.raises(ValueError, match=r"k must be in 1\.\.14"):
        representative_samples(paths, 15)


def test_cluster_means_quantise_the_draws_better_than_draws_do():
    """The centres are k-means' fixed point (each the mean of the draws nearest it), and as a
    forecast set they sit nearer fresh draws of the same distribution than k draws of it do
    (best-of-k's expected squared miss), which is what they are kept for."""
    gen = torch.Generator().manual_seed(0)
    draws = torch.randn(64, 200, 1, 1, generator=gen)  # (B, S, C, T): 64 rows of 200 draws of N(0, 1)
    means = cluster_means(draws, 4)
    assert means.shape == (64, 4, 1, 1)
    x, centres = draws.flatten(2), means.flatten(2)
    nearest = torch.cdist(x, centres).argmin(-1)  # (B, S)
    for row in range(3):
        for j in range(4):
            torch.testing.assert_close(centres[row, j], x[row][nearest[row] == j].mean(0))

    fresh = torch.randn(64, 1000, 1, generator=gen)

    def miss(forecasts: torch.Tensor) -> float:  # mean over fresh draws of the least squared miss
        return torch.cdist(fresh, forecasts.flatten(2)).pow(2).amin(-1).mean().item()

    # 4-point k-means of N(0, 1) misses by about 0.12; four draws of it by about 0.4
    assert miss(means) < 0.15 < 0.25 < miss(draws[:, :4])
    assert torch.equal(cluster_means(draws[:, :4], 4), draws[:, :4]), "k = S keeps everything"
    with pytest.raises(ValueError, match=r"k must be in 1\.\.4"):
        cluster_means(draws[:, :4], 5)


def test_cluster_means_start_from_distinct_draws():
    """A row whose first two draws are the same path: started from the first k draws, two centres
    would be the same forecast at every step; started from the first k distinct draws (the repeat
    passed over for 10.0), all k differ and end at the three clusters' means."""
    draws = torch.tensor([0.0, 0.0, 5.0, 10.0, 10.5]).view(1, 5, 1, 1)  # (B, S, C, T): 0.0 twice
    as_drawn = kmeans(draws.flatten(2), 3, iters=20, init="first")[0]
    assert as_drawn[0, 0].item() == as_drawn[0, 1].item(), "what the first three draws would start"
    means = cluster_means(draws, 3)
    assert sorted(means.flatten().tolist()) == [0.0, 5.0, 10.25]
    with pytest.raises(ValueError, match=r"seed indices must be \(B, k\) = \(1, 3\)"):
        kmeans(draws.flatten(2), 3, init=torch.tensor([[0, 2]]))


def test_kmeans_starts_from_the_first_points_or_the_farthest():
    """Two tight clusters, the first two points both in the first: ``init="first"`` starts there
    and still separates them; the farthest-point start seeds one in each; both end at the
    clusters' means."""
    points = torch.tensor([[0.0], [0.1], [0.2], [10.0], [10.2]])[None]  # (B, S, D)
    for init, seeds in (("first", [0, 1]), ("farthest", [2, 4])):  # the mean 4.1 is nearest 0.2
        centres, chosen = kmeans(points, 2, iters=20, init=init)
        assert chosen[0].tolist() == seeds
        torch.testing.assert_close(centres[0].sort(0).values, torch.tensor([[0.1], [10.1]]))
    with pytest.raises(ValueError, match="unknown init"):
        kmeans(points, 2, init="random")


def test_nearest_futures_give_back_the_futures_that_followed_the_nearest_prefixes():
    """Three futures (left, straight, right) each seen five times after one straight prefix, and
    thirty windows after a zig-zag one: the straight prefix, anywhere and in any heading, gets the
    three futures back, turned and moved with it (best of three: 0); the zig-zag's never enter."""
    t = torch.arange(L, dtype=torch.float32) - (OBS - 1)  # the anchor at 0
    straight = torch.stack([t, torch.zeros(L)])  # (C, L), one unit a step along x
    futures = [straight.clone() for _ in range(3)]
    for bend, f in zip((-0.3, 0.0, 0.3), futures, strict=True):
        f[1, OBS:] = bend * t[OBS:] ** 2 / 4
    zigzag = straight.clone()
    zigzag[1] = torch.tensor([0.0, 1.0] * (L // 2))
    zigzag[1] -= zigzag[1, OBS - 1].item()
    windows = torch.stack([f for f in futures for _ in range(5)] + [zigzag + 0.01 * k for k in range(30)])
    nf = NearestFutures(OBS, L - OBS, neighbours=15, pace_floor=0.1).fit(windows)
    turn, shift = torch.tensor([0.7]), torch.tensor([3.0, -2.0])
    moved = rotate_plane(torch.stack(futures), turn.expand(3)) + shift[:, None]
    got = nf.predict(moved[:1, :, :OBS], num_samples=3)[0]  # (3, C, T_pred)
    for truth in moved[..., OBS:]:
        assert (got - truth).norm(dim=1).mean(-1).min() < 1e-4, (
            "each future comes back, in the prefix's frame"
        )
    faster = nf.predict(2 * moved[:1, :, :OBS], num_samples=3)[0]  # twice the pace, twice the move
    torch.testing.assert_close(faster, 2 * got, atol=1e-4, rtol=0)


def test_nearest_futures_start_their_clusters_from_the_nearest_prefixes_futures():
    """``init="first"`` starts k-means at the futures of the K nearest prefixes: with no Lloyd step a
    training window's own prefix gets its own future back (a nearest-neighbour lookup), where the
    farthest-point start does not; with Lloyd steps and K = 1 both end at the neighbours' mean."""
    windows = curves(12)
    observed, future = windows[..., :OBS], windows[..., OBS:]
    first = NearestFutures(OBS, L - OBS, neighbours=4, pace_floor=0.01, iters=0, init="first").fit(windows)
    torch.testing.assert_close(first.predict(observed, num_samples=1)[:, 0], future, atol=1e-4, rtol=0)
    farthest = NearestFutures(OBS, L - OBS, neighbours=4, pace_floor=0.01, iters=0).fit(windows)
    assert (farthest.predict(observed, num_samples=1)[:, 0] - future).abs().amax() > 0.1
    first.iters = farthest.iters = 5
    torch.testing.assert_close(first.predict(observed, 1), farthest.predict(observed, 1))
    with pytest.raises(ValueError, match="unknown init"):
        NearestFutures(OBS, L - OBS, init="random")


def test_nearest_futures_of_mirrored_windows_forecast_the_turn_the_training_never_took():
    """Every training walker bends left: a prefix bending right has only left turns among its
    neighbours, until the database holds the windows' mirror images too."""
    t = torch.arange(L, dtype=torch.float32) - (OBS - 1)
    left = torch.stack([torch.stack([t, 0.02 * k * (t + OBS - 1) ** 2]) for k in range(1, 9)])
    right = left[3:4] * torch.tensor([1.0, -1.0])[:, None]
    miss = {}
    for symmetries in ((), ("mirror",)):
        nf = NearestFutures(OBS, L - OBS, neighbours=1, pace_floor=0.1)
        got = nf.fit(with_symmetries(left, symmetries)).predict(right[..., :OBS], num_samples=1)
        miss[symmetries] = float((got[:, 0] - right[..., OBS:]).norm(dim=1).mean())
    assert miss[()] > 1.0 and miss[("mirror",)] < 1e-4, miss  # the mirrored k = 4 walker is its own future


def test_nearest_futures_weigh_the_latest_steps_of_the_prefix_more():
    """Two training walkers each match a straight prefix but for one detour: the left-turner's late
    (at its second-last step), the right-turner's early (its second and third steps, by more in all).
    Every step alike, the left-turner is nearer; with the first step weighted 0.1, the right-turner."""
    t = torch.arange(L, dtype=torch.float32) - (OBS - 1)
    straight = torch.stack([t, torch.zeros(L)])
    late, early = straight.clone(), straight.clone()
    late[1, OBS - 2], early[1, 1:3] = 0.5, 0.5
    late[1, OBS:], early[1, OBS:] = t[OBS:] ** 2 / 4, -(t[OBS:] ** 2) / 4  # left, right
    bends = {}
    for weight in (1.0, 0.1):
        nf = NearestFutures(OBS, L - OBS, neighbours=1, pace_floor=0.1, first_step_weight=weight)
        bends[weight] = float(
            nf.fit(torch.stack([late, early])).predict(straight[None, :, :OBS], 1)[0, 0, 1, -1]
        )
    assert bends[1.0] > 1.0 and bends[0.1] < -1.0, bends


def test_nearest_futures_frame_a_walker_by_their_latest_steps():
    """A walker who speeds up from 0.5 to 1.5 a step, against a database of one walker at 1 a step:
    framed by the whole prefix the forecast keeps the prefix's mean pace (5.5 / 7 a step); framed by
    its last three points, the pace it walks at now (1.5)."""
    t = torch.arange(L, dtype=torch.float32)
    database = torch.stack([t, torch.zeros(L)])[None]
    steps = torch.tensor([0.5] * 5 + [1.5] * 2)  # the prefix's seven steps: five slow, two fast
    observed = torch.stack([torch.cat([torch.zeros(1), steps.cumsum(0)]), torch.zeros(OBS)])[None]
    for frame_steps, pace_now in ((None, 5.5 / 7), (3, 1.5)):
        nf = NearestFutures(OBS, L - OBS, neighbours=1, pace_floor=0.1, frame_steps=frame_steps).fit(database)
        future = torch.cat([observed[..., -1:], nf.predict(observed, 1)[:, 0]], -1)
        torch.testing.assert_close(future.diff(dim=-1).norm(dim=1), torch.full((1, L - OBS), pace_now))


def test_nearest_futures_check_their_input():
    nf = NearestFutures(OBS, L - OBS, neighbours=4)
    windows = curves(6)
    with pytest.raises(ValueError, match="not fitted"):
        nf.predict(windows[..., :OBS])
    with pytest.raises(ValueError, match=r"training windows must be \(N, C >= 2, 20\)"):
        nf.fit(windows[..., :OBS])
    bad = windows.clone()
    bad[0, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        nf.fit(bad)
    nf.fit(windows)
    with pytest.raises(ValueError, match=r"num_samples must be in 1\.\.4"):
        nf.predict(windows[..., :OBS], num_samples=5)
    with pytest.raises(ValueError, match="coordinates"):
        nf.predict(torch.zeros(1, 3, OBS))
    with pytest.raises(ValueError, match="pace_floor > 0"):
        NearestFutures(OBS, L - OBS, pace_floor=0.0)
    with pytest.raises(ValueError, match="first_step_weight <= 1"):
        NearestFutures(OBS, L - OBS, first_step_weight=0.0)
    with pytest.raises(ValueError, match=rf"frame_steps in 2\.\.{OBS}"):
        NearestFutures(OBS, L - OBS, frame_steps=1)


def test_forecaster_pool_keeps_representatives_of_its_draws():
    """``pool`` draws that many forecasts and keeps ``num_samples`` of them, each one of the draws."""
    f = dense_forecaster(sample_steps=2)
    windows = curves(16)
    f.fit(windows, steps=5, batch_size=8, seed=0, progress=False)
    observed = windows[:3, :, :OBS]
    torch.manual_seed(1)
    drawn = f.predict(observed, 12)
    torch.manual_seed(1)
    kept = f.predict(observed, 4, pool=12)
    assert kept.shape == (3, 4, C, L - OBS)
    torch.testing.assert_close(kept, representative_samples(drawn, 4))
    torch.manual_seed(1)
    torch.testing.assert_close(f.predict(observed, 4, pool=12, keep="distinct"), first_distinct(drawn, 4))
    torch.manual_seed(1)
    torch.testing.assert_close(f.predict(observed, 4, pool=12, keep="means"), cluster_means(drawn, 4))
    with pytest.raises(ValueError, match="unknown keep"):
        f.predict(observed, 4, pool=12, keep="medoids")
    with pytest.raises(ValueError, match="at least num_samples"):
        f.predict(observed, 4, pool=3)


def test_first_distinct_keeps_distinct_draws_in_order_then_the_repeats():
    a, b, c = (torch.full((C, 3), float(v)) for v in (0, 1, 2))
    paths = torch.stack([torch.stack([a, a, b, a, c, b]), torch.stack([a, a, a, a, a, b])])
    kept = first_distinct(paths, 4)
    torch.testing.assert_close(kept[0], torch.stack([a, b, c, a]))  # a, b, c; then the first repeat
    torch.testing.assert_close(kept[1], torch.stack([a, b, a, a]))  # only two distinct: repeats fill
    assert torch.equal(first_distinct(paths, 6)[0], torch.stack([a, b, c, a, a, b]))
    with pytest.raises(ValueError, match=r"k must be in 1\.\.6"):
        first_distinct(paths, 7)


def test_bench_rescores_saved_models_when_only_the_sampling_changes(shared_data, tmp_path):
    """Another temperature grid re-scores the models saved by the first run: no training again."""
    out, args = tmp_path / "b2", ["--root", str(shared_data / "eth_ucy"), "--scenes", "eth", "--reuse"]
    args += ["--methods", *sorted(METHODS)]  # the methods with a model
    first, _ = run_script("bench_eth_ucy.py", out, *args)
    assert sorted(p.name for p in (out / "models").glob("*.pt")) == ["eth__dense.pt", "eth__sfm.pt"]
    fitted = [r for r in first["results"] if r["method"] != "constant velocity"]
    for row in fitted:  # each fit's losses beside its model, and their curves
        history = json.loads((out / "models" / f"eth__{row['method']}.history.json").read_text())
        assert len(history) == 3 and history[0]["loss"] == row["first_loss"]
        assert (row["last_loss_mean"], row["best_loss_mean"]) == loss_rise(history)[:2]
        assert row["trained_lr"] == 1e-3  # the smoke run's 3 steps cannot tell a divergence: no retry
        assert (out / "models" / f"eth__{row['method']}.losses.png").stat().st_size > 0
    printed = []
    second, _ = run_script("bench_eth_ucy.py", out, *args, "--temperature", "1.0", "1.5", stdout=printed)
    assert printed[0].count("re-scoring the model saved in") == 2
    before = {r["method"]: r for r in first["results"]}
    for row in second["results"]:
        if row["method"] == "constant velocity":
            continue
        assert row["train_s"] == before[row["method"]]["train_s"]  # the saved fit, not a new one
        assert set(row["val_min_ade"]) == {
            f"guidance {g}, temperature {t}" for g in (1.0, 1.5) for t in (1.0, 1.5)
        }
        assert row["temperature"] in (1.0, 1.5)
    printed = []  # so does a pool of draws that the 20 scored are chosen from
    pooled, _ = run_script("bench_eth_ucy.py", out, *args, "--pool", "40", stdout=printed)
    assert printed[0].count("re-scoring the model saved in") == 2
    assert {r["method"]: r.get("pool") for r in pooled["results"]} == {
        "constant velocity": None,
        "sfm": 40,
        "dense": 40,
    }
    printed = []  # and the first distinct draws of the pool instead of its medoids
    distinct, _ = run_script(
        "bench_eth_ucy.py", out, *args, "--pool", "40", "--keep", "distinct", stdout=printed
    )
    assert printed[0].count("re-scoring the model saved in") == 2
    assert {r["method"]: r.get("keep") for r in distinct["results"]} == {
        "constant velocity": None,
        "sfm": "distinct",
        "dense": "distinct",
    }
    # a saved model whose training settings differ is never used: another seed trains again
    (out / "rows" / "eth__sfm.json").unlink()  # no row to compare: only the model's own record decides
    printed = []
    run_script("bench_eth_ucy.py", out, *args, "--methods", "sfm", "--seed", "1", stdout=printed)
    assert "re-scoring" not in printed[0]
    # the nearest futures composed by the saved sfm model's dictionary; a dense model has none
    compose = [sys.executable, str(REPO / "scripts" / "compose_nearest_eth_ucy.py"), "--scene", "eth"]
    compose += ["--root", str(shared_data / "eth_ucy"), "--windows", "3", "--neighbours", "30"]
    result = tmp_path / "compose.json"
    proc = subprocess.run(
        [*compose, "--model", str(out / "models" / "eth__sfm.pt"), "--out", str(result)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    composed = json.loads(result.read_text())
    assert [r["forecasts"] for r in composed["rows"]] == ["nearest futures", "composed by the model"]
    assert composed["windows"] == 3 and composed["composition_miss_m"] > 0
    assert all(math.isfinite(r["ade"]) and r["fde"] > 0 for r in composed["rows"])
    proc = subprocess.run(
        [*compose, "--model", str(out / "models" / "eth__dense.pt")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode != 0 and "needs sfm's dictionary" in proc.stderr


def test_rescore_gives_a_saved_models_row_again_and_scores_other_euler_steps(shared_data, tmp_path):
    """scripts/rescore_eth_ucy.py at a row's guidance, temperature and steps gives the row's numbers
    (the same windows and draws) on test and, with --split val, the validation score the row picked
    its setting by; it scores the same model with other Euler steps, and the snapshots that
    --snapshot-every saved during the fit."""
    root = ["--root", str(shared_data / "eth_ucy")]
    result, _ = run_script(
        "bench_eth_ucy.py",
        tmp_path / "b2",
        *root,
        *("--scenes", "hotel", "--methods", "sfm", "dense", "--snapshot-every", "1"),
    )

    def rescore(model: Path, row: dict, *extra: str) -> tuple[list[dict], str]:
        cmd = [sys.executable, str(REPO / "scripts" / "rescore_eth_ucy.py"), *root, "--scene", "hotel"]
        cmd += ["--model", str(model), "--windows", "4", "--eval-batch", "256", "--no-progress"]
        cmd += ["--out", str(tmp_path / "r.json"), "--guidance", str(row["guidance"])]
        cmd += ["--temperature", str(row["temperature"]), *extra]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return json.loads((tmp_path / "r.json").read_text())["rows"], proc.stdout

    for row in result["results"]:
        model = tmp_path / "b2" / "models" / f"hotel__{row['method']}.pt"
        (same, fewer), printed = rescore(model, row, "--sample-steps", "2", "1")  # --smoke: 2-step samplers
        again = (same["ade"], same["fde"], same["spread_m"])
        assert again == pytest.approx((row["ade"], row["fde"], row["spread_m"]), abs=1e-6), row["method"]
        assert fewer["sample_steps"] == 1 and fewer["windows"] == 4 and fewer["split"] == "test"
        if (
            row["method"] == "dense"
        ):  # sfm's thresholded events may not move with one step fewer; dense's points do
            assert fewer["ade"] != same["ade"]
        assert f"| `{model}` | 1 | {row['guidance']} |" in printed
        (val,), _ = rescore(model, row, "--split", "val")
        assert val["split"] == "val" and val["ade"] == pytest.approx(row["val_min_ade"][str(row["guidance"])])
        # --smoke fits 3 steps: snapshots after steps 1 and 2, the third is the row's model itself
        snapshots = sorted(p.name for p in model.parent.glob(f"hotel__{row['method']}.step*.pt"))
        assert snapshots == [f"hotel__{row['method']}.step{n}.pt" for n in (1, 2)]
        _, extra = Forecaster.load(model.with_suffix(".step1.pt"))
        assert extra["snapshot_step"] == 1
        (early,), _ = rescore(model.with_suffix(".step1.pt"), row)
        assert early["ade"] != same["ade"]  # one step of training in, not the fitted model
    missing = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "rescore_eth_ucy.py"),
            "--scene",
            "eth",
            "--model",
            "nope.pt",
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert missing.returncode != 0 and "no saved model at nope.pt" in missing.stderr


def test_bench_tunes_the_saved_fit_on_its_best_of_k_without_fitting_again(shared_data, tmp_path):
    """--tune-steps starts from the model a run without it saved, and keeps the tuned one beside it."""
    out, args = tmp_path / "b2", ["--root", str(shared_data / "eth_ucy"), "--scenes", "eth", "--reuse"]
    args += ["--methods", "sfm", "dense"]
    first, _ = run_script("bench_eth_ucy.py", out, *args)
    shutil.rmtree(out / "rows")  # the rows' settings differ (the tuning); the fitted models' do not
    printed = []
    tuned, _ = run_script("bench_eth_ucy.py", out, *args, "--tune-steps", "5", stdout=printed)
    assert printed[0].count("tuning the sampler on its best of 20 draws, 2 steps") == 2  # --smoke: 2 steps
    before = {r["method"]: r for r in first["results"]}
    for row in tuned["results"]:
        assert row["train_s"] == before[row["method"]]["train_s"]  # the saved fit, not a new one
        assert row["tune_s"] > 0 and row["tune_first_loss_mean"] > 0
        loaded, extra = Forecaster.load(out / "models" / f"eth__{row['method']}.tuned.pt")
        assert loaded.config.sample_steps == 2 and extra["training"]["cfg"]["tune"]["k"] == 20
        assert len(json.loads((out / "models" / f"eth__{row['method']}.tuned.history.json").read_text())) == 2
    printed = []  # a rerun re-scores the tuned models
    again, _ = run_script(
        "bench_eth_ucy.py", out, *args, "--tune-steps", "5", "--temperature", "1.0", "1.5", stdout=printed
    )
    assert printed[0].count(".tuned.pt") == 2 and "tuning the sampler" not in printed[0]
    assert [r["tune_s"] for r in again["results"]] == [r["tune_s"] for r in tuned["results"]]
    # fixed source draws are a setting of the tuning: the saved fit tuned again, and the draws kept
    shutil.rmtree(out / "rows")
    printed = []
    run_script("bench_eth_ucy.py", out, *args, "--tune-steps", "5", "--tune-fixed-noise", stdout=printed)
    assert printed[0].count("tuning the sampler") == 2
    loaded, extra = Forecaster.load(out / "models" / "eth__dense.tuned.pt")
    assert extra["training"]["cfg"]["tune"]["fixed_noise"] and loaded.noise_bank.shape == (20, 2, 20)
    # so is the pull: the coupling tunes the saved fit again, and is recorded
    shutil.rmtree(out / "rows")
    printed = []
    run_script("bench_eth_ucy.py", out, *args, "--tune-steps", "5", "--tune-pull", "coupling", stdout=printed)
    assert printed[0].count("tuning the sampler") == 2
    for method in ("sfm", "dense"):
        _, extra = Forecaster.load(out / "models" / f"eth__{method}.tuned.pt")
        assert extra["training"]["cfg"]["tune"]["pull"] == "coupling"
    # so is the nearest futures teacher: tuned again, the teacher's setting (picked on val) recorded
    shutil.rmtree(out / "rows")
    printed = []
    taught, _ = run_script(
        "bench_eth_ucy.py",
        out,
        *args,
        "--tune-steps",
        "5",
        "--tune-nearest",
        "--nearest-neighbours",
        "30",
        "60",
        stdout=printed,
    )
    assert printed[0].count("nearest futures too") == 2
    for row in taught["results"]:
        assert row["tune_nearest"]["neighbours"] in (30, 60) and row["tune_nearest"]["pace_floor"] in (
            0.2,
            0.4,
            0.6,
        )
        _, extra = Forecaster.load(out / "models" / f"eth__{row['method']}.tuned.pt")
        assert extra["training"]["cfg"]["tune"]["nearest"]["neighbours"] == [30, 60]
    # the picture of the fitted and the tuned sampler's draws on the same windows
    models = [str(out / "models" / name) for name in ("eth__sfm.pt", "eth__sfm.tuned.pt")]
    cmd = [sys.executable, str(REPO / "scripts" / "plot_b2_forecasts.py"), *models, "--scene", "eth"]
    cmd += ["--root", str(shared_data / "eth_ucy"), "--panels", "2", "--out", str(tmp_path / "draws.png")]
    nearest = ["--nearest", "50", "0.4"]  # and the nearest futures beside them
    proc = subprocess.run(
        cmd + nearest + ["--labels", "fitted", "tuned", "lookup"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("m on the 2 windows drawn") == 3 and (tmp_path / "draws.png").stat().st_size > 0
    assert "nearest futures: minADE" in proc.stdout
    # the fitted model's draws from noise and from the lookup's forecasts: the second are another set
    seeded = [*cmd[:2], models[0], models[0], *cmd[4:], *nearest]
    proc = subprocess.run(
        seeded + ["--init-time", "0", "0.9"], capture_output=True, text=True, timeout=300, cwd=REPO
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    scores = [line.split("minADE ")[1] for line in proc.stdout.splitlines() if "m on the 2 windows" in line]
    assert len(scores) == 3 and scores[0] != scores[1], proc.stdout
    proc = subprocess.run(cmd + ["--init-time", "0.9"], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode != 0 and "one time in [0, 1) per model" in proc.stderr
    proc = subprocess.run(cmd + ["--labels", "fitted"], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode != 0 and "one name each" in proc.stderr


def test_bench_frame_options_reach_the_saved_models(shared_data, tmp_path):
    """--heading, --pace and --neighbours build forecasters that read those, saved with them for re-scoring."""
    out = tmp_path / "b2"
    args = ["--root", str(shared_data / "eth_ucy"), "--scenes", "eth", "--methods", "sfm", "dense"]
    run_script("bench_eth_ucy.py", out, *args, "--heading", "--pace")
    for method in ("sfm", "dense"):
        loaded, extra = Forecaster.load(out / "models" / f"eth__{method}.pt")
        assert loaded.heading and loaded.pace and loaded.pace_ref > 0 and loaded.pace_floor == PACE_FLOOR
        assert extra["training"]["cfg"]["pace"] is True and "pace_floor" not in extra["training"]["cfg"]
    more = ("--pace", "1.0", "--retries", "1", "--onset-draw", "categorical", "--neighbours", "2")
    run_script("bench_eth_ucy.py", tmp_path / "floor", *args, *more)
    for method in ("sfm", "dense"):
        loaded, extra = Forecaster.load(tmp_path / "floor" / "models" / f"eth__{method}.pt")
        assert loaded.pace and not loaded.heading and loaded.pace_floor == 1.0
        assert extra["training"]["cfg"]["retries"] == 1
        assert loaded.neighbours == 2 and loaded.config.cond_dim == 2 * 8 + 2 * 3 * 8
    # the check of what the neighbours are worth scores the saved model as the bench did, then without them
    model = tmp_path / "floor" / "models" / "eth__dense.pt"
    cmd = [sys.executable, str(REPO / "scripts" / "neighbour_check.py"), str(model), "--scene", "eth"]
    cmd += ["--root", str(shared_data / "eth_ucy"), "--windows", "4"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads((tmp_path / "floor" / "rows" / "eth__dense.json").read_text())["row"]
    lines = dict(line.strip().split(": ", 1) for line in proc.stdout.splitlines()[1:])
    assert set(lines) == {"their neighbours", "none present", "another window's neighbours"}
    assert lines["their neighbours"] == f"minADE {row['ade']:.3f} m, minFDE {row['fde']:.3f} m"
    drawn = {run: Forecaster.load(tmp_path / run / "models" / "eth__sfm.pt")[0] for run in ("b2", "floor")}
    assert {run: f.model.config.onset_draw for run, f in drawn.items()} == {
        "b2": "bernoulli",
        "floor": "categorical",
    }


@pytest.fixture(scope="module")
def euroc_work(tmp_path_factory) -> Path:
    """One EuRoC conversion shared by the B3 and B6 smoke runs."""
    return tmp_path_factory.mktemp("motraj3d")


def test_bench_3d_smoke(shared_data, tmp_path, euroc_work):
    csv = shared_data / "euroc" / "V102_groundtruth.csv"
    result, md = run_script("bench_3d.py", tmp_path / "b3", "--work", str(euroc_work), "--csv", str(csv))
    assert (euroc_work / "euroc_v102_f28_p1_s0" / "euroc_v102" / "test" / "euroc_v102.txt").is_file()
    assert {r["method"] for r in result["results"]} == METHODS
    assert all(r["scenario"] == "euroc_v102" for r in result["results"])
    assert md.startswith("| method | euroc_v102 ADE/FDE | average ADE/FDE | FDE/ADE |")
    assert all(f"| {m} |" in md for m in METHODS)


def test_bench_ablations_smoke(shared_data, tmp_path, euroc_work):
    """A part of the table (--rows) first, as one of two processes splitting it would run it; then the
    whole table with --reuse, which reads those rows back and trains the others."""
    csv = shared_data / "euroc" / "V102_groundtruth.csv"
    data = ("--work", str(euroc_work), "--csv", str(csv))
    part, part_md = run_script("bench_ablations.py", tmp_path / "b6", *data, "--rows", "0", "9", "--reuse")
    assert [r["variant"] for r in part["results"]] == [0, 9]
    assert part_md.count("\n| ") == 2  # a header rule and two rows
    stdout = []
    result, md = run_script("bench_ablations.py", tmp_path / "b6", *data, "--reuse", stdout=stdout)
    for row in part["results"]:
        assert f"{row['method']}: reused" in stdout[0]
        assert next(r for r in result["results"] if r["variant"] == row["variant"])["ade"] == row["ade"]
    labels = [r["method"] for r in result["results"]]
    assert labels == list(result["average"])  # one scenario: one row per variant, in table order
    assert labels[0].startswith("sfm default") and labels[1:4] == ["M = N", "M = 2N", "M = 3N"]
    for want in (
        "without length mask",
        "without primitives",
        "without geometry",
        "detached flow target",
        "frame",
    ):
        assert any(want in label for label in labels), want
    atoms = [r["num_atoms"] for r in result["results"][1:4]]
    assert atoms == [4, 8, 12]  # N = 4 smoke windows
    assert md.startswith("| variant | M | ADE | FDE | FDE/ADE |")
    assert all(f"| {label} |" in md for label in labels)
