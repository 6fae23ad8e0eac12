"""``coflex animate``: the files it writes, the frame geometry against the plant, bad inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from coflex.controller import Controller, ControllerConfig, Measurements
from coflex.fmus.master import write_table_csv
from coflex.hil.adapter import TABLE_COLUMNS
from coflex.plant import Plant, default_parameters
from coflex.plant.kinematics import arm_geometry, compose, link
from PIL import Image

from coflex import animate
from coflex.cli import build_parser
from coflex.cli import main as cli_main

PAYLOAD_LENGTH = 0.598  # m, testbed.md: joint 3 to joint 4
PERIOD = 0.002  # s
ROWS = 51  # 0.1 s of closed loop


@pytest.fixture(scope="module")
def closed_loop():
    """0.1 s of the adaptive controller on the 2-mode plant (exact signals, true payload pose
    fed back): the rows a recording holds, and the plant's state at the last one."""
    plant = Plant(default_parameters(modes_per_beam=2))
    controller = Controller(ControllerConfig(mode="adaptive", ideal_payload_sensor=True))
    rows = []
    for k in range(ROWS):
        out = plant.outputs()
        command = controller.step(Measurements(out.theta, out.omega, out.strain, out.payload_pose, out.payload_rate))
        rows.append((k * PERIOD, out, command))
        if k < ROWS - 1:
            plant.step(PERIOD, command.tau)
    return rows, plant


def _table(names, values):
    table = np.zeros(len(values), dtype=[(n, np.float64) for n in names])
    for name, column in zip(names, np.array(values).T):
        table[name] = column
    return table


@pytest.fixture(scope="module")
def cosim_csv(closed_loop, tmp_path_factory):
    """The closed loop as a ``coflex run`` result table (its columns, the plant's and the controller's)."""
    rows, _ = closed_loop
    names = (["time"] + [f"Controller.tau_{n}" for n in range(1, 7)]
             + [f"Plant.theta_{n}" for n in range(1, 7)] + [f"Plant.strain_{k}" for k in range(1, 9)]
             + ["Plant.payload_x", "Plant.payload_y", "Plant.payload_phi"])
    values = [[t, *c.tau, *o.theta, *o.strain, *o.payload_pose] for t, o, c in rows]
    return write_table_csv(tmp_path_factory.mktemp("cosim") / "adaptive.csv", _table(names, values))


@pytest.fixture(scope="module")
def hil_csv(closed_loop, tmp_path_factory):
    """The closed loop as a ``coflex hil`` record (hil.adapter.TABLE_COLUMNS), the first row
    without a sample yet (NaN, as a cycle without sensors leaves it)."""
    rows, _ = closed_loop
    values = [[k, t, 1.0, 1e-4, 5e-5, *o.theta, *o.omega, *o.strain, *c.tau, *c.desired_pose,
               *c.estimated_pose, *c.a_hat] for k, (t, o, c) in enumerate(rows)]
    values[0][5:] = [math.nan] * (len(TABLE_COLUMNS) - 5)
    return write_table_csv(tmp_path_factory.mktemp("hil") / "hil.csv", _table(TABLE_COLUMNS, values))


def _frames(path) -> int:
    with Image.open(path) as image:
        return image.n_frames


# -- the files -------------------------------------------------------------------------------
def test_a_run_table_becomes_a_gif_with_one_frame_per_drawn_row(cosim_csv, tmp_path):
    out = animate.animate_file(cosim_csv, tmp_path / "run.gif", every=5)
    assert _frames(out) == len(range(0, ROWS, 5))


def test_by_default_the_gif_plays_in_real_time_beside_its_table(cosim_csv):
    out = animate.animate_file(cosim_csv, fps=25)  # every 1 / (25 Hz x 2 ms) = 20 rows
    assert out == cosim_csv.with_suffix(".gif")
    assert _frames(out) == len(range(0, ROWS, 20))


def test_a_hil_record_becomes_a_gif_through_the_command(hil_csv, tmp_path, capsys):
    out = tmp_path / "hil.gif"
    assert cli_main(["animate", str(hil_csv), "--out", str(out), "--every", "10", "--exaggerate", "5"]) == 0
    assert f"animation: {out}" in capsys.readouterr().out
    assert _frames(out) == len(range(0, ROWS - 1, 10))  # the NaN row is dropped


def test_a_hil_record_has_its_payload_pose_computed_from_encoders_and_gauges(hil_csv, closed_loop):
    rows, _ = closed_loop
    recording = animate.read_recording(hil_csv)
    assert recording.kind == "hil"
    assert "computed" in recording.note
    plant_pose = np.array([o.payload_pose for _, o, _ in rows[1:]])
    np.testing.assert_allclose(recording.payload_pose, plant_pose, rtol=0, atol=1e-9)
    np.testing.assert_allclose(recording.desired_pose, [c.desired_pose for _, _, c in rows[1:]], rtol=0, atol=0)


def test_a_run_table_takes_the_desired_pose_at_each_rows_time(cosim_csv, closed_loop):
    rows, _ = closed_loop
    recording = animate.read_recording(cosim_csv)
    assert recording.kind == "co-simulation" and recording.note == ""
    np.testing.assert_allclose(recording.desired_pose, [c.desired_pose for _, _, c in rows], rtol=0, atol=1e-12)


def test_run_animate_is_an_option_off_by_default():
    assert build_parser().parse_args(["run"]).animate is False
    assert build_parser().parse_args(["run", "--animate"]).animate is True


# -- the frame against the plant ---------------------------------------------------------------
def _deflected_plant() -> Plant:
    plant = Plant(default_parameters(modes_per_beam=2))
    q = np.array([4e-3, -1.5e-3, -3e-3, 1e-3, 2.5e-3, 0.5e-3, -2e-3, -1e-3])
    plant.reset(payload_pose=[-0.28, 0.84, 0.06], elastic=q)
    return plant


@pytest.fixture(params=["reset with deflected beams", "after closed-loop steps"])
def known_plant(request, closed_loop):
    return _deflected_plant() if request.param.startswith("reset") else closed_loop[1]


def _state(plant: Plant) -> animate.FrameState:
    out = plant.outputs()
    return animate.FrameState(out.time, out.theta, out.strain, out.payload_pose, np.array([-0.3, 0.75, 0.0]))


def _draw(state, exaggeration):
    from matplotlib.figure import Figure

    artists = animate.create_artists(Figure().add_subplot())
    animate.draw_frame(artists, state, exaggeration)
    return artists


def _link_ends(plant: Plant) -> list[tuple[np.ndarray, np.ndarray]]:
    """(start, end) of each body B1, B2, B5, B4 in the world by the plant's link transforms on
    the plant's own modal coordinates."""
    model, z, theta = plant.model, plant.get_state().z, plant.outputs().theta
    ends = []
    for arm, joints in enumerate(((1, 2), (6, 5))):
        geometry = arm_geometry(model, arm)
        q_arm = np.ascontiguousarray(z[3 + 4 * arm:7 + 4 * arm])
        frame = (*model.base[arm], 0.0)
        for k, joint in enumerate(joints):
            start = np.array(frame[:2])
            frame = compose(compose(frame, (0.0, 0.0, theta[joint - 1])), link(geometry, k, q_arm))
            ends.append((start, np.array(frame[:2])))
    return ends


def test_the_payload_is_drawn_at_its_pose(known_plant):
    state = _state(known_plant)
    artists = _draw(state, 1.0)
    x, y, phi = state.payload_pose
    along = 0.5 * PAYLOAD_LENGTH * np.array([math.cos(phi), math.sin(phi)])
    across = 0.5 * animate.PAYLOAD_WIDTH * np.array([-math.sin(phi), math.cos(phi)])
    centre = np.array([x, y])
    corners = [centre + along + across, centre - along + across, centre - along - across, centre + along - across]
    np.testing.assert_allclose(artists.payload.get_xy()[:4], corners, rtol=0, atol=1e-9)


def test_each_drawn_body_runs_from_joint_to_joint_of_the_plants_kinematics(known_plant):
    artists = _draw(_state(known_plant), 1.0)
    for line, (start, end) in zip(artists.bodies, _link_ends(known_plant)):
        points = np.column_stack(line.get_data())
        np.testing.assert_allclose(points[0], start, rtol=0, atol=1e-9)
        np.testing.assert_allclose(points[-1], end, rtol=0, atol=1e-9)


def test_the_wrists_hold_the_payload_where_the_plant_says(known_plant):
    x, y, phi = known_plant.outputs().payload_pose
    half = 0.5 * PAYLOAD_LENGTH * np.array([math.cos(phi), math.sin(phi)])
    joints = np.column_stack(_draw(_state(known_plant), 1.0).joints.get_data())
    np.testing.assert_allclose(joints[2], [x, y] + half, rtol=0, atol=1e-9)  # joint 3
    np.testing.assert_allclose(joints[3], [x, y] - half, rtol=0, atol=1e-9)  # joint 4


def test_the_gauges_give_the_plants_modal_coordinates(known_plant):
    q = animate.modal_coordinates(known_plant.model, known_plant.outputs().strain)
    np.testing.assert_allclose(q.ravel(), known_plant.get_state().z[3:], rtol=1e-9, atol=1e-15)


def test_exaggeration_scales_the_bending_and_keeps_the_joints():
    plant = _deflected_plant()
    true, bent = _draw(_state(plant), 1.0), _draw(_state(plant), 20.0)
    np.testing.assert_allclose(bent.joints.get_data(), true.joints.get_data(), rtol=0, atol=1e-12)
    for line_1, line_20 in zip(true.bodies, bent.bodies):
        p1, p20 = np.column_stack(line_1.get_data()), np.column_stack(line_20.get_data())
        chord = (p1[-1] - p1[0]) / np.linalg.norm(p1[-1] - p1[0])
        normal = np.array([-chord[1], chord[0]])
        offset_1, offset_20 = (p1 - p1[0]) @ normal, (p20 - p20[0]) @ normal
        assert np.max(np.abs(offset_1)) > 1e-4  # the beams are bent
        np.testing.assert_allclose(offset_20, 20.0 * offset_1, rtol=0, atol=1e-12)


def test_the_frame_says_time_and_tracking_errors():
    plant = _deflected_plant()
    state = _state(plant)
    artists = _draw(state, 20.0)
    text = artists.text.get_text()
    error = state.payload_pose - state.desired_pose
    assert f"{state.time:7.3f} s" in text
    assert f"{1e3 * math.hypot(error[0], error[1]):7.2f} mm" in text
    assert f"{1e3 * error[2]:7.2f} mrad" in text
    assert "x 20" in text


# -- bad inputs --------------------------------------------------------------------------------
def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(animate.AnimationError, match=r"nope\.csv: no such file"):
        animate.animate_file(tmp_path / "nope.csv")


def test_a_table_with_neither_set_of_columns_says_what_is_missing(tmp_path):
    path = tmp_path / "other.csv"
    path.write_text("time,a,b\n0,1,2\n")
    with pytest.raises(animate.AnimationError, match=r"neither a coflex run result table \(missing \['Plant\.theta_1'"
                       r".*nor a hil\.csv \(missing \['theta_1'"):
        animate.read_recording(path)


def test_a_table_without_rows_is_refused(cosim_csv, tmp_path):
    path = tmp_path / "empty.csv"
    path.write_text(cosim_csv.read_text().splitlines()[0] + "\n")
    with pytest.raises(animate.AnimationError, match="no rows"):
        animate.read_recording(path)


@pytest.mark.parametrize("exaggeration", [0.0, -1.0, math.nan, math.inf])
def test_a_non_positive_exaggeration_is_refused(cosim_csv, tmp_path, exaggeration):
    with pytest.raises(animate.AnimationError, match=r"exaggeration K = .*: must be a finite number > 0"):
        animate.animate_file(cosim_csv, tmp_path / "x.gif", exaggeration=exaggeration)


def test_bad_fps_and_every_are_reported_together(cosim_csv, tmp_path):
    with pytest.raises(animate.AnimationError, match=r"fps = 0.*must be > 0; every = 0: must be"):
        animate.animate_file(cosim_csv, tmp_path / "x.gif", fps=0, every=0)


def test_an_unknown_extension_names_the_allowed_ones(cosim_csv, tmp_path):
    with pytest.raises(animate.AnimationError, match=r"unknown extension '\.png', expected one of \['\.gif', '\.mp4'\]"):
        animate.animate_file(cosim_csv, tmp_path / "x.png")


def test_mp4_without_ffmpeg_names_the_program_and_that_gif_works(cosim_csv, tmp_path, monkeypatch):
    from matplotlib import animation

    monkeypatch.setattr(animation.writers, "is_available", lambda name: False)
    with pytest.raises(animate.AnimationError, match=r"needs the program ffmpeg.*\.gif works without it"):
        animate.animate_file(cosim_csv, tmp_path / "x.mp4")
    assert not (tmp_path / "x.mp4").exists()


def test_the_command_reports_a_bad_input_as_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli_main(["animate", str(tmp_path / "nope.csv")])
    assert exit_.value.code == 2
    assert "coflex animate: error:" in capsys.readouterr().err
