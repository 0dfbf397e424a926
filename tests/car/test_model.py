"""The MJCF model as data with a contract: names, variants, and the vehicle figures of docs/design.md §2."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from testbed import ConfigError, NigelVariant, load_model
from testbed.car import vehicle
from testbed.car.rig import CarRig
from testbed.car.variant import SCENE_XML, TIRE_GEOMS, model_hash, wheel_assembly_mass

VARIANTS = [
    NigelVariant(),
    NigelVariant(mu=0.2),
    NigelVariant(mu=1.0),
    NigelVariant(mass_kg=2.144),
    NigelVariant(mass_kg=3.216),
    NigelVariant(timestep=0.001),
    NigelVariant(timestep=0.005),
    NigelVariant(tire="sphere"),
    NigelVariant(tire="cylinder"),
    NigelVariant(motor_gain=0.5, motor_emf_damping=0.0, motor_drag=0.01),
    NigelVariant(scrub_m=0.0),
    NigelVariant(control_rate_hz=600.0, timestep=1.0 / 600.0),
    NigelVariant(tire_model="contact"),
]

_NAMED = {
    "body": (mujoco.mjtObj.mjOBJ_BODY, "nbody"),
    "joint": (mujoco.mjtObj.mjOBJ_JOINT, "njnt"),
    "geom": (mujoco.mjtObj.mjOBJ_GEOM, "ngeom"),
    "site": (mujoco.mjtObj.mjOBJ_SITE, "nsite"),
    "actuator": (mujoco.mjtObj.mjOBJ_ACTUATOR, "nu"),
    "sensor": (mujoco.mjtObj.mjOBJ_SENSOR, "nsensor"),
    "tendon": (mujoco.mjtObj.mjOBJ_TENDON, "ntendon"),
    "equality": (mujoco.mjtObj.mjOBJ_EQUALITY, "neq"),
    "light": (mujoco.mjtObj.mjOBJ_LIGHT, "nlight"),
    "camera": (mujoco.mjtObj.mjOBJ_CAMERA, "ncam"),
    "material": (mujoco.mjtObj.mjOBJ_MATERIAL, "nmat"),
    "texture": (mujoco.mjtObj.mjOBJ_TEXTURE, "ntex"),
}


def _variant_id(variant: NigelVariant) -> str:
    return ",".join(f"{k}={x}" for k, x in _changed(variant).items()) or "default"


@pytest.mark.parametrize("variant", VARIANTS, ids=_variant_id)
def test_every_variant_compiles_and_every_element_is_named(variant: NigelVariant) -> None:
    model = load_model(variant)
    for kind, (obj, count) in _NAMED.items():
        first = 1 if kind == "body" else 0  # body 0 is the world
        for i in range(first, getattr(model, count)):
            assert mujoco.mj_id2name(model, obj, i), f"unnamed {kind} #{i}"
    assert model.nu == 2 and model.ntendon == 1 and model.neq == 2
    control_period = 1.0 / variant.control_rate_hz
    substeps = control_period / model.opt.timestep
    assert substeps == pytest.approx(round(substeps), abs=1e-9), "timestep must divide the control period"


def _changed(variant: NigelVariant) -> dict:
    default = NigelVariant().to_dict()
    return {k: v for k, v in variant.to_dict().items() if default[k] != v}


def test_scene_file_opens_as_is() -> None:
    """What `python -m mujoco.viewer --mjcf models/scene.xml` loads: the file itself, no variant code."""
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor") >= 0


def _whole_car(model: mujoco.MjModel) -> tuple[float, np.ndarray, float]:
    """(mass, CG position, yaw inertia about the CG) of the car, from MuJoCo's compiled inertias."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    chassis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "chassis")
    mass = float(model.body_subtreemass[chassis])
    cg = data.subtree_com[chassis].copy()
    yaw_inertia = 0.0
    for b in range(chassis, model.nbody):
        rot = data.ximat[b].reshape(3, 3)
        inertia = rot @ np.diag(model.body_inertia[b]) @ rot.T
        r = data.xipos[b] - cg
        yaw_inertia += inertia[2, 2] + model.body_mass[b] * (r[0] ** 2 + r[1] ** 2)
    return mass, cg, yaw_inertia


def test_whole_car_has_nigels_mass_cg_and_yaw_inertia() -> None:
    mass, cg, yaw_inertia = _whole_car(load_model())
    assert mass == pytest.approx(vehicle.MASS_KG, abs=1e-9)
    rear_axle_x = 0.0  # the chassis frame's origin is the rear-axle centre, placed at the world origin
    assert cg[0] - rear_axle_x == pytest.approx(vehicle.WHEELBASE_M - vehicle.CG_TO_FRONT_AXLE_M, abs=2e-5)
    assert cg[1] == pytest.approx(0.0, abs=1e-12)
    assert yaw_inertia == pytest.approx(vehicle.YAW_INERTIA_KGM2, rel=1e-3)


def test_mass_variant_sets_total_mass() -> None:
    for target in (2.0, 3.5):
        mass, _, _ = _whole_car(load_model(NigelVariant(mass_kg=target)))
        assert mass == pytest.approx(target, abs=1e-9)


def test_geometry_matches_published_figures() -> None:
    model = load_model()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)

    def body_pos(name: str) -> np.ndarray:
        return data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)]

    rl, rr = body_pos("rear_left_wheel"), body_pos("rear_right_wheel")
    fl, fr = body_pos("front_left_wheel"), body_pos("front_right_wheel")
    assert rl[1] - rr[1] == pytest.approx(vehicle.TRACK_M)
    assert fl[0] - rl[0] == pytest.approx(vehicle.WHEELBASE_M)
    assert fl[1] - fr[1] == pytest.approx(vehicle.TRACK_M)
    for name in TIRE_GEOMS:
        geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert model.geom_size[geom][0] == pytest.approx(vehicle.WHEEL_RADIUS_M)
        assert model.geom_friction[geom][0] == pytest.approx(vehicle.FRICTION_MU)


def test_knuckle_polynomials_fit_exact_ackermann_within_1e_3() -> None:
    """The equality polynomials against the closed-form Ackermann angles, over the whole range."""
    model = load_model()
    delta = np.linspace(-vehicle.STEER_MAX_RAD, vehicle.STEER_MAX_RAD, 2001)
    exact = vehicle.ackermann_angles(delta)
    for side, target in zip(("left", "right"), exact, strict=True):
        eq = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"ackermann_{side}")
        fitted = np.polynomial.polynomial.polyval(delta, model.eq_data[eq][:5])
        assert np.abs(fitted - target).max() < 1e-3
        assert model.eq_data[eq][0] == 0.0, "zero steer must give exactly zero knuckle angle"


def test_ackermann_formula_turns_the_inner_wheel_more() -> None:
    left, right = vehicle.ackermann_angles(0.3)
    assert left > 0.3 > right > 0
    # both wheel axles meet on the rear-axle line at the turn centre (the definition of Ackermann)
    radius = vehicle.WHEELBASE_M / np.tan(0.3)
    assert np.tan(left) == pytest.approx(vehicle.WHEELBASE_M / (radius - vehicle.TRACK_M / 2))
    assert np.tan(right) == pytest.approx(vehicle.WHEELBASE_M / (radius + vehicle.TRACK_M / 2))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("mu", 0.0),
        ("mu", float("nan")),
        ("mass_kg", 0.1),
        ("timestep", 0.1),
        ("tire", "square"),
        ("motor_drag", -1.0),
        ("control_rate_hz", -30.0),
    ],
)
def test_bad_variant_fields_are_refused_by_name(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        NigelVariant(**{field: value})


def test_timestep_is_rounded_to_a_divisor_of_the_control_period() -> None:
    variant = NigelVariant(timestep=0.001)
    assert variant.substeps == 33
    assert variant.physics_timestep * variant.substeps == pytest.approx(1 / 30, abs=1e-15)


def test_model_hash_follows_the_compiled_model_not_the_file_text(tmp_path) -> None:
    """A comment or a re-indentation of the XML leaves the hash as it was; a changed number changes it."""
    car = (SCENE_XML.parent / "nigel.xml").read_text()
    (tmp_path / "scene.xml").write_text(SCENE_XML.read_text())

    def hashed(text: str) -> str:
        (tmp_path / "nigel.xml").write_text(text)
        return model_hash(mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml")))

    original = hashed(car)
    assert original == model_hash(mujoco.MjModel.from_xml_path(str(SCENE_XML)))
    assert hashed("<!-- a new comment -->\n" + car.replace("  <tendon>", "\n\n  <tendon>")) == original
    assert hashed(car.replace('mass="2.499"', 'mass="2.5"')) != original
    assert model_hash(load_model(NigelVariant(mu=0.5))) != model_hash(load_model(NigelVariant()))


def test_wheel_assembly_mass_is_read_from_the_model() -> None:
    """Everything but the chassis body: four 40 g wheels, two 10 g knuckles and the 1 g steering link."""
    assert wheel_assembly_mass() == pytest.approx(4 * 0.04 + 2 * 0.01 + 0.001, abs=1e-12)
    with pytest.raises(ConfigError, match="mass_kg"):
        NigelVariant(mass_kg=0.9 * wheel_assembly_mass())


def test_the_rig_reads_back_by_name_the_state_it_placed() -> None:
    model = load_model()
    data = mujoco.MjData(model)
    rig = CarRig(model)
    rig.place(model, data, x=0.3, y=-0.2, theta=0.4, v=0.1, delta=0.2)
    read = rig.read(data)
    assert (read.x, read.y, read.yaw, read.v, read.delta) == pytest.approx((0.3, -0.2, 0.4, 0.1, 0.2), abs=1e-6)
    assert read.omega == pytest.approx(0.1 * np.tan(0.2) / vehicle.WHEELBASE_M, rel=1e-6)
    assert read.v_lateral == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(TypeError):
        iter(read)  # fields by name only: no positional unpacking
