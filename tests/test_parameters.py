"""Mass data: the correction, validation errors, conversions, overrides."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from coflex.plant import (
    MassDataError,
    ParameterError,
    PlantParameters,
    RigidPart,
    default_parameters,
    testbed,
)


def test_table1_as_printed_is_rejected_naming_the_bad_rows():
    bodies = testbed.flexible_bodies(testbed.TABLE1_AS_PRINTED)
    with pytest.raises(MassDataError) as info:
        default_parameters(bodies=bodies)
    text = str(info.value)
    # B5's beam: J = 5.69 g m^2 < c^2/m = 8.70 g m^2; B4's beam: c far from m l / 2
    assert "B5.beam.second_moment = 0.00569" in text
    assert "B4.beam.first_moment = 0.0261" in text
    assert all(p.startswith(("B4.beam", "B5.beam")) for p in info.value.problems)


def test_corrected_rows_are_homogeneous_beams_of_arm_1_stock():
    for name, body in default_parameters().bodies.items():
        beam = body.beam
        assert beam.first_moment == pytest.approx(beam.mass * beam.length / 2, rel=0.01), name
        assert beam.second_moment == pytest.approx(beam.mass * beam.length**2 / 3, rel=0.01), name
        assert beam.mass / beam.length == pytest.approx(0.49, abs=0.015), name


@pytest.mark.parametrize("path, value, fragment", [
    ("B1.rotor.second_moment", 1e-6, "B1.rotor.second_moment = 1e-06"),  # J < c^2/m
    ("B2.stator.first_moment", 0.2, "B2.stator.first_moment = 0.2"),  # c/m = 0.215 > l
    ("B4.stator.first_moment", -0.01, "B4.stator.first_moment = -0.01"),  # c/m < 0
    ("B5.rotor.length", 0.0, "B5.rotor.length = 0.0"),
    ("B1.stator.mass", -1.92, "B1.stator.mass = -1.92"),
    ("B2.beam.bending_stiffness", 0.0, "B2.beam.bending_stiffness = 0.0"),
    ("payload.second_moment", 1.0, "payload.second_moment = 1.0"),  # < c^2/m = 1.389
    ("payload.mass", 0.0, "payload.mass = 0.0"),
])
def test_bad_mass_data_names_body_field_and_value(path, value, fragment):
    with pytest.raises(MassDataError) as info:
        default_parameters().with_values({path: value})
    assert fragment in str(info.value)
    assert isinstance(info.value, ValueError)


def test_every_problem_is_reported_at_once():
    with pytest.raises(MassDataError) as info:
        default_parameters().with_values({"B1.rotor.mass": 0.0}).with_values({})
    assert len(info.value.problems) == 1
    params = default_parameters()
    bad = dataclasses.replace(params.bodies["B2"], rotor=RigidPart(-1, 1, 0, 0),
                              stator=RigidPart(0.1, 1.0, 0.5, 0.0))
    with pytest.raises(MassDataError) as info:
        params.replace(bodies={**params.bodies, "B2": bad})
    assert len(info.value.problems) >= 2


def test_settings_are_validated():
    with pytest.raises(ParameterError, match=r"modes_per_beam = 9"):
        default_parameters(modes_per_beam=9)
    with pytest.raises(ParameterError, match=r"damping_ratio = -0.1"):
        default_parameters(damping_ratio=-0.1)
    with pytest.raises(ParameterError, match=r"unknown parameter path 'B7.beam.mass'"):
        default_parameters().with_values({"B7.beam.mass": 1.0})


def test_reversal_keeps_mass_centre_and_centroidal_inertia():
    part = RigidPart(0.112, 2.10, 0.206, 0.0243)
    rev = part.reversed()
    assert rev.centroid == pytest.approx(part.length - part.centroid, rel=1e-12)
    assert rev.centroidal_inertia == pytest.approx(part.centroidal_inertia, rel=1e-12)
    back = rev.reversed()
    assert back.first_moment == pytest.approx(part.first_moment, rel=1e-12)
    assert back.second_moment == pytest.approx(part.second_moment, rel=1e-12)


def test_payload_parameters_in_its_frame_match_testbed():
    m, c_x, c_y, j_zz = default_parameters().payload.body_frame_parameters()
    # testbed.md: a = (15.7 kg, 0.0243 kg m, 0, 0.5609 kg m^2), mass centre 1.55 mm towards j3
    assert m == 15.7
    assert c_x == pytest.approx(0.0243, abs=5e-5)
    assert c_x / m == pytest.approx(0.00155, abs=1e-5)
    assert c_y == 0.0
    assert j_zz == pytest.approx(0.5609, abs=5e-5)


def test_overrides_and_scaling():
    params = default_parameters()
    heavier = params.scaled(payload_mass=2.0, beam_stiffness=3.0)
    assert heavier.payload.mass == pytest.approx(31.4)
    assert heavier.payload.body_frame_parameters()[3] == pytest.approx(
        2 * params.payload.body_frame_parameters()[3])
    assert all(b.beam.bending_stiffness == pytest.approx(3 * 39.3) for b in heavier.bodies.values())
    changed = params.with_values({"B5.stator.second_moment": 0.0131, "rotor_inertia.5": 0.2})
    assert changed.bodies["B5"].stator.second_moment == 0.0131
    assert changed.rotor_inertia[4] == 0.2
    assert isinstance(changed, PlantParameters)
    assert np.isclose(params.bodies["B5"].stator.second_moment, 0.131)
