"""Cornering stiffness against speed, and against the tire contact's time constant: what MuJoCo's contact does.

    python scripts/cornering_sweep.py

Prints, for the MuJoCo car on its contact friction (`nigel-contact`, and the 11x motor of `nigel-fast` on the
same contact for higher speeds), the slip-tire car (`nigel`) and the dynamic bicycle, each axle's
cornering stiffness C (N/rad) from `testbed.plants.tires.cornering_stiffness` at several throttles, with C / v
(N s/m: the lateral damping a force proportional to slip velocity would have); then C at full throttle on
`nigel-contact` with the tire geoms' contact time constant (`solref[0]`) changed on the compiled model, and the
static tire deflection it gives (the time constant sets the normal contact's stiffness too).
"""

from __future__ import annotations

from testbed.car import vehicle
from testbed.car.rig import CarRig
from testbed.plants.registry import make_plant
from testbed.plants.tires import cornering_stiffness


def main() -> None:
    print("| plant | tau | v [m/s] | C front [N/rad] | C rear [N/rad] | C rear / v [N s/m] | max slip [rad] |")
    print("|---|---|---|---|---|---|---|")
    contact = {"tire_model": "contact"}
    for name, preset, settings, taus in (
        ("nigel-contact", "nigel-contact", {}, (0.3, 0.6, 1.0)),
        ("nigel-fast, contact", "nigel-fast", contact, (0.1, 0.2, 0.4, 0.6)),
        ("nigel", "nigel", {}, (0.3, 1.0)),
        ("dynamic-bicycle", "dynamic-bicycle", {}, (0.3, 1.0)),
    ):
        for tau in taus:
            c = cornering_stiffness(make_plant(preset, settings), tau=tau, steer_to_rad=0.3)
            print(
                f"| {name} | {tau} | {c.speed_mps:.3f} | {c.front_npr:.1f} | {c.rear_npr:.1f} | "
                f"{c.rear_npr / c.speed_mps:.0f} | {c.max_slip_rad:.4f} |"
            )
    print()
    print("| tire solref[0] [s] | v [m/s] | C front [N/rad] | C rear [N/rad] | static deflection [mm] |")
    print("|---|---|---|---|---|")
    for timeconst in (0.01, 0.02, 0.04, 0.08):
        plant = make_plant("nigel-contact")
        tires = [i for i in range(plant.model.ngeom) if "tire" in (plant.model.geom(i).name or "")]
        plant.model.geom_solref[tires, 0] = timeconst
        c = cornering_stiffness(plant, tau=1.0, steer_to_rad=0.3)
        deflection = vehicle.WHEEL_RADIUS_M - CarRig(plant.model).rest_height
        print(f"| {timeconst} | {c.speed_mps:.3f} | {c.front_npr:.1f} | {c.rear_npr:.1f} | {deflection * 1e3:.2f} |")


if __name__ == "__main__":
    main()
