"""calibrate-rig and localize: real AprilTag photos, simulated rigs against their
ground truth (2 and 3 cameras), per-frame pose accuracy and covariance
consistency, and bad input."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest
import yaml

from agrumi.config import load_session
from agrumi.errors import AgrumiError, ConfigError, InputError
from agrumi.evaluation import (
    interpolate_poses,
    nees,
    nees_bounds,
    rig_errors,
    trajectory_errors,
)
from agrumi.io import read_marker_poses, read_rig_json, read_tum
from agrumi.geometry import transform_from_pose


def read_reference(path) -> list[tuple[int, np.ndarray]]:
    """The AprilTag C library's corners: ``id, (x y), (x y), (x y), (x y)`` per line."""
    out = []
    for line in path.read_text().splitlines():
        if line.strip():
            tag_id, rest = line.split(",", 1)
            out.append((int(tag_id), np.array([float(v) for v in re.findall(r"[-\d.]+", rest)]).reshape(4, 2)))
    return out


def test_pupil_apriltags_reproduces_the_reference_corners(shared_data):
    """With agrumi's settings, pupil-apriltags finds the tags of the AprilTag C
    library's test photos at its corners: >= 95 % of them within 0.5 px."""
    import cv2

    from agrumi.markers import apriltag_detector

    det = apriltag_detector()
    errs, total = [], 0
    for txt in sorted((shared_data / "markers/apriltag").glob("*.txt")):
        found = [(d.tag_id, d.corners) for d in det.detect(cv2.imread(str(txt.with_suffix(".jpg")), cv2.IMREAD_GRAYSCALE))]
        for tag_id, ref in read_reference(txt):
            total += 1
            near = [np.abs(c - ref).max() for i, c in found if i == tag_id and np.abs(c - ref).max() < 5]
            errs.append(min(near) if near else np.inf)
    errs = np.array(errs)
    assert total >= 40
    assert np.mean(errs <= 0.5) >= 0.95, (np.mean(errs <= 0.5), np.sort(errs)[-5:])


@pytest.fixture(scope="module")
def rig_run(demo_result, quick_session, pristine_output, tmp_path_factory):
    """calibrate-rig on a copy of the quick session (the shared one is
    read-only), and the demo's own calibrate-rig --refine and localize, whose
    outputs are the shared session's."""
    from builders import copy_session

    from agrumi.rig import run_calibrate_rig

    plain = run_calibrate_rig(copy_session(quick_session, pristine_output, tmp_path_factory.mktemp("rig") / "s"))
    nm = dict(plain.rig)
    refined, loc = demo_result.stage_results["calibrate-rig"], demo_result.stage_results["localize"]
    truth = {n: T for n, (T, _) in read_rig_json(quick_session / "groundtruth/rig.json").items()}
    return {"nm": nm, "plain": plain, "refined": refined, "loc": loc, "truth": truth}


def test_rig_matches_the_ground_truth(rig_run):
    """Nelder-Mead puts cam1 within 1 cm and 0.5 deg of the truth (measured
    2.7 mm, 0.05 deg on the tests' 800x450 session; 9.5 mm, 0.41 deg on an
    earlier one whose 5-px tag cells left every view of tag0 ambiguous). The
    bundle adjustment over tag and body-marker corners does better (measured
    1.4 mm, 0.05 deg; 4.3 mm, 0.22 deg on the earlier session). The spread over
    layouts is in docs/benchmarks.md (sweep)."""
    nm = rig_errors(rig_run["nm"], rig_run["truth"])
    ba = rig_errors(rig_run["refined"].rig, rig_run["truth"])
    # cam0 is its mount: the world is its tag (to round-off: arccos near 1 resolves ~1e-6 deg)
    assert nm["cam0"][0] < 1e-9 and nm["cam0"][1] < 1e-5
    assert nm["cam1"][0] < 0.01 and nm["cam1"][1] < 0.5, nm
    assert ba["cam1"][0] < 0.006 and ba["cam1"][1] < 0.3, ba
    assert ba["cam1"][0] < nm["cam1"][0] and ba["cam1"][1] < nm["cam1"][1], (nm, ba)


def test_rig_json_holds_poses_and_residuals(rig_run, quick_session):
    from agrumi.io import read_json

    data = read_json(quick_session / "output/rig.json")
    for name in ("cam0", "cam1"):
        c = data["cameras"][name]
        assert np.asarray(c["T_world_cam"]).shape == (4, 4) and c["clock_offset"] is None
        r = c["residual"]
        assert r["tag_views"] >= 30 and r["frames_checked"] == 60
        assert r["tag_reprojection_px_rms"] < 1.5
    assert data["method"] == "nelder-mead + bundle adjustment"
    assert data["refine"]["body_instants"] >= 10  # the gripper's markers entered the adjustment (measured 22)



# -- how good the rig says it is ------------------------------------------------------------
def _pose_error6(T, T_true) -> np.ndarray:
    """[position m, rotation rad] of T against T_true, both in the world frame (the covariance's convention)."""
    from scipy.spatial.transform import Rotation

    return np.concatenate([T[:3, 3] - T_true[:3, 3], Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).as_rotvec()])


@pytest.mark.parametrize("which", ["plain", "refined"])
def test_rig_covariance_is_psd_zero_for_cam0_and_covers_the_true_error(rig_run, which):
    """Each run's 6x6 covariance: cam0's is zero, cam1's symmetric positive definite with a position sigma of 1 mm to
    5 cm, and cam1's true error lies within it (measured on this session: Nelder-Mead 3.1 mm / 0.04 deg against
    sigmas of 7.2 mm / 0.10 deg, the bundle adjustment 6.7 mm / 0.03 deg against 7.3 mm / 0.10 deg)."""
    from agrumi.rig import covariance_stds

    r = rig_run[which]
    assert np.array_equal(r.covariances["cam0"], np.zeros((6, 6)))
    C = r.covariances["cam1"]
    assert C.shape == (6, 6) and np.allclose(C, C.T)
    assert np.linalg.eigvalsh(C).min() > 0
    ps, rs = covariance_stds(C)
    assert 0.001 < ps < 0.05 and 0.01 < rs < 1.0, (ps, rs)
    e = _pose_error6(r.rig["cam1"], rig_run["truth"]["cam1"])
    assert np.linalg.norm(e[:3]) < 3 * ps and np.degrees(np.linalg.norm(e[3:])) < 3 * rs, (e, ps, rs)
    # in its shape too: the Mahalanobis distance of the position error, below chi-square(3)'s 99 % point
    assert e[:3] @ np.linalg.solve(C[:3, :3], e[:3]) < 11.34, (e[:3], C[:3, :3])


def test_rig_json_holds_the_covariances_and_old_files_read(rig_run, quick_session, tmp_path):
    """rig.json's cov_6x6, position_std_m and rotation_std_deg match the result; read_rig_covariances gives None
    for a rig.json without them (the ground truth's) and refuses a malformed one; read_rig_json is unchanged."""
    import json

    from agrumi.errors import FormatError
    from agrumi.io import read_json, read_rig_covariances
    from agrumi.rig import covariance_stds

    path = quick_session / "output/rig.json"
    covs = read_rig_covariances(path)
    r = rig_run["refined"]
    assert set(covs) == {"cam0", "cam1"}
    assert np.allclose(covs["cam1"], r.covariances["cam1"]) and not covs["cam0"].any()
    c = read_json(path)["cameras"]["cam1"]
    ps, rs = covariance_stds(covs["cam1"])
    assert c["position_std_m"] == pytest.approx(ps) and c["rotation_std_deg"] == pytest.approx(rs)
    rig = read_rig_json(path)  # {name: (T, clock_offset)} as before
    assert np.allclose(rig["cam1"][0], r.rig["cam1"]) and rig["cam1"][1] is None
    assert read_rig_covariances(quick_session / "groundtruth/rig.json") == {"cam0": None, "cam1": None}
    data = read_json(path)
    data["cameras"]["cam1"]["cov_6x6"] = [[1.0, 2.0], [3.0, 4.0]]
    (tmp_path / "rig.json").write_text(json.dumps(data))
    with pytest.raises(FormatError, match=r"cameras.cam1.cov_6x6 must be a symmetric 6x6 matrix"):
        read_rig_covariances(tmp_path / "rig.json")


def test_heldout_selection_keeps_the_lower_score_and_records_it(rig_run, quick_session):
    """With --refine, both methods are refitted on half the tag views and scored on the other half: the kept
    method is the one with the lower held-out RMS (the adjustment on ties within 5 %), and rig.json says which and
    both scores (measured on the tests' session: 0.372 px for the adjustment, 0.364 px for Nelder-Mead, over 94
    views: a tie, so the adjustment, whose true error is half Nelder-Mead's, is kept)."""
    from agrumi.io import read_json
    from agrumi.rig import HELDOUT_TOLERANCE, METHOD_BA, METHOD_NM

    r = rig_run["refined"]
    data = read_json(quick_session / "output/rig.json")
    sel = data["selection"]
    nm, ba = sel["heldout_px_rms"][METHOD_NM], sel["heldout_px_rms"][METHOD_BA]
    assert 0.05 < ba < 1.0 and 0.05 < nm < 1.0, sel
    assert sel["folds_fitted"] == 2 and sel["heldout_views"] == len(r.observations)
    kept = METHOD_BA if ba <= nm * (1 + HELDOUT_TOLERANCE) else METHOD_NM
    assert sel["kept"] == r.method == kept
    assert data["method"] == {"bundle adjustment": "nelder-mead + bundle adjustment", "nelder-mead": "nelder-mead"}[kept]
    assert kept == METHOD_BA  # on this session the two tie, and the adjustment is kept
    assert r.warnings == []
    assert rig_run["plain"].selection is None and rig_run["plain"].method == METHOD_NM  # no check without --refine


def test_selection_rule():
    """select_method: the adjustment unless its held-out RMS is over 5 % above Nelder-Mead's; unscored, it is kept
    with a warning."""
    from agrumi.rig import METHOD_BA, METHOD_NM, select_method

    def scores(nm, ba):
        return {"heldout_px_rms": {METHOD_NM: nm, METHOD_BA: ba}}

    assert select_method(scores(0.300, 0.250)) == (METHOD_BA, None)
    assert select_method(scores(0.300, 0.312)) == (METHOD_BA, None)  # a tie
    kept, warning = select_method(scores(0.300, 0.320))
    assert kept == METHOD_NM and "rejected" in warning and "0.320 px" in warning and "0.300 px" in warning
    kept, warning = select_method(scores(None, None))
    assert kept == METHOD_BA and "could not be checked" in warning


def test_a_worse_bundle_adjustment_is_rejected_and_said(quick_session, tmp_path, monkeypatch):
    """A bundle adjustment that lands 2 cm off (here made so) scores worse on the held-out tag views: the
    Nelder-Mead rig is kept, rig.json says so, and the warning reaches stderr even with --quiet."""
    import agrumi.localize
    import agrumi.rig as rig_module
    from typer.testing import CliRunner

    from agrumi.cli import app
    from agrumi.io import read_json

    real = rig_module.refine_rig

    def off_by_2cm(rig, *args, **kwargs):
        r, summary = real(rig, *args, **kwargs)
        r = dict(r)
        r["cam1"] = r["cam1"].copy()
        r["cam1"][:3, 3] += [0.02, 0.0, 0.0]
        return r, summary

    monkeypatch.setattr(rig_module, "refine_rig", off_by_2cm)
    monkeypatch.setattr(agrumi.localize, "shared_body_views", lambda *a, **k: ([], None))  # the tags alone, quicker
    root = _copy_with(quick_session, tmp_path, lambda cfg: None)
    plain = rig_module.run_calibrate_rig(root)
    r = rig_module.run_calibrate_rig(root, refine=True)
    assert r.method == rig_module.METHOD_NM
    assert np.allclose(r.rig["cam1"], plain.rig["cam1"])
    nm, ba = (r.selection["heldout_px_rms"][m] for m in (rig_module.METHOD_NM, rig_module.METHOD_BA))
    assert ba > 2 * nm, r.selection  # measured 3.7 px against 0.16 px
    assert len(r.warnings) == 1 and "bundle adjustment was rejected" in r.warnings[0]
    data = read_json(root / "output/rig.json")
    assert data["method"] == "nelder-mead" and data["selection"]["kept"] == "nelder-mead"
    assert data["refine"] is not None  # the adjustment ran: its summary stays
    res = CliRunner().invoke(app, ["calibrate-rig", str(root), "--refine", "--quiet"])
    assert res.exit_code == 0, res.output
    assert res.stdout == ""
    assert "warning: calibrate-rig: the bundle adjustment was rejected" in " ".join(res.stderr.split())


def _localized(quick_session):
    poses = read_marker_poses(quick_session / "output/marker_poses.csv")
    t, xyz, q = read_tum(quick_session / "groundtruth/trajectory.tum")
    gt = read_rig_json(quick_session / "groundtruth/rig.json")
    out = {}
    for cam, d in poses.items():
        m = d["n_markers"] > 0
        T = np.stack([transform_from_pose(*pq) for pq in zip(np.stack([d["x"], d["y"], d["z"]], 1)[m],
                                                             np.stack([d["qx"], d["qy"], d["qz"], d["qw"]], 1)[m])])
        ep, er, e6, inside = trajectory_errors(d["t"][m] + gt[cam][1], T, t, xyz, q)
        out[cam] = {"ep": ep, "er": er, "e6": e6, "n": d["n_markers"][m][inside], "cov": d["cov"][m][inside]}
    return poses, out


def test_marker_poses_csv_covers_every_frame(rig_run, quick_session):
    from agrumi.video import VideoReader

    poses, _ = _localized(quick_session)
    s = load_session(quick_session)
    for cam, d in poses.items():
        with VideoReader(s.path(s.config.external_cameras[cam].video)) as r:
            assert len(d["frame"]) == r.n_frames and np.array_equal(d["frame"], np.arange(r.n_frames))
        assert np.mean(d["n_markers"] > 0) > 0.5  # the gripper is in view most of the time
        ok = d["n_markers"] > 0
        assert np.isnan(d["x"][~ok]).all() and np.isfinite(d["x"][ok]).all()


def test_localize_accuracy_with_two_or_more_markers(rig_run, quick_session):
    """With at least two markers in view the median error is within 5 mm
    (measured 2.6 mm) and about half a degree (measured 0.59 deg; the issue's
    0.5 deg is met on the paper preset, docs/benchmarks.md); one marker alone
    is several times worse, the reason to carry several."""
    _, loc = _localized(quick_session)
    ep = np.concatenate([v["ep"][v["n"] >= 2] for v in loc.values()])
    er = np.concatenate([v["er"][v["n"] >= 2] for v in loc.values()])
    one = np.concatenate([v["ep"][v["n"] == 1] for v in loc.values()])
    assert len(ep) > 200
    assert np.median(ep) <= 0.005 and np.median(er) <= 0.7, (np.median(ep), np.median(er))
    assert np.median(one) > 3 * np.median(ep)


def test_edge_fitted_corners_remove_the_inward_bias(quick_session):
    """On the external views, OpenCV's SUBPIX corners of the small body markers
    sit inwards of the true ones (the marker looks smaller, so farther away);
    the edge-fitted corners do not, and are closer overall."""
    from agrumi.localize import Layout
    from agrumi.markers import aruco_detector, detect_aruco, refine_corners_by_edges
    from agrumi.video import VideoReader

    s = load_session(quick_session)
    gt = read_rig_json(quick_session / "groundtruth/rig.json")
    t, xyz, q = read_tum(quick_session / "groundtruth/trajectory.tum")
    lay, cam = Layout.from_config(s.config.gripper), s.external_camera("cam0")
    det = aruco_detector(s.config.gripper.dictionary)
    radial = {"subpix": [], "edges": []}
    err = {"subpix": [], "edges": []}
    with VideoReader(s.path(s.config.external_cameras["cam0"].video)) as r:
        for i, gray in enumerate(r.frames(gray=True)):
            if i % 3:
                continue
            p, R, inside = interpolate_poses(np.array([i / r.fps + gt["cam0"][1]]), t, xyz, q)
            if not inside[0]:
                continue
            T = np.linalg.inv(gt["cam0"][0]) @ np.block([[R[0], p[0][:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
            for mid, c in detect_aruco(det, gray).items():
                if mid not in lay.corners:
                    continue
                true, _ = cam.project(lay.corners[mid] @ T[:3, :3].T + T[:3, 3])
                out = (true - true.mean(0)) / np.linalg.norm(true - true.mean(0), axis=1, keepdims=True)
                for name, cc in (("subpix", c), ("edges", refine_corners_by_edges(gray, c))):
                    radial[name] += list(np.sum((cc - true) * out, axis=1))
                    err[name] += list(np.linalg.norm(cc - true, axis=1))
    assert len(err["edges"]) > 400
    assert np.median(radial["subpix"]) < -0.15, np.median(radial["subpix"])
    assert abs(np.median(radial["edges"])) < 0.08, np.median(radial["edges"])
    assert np.median(err["edges"]) < 0.7 * np.median(err["subpix"]), (np.median(err["edges"]), np.median(err["subpix"]))


def test_covariance_is_consistent_and_depth_is_the_weak_axis(quick_session):
    """With the true rig (so that only the PnP is judged), the average NEES of
    the multi-marker poses is of the order of its 6 degrees of freedom but
    below it (measured 4.4 here, 5.5 on the paper preset: the covariance is
    about 15 % conservative in standard deviation, so it misses the 95 %
    chi-square bounds, 5.7-6.3), and
    the covariance is largest along the camera's line of sight."""
    from agrumi.localize import localize_frames

    s = load_session(quick_session)
    gt = read_rig_json(quick_session / "groundtruth/rig.json")
    res = localize_frames(s, {n: T for n, (T, _) in gt.items()})
    t, xyz, q = read_tum(quick_session / "groundtruth/trajectory.tum")
    all_nees, ratios = [], []
    for cam in res.rows:
        ts, T, cov, _, _ = res.posed(cam, min_markers=2)
        _, _, e6, inside = trajectory_errors(ts + gt[cam][1], T, t, xyz, q)
        all_nees.append(nees(e6, cov[inside]))
        sight = T[:, :3, 3] - gt[cam][0][:3, 3]
        u = sight / np.linalg.norm(sight, axis=1, keepdims=True)
        along = np.einsum("ni,nij,nj->n", u, cov[:, :3, :3], u)
        ratios.append(along / (np.trace(cov[:, :3, :3], axis1=1, axis2=2) - along) * 2)
    e = np.concatenate(all_nees)
    lo, hi = nees_bounds(len(e))
    assert 2.5 <= e.mean() <= 9.0 and hi < 7.0, (e.mean(), lo, hi, len(e))
    assert np.median(np.concatenate(ratios)) > 4  # depth variance > 4x each lateral one


# -- three cameras ------------------------------------------------------------------------
def test_three_camera_rig(dropout_session, tmp_path):
    """The same estimate with a third camera: every camera lands within 1 cm and
    0.5 deg (Nelder-Mead over 12 parameters), and localize uses all three
    (on conftest's dropout session, which has three cameras)."""
    from builders import copy_session

    from agrumi.localize import run_localize
    from agrumi.rig import run_calibrate_rig

    root = copy_session(dropout_session, None, tmp_path / "s")
    r = run_calibrate_rig(root)
    truth = {n: T for n, (T, _) in read_rig_json(root / "groundtruth/rig.json").items()}
    errs = rig_errors(r.rig, truth)
    assert set(errs) == {"cam0", "cam1", "cam2"}
    for name, (dp, dr) in errs.items():
        assert dp < 0.01 and dr < 0.5, errs
    loc = run_localize(root)
    assert set(loc.rows) == {"cam0", "cam1", "cam2"}
    assert all(sum(x["n_markers"] > 0 for x in rows) > 50 for rows in loc.rows.values())


# -- bad input ----------------------------------------------------------------------------
def _copy_with(quick_session, tmp_path, edit) -> object:
    root = tmp_path / "s"
    shutil.copytree(quick_session, root, ignore=shutil.ignore_patterns("output"))
    cfg = yaml.safe_load((root / "session.yaml").read_text())
    edit(cfg)
    (root / "session.yaml").write_text(yaml.safe_dump(cfg))
    return root


def test_camera_that_never_sees_another_tag_is_an_error(quick_session, tmp_path):
    from agrumi.rig import run_calibrate_rig

    def edit(cfg):
        cfg["external_cameras"]["cam1"]["tag"]["id"] = 7  # a tag that is not in the scene

    root = _copy_with(quick_session, tmp_path, edit)
    with pytest.raises(InputError, match=r"camera cam0 never sees the tag of another camera \(tag36h11 ids \[7\]\) in the 60 frames checked") as e:
        run_calibrate_rig(root)
    assert "\n" not in str(e.value)
    assert not (root / "output/rig.json").exists()


def test_layout_and_intrinsics_errors(quick_session, tmp_path):
    def dup(cfg):
        cfg["gripper"]["body_markers"][1]["id"] = cfg["gripper"]["body_markers"][0]["id"]

    with pytest.raises(ConfigError, match=r"gripper.body_markers\[1\]"):
        load_session(_copy_with(quick_session, tmp_path / "a", dup))

    def no_intrinsics(cfg):
        del cfg["external_cameras"]["cam1"]["intrinsics"]

    with pytest.raises(ConfigError, match=r"external_cameras.cam1.intrinsics: required field is missing"):
        load_session(_copy_with(quick_session, tmp_path / "b", no_intrinsics))


def test_localize_needs_a_rig(quick_session, tmp_path):
    from agrumi.localize import run_localize

    root = _copy_with(quick_session, tmp_path, lambda cfg: None)
    with pytest.raises(AgrumiError, match=r"rig.json: no rig calibration \(run 'agrumi calibrate-rig"):
        run_localize(root)


def test_cli_calibrate_rig_and_localize(rig_run, quick_session, tmp_path):
    import shutil

    from typer.testing import CliRunner

    from agrumi.cli import app

    # on a copy: the shared session keeps the refined rig that later stages' tests use
    root = tmp_path / "s"
    shutil.copytree(quick_session, root)
    res = CliRunner().invoke(app, ["calibrate-rig", str(root)])
    assert res.exit_code == 0, res.output
    assert "cam1" in res.output and "rig.json" in res.output
    res = CliRunner().invoke(app, ["localize", str(root), "--quiet"])
    assert res.exit_code == 0 and res.output == ""
