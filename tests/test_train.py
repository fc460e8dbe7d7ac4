"""Training: batching, augmentation, options and flags, train -> export -> score, resume, seeds.

Small and quick (a few seconds each): synthetic scenes need nothing outside the repository; the
ETH/UCY variant uses a few scenes of ../shared and skips cleanly when it is absent.
"""
import argparse
import json
import math
import shlex
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from export import train  # noqa: E402
from export.data import Augment, SceneBatcher, full_batch  # noqa: E402
from export.model import PishguConfig  # noqa: E402
from export.onnx_export import graph_inputs  # noqa: E402
from pishgu_edge.card import ModelSpec  # noqa: E402
from pishgu_edge.domains import get_domain  # noqa: E402
from pishgu_edge.evaluate import score  # noqa: E402
from pishgu_edge.metrics import baseline_predict  # noqa: E402
from pishgu_edge.predictor import Predictor  # noqa: E402
from pishgu_edge.windows import Windows  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "eth_ucy"
DOM = get_domain("zara1")  # 8 -> 12 at 2.5 Hz, metres


def synthetic(n_scenes: int, seed: int, t_in: int = 8, t_out: int = 12) -> Windows:
    """Scenes of 1-6 walkers on gently curving paths (constant speed and turn rate)."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 7, n_scenes)
    n, t = int(sizes.sum()), t_in + t_out
    start = rng.normal(0, 5, (n, 2))
    heading = rng.uniform(0, 2 * np.pi, n)
    speed = rng.uniform(0.2, 0.6, n)
    turn = rng.normal(0, 0.12, n)
    ang = heading[:, None] + turn[:, None] * np.arange(t)[None]
    steps = speed[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    xy = (start[:, None] + np.cumsum(steps, 1)).astype(np.float32)
    starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return Windows(obs=xy[:, :t_in], fut=xy[:, t_in:], scene=np.repeat(np.arange(n_scenes), sizes),
                   scene_starts=starts, track=np.arange(n, dtype=np.int64),
                   scene_source=tuple(f"synthetic{seed}" for _ in range(n_scenes)),
                   scene_frame=np.arange(n_scenes, dtype=np.int64))


OPTS = train.TrainOptions(epochs=3, lr=2e-3, batch_scenes=8, seed=3, loss="mse")


# ---- batching and augmentation -------------------------------------------------------------
def test_batcher_keeps_whole_scenes_and_is_seeded():
    w = synthetic(30, 0)
    seen = []
    for b in SceneBatcher(w, 7, generator=torch.Generator().manual_seed(1)):
        assert b.n_frames <= 7 and b.frame_index.max() == b.n_frames - 1
        for f in range(b.n_frames):
            obs = b.obs[b.frame_index == f].numpy()
            hits = [s for s in range(w.n_scenes) if w.get_scene(s).obs.shape == obs.shape
                    and np.array_equal(w.get_scene(s).obs, obs)]
            assert len(hits) == 1
            seen.append(hits[0])
    assert sorted(seen) == list(range(30)) and seen != list(range(30))
    again = [b.obs for b in SceneBatcher(w, 7, generator=torch.Generator().manual_seed(1))]
    first = [b.obs for b in SceneBatcher(w, 7, generator=torch.Generator().manual_seed(1))]
    assert all(torch.equal(a, b) for a, b in zip(again, first))
    fb = full_batch(w)
    assert fb.n_frames == 30 and np.array_equal(fb.obs.numpy(), w.obs)


def test_augment_moves_whole_scenes_rigidly():
    w = synthetic(12, 1)
    b = full_batch(w)
    a = Augment(rotate=True, reflect=True)(b, torch.Generator().manual_seed(0))
    p, q = torch.cat([b.obs, b.fut], 1), torch.cat([a.obs, a.fut], 1)
    for f in range(b.n_frames):
        x, y = p[b.frame_index == f].reshape(-1, 2).double(), q[b.frame_index == f].reshape(-1, 2).double()
        dx, dy = x - x.mean(0), y - y.mean(0)
        # One orthogonal map for the whole scene: distances between all points preserved.
        assert torch.allclose(torch.cdist(dx, dx), torch.cdist(dy, dy), atol=1e-4)
        m = torch.linalg.lstsq(dx, dy).solution
        assert torch.allclose(m.T @ m, torch.eye(2, dtype=m.dtype), atol=1e-4)
    assert not torch.allclose(p, q)
    assert Augment(rotate=False, reflect=False)(b) is b
    s = Augment(rotate=False, reflect=False, scale=0.2, translate=1.0, noise=0.01)(
        b, torch.Generator().manual_seed(0))
    assert s.obs.shape == b.obs.shape and not torch.allclose(s.fut, b.fut)


def test_losses():
    p, t = torch.zeros(3, 4, 2), torch.ones(3, 4, 2)
    assert math.isclose(float(train.loss_fn(p, t, "l2")), math.sqrt(2), rel_tol=1e-6)
    assert math.isclose(float(train.loss_fn(p, t, "l2sum")), 4 * math.sqrt(2), rel_tol=1e-6)
    late = t.clone()
    late[:, -1] = 4.0  # the last step's error (4 sqrt 2) counts in the mean and once more
    assert math.isclose(float(train.loss_fn(p, late, "l2final")), (3 + 4) / 4 * math.sqrt(2) + 4 * math.sqrt(2),
                        rel_tol=1e-6)
    assert math.isclose(float(train.loss_fn(p, t, "mse")), 2.0, rel_tol=1e-6)
    assert float(train.loss_fn(p, t, "smoothl1", 0.1)) == pytest.approx(2 * 0.95)


# ---- train -> export -> score, resume, seed -----------------------------------------------
@pytest.fixture(scope="module")
def synth_sets():
    return {"train": synthetic(48, 10), "val": synthetic(12, 11), "test": synthetic(12, 12)}


@pytest.fixture(scope="module")
def trained(tmp_path_factory, synth_sets):
    run = tmp_path_factory.mktemp("run")
    return train.fit(OPTS, synth_sets["train"], synth_sets["val"], DOM, run, progress=False)


def test_fit_learns_exports_and_scores(trained, synth_sets, tmp_path):
    h = trained.history
    assert len(h) == OPTS.epochs and h[-1]["loss"] < h[0]["loss"]
    assert (trained.run_dir / "best.pt").exists() and (trained.run_dir / "last.pt").exists()
    assert trained.best_val["ade"] == min(r["val_ade"] for r in h)
    spec = ModelSpec(name="synthetic", domain=DOM.name, t_in=8, t_out=12, fps=DOM.fps, units="m",
                     coordinates="synthetic", source="test", licence="Apache-2.0",
                     parameters=sum(p.numel() for p in trained.model.parameters()), variant="edge")
    out = tmp_path / "m.onnx"
    spec = train.export_model(trained.model, spec, out, synth_sets, DOM, {"best_epoch": trained.best_epoch})
    proto = onnx.load(str(out))
    meta = {p.key: p.value for p in proto.metadata_props}
    card = ModelSpec.from_metadata(meta)
    assert card.metrics["best_epoch"] == trained.best_epoch
    assert set(card.metrics) >= {"val", "test", "cv_val", "cv_test"}
    # The file's val score equals the torch model's (eval mode, one call per scene vs batched).
    torch_val = score(train.predict_torch(trained.model, synth_sets["val"]), synth_sets["val"], DOM)
    assert card.metrics["val"]["ade"] == pytest.approx(torch_val["ade"], rel=1e-4)
    assert card.metrics["val"]["ade"] == pytest.approx(trained.best_val["ade"], rel=1e-4)
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    sc = synth_sets["test"].get_scene(0)
    got = sess.run(None, graph_inputs(trained.model.config, sc.obs))[0]
    with torch.no_grad():
        want = trained.model(torch.from_numpy(sc.obs)).numpy()
    assert np.allclose(got, want, atol=1e-4)


def test_seed_reproducible_and_resume(trained, synth_sets, tmp_path):
    # Same seed -> identical run.
    again = train.fit(OPTS, synth_sets["train"], synth_sets["val"], DOM, tmp_path / "again", progress=False)
    assert [r["loss"] for r in again.history] == [r["loss"] for r in trained.history]
    for a, b in zip(again.model.state_dict().values(), trained.model.state_dict().values()):
        assert torch.equal(a, b)
    # Another seed -> another run.
    other = train.fit(replace(OPTS, seed=4, epochs=1), synth_sets["train"], synth_sets["val"], DOM,
                      tmp_path / "other", progress=False)
    assert other.history[0]["loss"] != trained.history[0]["loss"]
    # Stop after 1 epoch, resume to 3: same as the straight run.
    part = tmp_path / "part"
    train.fit(OPTS, synth_sets["train"], synth_sets["val"], DOM, part, progress=False, stop_after=1)
    assert len((part / "history.jsonl").read_text().splitlines()) == 1
    resumed = train.fit(OPTS, synth_sets["train"], synth_sets["val"], DOM, part, resume=True,
                        progress=False, log=lambda m: None)
    assert [r["loss"] for r in resumed.history] == [r["loss"] for r in trained.history]
    assert resumed.best_epoch == trained.best_epoch
    for a, b in zip(resumed.model.state_dict().values(), trained.model.state_dict().values()):
        assert torch.equal(a, b)


# ---- the command line on a slice of ETH/UCY --------------------------------------------------
@pytest.mark.skipif(not (SHARED / "hotel" / "train").is_dir(), reason="../shared ETH/UCY data absent")
def test_cli_on_a_few_hotel_scenes(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    train.add_cli(parser.add_subparsers(dest="command"))
    out = tmp_path / "hotel.onnx"
    args = parser.parse_args(["train", "--domain", "eth_ucy", "--split", "hotel", "--epochs", "2",
                              "--max-scenes", "24", "--batch-scenes", "8", "--no-progress",
                              "--run-dir", str(tmp_path / "run"), "--out", str(out),
                              "--json", str(tmp_path / "r.json")])
    assert args.func(args) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["test"]["scenes"] == 24 and np.isfinite(res["test"]["ade"])
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    card = ModelSpec.from_metadata(meta)
    assert card.licence == "Apache-2.0" and card.split == "hotel" and card.variant == "edge"
    assert card.train_command.startswith("python -m export train --domain eth_ucy --split hotel")
    assert "--max-scenes 24" in card.train_command
    assert card.metrics["test"]["ade"] == pytest.approx(res["test"]["ade"])
    assert card.parameters <= 150_000
    assert len(json.loads((tmp_path / "run" / "result.json").read_text())["command"]) > 0
    # --resume with nothing left to do re-exports the same best checkpoint.
    args2 = parser.parse_args(["train", "--domain", "eth_ucy", "--split", "hotel", "--epochs", "2",
                               "--max-scenes", "24", "--batch-scenes", "8", "--no-progress",
                               "--run-dir", str(tmp_path / "run"), "--out", str(tmp_path / "b.onnx"),
                               "--resume"])
    assert args2.func(args2) == 0
    meta2 = {p.key: p.value for p in onnx.load(str(tmp_path / "b.onnx")).metadata_props}
    assert ModelSpec.from_metadata(meta2).metrics["test"] == card.metrics["test"]
    # The same checkpoint exported with a blend: the card says so, and the file predicts the mix.
    args3 = parser.parse_args(["train", "--domain", "eth_ucy", "--split", "hotel", "--epochs", "2",
                               "--max-scenes", "24", "--batch-scenes", "8", "--no-progress",
                               "--run-dir", str(tmp_path / "run"), "--out", str(tmp_path / "c.onnx"),
                               "--resume", "--blend", "cv4:0.3"])
    assert args3.func(args3) == 0
    blended = Predictor(tmp_path / "c.onnx")
    assert "--blend cv4:0.3 --max-scenes 24" in blended.spec.train_command
    frame = np.cumsum(np.random.default_rng(2).normal(0.3, 0.2, (5, 8, 2)), 1).astype(np.float32)
    want = 0.7 * Predictor(out).predict(frame) + 0.3 * baseline_predict("cv4", frame, 12)
    np.testing.assert_allclose(blended.predict(frame), want, atol=1e-4)


def _train_cli() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    train.add_cli(parser.add_subparsers(dest="command"))
    return parser


def _recorded_and_refused(capsys, flag, wrong, named):
    """`flag` (a vehicle data option) ends the recorded command; `train` with `wrong` exits 2 naming `named`."""
    parser = _train_cli()
    args = parser.parse_args(["train", "--domain", "vehicle", "--split", "us101", *flag])
    assert train.command_of(args).endswith(" ".join(flag))
    bad = parser.parse_args(["train", *wrong])
    assert bad.func(bad) == 2 and named in capsys.readouterr().err


@pytest.mark.skipif(not (SHARED.parent / "extra" / "vehicle" / "openacc").is_dir(),
                    reason="../shared openacc data absent")
def test_openacc_scenes_thins_its_training_part_and_is_recorded(capsys):
    _, default, desc = train.load_data("vehicle", "us101", SHARED.parent)
    _, more, more_desc = train.load_data("vehicle", "us101", SHARED.parent, openacc_scenes=1400)
    assert "thinned to 700 / 100 scenes" in desc and "thinned to 1400 / 100 scenes" in more_desc
    assert more["train"].n_scenes == default["train"].n_scenes + 700  # openacc's share only; val and test as before
    assert (more["val"].n_samples, more["test"].n_samples) == (default["val"].n_samples, default["test"].n_samples)
    with pytest.raises(ValueError, match="vehicle domain only"):
        train.load_data("pedestrian", "dut", SHARED.parent, openacc_scenes=100)
    _recorded_and_refused(capsys, ["--openacc-scenes", "1400"], ["--domain", "pedestrian", "--openacc-scenes", "10"],
                          "--openacc-scenes")


@pytest.mark.skipif(not (SHARED.parent / "extra" / "vehicle" / "openacc").is_dir(),
                    reason="../shared openacc data absent")
def test_openacc_files_picks_one_track_for_training_and_keeps_a_held_out_openacc_whole(capsys):
    root = SHARED.parent / "extra" / "vehicle" / "openacc"
    sources = {g: {f.name for f in root.glob(f"*_{g}_*.csv")} for g in ("dynamic", "handling")}
    assert sources["dynamic"] and sources["handling"]
    sets = {g: train.load_data("vehicle", "us101", SHARED.parent, openacc_files=g) for g in ("all", "dynamic",
                                                                                            "handling")}
    for g in ("dynamic", "handling"):
        _, parts, desc = sets[g]
        assert f"({g} track files only)" in desc
        used = {Path(src).name for src in parts["train"].scene_source + parts["val"].scene_source
                if "openacc" in str(src)}
        assert used and used <= sources[g]  # only that track's files, in training and in validation
        assert parts["test"].n_samples == sets["all"][1]["test"].n_samples  # the held-out road is untouched
    held = {g: train.load_data("vehicle", "openacc", SHARED.parent, openacc_files=g)[1]["test"].n_samples
            for g in ("all", "dynamic")}
    assert held["all"] == held["dynamic"]  # a held-out openacc is scored whole
    with pytest.raises(ValueError, match="openacc_files"):
        train.load_data("vehicle", "us101", SHARED.parent, openacc_files="circle")
    with pytest.raises(ValueError, match="vehicle domain only"):
        train.load_data("pedestrian", "dut", SHARED.parent, openacc_files="dynamic")
    _recorded_and_refused(capsys, ["--openacc-files", "dynamic"],
                          ["--domain", "pedestrian", "--openacc-files", "dynamic"], "--openacc-files")
    assert "--openacc-files" not in train.command_of(_train_cli().parse_args(["train", "--domain", "vehicle"]))



def test_unroll_circles_lays_a_circular_drive_straight_and_keeps_speeds_and_gaps():
    # two cars 10 m apart on a circle of radius 140 m round (500, -300), 15 m/s, 10 Hz, 40 steps; the second scene
    # is a straight road that no circle fits
    t = np.arange(40) / 10.0
    rows = []
    for lag in (0.0, 10.0):
        arc = (15 * t - lag) / 140
        rows.append(np.stack([500 + 140 * np.cos(arc), -300 + 140 * np.sin(arc)], -1))
    wobble = np.stack([15 * t, 0.8 * np.sin(3 * t)], -1)
    points = np.stack(rows + [wobble, wobble + [0, 3.7]]).astype(np.float32)
    w = Windows(obs=points[:, :15], fut=points[:, 15:], scene=np.array([0, 0, 1, 1]),
                scene_starts=np.array([0, 2, 4]), track=np.arange(4), scene_source=("circle", "road"),
                scene_frame=np.array([0, 0]))
    straight, done = train.unroll_circles(w, 1.0, max_residual=0.5)
    assert done == 1  # the circle only: the straight road's points lie metres off any circle
    laid = np.concatenate([straight.obs[:2], straight.fut[:2]], 1).astype(np.float64)
    np.testing.assert_allclose(laid[..., 1], 0, atol=1e-3)  # on the straight line, no turn left
    np.testing.assert_allclose(np.diff(laid[..., 0], axis=1), 1.5, atol=1e-3)  # 15 m/s along it, in order
    np.testing.assert_allclose(laid[0, :, 0] - laid[1, :, 0], 10, atol=1e-3)  # the gap kept
    np.testing.assert_array_equal(straight.obs[2:], w.obs[2:])
    assert train.unroll_circles(w, 0.0) == (w, 0)
    half, done = train.unroll_circles(replace(w, obs=w.obs[[0, 1, 0, 1]], fut=w.fut[[0, 1, 0, 1]]), 0.5)
    assert done == 1 and np.array_equal(half.obs[:2], w.obs[:2]) and not np.array_equal(half.obs[2:], w.obs[:2])
    clockwise, _ = train.unroll_circles(replace(w, obs=w.obs[:, :, ::-1].copy(), fut=w.fut[:, :, ::-1].copy()), 1.0)
    lead = np.concatenate([clockwise.obs[0], clockwise.fut[0]]).astype(np.float64)  # mirrored: driven the other way
    np.testing.assert_allclose(np.abs(np.diff(lead[:, 0])), 1.5, atol=1e-3)


@pytest.mark.skipif(not (SHARED.parent / "extra" / "vehicle" / "openacc").is_dir(),
                    reason="../shared openacc data absent")
def test_openacc_unroll_straightens_its_circular_platform_in_training_only(capsys):
    _, plain, _ = train.load_data("vehicle", "us101", SHARED.parent)
    _, unrolled, desc = train.load_data("vehicle", "us101", SHARED.parent, openacc_unroll=1.0)
    assert "(a share 1 of the circular platform's scenes laid straight)" in desc
    assert unrolled["train"].n_samples == plain["train"].n_samples
    circle = np.array(["_dynamic_" in src for src in plain["train"].scene_source])[plain["train"].scene]
    assert circle.any() and (~circle).any()
    assert not np.allclose(unrolled["train"].obs[circle], plain["train"].obs[circle])
    np.testing.assert_array_equal(unrolled["train"].obs[~circle], plain["train"].obs[~circle])
    held = [train.load_data("vehicle", "openacc", SHARED.parent, openacc_unroll=u)[1]["test"] for u in (0.0, 1.0)]
    np.testing.assert_array_equal(held[0].obs, held[1].obs)  # a held-out openacc is scored as recorded
    with pytest.raises(ValueError, match="openacc_unroll"):
        train.load_data("vehicle", "us101", SHARED.parent, openacc_unroll=1.5)
    _recorded_and_refused(capsys, ["--openacc-unroll", "0.5"], ["--domain", "vehicle", "--openacc-unroll", "2"],
                          "openacc_unroll")


def test_every_model_and_training_field_is_a_flag_and_reaches_the_options():
    o = train.TrainOptions(model=PishguConfig.edge(interaction=16, interaction_range=5.0))
    cfg = o.model_config(15, 25)
    assert (cfg.t_in, cfg.t_out, cfg.interaction, cfg.interaction_range) == (15, 25, 16, 5.0)
    with pytest.raises(ValueError):
        replace(o.model, frame="last")  # the model's own check: interaction needs the heading frame
    with pytest.raises(ValueError):
        train.TrainOptions(loss="nope")
    parser = argparse.ArgumentParser()
    train.add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", "--domain", "us101", "--interaction", "16", "--interaction-range", "5",
                              "--cv-residual", "false", "--lr", "0.01"])
    o = train.options_from_args(args)
    assert (o.model.interaction, o.model.interaction_range, o.model.cv_residual, o.lr) == (16, 5.0, False, 0.01)
    assert (o.epochs, o.batch_scenes) == (100, 8)  # the domain's defaults where no flag is given
    command = train.command_of(args)
    assert "--interaction 16 --interaction-range 5.0" in command and "--cv-residual False" in command
    # Every field has a flag, and the canonical command reproduces the same options.
    flags = {a.dest for a in parser._subparsers._group_actions[0].choices["train"]._actions}
    expected = {f.name for f in train.fields(train.TrainOptions)} - {"model"}
    expected |= {f.name for f in train.fields(PishguConfig)} - {"t_in", "t_out", "blend_baseline", "blend_weight"}
    assert expected | {"shrink", "blend"} <= flags  # the blend is set at export only, by --blend
    again = parser.parse_args(shlex.split(command)[3:])
    assert train.options_from_args(again) == replace(o, threads=1)


@pytest.mark.skipif(not (SHARED.parent / "extra" / "pedestrian" / "dut").is_dir(), reason="../shared extra data absent")
def test_leave_one_data_set_out_keeps_the_held_out_set_unseen():
    dom, sets, desc = train.load_data("pedestrian", "dut", SHARED.parent, max_scenes=None)
    assert dom.name == "pedestrian" and "held-out data set extra/pedestrian/dut" in desc
    sources = {part: {Path(s).parent.name if "extra" in s else "eth_ucy" for s in w.scene_source}
               for part, w in sets.items()}
    assert sources["test"] == {"dut"} and "dut" not in sources["train"] and sources["val"] == {"eth_ucy"}
    assert {"wildtrack", "edinburgh", "citr", "eth_ucy"} <= sources["train"]
    train_files = {Path(s).name for s in sets["train"].scene_source if "eth_ucy" in s}
    assert train_files and all(name.endswith("_train.txt") for name in train_files)


def test_a_local_model_exports_with_its_graph_facts_in_the_card(synth_sets, tmp_path):
    local = replace(OPTS, epochs=1, model=PishguConfig.edge(interaction=8, neighbour_radius=4.0, max_neighbours=5))
    fitted = train.fit(local, synth_sets["train"], synth_sets["val"], DOM, tmp_path / "run", progress=False)
    spec = ModelSpec(name="local", domain=DOM.name, t_in=8, t_out=12, fps=DOM.fps, units="m", coordinates="test",
                     source="test", licence="Apache-2.0", parameters=0, variant="edge")
    spec = train.export_model(fitted.model, spec, tmp_path / "local.onnx", synth_sets, DOM)
    card = Predictor(tmp_path / "local.onnx").spec  # loads only if the card says what the graph needs
    assert (card.neighbour_radius, card.max_neighbours, card.translation_invariant) == (4.0, 5, True)
    assert card.metrics["val"]["ade"] == pytest.approx(spec.metrics["val"]["ade"])


def test_time_smoothing_keeps_steady_tracks_and_damps_jitter():
    from export.data import jitter, smooth_in_time

    t = torch.arange(40, dtype=torch.float32)[:, None]
    line = torch.cat([1.3 * t, -0.4 * t], 1)[None].repeat(3, 1, 1)
    torch.testing.assert_close(smooth_in_time(line, torch.tensor([0.0, 1.0, 2.0]), 6), line, atol=1e-4, rtol=0)
    g = torch.Generator().manual_seed(0)
    noisy = line + 0.1 * jitter(line.shape, 0.0, g, torch.float32)
    smoothed = smooth_in_time(noisy, torch.tensor([0.0, 1.0, 2.0]), 6)
    err = (smoothed - line).square().mean((1, 2)).sqrt()
    assert torch.equal(smoothed[0], noisy[0]) and err[2] < err[1] < 0.6 * err[0]
    corr = jitter((4000, 15, 2), 0.8, g, torch.float32)
    assert abs(float(corr.std()) - 1) < 0.05 and abs(float((corr[:, 1:] * corr[:, :-1]).mean()) - 0.8) < 0.05


def test_noise_level_is_drawn_per_scene():
    w = synthetic(40, 2)
    b = full_batch(w)
    a = Augment(rotate=False, reflect=False, noise_max=0.2)(b, torch.Generator().manual_seed(0))
    torch.testing.assert_close(a.fut, b.fut)  # targets stay clean
    per_scene = torch.stack([(a.obs - b.obs)[b.frame_index == f].std() for f in range(b.n_frames)])
    assert per_scene.max() > 0.12 and per_scene.min() < 0.06 and per_scene.max() < 0.25


def test_noise_share_leaves_the_other_scenes_clean():
    w = synthetic(200, 2)
    b = full_batch(w)
    same = Augment(rotate=False, reflect=False, noise_max=0.2)(b, torch.Generator().manual_seed(0))
    a = Augment(rotate=False, reflect=False, noise_max=0.2, noise_share=0.3)(b, torch.Generator().manual_seed(0))
    moved = (a.obs - b.obs).abs().amax((1, 2))  # the identity transform itself moves positions by float rounding
    noisy = torch.stack([(moved[b.frame_index == f] > 1e-4).any() for f in range(b.n_frames)])
    assert 40 < int(noisy.sum()) < 80  # about 30 % of the scenes
    assert float(moved[~noisy[b.frame_index]].max()) < 1e-5  # the others clean
    # a share of 1 draws nothing more: the same random stream, the same noise as without the option
    assert torch.equal(Augment(rotate=False, reflect=False, noise_max=0.2, noise_share=1.0)(
        b, torch.Generator().manual_seed(0)).obs, same.obs)
    with pytest.raises(ValueError, match="aug_noise_share"):
        train.TrainOptions(aug_noise_share=1.5)


def test_val_noise_selects_on_noisy_inputs_and_trains_the_same(trained, synth_sets, tmp_path):
    from pishgu_edge.evaluate import noisy_windows
    noisy = train.fit(replace(OPTS, val_noise=0.3), synth_sets["train"], synth_sets["val"], DOM, tmp_path / "n",
                      progress=False)
    # Same steps (selection does not touch training), different validation figures.
    assert [r["loss"] for r in noisy.history] == [r["loss"] for r in trained.history]
    assert all(a["val_ade"] != b["val_ade"] for a, b in zip(noisy.history, trained.history))
    judged = noisy_windows(synth_sets["val"], 0.3, seed=0)
    assert noisy.best_val["ade"] == pytest.approx(score(train.predict_torch(noisy.model, judged), judged, DOM)["ade"],
                                                  rel=1e-5)
    assert noisy.best_val["ade"] == min(r["val_ade"] for r in noisy.history)
    with pytest.raises(ValueError, match="val_noise"):
        train.TrainOptions(val_noise=-1.0)


def test_ema_epochs_sets_the_decay_from_the_steps_per_epoch(trained, synth_sets, tmp_path):
    # 48 training scenes, 8 a step: 6 steps an epoch; 24 scenes: 3. A horizon of 2 epochs is 12 or 6 steps.
    for scenes, steps in ((synth_sets["train"], 6), (synth_sets["train"].take_scenes(range(24)), 3)):
        by_epochs = train.fit(replace(OPTS, ema_epochs=2.0), scenes, synth_sets["val"], DOM, tmp_path / f"e{steps}",
                              progress=False, stop_after=2)
        by_decay = train.fit(replace(OPTS, ema=1 - 1 / (2.0 * steps)), scenes, synth_sets["val"], DOM,
                             tmp_path / f"d{steps}", progress=False, stop_after=2)
        assert [r["val_ade"] for r in by_epochs.history] == [r["val_ade"] for r in by_decay.history]
        for a, b in zip(by_epochs.model.state_dict().values(), by_decay.model.state_dict().values()):
            assert torch.equal(a, b)
        if steps == 6:  # the plain run's steps, but the average is what is validated
            assert [r["loss"] for r in by_epochs.history] == [r["loss"] for r in trained.history[:2]]
            assert by_epochs.history[0]["val_ade"] != trained.history[0]["val_ade"]
    for bad in ({"ema_epochs": -1.0}, {"ema_epochs": math.inf}, {"ema_epochs": 2.0, "ema": 0.9}):
        with pytest.raises(ValueError, match="ema_epochs"):
            train.TrainOptions(**bad)


def test_base_loss_adds_the_kinematic_base_alone_to_the_loss(synth_sets, tmp_path):
    from export.model import Pishgu

    mixed = replace(OPTS, model=replace(OPTS.model, kinematic_choice="cv1,cv7,ca3", frame="heading"))
    val, obs = synth_sets["val"], torch.from_numpy(synth_sets["val"].obs)
    scenes = (torch.from_numpy(val.scene), val.n_scenes)
    # the base is the prediction without its residual: exactly the future of a model whose residual is scaled to 0
    torch.manual_seed(0)
    model = Pishgu(replace(mixed.model_config(8, 12), residual_scale=0.0)).eval()
    with torch.no_grad():
        future, base = model(obs, *scenes, with_base=True)
        torch.testing.assert_close(base, future, rtol=0, atol=0)
    run = train.fit(replace(mixed, base_loss=1.0), synth_sets["train"], val, DOM, tmp_path / "b", progress=False)
    plain = train.fit(mixed, synth_sets["train"], val, DOM, tmp_path / "p", progress=False)
    with torch.no_grad():
        future, base = run.model(obs, *scenes, with_base=True)
        torch.testing.assert_close(future, run.model(obs, *scenes))  # the same prediction, with the base beside it
    assert not torch.allclose(future, base)  # a residual was learnt
    assert all(a["val_ade"] != b["val_ade"] for a, b in zip(run.history, plain.history))  # other steps
    assert run.history[0]["loss"] > plain.history[0]["loss"]  # the base's own loss is in it
    with pytest.raises(ValueError, match="base_loss"):
        train.TrainOptions(base_loss=1.0)  # the default model has no kinematic choice
    with pytest.raises(ValueError, match="base_loss"):
        replace(mixed, base_loss=-1.0)
    with pytest.raises(ValueError, match="with_base"):  # no base without a residual over one
        Pishgu(replace(OPTS.model_config(8, 12), cv_residual=False, frame="absolute"))(obs, with_base=True)


def test_speed_balance_weighs_rare_speeds_up_and_changes_training(synth_sets, tmp_path):
    from types import SimpleNamespace

    # 30 windows at 1 m/s (bin 0) and 10 at 3 m/s (bin 1), 2.5 Hz: shares 3/4 and 1/4
    per_step = torch.tensor([1.0] * 30 + [3.0] * 10) / DOM.fps
    obs = torch.zeros(40, 8, 2)
    obs[:, :, 0] = per_step[:, None] * torch.arange(8.0)
    torch.testing.assert_close(train.recorded_speed(obs, DOM.fps), per_step * DOM.fps)
    balanced = train.SpeedWeights(SimpleNamespace(obs=obs.numpy()), DOM.fps, 1.0)
    weight = balanced(obs)
    # share^-1 normalised to mean 1: 2/3 and 2, so each bin weighs 20 windows in total
    torch.testing.assert_close(weight, torch.tensor([2 / 3] * 30 + [2.0] * 10))
    half = train.SpeedWeights(SimpleNamespace(obs=obs.numpy()), DOM.fps, 0.5)(obs)
    assert 2 / 3 < float(half[0]) < 1 < float(half[-1]) < 2
    # faster than any training window: the last bin's weight, not an index error
    fast = torch.zeros(1, 8, 2)
    fast[0, :, 0] = torch.arange(8.0) * 100
    assert float(balanced(fast)[0]) == pytest.approx(2.0)
    # a bin of one window among thousands is capped
    lone = torch.cat([obs[:1].expand(5000, 8, 2), obs[-1:]])
    capped = train.SpeedWeights(SimpleNamespace(obs=lone.numpy()), DOM.fps, 1.0)(lone)
    assert float(capped[-1]) == pytest.approx(train.SPEED_WEIGHT_CAP) and float(capped.mean()) == pytest.approx(1, 1e-3)
    # uniform weights are the plain loss
    p, t = torch.zeros(3, 4, 2), torch.rand(3, 4, 2)
    for kind in train.LOSSES:
        torch.testing.assert_close(train.loss_fn(p, t, kind, 0.1, torch.ones(3)), train.loss_fn(p, t, kind, 0.1))
    w = synth_sets["train"]  # walkers of 0.5-1.5 m/s; every third scene four times as fast (bins 1 and 2)
    fast = np.repeat(w.scene_starts[:-1] * 0 + (np.arange(w.n_scenes) % 3 == 0), np.diff(w.scene_starts))
    scale = np.where(fast, 4.0, 1.0).astype(np.float32)[:, None, None]
    w = replace(w, obs=w.obs * scale, fut=w.fut * scale)
    assert len(torch.unique(train.SpeedWeights(w, DOM.fps, 1.0)(torch.from_numpy(w.obs)))) > 1
    run = train.fit(replace(OPTS, speed_balance=1.0), w, synth_sets["val"], DOM, tmp_path / "s", progress=False)
    plain = train.fit(OPTS, w, synth_sets["val"], DOM, tmp_path / "p", progress=False)
    assert run.history[0]["val_ade"] != plain.history[0]["val_ade"]
    for bad in (-1.0, math.inf):
        with pytest.raises(ValueError, match="speed_balance"):
            train.TrainOptions(speed_balance=bad)


def test_blend_is_an_export_setting_recorded_in_the_command():
    parser = argparse.ArgumentParser()
    train.add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", "--domain", "pedestrian", "--blend", "cv7:0.2", "--shrink", "0.9"])
    command = train.command_of(args)
    assert command.endswith("--shrink 0.9 --blend cv7:0.2")
    settings = train.export_settings(command)
    assert settings == {"shrink": 0.9, "blend": ("cv7", 0.2)}
    config = train.exported_config(PishguConfig.edge(8, 12), **settings)
    assert (config.residual_scale, config.blend_baseline, config.blend_weight) == (0.9, "cv7", 0.2)
    assert train.export_settings("python -m export train --domain pedestrian") == {"shrink": None, "blend": None}
    with pytest.raises(SystemExit):  # argparse: BASELINE:WEIGHT
        parser.parse_args(["train", "--domain", "pedestrian", "--blend", "cv7"])
    with pytest.raises(ValueError, match="blend_weight"):
        train.exported_config(PishguConfig.edge(8, 12), blend=("cv7", 1.5))


def test_bend_lays_straight_lanes_onto_arcs():
    from export.data import Batch, bend_onto_arc

    t = torch.arange(40, dtype=torch.float64)[:, None]
    lanes = torch.stack([torch.cat([12.0 * t * 0.1, torch.full_like(t, y)], 1) for y in (-3.5, 0.0, 3.5)])
    centre, axis = torch.tensor([[5.0, 0.0]]).repeat(3, 1), torch.zeros(3, dtype=torch.float64)
    torch.testing.assert_close(bend_onto_arc(lanes, centre, axis, torch.zeros(3, dtype=torch.float64)), lanes)
    k = 1 / 150.0
    bent = bend_onto_arc(lanes, centre, axis, torch.full((3,), k, dtype=torch.float64))
    radius = (bent - torch.tensor([5.0, 150.0], dtype=torch.float64)).norm(dim=-1)  # about the circle's centre
    for lane, y in zip(radius, (-3.5, 0.0, 3.5)):
        torch.testing.assert_close(lane, torch.full_like(lane, 150.0 - y))  # each lane on its own circle
    steps = (bent[1, 1:] - bent[1, :-1]).norm(dim=-1)  # the middle lane keeps its speed (chords of 1.2 m arcs)
    torch.testing.assert_close(steps, torch.full_like(steps, 2 * 150 * math.sin(0.6 / 150)))
    # in a batch, both directions of travel share one axis, and the future continues the observed arc
    both = torch.cat([lanes[:1], lanes[1:2].flip(1)]).float()
    b = Batch(both[:, :15], both[:, 15:], torch.zeros(2, dtype=torch.long), 1)
    a = Augment(rotate=False, reflect=False, bend=0.01)(b, torch.Generator().manual_seed(3))
    whole = torch.cat([a.obs, a.fut], 1)
    turn = whole[:, 2:] - 2 * whole[:, 1:-1] + whole[:, :-2]
    assert float(turn.norm(dim=-1).min()) > 1e-4  # bent, all along
    assert not torch.allclose(a.obs, b.obs) and torch.isfinite(whole).all()



def test_bend_share_leaves_the_other_scenes_straight():
    from export.data import Batch

    t = torch.arange(40, dtype=torch.float32)[:, None]
    lane = torch.cat([1.2 * t, torch.zeros_like(t)], 1)
    scenes = torch.stack([lane + torch.tensor([0.0, 50.0 * k]) for k in range(200)])  # one straight car per scene
    b = Batch(scenes[:, :15], scenes[:, 15:], torch.arange(200), 200)
    whole = torch.cat([b.obs, b.fut], 1)

    def bent(share):
        a = Augment(rotate=False, reflect=False, bend=0.01, bend_share=share)(b, torch.Generator().manual_seed(1))
        turn = torch.cat([a.obs, a.fut], 1)
        turn = turn[:, 2:] - 2 * turn[:, 1:-1] + turn[:, :-2]
        return turn.norm(dim=-1).amax(1) > 1e-5

    assert int(bent(1.0).sum()) == 200 and int(bent(0.0).sum()) == 0
    assert 40 < int(bent(0.3).sum()) < 80  # about 30 % of the scenes
    straight = ~bent(0.3)
    a = Augment(rotate=False, reflect=False, bend=0.01, bend_share=0.3)(b, torch.Generator().manual_seed(1))
    torch.testing.assert_close(torch.cat([a.obs, a.fut], 1)[straight], whole[straight])  # untouched, not just near
    with pytest.raises(ValueError, match="aug_bend_share"):
        train.TrainOptions(aug_bend_share=-0.1)

def test_bend_accel_bounds_the_turns_of_fast_scenes_and_leaves_slow_ones():
    from export.data import Batch

    t = torch.arange(40, dtype=torch.float64)[:, None]
    speeds = torch.tensor([0.5, 1.0, 3.0], dtype=torch.float64).repeat(100)  # m per step: 5, 10, 30 m/s at 10 Hz
    scenes = torch.stack([torch.cat([v * t, torch.full_like(t, 50.0 * i)], 1) for i, v in enumerate(speeds)])
    b = Batch(scenes[:, :15], scenes[:, 15:], torch.arange(300), 300)

    def turns(accel):
        a = Augment(rotate=False, reflect=False, bend=0.01, bend_accel=accel)(b, torch.Generator().manual_seed(2))
        whole = torch.cat([a.obs, a.fut], 1)
        second = whole[:, 2:] - 2 * whole[:, 1:-1] + whole[:, :-2]  # lateral acceleration per step^2 on an arc
        return whole, second.norm(dim=-1).amax(1)

    free, free_turn = turns(0.0)
    capped, capped_turn = turns(0.02)  # 2 m/s^2 at 10 Hz: binds above sqrt(0.02 / 0.01) = 1.41 m per step
    slow, fast = speeds < 1.4, speeds > 1.4
    torch.testing.assert_close(capped[slow], free[slow])  # the same draws: slow scenes untouched
    assert float(capped_turn[fast].max()) <= 0.02 * 1.001 < float(free_turn[fast].max())
    torch.testing.assert_close(capped_turn[fast], free_turn[fast] * 0.02 / (0.01 * 9.0), rtol=1e-3, atol=1e-9)
    opts = train.TrainOptions(aug_bend=0.01, aug_bend_accel=2.0)
    assert opts.augmenter(10.0).bend_accel == pytest.approx(0.02)  # m/s^2 to per-step units
    with pytest.raises(ValueError, match="aug_bend_accel"):
        train.TrainOptions(aug_bend_accel=-1.0)


def test_stretch_scales_speeds_and_gaps_along_the_road_and_keeps_the_lanes():
    from export.data import Batch, road_axis, stretch_along

    t = torch.arange(40, dtype=torch.float64)[:, None]
    road = torch.tensor([math.cos(0.3), math.sin(0.3)], dtype=torch.float64)  # a road 0.3 rad off the x axis
    across = torch.stack([-road[1], road[0]])
    # per scene: a car at 10 m/s and its follower 20 m behind in the next lane (3.5 m across)
    cars = [t * 1.0 * road, t * 1.0 * road - 20 * road + 3.5 * across]
    scenes = torch.stack([c for _ in range(50) for c in cars])  # scenes apart by their frame index only
    fi = torch.arange(50).repeat_interleave(2)
    axis = road_axis(scenes[:, :15], scenes[:, 15:], fi, 50)
    torch.testing.assert_close(torch.remainder(axis, math.pi), torch.full((50,), 0.3, dtype=torch.float64))
    centre = scenes[:, 14].reshape(50, 2, 2).mean(1)[fi]
    same = stretch_along(scenes, centre, axis[fi], torch.ones(100, dtype=torch.float64))
    torch.testing.assert_close(same, scenes)
    b = Batch(scenes[:, :15].float(), scenes[:, 15:].float(), fi, 50)
    a = Augment(rotate=False, reflect=False, stretch=1.0)(b, torch.Generator().manual_seed(0))
    whole = torch.cat([a.obs, a.fut], 1).double()
    speed = (whole[:, 1:] - whole[:, :-1]).norm(dim=-1)  # (100, 39), constant along each track
    torch.testing.assert_close(speed, speed[:, :1].expand_as(speed), atol=1e-4, rtol=0)
    factor = speed[::2, 0]  # the leader's speed, in m per step: the scene's factor
    assert 0.5 <= float(factor.min()) and float(factor.max()) <= 2.0 and float(factor.max() - factor.min()) > 0.5
    gap = ((whole[0::2] - whole[1::2]) * road).sum(-1)  # along the road, every step
    torch.testing.assert_close(gap, 20.0 * factor[:, None].expand_as(gap), atol=1e-3, rtol=0)  # the time gap kept
    lane = ((whole[1::2] - whole[0::2]) * across).sum(-1)
    torch.testing.assert_close(lane, torch.full_like(lane, 3.5), atol=1e-3, rtol=0)  # lanes keep their width
    with pytest.raises(ValueError, match="aug_stretch"):
        train.TrainOptions(aug_stretch=-1.0)


def test_reversal_reads_whole_scenes_backwards():
    from export.data import Batch

    t = torch.arange(40, dtype=torch.float32)[:, None]
    braking = torch.cat([20 * t - 0.2 * t * t, torch.zeros_like(t)], 1)  # slows down along +x
    tracks = torch.stack([braking, braking + torch.tensor([0.0, 3.5])])
    b = Batch(tracks[:, :15], tracks[:, 15:], torch.tensor([0, 1]), 2)
    assert Augment(rotate=False, reflect=False, reverse=0.0)(b) is b
    whole = torch.cat([b.obs, b.fut], 1)
    a = Augment(rotate=False, reflect=False, reverse=1.0)(b, torch.Generator().manual_seed(0))
    torch.testing.assert_close(torch.cat([a.obs, a.fut], 1), whole.flip(1))  # every scene, each track whole
    step = a.fut[:, 1:] - a.fut[:, :-1]
    assert (step[..., 0] < 0).all() and (step[:, 1:, 0].abs() > step[:, :-1, 0].abs()).all()  # speeding up now
    mixed = [Augment(rotate=False, reflect=False, reverse=0.5)(b, torch.Generator().manual_seed(k)) for k in range(40)]
    flipped = [bool(torch.equal(m.obs[i], whole.flip(1)[i, :15])) for m in mixed for i in range(2)]
    assert 20 < sum(flipped) < 60  # about half the scenes
    with pytest.raises(ValueError, match="aug_reverse"):
        train.TrainOptions(aug_reverse=1.5)
