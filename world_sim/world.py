"""The simulated world: MuJoCo physics, servos, terrain recentring and module failures.

The world is stepped one control period at a time. During a period the servos chase the
set-points last given: each physics step commands the speed
clip(k_p·(target − q), ±v_max), which a velocity loop limited to the torque limit realises;
a joint still faster than v_max after a step (the gearbox's top speed) is braked by an impulse
and its positions integrated again (see _run_physics). Contacts
bounce as ODE's do (the paper's simulator): one that hits faster than a threshold is sent
back at the restitution times its speed within the step.
A failed module's joints are driven by their servos (within their speed and torque limits)
to their lock angles and held by equality constraints where they settle, within
LOCK_CAPTURE_RAD of them. Modules can be attached and detached while the robot runs: the
model is edited as an MjSpec and the state carried over by element name.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass, field
from pathlib import Path

import llvmlite.binding as llvm
import mujoco
import numba
import numpy as np

from bus.validate import Diverged
from world_sim import module_geometry as geo
from world_sim import mujoco_layout as mjl
from world_sim.model_builder import (PhysicsConfig, RobotModel, anchor_body, body_name, build_robot, excluded_pairs,
                                     joint_name, lock_name, module_fragment, place_bodies, reach_m)
from world_sim.morphology import Morphology
from world_sim.terrain import GROUND_GEOM, Terrain


MAX_PHYSICS_STEPS_PER_TICK = 100_000
"""Physics steps a control period may hold (a 0.2 µs step at 20 ms; a run that fine would take
days per second of robot time)."""
MAX_SETTLE_S = 600.0
"""The longest a robot may stand before tick 0 (s): ten minutes of physics steps to compute."""
LOCK_CAPTURE_RAD = 0.05
LOCK_CAPTURE_RAD_S = 0.1
"""A failing joint is locked where it is once its servo has brought it within LOCK_CAPTURE_RAD
(rad) of its lock angle and it turns slower than LOCK_CAPTURE_RAD_S (rad/s). The servo's
position loop stops short by 1/40 rad per N·m of load, so it settles within reach under loads
up to 2 N·m; an unloaded joint settles within 0.005 rad."""
LIFT_TOLERANCE_M = 1e-4
"""How deep a module plugged in may still reach into the ground once the robot is lifted (m)."""
MAX_LIFTS = 100
"""Lifts by the contacts' depth after plugging a module in, at most (a hull sunk into a hill takes about 6)."""


@dataclass(frozen=True)
class WorldConfig:
    """control_period_s: time between two set-point updates (s). settle_s: time the robot
    stands with zero set-points after being dropped, before tick 0 (s)."""

    control_period_s: float = 0.02
    settle_s: float = 1.0
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    terrain: Terrain = field(default_factory=Terrain)

    def __post_init__(self) -> None:
        if not self.control_period_s > 0:
            raise ValueError(f"control_period_s must be > 0, got {self.control_period_s}")
        if not 0 <= self.settle_s <= MAX_SETTLE_S:
            raise ValueError(f"settle_s must be in [0, {MAX_SETTLE_S:g}] s, got {self.settle_s}")
        # As floats: a world.json written by hand may hold 1 for 1.0 s, and a tick's time
        # computed from an int would be one, which no Tick message carries.
        object.__setattr__(self, "control_period_s", float(self.control_period_s))
        object.__setattr__(self, "settle_s", float(self.settle_s))
        ratio = self.control_period_s / self.physics.timestep_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"control_period_s ({self.control_period_s} s) must be a whole number of physics steps, "
                             f"timestep_s ({self.physics.timestep_s} s)")
        if round(ratio) > MAX_PHYSICS_STEPS_PER_TICK:
            raise ValueError(f"timestep_s {self.physics.timestep_s:g} s makes {ratio:.3g} physics steps per control "
                             f"period (control_period_s {self.control_period_s:g} s); at most {MAX_PHYSICS_STEPS_PER_TICK}")
        slope = self.terrain.steepest_slope
        if slope > self.physics.friction:
            raise ValueError(
                f"amplitude_m {self.terrain.amplitude_m:g} makes slopes of up to {slope:.3g} (rise per run), "
                f"steeper than friction {self.physics.friction:g} holds a standing module on; "
                f"at most {self.physics.friction / self.terrain.wavenumber_rad_m:.3g} m with this friction"
            )

    @property
    def physics_steps_per_tick(self) -> int:
        return round(self.control_period_s / self.physics.timestep_s)

    @classmethod
    def from_dict(cls, data: dict) -> WorldConfig:
        return cls(**{**data, "physics": PhysicsConfig(**data["physics"]), "terrain": Terrain(**data["terrain"])})


class SimulationDiverged(Diverged):
    """MuJoCo found a NaN or infinite position, speed, acceleration or control and reset the
    simulation, or every servo's command."""


_DIVERGED_WARNINGS = (("position", mujoco.mjtWarning.mjWARN_BADQPOS), ("speed", mujoco.mjtWarning.mjWARN_BADQVEL),
                      ("acceleration", mujoco.mjtWarning.mjWARN_BADQACC), ("control", mujoco.mjtWarning.mjWARN_BADCTRL))
"""The warnings with which mj_step resets the state to the model's start (mj_checkPos/Vel/Acc),
or sets every control to 0 for the step (a NaN set-point: the whole robot would go limp)."""


def _mujoco_library() -> str:
    """Path of the MuJoCo C library that the Python bindings load (it ships inside the package)."""
    folder = Path(mujoco.__file__).parent
    for pattern in ("libmujoco.so.*", "libmujoco.*.dylib", "mujoco.dll"):
        for path in sorted(folder.glob(pattern)):
            return str(path)
    raise ImportError(f"MuJoCo's C library is not in {folder}")


# The compiled physics loop calls MuJoCo's C functions itself: through the bindings, one call per
# physics step (with the servo and limiter loops between) cost as much as the step. Pointers
# (MjModel._address, MjData._address, array data) are passed as 64-bit integers, which have their ABI.
# A MuJoCo error inside (mju_error: e.g. its arena exhausted) cannot unwind through the compiled
# frames and aborts the process instead of raising mujoco.FatalError; the rows written so far stay.
_C_FUNCTIONS = {  # name: its arguments, a for an address, i for an int, d for a double (all return void)
    "mj_solveM": "aaaai", "mj_integratePos": "aaad", "mju_copy": "aai", "mj_checkPos": "aa", "mj_checkVel": "aa",
    "mj_checkAcc": "aa", "mj_fwdPosition": "aa", "mj_fwdVelocity": "aa", "mj_forwardSkip": "aaii", "mj_implicit": "aa",
}
if numba.config.DISABLE_JIT:  # the kernels run as plain Python (see tests/unit/test_compiled_kernels.py)
    _libmujoco = ctypes.CDLL(_mujoco_library())
    _ARGUMENT_TYPES = {"a": ctypes.c_uint64, "i": ctypes.c_int32, "d": ctypes.c_double}

    def _c_function(name: str):
        function = getattr(_libmujoco, name)
        kinds = _C_FUNCTIONS[name]
        function.argtypes, function.restype = tuple(_ARGUMENT_TYPES[kind] for kind in kinds), None
        return lambda *args: function(*(float(a) if kind == "d" else int(a) for a, kind in zip(args, kinds)))
else:
    llvm.load_library_permanently(_mujoco_library())
    _ARGUMENT_TYPES = {"a": numba.types.uint64, "i": numba.types.int32, "d": numba.types.float64}

    def _c_function(name: str):
        return numba.types.ExternalFunction(name, numba.types.void(*(_ARGUMENT_TYPES[kind] for kind in _C_FUNCTIONS[name])))
_mj_solveM, _mj_integratePos, _mju_copy = _c_function("mj_solveM"), _c_function("mj_integratePos"), _c_function("mju_copy")
_mj_checkPos, _mj_checkVel, _mj_checkAcc = _c_function("mj_checkPos"), _c_function("mj_checkVel"), _c_function("mj_checkAcc")
_mj_fwdPosition, _mj_fwdVelocity = _c_function("mj_fwdPosition"), _c_function("mj_fwdVelocity")
_mj_forwardSkip, _mj_implicit = _c_function("mj_forwardSkip"), _c_function("mj_implicit")
_SKIP_POSITION_AND_VELOCITY = int(mujoco.mjtStage.mjSTAGE_VEL)
_CONTACT_FIELDS = ("ncon", "contact", "efc_vel", "efc_aref", "contact_size", "contact_dim", "contact_efc_address")
_NCON, _CONTACT, _EFC_VEL, _EFC_AREF, _CONTACT_SIZE, _CONTACT_DIM, _CONTACT_EFC_ADDRESS = range(len(_CONTACT_FIELDS))
_CONTACT_LAYOUT = np.fromiter(map(mjl.checked_contact_layout().__getitem__, _CONTACT_FIELDS), dtype=np.int64)
"""mujoco_layout's byte offsets (mjData, mjContact) in the order of _CONTACT_FIELDS. The indices
live in this file because the compiled kernels freeze them as constants and Numba's cache keys
on this file's source only."""
_MAX_CONTACT_ROWS = 10
"""A contact's constraint rows: 2(dim − 1) for a pyramidal cone, dim ≤ 6."""


# The loops over the joints are compiled (Numba, no fast-math) with explicit signatures: compiled
# (or loaded from Numba's cache) at import time. Compiled and run as Python they give the same bits.
@numba.njit("void(float64[:], float64[:], int64[:], boolean[:], float64, float64, float64[:], int64[:])", cache=True)
def _command_speeds(targets, qpos, qadr, locked, gain_1_s, v_max, ctrl, actuator):
    """Write each servo's speed command clip(k_p·(target − q), ±v_max) (rad/s, 0 if locked) into ctrl."""
    for i in range(targets.shape[0]):
        speed = gain_1_s * (targets[i] - qpos[qadr[i]])
        speed = max(speed, -v_max)
        speed = min(speed, v_max)
        ctrl[actuator[i]] = 0.0 if locked[i] else speed


@numba.njit("void(float64[:], int64[:], int64[:], float64, float64, float64, float64[:, :])", cache=True)
def _limit_drive_torques(qvel, dadr, actuator, torque_limit, torque_at_v_max, v_max, forcerange):
    """Set each servo's torque range for the coming step: braking up to torque_limit, driving
    (in the joint's direction of turning) up to a limit that falls linearly with the speed
    from torque_limit at rest to torque_at_v_max at v_max (N·m) and on beyond, never below 0
    (torque_at_v_max = torque_limit, the default: a flat limit)."""
    for i in range(dadr.shape[0]):
        speed = qvel[dadr[i]]
        drive = max(0.0, torque_limit - (torque_limit - torque_at_v_max) * abs(speed) / v_max)
        row = actuator[i]
        if speed >= 0:
            forcerange[row, 0] = -torque_limit
            forcerange[row, 1] = drive
        else:
            forcerange[row, 0] = -drive
            forcerange[row, 1] = torque_limit


@numba.njit("int64(float64[:], int64[:], float64, int64[:], float64[:], int64)", cache=True)
def _add_over_speed_joints(qvel, dadr, v_max, over_dof, direction, n):
    """Append to over_dof[n:] the degree of freedom of every joint turning faster than v_max
    that is not among over_dof[:n] yet, and its direction of turning (±1) to direction.
    Returns the new count."""
    for i in range(dadr.shape[0]):
        speed = qvel[dadr[i]]
        if abs(speed) > v_max:
            known = False
            for k in range(n):
                known = known or over_dof[k] == dadr[i]
            if not known:
                over_dof[n] = dadr[i]
                direction[n] = 1.0 if speed > 0.0 else -1.0
                n += 1
    return n


@numba.njit("void(float64[:], float64[:, :], int64[:], float64[:], int64, float64[:, :])", cache=True)
def _brake(qvel, response, over_dof, wanted, n, block):
    """qvel += Σ_k λ_k · response[k] with the impulses λ that change the speeds of the n joints
    over_dof[:n] by wanted[:n] (rad/s), given the velocity responses response[k] = M⁻¹ e_k.
    λ solves A λ = wanted with A = M⁻¹ restricted to those DOFs: symmetric positive definite, so
    Gaussian elimination without pivoting (one joint: λ = wanted / A). Overwrites wanted and block."""
    a = block[:n, :n]
    for i in range(n):
        for j in range(n):
            a[i, j] = response[i, over_dof[j]]
    impulse = wanted[:n]
    for k in range(n):
        for i in range(k + 1, n):
            factor = a[i, k] / a[k, k]
            for j in range(k + 1, n):
                a[i, j] -= factor * a[k, j]
            impulse[i] -= factor * impulse[k]
    for k in range(n - 1, -1, -1):
        rest = impulse[k]
        for j in range(k + 1, n):
            rest -= a[k, j] * impulse[j]
        impulse[k] = rest / a[k, k]
    for j in range(qvel.shape[0]):
        change = 0.0
        for k in range(n):
            change += impulse[k] * response[k, j]
        qvel[j] += change


@numba.njit("int64(uint64, uint64, float64[:], float64, int64[:], float64[:], int64, int64, float64[:, :], float64[:, :], "
            "float64[:], float64[:, :], float64[:], int64[:])", cache=True)
def _hold_at_limit(model, data, qvel, v_max, over_dof, direction, n, solved, unit_rows, response, wanted, block,
                   qvel_free, set_changes):
    """Set qvel to the unbraked speeds qvel_free plus the impulses that hold the n joints over_dof[:n]
    at direction·v_max; returns how many joints stay in that set. A joint whose impulse would drive
    it forward leaves the set (a gearbox holds back, never pushes) and the rest are solved again.
    response[:solved] already hold the velocity responses M⁻¹ e_k of the first ``solved`` joints:
    within one physics step M does not change, so only the joints new to the set are solved for.
    Counts in set_changes[1] each time joints leave the set."""
    while n > 0:
        for k in range(solved, n):
            unit_rows[k, :] = 0.0
            unit_rows[k, over_dof[k]] = 1.0
        if n > solved:  # rows solved..n-1: M⁻¹ e_k
            _mj_solveM(model, data, response.ctypes.data + solved * response.strides[0],
                       unit_rows.ctypes.data + solved * unit_rows.strides[0], n - solved)
        for k in range(n):
            wanted[k] = direction[k] * v_max - qvel_free[over_dof[k]]
        qvel[:] = qvel_free
        _brake(qvel, response, over_dof, wanted, n, block)  # wanted now holds the impulses
        kept = 0
        for k in range(n):
            if wanted[k] * direction[k] <= 0.0:
                over_dof[kept], direction[kept] = over_dof[k], direction[k]
                response[kept, :] = response[k, :]
                kept += 1
        if kept == n:
            return n
        n = solved = kept
        set_changes[1] += 1
    qvel[:] = qvel_free  # every joint left the set
    return 0


@numba.njit("int64(uint64, uint64, float64[:], int64[:], float64, int64[:], float64[:], float64[:, :], float64[:, :], "
            "float64[:], float64[:, :], float64[:], int64[:])", cache=True)
def _limit_speeds(model, data, qvel, dadr, v_max, over_dof, direction, unit_rows, response, wanted, block, qvel_free,
                  set_changes):
    """Brake the joints so that none turns faster than v_max; returns how many were braked.

    Braking some joints changes the speeds of the others, and can push one over v_max: the set
    of braked joints grows until none is over, each time solved afresh from the unbraked
    speeds ``qvel_free`` with every braked joint held at ±v_max (``_hold_at_limit``). In the
    compiled-kernel test's scenario the set grew at most twice in one step; the passes are
    capped at three per joint in case joints leaving and rejoining the set cycle (the last
    pass then stands). Counts in set_changes[0] each time the set grows."""
    n = _add_over_speed_joints(qvel, dadr, v_max, over_dof, direction, 0)
    if n == 0:
        return 0
    qvel_free[:] = qvel
    solved = 0
    for _ in range(3 * dadr.shape[0]):
        n = solved = _hold_at_limit(model, data, qvel, v_max, over_dof, direction, n, solved, unit_rows, response,
                                    wanted, block, qvel_free, set_changes)
        grown = _add_over_speed_joints(qvel, dadr, v_max, over_dof, direction, n)
        if grown == n:
            break
        n = grown
        set_changes[0] += 1
    return n


@numba.njit("int64(uint64, int64[:], float64, float64, float64, int32[:], int64[:], float64[:, :])", cache=True)
def _bounce_at_impacts(data, layout, restitution, bounce_speed, timestep_s, ints, address, rows):
    """ODE's bounce (the paper's simulator, Webots, runs on ODE): every contact whose surfaces
    approach faster than bounce_speed (m/s) gets the reference acceleration that turns its
    normal speed v into −restitution·v within this step of timestep_s; returns how many did.
    Runs between MuJoCo's velocity stage and its constraint solver, on the rows of
    ``data`` (an address) found with ``layout`` (_CONTACT_LAYOUT). MuJoCo's
    contacts are pyramidal: a contact's 2(dim − 1) rows are its normal plus or minus μ times a
    tangent, so the rows' mean speed is the normal's, and shifting every row's reference by the
    same amount changes only the normal's. ints, address and rows are work space; mju_copy moves
    whole doubles, so each int read takes 8 bytes, the int and the 4 after it in its struct.
    Addresses are summed as int64: NumPy's rules (and Numba's) make uint64 + int64 a float."""
    data = np.int64(data)
    _mju_copy(ints.ctypes.data, data + layout[_NCON], 1)
    n_contacts = ints[0]
    _mju_copy(address.ctypes.data, data + layout[_CONTACT], 1)
    contacts = address[0]
    _mju_copy(address.ctypes.data, data + layout[_EFC_VEL], 1)
    row_speeds = address[0]
    _mju_copy(address.ctypes.data, data + layout[_EFC_AREF], 1)
    row_references = address[0]
    speed, reference = rows[0], rows[1]
    bounced = 0
    for i in range(n_contacts):
        contact = contacts + i * layout[_CONTACT_SIZE]
        _mju_copy(ints.ctypes.data, contact + layout[_CONTACT_EFC_ADDRESS], 1)
        first_row = ints[0]
        if first_row < 0:  # excluded from the constraints
            continue
        _mju_copy(ints.ctypes.data, contact + layout[_CONTACT_DIM], 1)
        n_rows = max(1, 2 * (ints[0] - 1))
        _mju_copy(speed.ctypes.data, row_speeds + 8 * first_row, n_rows)
        normal_speed = 0.0
        for r in range(n_rows):
            normal_speed += speed[r]
        normal_speed /= n_rows
        if normal_speed < -bounce_speed:
            _mju_copy(reference.ctypes.data, row_references + 8 * first_row, n_rows)
            normal_reference = 0.0
            for r in range(n_rows):
                normal_reference += reference[r]
            normal_reference /= n_rows
            change = -(1.0 + restitution) * normal_speed / timestep_s - normal_reference
            for r in range(n_rows):
                reference[r] += change
            _mju_copy(row_references + 8 * first_row, reference.ctypes.data, n_rows)
            bounced += 1
    return bounced


@numba.njit("int64(uint64, uint64, int64[:], float64, float64, float64, int32[:], int64[:], float64[:, :])", cache=True)
def _step(model, data, layout, restitution, bounce_speed, timestep_s, ints, address, rows):
    """One MuJoCo step as mj_step takes it (the model integrates implicitfast), with ODE's bounce
    (``_bounce_at_impacts``, if restitution > 0) before the constraint solver; returns the
    number of contacts bounced."""
    _mj_checkPos(model, data)
    _mj_checkVel(model, data)
    _mj_fwdPosition(model, data)
    _mj_fwdVelocity(model, data)
    bounced = 0
    if restitution > 0.0:
        bounced = _bounce_at_impacts(data, layout, restitution, bounce_speed, timestep_s, ints, address, rows)
    _mj_forwardSkip(model, data, _SKIP_POSITION_AND_VELOCITY, 0)
    _mj_checkAcc(model, data)
    _mj_implicit(model, data)
    return bounced


@numba.njit("void(uint64, uint64, int64, float64[:], float64[:], float64[:], float64[:], int64[:], int64[:], int64[:], "
            "boolean[:], float64, float64, int64[:], float64[:], float64[:, :], float64[:, :], float64[:], float64[:, :], "
            "float64[:], int64[:], int64[:], float64, float64, float64[:, :], float64[:], float64, int64[:], float64, "
            "float64, int32[:], int64[:], float64[:, :], int64[:])", cache=True)
def _physics_steps(model, data, n_steps, targets, qpos, qvel, ctrl, qadr, dadr, actuator, locked, gain_1_s, v_max,
                   over_dof, direction, unit_rows, response, wanted, block, qvel_free, brake_counts, set_changes,
                   torque_limit, torque_at_v_max, forcerange, qpos_start, timestep_s, layout, restitution, bounce_speed,
                   ints, address, rows, bounce_count):
    """n_steps MuJoCo steps of the robot at ``model``/``data`` (addresses), each with the servos'
    speed commands and torque ranges (``forcerange``: the model's actuator_forcerange) before it
    and the speed limiter after it; after braking, the step's positions are integrated again
    from ``qpos_start`` with the braked speeds (timestep_s). brake_counts[k] counts the steps
    after which 0, 1, or 2 and more joints had to be braked; set_changes counts the times the
    limiter's set of braked joints grew, and the times joints left it. Each step bounces the
    contacts that hit faster than bounce_speed with ``restitution`` (``_step``; layout, ints,
    address and rows as there) and adds their number to bounce_count[0]."""
    for _ in range(n_steps):
        _command_speeds(targets, qpos, qadr, locked, gain_1_s, v_max, ctrl, actuator)
        _limit_drive_torques(qvel, dadr, actuator, torque_limit, torque_at_v_max, v_max, forcerange)
        qpos_start[:] = qpos
        bounce_count[0] += _step(model, data, layout, restitution, bounce_speed, timestep_s, ints, address, rows)
        braked = _limit_speeds(model, data, qvel, dadr, v_max, over_dof, direction, unit_rows, response, wanted,
                               block, qvel_free, set_changes)
        if braked:
            qpos[:] = qpos_start
            _mj_integratePos(model, qpos.ctypes.data, qvel.ctypes.data, timestep_s)
        brake_counts[min(braked, 2)] += 1


TURNED_OVER_BELOW = -0.9
RIGHTED_ABOVE = 0.9
"""The robot counts as turned over once the up axis of its root module's start pose points
below this z component (a cosine), and as righted again once it points above RIGHTED_ABOVE.
The root body is one hemisphere, which the module's own joints tilt: a turn about the
outer joint's cube diagonal keeps a third of the vertical, and a Type 2 gait swung it
past -0.5 and back within 0.3 s without falling. The wide band also keeps a robot lying on
its side from flapping between the two."""


class World:
    """One robot in MuJoCo. Joint and set-point order is the morphology's module order,
    then (outer_a, central, outer_b) within each module."""

    def __init__(self, morphology: Morphology, config: WorldConfig = WorldConfig()):
        self.config = config
        self.morphology = morphology
        self._reach_m = self.terrain_reach(morphology)
        self.robot: RobotModel = build_robot(morphology, config.terrain, config.physics)
        self.model_xml = self.robot.xml
        """MJCF of the robot as it is now (attachments included)."""
        self.model = self.robot.compile()
        self.data = mujoco.MjData(self.model)
        n = 3 * len(morphology.module_ids)
        self.targets = np.zeros(n)
        self.locked = np.zeros(n, dtype=bool)
        self.locking = np.zeros(n, dtype=bool)
        """Joints of failed modules that their servos are still driving to their lock angles."""
        self._lock_target = np.zeros(n)
        self._held_at = np.zeros(n)
        """The angle each locked joint is held at (rad): where its servo settled."""
        self._index(morphology)
        self.offset_xy = np.zeros(2)
        self.tick = 0
        self.brake_counts = np.zeros(3, dtype=np.int64)
        """Physics steps after which the speed limiter braked 0, 1, or 2 and more joints."""
        self.braked_set_changes = np.zeros(2, dtype=np.int64)
        """Times the speed limiter's set of braked joints grew within a step, and times joints left it."""
        self.bounce_count = np.zeros(1, dtype=np.int64)
        """Contacts bounced off (ODE's bounce: faster than PhysicsConfig.bounce_speed_m_s) so far."""
        self._bounce_ints = np.zeros(2, dtype=np.int32)
        self._bounce_address = np.zeros(1, dtype=np.int64)
        self._bounce_rows = np.zeros((2, _MAX_CONTACT_ROWS))
        self._settle()
        self._root_up_local = self.data.xmat[self._root_body].reshape(3, 3)[2].copy()
        """The root body's axis (in its own frame) that points up once the robot has settled."""
        self.upside_down = False

    def _index(self, morphology: Morphology) -> None:
        """Look up the model's addresses of every module's joints, servos and locks."""
        self.morphology = morphology
        self.module_ids = morphology.module_ids
        model, find = self.model, mujoco.mj_name2id
        names = [(m, j) for m in self.module_ids for j in geo.JOINTS]
        joint_ids = [find(model, mujoco.mjtObj.mjOBJ_JOINT, joint_name(m, j)) for m, j in names]
        self._qadr = np.array([model.jnt_qposadr[j] for j in joint_ids], dtype=np.int64)
        self._dadr = np.array([model.jnt_dofadr[j] for j in joint_ids], dtype=np.int64)
        self._actuator = np.array([find(model, mujoco.mjtObj.mjOBJ_ACTUATOR, joint_name(m, j)) for m, j in names],
                                  dtype=np.int64)
        # Work space of the speed limiter, one row per joint (the first ones used at each step).
        self._over_dof = np.zeros(len(names), dtype=np.int64)
        self._direction = np.zeros(len(names))
        self._qvel_free = np.zeros(model.nv)
        self._qpos_start = np.zeros(model.nq)
        self._unit_rows = np.zeros((len(names), model.nv))
        self._response = np.zeros((len(names), model.nv))
        self._wanted = np.zeros(len(names))
        self._block = np.zeros((len(names), len(names)))
        self._lock_eq = np.array([find(model, mujoco.mjtObj.mjOBJ_EQUALITY, lock_name(m, j)) for m, j in names])
        self._slot = {m: slice(3 * i, 3 * i + 3) for i, m in enumerate(self.module_ids)}
        self._root_body = find(model, mujoco.mjtObj.mjOBJ_BODY, body_name(morphology.root, "inner_a"))

    @property
    def sim_time_s(self) -> float:
        """Time since tick 0 (s)."""
        return self.tick * self.config.control_period_s

    def _run_physics(self, n_steps: int) -> None:
        """n_steps physics steps: each servo chases its set-point, then the gearbox's top speed
        is enforced. The gearbox cannot turn faster than v_max even when the load drives it (the
        velocity loop alone overshoots on the light hemispheres): joints over it are braked by
        internal impulses which, through the inverse mass matrix, change every velocity
        consistently, so the robot's momentum is kept and energy only lost. (Overwriting the
        joint speeds instead pumped energy into a robot in the air.) mj_step has already moved
        the positions with the unbraked speeds, so after braking they are integrated again from
        the step's start with the braked ones: otherwise joints turned up to 1.8 times faster
        than v_max (3.6 times with a stiff velocity loop), and a robot in the air gained momentum."""
        p, data = self.config.physics, self.data
        _physics_steps(self.model._address, data._address, n_steps, self.targets, data.qpos, data.qvel, data.ctrl,
                       self._qadr, self._dadr, self._actuator, self.locked, p.position_gain_1_s, p.max_speed_rad_s,
                       self._over_dof, self._direction, self._unit_rows, self._response, self._wanted, self._block,
                       self._qvel_free, self.brake_counts, self.braked_set_changes, p.torque_limit_nm,
                       p.drive_torque_at_max_speed_nm, self.model.actuator_forcerange, self._qpos_start, p.timestep_s,
                       _CONTACT_LAYOUT, p.restitution, p.bounce_speed_m_s, self._bounce_ints, self._bounce_address,
                       self._bounce_rows, self.bounce_count)

    def _settle(self) -> None:
        self._run_physics(round(self.config.settle_s / self.config.physics.timestep_s))
        self._update_com()

    def set_targets(self, module_id: str, angles_rad) -> None:
        """Servo set-points of one module (rad, relative to its zero posture)."""
        self.targets[self._slot[module_id]] = angles_rad

    def step(self) -> None:
        """Advance one control period."""
        if self.locking.any():
            angles, speeds = self.data.qpos[self._qadr], self.data.qvel[self._dadr]
            settled = (np.abs(angles - self._lock_target) <= LOCK_CAPTURE_RAD) & (np.abs(speeds) <= LOCK_CAPTURE_RAD_S)
            for i in np.flatnonzero(self.locking & settled):
                self.locking[i], self.locked[i], self._held_at[i] = False, True, angles[i]
                self.model.eq_data[self._lock_eq[i], 0] = self._held_at[i]
                self.data.eq_active[self._lock_eq[i]] = 1
            self.targets[self.locking] = self._lock_target[self.locking]  # whatever their controllers send
        self._run_physics(self.config.physics_steps_per_tick)
        bad = [what for what, warning in _DIVERGED_WARNINGS if self.data.warning[warning].number]
        if bad:
            # MuJoCo has reset the state to the start pose, or zeroed the servos: any reward from
            # here on would be wrong.
            raise SimulationDiverged(f"the physics diverged (NaN/Inf {' and '.join(bad)}) at t = {self.sim_time_s:.2f} s")
        self.tick += 1
        self._recentre()
        self._update_com()

    def root_up_z(self) -> float:
        """z component (world) of the root module's start-pose up axis: 1 upright, -1 upside down."""
        return float(self.data.xmat[self._root_body].reshape(3, 3)[2] @ self._root_up_local)

    def posture_change(self) -> tuple[str, dict] | None:
        """("turned_over" or "righted", the event's fields) if the robot has just done so, else
        None; call after each step. Both engines record what it returns, so their events agree.
        A turned-over robot's window can score as fast as a gait: the fall moves its centre of
        mass."""
        up_z = self.root_up_z()
        if not self.upside_down and up_z < TURNED_OVER_BELOW:
            self.upside_down = True
            return "turned_over", {"up_z": round(up_z, 3)}
        if self.upside_down and up_z > RIGHTED_ABOVE:
            self.upside_down = False
            return "righted", {"up_z": round(up_z, 3)}
        return None

    def _update_com(self) -> None:
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        self._com = self.data.subtree_com[self._root_body].copy()

    def _recentre(self) -> None:
        x, y = self.data.qpos[0], self.data.qpos[1]
        shift_x, shift_y = self.config.terrain.recentre_shift(x, y, self._reach_m)
        if shift_x or shift_y:
            self.data.qpos[0] += shift_x
            self.data.qpos[1] += shift_y
            self.offset_xy -= (shift_x, shift_y)

    def com_xy(self) -> tuple[float, float]:
        """Robot centre of mass in the xy-plane, including all recentring shifts (m)."""
        return float(self._com[0] + self.offset_xy[0]), float(self._com[1] + self.offset_xy[1])

    def com(self) -> np.ndarray:
        """Centre of mass in the simulation frame (m)."""
        return self._com.copy()

    def joint_angles(self, module_id: str) -> np.ndarray:
        return self.data.qpos[self._qadr[self._slot[module_id]]].copy()

    def joint_speeds(self, module_id: str) -> np.ndarray:
        return self.data.qvel[self._dadr[self._slot[module_id]]].copy()

    def lock_module(self, module_id: str, angles_rad=None) -> None:
        """Lock a module's joints at angles_rad (default: the initial angles, 0) from the next
        step on: their servos drive them there, within their speed and torque limits, and
        each is held where it settles (see LOCK_CAPTURE_RAD) by an equality constraint as
        stiff as the physics step allows (a swinging robot's impacts then push it by up to
        about 0.01 rad: tests/unit/world_sim/test_servos.py). A joint its servo cannot bring
        that close under its load keeps being driven towards it."""
        self.unlock_module(module_id)
        s = self._slot[module_id]
        self._lock_target[s] = 0.0 if angles_rad is None else angles_rad
        self.locking[s] = True

    def unlock_module(self, module_id: str) -> None:
        s = self._slot[module_id]
        self.locked[s] = self.locking[s] = False
        for i in range(s.start, s.stop):
            self.data.eq_active[self._lock_eq[i]] = 0

    def attach(self, morphology: Morphology, module_id: str) -> None:
        """Plug in ``module_id``, the one module that ``morphology`` has and this robot lacks,
        in its zero posture on its parent's connector, without restarting the simulation.
        Its servos start at zero set-points; the reported centre of mass does not jump in the
        plane. If the new module would reach into the ground, the robot is lifted out first."""
        if set(morphology.module_ids) != set(self.module_ids) | {module_id} or module_id in self.module_ids:
            raise ValueError(f"{morphology.source} must be this robot plus {module_id!r}")
        placement = place_bodies(morphology)
        anchor = anchor_body(placement, module_id)
        parent = placement.parent[anchor]
        spec = mujoco.MjSpec.from_string(self.model_xml)
        fragment = module_fragment(morphology, module_id, self.config.physics)
        spec.body(body_name(*parent)).add_frame().attach_body(fragment.body(anchor[1]), f"{module_id}/", "")
        for x, y in excluded_pairs(parent[0], module_id, placement):  # in module order, as build_robot does
            spec.add_exclude(bodyname1=body_name(*x), bodyname2=body_name(*y))
        self._rebuild(spec, morphology)
        self._lift_out_of_the_ground(module_id)

    def ground_penetration_m(self, module_id: str) -> float:
        """How deep ``module_id``'s spheres reach into the ground now (m; 0 if not at all)."""
        mujoco.mj_forward(self.model, self.data)
        find = mujoco.mj_name2id
        ground = find(self.model, mujoco.mjtObj.mjOBJ_GEOM, GROUND_GEOM)
        bodies = {find(self.model, mujoco.mjtObj.mjOBJ_BODY, body_name(module_id, b)) for b in geo.BODIES}
        depth = 0.0
        for contact in self.data.contact[:self.data.ncon]:
            if ground in (contact.geom1, contact.geom2):
                other = contact.geom2 if contact.geom1 == ground else contact.geom1
                if self.model.geom_bodyid[other] in bodies:
                    depth = max(depth, -float(contact.dist))
        return depth

    def _lift_out_of_the_ground(self, module_id: str) -> None:
        """A module plugged in while the parent's hemisphere is tilted can reach into the
        ground; the contact would then fling the robot. Lift the robot so that it does not
        (as a person plugging it in would), and let it drop from there. Against a height
        field a deeply sunk hull's contacts report only part of its depth, so the robot is
        lifted by what they report until less than LIFT_TOLERANCE_M remains."""
        lifted = False
        for _ in range(MAX_LIFTS):
            depth = self.ground_penetration_m(module_id)
            if depth <= (LIFT_TOLERANCE_M if lifted else 0.0):
                break
            self.data.qpos[2] += depth
            lifted = True
        if lifted:
            self._update_com()

    def detach(self, morphology: Morphology, module_id: str) -> None:
        """Unplug ``module_id`` (``morphology`` is this robot without it) and take it away."""
        if set(morphology.module_ids) != set(self.module_ids) - {module_id} or module_id not in self.module_ids:
            raise ValueError(f"{morphology.source} must be this robot without {module_id!r}")
        placement = place_bodies(self.morphology)
        anchor = anchor_body(placement, module_id)
        spec = mujoco.MjSpec.from_string(self.model_xml)
        spec.delete(spec.body(body_name(*anchor)))  # with its subtree, servos, locks and exclusions
        # An attached module's body came with copies of its fragment's meshes and default classes
        # under its id ("x/..."), which a later attach of the same id would add again under the same
        # names. Its defaults are one tree under "x/main": deleting that deletes them all (once no
        # body refers to them: MuJoCo 4.0.1 crashes otherwise).
        for mesh in [m for m in spec.meshes if m.name.startswith(f"{module_id}/")]:
            spec.delete(mesh)
        if (defaults := spec.find_default(f"{module_id}/main")) is not None:
            spec.delete(defaults)
        self._rebuild(spec, morphology)

    def terrain_reach(self, morphology: Morphology) -> float:
        """How far the robot reaches from its root (model_builder.reach_m); ValueError if the
        terrain's height field is too small for it to stay on (Terrain.periods_for)."""
        reach, terrain = reach_m(morphology), self.config.terrain
        if not terrain.flat and (needed := terrain.periods_for(reach)) > terrain.periods:
            raise ValueError(f"a height field of {terrain.periods} terrain periods is too small for {morphology.name}, "
                             f"which reaches {reach:.2f} m from its root: it needs {needed}")
        return reach

    def _rebuild(self, spec: mujoco.MjSpec, morphology: Morphology) -> None:
        """Compile the edited model and carry the state over: joints by name, time, the
        servos' set-points and locks of the modules that stay."""
        self._reach_m = self.terrain_reach(morphology)
        com_before = np.array(self.com_xy())
        old_model, old_data, old_slot = self.model, self.data, self._slot
        old = {m: (self.targets[s].copy(), self.locked[s].copy(), self.locking[s].copy(), self._lock_target[s].copy(),
                   self._held_at[s].copy())
               for m, s in old_slot.items()}
        self.model = self.robot.with_terrain(spec.compile())
        self.model_xml = spec.to_xml()
        self.data = mujoco.MjData(self.model)
        carry_state(old_model, old_data, self.model, self.data)
        n = 3 * len(morphology.module_ids)
        self.targets, self.locked, self.locking = np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        self._lock_target, self._held_at = np.zeros(n), np.zeros(n)
        self._index(morphology)
        for module_id, (targets, locked, locking, lock_target, held_at) in old.items():
            if module_id in self._slot:
                s = self._slot[module_id]
                self.targets[s], self.locked[s], self.locking[s] = targets, locked, locking
                self._lock_target[s], self._held_at[s] = lock_target, held_at
        for i in np.flatnonzero(self.locked):
            self.model.eq_data[self._lock_eq[i], 0] = self._held_at[i]
            self.data.eq_active[self._lock_eq[i]] = 1
        self._update_com()
        self.offset_xy += com_before - np.array(self.com_xy())

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far, by name (empty when the simulation is healthy)."""
        return {
            mujoco.mjtWarning(i).name: int(w.number)
            for i, w in enumerate(self.data.warning)
            if w.number > 0
        }

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.data.qpos)) and np.all(np.isfinite(self.data.qvel)))


def carry_state(old_model: mujoco.MjModel, old_data: mujoco.MjData, model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Copy time, and position, velocity and solver warm start of every joint the new model
    shares (by name) with the old one; new joints stay at their reference position, at rest."""
    data.time = old_data.time
    for j in range(model.njnt):
        old = mujoco.mj_name2id(old_model, mujoco.mjtObj.mjOBJ_JOINT, model.joint(j).name)
        if old < 0:
            continue
        nq, nv = (7, 6) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else (1, 1)
        q, oq = model.jnt_qposadr[j], old_model.jnt_qposadr[old]
        v, ov = model.jnt_dofadr[j], old_model.jnt_dofadr[old]
        data.qpos[q:q + nq] = old_data.qpos[oq:oq + nq]
        data.qvel[v:v + nv] = old_data.qvel[ov:ov + nv]
        data.qacc_warmstart[v:v + nv] = old_data.qacc_warmstart[ov:ov + nv]


def total_mass_kg(world: World) -> float:
    return float(sum(world.model.body_mass))


def tick_timing(tick_wall_s: np.ndarray) -> dict:
    """Median and 99th percentile of the wall time per control tick (ms), and the wall time of
    all the ticks (s: the run from tick 0 on, start-up excluded); none for no ticks."""
    if tick_wall_s.size == 0:
        return {}
    return {"tick_p50_ms": float(np.percentile(tick_wall_s, 50) * 1e3),
            "tick_p99_ms": float(np.percentile(tick_wall_s, 99) * 1e3),
            "ticking_wall_s": float(tick_wall_s.sum())}
