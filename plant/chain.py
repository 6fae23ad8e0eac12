"""The closed chain's kinematics in coordinate charts.

The chain is one loop of six revolute joints: ground -j1- B1 -j2- B2 -j3- payload -j4- B4 -j5-
B5 -j6- ground. Going round it (loop order j1, j2, ..., j6), each joint turns by its angle
phi (theta_1, theta_2, theta_3 for arm 1; -theta_4, -theta_5, -theta_6 for arm 2, whose angles
run from its own base outwards) and each link carries the next joint at a planar transform
(:func:`plant.kinematics.link` for the flexible bodies, whose chords follow their modal
coordinates); the product round the loop is the identity. Every chart keeps the modal
coordinates q = (q_B1, q_B2, q_B5, q_B4) as z[3:]; they differ in z[0:3]:

- The *payload chart* (home): z[0:3] = the payload pose rho. Each arm's three joint angles
  follow from rho by its inverse kinematics (:func:`plant.kinematics.inverse`), the elbows on
  the sides ``branch`` (arm 1) and ``second_branch`` (arm 2) say. Singular where either elbow
  is fully stretched or folded.
- A *joint chart*: z[0:3] = the angles of three consecutive joints of the loop (in joint
  order); the other three, the *pivot* and its neighbours, close the loop in closed form
  (:func:`plant.kinematics.solve_dyad`: the triangle of the pivot and its neighbours), on the
  side ``branch`` the loop turns at the pivot. Singular only where that triangle is flat,
  where the loop runs straight through the pivot.

The chain itself loses mobility only where it runs straight through every joint (all six on
one line); anywhere else some pivot is well bent. The plant leaves the payload chart when an
elbow's turn falls below SWITCH_BELOW (|sin|), for the joint chart whose pivot turns most,
moves the pivot likewise, and comes home once both elbows turn by HOME_ABOVE again
(:func:`next_chart`).

Rates: with the loop closure Phi(x) = pose_1(x_1) - pose_2(x_2) = 0 (the payload pose as each
arm reaches it, G_i = d pose_i / d x_i), a joint chart's dependent rates are
theta_D' = B z', B = -A_D^-1 [A_I, A_q] with A = [G_1, -G_2], and at z'' = 0 its dependent
accelerations are -A_D^-1 (h_1 - h_2), h_i the velocity-product acceleration of the payload
frame through arm i; in the payload chart each arm's theta_i' = G_itheta^-1 (rho' - G_iq q_i')
and theta_i''|_{z''=0} = -G_itheta^-1 h_i.

Indices: a joint's *loop index* is its number minus one (0..5). In the compiled functions a
chart is (pivot, branch, second_branch) with pivot the pivot's loop index or PAYLOAD; in
:class:`Chart` the pivot is the joint's number, 0 for the payload chart.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .arm_terms import NO_FRICTION, Arm, ArmInertia, JointFriction, JointStops, arm_model
from .jit import compiled_only
from .kinematics import (
    compose,
    flatten,
    forward,
    inverse,
    invert,
    link,
    solve_dyad,
    take,
    unpack_geometry,
    wrap,
    wrist_target,
)
from .model import Model

# leave a chart where its pivot's (an elbow's, for the payload chart) |sin| of turn falls below this
SWITCH_BELOW = 0.25
# back to the payload chart where both elbows turn by at least this much (|sin|: 30 deg)
HOME_ABOVE = 0.5
# below this |sin| at every joint the six joints lie on one line: the chain loses mobility
MECHANISM_SINGULAR_BELOW = 1e-3
PAYLOAD = -1  # the payload chart's pivot code in the compiled functions
ELBOWS = (1, 4)  # loop indices of arm 1's and arm 2's elbows (j2, j5)


class ChainModel(NamedTuple):
    """The two arms (arm 1 carrying the payload on its wrist) and the modes per beam."""

    arms: tuple[Arm, Arm]
    n: int


class Chart(NamedTuple):
    """A coordinate chart (see the module's description).

    ``pivot`` 0: the payload chart; ``branch``, ``second_branch``: the sides arm 1's and
    arm 2's elbows turn to (+1: counter-clockwise from the arm's upper arm to its forearm,
    as ``PlantParameters.elbow_signs``). ``pivot`` 1..6: the joint chart with that pivot
    joint; ``branch``: +1 where the loop turns counter-clockwise there (going j1 -> j6).
    """

    pivot: int
    branch: int
    second_branch: int = 0

    @property
    def dependent_joints(self) -> tuple[int, ...]:
        """The joints (numbers) whose angles follow from z."""
        if self.pivot == 0:
            return (1, 2, 3, 4, 5, 6)
        return tuple((self.pivot - 2 + k) % 6 + 1 for k in range(3))

    @property
    def independent_joints(self) -> tuple[int, ...]:
        """The joints (numbers) whose angles are z[0:3], in this order (none: the payload chart)."""
        if self.pivot == 0:
            return ()
        return tuple(sorted((self.pivot + 1 + k) % 6 + 1 for k in range(3)))

    @property
    def coordinates(self) -> tuple[str, str, str]:
        """What z[0:3] are: payload_x, payload_y, payload_phi (m, m, rad) or theta_j (rad)."""
        if self.pivot == 0:
            return ("payload_x", "payload_y", "payload_phi")
        first, second, third = self.independent_joints
        return (f"theta_{first}", f"theta_{second}", f"theta_{third}")


def chain_model(model: Model, joint_limits=None, stop_stiffness: float = 0.0,
                stop_damping: float = 0.0, angle_reference=None, friction=None) -> ChainModel:
    """The kernel's view of ``model``: arm 1 carries the payload; optional end stops
    (``joint_limits``: six (lower, upper) pairs in rad, joints 1..6); joint angles reported
    within pi of ``angle_reference`` (joints 1..6; default 0); joint friction from an
    :class:`plant.actuators.ActuatorModel` (default none)."""
    p = model.payload  # m, c_x / m, c_y / m, J about the mass centre, half length
    # the payload's frame has its x axis from j4 to j3; arm 1's wrist frame sits at j3 with its
    # x axis towards j4, so the mass centre (c_x, c_y) / m lies at (half - c_x / m, -c_y / m) there
    stops: list[JointStops | None] = [None, None]
    if joint_limits is not None:
        limits = np.asarray(joint_limits, dtype=np.float64).reshape(6, 2)
        for arm, joints in enumerate(((1, 2, 3), (6, 5, 4))):
            rows = limits[[j - 1 for j in joints]]
            stops[arm] = JointStops(tuple(rows[:, 0].tolist()), tuple(rows[:, 1].tolist()),
                                    float(stop_stiffness), float(stop_damping))
    reference = np.zeros(6) if angle_reference is None else np.asarray(angle_reference, dtype=np.float64)
    frictions = [NO_FRICTION, NO_FRICTION]
    if friction is not None and friction.has_friction:
        coulomb, viscous = friction.coulomb, friction.viscous
        for arm, joints in enumerate(((1, 2, 3), (6, 5, 4))):
            index = [j - 1 for j in joints]
            frictions[arm] = JointFriction(tuple(coulomb[index].tolist()), tuple(viscous[index].tolist()),
                                           float(friction.friction_velocity))
    arm1 = arm_model(model, 0, end_mass=p[0], end_centroid=(p[4] - p[1], -p[2]), end_inertia=p[3],
                     stops=stops[0], angle_reference=reference[[0, 1, 2]], friction=frictions[0])
    arm2 = arm_model(model, 1, stops=stops[1], angle_reference=reference[[5, 4, 3]], friction=frictions[1])
    return ChainModel((arm1, arm2), model.n)


def pack(chain: ChainModel) -> np.ndarray:
    """The chain model as one flat float64 array for the compiled entry points: numba unboxes
    one array in well under a microsecond, the named tuples of some fifty arrays in about ten.
    Layout: n, then every field of both arms in declaration order (:func:`unpack` reads it
    back)."""
    return np.array(flatten(chain.arms, [float(chain.n)]), dtype=np.float64)


@compiled_only
def _unpack_arm(data, o, n, borrow):
    geometry, o = unpack_geometry(data, o, n, borrow)
    body_mass = (data[o], data[o + 1])
    axial_moment = (data[o + 2], data[o + 3])
    axial_second_moment = (data[o + 4], data[o + 5])
    modal_moment, o = take(data, o + 6, 2 * n, borrow)
    modal_axial_moment, o = take(data, o, 2 * n, borrow)
    modal_mass, o = take(data, o, 2 * n * n, borrow)
    far_mass = (data[o], data[o + 1])
    far_moment = (data[o + 2], data[o + 3])
    far_second_moment = (data[o + 4], data[o + 5])
    end_mass = data[o + 6]
    end_moment = (data[o + 7], data[o + 8])
    end_second_moment = data[o + 9]
    rotor = (data[o + 10], data[o + 11], data[o + 12])
    stiffness, o = take(data, o + 13, 2 * n * n, borrow)
    damping, o = take(data, o, 2 * n * n, borrow)
    inertia = ArmInertia(body_mass, axial_moment, axial_second_moment, modal_moment.reshape(2, n),
                         modal_axial_moment.reshape(2, n), modal_mass.reshape(2, n, n), far_mass, far_moment,
                         far_second_moment, end_mass, end_moment, end_second_moment, rotor,
                         stiffness.reshape(2, n, n), damping.reshape(2, n, n))
    stops = JointStops((data[o], data[o + 1], data[o + 2]), (data[o + 3], data[o + 4], data[o + 5]),
                       data[o + 6], data[o + 7])
    reference = (data[o + 8], data[o + 9], data[o + 10])
    friction = JointFriction((data[o + 11], data[o + 12], data[o + 13]), (data[o + 14], data[o + 15], data[o + 16]),
                             data[o + 17])
    return Arm(geometry, inertia, stops, reference, friction), o + 18


@compiled_only
def _unpacked(data, borrow):
    n = int(data[0])
    arm1, o = _unpack_arm(data, 1, n, borrow)
    arm2, o = _unpack_arm(data, o, n, borrow)
    return ChainModel((arm1, arm2), n)


@njit(cache=True)
def unpack(data):
    """The :class:`ChainModel` that :func:`pack` flattened into ``data``: views into it."""
    return _unpacked(data, False)


@compiled_only
def borrow_chain(data):
    """:func:`unpack`'s chain model in views that count no references (:func:`plant.jit.borrowed`),
    for the kernels that evaluate it many times within the call ``data`` was given to: plain
    views all count on ``data``'s one counter, which cost some 20 % of the arithmetic, and arrays
    of their own a copy per call. Compiled code only, so none of them reaches Python."""
    return _unpacked(data, True)


@compiled_only
def arm_and_index(joint):
    """Arm (0, 1) and position in that arm's angles (arm order) of loop joint ``joint``."""
    if joint < 3:
        return 0, joint
    return 1, 5 - joint


@compiled_only
def joint_friction_law(chain, joint):
    """Loop joint ``joint``'s friction law (Coulomb torque, viscous coefficient, smoothing rate),
    read by literal indices: ``chain.arms[arm]`` with a variable index copies both arms' arrays."""
    if joint < 3:
        friction = chain.arms[0].friction
        return friction.coulomb[joint], friction.viscous[joint], friction.velocity
    friction = chain.arms[1].friction
    return friction.coulomb[5 - joint], friction.viscous[5 - joint], friction.velocity


@compiled_only
def dependent_count(pivot):
    return 6 if pivot == PAYLOAD else 3


@compiled_only
def dependent_joint(pivot, k):
    """Loop index of the chart's dependent angle k: all six in loop order for the payload
    chart, (pivot - 1, pivot, pivot + 1) for a joint chart."""
    return k if pivot == PAYLOAD else (pivot + 5 + k) % 6


@compiled_only
def independent_joint(pivot, k):
    """Loop index of z[k] (k = 0, 1, 2) in the joint chart with ``pivot``: ascending joint order."""
    a = (pivot + 2) % 6
    b = (pivot + 3) % 6
    c = (pivot + 4) % 6
    lo = min(a, min(b, c))
    hi = max(a, max(b, c))
    if k == 0:
        return lo
    if k == 2:
        return hi
    return a + b + c - lo - hi


@compiled_only
def loop_links(chain, z, links):
    """The six links' transforms round the loop (6 x 3: x, y, angle) at modal coordinates z[3:]."""
    n = chain.n
    arm1 = chain.arms[0].geometry
    arm2 = chain.arms[1].geometry
    q1 = z[3:3 + 2 * n]
    q2 = z[3 + 2 * n:3 + 4 * n]
    links[0, :] = link(arm1, 0, q1)
    links[1, :] = link(arm1, 1, q1)
    links[2, 0] = 2.0 * arm1.half_length  # the payload, from j3 to j4, turning its axis by pi
    links[2, 1] = 0.0
    links[2, 2] = math.pi
    links[3, :] = invert(link(arm2, 1, q2))  # arm 2's bodies run against the loop
    links[4, :] = invert(link(arm2, 0, q2))
    links[5, 0] = arm1.base[0] - arm2.base[0]  # ground, from j6 to j1
    links[5, 1] = arm1.base[1] - arm2.base[1]
    links[5, 2] = 0.0


@compiled_only
def _link(links, i):
    return (links[i, 0], links[i, 1], links[i, 2])


@compiled_only
def loop_angles(chain, pivot, branch, second_branch, z, links, phi):
    """The six loop angles ``phi`` in the chart (pivot, branch, second_branch) at z; returns
    False where the loop cannot close there."""
    if pivot == PAYLOAD:  # each arm's inverse kinematics on its links (arm 2's run against the loop)
        a, b, c, _, reached = solve_dyad(_link(links, 0), _link(links, 1),
                                         wrist_target(chain.arms[0].geometry, z), branch)
        phi[0] = a
        phi[1] = b
        phi[2] = c
        a, b, c, _, reached_2 = solve_dyad(invert(_link(links, 4)), invert(_link(links, 3)),
                                           wrist_target(chain.arms[1].geometry, z), second_branch)
        phi[5] = -a
        phi[4] = -b
        phi[3] = -c
        return reached and reached_2
    for k in range(3):
        joint = independent_joint(pivot, k)
        phi[joint] = z[k] if joint < 3 else -z[k]
    first = (pivot + 5) % 6  # the dependent joints: first, pivot, last
    last = (pivot + 1) % 6
    # the rest of the loop, from after the last dependent joint round to before the first
    rest = _link(links, last)
    for m in range(1, 4):
        joint = (last + m) % 6
        rest = compose(rest, (0.0, 0.0, phi[joint]))
        rest = compose(rest, _link(links, joint))
    a, b, c, _, reached = solve_dyad(_link(links, first), _link(links, pivot), invert(rest), branch)
    phi[first] = a
    phi[pivot] = b
    phi[last] = c
    return reached


@njit(cache=True)
def turning_sines(links, phi, base, out):
    """sin of the loop's turn at each joint (loop order): the triangle of a joint and its two
    neighbours is flat where it is 0. ``base``: joint 1's position."""
    points = np.empty((6, 2))
    frame = (base[0], base[1], 0.0)
    for j in range(6):
        points[j, 0] = frame[0]
        points[j, 1] = frame[1]
        frame = compose(frame, (0.0, 0.0, phi[j]))
        frame = compose(frame, _link(links, j))
    for j in range(6):
        before = (j + 5) % 6
        after = (j + 1) % 6
        ix = points[j, 0] - points[before, 0]
        iy = points[j, 1] - points[before, 1]
        ox = points[after, 0] - points[j, 0]
        oy = points[after, 1] - points[j, 1]
        out[j] = (ix * oy - iy * ox) / (math.hypot(ix, iy) * math.hypot(ox, oy))


@compiled_only
def arm_angles(chain, phi, theta):
    """Loop angles to each arm's joint angles (2 x 3, arm order), each within pi of its
    reference (the plant's initial configuration: continuous wherever a joint stays within
    180 deg of where it started)."""
    first = chain.arms[0].angle_reference  # by literal indices: chain.arms[arm] copies both arms
    second = chain.arms[1].angle_reference
    for k in range(3):
        theta[0, k] = first[k] + wrap(phi[k] - first[k])
        theta[1, k] = second[k] + wrap(-phi[5 - k] - second[k])


@compiled_only
def best_pivot(sines):
    """The joint (loop index) where the loop turns most sharply."""
    best = 0
    for j in range(1, 6):
        if abs(sines[j]) > abs(sines[best]):
            best = j
    return best


@njit(cache=True)
def chart_measure(pivot, sines):
    """How far the chart is from singular: |sin| of the turn at its pivot (the payload chart:
    at the less bent elbow)."""
    if pivot == PAYLOAD:
        return min(abs(sines[ELBOWS[0]]), abs(sines[ELBOWS[1]]))
    return abs(sines[pivot])


@njit(cache=True)
def chart_branches(pivot, sines):
    """(branch, second_branch) of the chart with ``pivot`` at a configuration with these sines."""
    if pivot == PAYLOAD:  # the elbows' sides, each seen from its own arm's base outwards
        return (1.0 if sines[ELBOWS[0]] > 0.0 else -1.0), (-1.0 if sines[ELBOWS[1]] > 0.0 else 1.0)
    return (1.0 if sines[pivot] > 0.0 else -1.0), 0.0


@compiled_only
def next_chart(pivot, sines):
    """The chart to continue in from the chart with ``pivot`` at a configuration with these
    turning sines: home where both elbows are well bent, else away from a degenerating pivot."""
    if pivot != PAYLOAD and chart_measure(PAYLOAD, sines) >= HOME_ABOVE:
        return PAYLOAD
    measure = chart_measure(pivot, sines)
    if measure >= SWITCH_BELOW:
        return pivot
    best = best_pivot(sines)
    return best if abs(sines[best]) > measure else pivot


@compiled_only
def velocity_map(pivot, n, g_theta, g_elastic, dependent_inverse, b):
    """B = d theta_D / dz (dependent_count x dof) of the chart and the inverses its
    accelerations need (joint chart: A_D^-1 in ``dependent_inverse[0]``; payload chart:
    G_itheta^-1 in ``dependent_inverse[i]``), from each arm's payload-frame Jacobians
    G_i = [g_theta_i, g_elastic_i]. Returns False where the chart is singular."""
    ndof = 3 + 4 * n
    if pivot == PAYLOAD:
        for i in range(2):
            if not _inverse3(g_theta[i], dependent_inverse[i]):
                return False
        for k in range(6):
            arm, index = arm_and_index(k)
            inv = dependent_inverse[arm]
            for c in range(ndof):
                b[k, c] = 0.0
            for r in range(3):
                b[k, r] = inv[index, r]
            for c in range(2 * n):
                acc = 0.0
                for r in range(3):
                    acc -= inv[index, r] * g_elastic[arm, r, c]
                b[k, 3 + 2 * n * arm + c] = acc
        return True
    a_dep = b[:, :3]  # B's first columns, written only after A_D is inverted
    for k in range(3):
        arm, index = arm_and_index(dependent_joint(pivot, k))
        sign = 1.0 if arm == 0 else -1.0
        for r in range(3):
            a_dep[r, k] = sign * g_theta[arm, r, index]
    inv = dependent_inverse[0]
    if not _inverse3(a_dep, inv):
        return False
    # A's columns for z: the independent joints, then arm 1's modes (G_1q), arm 2's (-G_2q)
    for c in range(ndof):
        if c < 3:
            arm, index = arm_and_index(independent_joint(pivot, c))
            sign = 1.0 if arm == 0 else -1.0
            column_0 = sign * g_theta[arm, 0, index]
            column_1 = sign * g_theta[arm, 1, index]
            column_2 = sign * g_theta[arm, 2, index]
        else:
            arm = 0 if c < 3 + 2 * n else 1
            sign = 1.0 if arm == 0 else -1.0
            column_0 = sign * g_elastic[arm, 0, c - 3 - 2 * n * arm]
            column_1 = sign * g_elastic[arm, 1, c - 3 - 2 * n * arm]
            column_2 = sign * g_elastic[arm, 2, c - 3 - 2 * n * arm]
        for k in range(3):
            b[k, c] = -(inv[k, 0] * column_0 + inv[k, 1] * column_1 + inv[k, 2] * column_2)
    return True


@compiled_only
def _inverse3(a, out):
    """out = a^-1 for a 3 x 3 matrix (adjugate); False where it is (numerically) singular."""
    det = (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
           - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
           + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))
    if not (abs(det) > 1e-14):
        return False
    out[0, 0] = (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) / det
    out[0, 1] = (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) / det
    out[0, 2] = (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) / det
    out[1, 0] = (a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]) / det
    out[1, 1] = (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) / det
    out[1, 2] = (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) / det
    out[2, 0] = (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]) / det
    out[2, 1] = (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) / det
    out[2, 2] = (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) / det
    return True


@compiled_only
def dependent_accelerations(pivot, frame_bias, dependent_inverse, out):
    """The dependent angles' accelerations at z'' = 0 (dependent_count) from the payload
    frame's velocity-product accelerations through each arm (velocity_map's inverses)."""
    if pivot == PAYLOAD:
        for k in range(6):
            arm, index = arm_and_index(k)
            acc = 0.0
            for r in range(3):
                acc -= dependent_inverse[arm, index, r] * frame_bias[arm, r]
            out[k] = acc
        return
    for k in range(3):
        acc = 0.0
        for r in range(3):
            acc -= dependent_inverse[0, k, r] * (frame_bias[0, r] - frame_bias[1, r])
        out[k] = acc


@njit(cache=True)
def joint_rates(pivot, z_rate, b, theta_rate):
    """Each arm's joint rates (2 x 3, arm order) from z' in the chart (B from velocity_map)."""
    if pivot != PAYLOAD:
        for k in range(3):
            arm, index = arm_and_index(independent_joint(pivot, k))
            theta_rate[arm, index] = z_rate[k]
    for k in range(dependent_count(pivot)):
        arm, index = arm_and_index(dependent_joint(pivot, k))
        acc = 0.0
        for c in range(z_rate.shape[0]):
            acc += b[k, c] * z_rate[c]
        theta_rate[arm, index] = acc


@compiled_only
def chart_coordinates(pivot, theta, theta_rate, pose, pose_rate, z, z_rate):
    """Overwrite z[0:3], z'[0:3] with the chart's coordinates: the payload pose and rate, or
    the independent joints' angles and rates (q and q' stay)."""
    for k in range(3):
        if pivot == PAYLOAD:
            z[k] = pose[k]
            z_rate[k] = pose_rate[k]
        else:
            arm, index = arm_and_index(independent_joint(pivot, k))
            z[k] = theta[arm, index]
            z_rate[k] = theta_rate[arm, index]


@njit(cache=True)
def from_payload(model, pose, pose_rate, elastic, elastic_rate, elbows, z, z_rate):
    """A chart and its coordinates from the payload pose and rate and the modal coordinates
    and rates, each arm's elbow on the side ``elbows`` (+1 / -1 per arm) says; ``model``: the
    chain model packed by :func:`pack`, as every entry point from Python takes it (numba's
    wrapper unboxes one array, not the chain model's nested tuples).

    Returns (status, arm, pivot, branch, second_branch, theta, sines): status 0 = OK, 1 = arm
    ``arm`` cannot reach the payload, 2 = arm ``arm`` is fully stretched or folded and the
    payload rate does not fix its joint rates, 3 = the six joints lie on one line. ``theta``:
    the joint angles (2 x 3, arm order), ``sines``: the loop's turning sines. The chart is the
    payload chart unless an elbow is too close to stretched or folded for it. ``z``,
    ``z_rate`` are filled.
    """
    chain = unpack(model)
    n = chain.n
    theta = np.zeros((2, 3))
    theta_rate = np.zeros((2, 3))
    sines = np.zeros(6)
    g_theta = np.empty((3, 3))
    g_elastic = np.zeros((3, 2 * n))
    pose_out = np.empty(3)
    for i in range(2):
        geometry = chain.arms[i].geometry
        q = elastic[2 * n * i:2 * n * (i + 1)]
        reached, _ = inverse(geometry, pose, q, elbows[i], theta[i])
        if not reached:
            return 1, i, 0, 0.0, 0.0, theta, sines
        for k in range(3):
            reference = chain.arms[i].angle_reference[k]
            theta[i, k] = reference + wrap(theta[i, k] - reference)
        forward(geometry, theta[i], q, True, 0.0, pose_out, g_theta, g_elastic)
        rhs = pose_rate.copy()
        for r in range(3):
            for c in range(2 * n):
                rhs[r] -= g_elastic[r, c] * elastic_rate[2 * n * i + c]
        if abs(np.linalg.det(g_theta)) > 1e-12:
            theta_rate[i] = np.linalg.solve(g_theta, rhs)
        elif np.max(np.abs(rhs)) > 0.0:
            return 2, i, 0, 0.0, 0.0, theta, sines
    links = np.empty((6, 3))
    z[3:] = elastic
    z_rate[3:] = elastic_rate
    loop_links(chain, z, links)
    phi = np.empty(6)
    for j in range(6):
        arm, index = arm_and_index(j)
        phi[j] = theta[arm, index] if arm == 0 else -theta[arm, index]
    turning_sines(links, phi, chain.arms[0].geometry.base, sines)
    pivot = PAYLOAD
    if chart_measure(PAYLOAD, sines) < SWITCH_BELOW:
        pivot = best_pivot(sines)
    if abs(sines[best_pivot(sines)]) < MECHANISM_SINGULAR_BELOW:
        return 3, 0, pivot, 0.0, 0.0, theta, sines
    chart_coordinates(pivot, theta, theta_rate, pose, pose_rate, z, z_rate)
    branch, second_branch = chart_branches(pivot, sines)
    return 0, 0, pivot, branch, second_branch, theta, sines
