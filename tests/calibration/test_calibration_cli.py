"""``portcas calibrate`` end to end on files: virtual extrinsics, offline CSV, check, intrinsics."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from apps.cli import main
from libs.virtualscene.build_errors import BuildErrors, perturb_box
from portcas.box import load_box, write_box
from portcas.camera import PinholeModel, load_ocamcalib
from services.calibration.geometry import grid_points
from services.calibration.intrinsics import BoardSpec
from services.calibration.observations import write_observations
from services.calibration.synthetic import observe_points, synthetic_views


@pytest.fixture
def box_file(tmp_path):
    path = tmp_path / "box.toml"
    write_box(load_box(), path)
    return path


def _calibrate(*args: object) -> int:
    """``portcas calibrate ARGS...`` in-process (paths and numbers as they are)."""
    return main(["calibrate", *map(str, args)])


def _json(capsys) -> dict:
    return json.loads(capsys.readouterr().out)


def test_virtual_extrinsics_writes_the_box_keeps_a_backup_and_reports_held_out_error(
    box_file, tmp_path, capsys
) -> None:
    """--virtual: 2 deg / 5 mm as-built box; after <= 1 mm held out; the old file is kept."""
    before = box_file.read_text()
    rc = _calibrate(
        "extrinsics",
        "--box",
        box_file,
        "--virtual",
        "--seed",
        "2",
        "--json",
        "--save-observations",
        tmp_path / "obs.csv",
    )
    assert rc == 0
    rep = _json(capsys)
    assert rep["holdout_after"]["mean_mm"] <= 1.0 < rep["holdout_before"]["mean_mm"]
    assert rep["backup"] and (tmp_path / "box.toml.bak-1").read_text() == before
    for err in rep["virtual_pose_error"]:
        assert err["rotation_deg"] < 0.3 and err["position_mm"] < 1.5
    assert (tmp_path / "obs.csv").exists()
    # The written box differs from the nominal one and still loads.
    assert not np.allclose(
        load_box(box_file).cameras[0].pose.position_mm, load_box(None).cameras[0].pose.position_mm
    )


def test_check_prints_before_and_after_tables_and_writes_the_fig9_plot(
    box_file, tmp_path, capsys
) -> None:
    """check --before: both boxes on the same virtual grid; fig9.png written."""
    truth = perturb_box(load_box(box_file), BuildErrors(2.0, 5.0), seed=4)
    truth_file = tmp_path / "truth.toml"
    write_box(truth, truth_file)
    obs = observe_points(truth, grid_points((0.0, 20.0)), 0.3, seed=3)
    write_observations(obs, tmp_path / "obs.csv")
    assert (
        _calibrate(
            "extrinsics", "--box", box_file, "--observations", tmp_path / "obs.csv", "--json"
        )
        == 0
    )
    capsys.readouterr()
    rc = _calibrate(
        "check",
        "--box",
        box_file,
        "--before",
        tmp_path / "box.toml.bak-1",
        "--truth-box",
        truth_file,
        "--plots",
        tmp_path / "plots",
        "--json",
    )
    assert rc == 0
    rep = _json(capsys)
    assert rep["tables"]["after"]["mean_mm"] < 0.5
    assert rep["tables"]["before"]["mean_mm"] > 2.0
    assert rep["tables"]["after"]["n_points"] == 25
    img = cv2.imread(str(tmp_path / "plots" / "fig9.png"))
    assert img is not None and img.shape[0] > 400
    rc = _calibrate("check", "--box", box_file, "--truth-box", truth_file)
    assert rc == 0
    out = capsys.readouterr().out
    assert "3-D" in out and "±" in out


def test_a_blind_camera_exits_with_an_error_and_leaves_the_box_file_alone(
    box_file, tmp_path, capsys
) -> None:
    """Observations without cam2: exit 2, message names cam2, no file written or backed up."""
    truth = perturb_box(load_box(box_file), BuildErrors(2.0, 5.0), seed=4)
    obs = observe_points(truth, grid_points((0.0, 20.0)), 0.3)
    obs.uv_px[2] = np.nan
    write_observations(obs, tmp_path / "obs.csv")
    before = box_file.read_text()
    rc = _calibrate("extrinsics", "--box", box_file, "--observations", tmp_path / "obs.csv")
    assert rc == 2
    assert "cam2" in capsys.readouterr().err
    assert box_file.read_text() == before
    assert not (tmp_path / "box.toml.bak-1").exists()


def test_intrinsics_from_an_image_folder_writes_ocamcalib_and_updates_the_box(
    box_file, tmp_path, capsys
) -> None:
    """A folder of rendered board images -> calib_results.txt that loads, and the box's camera."""
    truth = PinholeModel(1280, 720, 900.0, 900.0, 645.0, 362.0, (-0.05, 0.02, 0.0, 0.0, 0.0))
    folder = tmp_path / "views"
    folder.mkdir()
    for i, img in enumerate(synthetic_views(truth, BoardSpec(9, 6, 20.0), 10, seed=5)):
        cv2.imwrite(str(folder / f"img{i:02d}.png"), img)
    cv2.imwrite(str(folder / "img99.png"), np.full((720, 1280), 128, np.uint8))  # no board
    rc = _calibrate(
        "intrinsics",
        "--camera",
        "cam1",
        "--source",
        folder,
        "--out",
        tmp_path / "out",
        "--box",
        box_file,
        "--zero-tangent",
        "--json",
    )
    assert rc == 0
    rep = _json(capsys)
    assert rep["n_used"] == 10 and rep["n_views"] == 11
    assert rep["ocam_round_trip_px"] <= 0.01
    ocam = load_ocamcalib(tmp_path / "out" / "calib_results.txt")
    assert ocam.width_px == 1280 and ocam.height_px == 720
    cam = load_box(box_file).camera("cam1")
    assert isinstance(cam.model, PinholeModel)
    assert cam.model.fx_px == pytest.approx(900.0, rel=0.005)
    assert cam.model.cx_px == pytest.approx(645.0, abs=2.0)
    assert load_box(box_file).camera("cam0").model == load_box(None).camera("cam0").model


def test_intrinsics_with_too_few_views_exits_with_a_clear_error(tmp_path, capsys) -> None:
    """Two board images are not enough; exit 2 with the number needed."""
    truth = PinholeModel(1280, 720, 900.0, 900.0, 645.0, 362.0)
    folder = tmp_path / "views"
    folder.mkdir()
    for i, img in enumerate(synthetic_views(truth, BoardSpec(9, 6, 20.0), 2, seed=5)):
        cv2.imwrite(str(folder / f"img{i:02d}.png"), img)
    rc = _calibrate("intrinsics", "--camera", "cam0", "--source", folder, "--out", tmp_path / "out")
    assert rc == 2
    assert "at least 6" in capsys.readouterr().err


def test_as_built_writes_a_perturbed_box(box_file, tmp_path) -> None:
    """as-built: every camera 2 deg / 5 mm off the nominal box."""
    out = tmp_path / "truth.toml"
    assert _calibrate("as-built", "--box", box_file, "--out", out, "--seed", "9") == 0
    nominal, truth = load_box(box_file), load_box(out)
    for a, b in zip(nominal.cameras, truth.cameras, strict=True):
        assert np.linalg.norm(a.pose.position_mm - b.pose.position_mm) == pytest.approx(5.0)


def test_intrinsics_from_a_video_keeps_still_distinct_views(tmp_path, capsys) -> None:
    """A video where the board rests at 8 places (3 frames each): 8 views kept, coverage shown."""
    truth = PinholeModel(640, 480, 600.0, 600.0, 322.0, 236.0, (-0.03, 0.0, 0.0, 0.0, 0.0))
    video = tmp_path / "board.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480), False)
    assert w.isOpened()
    for img in synthetic_views(truth, BoardSpec(9, 6, 10.0), 8, seed=3):
        for _ in range(3):
            w.write(img)
    w.release()
    rc = _calibrate(
        "intrinsics",
        "--camera",
        "cam0",
        "--source",
        video,
        "--views",
        "20",
        "--board",
        "9x6",
        "--square-mm",
        "10",
        "--out",
        tmp_path / "out",
        "--json",
    )
    err = capsys.readouterr()
    assert rc == 0, err.err
    rep = json.loads(err.out)
    assert rep["n_views"] == 8
    assert "view 8/20 kept" in err.err and "corners per image region" in err.err
    assert rep["model"]["fx_px"] == pytest.approx(600.0, rel=0.01)


def test_virtual_intrinsics_finds_a_hidden_principal_point_shift(tmp_path, capsys) -> None:
    """--source virtual with a 15 px principal point error: recovered within 2 px, focal 0.5 %."""
    rc = _calibrate(
        "intrinsics",
        "--camera",
        "cam0",
        "--source",
        "virtual",
        "--views",
        "15",
        "--virtual-principal-point-px",
        "15",
        "--seed",
        "2",
        "--out",
        tmp_path,
        "--json",
    )
    assert rc == 0
    cap = capsys.readouterr()
    m = re.search(r"principal point \(([-\d.]+), ([-\d.]+)\) px", cap.err)
    assert m is not None
    rep = json.loads(cap.out)
    nominal = load_box(None).camera("cam0").model
    assert rep["model"]["cx_px"] == pytest.approx(float(m.group(1)), abs=2.0)
    assert rep["model"]["cy_px"] == pytest.approx(float(m.group(2)), abs=2.0)
    assert np.hypot(
        float(m.group(1)) - nominal.cx_px, float(m.group(2)) - nominal.cy_px
    ) == pytest.approx(15.0, abs=0.01)
    assert rep["model"]["fx_px"] == pytest.approx(nominal.fx_px, rel=0.005)


def test_extrinsics_plots_before_and_after(box_file, tmp_path, capsys) -> None:
    """--plots writes fig9_extrinsics.png; --dry-run leaves the box file alone."""
    before = box_file.read_text()
    rc = _calibrate(
        "extrinsics", "--box", box_file, "--virtual", "--dry-run", "--plots", tmp_path / "p"
    )
    assert rc == 0
    assert "dry run" in capsys.readouterr().out
    assert cv2.imread(str(tmp_path / "p" / "fig9_extrinsics.png")) is not None
    assert box_file.read_text() == before


def test_each_step_gets_one_frozen_config_carrying_every_flag(tmp_path) -> None:
    """The arguments are read once; --refine-focal and the as-built errors reach the step."""
    import dataclasses

    from apps.cli import build_parser
    from portcas.errors import ConfigError
    from services.calibration.cli import AsBuiltConfig, ExtrinsicsConfig, config_from_args

    parse = build_parser("calibrate").parse_args
    box = str(tmp_path / "b.toml")
    flags = ["--virtual", "--refine-focal", "--heights", "0,20", "--rotation-deg", "3"]
    zenoh = ["--connect", "tcp/127.0.0.1:7999"]
    cfg = config_from_args(parse(["calibrate", "extrinsics", "--box", box, *flags, *zenoh]))
    assert isinstance(cfg, ExtrinsicsConfig)
    assert cfg.refine_focal and cfg.known.heights == "0,20" and cfg.virtual is not None
    assert cfg.virtual.rotation_deg == 3.0 and cfg.virtual.position_mm == 5.0
    assert cfg.live.zenoh.connect == ("tcp/127.0.0.1:7999",)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.dry_run = True  # type: ignore[misc]
    built = config_from_args(parse(["calibrate", "as-built", "--out", box, "--seed", "4"]))
    assert isinstance(built, AsBuiltConfig) and built.as_built.seed == 4
    with pytest.raises(ConfigError, match="holdout"):
        config_from_args(parse(["calibrate", "extrinsics", "--box", box, "--holdout-every", "-1"]))
