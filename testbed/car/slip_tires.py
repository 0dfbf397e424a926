"""The slip tire in the MuJoCo car: each wheel's tangential force, every physics substep, from a tire model.

MuJoCo's contact keeps what it does well: the wheel's geometry, the normal force (and so load transfer and the
suspension). On a slip-tire model (``build_spec`` with ``tire_model = "slip"``) the tire and floor contacts are
frictionless (``condim = 1``), and ``SlipTires.step`` runs the substeps itself: after ``mj_step1`` (positions,
velocities) it computes each wheel's force and writes it to ``xfrc_applied``, then ``mj_step2`` integrates.

Per wheel, with the floor's normal n = z (the floor is a plane; a slope tilts gravity, not the floor):

- the tire frame: e_x along the wheel's heading in the floor plane (spin axis x n), e_y = n x e_x;
- the contact point p = c - r n below the wheel centre c, and the velocity of the wheel's material point there
  (spin included): its e_x and e_y components are the slip velocities V_sx, V_sy; the centre's forward speed is
  V_x;
- the normal load Fz: the wheel's ``touch`` sensor, i.e. MuJoCo's contact force of the substep before;
- the relaxation (a first-order lag on slip): the tread's deflection u obeys du/dt = V_s - |V_x| u / sigma, so
  that the transient slip u / sigma tends to the practical slip V_s / |V_x| over a relaxation length sigma of
  travel, and at standstill u is a spring on the patch's displacement, which holds the car (no division by
  the speed anywhere);
- the force: ``fiala_force`` of the transient slips, plus a carcass damping c du/dt (critical for the spring
  C / sigma on the wheel's effective mass at the patch), which has no steady-state effect and damps the patch
  at low speed; the total is capped at mu_peak Fz. In sliding, u is held at the slide point;
- the force acts at p (``xfrc_applied`` of the wheel body, as force and moment about its centre of mass).

The deflection is integrated linearly implicitly: u' uses the slip velocity the force itself will produce over
the substep (through the wheel's effective inverse mass at the patch along e_x and e_y, ``_patch_mobility``), so
the wheel's stiff spin mode (a 40 g wheel on a tread spring) is stable at any timestep the physics-cost study
sweeps. The state (u_x, u_y per wheel) lives in ``data.userdata``: it is reset, copied and saved with the rest
of MjData.

The substep loop is compiled (numba) and calls MuJoCo's ``mj_step1`` and ``mj_step2`` through their C
addresses on views of MjData taken once, so its cost is the tire arithmetic, not Python
(``benchmarks/plant_speed.py`` measures it against bare ``mj_step`` of the same model).
"""

from __future__ import annotations

import copy
import ctypes
import math
from pathlib import Path

import mujoco
import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from testbed.car.tire import TireParameters, fiala_force

WHEELS = ("rear_left_wheel", "rear_right_wheel", "front_left_wheel", "front_right_wheel")
"""The wheel bodies, in the order of ``data.userdata``'s (u_x, u_y) pairs."""
AXLE = (1, 1, 0, 0)
"""Each wheel's axle: 0 front, 1 rear (``TireParameters``' order)."""
LOAD_SENSOR = "{}_load"
"""Name of each wheel's touch sensor (its normal load, N)."""
LOAD_SITE = "{}_patch"
_PER_WHEEL = 6  # u_x, u_y [m]; the last substep's slip velocities [m/s] and tire forces [N], tire frame
_PRIMED = _PER_WHEEL * len(WHEELS)  # 1 once a substep has run (the last substep's values are there)
STATE_SIZE = _PRIMED + 1
"""``nuserdata`` of a slip-tire model: per wheel (u_x, u_y, V_sx, V_sy, F_x, F_y) of the last substep, then a flag
that they are there."""
DAMPING_RATIO = 1.0
"""Of the tread spring C / sigma on the wheel's effective mass at the patch (the carcass damping)."""

_P = 8  # per-wheel parameter columns
_C_KAPPA, _C_ALPHA, _SIGMA, _MU_P, _MU_S, _RADIUS, _W_X, _W_Y = range(_P)


def _mujoco_function(name: str) -> int:
    """Address of MuJoCo's C function ``name`` in the library the bindings loaded."""
    library = next(Path(mujoco.__file__).parent.glob("libmujoco.so*"), None)
    if library is None:  # pragma: no cover - other platforms name it otherwise
        raise RuntimeError("the slip tire needs MuJoCo's shared library beside the bindings; none found")
    return ctypes.cast(getattr(ctypes.CDLL(str(library)), name), ctypes.c_void_p).value


@intrinsic
def _call(typingctx, function, model, data):
    """Call ``void function(const mjModel*, mjData*)`` at address ``function`` (all three are integers)."""

    def codegen(context, builder, signature, args):
        pointer = ir.IntType(8).as_pointer()
        kind = ir.FunctionType(ir.VoidType(), [pointer, pointer])
        target = builder.inttoptr(args[0], kind.as_pointer())
        builder.call(target, [builder.inttoptr(args[1], pointer), builder.inttoptr(args[2], pointer)])
        return context.get_dummy_value()

    return types.void(types.intp, types.intp, types.intp), codegen


@numba.njit(cache=True)
def _wheel_forces(dt, bodies, roots, load_adr, params, xpos, xmat, xipos, cvel, subtree_com, sensordata, state, xfrc):
    """Every wheel's tire force into ``xfrc`` for the current positions and velocities (module docstring)."""
    primed = state[_PRIMED] > 0.0
    for i in range(bodies.shape[0]):
        b = bodies[i]
        p = params[i]
        k = _PER_WHEEL * i
        # tire frame: e_x = spin axis (the body's y) x z, in the floor plane
        ax, ay = xmat[b, 1], xmat[b, 4]
        norm = math.sqrt(ax * ax + ay * ay)
        ex0, ex1 = ay / norm, -ax / norm
        ey0, ey1 = -ex1, ex0
        c0, c1, c2 = xpos[b, 0], xpos[b, 1], xpos[b, 2]
        q = roots[i]
        w0, w1, w2 = cvel[b, 0], cvel[b, 1], cvel[b, 2]
        # velocity of the wheel centre, then of the material point at p = c - r z (spin included)
        r0, r1, r2 = c0 - subtree_com[q, 0], c1 - subtree_com[q, 1], c2 - subtree_com[q, 2]
        vc0 = cvel[b, 3] + w1 * r2 - w2 * r1
        vc1 = cvel[b, 4] + w2 * r0 - w0 * r2
        radius = p[_RADIUS]
        vp0 = vc0 - radius * w1
        vp1 = vc1 + radius * w0
        v_x = vc0 * ex0 + vc1 * ex1
        vs_x = vp0 * ex0 + vp1 * ex1
        vs_y = vp0 * ey0 + vp1 * ey1
        wx, wy = p[_W_X], p[_W_Y]
        # what the rest of the car did to the slip velocity over the last substep (motor, other wheels, ...):
        # its change less what the tire's own force made of it
        ox = oy = 0.0
        if primed:
            ox = (vs_x - state[k + 2]) / dt - wx * state[k + 4]
            oy = (vs_y - state[k + 3]) / dt - wy * state[k + 5]
        fz = sensordata[load_adr[i]]
        ux, uy = state[k], state[k + 1]
        fx = 0.0
        fy = 0.0
        if fz > 0.0:
            sigma = p[_SIGMA]
            c_kappa, c_alpha = p[_C_KAPPA] * fz, p[_C_ALPHA] * fz
            kx, ky = c_kappa / sigma, c_alpha / sigma
            cx = 2.0 * DAMPING_RATIO * math.sqrt(kx / wx)
            cy = 2.0 * DAMPING_RATIO * math.sqrt(ky / wy)
            relax = abs(v_x) / sigma
            mu_p, mu_s = p[_MU_P], p[_MU_S]
            # the force at the present deflection, and its secant stiffness along each direction
            f0x, f0y, _ = fiala_force(ux / sigma, uy / sigma, fz, c_kappa, c_alpha, mu_p, mu_s)
            demand = math.hypot(c_kappa * ux, c_alpha * uy) / sigma
            secant = math.hypot(f0x, f0y) / demand if demand > 0.0 else 1.0
            gx = dt * dt * wx * kx * secant + dt * wx * cx + dt * relax
            gy = dt * dt * wy * ky * secant + dt * wy * cy + dt * relax
            ux_new = ux + dt * (vs_x + dt * (ox + wx * f0x) - relax * ux) / (1.0 + gx)
            uy_new = uy + dt * (vs_y + dt * (oy + wy * f0y) - relax * uy) / (1.0 + gy)
            fx, fy, saturation = fiala_force(ux_new / sigma, uy_new / sigma, fz, c_kappa, c_alpha, mu_p, mu_s)
            if saturation > 1.0:
                ux_new /= saturation
                uy_new /= saturation
            fx -= cx * (ux_new - ux) / dt
            fy -= cy * (uy_new - uy) / dt
            limit = mu_p * fz
            total = math.sqrt(fx * fx + fy * fy)
            if total > limit:
                fx *= limit / total
                fy *= limit / total
            ux, uy = ux_new, uy_new
        else:
            ux, uy = 0.0, 0.0
        state[k], state[k + 1] = ux, uy
        state[k + 2], state[k + 3], state[k + 4], state[k + 5] = vs_x, vs_y, fx, fy
        f0 = fx * ex0 + fy * ey0
        f1 = fx * ex1 + fy * ey1
        xfrc[b, 0], xfrc[b, 1], xfrc[b, 2] = f0, f1, 0.0
        # moment about the body's centre of mass of the force at p (its z is c2 - r)
        d0, d1, d2 = c0 - xipos[b, 0], c1 - xipos[b, 1], c2 - radius - xipos[b, 2]
        xfrc[b, 3] = -d2 * f1
        xfrc[b, 4] = d2 * f0
        xfrc[b, 5] = d0 * f1 - d1 * f0
    state[_PRIMED] = 1.0


@numba.njit(cache=True, nogil=True)
def _substeps(
    step1, step2, model, data, n, dt, bodies, roots, load_adr, params,
    xpos, xmat, xipos, cvel, subtree_com, sensordata, state, xfrc,
):  # fmt: skip
    for _ in range(n):
        _call(step1, model, data)
        _wheel_forces(
            dt, bodies, roots, load_adr, params, xpos, xmat, xipos, cvel, subtree_com, sensordata, state, xfrc
        )
        _call(step2, model, data)


@numba.njit(cache=True, nogil=True)
def _replay(
    functions, model, data, substeps, dt, ctrl, controls, bodies, roots, load_adr, params,
    xpos, xmat, xipos, cvel, subtree_com, sensordata, state, xfrc, reads,
):  # fmt: skip
    """Row k of ``controls`` (one value per ``ctrl`` entry) held over ``substeps`` physics steps, then the
    position- and velocity-stage functions and sensors of the new state (``CarRig.refresh``) copied to
    ``reads[k]``; ``functions``: the addresses of mj_step1, mj_step2, mj_fwdPosition, mj_sensorPos,
    mj_fwdVelocity, mj_sensorVel."""
    for k in range(controls.shape[0]):
        ctrl[:] = controls[k]
        _substeps(
            functions[0], functions[1], model, data, substeps, dt, bodies, roots, load_adr, params,
            xpos, xmat, xipos, cvel, subtree_com, sensordata, state, xfrc,
        )  # fmt: skip
        for f in range(2, 6):
            _call(functions[f], model, data)
        reads[k, :] = sensordata


def _patch_mobility(model: mujoco.MjModel, data: mujoco.MjData, body: int, radius: float) -> tuple[float, float]:
    """The inverse effective mass at wheel ``body``'s contact point along its tire frame's e_x and e_y, 1/kg:
    e' J M^-1 J' e with J the point's translational Jacobian, at the state of ``data`` (forward-computed)."""
    centre = data.xpos[body].copy()
    point = centre - np.array([0.0, 0.0, radius])
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, jacp, None, point, body)
    axis = data.xmat[body].reshape(3, 3)[:, 1]
    e_x = np.array([axis[1], -axis[0], 0.0]) / math.hypot(axis[0], axis[1])
    e_y = np.array([-e_x[1], e_x[0], 0.0])
    mobility = []
    for e in (e_x, e_y):
        force = jacp.T @ e
        response = np.zeros(model.nv)
        mujoco.mj_solveM(model, data, response.reshape(1, -1), force.reshape(1, -1))
        mobility.append(float(force @ response))
    return mobility[0], mobility[1]


def _views(data: mujoco.MjData) -> tuple[np.ndarray, ...]:
    """The arrays of ``data`` the substep loop reads and writes, in ``_substeps``' order."""
    d = data
    return d.xpos, d.xmat, d.xipos, d.cvel, d.subtree_com, d.sensordata, d.userdata, d.xfrc_applied


class SlipTires:
    """The slip tires of a compiled slip-tire car model, bound to one ``MjData``.

    Args:
        model: the compiled model (``build_spec`` with ``tire_model="slip"``).
        data: the MjData it steps (views of its arrays are taken once; another MjData needs its own SlipTires).
        tires: each axle's tire parameters.
        wheel_radius: the wheels' radius, m.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, tires: TireParameters, wheel_radius: float):
        if model.nuserdata < STATE_SIZE:
            raise ValueError(f"a slip-tire model needs nuserdata >= {STATE_SIZE}, got {model.nuserdata}")
        obj = mujoco.mjtObj
        self._bodies = np.array([mujoco.mj_name2id(model, obj.mjOBJ_BODY, w) for w in WHEELS], dtype=np.intp)
        self._roots = model.body_rootid[self._bodies].astype(np.intp)
        sensors = [mujoco.mj_name2id(model, obj.mjOBJ_SENSOR, LOAD_SENSOR.format(w)) for w in WHEELS]
        self._load_adr = model.sensor_adr[sensors].astype(np.intp)
        self._params = self._parameters(model, tires, wheel_radius)
        self._model_address = model._address
        self._data_address = data._address
        self._views = _views(data)
        names = ("mj_step1", "mj_step2", "mj_fwdPosition", "mj_sensorPos", "mj_fwdVelocity", "mj_sensorVel")
        self._replay_functions = np.array([_mujoco_function(name) for name in names], dtype=np.intp)

    def bind(self, data: mujoco.MjData) -> SlipTires:
        """These tires bound to ``data``, another MjData of the same model (the parameters are shared)."""
        bound = copy.copy(self)
        bound._data_address = data._address
        bound._views = _views(data)
        return bound

    def replay(self, model: mujoco.MjModel, data: mujoco.MjData, controls: np.ndarray, substeps: int) -> np.ndarray:
        """Each row of ``controls`` (shape ``(n, nu)``) as ``data.ctrl`` over ``substeps`` physics steps of the bound
        data (which must be ``data``), with the sensors brought up to date after each (``CarRig.refresh``), all in
        the compiled loop (the GIL released); returns the sensordata after each row, shape ``(n, nsensordata)``."""
        if data._address != self._data_address:
            raise ValueError("SlipTires.replay: data is not the MjData these tires are bound to")
        reads = np.empty((len(controls), model.nsensordata))
        _replay(
            self._replay_functions,
            self._model_address,
            self._data_address,
            substeps,
            float(model.opt.timestep),
            data.ctrl,
            np.ascontiguousarray(controls, dtype=np.float64),
            self._bodies,
            self._roots,
            self._load_adr,
            self._params,
            *self._views,
            reads,
        )
        return reads

    def _parameters(self, model: mujoco.MjModel, tires: TireParameters, radius: float) -> np.ndarray:
        scratch = mujoco.MjData(model)
        mujoco.mj_forward(model, scratch)
        params = np.empty((len(WHEELS), _P))
        for i, body in enumerate(self._bodies):
            axle = AXLE[i]
            load = tires.static_load_n[axle]
            w_x, w_y = _patch_mobility(model, scratch, int(body), radius)
            params[i] = (
                tires.longitudinal_n[axle] / load,
                tires.cornering_nprad[axle] / load,
                tires.relaxation_m,
                tires.mu_peak,
                tires.mu_slide,
                radius,
                w_x,
                w_y,
            )
        return params

    def step(self, model: mujoco.MjModel, nstep: int = 1) -> None:
        """``nstep`` physics substeps of the bound data at ``model.opt.timestep`` (read now), tire forces each; the
        compiled loop releases the GIL, so that threads step their own MjData at once."""
        _substeps(
            self._replay_functions[0],
            self._replay_functions[1],
            self._model_address,
            self._data_address,
            nstep,
            float(model.opt.timestep),
            self._bodies,
            self._roots,
            self._load_adr,
            self._params,
            *self._views,
        )
