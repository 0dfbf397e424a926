"""A contract every registered plant keeps, the dynamic bicycle against its kinematic limit, and friction
that matters where physics says it does (the stronger-motor variant)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from testbed import InputError, make_plant
from testbed.car import vehicle
from testbed.plants.calibration import fit_circle
from testbed.plants.registry import PRESETS
from tests.support.plants import constant, drive


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_registered_plant_keeps_the_contract(name: str) -> None:
    plant = make_plant(name)
    assert plant.describe()["preset"] == name
    state = plant.reset(x=0.5, y=-0.3, theta=0.7)
    assert (state.t, state.x, state.y, state.theta) == pytest.approx((0.0, 0.5, -0.3, 0.7), abs=1e-9)
    inputs = np.vstack([constant(0.8, 0.25, 2.0), constant(0.3, -0.4, 2.0)])
    first = drive(plant, inputs)
    assert np.isfinite(first).all()
    plant.reset(x=0.5, y=-0.3, theta=0.7)
    np.testing.assert_array_equal(drive(plant, inputs), first)  # deterministic
    assert plant.t == pytest.approx(4.0)
    plant.reset()
    straight = drive(plant, constant(1.0, 0.0, 5.0))
    assert straight[-1, 0] > 0.5 and np.abs(straight[:, 1]).max() < 1e-6 and np.abs(straight[:, 2]).max() < 1e-6
    with pytest.raises(InputError):
        plant.step(math.nan, 0.0)


def test_dynamic_bicycle_meets_the_kinematic_one_at_low_speed() -> None:
    """At 0.085 m/s the tires need almost no slip: radius within 0.2 % of the kinematic bicycle's."""
    radii = {}
    for name in ("dynamic-bicycle", "kinematic-bicycle"):
        plant = make_plant(name)
        radii[name] = fit_circle(drive(plant, constant(0.3, 0.15, 20.0))[300:, :2])
    assert radii["dynamic-bicycle"] == pytest.approx(radii["kinematic-bicycle"], rel=2e-3)
    assert radii["kinematic-bicycle"] == pytest.approx(vehicle.kinematic_radius(0.15), rel=1e-6)


def test_dynamic_bicycle_understeers_at_speed() -> None:
    """Its lateral force needs slip that grows with v^2/R: at 4x the speed the radius grows (understeer:
    l_f C_f < l_r C_r for Nigel's CG ahead of mid-wheelbase with equal axle stiffnesses)."""
    plant = make_plant("dynamic-bicycle", {"speed_lag_s": 0.1})
    slow = fit_circle(drive(plant, constant(0.25, 0.3, 20.0))[300:, :2])
    plant.reset()
    fast = fit_circle(drive(plant, constant(1.0, 0.3, 20.0))[300:, :2])
    assert fast > slow * 1.001


def test_lower_friction_departs_further_from_the_kinematic_radius_where_friction_binds() -> None:
    """The stronger-motor car at 0.92 m/s on a 0.46 m circle (lateral acceleration 1.8 m/s^2, near
    0.2 g): the radius error against L / tan(delta) falls as mu rises, and even on mu = 1 the slip tires run
    the circle 10 % wide (22.48 N/rad is a soft tire for a 2.7 kg car; the contact car held it within 2 %). At
    Nigel's own 0.27 m/s and full lock the lateral acceleration is 0.29 m/s^2 = 0.07 mu g, so friction cannot
    matter there."""
    errors = []
    for mu in (0.2, 0.4, 1.0):
        plant = make_plant("nigel-fast", {"mu": mu})
        radius = fit_circle(drive(plant, constant(0.3, 0.3, 10.0))[150:, :2])
        errors.append(abs(radius / vehicle.kinematic_radius(0.3) - 1))
    assert errors[0] > errors[1] > errors[2]
    assert errors[0] > 0.1 and errors[2] > 0.05
    v, radius = vehicle.SPEED_TABLE_MPS[-1], vehicle.kinematic_radius(vehicle.STEER_MAX_RAD)
    assert v**2 / radius < 0.1 * vehicle.FRICTION_MU * 9.81
