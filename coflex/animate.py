"""``coflex animate``: the two arms, their beams' deflection, the payload and its desired pose,
frame by frame, from a recorded run.

Two recordings are read: a co-simulation result table of ``coflex run`` (columns
``Plant.theta_n``, ``Plant.strain_k``, ``Plant.payload_x`` ...; the desired pose is the
trajectory at each row's time, as ``coflex run``'s metrics take it) and a ``hil.csv`` of
``coflex hil`` (columns ``theta_n``, ``strain_k``, ``desired_x`` ...). A ``hil.csv`` has no
plant payload pose: it is computed from the encoder angles and the gauges through arm 1's
flexible kinematics (as the plant reports its own pose), and the frame says so.

The drawing uses the plant's model with two modes per beam: each beam's two gauges give its
two modal coordinates exactly (strain = (h/2) C q, a 2 x 2 system), the beam's shape is its
mode shapes times those, and each body is placed by the plant's own link transforms
(:func:`plant.kinematics.link`, :func:`plant.kinematics.compose`), so that at exaggeration 1
the drawing is the model's configuration. A recording of a plant with more modes per beam is
drawn as its two-mode fit to the gauges.

Exaggeration K scales each body's offsets normal to its chord (the line from its base-side to
its far-side joint) by K: the drawn curvature is K times the true one (what the gauges see),
while every joint stays where the kinematics put it, so the loop stays closed at any K. The
rigid parts stay straight, but at large K they lean and stretch visibly: the picture shows
bending, not lengths.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from coflex.plant import default_parameters
from coflex.plant.kinematics import arm_forward, arm_geometry, arm_joint_angles, compose, link
from coflex.plant.model import L_BASE, L_BEAM, L_FAR, Model, build_model
from coflex.plant.parameters import PlantParameters
from coflex.plant.testbed import ARM_BODIES, TRAJECTORY_PERIOD

if TYPE_CHECKING:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon
    from matplotlib.text import Text

EXAGGERATION = 20.0  # default K
FPS = 25  # default frames per second of the output
PAYLOAD_WIDTH = 0.05  # m, the drawn payload's width normal to its axis (a drawing choice: testbed.md gives its length only)
BEAM_POINTS = 25  # points along each drawn beam
DPI = 80
FORMATS = {".gif": "pillow", ".mp4": "ffmpeg"}  # output suffix: matplotlib animation writer

COSIM_COLUMNS = {"theta": tuple(f"Plant.theta_{n}" for n in range(1, 7)),
                 "strain": tuple(f"Plant.strain_{k}" for k in range(1, 9)),
                 "payload_pose": ("Plant.payload_x", "Plant.payload_y", "Plant.payload_phi")}
HIL_COLUMNS = {"theta": tuple(f"theta_{n}" for n in range(1, 7)),
               "strain": tuple(f"strain_{k}" for k in range(1, 9)),
               "desired_pose": ("desired_x", "desired_y", "desired_phi")}
COMPUTED_POSE_NOTE = "payload pose computed from encoders + gauges (arm 1's flexible kinematics)"


class AnimationError(ValueError):
    """A recording, option or output that cannot be animated; the message names the value and
    what is allowed."""


@dataclass(frozen=True)
class FrameState:
    """One instant to draw: joint angles 1..6 (rad), gauge strains 1..8, payload and desired
    poses (x, y, phi) and the time (s)."""

    time: float
    theta: np.ndarray
    strain: np.ndarray
    payload_pose: np.ndarray
    desired_pose: np.ndarray


@dataclass(frozen=True)
class Recording:
    """A run read from a CSV: one row per sample (rows with non-finite values dropped)."""

    source: Path
    kind: str  # "co-simulation" or "hil"
    time: np.ndarray  # (N,)
    theta: np.ndarray  # (N, 6)
    strain: np.ndarray  # (N, 8)
    payload_pose: np.ndarray  # (N, 3)
    desired_pose: np.ndarray  # (N, 3)
    note: str = ""  # said on every frame (where the payload pose comes from, a mode-count fit)

    def __len__(self) -> int:
        return len(self.time)

    def frame(self, row: int) -> FrameState:
        return FrameState(float(self.time[row]), self.theta[row], self.strain[row], self.payload_pose[row],
                          self.desired_pose[row])


@dataclass(frozen=True)
class FrameArtists:
    """What :func:`draw_frame` updates: the four bodies (B1, B2, B5, B4), the six joints, the
    payload, its desired outline, and the text."""

    bodies: tuple[Line2D, ...]
    joints: Line2D
    payload: Polygon
    desired: Polygon
    text: Text

    def all(self) -> list:
        return [*self.bodies, self.joints, self.payload, self.desired, self.text]


# -- geometry ---------------------------------------------------------------------------------
@lru_cache(maxsize=1)
def drawing_model() -> Model:
    """The testbed plant's model with two modes per beam: the two gauges fix both exactly."""
    return build_model(default_parameters())


def modal_coordinates(model: Model, strain) -> np.ndarray:
    """The modal coordinates (4, n) of the beams B1, B2, B5, B4 from gauges 1..8: each beam's
    pair reads strain = S_b q_b with S_b the plant's ``model.strain_matrix`` (2 x n), solved
    exactly for n = 2."""
    if model.n != 2:
        raise AnimationError(f"a model with {model.n} modes per beam: two gauges per beam fix exactly 2")
    pairs = np.asarray(strain, dtype=float).reshape(4, 2)
    return np.stack([np.linalg.solve(model.strain_matrix[b], pairs[b]) for b in range(4)])


def body_outline(model: Model, body: int, q_body) -> np.ndarray:
    """Body ``body`` (0..3 = B1, B2, B5, B4) as points (m, 2) in its own frame (origin at its
    base-side joint, x along its base-side part): that part, the beam deflected by its mode
    shapes, and the far-side part along the beam's tip slope, ending at the far-side joint."""
    modes = model.bodies[body].modes
    base, beam, far = model.geometry[body, [L_BASE, L_BEAM, L_FAR]]
    q_body = np.asarray(q_body, dtype=float)
    s = np.linspace(0.0, beam, BEAM_POINTS)
    beam_points = np.column_stack([base + s, modes.evaluate(s) @ q_body])
    slope = float(modes.evaluate(np.array([beam]), 1)[0] @ q_body)
    far_end = beam_points[-1] + far * np.array([math.cos(slope), math.sin(slope)])
    return np.vstack([[0.0, 0.0], beam_points, far_end])


def exaggerate(points: np.ndarray, factor: float) -> np.ndarray:
    """``points`` (from the origin to the last point, the chord) with their offsets normal to
    the chord scaled by ``factor``; both ends stay."""
    along = points[-1] / np.linalg.norm(points[-1])
    normal = np.array([-along[1], along[0]])
    return np.outer(points @ along, along) + factor * np.outer(points @ normal, normal)


def _place(frame: tuple[float, float, float], points: np.ndarray) -> np.ndarray:
    c, s = math.cos(frame[2]), math.sin(frame[2])
    return np.asarray(frame[:2]) + points @ np.array([[c, s], [-s, c]])


def arm_drawing(model: Model, theta, strain, exaggeration: float = 1.0) -> tuple[list[np.ndarray], np.ndarray]:
    """The four bodies (B1, B2, B5, B4) as world polylines and joints 1..6 (6, 2) at joint
    angles ``theta`` (1..6) and gauge strains ``strain`` (1..8), deflection scaled by
    ``exaggeration`` (the joints do not move with it)."""
    q = modal_coordinates(model, strain)
    bodies: list[np.ndarray] = []
    joints = np.zeros((6, 2))
    for arm, theta_arm in enumerate(arm_joint_angles(theta)):
        geometry = arm_geometry(model, arm)
        q_arm = np.ascontiguousarray(q[2 * arm:2 * arm + 2].ravel())
        frame = (float(model.base[arm][0]), float(model.base[arm][1]), 0.0)
        positions = [frame[:2]]
        for k in range(2):
            frame = compose(frame, (0.0, 0.0, float(theta_arm[k])))
            outline = exaggerate(body_outline(model, 2 * arm + k, q[2 * arm + k]), exaggeration)
            bodies.append(_place(frame, outline))
            frame = compose(frame, link(geometry, k, q_arm))
            positions.append(frame[:2])
        # arm 1 reaches joints 1, 2, 3; arm 2 joints 6, 5, 4
        joints[[0, 1, 2] if arm == 0 else [5, 4, 3]] = positions
    return bodies, joints


def payload_corners(pose, length: float, width: float = PAYLOAD_WIDTH) -> np.ndarray:
    """The drawn payload's corners (4, 2): a ``length`` x ``width`` rectangle about the pose's
    midpoint, its length along phi (joint 3 end first)."""
    x, y, phi = (float(v) for v in pose)
    along = np.array([math.cos(phi), math.sin(phi)]) * 0.5 * length
    normal = np.array([-math.sin(phi), math.cos(phi)]) * 0.5 * width
    centre = np.array([x, y])
    return np.array([centre + along + normal, centre - along + normal, centre - along - normal,
                     centre + along - normal])


def computed_payload_pose(model: Model, theta, strain, phi_reference: float = 0.0) -> np.ndarray:
    """The payload pose that arm 1's joint angles and beams reach (the plant reports its pose
    the same way), phi on the branch nearest ``phi_reference``."""
    q = modal_coordinates(model, strain)
    return arm_forward(model, 0, arm_joint_angles(theta)[0], q[0:2].ravel(), phi_reference).pose


# -- one frame ---------------------------------------------------------------------------------
def create_artists(ax) -> FrameArtists:
    """Empty artists on ``ax`` for :func:`draw_frame` (the text goes above the axes)."""
    from matplotlib.patches import Polygon

    colors = [f"C{arm}" for arm, names in enumerate(ARM_BODIES) for _ in names]
    bodies = tuple(ax.plot([], [], color=c, lw=3, solid_capstyle="round")[0] for c in colors)
    joints = ax.plot([], [], "o", color="k", ms=5, zorder=4)[0]
    payload = ax.add_patch(Polygon(np.zeros((4, 2)), closed=True, fc="0.6", ec="k", zorder=3))
    desired = ax.add_patch(Polygon(np.zeros((4, 2)), closed=True, fill=False, ec="C3", ls="--", zorder=3))
    text = ax.text(0.0, 1.02, "", transform=ax.transAxes, va="bottom", family="monospace", fontsize=8)
    return FrameArtists(bodies, joints, payload, desired, text)


def draw_frame(artists: FrameArtists, state: FrameState, exaggeration: float = EXAGGERATION,
               model: Model | None = None, note: str = "") -> list:
    """Set ``artists`` to ``state``: the arms with their deflection scaled by ``exaggeration``,
    the payload at its pose, the desired pose's outline, time and tracking errors (and
    ``note``); returns the artists changed."""
    model = drawing_model() if model is None else model
    bodies, joints = arm_drawing(model, state.theta, state.strain, exaggeration)
    for line, points in zip(artists.bodies, bodies):
        line.set_data(points[:, 0], points[:, 1])
    artists.joints.set_data(joints[:, 0], joints[:, 1])
    length = model.parameters.payload.length
    artists.payload.set_xy(payload_corners(state.payload_pose, length))
    artists.desired.set_xy(payload_corners(state.desired_pose, length))
    error = np.asarray(state.payload_pose, dtype=float) - np.asarray(state.desired_pose, dtype=float)
    lines = [f"t = {state.time:7.3f} s",
             f"position error    {1e3 * math.hypot(error[0], error[1]):7.2f} mm",
             f"orientation error {1e3 * math.remainder(error[2], 2 * math.pi):7.2f} mrad",
             f"deflection x {exaggeration:g}"]
    artists.text.set_text("\n".join(lines + ([note] if note else [])))
    return artists.all()


# -- recordings --------------------------------------------------------------------------------
def _missing(names: dict[str, tuple[str, ...]], header: list[str]) -> list[str]:
    return [n for group in names.values() for n in group if n not in header]


def read_recording(path: Path | str) -> Recording:
    """A ``coflex run`` result table or a ``hil.csv``, told apart by their columns."""
    path = Path(path)
    if not path.is_file():
        raise AnimationError(f"{path}: no such file (expected a coflex run result table or a hil.csv)")
    with path.open() as f:
        header = f.readline().strip().split(",")
        has_rows = any(line.strip() for line in f)
    missing = {"co-simulation": _missing(COSIM_COLUMNS, header), "hil": _missing(HIL_COLUMNS, header)}
    kind = next((k for k, m in missing.items() if not m), None)
    if kind is None or "time" not in header:
        shown = {k: m[:4] + ([f"... {len(m) - 4} more"] if len(m) > 4 else []) for k, m in missing.items()}
        raise AnimationError(f"{path}: neither a coflex run result table (missing {shown['co-simulation']}) nor a "
                             f"hil.csv (missing {shown['hil']}); both need 'time', theta 1..6 and strain 1..8")
    if not has_rows:
        raise AnimationError(f"{path}: the table has no rows")
    try:
        values = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as error:
        raise AnimationError(f"{path}: not a table of numbers below its header ({error})") from None
    column = {name: values[:, i] for i, name in enumerate(header)}

    names = HIL_COLUMNS if kind == "hil" else COSIM_COLUMNS

    def take(group: str) -> np.ndarray:
        return np.column_stack([column[n] for n in names[group]])

    time, theta, strain = column["time"], take("theta"), take("strain")
    model = drawing_model()
    if kind == "hil":
        desired = take("desired_pose")
        keep = np.isfinite(np.column_stack([time, theta, strain, desired])).all(axis=1)
        time, theta, strain, desired = time[keep], theta[keep], strain[keep], desired[keep]
        pose = np.array([computed_payload_pose(model, a, e, d[2]) for a, e, d in zip(theta, strain, desired)])
        note = COMPUTED_POSE_NOTE
    else:
        from coflex.controller import CircleTrajectory

        period, modes = _run_metadata(path)
        pose = take("payload_pose")
        keep = np.isfinite(np.column_stack([time, theta, strain, pose])).all(axis=1)
        time, theta, strain, pose = time[keep], theta[keep], strain[keep], pose[keep]
        trajectory = CircleTrajectory(period=period)
        desired = np.array([trajectory(t).pose for t in time]).reshape(-1, 3)
        note = "" if modes == model.n else f"beams: 2-mode fit to the gauges (plant: {modes} modes per beam)"
    if not len(time):
        raise AnimationError(f"{path}: no row with finite time, joint angles, strains and poses")
    return Recording(path, kind, time, theta, strain, pose.reshape(-1, 3), desired, note)


def _run_metadata(table: Path) -> tuple[float, int]:
    """The trajectory period (s) and the plant's modes per beam from the table's JSON beside
    it (``coflex run`` writes one); the defaults where there is none."""
    meta = table.with_suffix(".json")
    parameters = json.loads(meta.read_text()).get("parameters", {}) if meta.is_file() else {}
    return (float(parameters.get("Controller", {}).get("trajectory_period", TRAJECTORY_PERIOD)),
            int(parameters.get("Plant", {}).get("modes_per_beam", PlantParameters.modes_per_beam)))


# -- the animation -----------------------------------------------------------------------------
def frame_rows(recording: Recording, fps: float, every: int | None) -> range:
    """The rows drawn: every ``every``-th from the first; default so that it plays in real time
    at ``fps``."""
    if every is None:
        step = float(np.median(np.diff(recording.time))) if len(recording) > 1 else 1.0 / fps
        every = max(1, round(1.0 / (fps * step))) if step > 0 else 1
    return range(0, len(recording), every)


def _writer(out: Path, fps: float):
    from matplotlib import animation

    suffix = out.suffix.lower()
    if suffix not in FORMATS:
        raise AnimationError(f"output {out}: unknown extension {out.suffix!r}, expected one of {sorted(FORMATS)}")
    if suffix == ".mp4" and not animation.writers.is_available("ffmpeg"):
        raise AnimationError(f"output {out}: .mp4 needs the program ffmpeg, which is not installed (or not on "
                             "PATH, see matplotlib's rcParams['animation.ffmpeg_path']); .gif works without it")
    # matplotlib annotates fps as int; both writers take any positive frame rate
    writer = animation.PillowWriter if suffix == ".gif" else animation.FFMpegWriter
    return writer(fps=fps)  # type: ignore[arg-type]


def check_options(exaggeration: float, fps: float, every: int | None) -> None:
    """Every bad option at once, each with what is allowed."""
    problems = []
    if not (math.isfinite(exaggeration) and exaggeration > 0):
        problems.append(f"exaggeration K = {exaggeration!r}: must be a finite number > 0 (1 = true scale)")
    if not (math.isfinite(fps) and fps > 0):
        problems.append(f"fps = {fps!r}: must be > 0")
    if every is not None and not every >= 1:
        problems.append(f"every = {every!r}: must be a whole number of rows >= 1")
    if problems:
        raise AnimationError("; ".join(problems))


def write_animation(recording: Recording, out: Path | str, exaggeration: float = EXAGGERATION, fps: float = FPS,
                    every: int | None = None) -> Path:
    """Draw the rows :func:`frame_rows` picks into ``out`` (.gif through Pillow, .mp4 through
    ffmpeg) on the Agg canvas; returns ``out``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    check_options(exaggeration, fps, every)
    out = Path(out)
    writer = _writer(out, fps)
    rows = frame_rows(recording, fps, every)
    model = drawing_model()
    figure = Figure(figsize=(6.4, 6.4))
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    bases = np.asarray(model.base)
    ax.plot(bases[:, 0], bases[:, 1], color="0.3", lw=6, solid_capstyle="butt")  # the ground between shoulders
    ax.plot(recording.desired_pose[:, 0], recording.desired_pose[:, 1], ":", color="C3", lw=1, label="desired path")
    trace = ax.plot([], [], color="k", lw=1, label="payload centre")[0]
    artists = create_artists(ax)
    extent = [bases, recording.desired_pose[:, :2], recording.payload_pose[:, :2]]
    for row in rows:
        bodies, _ = arm_drawing(model, recording.theta[row], recording.strain[row], exaggeration)
        extent += bodies
    points = np.vstack(extent)
    low, high = points.min(axis=0) - 0.1, points.max(axis=0) + 0.1
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    figure.suptitle(f"{recording.source.name} ({recording.kind})", fontsize=9)
    figure.subplots_adjust(left=0.12, right=0.97, bottom=0.08, top=0.80)
    ax.legend(loc="lower right", fontsize=7)
    out.parent.mkdir(parents=True, exist_ok=True)
    with writer.saving(figure, str(out), dpi=DPI):
        for row in rows:
            draw_frame(artists, recording.frame(row), exaggeration, model, recording.note)
            trace.set_data(recording.payload_pose[:row + 1, 0], recording.payload_pose[:row + 1, 1])
            writer.grab_frame()
    return out


def animate_file(table: Path | str, out: Path | str | None = None, exaggeration: float = EXAGGERATION,
                 fps: float = FPS, every: int | None = None) -> Path:
    """Animate the recording ``table`` into ``out`` (default: beside it, as .gif)."""
    check_options(exaggeration, fps, every)
    table = Path(table)
    out = table.with_suffix(".gif") if out is None else Path(out)
    _writer(out, fps)  # a bad output fails before the table is read
    return write_animation(read_recording(table), out, exaggeration, fps, every)


def main(args: argparse.Namespace) -> int:
    """``coflex animate RESULT.csv``: writes the animation and prints its path."""
    out = animate_file(args.table, args.out, args.exaggerate, args.fps, args.every)
    print(f"animation: {out}")
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``coflex animate``."""
    parser.add_argument("table", metavar="RESULT.csv", help="a result table of coflex run (e.g. "
                        "results/paper/adaptive.csv) or a hil.csv of coflex hil")
    parser.add_argument("--out", metavar="FILE", help="FILE.gif (Pillow) or FILE.mp4 (needs ffmpeg) "
                        "(default: RESULT.gif beside the table)")
    parser.add_argument("--exaggerate", type=float, default=EXAGGERATION, metavar="K",
                        help=f"scale of the beams' deflection, > 0 (default: {EXAGGERATION:g}; 1 = true scale)")
    parser.add_argument("--fps", type=float, default=FPS, metavar="N", help=f"frames per second (default: {FPS})")
    parser.add_argument("--every", type=int, default=None, metavar="N",
                        help="draw every N-th row (default: as many as play the run in real time at --fps)")
