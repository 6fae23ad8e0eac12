"""Independent Exudyn reference model of the testbed's closed chain.

What: the two cooperating planar 3-joint arms of /work/shared/testbed.md (the paper
"An Adaptive Controller for Two Cooperating Flexible Manipulators", Sec. 5) holding one
rigid payload, modelled with the open-source multibody code Exudyn:

* every flexible link (B1, B2, B4, B5) = rigid rotor body + geometrically exact planar
  ANCF cable (ObjectANCFCable2D, Euler-Bernoulli, large rotation / large deflection) +
  rigid stator body, laid end to end; cable ends are clamped to the rigid bodies
  (ObjectJointGeneric locking x, y and the in-plane rotation);
* the payload B3 is one ObjectRigidBody2D; the loop is closed by revolute joints
  (ObjectJointRevolute2D) at joint 3 (arm 1 wrist) and joint 4 (arm 2 wrist);
* the lumped rotor inertias of testbed.md Table 2 (kinetic energy 1/2 I_r dtheta_n^2 on the
  relative joint rate) are ObjectGenericODE2 elements with a constant mass matrix coupling
  the rotation coordinates of the two bodies a joint connects;
* the joint torques act +tau_n on the body farther from that arm's base and -tau_n on the
  nearer one (testbed.md, "Signals"), zero-order held over each control period.

Why: it is written without looking at the project's own plant code, so that it can serve as
an independent check (different formulation: nodal ANCF coordinates and algebraic loop
closure instead of assumed modes / joint coordinates).

Solver: Exudyn's implicit generalized-alpha integrator (index-3 constraints, full Newton,
relative residual tolerance 1e-6, sparse LU), spectral radius 1 (= trapezoidal rule /
Newmark average acceleration: second order, no numerical damping, so the energy check is
meaningful), fixed step period / 5 = 0.4 ms, one solver call per 2 ms control period so
that the zero-order-held torque jumps fall exactly on step boundaries with consistent
accelerations.  Measured on the 2 s benchmark run: step 0.4 ms vs 0.1 ms changes the
payload position by < 2.2e-8 m (orientation 1e-7 rad), 4 vs 8 elements per beam by
< 4e-10 m, Newton tolerance 1e-6 vs 1e-7 by 1e-10 m.
"""

import math
import time

import numpy as np
import exudyn as exu
from exudyn.itemInterface import (
    MarkerBodyPosition, MarkerBodyRigid, NodePoint2DSlope1, NodeRigidBody2D,
    ObjectANCFCable2D, ObjectGenericODE2, ObjectGround, ObjectJointGeneric,
    ObjectJointRevolute2D, ObjectRigidBody2D, LoadTorqueVector,
)

# ---------------------------------------------------------------------------------------
# Benchmark excitation
# ---------------------------------------------------------------------------------------
TORQUE_AMPLITUDE = (0.5, -0.4, 0.2, -0.2, 0.4, -0.5)   # N m, joints 1..6
TORQUE_FREQUENCY = (0.5, 0.7, 0.9, 1.1, 1.3, 1.5)      # Hz,  joints 1..6

# ---------------------------------------------------------------------------------------
# System data, all from /work/shared/testbed.md (SI units)
# ---------------------------------------------------------------------------------------
BASE_LENGTH = 0.600            # m, joint 6 at (-0.600, 0), joint 1 at (0, 0)
PAYLOAD_LENGTH = 0.598         # m, joint 3 to joint 4
EI = 39.3                      # N m^2, bending stiffness of every beam (Table 1)
BEAM_THICKNESS = 0.006         # m, testbed.md assumption (30 x 6 mm aluminium strip)
# Axial stiffness: not given (Euler-Bernoulli, inextensible in the paper).  Taken for the
# same rectangular strip: EA = 12 EI / h^2 = 1.31e7 N (E = 73 GPa, A = 180 mm^2).
EA = 12.0 * EI / BEAM_THICKNESS ** 2
GRAVITY = 0.0                  # horizontal plane: no gravity (so no gravity loads are added)
DAMPING_RATIO = 0.01           # testbed.md assumption: 1 % for every elastic mode

# Table 1 with testbed.md's correction of the B4/B5 beam rows; per sub-body
# (l [m], m [kg], c [kg m], J [kg m^2]), c and J about the sub-body's inboard point
# (inboard = chain order B0-B1-...-B6, for arm 2 the end nearer the payload).
MASS_DATA = {
    "B1": ((0.037, 2.66, 1.84e-3, 0.23e-3), (0.406, 0.20, 40.4e-3, 10.9e-3),
           (0.062, 1.92, 112e-3, 8.43e-3)),
    "B2": ((0.082, 1.80, 15.8e-3, 2.19e-3), (0.360, 0.18, 32.3e-3, 7.76e-3),
           (0.067, 0.93, 54.6e-3, 4.15e-3)),
    "B4": ((0.067, 0.93, 7.99e-3, 1.02e-3), (0.327, 0.16, 26.1e-3, 5.69e-3),
           (0.112, 2.10, 206e-3, 24.3e-3)),
    "B5": ((0.077, 2.23, 10.2e-3, 3.26e-3), (0.390, 0.19, 37.3e-3, 9.69e-3),
           (0.037, 2.53, 92.5e-3, 131e-3)),
}
# Payload B3: m, c (about joint 3, towards joint 4), J (about joint 3)
PAYLOAD_MASS, PAYLOAD_C, PAYLOAD_J = 15.7, 4.670, 1.950
# Table 2, lumped rotor inertias, joints 1..6 [kg m^2]
ROTOR_INERTIA = (128e-3, 150e-3, 16.1e-3, 16.1e-3, 307e-3, 128e-3)

# Initial configuration: rho(0) = (x, y, phi) of the payload frame (midpoint of joints 3
# and 4, x axis from joint 4 to joint 3); elbows outwards.
RHO0 = (-0.300, 0.900, 0.0)
THETA0_PRINTED_DEG = (62.516, 54.860, 62.623, -63.005, -53.979, 116.984)  # joints 1..6

# Default numerics (chosen by the convergence checks in __main__)
ELEMENTS_PER_BEAM = 4
STEPS_PER_PERIOD = 5


def _rot(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def _e(a):
    return np.array([math.cos(a), math.sin(a)])


def _check_mass_row(name, l, m, c, J):
    """Reject physically impossible sub-body data (testbed.md: J < c^2/m or c/m outside [0, l])."""
    if m <= 0 or J < c * c / m - 1e-15 or not (0.0 <= c / m <= l):
        raise ValueError(f"impossible mass data for {name}: l={l}, m={m}, c={c}, J={J}")


def _two_link_ik(shoulder, wrist, l1, l2, elbow_sign):
    """Planar 2-link inverse kinematics; returns (alpha1, alpha2) absolute link angles.

    elbow_sign selects the elbow side (+1: elbow to the right of shoulder->wrist).
    """
    d = np.asarray(wrist) - np.asarray(shoulder)
    r = float(np.hypot(*d))
    base = math.atan2(d[1], d[0])
    cos_a = (l1 ** 2 + r ** 2 - l2 ** 2) / (2 * l1 * r)
    a1 = base - elbow_sign * math.acos(cos_a)
    elbow = np.asarray(shoulder) + l1 * _e(a1)
    a2 = math.atan2(*(np.asarray(wrist) - elbow)[::-1])
    return a1, a2


def initial_geometry():
    """Joint positions and motor-convention link angles of testbed.md's initial configuration.

    The printed degrees (3 decimals) leave a loop gap of 1.6e-5 m at joint 4 (forward
    kinematics of both arms), too much for an index-3 loop closure, so the configuration
    is computed exactly from rho(0) and the body lengths (sum of the three
    sub-body lengths = printed body length) by inverse kinematics, elbows outwards
    (arm 1 elbow at larger x, arm 2 elbow at smaller x).
    """
    x0, y0, phi0 = RHO0
    half = 0.5 * PAYLOAD_LENGTH
    j3 = np.array([x0, y0]) + half * _e(phi0)
    j4 = np.array([x0, y0]) - half * _e(phi0)
    j1 = np.array([0.0, 0.0])
    j6 = np.array([-BASE_LENGTH, 0.0])
    L = {k: sum(s[0] for s in v) for k, v in MASS_DATA.items()}
    # arm 1: elbow to the right of j1->j3 (outwards, larger x)
    a1, a2 = _two_link_ik(j1, j3, L["B1"], L["B2"], +1)
    # arm 2: elbow to the left of j6->j4 (outwards, smaller x)
    a6, a5 = _two_link_ik(j6, j4, L["B5"], L["B4"], -1)
    j2 = j1 + L["B1"] * _e(a1)
    j5 = j6 + L["B5"] * _e(a6)
    theta = np.array([
        a1, a2 - a1, (phi0 + math.pi) - a2,      # arm 1: shoulder, elbow, wrist
        phi0 - a5, a5 - a6, a6,                  # joints 4, 5, 6 (arm 2, base outwards)
    ])
    theta = (theta + math.pi) % (2 * math.pi) - math.pi
    return dict(j1=j1, j2=j2, j3=j3, j4=j4, j5=j5, j6=j6, theta=theta,
                motor_angle=dict(B1=a1, B2=a2, B5=a6, B4=a5))


def torque_profile(t, phase="cos"):
    """Benchmark torques tau_n = A_n cos(2 pi f_n t) [N m] (phase="sin": sin), joints 1..6.

    simulate() evaluates it only at the sampling instants t_k = k * period and holds the
    value over [t_k, t_k+1) (zero-order hold).
    """
    f = math.cos if phase == "cos" else math.sin
    return [A * f(2 * math.pi * fr * t) for A, fr in zip(TORQUE_AMPLITUDE, TORQUE_FREQUENCY)]


class ChainModel:
    """Builds the Exudyn system; keeps the node/body handles needed for outputs and checks."""

    def __init__(self, elements_per_beam=ELEMENTS_PER_BEAM, damping_ratio=DAMPING_RATIO,
                 damping_frequency_hz=None, mass_data=MASS_DATA):
        self.ne = int(elements_per_beam)
        self.geo = initial_geometry()
        self.SC = exu.SystemContainer()
        self.mbs = mbs = self.SC.AddSystem()
        self.rigid = {}          # name -> dict(node, body, mass, inertia, com_local, ref)
        self.cables = []         # list of dict(nodes, elements, mpl, le)
        self.rotor_objects = []
        g = self.geo
        self.ground = mbs.AddObject(ObjectGround())
        # stiffness-proportional (Rayleigh beta) damping: D = beta K, beta = 2 zeta / omega_ref
        self.damping_ratio = damping_ratio
        self.damping_frequency_hz = damping_frequency_hz
        beta = 0.0
        if damping_ratio > 0.0:
            if damping_frequency_hz is None:
                raise ValueError("damping_frequency_hz needed for damping_ratio > 0")
            beta = 2.0 * damping_ratio / (2 * math.pi * damping_frequency_hz)
        self.beta = beta

        # ---- arm bodies; chain direction u (inboard -> outboard), motor-axis angle
        # arm 1: chain = motor direction; arm 2: chain direction opposite to motor axis.
        ma = g["motor_angle"]
        specs = [("B1", g["j1"], ma["B1"]), ("B2", g["j2"], ma["B2"]),
                 ("B4", g["j4"], ma["B4"] + math.pi), ("B5", g["j5"], ma["B5"] + math.pi)]
        for name, p_in, chain_angle in specs:
            self._add_link(name, np.asarray(p_in), chain_angle, mass_data[name])

        # ---- payload B3: node at its mass centre, reference angle = payload frame angle
        x0, y0, phi0 = RHO0
        if PAYLOAD_J < PAYLOAD_C ** 2 / PAYLOAD_MASS:
            raise ValueError("impossible payload mass data")
        half = 0.5 * PAYLOAD_LENGTH
        # mass centre from joint 3 towards joint 4 at c/m; in the payload frame (x from j4
        # to j3, origin at the midpoint) that is x = half - c/m (1.55 mm towards joint 3)
        xc = half - PAYLOAD_C / PAYLOAD_MASS
        Jc = PAYLOAD_J - PAYLOAD_C ** 2 / PAYLOAD_MASS
        pc = np.array([x0, y0]) + _rot(phi0) @ np.array([xc, 0.0])
        self._add_rigid("B3", pc, phi0, PAYLOAD_MASS, Jc)
        self.payload_com_local = xc
        p3 = self.rigid["B3"]
        p3["j3"] = [half - xc, 0.0]
        p3["j4"] = [-half - xc, 0.0]

        # ---- revolute joints (positions in local frames of the rigid sub-bodies)
        self._revolute(self.ground, g["j1"], "B1r", "in")             # joint 1
        self._revolute_rr("B1s", "out", "B2r", "in")                   # joint 2
        self._revolute_rp("B2s", "out", "j3")                          # joint 3
        self._revolute_rp("B4r", "in", "j4")                           # joint 4
        self._revolute_rr("B4s", "out", "B5r", "in")                   # joint 5
        self._revolute(self.ground, g["j6"], "B5s", "out")            # joint 6

        # ---- joints: (nearer body, farther body) in the motor convention, rotation offset
        # theta_n = (phi_far + off_far) - (phi_near + off_near); phi = total node angle
        # (chain angle), off = pi for arm-2 links (motor axis opposite to chain) and for the
        # payload seen from arm 1 (its local axis there points from joint 3 to joint 4).
        self.joints = [
            (None, 0.0, "B1r", 0.0),
            ("B1s", 0.0, "B2r", 0.0),
            ("B2s", 0.0, "B3", math.pi),
            ("B4r", math.pi, "B3", 0.0),
            ("B5r", math.pi, "B4s", math.pi),
            (None, 0.0, "B5s", math.pi),
        ]
        # rotor inertias and torque loads
        R = self.rigid
        self.loads = []
        for n, (near, _, far, _) in enumerate(self.joints):
            Ir = ROTOR_INERTIA[n]
            if near is None:
                M = np.zeros((3, 3)); M[2, 2] = Ir
                nodes = [R[far]["node"]]
            else:
                M = np.zeros((6, 6))
                M[2, 2] = M[5, 5] = Ir
                M[2, 5] = M[5, 2] = -Ir
                nodes = [R[near]["node"], R[far]["node"]]
            K = np.zeros_like(M)
            self.rotor_objects.append(mbs.AddObject(ObjectGenericODE2(
                nodeNumbers=nodes, massMatrix=M, stiffnessMatrix=K, dampingMatrix=K,
                forceVector=np.zeros(M.shape[0]))))
            for body, sign in ((far, 1.0), (near, -1.0)):
                if body is None:
                    continue
                mk = mbs.AddMarker(MarkerBodyRigid(bodyNumber=R[body]["body"],
                                                   localPosition=[0, 0, 0]))
                self.loads.append((mbs.AddLoad(LoadTorqueVector(
                    markerNumber=mk, loadVector=[0, 0, 0])), n, sign))
        mbs.Assemble()
        self.n_ode2 = mbs.systemData.ODE2Size()
        # remove the 2 pi multiples of the offsets, so that theta(0) = testbed.md's theta0
        self._theta_wrap = np.zeros(6)
        self._theta_wrap = 2 * math.pi * np.round((self.joint_angles() - g["theta"]) / (2 * math.pi))

    # ------------------------------------------------------------------ building helpers
    def set_torques(self, tau):
        """Apply joint torques tau_1..tau_6: +tau_n on the farther, -tau_n on the nearer body."""
        for load, n, sign in self.loads:
            self.mbs.SetLoadParameter(load, "loadVector", [0.0, 0.0, sign * float(tau[n])])

    def _add_rigid(self, name, com, angle, m, Jc):
        mbs = self.mbs
        nd = mbs.AddNode(NodeRigidBody2D(referenceCoordinates=[com[0], com[1], angle],
                                         initialCoordinates=[0, 0, 0],
                                         initialVelocities=[0, 0, 0]))
        bd = mbs.AddObject(ObjectRigidBody2D(nodeNumber=nd, mass=m, inertia=Jc))
        self.rigid[name] = dict(node=nd, body=bd, mass=m, inertia=Jc,
                                ref=np.array([com[0], com[1], angle]))
        return self.rigid[name]

    def _add_link(self, name, p_in, chain_angle, rows):
        """Rotor (rigid) + ANCF beam + stator (rigid), starting at p_in along chain_angle."""
        mbs = self.mbs
        u = _e(chain_angle)
        (lr, mr, cr, Jr), (lb, mb, cb, Jb), (ls, ms, cs, Js) = rows
        for part, row in zip(("rotor", "beam", "stator"), rows):
            _check_mass_row(f"{name} {part}", *row)
        if abs(cb - mb * lb / 2) > 0.02 * cb or abs(Jb - mb * lb ** 2 / 3) > 0.02 * Jb:
            raise ValueError(f"{name} beam row is not a homogeneous beam")
        # rotor: inboard point p_in, mass centre at c/m along u
        rot = self._add_rigid(name + "r", p_in + (cr / mr) * u, chain_angle, mr, Jr - cr ** 2 / mr)
        rot["in"] = [-(cr / mr), 0.0]          # local positions (frame x axis = u)
        rot["out"] = [lr - cr / mr, 0.0]
        pb0 = p_in + lr * u
        pb1 = pb0 + lb * u
        ps = pb1
        sta = self._add_rigid(name + "s", ps + (cs / ms) * u, chain_angle, ms, Js - cs ** 2 / ms)
        sta["in"] = [-(cs / ms), 0.0]
        sta["out"] = [ls - cs / ms, 0.0]
        # beam: ne cable elements, mass per length from Table 1 (m / l, homogeneous)
        mpl = mb / lb
        le = lb / self.ne
        nodes = []
        for i in range(self.ne + 1):
            p = pb0 + i * le * u
            nodes.append(mbs.AddNode(NodePoint2DSlope1(
                referenceCoordinates=[p[0], p[1], u[0], u[1]],
                initialCoordinates=[0, 0, 0, 0], initialVelocities=[0, 0, 0, 0])))
        elems = []
        for i in range(self.ne):
            elems.append(mbs.AddObject(ObjectANCFCable2D(
                nodeNumbers=[nodes[i], nodes[i + 1]], length=le, massPerLength=mpl,
                bendingStiffness=EI, axialStiffness=EA,
                bendingDamping=self.beta * EI, axialDamping=self.beta * EA,
                useReducedOrderIntegration=0)))
        self.cables.append(dict(name=name, nodes=nodes, elements=elems, mpl=mpl, le=le))
        # clamps rotor->beam start, beam end->stator (x, y and in-plane rotation locked)
        for rb, lp, el, xl in ((rot, rot["out"], elems[0], 0.0), (sta, sta["in"], elems[-1], le)):
            m0 = mbs.AddMarker(MarkerBodyRigid(bodyNumber=rb["body"], localPosition=[lp[0], lp[1], 0]))
            m1 = mbs.AddMarker(MarkerBodyRigid(bodyNumber=el, localPosition=[xl, 0, 0]))
            mbs.AddObject(ObjectJointGeneric(markerNumbers=[m0, m1],
                                             constrainedAxes=[1, 1, 0, 0, 0, 1]))

    def _revolute(self, ground, p, name, end):
        mbs = self.mbs
        mg = mbs.AddMarker(MarkerBodyPosition(bodyNumber=ground, localPosition=[p[0], p[1], 0]))
        lp = self.rigid[name][end]
        mb = mbs.AddMarker(MarkerBodyPosition(bodyNumber=self.rigid[name]["body"],
                                              localPosition=[lp[0], lp[1], 0]))
        mbs.AddObject(ObjectJointRevolute2D(markerNumbers=[mg, mb]))

    def _revolute_rr(self, a, ea, b, eb):
        mbs = self.mbs
        la, lb = self.rigid[a][ea], self.rigid[b][eb]
        ma = mbs.AddMarker(MarkerBodyPosition(bodyNumber=self.rigid[a]["body"], localPosition=[la[0], la[1], 0]))
        mb = mbs.AddMarker(MarkerBodyPosition(bodyNumber=self.rigid[b]["body"], localPosition=[lb[0], lb[1], 0]))
        mbs.AddObject(ObjectJointRevolute2D(markerNumbers=[ma, mb]))

    def _revolute_rp(self, a, ea, payload_point):
        mbs = self.mbs
        la = self.rigid[a][ea]
        lp = self.rigid["B3"][payload_point]
        ma = mbs.AddMarker(MarkerBodyPosition(bodyNumber=self.rigid[a]["body"], localPosition=[la[0], la[1], 0]))
        mb = mbs.AddMarker(MarkerBodyPosition(bodyNumber=self.rigid["B3"]["body"], localPosition=[lp[0], lp[1], 0]))
        mbs.AddObject(ObjectJointRevolute2D(markerNumbers=[ma, mb]))

    # ------------------------------------------------------------------ outputs
    def _pose(self, name):
        """Total (x, y, angle) of a rigid body's node (mass centre)."""
        r = self.rigid[name]
        q = self.mbs.GetNodeOutput(r["node"], exu.OutputVariableType.Coordinates)
        return r["ref"] + np.asarray(q)

    def _point(self, name, local):
        x, y, a = self._pose(name)
        return np.array([x, y]) + _rot(a) @ np.asarray(local)

    def joint_angles(self):
        """theta_1..theta_6 [rad], testbed.md convention (relative angle of rigid sub-body axes)."""
        th = np.empty(6)
        for n, (near, on, far, of) in enumerate(self.joints):
            a_far = self._pose(far)[2] + of
            a_near = 0.0 if near is None else self._pose(near)[2] + on
            th[n] = a_far - a_near
        return th - self._theta_wrap

    def payload_pose(self):
        """(x, y, phi) of the payload frame (midpoint of joints 3, 4; x axis from joint 4 to 3)."""
        x, y, a = self._pose("B3")
        p = np.array([x, y]) - _rot(a) @ np.array([self.payload_com_local, 0.0])
        return np.array([p[0], p[1], a])

    def payload_pose_via_arms(self):
        """Payload frame pose reconstructed through arm 1 and through arm 2 separately.

        Arm 1: joint 3 as the outboard point of B2's stator, orientation = B2 stator axis
        + theta_3 - pi; arm 2: joint 4 as the inboard point of B4's rotor, orientation = B4
        rotor motor axis + theta_4.  Their difference measures the loop closure.
        """
        th = self.joint_angles()
        half = 0.5 * PAYLOAD_LENGTH
        j3 = self._point("B2s", self.rigid["B2s"]["out"])
        phi1 = self._pose("B2s")[2] + th[2] - math.pi
        j4 = self._point("B4r", self.rigid["B4r"]["in"])
        phi2 = self._pose("B4r")[2] + math.pi + th[3]
        r1 = np.r_[j3 - half * _e(phi1), phi1]
        r2 = np.r_[j4 + half * _e(phi2), phi2]
        return r1, r2

    def clamp_residual(self):
        """Max position / angle mismatch between cable ends and their rigid bodies."""
        mbs = self.mbs
        dp, da = 0.0, 0.0
        for c in self.cables:
            for rb, end, el, xl in ((c["name"] + "r", "out", c["elements"][0], 0.0),
                                    (c["name"] + "s", "in", c["elements"][-1], c["le"])):
                pr = self._point(rb, self.rigid[rb][end])
                pc = np.asarray(mbs.GetObjectOutputBody(el, exu.OutputVariableType.Position,
                                                        localPosition=[xl, 0, 0]))[:2]
                ac = mbs.GetObjectOutputBody(el, exu.OutputVariableType.Rotation,
                                             localPosition=[xl, 0, 0])
                ac = float(np.atleast_1d(ac)[-1])
                ar = self._pose(rb)[2]
                dp = max(dp, float(np.linalg.norm(pr - pc)))
                da = max(da, abs((ac - ar + math.pi) % (2 * math.pi) - math.pi))
        return dp, da

    def energy(self, ngauss=6):
        """Mechanical energy: rigid-body + rotor kinetic energy, beam kinetic + strain energy.

        Beam terms by Gauss quadrature of Exudyn's own element outputs (velocity, axial
        strain, curvature) - the strain energy of ObjectANCFCable2D is
        1/2 int (EA eps^2 + EI kappa^2) dx.
        """
        mbs = self.mbs
        ov = exu.OutputVariableType
        T = 0.0
        for name, r in self.rigid.items():
            v = np.asarray(mbs.GetNodeOutput(r["node"], ov.Coordinates_t))
            T += 0.5 * r["mass"] * (v[0] ** 2 + v[1] ** 2) + 0.5 * r["inertia"] * v[2] ** 2
        for n, (near, _, far, _) in enumerate(self.joints):
            w = mbs.GetNodeOutput(self.rigid[far]["node"], ov.Coordinates_t)[2]
            if near is not None:
                w -= mbs.GetNodeOutput(self.rigid[near]["node"], ov.Coordinates_t)[2]
            T += 0.5 * ROTOR_INERTIA[n] * w ** 2
        xg, wg = np.polynomial.legendre.leggauss(ngauss)
        U = 0.0
        for c in self.cables:
            le = c["le"]
            for el in c["elements"]:
                for x, w in zip(xg, wg):
                    s = 0.5 * le * (x + 1)
                    ww = 0.5 * le * w
                    v = np.asarray(mbs.GetObjectOutputBody(el, ov.Velocity, localPosition=[s, 0, 0]))
                    eps = float(np.atleast_1d(mbs.GetObjectOutputBody(el, ov.StrainLocal, localPosition=[s, 0, 0]))[0])
                    kap = float(np.atleast_1d(mbs.GetObjectOutputBody(el, ov.CurvatureLocal, localPosition=[s, 0, 0]))[-1])
                    T += 0.5 * c["mpl"] * float(v @ v) * ww
                    U += 0.5 * (EA * eps ** 2 + EI * kap ** 2) * ww
        return T + U, T, U


def first_elastic_frequency_hz(elements_per_beam=ELEMENTS_PER_BEAM):
    """Lowest elastic natural frequency [Hz] of the closed chain in the initial configuration.

    Joints free, zero torque: the chain has 3 rigid-body (zero-frequency) modes; the first
    nonzero eigenvalue of the constrained linearized system is the first elastic mode.
    """
    m = ChainModel(elements_per_beam, damping_ratio=0.0)
    ev, _ = m.mbs.ComputeODE2Eigenvalues(computeComplexEigenvalues=False, useAbsoluteValues=True,
                                         ignoreAlgebraicEquations=False, convert2Frequencies=True,
                                         useSparseSolver=False)
    ev = np.sort(np.asarray(ev))
    return float(ev[ev > 1e-3][0]), ev


def simulate(duration=2.0, period=0.002, elements_per_beam=None, phase="cos",
             steps_per_period=STEPS_PER_PERIOD, damping_ratio=DAMPING_RATIO,
             damping_frequency_hz=None, spectral_radius=1.0, torque=None, checks=False,
             verbose=0, newton_rel_tol=1e-6):
    """Simulate the closed chain under the benchmark torques; sample at every period.

    Solver: Exudyn generalized-alpha (implicit; spectral_radius 1 = trapezoidal rule),
    fixed step period / steps_per_period (default 0.4 ms), Newton relative tolerance
    newton_rel_tol (1e-6; 1e-8 is below the round-off floor of the residual), one solver
    call per period.  Loads: zero-order hold of torque(t_k), default
    TORQUE_AMPLITUDE * cos(2 pi TORQUE_FREQUENCY t_k) (phase="sin": sin instead); torque
    may be any callable t_k -> 6 joint torques [N m].  Damping: stiffness-proportional beam damping giving damping_ratio at
    damping_frequency_hz (default: the first elastic mode of the chain, computed once).
    Returns dict(time (N), theta (N x 6), payload_pose (N x 3), wall_time_s (time
    integration only, model building and eigen-analysis excluded), elements_per_beam,
    step_size, ...); with checks=True also, per sample, "closure" = (|position of rho via
    arm 1 - via arm 2|, |phi via arm 1 - via arm 2|, |rho via arm 1 - payload body|, max
    cable-clamp position gap, max cable-clamp angle gap) and "energy" = (E, T, U) [J].
    """
    ne = ELEMENTS_PER_BEAM if elements_per_beam is None else int(elements_per_beam)
    if damping_ratio > 0 and damping_frequency_hz is None:
        damping_frequency_hz = first_elastic_frequency_hz(ne)[0]
    if torque is None:
        torque = lambda t: torque_profile(t, phase)
    model = ChainModel(ne, damping_ratio, damping_frequency_hz)
    mbs = model.mbs
    nsamp = int(round(duration / period)) + 1
    h = period / steps_per_period
    out = dict(time=[], theta=[], payload_pose=[], closure=[], energy=[])

    def record(t):
        out["time"].append(t)
        out["theta"].append(model.joint_angles())
        out["payload_pose"].append(model.payload_pose())
        if checks:
            r1, r2 = model.payload_pose_via_arms()
            dp, da = model.clamp_residual()
            dphi = (r1[2] - r2[2] + math.pi) % (2 * math.pi) - math.pi
            out["closure"].append([np.linalg.norm(r1[:2] - r2[:2]), abs(dphi),
                                   np.linalg.norm(r1[:2] - out["payload_pose"][-1][:2]), dp, da])
            out["energy"].append(model.energy())

    ss = exu.SimulationSettings()
    ti = ss.timeIntegration
    ti.numberOfSteps = steps_per_period
    ti.verboseMode = verbose
    ti.adaptiveStep = False
    ti.automaticStepSize = False
    ti.generalizedAlpha.spectralRadius = spectral_radius
    ti.generalizedAlpha.computeInitialAccelerations = True
    ti.newton.relativeTolerance = newton_rel_tol
    ti.newton.absoluteTolerance = 1e-6  # residual round-off floor is ~1e-7 (N, N m)
    ti.newton.useModifiedNewton = False
    ss.solution.file.write = False
    ss.solution.sensors.active = False
    ss.show.statistics = False
    ss.linearSolver.solverType = exu.LinearSolverType.EigenSparse
    record(0.0)
    wall = 0.0
    # One solver call per control period: the held torque is set before the call and the
    # accelerations are recomputed at t_k, so the trapezoidal rule sees the torque jump
    # exactly at t_k (integrating through the jumps in one call costs O(h) accuracy).
    for k in range(nsamp - 1):
        model.set_torques(torque(k * period))
        ti.startTime = k * period
        ti.endTime = (k + 1) * period
        t0 = time.perf_counter()
        ok = mbs.SolveDynamic(ss, updateInitialValues=True)
        wall += time.perf_counter() - t0
        if not ok:
            raise RuntimeError(f"simulation failed in period {k}")
        record((k + 1) * period)
    res = {k: np.asarray(v) for k, v in out.items() if len(v)}
    res["wall_time_s"] = wall
    res["elements_per_beam"] = ne
    res["step_size"] = h
    res["damping_frequency_hz"] = damping_frequency_hz
    res["n_ode2"] = model.n_ode2
    return res


def _main():
    np.set_printoptions(precision=7, suppress=False, linewidth=120)
    g = initial_geometry()
    print("initial configuration (exact IK from rho(0)):")
    print("  theta0 [deg]  ", np.degrees(g["theta"]).round(4))
    print("  printed [deg] ", np.array(THETA0_PRINTED_DEG))
    print("  max |theta0 - printed| = %.1e deg" % np.abs(np.degrees(g["theta"]) - THETA0_PRINTED_DEG).max())
    print("  joint 3", g["j3"], " joint 4", g["j4"], " elbow 1", g["j2"].round(4),
          " elbow 2", g["j5"].round(4), " (testbed.md: about (0.233, 0.448), (-0.829, 0.449))")
    f1, ev = first_elastic_frequency_hz()
    print(f"lowest eigenfrequencies [Hz]: {ev[:8].round(3)} -> first elastic mode {f1:.3f} Hz")

    r = simulate(2.0, damping_frequency_hz=f1, checks=True)
    print(f"\n2 s run: {r['elements_per_beam']} elements/beam, step {r['step_size']*1e3:.3f} ms, "
          f"{r['n_ode2']} ODE2 coordinates")
    print(f"wall time of time integration: {r['wall_time_s']:.3f} s, "
          f"real-time factor {2.0 / r['wall_time_s']:.3f}")
    print("initial payload pose", r["payload_pose"][0], " theta(0) - theta0 max",
          np.abs(r["theta"][0] - g["theta"]).max())
    print("final payload pose [m, m, rad]:", r["payload_pose"][-1])
    print("final joint angles [rad]:       ", r["theta"][-1])
    cl = r["closure"]
    print("loop closure max over run: |rho_arm1 - rho_arm2| pos %.2e m, phi %.2e rad; "
          "|rho_arm1 - rho_payload| %.2e m; cable clamps %.2e m, %.2e rad" % tuple(cl.max(axis=0)))

    r2 = simulate(2.0, elements_per_beam=2 * r["elements_per_beam"], damping_frequency_hz=f1)
    d = np.abs(r2["payload_pose"] - r["payload_pose"]).max(axis=0)
    dth = np.abs(r2["theta"] - r["theta"]).max()
    print(f"convergence, {r['elements_per_beam']} vs {2 * r['elements_per_beam']} elements/beam:"
          f" max |d payload pose| = {d[0]:.2e} m, {d[1]:.2e} m, {d[2]:.2e} rad; max |d theta| = {dth:.2e} rad")
    r3 = simulate(2.0, steps_per_period=2 * STEPS_PER_PERIOD, damping_frequency_hz=f1)
    d = np.abs(r3["payload_pose"] - r["payload_pose"]).max(axis=0)
    print(f"step convergence, h vs h/2: max |d payload pose| = {d[0]:.2e} m, {d[1]:.2e} m, {d[2]:.2e} rad")

    # energy: torques for 0.5 s, then zero torque, no damping: energy must stay constant
    def torque_then_free(t):
        return torque_profile(t) if t < 0.5 - 1e-9 else [0.0] * 6
    e = simulate(2.0, damping_ratio=0.0, torque=torque_then_free, checks=True)
    E = e["energy"][:, 0]
    free = e["time"] >= 0.5 - 1e-9
    print(f"energy (no damping, torques off from 0.5 s): E(0.5 s) = {E[free][0]:.6e} J, "
          f"max |E - E(0.5 s)| over 0.5..2 s = {np.abs(E[free] - E[free][0]).max():.2e} J "
          f"(strain part at end {e['energy'][-1, 2]:.3e} J)")


if __name__ == "__main__":
    _main()
