"""highway-env's IDM + MOBIL traffic (``IDMVehicle``), batched in torch over ``[E, N]`` vehicles.

One frame of highway-env's ``AbstractEnv._simulate`` is ``road.act()`` then ``road.step(dt)``; here the
same two steps are pure functions over a :class:`Traffic` state on a :class:`forsim.sim.road.Road`:

1. :func:`decide` (``IDMVehicle.act`` for every vehicle not crashed and not overridden):
   a. ``follow_road``: past a target lane's end (``after_end``), target the next lane: on the next road of
      the vehicle's route (``next_lane`` with a route: the head is dropped when it is the lane's road), else
      (no route, or one that does not go on from there) the lane's successor;
   b. ``change_lane_policy``: during a lane change, abort it when another vehicle changes into the same
      lane close ahead (``0 < d < desired_gap``); otherwise, once ``LANE_CHANGE_DELAY`` has passed on the
      vehicle's timer (then reset to 0), for each side lane (left, then right: a right lane that also
      passes wins, as in highway-env's loop) that is reachable, at a speed of at least 1 m/s, if MOBIL
      (:func:`mobil`) accepts it, target it (on the first road of a route, whose lane was planned, MOBIL
      only moves towards that lane, without its incentive test);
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
  earlier in ``road.vehicles`` chose in the same frame (their ``follow_road``, MOBIL and abort). The batched
  pass reproduces that order (:func:`_aborted`: MOBIL's verdicts read no one's target, the aborts are repeated
  until none changes). What remains: a CBV handed back to IDM re-targets its lane before the batched pass,
  where highway-env does it in its own turn of the loop, so in that one frame a vehicle before it could see
  its stale target.
- Neighbours (``Road.neighbour_vehicles``) with equal longitudinal coordinates: highway-env keeps the last
  of equals as the front vehicle, here the first.
- Routes (``vehicle.route``, the junctions') are a list of roads with a head (:class:`Traffic`'s ``route``,
  ``route_head``): ``next_lane``'s ``route.pop(0)`` moves the head on, and a road's lane is the one
  ``next_lane_given_next_road`` picks from the lane's end (``Road.next_on_edge``), not from the vehicle's own
  projected position; the two differ only where a road of another lane count begins and the vehicle is far
  off its lane's centre.
- The road's static obstacles (``road.objects``, :func:`with_obstacles`) take part as highway-env's: front
  vehicles in ``neighbour_vehicles`` (speed 0), whose own IDM acceleration is 0 (``acceleration`` returns 0 for an
  ego that is not a ``Vehicle``), and collision partners checked after every vehicle pair (the vehicle takes the
  whole impact, ``handle_collisions``' ``isinstance(other, Obstacle)``).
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
from forsim.sim.road import OBSTACLE_SIZE, Road, after_end, closest_lane, lane_frame, on_lane, reachable, take_lanes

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

    The planned route (``ControlledVehicle.route``): ``route [E, N, R]`` road (edge) ids of the Road, -1 past
    its end (all -1: no route); ``route_head [E, N]`` the entry that is highway-env's ``route[0]`` (the ones
    before it were popped by ``next_lane``); ``route_lane [E, N]`` the lane slot the route was planned from
    (``plan_route_to``'s ``route[0] = lane_index``, the one entry with a lane id; meaningful while
    ``route_head`` is 0).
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
    route: torch.Tensor
    route_head: torch.Tensor
    route_lane: torch.Tensor

    @property
    def xy(self) -> torch.Tensor:
        return torch.stack((self.x, self.y), -1)


def not_zero(x: torch.Tensor, eps: float = NOT_ZERO) -> torch.Tensor:
    """highway-env's ``utils.not_zero``: ``x`` if ``|x| > eps``, else ``eps`` with ``x``'s sign (+ at 0)."""
    return torch.where(x.abs() > eps, x, torch.where(x >= 0, torch.full_like(x, eps), torch.full_like(x, -eps)))


# --- 1. IDM ---------------------------------------------------------------------------------------------

# The packed columns of View.rows: what IDM and MOBIL read of a vehicle.
_SPEED, _YAW, _V0, _LANE = 0, 1, 2, 3
_PARAMS = {name: 4 + k for k, name in enumerate(DRIVER_FIELDS)}


class View:
    """Every vehicle of every world as one row, so that one gather reads a vehicle: ``rows [E (N + 1), K]``
    (speed [m/s], yaw [rad], v0 = the target speed clipped to ``[0, speed limit of its lane]`` [m/s], lane, then
    the :data:`DRIVER_FIELDS`) and ``lon [E (N + 1), La]``. Vehicle ``n`` of world ``e`` is row
    ``e (N + 1) + n``; row ``e (N + 1) + N``, all zeros, is world ``e``'s "no vehicle" (slot -1). ``vehicle
    [E (N + 1)]``: the row is a vehicle (slots ``n < vehicles``; not an obstacle of :func:`with_obstacles`, not
    "no vehicle")."""

    def __init__(self, traffic: Traffic, road: Road, lon: torch.Tensor, vehicles: int | None = None):
        E, N, La = lon.shape
        limit = take_lanes(road.speed_limit, traffic.lane)
        v0 = torch.minimum(traffic.target_speed.clamp(min=0.0), limit)
        columns = [traffic.speed, traffic.yaw, v0, traffic.lane.to(traffic.speed.dtype)]
        columns += [getattr(traffic, name) for name in DRIVER_FIELDS]
        own = torch.stack(columns, -1)
        self.rows = torch.cat((own, own.new_zeros(E, 1, own.shape[-1])), 1).reshape(E * (N + 1), -1)
        self.lon = torch.cat((lon, lon.new_zeros(E, 1, La)), 1).reshape(E * (N + 1), La)
        self.vehicle = (torch.arange(N + 1, device=lon.device) < (N if vehicles is None else vehicles)).repeat(E)
        self.E, self.N = E, N

    def row(self, slot: torch.Tensor, world: torch.Tensor) -> torch.Tensor:
        """``[Q]`` rows of vehicle slots ``slot [Q]`` (-1: the world's "no vehicle" row) in worlds ``world [Q]``."""
        return world * (self.N + 1) + torch.where(slot >= 0, slot, self.N)

    def take(self, row: torch.Tensor) -> torch.Tensor:
        """``[Q, K]`` the rows ``row [Q]`` (``index_select``: much faster than advanced indexing on CPU)."""
        return self.rows.index_select(0, row)

    def lon_on(self, row: torch.Tensor, lane: torch.Tensor) -> torch.Tensor:
        """``[Q]`` the lon [m] of rows ``row`` on lanes ``lane`` (both ``[Q]``)."""
        return self.lon.reshape(-1).index_select(0, row * self.lon.shape[1] + lane.clamp(min=0))


def desired_gap(speed: torch.Tensor, yaw: torch.Tensor, front_speed: torch.Tensor, front_yaw: torch.Tensor,
                params: torch.Tensor) -> torch.Tensor:
    """highway-env's ``IDMVehicle.desired_gap`` (projected) with the deciding vehicle's constants ``params``
    (:class:`View` rows): ``s* = s0 + v T + v dv / (2 sqrt(-a_max a_min))``, ``dv = v - v_front cos(yaw_front - yaw)``
    [m]; everything broadcast (``params [..., K]``)."""
    dv = speed - front_speed * torch.cos(front_yaw - yaw)
    ab = -params[..., _PARAMS["comfort_acc_max"]] * params[..., _PARAMS["comfort_acc_min"]]
    return params[..., _PARAMS["distance_wanted"]] + speed * params[..., _PARAMS["time_wanted"]] \
        + speed * dv / (2 * torch.sqrt(ab))


def idm_acceleration(view: View, decider: torch.Tensor, ego: torch.Tensor, front: torch.Tensor,
                     has_ego: torch.Tensor, has_front: torch.Tensor) -> torch.Tensor:
    """highway-env's ``IDMVehicle.acceleration(ego_vehicle, front_vehicle)`` as the vehicle ``decider`` computes
    it (with its IDM constants), for ``Q`` (decider, ego, front) triples of :class:`View` rows:

        v0  = clip(target speed of the ego, 0, speed limit of the ego's lane)
        a   = a_max (1 - (max(v, 0) / |not_zero(v0)|)^delta)
        with a front vehicle:  d  = its lon - the ego's lon, both on the ego's lane        [m]
                               a -= a_max (s*(ego, front) / not_zero(d))^2   (:func:`desired_gap`)
        0 where there is no ego vehicle, or it is an obstacle (highway-env's ``if not ego_vehicle or not
        isinstance(ego_vehicle, Vehicle): return 0``).

    Args:
        decider, ego, front: ``[Q]`` rows; has_ego, has_front: ``[Q]`` bool.
    Returns:
        ``[Q]`` [m/s^2].
    """
    params, me, other = view.take(decider), view.take(ego), view.take(front)
    a_max = params[:, _PARAMS["comfort_acc_max"]]
    speed, yaw, v0 = me[:, _SPEED], me[:, _YAW], me[:, _V0]
    acc = a_max * (1 - torch.pow(speed.clamp(min=0.0) / not_zero(v0).abs(), params[:, _PARAMS["delta"]]))
    ego_lane = me[:, _LANE].long()
    d = view.lon_on(front, ego_lane) - view.lon_on(ego, ego_lane)
    gap = desired_gap(speed, yaw, other[:, _SPEED], other[:, _YAW], params)
    acc = torch.where(has_front, acc - a_max * torch.pow(gap / not_zero(d), 2), acc)
    return torch.where(has_ego & view.vehicle.index_select(0, ego), acc, torch.zeros_like(acc))


# --- 2. neighbours ----------------------------------------------------------------------------------------


def neighbour_table(traffic: Traffic, lon: torch.Tensor, on: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """highway-env's ``Road.neighbour_vehicles(vehicle, lane_index)`` for every vehicle on every lane at once: the
    front vehicle (least lon at or ahead of the vehicle's own on that lane) and the rear one (greatest lon behind)
    among the other alive vehicles on the lane (``on_lane`` with a 1 m margin), crashed ones included.

    Each lane's vehicles are sorted by lon once (``O(E La N log N)``, not a pairwise ``O(E N^2)`` search); a
    vehicle's front is then the next vehicle on the lane in that order, its rear the previous one.

    Args:
        lon: ``[E, N, La]`` every vehicle's lon on every lane [m]; on: ``[E, N, La]`` bool
            (:func:`forsim.sim.road.on_lane` with ``NEIGHBOUR_MARGIN``).
    Returns:
        ``(front, rear)``, each ``[E, N, La]`` vehicle slots, -1 for none.
    """
    E, N, La = lon.shape
    key = torch.where(traffic.alive[..., None], lon, math.inf).transpose(1, 2)  # [E, La, N]
    order = torch.sort(key, dim=-1, stable=True).indices  # [E, La, N]: sorted position -> vehicle
    member = (on & traffic.alive[..., None]).transpose(1, 2).gather(2, order)  # [E, La, N] sorted
    position = torch.arange(N, device=lon.device).expand(E, La, N)
    big = torch.full_like(position, N)
    # next / previous lane member strictly after / before each sorted position
    after = torch.where(member, position, big).flip(-1).cummin(-1).values.flip(-1)
    after = torch.cat((after[..., 1:], big[..., :1]), -1)
    before = torch.where(member, position, -1).cummax(-1).values
    before = torch.cat((torch.full_like(before[..., :1], -1), before[..., :-1]), -1)
    rank = torch.empty_like(order).scatter_(-1, order, position)  # vehicle -> sorted position

    def vehicle_at(sorted_position):
        found = order.gather(-1, sorted_position.clamp(0, N - 1))
        return torch.where((sorted_position >= 0) & (sorted_position < N), found, -1)

    front = vehicle_at(after.gather(-1, rank)).transpose(1, 2)
    rear = vehicle_at(before.gather(-1, rank)).transpose(1, 2)
    return front, rear


# --- 3. MOBIL ---------------------------------------------------------------------------------------------


def mobil(view: View, table: tuple[torch.Tensor, torch.Tensor], world: torch.Tensor, vehicle: torch.Tensor,
          lane: torch.Tensor, candidate: torch.Tensor, planned: torch.Tensor | None = None,
          road: Road | None = None) -> torch.Tensor:
    """highway-env's ``IDMVehicle.mobil(lane_index)`` (no route) for ``Q`` (vehicle, candidate lane) queries:
    would the vehicle change to the candidate lane?

    Safety: the new follower's acceleration behind the vehicle must be at least ``-LANE_CHANGE_MAX_BRAKING_IMPOSED``.
    Incentive: ``a~_self - a_self + p (a~_new_follower - a_new_follower + a~_old_follower - a_old_follower)
    >= LANE_CHANGE_MIN_ACC_GAIN`` (``~``: after the change), all IDM accelerations with the vehicle's constants.
    A planned lane (``self.route[0][2] is not None``: the first road of a route) replaces the incentive: the
    candidate must lie on the planned lane's side, ``sign(candidate id - lane id) == sign(planned id - lane id)``
    (so never away from it, nor off it), and ``a~_self >= -LANE_CHANGE_MAX_BRAKING_IMPOSED``.

    Args:
        table: :func:`neighbour_table`; world, vehicle, lane, candidate: ``[Q]`` the world, the vehicle slot, its
            lane (its target: MOBIL runs only when they agree) and the candidate lane; planned: ``[Q]`` the lane
            slot of the route's planned lane, -1 where there is none; road: the Road, with ``planned``.
    Returns:
        ``[Q]`` bool.
    """
    front, rear = table
    me = view.row(vehicle, world)

    def neighbour(tab, on_lane):
        slot = tab[world, vehicle, on_lane]
        return view.row(slot, world), slot >= 0

    new_front, new_rear = neighbour(front, candidate), neighbour(rear, candidate)
    old_front, old_rear = neighbour(front, lane), neighbour(rear, lane)
    yes = torch.ones_like(vehicle, dtype=torch.bool)

    def acc(ego, front_):
        return idm_acceleration(view, me, ego[0], front_[0], ego[1], front_[1])

    self_ = (me, yes)
    new_rear_acc, new_rear_pred = acc(new_rear, new_front), acc(new_rear, self_)
    safe = new_rear_pred >= -LANE_CHANGE_MAX_BRAKING_IMPOSED
    self_pred = acc(self_, new_front)
    gain = self_pred - acc(self_, old_front)
    params = view.take(me)
    gain = gain + params[:, _PARAMS["politeness"]] * (
        new_rear_pred - new_rear_acc + acc(old_rear, old_front) - acc(old_rear, self_))
    incentive = gain >= params[:, _PARAMS["min_acc_gain"]]
    if planned is None:
        return safe & incentive
    own_id = lane_id(road, world, lane)
    toward = torch.sign(lane_id(road, world, candidate) - own_id) == torch.sign(lane_id(road, world, planned) - own_id)
    directed = toward & (self_pred >= -LANE_CHANGE_MAX_BRAKING_IMPOSED)
    return safe & torch.where(planned >= 0, directed, incentive)


def lane_id(road: Road, world: torch.Tensor, lane: torch.Tensor) -> torch.Tensor:
    """``[Q]`` highway-env's lane id (``lane_index[2]``) of lane slots ``lane [Q]`` in worlds ``world [Q]``: the
    slot's place on its road (``Road.edge_lane0``, its road's first slot); -1 slots read 0."""
    slot = lane.clamp(min=0)
    first = road.edge_lane0[world, road.edge[world, slot].clamp(min=0)]
    return torch.where(lane >= 0, slot - first, 0)


# --- 4. lateral controller ----------------------------------------------------------------------------------


def steering_control(traffic: Traffic, road: Road, lon: torch.Tensor, lat: torch.Tensor,
                     lateral_offset: torch.Tensor | None = None) -> torch.Tensor:
    """highway-env's ``ControlledVehicle.steering_control(target_lane_index)`` for every vehicle, ``[E, N]`` [rad]:

        lateral speed command  = -KP_LATERAL lat                         (lat on the target lane [m])
        heading reference      = lane heading + clip(asin(clip(command / not_zero(v), -1, 1)), -pi/4, pi/4)
        heading rate command   = KP_HEADING wrap(heading reference - yaw)
        steering               = atan(2 tan(asin(clip(LENGTH / 2 / not_zero(v) rate, -1, 1)))), clipped to
                                 +-MAX_STEERING_ANGLE

    with the lane heading at the pursuit point ``lon + v TAU_PURSUIT`` (``heading_at``). ``lateral_offset``
    ``[E, N]`` [m] aims that far to the lane's ``lat > 0`` side (the driving logs' lane wander).
    """
    target_lat = lat.gather(2, traffic.target_lane[..., None])[..., 0]
    if lateral_offset is not None:
        target_lat = target_lat - lateral_offset
    target_lon = lon.gather(2, traffic.target_lane[..., None])[..., 0]
    heading = road.heading_at(traffic.target_lane, target_lon + traffic.speed * TAU_PURSUIT)
    speed = not_zero(traffic.speed)
    command = -KP_LATERAL * target_lat
    heading_ref = heading + torch.asin((command / speed).clamp(-1, 1)).clamp(-math.pi / 4, math.pi / 4)
    rate = KP_HEADING * wrap_to_pi(heading_ref - traffic.yaw)
    # atan(2 tan(asin(c))) as atan(2 c / sqrt(1 - c^2)): at a saturated |c| = 1, float32's asin rounds to just past
    # pi/2, where tan changes sign; highway-env's float64 lands just short of it (a full +-MAX_STEERING_ANGLE turn),
    # as atan(+-inf) does. Not atan2: torch's CPU atan2 rounds by the element's place in the tensor (vector body or
    # scalar tail), and a copied world must step bit for bit as its original wherever it sits in the batch.
    c = (HALF_LENGTH / speed * rate).clamp(-1, 1)
    steer = torch.atan(2 * c / torch.sqrt((1 - c * c).clamp_min(0)))
    return steer.clamp(-MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)


# --- 5. one frame: decide, then advance ---------------------------------------------------------------------


def with_obstacles(traffic: Traffic, road: Road) -> Traffic:
    """``[E, N + O]``: the vehicles, then the road's ``O`` obstacles as vehicles that never move (speed 0,
    heading 0, alive where ``obstacle_valid``, on ``obstacle_lane``): highway-env's ``road.vehicles +
    road.objects`` of ``Road.neighbour_vehicles``. ``traffic`` itself where the road has none."""
    O = road.obstacle_xy.shape[1]
    if O == 0:
        return traffic
    E = traffic.batch_size[0]
    zeros = traffic.x.new_zeros(E, O)
    lane = road.obstacle_lane.to(traffic.lane.dtype)
    obstacles = Traffic(
        x=road.obstacle_xy[..., 0].to(zeros.dtype), y=road.obstacle_xy[..., 1].to(zeros.dtype), yaw=zeros,
        speed=zeros, acc=zeros, steer=zeros, lane=lane, target_lane=lane, target_speed=zeros,
        timer=traffic.timer.new_zeros(E, O), crashed=torch.zeros_like(road.obstacle_valid),
        alive=road.obstacle_valid.clone(), impact=traffic.impact.new_zeros(E, O, 2),
        has_impact=torch.zeros_like(road.obstacle_valid),
        **{k: torch.full_like(zeros, DEFAULT_DRIVER[k]) for k in DRIVER_FIELDS},
        route=traffic.route.new_full((E, O, traffic.route.shape[-1]), -1),
        route_head=traffic.route_head.new_zeros(E, O), route_lane=traffic.route_lane.new_full((E, O), -1),
        batch_size=[E, O],
        device=traffic.device)
    return torch.cat((traffic, obstacles), 1)


def route_entry(route: torch.Tensor, head: torch.Tensor) -> torch.Tensor:
    """``[E, N]`` the road id at position ``head [E, N]`` of each vehicle's route ``[E, N, R]``, -1 past its end."""
    R = route.shape[-1]
    entry = route.gather(2, head.clamp(max=R - 1)[..., None])[..., 0]
    return torch.where(head < R, entry, -1)


def next_on_route(road: Road, route: torch.Tensor, head: torch.Tensor,
                  lane: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """highway-env's ``RoadNetwork.next_lane(lane, route, position at the lane's end)`` for every vehicle.

    1. The head of the route is dropped when it is the lane's road (``route.pop(0)``).
    2. If the new head is a road starting where the lane's road ends, the next lane is that road's lane
       (``Road.next_on_edge``: the same id where both roads have as many lanes, else the closest to the lane's
       end); otherwise (no route, its end, or a head elsewhere, where highway-env warns) the lane's ``successor``
       (-1: none).

    Args:
        route: ``[E, N, R]`` road ids (:class:`Traffic`'s); head, lane: ``[E, N]``.
    Returns:
        ``(next lane, head)``, each ``[E, N]``.
    """
    road_of = take_lanes(road.edge, lane)
    head = head + ((route_entry(route, head) == road_of) & (road_of >= 0)).to(head.dtype)
    following = route_entry(route, head)
    starts_here = take_lanes(road.edge_from, following.clamp(min=0)) == take_lanes(road.edge_to, road_of.clamp(min=0))
    E, N = lane.shape
    on_route = road.next_on_edge.gather(1, lane.clamp(min=0)[..., None].expand(E, N, road.next_on_edge.shape[-1]))
    on_route = on_route.gather(2, following.clamp(min=0)[..., None])[..., 0]
    nxt = torch.where((following >= 0) & starts_here & (road_of >= 0), on_route, take_lanes(road.successor, lane))
    return torch.where(lane >= 0, nxt, -1), head


def follow_route(traffic: Traffic, road: Road, target: torch.Tensor,
                 at_end: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``ControlledVehicle.follow_road`` for the vehicles ``at_end [E, N]`` past their target lane's end:
    :func:`next_on_route` from the target lane (no lane on: the target stays).

    Returns:
        ``(target, route_head)``, each ``[E, N]``.
    """
    nxt, head = next_on_route(road, traffic.route, traffic.route_head, target)
    return torch.where(at_end & (nxt >= 0), nxt, target), torch.where(at_end, head, traffic.route_head)


def decide(traffic: Traffic, road: Road, acting: torch.Tensor,
           lateral_offset: torch.Tensor | None = None) -> tuple[Traffic, torch.Tensor, torch.Tensor]:
    """``IDMVehicle.act`` for the vehicles ``acting [E, N]`` (alive, not crashed, not overridden): steps a-d of
    the module docstring. The lane-change tests (abort, MOBIL) run only for the vehicles that make them in this
    frame (a few: MOBIL once a second per vehicle), gathered with ``nonzero``.

    Returns:
        ``(traffic, acc, steer)``: the state with the new ``target_lane`` and ``timer``, and the commands
        ``[E, N]`` (meaningful where ``acting``).
    """
    E, N = traffic.batch_size
    own = traffic
    traffic = with_obstacles(traffic, road)  # [E, N + O]: the obstacles are neighbours, never deciders
    if traffic is not own:
        acting = torch.cat((acting, torch.zeros_like(traffic.alive[:, N:])), 1)
    lon, lat = lane_frame(road, traffic.xy)
    table = neighbour_table(traffic, lon, on_lane(road, lon, lat, NEIGHBOUR_MARGIN))
    view = View(traffic, road, lon, vehicles=N)
    lane, target = traffic.lane, traffic.target_lane.clone()
    # a. follow_road
    at_end = acting & after_end(road, lon).gather(2, target[..., None])[..., 0]
    route_head = traffic.route_head
    if own.route.shape[-1]:
        target, route_head = follow_route(own, road, target[:, :N], at_end[:, :N])
        target = torch.cat((target, traffic.target_lane[:, N:]), 1)
    else:
        successor = take_lanes(road.successor, target)
        target = torch.where(at_end & (successor >= 0), successor, target)
    # b. change_lane_policy: MOBIL for the vehicles not changing lanes (their verdicts read no one's target), then
    # the abort test of those changing, which reads the targets the vehicles before them chose in this frame
    changing = lane != target
    due = acting & ~changing & (traffic.timer > LANE_CHANGE_DELAY)
    timer = torch.where(due, torch.zeros_like(traffic.timer), traffic.timer)
    due &= traffic.speed.abs() >= MIN_LANE_CHANGE_SPEED
    reach = reachable(road, lon, lat)
    for side in (road.left, road.right):  # left first: a right lane that also passes wins, as in highway-env
        candidate = take_lanes(side, lane)
        world, vehicle = (due & (candidate >= 0)).nonzero(as_tuple=True)
        candidate = candidate[world, vehicle]
        close = reach[world, vehicle, candidate]
        planned = None
        if own.route.shape[-1]:
            first = (route_head[world, vehicle] == 0) & (own.route[world, vehicle, 0] >= 0)
            planned = torch.where(first, own.route_lane[world, vehicle], -1)
        change = close & mobil(view, table, world, vehicle, lane[world, vehicle], candidate, planned, road)
        target[world[change], vehicle[change]] = candidate[change]
    same_road = take_lanes(road.edge, lane) == take_lanes(road.edge, target)
    world, vehicle = (acting & changing & same_road).nonzero(as_tuple=True)
    abort = _aborted(traffic, view, lon, world, vehicle, target)
    target[world[abort], vehicle[abort]] = lane[world[abort], vehicle[abort]]
    traffic = own.clone(recurse=False)
    lane, target, timer, lon, lat = lane[:, :N], target[:, :N], timer[:, :N], lon[:, :N], lat[:, :N]
    traffic.target_lane, traffic.timer = target, timer
    if own.route.shape[-1]:
        traffic.route_head = route_head
    # c. steering, d. acceleration
    steer = steering_control(traffic, road, lon, lat, lateral_offset)
    world = torch.arange(E, device=lon.device).repeat_interleave(N)
    vehicle = torch.arange(N, device=lon.device).repeat(E)
    me = view.row(vehicle, world)
    yes = torch.ones_like(vehicle, dtype=torch.bool)
    front = table[0][:, :N].gather(2, lane[..., None]).reshape(-1)
    acc = idm_acceleration(view, me, me, view.row(front, world), yes, front >= 0)
    target_front = table[0][:, :N].gather(2, target[..., None]).reshape(-1)
    target_acc = idm_acceleration(view, me, me, view.row(target_front, world), yes, target_front >= 0)
    acc = torch.where((lane != target).reshape(-1), torch.minimum(acc, target_acc), acc).reshape(E, N)
    return traffic, acc.clamp(-ACC_MAX, ACC_MAX), steer


def _aborted(traffic: Traffic, view: View, lon: torch.Tensor, world: torch.Tensor, vehicle: torch.Tensor,
             target: torch.Tensor) -> torch.Tensor:
    """``[Q]`` change_lane_policy's abort test for ``Q`` vehicles changing lanes (``vehicle``, ascending within each
    world): another vehicle, not in the vehicle's target lane but changing into it, is ahead within the desired gap,
    ``0 < d < desired_gap(self, other)`` with ``d`` on the vehicle's lane.

    As highway-env's vehicle-by-vehicle loop, the test reads the targets of the vehicles before the vehicle in
    ``road.vehicles`` after their act of this frame (``target [E, N]``: after ``follow_road`` and MOBIL; for those that
    abort, their lane) and the frame's start for those after it. An abort thus depends on the aborts before it:
    the test is repeated until no verdict changes (at most the chain of vehicles changing into one lane, in practice
    one or two passes)."""
    if not len(vehicle):
        return torch.zeros_like(vehicle, dtype=torch.bool)
    lane = traffic.lane[world, vehicle]  # [Q]
    d = lon[world, :, lane] - lon[world, vehicle, lane][:, None]  # [Q, N]
    params = view.take(view.row(vehicle, world))
    speed, yaw = traffic.speed[world, vehicle], traffic.yaw[world, vehicle]
    gap = desired_gap(speed[:, None], yaw[:, None], traffic.speed[world], traffic.yaw[world], params[:, None])
    slots = torch.arange(lon.shape[1], device=lon.device)
    own_target = target[world, vehicle]
    close = traffic.alive[world] & (slots != vehicle[:, None]) & (d > 0) & (d < gap) \
        & (traffic.lane[world] != own_target[:, None])
    before = slots < vehicle[:, None]
    abort = torch.zeros_like(vehicle, dtype=torch.bool)
    for _ in range(len(vehicle)):
        now = target.clone()
        now[world[abort], vehicle[abort]] = traffic.lane[world[abort], vehicle[abort]]
        their_target = torch.where(before, now[world], traffic.target_lane[world])
        verdict = (close & (their_target == own_target[:, None])).any(-1)
        if torch.equal(verdict, abort):
            break
        abort = verdict
    return abort


def advance(traffic: Traffic, road: Road, acc: torch.Tensor, steer: torch.Tensor, dt: float,
            order: torch.Tensor | None = None) -> Traffic:
    """``Vehicle.step`` for every alive vehicle, then ``Road.step``'s collision checks; returns the next state.

    The bicycle (:func:`forsim.sim.bicycle.bicycle_step`, with highway-env's crashed override and speed caps),
    a pending impact displacement (the vehicle is then crashed), the lane-change timer (``+dt``), the current
    lane (closest with heading), then :func:`forsim.sim.collision.sat_collisions` on the new boxes in highway-env's
    ``road.vehicles`` order (``order [E, N]``, each slot's rank; default the slot order), the road's obstacles
    (``OBSTACLE_SIZE`` squares that never move) after the vehicles.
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
    reach, valid, static = out.speed * dt, alive, None
    E, N = alive.shape
    O = road.obstacle_xy.shape[1]
    if O:
        obstacle = torch.cat((road.obstacle_xy.to(boxes.dtype), boxes.new_zeros(E, O, 1),
                              boxes.new_full((E, O, 2), OBSTACLE_SIZE)), -1)
        boxes, velocity = torch.cat((boxes, obstacle), 1), torch.cat((velocity, velocity.new_zeros(E, O, 2)), 1)
        reach, valid = torch.cat((reach, reach.new_zeros(E, O)), 1), torch.cat((alive, road.obstacle_valid), 1)
        static = (torch.arange(N + O, device=alive.device) >= N).expand(E, -1)
    rank = None
    if order is not None:
        rank = order.argsort(-1).argsort(-1)
        if O:
            rank = torch.cat((rank, N + torch.arange(O, device=rank.device).expand(E, O)), 1)
    hit, impact, has_impact = sat_collisions(boxes, velocity * dt, reach, valid, static, rank)
    out.crashed = out.crashed | hit[:, :N]
    out.impact, out.has_impact = impact[:, :N], has_impact[:, :N]
    return out
