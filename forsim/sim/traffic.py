"""highway-env's IDM + MOBIL traffic (``IDMVehicle``), batched in torch over ``[E, N]`` vehicles.

One frame of highway-env's ``AbstractEnv._simulate`` is ``road.act()`` then ``road.step(dt)``; here the
same two steps are pure functions over a :class:`Traffic` state on a :class:`forsim.sim.road.Road`:

1. :func:`decide` (``IDMVehicle.act`` for every vehicle not crashed and not overridden):
   a. ``follow_road``: past a target lane's end (``after_end``), target its successor;
   b. ``change_lane_policy``: during a lane change, abort it when another vehicle changes into the same
      lane close ahead (``0 < d < desired_gap``); otherwise, once ``LANE_CHANGE_DELAY`` has passed on the
      vehicle's timer (then reset to 0), for each side lane (left, then right: a right lane that also
      passes wins, as in highway-env's loop) that is reachable, at a speed of at least 1 m/s, if MOBIL
      (:func:`mobil`) accepts it, target it;
   c. steering: ``ControlledVehicle.steering_control`` towards the target lane (:func:`steering_control`);
   d. acceleration: IDM (:func:`idm_acceleration`) behind the front vehicle on the current lane, and during a
      lane change the smaller of that and the IDM behind the front vehicle on the target lane, clipped to
      ``[-ACC_MAX, ACC_MAX]``.
2. :func:`advance` (``Vehicle.step`` for every vehicle, then ``Road.step``'s collision checks):
   the kinematic bicycle of :mod:`forsim.sim.bicycle` (the one shared with the virtual world), a pending
   collision impact, the lane-change timer, the current lane (``get_closest_lane_index``), then
   :func:`forsim.sim.collision.sat_collisions` for every pair ``i < j`` in highway-env's order.

Where this departs from highway-env, and why:

- highway-env decides vehicle by vehicle, so the abort test of 1b sees the target lanes that vehicles
  earlier in ``road.vehicles`` chose in the same frame; here every vehicle decides on the targets of the
  frame's start (one batched pass). The two differ only when a vehicle aborts or starts a lane change in
  the same frame as another one further down the list changes into that lane close behind it.
- Neighbours (``Road.neighbour_vehicles``) with equal longitudinal coordinates: highway-env keeps the last
  of equals as the front vehicle, here the first.
- Routes (``vehicle.route``) are not modelled: on the straight roads covered no vehicle has one.
- highway-env's IDM reads the deciding vehicle's constants for every vehicle it reasons about (MOBIL's
  accelerations of the followers use the *decider's* exponent and gains with the follower's speed and
  target); :func:`idm_acceleration` takes them the same way.

Constants are highway-env 1.12's (``highway_env/vehicle/behavior.py``, ``controller.py``), under its names.
"""

from __future__ import annotations

import math

import torch
from tensordict import tensorclass

from forsim.scene import wrap_to_pi
from forsim.sim.bicycle import HALF_LENGTH, MAX_STEERING_ANGLE, VEHICLE_LENGTH, VEHICLE_WIDTH, bicycle_step
from forsim.sim.collision import sat_collisions
from forsim.sim.road import NO_LANE, Road, after_end, closest_lane, lane_frame, on_lane, reachable, take_lanes

# IDMVehicle: longitudinal (IDM)
ACC_MAX = 6.0  # [m/s^2] IDMVehicle.ACC_MAX, the command's hard limit
COMFORT_ACC_MAX = 3.0  # [m/s^2] IDMVehicle.COMFORT_ACC_MAX, IDM's maximum acceleration a
COMFORT_ACC_MIN = -5.0  # [m/s^2] IDMVehicle.COMFORT_ACC_MIN, minus IDM's comfortable deceleration b
DISTANCE_WANTED = 5.0 + VEHICLE_LENGTH  # [m] IDMVehicle.DISTANCE_WANTED, jam distance centre to centre
TIME_WANTED = 1.5  # [s] IDMVehicle.TIME_WANTED, time headway T
DELTA = 4.0  # [] IDMVehicle.DELTA, the free-road exponent
DELTA_RANGE = (3.5, 4.5)  # [] IDMVehicle.DELTA_RANGE, randomize_behavior's uniform draw
# IDMVehicle: lateral (MOBIL)
POLITENESS = 0.0  # [] IDMVehicle.POLITENESS
LANE_CHANGE_MIN_ACC_GAIN = 0.2  # [m/s^2] IDMVehicle.LANE_CHANGE_MIN_ACC_GAIN, MOBIL's threshold
LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0  # [m/s^2] IDMVehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED, MOBIL's safety
LANE_CHANGE_DELAY = 1.0  # [s] IDMVehicle.LANE_CHANGE_DELAY, between two lane-change decisions
MIN_LANE_CHANGE_SPEED = 1.0  # [m/s] change_lane_policy: "only change lane when the vehicle is moving"
# ControlledVehicle: lateral controller
TAU_HEADING = 0.2  # [s] ControlledVehicle.TAU_HEADING
TAU_LATERAL = 0.6  # [s] ControlledVehicle.TAU_LATERAL
TAU_PURSUIT = 0.5 * TAU_HEADING  # [s] ControlledVehicle.TAU_PURSUIT
KP_HEADING = 1 / TAU_HEADING  # [1/s]
KP_LATERAL = 1 / TAU_LATERAL  # [1/s]
NEIGHBOUR_MARGIN = 1.0  # [m] Road.neighbour_vehicles counts a vehicle on a lane within width / 2 + 1 m
NOT_ZERO = 1e-2  # highway_env.utils.not_zero's eps

# The per-vehicle driver parameters (highway-env's class constants, made per vehicle so that drawn drivers
# (the driving logs' HumanDriver) and randomize_behavior's DELTA fit one tensor each).
DRIVER_FIELDS = ("delta", "comfort_acc_max", "comfort_acc_min", "distance_wanted", "time_wanted", "politeness",
                 "min_acc_gain")
DEFAULT_DRIVER = {"delta": DELTA, "comfort_acc_max": COMFORT_ACC_MAX, "comfort_acc_min": COMFORT_ACC_MIN,
                  "distance_wanted": DISTANCE_WANTED, "time_wanted": TIME_WANTED, "politeness": POLITENESS,
                  "min_acc_gain": LANE_CHANGE_MIN_ACC_GAIN}


@tensorclass
class Traffic:
    """Every vehicle of ``E`` worlds, batch ``[E, N]`` (vehicle slot ``n`` of world ``e``; ``alive`` False pads).

    Kinematics ``x, y`` [m], ``yaw`` [rad], ``speed`` [m/s]; ``acc`` [m/s^2], ``steer`` [rad]: the controls
    applied in the last frame (highway-env's ``vehicle.action`` after ``step``). ``lane``, ``target_lane``:
    lane slots of the ``Road`` (``lane_index``, ``target_lane_index``); ``target_speed`` [m/s]; ``timer`` [s]
    (MOBIL's); ``crashed``; ``impact`` ``[E, N, 2]`` [m] a collision's displacement still to apply
    (``has_impact``). Driver parameters: :data:`DRIVER_FIELDS`, highway-env's constants of the same
    upper-case names.
    """

    x: torch.Tensor
    y: torch.Tensor
    yaw: torch.Tensor
    speed: torch.Tensor
    acc: torch.Tensor
    steer: torch.Tensor
    lane: torch.Tensor
    target_lane: torch.Tensor
    target_speed: torch.Tensor
    timer: torch.Tensor
    crashed: torch.Tensor
    alive: torch.Tensor
    impact: torch.Tensor
    has_impact: torch.Tensor
    delta: torch.Tensor
    comfort_acc_max: torch.Tensor
    comfort_acc_min: torch.Tensor
    distance_wanted: torch.Tensor
    time_wanted: torch.Tensor
    politeness: torch.Tensor
    min_acc_gain: torch.Tensor

    @property
    def xy(self) -> torch.Tensor:
        return torch.stack((self.x, self.y), -1)


def not_zero(x: torch.Tensor, eps: float = NOT_ZERO) -> torch.Tensor:
    """highway-env's ``utils.not_zero``: ``x`` if ``|x| > eps``, else ``eps`` with ``x``'s sign (+ at 0)."""
    return torch.where(x.abs() > eps, x, torch.where(x >= 0, torch.full_like(x, eps), torch.full_like(x, -eps)))


def gather_vehicles(field: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``field [E, N]`` at vehicle slots ``index [E, ...]`` (-1 reads slot 0: mask the result)."""
    flat = index.reshape(index.shape[0], -1).clamp(min=0)
    return torch.gather(field, 1, flat).reshape(index.shape)


# --- 1. IDM ---------------------------------------------------------------------------------------------


def lon_at(lon: torch.Tensor, vehicle: torch.Tensor, lane: torch.Tensor) -> torch.Tensor:
    """``lon [E, N, La]`` of vehicles ``vehicle [E, Q]`` on lanes ``lane [E, Q]`` (-1 reads 0: mask it) -> ``[E, Q]``."""
    n_lanes = lon.shape[2]
    flat = vehicle.clamp(min=0) * n_lanes + lane.clamp(min=0)
    return torch.gather(lon.reshape(lon.shape[0], -1), 1, flat)


def idm_acceleration(traffic: Traffic, road: Road, lon: torch.Tensor, decider: torch.Tensor, ego: torch.Tensor,
                     front: torch.Tensor) -> torch.Tensor:
    """highway-env's ``IDMVehicle.acceleration(ego_vehicle, front_vehicle)`` as the vehicle ``decider`` computes
    it (with its IDM constants), for any number of (ego, front) pairs:

        v0  = clip(target_speed of the ego, 0, speed limit of the ego's lane)
        a   = a_max (1 - (max(v, 0) / |not_zero(v0)|)^delta)
        with a front vehicle:  d  = its lon - the ego's lon, both on the ego's lane        [m]
                               a -= a_max (s*(ego, front) / not_zero(d))^2   (:func:`desired_gap`)
        0 where there is no ego vehicle (highway-env's ``if not ego_vehicle: return 0``).

    Args:
        lon: ``[E, N, La]`` every vehicle's longitudinal coordinate on every lane [m] (:func:`lane_frame`).
        decider, ego, front: ``[E, Q]`` vehicle slots (``ego`` / ``front`` -1: none).
    Returns:
        ``[E, Q]`` [m/s^2].
    """
    a_max = gather_vehicles(traffic.comfort_acc_max, decider)
    delta = gather_vehicles(traffic.delta, decider)
    v = gather_vehicles(traffic.speed, ego)
    ego_lane = gather_vehicles(traffic.lane, ego)
    limit = take_lanes(road.speed_limit, ego_lane)
    v0 = torch.minimum(gather_vehicles(traffic.target_speed, ego).clamp(min=0.0), limit)
    acc = a_max * (1 - torch.pow(v.clamp(min=0.0) / not_zero(v0).abs(), delta))
    d = lon_at(lon, front, ego_lane) - lon_at(lon, ego, ego_lane)
    gap = desired_gap(traffic, decider, ego, front)
    acc = torch.where(front >= 0, acc - a_max * torch.pow(gap / not_zero(d), 2), acc)
    return torch.where(ego >= 0, acc, torch.zeros_like(acc))


def desired_gap(traffic: Traffic, decider: torch.Tensor, ego: torch.Tensor, front: torch.Tensor) -> torch.Tensor:
    """highway-env's ``IDMVehicle.desired_gap`` (projected), with the ``decider``'s constants:
    ``s* = s0 + v T + v dv / (2 sqrt(-a_max a_min))``, ``dv = v - v_front cos(yaw_front - yaw)`` [m];
    all arguments ``[E, Q]`` vehicle slots, result ``[E, Q]``."""
    v, yaw = gather_vehicles(traffic.speed, ego), gather_vehicles(traffic.yaw, ego)
    dv = v - gather_vehicles(traffic.speed, front) * torch.cos(gather_vehicles(traffic.yaw, front) - yaw)
    ab = -gather_vehicles(traffic.comfort_acc_max, decider) * gather_vehicles(traffic.comfort_acc_min, decider)
    s0, tau = gather_vehicles(traffic.distance_wanted, decider), gather_vehicles(traffic.time_wanted, decider)
    return s0 + v * tau + v * dv / (2 * torch.sqrt(ab))


# --- 2. neighbours ----------------------------------------------------------------------------------------


def neighbours(traffic: Traffic, lon: torch.Tensor, on: torch.Tensor, vehicle: torch.Tensor,
               lane: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """highway-env's ``Road.neighbour_vehicles(vehicle, lane_index)``: the front vehicle (least lon at or
    ahead of the vehicle's own, ``s <= s_v``) and the rear one (greatest lon behind) among the other vehicles
    on that lane (``on_lane`` with a 1 m margin), crashed ones included.

    Args:
        lon: ``[E, N, La]``; on: ``[E, N, La]`` bool (:func:`on_lane` with ``NEIGHBOUR_MARGIN``).
        vehicle, lane: ``[E, Q]`` the vehicles and the lanes to look on.
    Returns:
        ``(front, rear)``, each ``[E, Q]`` vehicle slots, -1 for none.
    """
    s = lon_at(lon, vehicle, lane)  # [E, Q]
    index = lane.clamp(min=0)[..., None].expand(-1, -1, lon.shape[1])  # [E, Q, N]
    s_all = torch.gather(lon.transpose(1, 2), 1, index)  # [E, Q, N]
    on_all = torch.gather(on.transpose(1, 2), 1, index)
    slots = torch.arange(lon.shape[1], device=lon.device)
    mask = on_all & traffic.alive[:, None, :] & (slots != vehicle[..., None]) & (lane >= 0)[..., None]
    ahead = mask & (s_all >= s[..., None])
    behind = mask & (s_all < s[..., None])
    inf = torch.full_like(s_all, math.inf)
    s_front, front = torch.where(ahead, s_all, inf).min(-1)
    s_rear, rear = torch.where(behind, s_all, -inf).max(-1)
    return torch.where(ahead.any(-1), front, -1), torch.where(behind.any(-1), rear, -1)


# --- 3. MOBIL ---------------------------------------------------------------------------------------------


def mobil(traffic: Traffic, road: Road, lon: torch.Tensor, on: torch.Tensor, vehicle: torch.Tensor,
          candidate: torch.Tensor) -> torch.Tensor:
    """highway-env's ``IDMVehicle.mobil(lane_index)`` (no route): would the vehicle change to the candidate lane?

    Safety: the new follower's acceleration behind the vehicle must be at least ``-LANE_CHANGE_MAX_BRAKING_IMPOSED``.
    Incentive: ``a~_self - a_self + p (a~_new_follower - a_new_follower + a~_old_follower - a_old_follower)
    >= LANE_CHANGE_MIN_ACC_GAIN`` (``~``: after the change), all IDM accelerations with the vehicle's constants.

    Args:
        vehicle, candidate: ``[E, Q]`` vehicle slots and candidate lanes.
    Returns:
        ``[E, Q]`` bool.
    """
    own_lane = gather_vehicles(traffic.lane, vehicle)
    new_front, new_rear = neighbours(traffic, lon, on, vehicle, candidate)
    old_front, old_rear = neighbours(traffic, lon, on, vehicle, own_lane)

    def acc(ego, front):
        return idm_acceleration(traffic, road, lon, vehicle, ego, front)

    new_rear_acc, new_rear_pred = acc(new_rear, new_front), acc(new_rear, vehicle)
    safe = new_rear_pred >= -LANE_CHANGE_MAX_BRAKING_IMPOSED
    gain = acc(vehicle, new_front) - acc(vehicle, old_front)
    politeness = gather_vehicles(traffic.politeness, vehicle)
    gain = gain + politeness * (new_rear_pred - new_rear_acc + acc(old_rear, old_front) - acc(old_rear, vehicle))
    return safe & (gain >= gather_vehicles(traffic.min_acc_gain, vehicle))


# --- 4. lateral controller ----------------------------------------------------------------------------------


def steering_control(traffic: Traffic, road: Road, lon: torch.Tensor, lat: torch.Tensor,
                     lateral_offset: torch.Tensor | None = None) -> torch.Tensor:
    """highway-env's ``ControlledVehicle.steering_control(target_lane_index)`` for every vehicle, ``[E, N]`` [rad]:

        lateral speed command  = -KP_LATERAL lat                         (lat on the target lane [m])
        heading reference      = lane heading + clip(asin(clip(command / not_zero(v), -1, 1)), -pi/4, pi/4)
        heading rate command   = KP_HEADING wrap(heading reference - yaw)
        steering               = atan(2 tan(asin(clip(LENGTH / 2 / not_zero(v) rate, -1, 1)))), clipped to
                                 +-MAX_STEERING_ANGLE

    (a straight lane's heading is the same at the pursuit point ``lon + v TAU_PURSUIT``). ``lateral_offset``
    ``[E, N]`` [m] aims that far to the lane's ``lat > 0`` side (the driving logs' lane wander).
    """
    vehicles = torch.arange(lon.shape[1], device=lon.device).expand(lon.shape[0], -1)
    target_lat = lon_at(lat, vehicles, traffic.target_lane)
    if lateral_offset is not None:
        target_lat = target_lat - lateral_offset
    heading = take_lanes(road.heading, traffic.target_lane)
    speed = not_zero(traffic.speed)
    command = -KP_LATERAL * target_lat
    heading_ref = heading + torch.asin((command / speed).clamp(-1, 1)).clamp(-math.pi / 4, math.pi / 4)
    rate = KP_HEADING * wrap_to_pi(heading_ref - traffic.yaw)
    slip = torch.asin((HALF_LENGTH / speed * rate).clamp(-1, 1))
    return torch.atan(2 * torch.tan(slip)).clamp(-MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)


# --- 5. one frame: decide, then advance ---------------------------------------------------------------------


def decide(traffic: Traffic, road: Road, acting: torch.Tensor,
           lateral_offset: torch.Tensor | None = None) -> tuple[Traffic, torch.Tensor, torch.Tensor]:
    """``IDMVehicle.act`` for the vehicles ``acting [E, N]`` (alive, not crashed, not overridden): steps a-d of
    the module docstring.

    Returns:
        ``(traffic, acc, steer)``: the state with the new ``target_lane`` and ``timer``, and the commands
        ``[E, N]`` (meaningful where ``acting``).
    """
    E, N = traffic.batch_size
    slots = torch.arange(N, device=traffic.device).expand(E, -1)
    lon, lat = lane_frame(road, traffic.xy)
    on = on_lane(road, lon, lat, NEIGHBOUR_MARGIN)
    lane, target = traffic.lane, traffic.target_lane.clone()
    # a. follow_road
    successor = take_lanes(road.successor, target)
    target = torch.where(acting & after_end(road, lon).gather(2, target[..., None])[..., 0] & (successor >= 0),
                         successor, target)
    # b. change_lane_policy
    changing = lane != target
    same_road = take_lanes(road.edge, lane) == take_lanes(road.edge, target)
    abort = acting & changing & same_road & _lane_change_blocked(traffic, lon, target)
    target = torch.where(abort, lane, target)
    due = acting & ~changing & (traffic.timer > LANE_CHANGE_DELAY)
    timer = torch.where(due, torch.zeros_like(traffic.timer), traffic.timer)
    moving = traffic.speed.abs() >= MIN_LANE_CHANGE_SPEED
    for side in (road.left, road.right):  # left first: a right lane that also passes wins, as in highway-env
        candidate = take_lanes(side, lane)
        exists = (candidate >= 0) & due & moving
        candidate = torch.where(exists, candidate, lane)
        close = reachable(road, lon, lat).gather(2, candidate[..., None])[..., 0]
        change = exists & close & mobil(traffic, road, lon, on, slots, candidate)
        target = torch.where(change, candidate, target)
    traffic = traffic.clone(recurse=False)
    traffic.target_lane, traffic.timer = target, timer
    # c. steering, d. acceleration
    steer = steering_control(traffic, road, lon, lat, lateral_offset)
    front, _ = neighbours(traffic, lon, on, slots, lane)
    acc = idm_acceleration(traffic, road, lon, slots, slots, front)
    target_front, _ = neighbours(traffic, lon, on, slots, target)
    acc = torch.where(lane != target,
                      torch.minimum(acc, idm_acceleration(traffic, road, lon, slots, slots, target_front)), acc)
    return traffic, acc.clamp(-ACC_MAX, ACC_MAX), steer


def _lane_change_blocked(traffic: Traffic, lon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``[E, N]`` change_lane_policy's abort test: another vehicle, not yet in this vehicle's target lane but
    changing into it, is ahead within the desired gap: ``0 < d < desired_gap(self, other)``, ``d`` on this
    vehicle's lane."""
    E, N = traffic.batch_size
    lane = traffic.lane
    own = lon_at(lon, torch.arange(N, device=lon.device).expand(E, -1), lane)  # [E, N]
    other = torch.gather(lon.transpose(1, 2), 1, lane[..., None].expand(-1, -1, N))  # [E, i, k] k on i's lane
    d = other - own[..., None]
    i = torch.arange(N, device=lon.device).expand(E, N, N)
    decider = i.transpose(1, 2).reshape(E, -1)
    gap = desired_gap(traffic, decider, decider, i.reshape(E, -1)).reshape(E, N, N)
    into = (traffic.target_lane[:, None, :] == target[..., None]) & (lane[:, None, :] != target[..., None])
    others = traffic.alive[:, None, :] & ~torch.eye(N, dtype=torch.bool, device=lon.device)
    return (into & others & (d > 0) & (d < gap)).any(-1)


def advance(traffic: Traffic, road: Road, acc: torch.Tensor, steer: torch.Tensor, dt: float) -> Traffic:
    """``Vehicle.step`` for every alive vehicle, then ``Road.step``'s collision checks; returns the next state.

    The bicycle (:func:`forsim.sim.bicycle.bicycle_step`, with highway-env's crashed override and speed caps),
    a pending impact displacement (the vehicle is then crashed), the lane-change timer (``+dt``), the current
    lane (closest with heading), then :func:`forsim.sim.collision.sat_collisions` on the new boxes.
    """
    alive = traffic.alive
    x, y, yaw, speed, acc, steer = bicycle_step(traffic.x, traffic.y, traffic.yaw, traffic.speed, acc, steer, dt,
                                                crashed=traffic.crashed)
    x = x + torch.where(traffic.has_impact, traffic.impact[..., 0], 0.0)
    y = y + torch.where(traffic.has_impact, traffic.impact[..., 1], 0.0)
    out = traffic.clone(recurse=False)
    keep = ~alive
    for name, new in (("x", x), ("y", y), ("yaw", yaw), ("speed", speed), ("acc", acc), ("steer", steer)):
        setattr(out, name, torch.where(keep, getattr(traffic, name), new))
    out.crashed = traffic.crashed | (traffic.has_impact & alive)
    out.timer = traffic.timer + alive.to(traffic.timer.dtype) * dt
    lon, lat = lane_frame(road, out.xy)
    out.lane = torch.where(alive, closest_lane(road, lon, lat, out.yaw), traffic.lane)
    boxes = torch.stack((out.x, out.y, out.yaw, torch.full_like(out.x, VEHICLE_LENGTH),
                         torch.full_like(out.x, VEHICLE_WIDTH)), -1)
    velocity = out.speed[..., None] * torch.stack((torch.cos(out.yaw), torch.sin(out.yaw)), -1)
    hit, impact, has_impact = sat_collisions(boxes, velocity * dt, out.speed * dt, alive)
    out.crashed = out.crashed | hit
    out.impact, out.has_impact = impact, has_impact
    return out
