"""The ``dtvsfm run`` and ``dtvsfm demo`` commands, in-process, on small synthetic images."""

import argparse
import dataclasses
import json

import cv2
import numpy as np
import pytest

from dtvsfm_jax.cli.main import main
from dtvsfm_jax.cli.pipeline_options import add_pipeline_arguments, config_from_args
from dtvsfm_jax.data.images import write_image
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.errors import InputError
import dtvsfm_jax.pipeline.initial_pose as initial_pose
import dtvsfm_jax.pipeline.two_view as two_view
from dtvsfm_jax.pipeline import PipelineConfig
from dtvsfm_jax.pipeline.config import JAX_RANSAC
from dtvsfm_jax.result_writer import read_ply_vertices
from test_pipeline import NoisyGroundTruthFlow


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pair")
    pair = render_pair(11, SceneConfig(width=96, height=72))
    write_image(folder / "a.png", pair.image_r)
    write_image(folder / "b.png", pair.image_s)
    K = pair.K
    return folder, pair, [str(K[0, 0]), str(K[1, 1]), str(K[0, 2]), str(K[1, 2])]


def _error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    return err[-1]


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for command in ("demo", "run", "synth"):
        assert command in out


def test_run_writes_every_output_without_nan(pair_files, tmp_path, capsys):
    folder, pair, intrinsics = pair_files
    out = tmp_path / "out"
    status = main(["run", str(folder / "a.png"), str(folder / "b.png"), "--intrinsics", *intrinsics,
                   "--out", str(out), "--json", str(tmp_path / "summary.json"), "--refinement-iterations", "1"])
    assert status == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["scale_convention"] == "unit_translation" and not summary["failed"]
    T = np.asarray(summary["T_0to1"])
    assert abs(np.linalg.norm(T[:3, 3]) - 1) < 1e-5
    covariance = np.asarray(summary["pose_covariance"])
    assert covariance.shape == (6, 6) and len(summary["pose_covariance_tangent"]) == 6
    np.testing.assert_allclose(covariance, covariance.T, rtol=1e-6, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(covariance) > 0) and summary["flags"]["covariance_ok"]
    rotation_std = np.rad2deg(np.sqrt(np.trace(covariance[3:, 3:])))
    assert summary["rotation_std_deg"] == pytest.approx(rotation_std, rel=1e-5)
    assert 0.0 < summary["translation_direction_std_deg"] < 90.0 and summary["residual_std_px"] > 0
    for name in ("depth_r.npy", "depth_s.npy", "depth_r.png", "depth_s.png", "confidence_r.png", "confidence_s.png",
                 "flow_r2s.png", "mask_r.png", "points_r.ply"):
        assert (out / name).exists(), name
    depth = np.load(out / "depth_r.npy")
    assert depth.shape == (72, 96) and np.all(np.isfinite(depth))
    vertices = read_ply_vertices(out / "points_r.ply")
    assert len(vertices) == np.count_nonzero(depth > 0)
    np.testing.assert_allclose(vertices["z"], depth[depth > 0], rtol=1e-6)
    assert "dtvsfm: flow" in capsys.readouterr().err  # the progress display


def test_run_without_intrinsics_estimates_one_focal_and_writes_K(tmp_path, capsys, monkeypatch):
    """No --intrinsics: shared focal, K_r = K_s in pose.json, the focal within 1% of the truth (flow: the true
    flow plus noise, so that the test checks the command, not the classical flow's accuracy)."""
    pair = render_pair(5, SceneConfig(width=64, height=48))
    write_image(tmp_path / "a.png", pair.image_r)
    write_image(tmp_path / "b.png", pair.image_s)
    monkeypatch.setattr(two_view, "make_flow_backend", lambda name, **options: NoisyGroundTruthFlow(pair))
    out = tmp_path / "out"
    status = main(["run", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--out", str(out),
                   "--refinement-iterations", "0"])
    assert status == 0
    summary = json.loads((out / "pose.json").read_text())
    assert summary["calibration"] == "shared_focal" and any("no --intrinsics" in note for note in summary["notes"])
    K_r, K_s = np.asarray(summary["K_r"]), np.asarray(summary["K_s"])
    np.testing.assert_allclose(K_r, K_s)
    np.testing.assert_allclose(K_r[:2, 2], [(64 - 1) / 2, (48 - 1) / 2])  # the image centre
    assert summary["focal_r"] == K_r[0, 0] == K_r[1, 1]
    assert summary["focal_r"] == pytest.approx(pair.K[0, 0], rel=0.01)
    assert summary["flags"]["focal_source_r"] == "search" and summary["flags"]["focal_observed"] == [True]
    assert len(summary["focal_std_px"]) == 1 and np.asarray(summary["pose_covariance"]).shape == (7, 7)
    rotation_error = np.rad2deg(np.linalg.norm(cv2.Rodrigues(np.asarray(summary["R"]) @ pair.T_0to1[:3, :3].T)[0]))
    assert rotation_error < 0.3
    vertices = read_ply_vertices(out / "points_r.ply")  # back-projected with the estimated K
    depth = np.load(out / "depth_r.npy")
    v, u = np.nonzero(depth > 0)
    np.testing.assert_allclose(vertices["x"], (u - K_r[0, 2]) / K_r[0, 0] * depth[v, u], rtol=1e-4, atol=1e-6)
    captured = capsys.readouterr()
    assert "estimated K_r" in captured.out and "do not determine" not in captured.err
    assert summary["flags"]["focal_profile_determined"]
    # a flat profile: the same estimate, and a warning that the focal length is a guess
    search = initial_pose.search_focal
    monkeypatch.setattr(initial_pose, "search_focal", lambda *args, **kwargs: dataclasses.replace(
        search(*args, **kwargs), contrast=0.02, determined=False))
    assert main(["run", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--out", str(tmp_path / "flat"),
                 "--refinement-iterations", "0"]) == 0
    assert "do not determine the focal length (focal search profile contrast 0.020" in capsys.readouterr().err
    flat = json.loads((tmp_path / "flat" / "pose.json").read_text())
    assert flat["flags"]["focal_profile_determined"] is False and flat["focal_r"] == summary["focal_r"]


@pytest.mark.parametrize("arguments, message", [
    (["--calibration", "known"], "--calibration known needs --intrinsics"),
    (["--intrinsics1", "80", "80", "47.5", "35.5"], "--intrinsics1 needs --intrinsics"),
    (["--focal-prior", "0"], "--focal-prior must be a positive focal length in pixels, got 0.0"),
    (["--focal-prior", "-50"], "--focal-prior must be a positive focal length in pixels, got -50.0"),
    (["--focal-prior", "nan"], "--focal-prior must be a positive focal length in pixels, got nan"),
    (["--intrinsics", "80", "80", "47.5", "35.5", "--focal-prior", "90"],
     "--focal-prior applies only to --calibration shared_focal or two_focals"),
])
def test_calibration_options_refuse_bad_input_in_one_line(pair_files, tmp_path, capsys, arguments, message):
    folder, _, _ = pair_files
    status = main(["run", str(folder / "a.png"), str(folder / "b.png"), "--out", str(tmp_path / "x"), *arguments])
    assert status == 2 and message in _error_line(capsys)
    assert not (tmp_path / "x" / "pose.json").exists()


def test_run_resizes_a_second_image_of_another_size(pair_files, tmp_path, capsys):
    folder, pair, intrinsics = pair_files
    big = cv2.resize(pair.image_s, (192, 144))
    grey = cv2.cvtColor((255 * big).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    K = pair.K
    doubled = [str(2 * K[0, 0]), str(2 * K[1, 1]), str(2 * K[0, 2] + 0.5), str(2 * K[1, 2] + 0.5)]
    status = main(["run", str(folder / "a.png"), str(tmp_path / "grey.png"), "--intrinsics", *intrinsics,
                   "--intrinsics1", *doubled, "--out", str(tmp_path / "o"), "--refinement-iterations", "0"])
    assert status in (0, 1)
    summary = json.loads((tmp_path / "o" / "pose.json").read_text())
    assert any("resized" in note for note in summary["notes"])


@pytest.mark.parametrize("case", ["missing", "focal", "small", "resize"])
def test_bad_input_is_one_line_and_exit_2(case, pair_files, tmp_path, capsys):
    folder, pair, intrinsics = pair_files
    a, b = str(folder / "a.png"), str(folder / "b.png")
    if case == "missing":
        args = ["run", a, str(tmp_path / "nope.png"), "--intrinsics", *intrinsics]
    elif case == "focal":
        args = ["run", a, b, "--intrinsics", "0", "50", "30", "20"]
    elif case == "small":
        cv2.imwrite(str(tmp_path / "tiny.png"), np.zeros((20, 20, 3), np.uint8))
        args = ["run", str(tmp_path / "tiny.png"), b, "--intrinsics", *intrinsics]
    else:
        args = ["run", a, b, "--intrinsics", *intrinsics, "--resize", "16", "16"]
    assert main(args + ["--out", str(tmp_path / "x")]) == 2
    line = _error_line(capsys)
    assert line.startswith("dtvsfm: error:") and "Traceback" not in line
    assert not (tmp_path / "x").exists()


def test_textureless_pair_fails_with_exit_1_and_reason(pair_files, tmp_path, capsys):
    _, _, intrinsics = pair_files
    flat = np.full((72, 96, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "f0.png"), flat)
    cv2.imwrite(str(tmp_path / "f1.png"), flat)
    status = main(["run", str(tmp_path / "f0.png"), str(tmp_path / "f1.png"), "--intrinsics", *intrinsics,
                   "--out", str(tmp_path / "o"), "--json", str(tmp_path / "s.json")])
    assert status == 1
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["failed"] is True and summary["failure_reason"]
    assert not (tmp_path / "o" / "depth_r.npy").exists()


def test_demo_reports_errors_against_ground_truth(tmp_path, capsys):
    status = main(["demo", "--out", str(tmp_path / "demo"), "--json", str(tmp_path / "demo.json"),
                   "--refinement-iterations", "1"])
    assert status == 0
    evaluation = json.loads((tmp_path / "demo.json").read_text())["evaluation"]
    # The embedded default pair (seed 7, 192x144): the demo targets.
    assert evaluation["rotation_error_deg"] < 0.5 and evaluation["translation_error_deg"] < 2.0
    assert "rotation error" in capsys.readouterr().out


def test_pipeline_options_reach_the_config():
    """Every pipeline option lands in its PipelineConfig field; an unknown refinement depth is refused."""
    parser = argparse.ArgumentParser()
    add_pipeline_arguments(parser)
    config = config_from_args(parser.parse_args(
        ["--refinement-depth", "network", "--rbf-sigma", "0.5", "--ransac-polish-iterations", "0",
         "--wba-depth-start", "ones", "--refinement-iterations", "2", "--forward-only", "--ransac-seed", "4",
         "--calibration", "two_focals", "--focal-prior", "80", "--no-plane-hypotheses"]))
    assert (config.refinement.depth, config.refinement.rbf_sigma, config.ransac.polish_iterations,
            config.wba_depth_start, config.refinement.iterations, config.use_backward_flow,
            config.seed, config.wba.calibration, config.focal_prior,
            config.ransac.estimator.homography_hypotheses) == ("network", 0.5, 0, "ones", 2, False, 4, "two_focals",
                                                               80.0, False)
    assert config_from_args(parser.parse_args([])).ransac.estimator.homography_hypotheses
    # The flag reaches the classical backend that the pipeline builds.
    seeds_off = config_from_args(parser.parse_args(["--no-learned-seeds"]))
    assert not seeds_off.learned_seeds and PipelineConfig().learned_seeds
    assert not two_view.TwoViewSfM(seeds_off).flow_backend.config.learned_seeds
    assert two_view.TwoViewSfM(PipelineConfig()).flow_backend.config.learned_seeds
    assert not config_from_args(parser.parse_args(["--no-calibrated-flow"])).calibrated_flow
    assert PipelineConfig().calibrated_flow
    assert config.ransac_backend == "opencv" and config.mask == PipelineConfig().mask
    config = config_from_args(parser.parse_args(["--ransac-backend", "jax", "--ransac-polish-iterations", "7",
                                                 "--wba-iterations", "3", "--gamma", "0.2"]))
    assert config.ransac == dataclasses.replace(JAX_RANSAC, polish_iterations=7)
    assert (config.wba.solver.max_iterations, config.mask.gamma) == (3, 0.2)
    with pytest.raises(InputError, match="--ransac-method applies to the opencv RANSAC backend"):
        config_from_args(parser.parse_args(["--ransac-backend", "jax", "--ransac-method", "usac_magsac"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--refinement-depth", "stereo"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--calibration", "guess"])
    assert config_from_args(parser.parse_args([])).wba.calibration == "known"
