"""Vehicle parameters of the six cars and their batched parameter TensorDict.

Three cars are the paper's CARLA vehicles (``tesla_model3`` (default), ``toyota_prius``,
``ford_mustang``): mass, drag coefficient, wheelbase, track, wheel radius and bounding box come from
CARLA 0.9.12 ``get_physics_control()`` dumps (see /work/shared/vehicles.md); what CARLA does not give
(CoG height, tire, yaw inertia, steering actuator) is an estimate, flagged ``EST`` below.

Three are CommonRoad's parameter sets (``ford_escort`` = parameters_vehicle1, ``bmw_320i`` =
parameters_vehicle2, ``vw_vanagon`` = parameters_vehicle3), read from the installed
``vehiclemodels`` package at import time, so the numbers are CommonRoad's own.

Tire model convention (used by ``envs.plants.dynamic``): the lateral magic formula is
``F_y = -mu F_z sin(C_y atan(B_y a - E_y (B_y a - atan(B_y a))))`` with ``B_y = K_y / (C_y mu)``.
Storing the load-normalised cornering stiffness ``K_y`` (1/rad) instead of ``B`` is CommonRoad's
own form (``B_y = K_y / (C_y D_y)``) and means halving ``mu`` (the D2 perturbation) halves the peak
force but keeps the linear cornering stiffness, as Pacejka's friction scaling does.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

import torch
from tensordict import TensorDict

__all__ = [
    "VehicleParams",
    "VEHICLES",
    "DEFAULT_VEHICLE",
    "PARAM_KEYS",
    "get_vehicle",
    "make_params",
    "with_overrides",
    "from_commonroad",
    "throttle_map_accel_m_s2",
]

#: Air density (kg/m^3) used by the paper's drag term.
RHO_AIR_KG_M3 = 1.225
G_M_S2 = 9.81


def throttle_map_accel_m_s2(throttle: float) -> float:
    """The paper's CARLA throttle fit a(T) = 6.5 T^2 + 0.6 T + 0.08 (m/s^2), for python floats."""
    return 6.5 * throttle * throttle + 0.6 * throttle + 0.08


@dataclass(frozen=True)
class VehicleParams:
    """One car, SI units. All float fields become ``[B]`` tensors of the parameter TensorDict.

    Geometry: ``lf_m`` / ``lr_m`` are the distances from the centre of gravity (CoG) to the front /
    rear axle; the ego pose is at the centre of the wheelbase (CW), ``(lf_m - lr_m) / 2`` ahead of
    the CoG.
    """

    name: str
    mass_kg: float
    yaw_inertia_kg_m2: float
    wheelbase_m: float
    lf_m: float
    lr_m: float
    h_cg_m: float
    track_front_m: float
    track_rear_m: float
    wheel_radius_m: float
    drag_coef: float
    frontal_area_m2: float
    rolling_resistance: float  # rolling resistance coefficient c_rr (F = c_rr m g)
    steer_max_rad: float  # road-wheel angle limit of the actuator
    steer_rate_max_rad_s: float  # road-wheel angle rate limit of the actuator
    steer_time_constant_s: float  # first-order lag of the actuator (0 = none)
    mu: float  # tire-road friction: the tire peak force is mu * F_z (D2 halves it)
    tire_Ky: float  # lateral: load-normalised cornering stiffness K_y / F_z (1/rad), B_y = K_y / (C_y mu)
    tire_Cy: float  # lateral shape factor C
    tire_Ey: float  # lateral curvature factor E
    tire_Kx: float  # longitudinal: slip stiffness K_x / F_z (per unit slip), B_x = K_x / (C_x mu)
    tire_Cx: float  # longitudinal shape factor C
    tire_Ex: float  # longitudinal curvature factor E
    max_brake_decel_m_s2: float  # deceleration at brake = 1 (before the tire limit)
    max_drive_force_n: float  # cap on the drive force m * a(T)
    drive_split_front: float  # share of the drive force on the front axle (0 = RWD, 1 = FWD)
    brake_split_front: float  # share of the brake force on the front axle
    commonroad_id: int = 2  # the closest CommonRoad parameter set (1, 2, 3): the MB plant's base (a float in the TensorDict)

    def __post_init__(self) -> None:
        if abs(self.lf_m + self.lr_m - self.wheelbase_m) > 1e-6:
            raise ValueError(f"{self.name}: lf_m + lr_m ({self.lf_m + self.lr_m}) != wheelbase_m ({self.wheelbase_m})")


#: Float fields, in order: the keys of the parameter TensorDict.
PARAM_KEYS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(VehicleParams) if f.name != "name")

#: Valid range of each VehicleParams field (interval notation, glc_torchrl.validation.Range): what a
#: ``vehicle.overrides`` value must satisfy. Wide physical bounds: they refuse nonsense (a negative
#: mass, a friction of 50), not unusual cars.
PARAM_RANGES: dict[str, str] = {
    "mass_kg": "[100, 50000]", "yaw_inertia_kg_m2": "(0, 1e6]", "wheelbase_m": "[0.5, 20]",
    "lf_m": "(0, 20)", "lr_m": "(0, 20)", "h_cg_m": "(0, 5]", "track_front_m": "(0, 5]",
    "track_rear_m": "(0, 5]", "wheel_radius_m": "(0, 2]", "drag_coef": "[0, 5]", "frontal_area_m2": "[0, 30]",
    "rolling_resistance": "[0, 0.5]", "steer_max_rad": "(0, 1.5707963267948966)",
    "steer_rate_max_rad_s": "(0, inf)", "steer_time_constant_s": "[0, 10]", "mu": "(0, 3]",
    "tire_Ky": "(0, 200]", "tire_Cy": "(0, 3]", "tire_Ey": "[-10, 1]", "tire_Kx": "(0, 200]",
    "tire_Cx": "(0, 3]", "tire_Ex": "[-10, 1]", "max_brake_decel_m_s2": "(0, 50]",
    "max_drive_force_n": "(0, 1e6]", "drive_split_front": "[0, 1]", "brake_split_front": "[0, 1]",
    "commonroad_id": "[1, 3]",
}


def override_errors(overrides: dict[str, Any], prefix: str = "") -> list[str]:
    """One message per override that is not a VehicleParams field or lies outside PARAM_RANGES."""
    from glc_torchrl.validation import Range

    names = sorted(PARAM_RANGES)
    errors = []
    for key, value in overrides.items():
        if key not in PARAM_RANGES:
            errors.append(f"{prefix}{key}: unknown VehicleParams field; valid fields: {', '.join(names)}")
            continue
        rng = Range(PARAM_RANGES[key])
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            errors.append(f"{prefix}{key} = {value!r} is not a number")
        elif not rng.contains(value):
            errors.append(rng.error(f"{prefix}{key}", value))
    return errors


# --- the CommonRoad tire (identical in parameters_vehicle1/2/3: parameters_tire.yaml) -----------------
# Lateral p_cy1 1.3507, p_dy1 1.0489, p_ey1 -0.0074722, p_ky1 -21.92 (sign: CommonRoad's frame);
# longitudinal p_cx1 1.6411, p_dx1 1.1739, p_ex1 0.46403, p_kx1 22.303. Our model uses one friction
# circle, so mu is the lateral peak p_dy1 (the longitudinal p_dx1 is 12 % higher; not modelled).
# The numbers are re-read from the package below; these literals are only the CARLA cars' tire (EST:
# CARLA's tire_friction 3.5 is a PhysX scale, not a physical mu, so we give them the CommonRoad tire).
_CR_TIRE = dict(mu=1.0489, tire_Ky=21.92, tire_Cy=1.3507, tire_Ey=-0.0074722,
                tire_Kx=22.303, tire_Cx=1.6411, tire_Ex=0.46403)

# Steering actuator of the CARLA cars (EST). CARLA applies the steer command almost at once (no rate
# limit in its vehicle physics); the paper's MPC assumes |d delta/dt| <= 0.5 rad/s. 1.5 rad/s keeps
# every paper controller feasible on F1 hairpins at 10 m/s (they need ~0.2-0.5 rad/s) while still
# being an actuator; the 0.05 s lag is a fast electric power steering. CommonRoad's own 0.4 rad/s is
# kept for the CommonRoad cars.
_CARLA_STEER_RATE_RAD_S = 1.5
_STEER_TAU_S = 0.05
# CARLA max_steer_angle 70 deg at the front wheels (the env clips commands to 1 rad anyway).
_CARLA_STEER_MAX_RAD = math.radians(70.0)
# CARLA brake: 1500 Nm per wheel (WheelPhysicsControl.max_brake_torque), 4 wheels.
_CARLA_BRAKE_TORQUE_NM = 1500.0
# Rolling resistance (EST, passenger car on asphalt; neither CARLA nor CommonRoad gives one).
_C_RR = 0.015


def _carla_car(name: str, mass: float, drag: float, r_wheel: float, wheelbase: float, track_f: float,
               track_r: float, half_w: float, half_h: float, drive_split_front: float) -> VehicleParams:
    lf = lr = wheelbase / 2.0  # the paper assumes CoG = CW (50/50 split)
    return VehicleParams(
        name=name,
        mass_kg=mass,
        yaw_inertia_kg_m2=mass * lf * lr,  # EST: I_z ~ m lf lr (matches CommonRoad's BMW 320i within 0.4 %)
        wheelbase_m=wheelbase,
        lf_m=lf,
        lr_m=lr,
        h_cg_m=0.5748689544,  # EST: bmw_320i (CommonRoad parameters_vehicle2) h_cg, closest sedan
        track_front_m=track_f,
        track_rear_m=track_r,
        wheel_radius_m=r_wheel,
        drag_coef=drag,
        # EST: the paper approximates A_f from CARLA's bounding box: width * height of the box.
        frontal_area_m2=(2 * half_w) * (2 * half_h),
        rolling_resistance=_C_RR,
        steer_max_rad=_CARLA_STEER_MAX_RAD,
        steer_rate_max_rad_s=_CARLA_STEER_RATE_RAD_S,
        steer_time_constant_s=_STEER_TAU_S,
        **_CR_TIRE,
        # EST: 4 wheels * 1500 Nm / r / m, capped at the tire limit mu g (so the kinematic plant,
        # which has no tire, cannot out-brake the dynamic one).
        max_brake_decel_m_s2=min(4 * _CARLA_BRAKE_TORQUE_NM / r_wheel / mass, _CR_TIRE["mu"] * G_M_S2),
        # The paper's throttle map m * a(T) governs (never capped below T = 1).
        max_drive_force_n=mass * throttle_map_accel_m_s2(1.0),
        drive_split_front=drive_split_front,
        brake_split_front=0.66,  # EST: bmw_320i T_sb
        commonroad_id=2,
    )


# CARLA 0.9.12 dumps (hae-sung-oh/MVAdapt physics_config.py / vehicle_config.py via vehicles.md):
# mass, drag_coefficient, wheel radius, wheelbase and track from the wheel positions, bbox extents.
# Drive layout (EST): the base Model 3 and the Mustang are RWD, the Prius FWD.
_TESLA = _carla_car("tesla_model3", 1845.0, 0.15, 0.37, 3.005, 1.420, 1.420, 1.082, 0.744, 0.0)
_PRIUS = _carla_car("toyota_prius", 1775.0, 0.30, 0.37, 2.819, 1.568, 1.568, 1.003, 0.762, 1.0)
_MUSTANG = _carla_car("ford_mustang", 1395.0, 0.30, 0.32, 2.886, 1.565, 1.568, 0.947, 0.650, 0.0)


def _commonroad_parameters(vehicle_id: int):
    """CommonRoad's ``parameters_vehicle{id}()`` object (omegaconf-backed, read-only)."""
    from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

    return setup_vehicle_parameters(vehicle_id=vehicle_id)


def from_commonroad(vehicle_id: int, name: str | None = None, **overrides: float) -> VehicleParams:
    """A ``VehicleParams`` with CommonRoad's ``parameters_vehicle{vehicle_id}`` values.

    Taken from the package: m, I_z, a (= lf), b (= lr), h_cg, T_f, T_r, R_w, steering max and
    v_max, T_se (drive split), T_sb (brake split), the tire's p_dy1 (mu), -p_ky1, p_cy1, p_ey1,
    p_kx1, p_cx1, p_ex1, and longitudinal a_max as the brake deceleration. CommonRoad has no drag,
    frontal area or rolling resistance; the values below are EST (rough period figures).
    ``overrides`` replace fields (see ``with_overrides``).
    """
    p = _commonroad_parameters(vehicle_id)
    t = p.tire
    default_names = {1: "ford_escort", 2: "bmw_320i", 3: "vw_vanagon"}
    # EST (not in CommonRoad): drag coefficient and frontal area (m^2).
    aero = {1: (0.38, 1.90), 2: (0.38, 1.86), 3: (0.44, 2.90)}.get(vehicle_id, (0.35, 2.0))
    v = VehicleParams(
        name=name or default_names.get(vehicle_id, f"commonroad_{vehicle_id}"),
        mass_kg=float(p.m),
        yaw_inertia_kg_m2=float(p.I_z),
        wheelbase_m=float(p.a + p.b),
        lf_m=float(p.a),
        lr_m=float(p.b),
        h_cg_m=float(p.h_cg),
        track_front_m=float(p.T_f),
        track_rear_m=float(p.T_r),
        wheel_radius_m=float(p.R_w),
        drag_coef=aero[0],
        frontal_area_m2=aero[1],
        rolling_resistance=_C_RR,
        steer_max_rad=float(p.steering.max),
        steer_rate_max_rad_s=float(p.steering.v_max),
        steer_time_constant_s=_STEER_TAU_S,  # EST: CommonRoad has none (pure rate integrator)
        mu=float(t.p_dy1),
        tire_Ky=float(-t.p_ky1),  # CommonRoad's lateral frame has the opposite sign
        tire_Cy=float(t.p_cy1),
        tire_Ey=float(t.p_ey1),
        tire_Kx=float(t.p_kx1),
        tire_Cx=float(t.p_cx1),
        tire_Ex=float(t.p_ex1),
        max_brake_decel_m_s2=float(p.longitudinal.a_max),
        max_drive_force_n=float(p.m) * throttle_map_accel_m_s2(1.0),
        drive_split_front=float(p.T_se),
        brake_split_front=float(p.T_sb),
        commonroad_id=vehicle_id,
    )
    return with_overrides(v, **overrides) if overrides else v


#: The six cars by name.
VEHICLES: dict[str, VehicleParams] = {
    "tesla_model3": _TESLA,
    "toyota_prius": _PRIUS,
    "ford_mustang": _MUSTANG,
    "ford_escort": from_commonroad(1),
    "bmw_320i": from_commonroad(2),
    "vw_vanagon": from_commonroad(3),
}
DEFAULT_VEHICLE = "tesla_model3"


def get_vehicle(name: str) -> VehicleParams:
    """The ``VehicleParams`` called ``name``; ValueError naming the valid ones otherwise."""
    try:
        return VEHICLES[name]
    except KeyError:
        raise ValueError(f"unknown vehicle {name!r}; valid vehicles: {', '.join(sorted(VEHICLES))}") from None


def with_overrides(vehicle: VehicleParams | str, **overrides: float) -> VehicleParams:
    """A copy of ``vehicle`` with fields replaced (config overrides); ValueError on unknown names.

    ``lf_m`` / ``lr_m`` / ``wheelbase_m`` must stay consistent: overriding only ``wheelbase_m`` keeps
    the lf/lr ratio (scales both).
    """
    if isinstance(vehicle, str):
        vehicle = get_vehicle(vehicle)
    errors = override_errors(overrides)
    if errors:
        raise ValueError(f"vehicle {vehicle.name!r}: " + "; ".join(errors))
    kw = {k: (int(v) if k == "commonroad_id" else float(v)) for k, v in overrides.items()}
    if "wheelbase_m" in kw and "lf_m" not in kw and "lr_m" not in kw:
        s = kw["wheelbase_m"] / vehicle.wheelbase_m
        kw["lf_m"], kw["lr_m"] = vehicle.lf_m * s, kw["wheelbase_m"] - vehicle.lf_m * s
    elif ("lf_m" in kw) != ("lr_m" in kw) and "wheelbase_m" not in kw:
        # one axle distance given: keep the wheelbase if it was not given
        wb = vehicle.wheelbase_m
        if "lf_m" in kw:
            kw["lr_m"] = wb - kw["lf_m"]
        else:
            kw["lf_m"] = wb - kw["lr_m"]
    elif ("lf_m" in kw or "lr_m" in kw) and "wheelbase_m" not in kw:
        kw["wheelbase_m"] = kw["lf_m"] + kw["lr_m"]
    return dataclasses.replace(vehicle, **kw)


def make_params(vehicle: VehicleParams | str | Sequence[VehicleParams | str], batch_size: int,
                dtype: torch.dtype = torch.float64, device: torch.device | str | None = None) -> TensorDict:
    """The parameter TensorDict, batch ``[batch_size]``, one ``[B]`` tensor per float field.

    ``vehicle``: one car for every row, or a sequence of cars assigned to rows cyclically (so a
    batch can hold several cars side by side; ``len(vehicle)`` need not divide ``batch_size``).
    Keys: ``PARAM_KEYS`` (perturbations add their own sub-TensorDict, ``envs/perturbations``).
    """
    if isinstance(vehicle, (VehicleParams, str)):
        vehicles = [vehicle]
    else:
        vehicles = list(vehicle)
    if not vehicles:
        raise ValueError("make_params needs at least one vehicle")
    vehicles = [get_vehicle(v) if isinstance(v, str) else v for v in vehicles]
    rows = [vehicles[i % len(vehicles)] for i in range(batch_size)]
    table = torch.tensor([[getattr(v, k) for k in PARAM_KEYS] for v in rows], dtype=dtype,
                         device=device).reshape(batch_size, len(PARAM_KEYS))
    data = {k: table[:, i].contiguous() for i, k in enumerate(PARAM_KEYS)}
    return TensorDict(data, batch_size=[batch_size], device=device)
