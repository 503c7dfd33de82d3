"""highway-env's four-way intersection as an sb3_decil benchmark, with a scripted expert.

Needs the ``[highway]`` extra (``pip install -e ".[highway]"``, highway-env 1.12.1);
``import sb3_decil`` works without it, this module does not.

``sb3_decil/HighwayIntersection-v0`` (:class:`HighwayIntersectionEnv`) is highway-env's
``intersection-v0`` scene (an unprotected left turn across IDM traffic that has the right of way)
with:

* actions: ``ContinuousAction``, shape ``(2,)`` in [-1, 1]: ``[acceleration, steering]`` mapped
  linearly to [-5, 5] m/s² and [-pi/4, pi/4] rad (highway-env's ranges); out-of-range values
  are clipped;
* observations: highway-env's ``Kinematics`` features ``presence, x, y, vx, vy, cos_h, sin_h``
  of the ego vehicle and its ``vehicles_count - 1`` nearest vehicles (absolute coordinates in
  m and m/s, unnormalized, absent vehicles all zero), flattened to a float32 vector of
  ``7 * vehicles_count`` values and clipped to the explicit bounds of :data:`FEATURE_BOUNDS`;
* reward: highway-env's (per step: speed reward in [0, 1] for speeds in [7, 9] m/s, -5 on a
  crash, 1 on arrival; 0 off the road);
* episode: terminates on a crash or on arrival (25 m into the exit lane), truncates after
  ``duration`` seconds; ``info`` has ``crashed``, ``arrived``, ``success`` (arrived without a
  crash) and ``speed`` (m/s);
* rendering: ``render_mode="rgb_array"`` gives highway-env's top view, (600, 600, 3) uint8,
  drawn off-screen (no display needed).

Config defaults changed from ``intersection-v0``'s (see :data:`DEFAULT_CONFIG`): continuous
actions instead of discrete speed targets; ``policy_frequency`` 5 Hz instead of 1 Hz (continuous
steering held for a whole second cannot follow a 13 m-radius turn); ``simulation_frequency``
10 Hz instead of 15 Hz (two integration steps per action); 8 observed vehicles instead of 15;
``spawn_probability`` 0.06 per step (0.3 new vehicles/s) instead of 0.6 per step at 1 Hz
(0.6/s: the opposing stream then leaves ~3 s gaps and a yielding driver waits for most of an
episode); ``duration`` 25 s instead of 13 s (a yielding driver needs ~9 s to cross without
waiting). ``initial_vehicle_count`` stays highway-env's 10. highway-env ends an episode on
arrival at any exit; ``success`` needs the ``destination`` exit.

Speed: highway-env spends most of a step in its right-of-way rule, which predicts every pair
of vehicles' trajectories anew (``RegulatedRoad.is_conflict_possible``: 2 predictions per pair,
O(N²) per call). :class:`ConflictCachingRoad` predicts each vehicle once per call and reuses
it for its pairs; the conflicts found are the same.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_decil.envs.experts import ScriptedExpert
from sb3_decil.errors import missing_extra

try:  # highway-env registers its own ids on import
    from highway_env import utils as highway_utils
    from highway_env.envs.common.observation import ObservationType
    from highway_env.envs.intersection_env import IntersectionEnv as HighwayEnvIntersection
    from highway_env.road.regulation import RegulatedRoad
    from highway_env.road.road import Road
    from highway_env.vehicle.controller import ControlledVehicle
    from highway_env.vehicle.kinematics import Vehicle
except ImportError as error:  # pragma: no cover - depends on the environment
    raise ImportError(missing_extra("highway-env", "highway", "highway-env==1.12.1")) from error

__all__ = [
    "DEFAULT_CONFIG",
    "FEATURES",
    "FEATURE_BOUNDS",
    "ConflictCachingRoad",
    "HighwayIntersectionEnv",
    "HighwayIntersectionExpert",
]

FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
"""Per-vehicle observation features (highway-env ``Kinematics`` names), in this order."""

POSITION_BOUND = 150.0
"""|x|, |y| bound of the observation [m]; the scene's lanes end 111 m from its centre."""

FEATURE_BOUNDS = {
    "presence": (0.0, 1.0),
    "x": (-POSITION_BOUND, POSITION_BOUND),
    "y": (-POSITION_BOUND, POSITION_BOUND),
    "vx": (-Vehicle.MAX_SPEED, Vehicle.MAX_SPEED),
    "vy": (-Vehicle.MAX_SPEED, Vehicle.MAX_SPEED),
    "cos_h": (-1.0, 1.0),
    "sin_h": (-1.0, 1.0),
}
"""(low, high) of each feature; observations are clipped to them (speeds to highway-env's
``Vehicle.MAX_SPEED`` = 40 m/s)."""

DEFAULT_CONFIG: dict[str, Any] = {
    "vehicles_count": 8,
    "duration": 25.0,
    "policy_frequency": 5,
    "simulation_frequency": 10,
    "initial_vehicle_count": 10,
    "spawn_probability": 0.06,
    "destination": "o1",
}
"""Config keys of :class:`HighwayIntersectionEnv` and their defaults: observed vehicles
(ego included), episode length [s], actions per second [Hz], integration steps per second [Hz]
(a multiple of ``policy_frequency``), vehicles placed at reset, spawn probability per step,
exit node (``"o1"``: left turn, ``"o2"``: straight, ``"o3"``: right turn)."""

DESTINATIONS = ("o1", "o2", "o3")
EGO_START_LANE = ("o0", "ir0", 0)
"""The lane the ego vehicle starts on (highway-env places it there, 60-70 m before the junction)."""

CONFLICT_TIMES = np.arange(0.25, 3.0, 0.25)
"""Prediction times [s] of highway-env's ``RegulatedRoad.is_conflict_possible`` (its defaults
``horizon=3, step=0.25``)."""


def validate_config(config: Mapping[str, Any] | None) -> dict[str, Any]:
    """:data:`DEFAULT_CONFIG` updated with ``config``; ``ValueError`` naming a bad key or value
    (or ``config`` itself when it is no mapping)."""
    if config is not None and not isinstance(config, Mapping):
        raise ValueError(
            f"config must be a dict of DEFAULT_CONFIG keys, got {type(config).__name__}"
        )
    merged = dict(DEFAULT_CONFIG)
    for key, value in (config or {}).items():
        if key not in DEFAULT_CONFIG:
            raise ValueError(
                f"unknown HighwayIntersectionEnv config key {key!r}; known keys: "
                f"{', '.join(DEFAULT_CONFIG)}"
            )
        merged[key] = value
    for key in ("vehicles_count", "policy_frequency", "simulation_frequency"):
        value = merged[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"config {key!r} must be a positive integer, got {value!r}")
    count = merged["initial_vehicle_count"]
    if isinstance(count, bool) or not isinstance(count, int) or count < 2:
        raise ValueError(f"config 'initial_vehicle_count' must be an integer >= 2, got {count!r}")
    if merged["simulation_frequency"] % merged["policy_frequency"]:
        raise ValueError(
            "config 'simulation_frequency' must be a multiple of 'policy_frequency', got "
            f"{merged['simulation_frequency']} and {merged['policy_frequency']}"
        )
    duration = merged["duration"]
    if not isinstance(duration, int | float) or not math.isfinite(duration) or duration <= 0:
        raise ValueError(
            f"config 'duration' must be a positive number of seconds, got {duration!r}"
        )
    probability = merged["spawn_probability"]
    if not isinstance(probability, int | float) or not 0.0 <= probability <= 1.0:
        raise ValueError(f"config 'spawn_probability' must be in [0, 1], got {probability!r}")
    if merged["destination"] not in DESTINATIONS:
        raise ValueError(
            f"config 'destination' must be one of {DESTINATIONS}, got {merged['destination']!r}"
        )
    return merged


def observation_bounds(vehicles_count: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float32 arrays of shape ``(7 * vehicles_count,)``."""
    low = np.array([FEATURE_BOUNDS[f][0] for f in FEATURES], dtype=np.float32)
    high = np.array([FEATURE_BOUNDS[f][1] for f in FEATURES], dtype=np.float32)
    return np.tile(low, vehicles_count), np.tile(high, vehicles_count)


class ConflictCachingRoad(RegulatedRoad):
    """highway-env's ``RegulatedRoad`` that predicts each vehicle's trajectory once per
    right-of-way check instead of once per pair; the rule and its outcome are unchanged."""

    def enforce_road_rules(self) -> None:
        self._trajectories = {
            id(vehicle): vehicle.predict_trajectory_constant_speed(CONFLICT_TIMES)
            for vehicle in self.vehicles
        }
        try:
            super().enforce_road_rules()
        finally:
            del self._trajectories

    def is_conflict_possible(self, first: Vehicle, second: Vehicle) -> bool:
        """Whether the 3 s constant-speed predictions of ``first`` and ``second`` overlap (the
        test of ``RegulatedRoad.is_conflict_possible``, on the cached predictions)."""
        positions_1, headings_1 = self._trajectories[id(first)]
        positions_2, headings_2 = self._trajectories[id(second)]
        for position_1, heading_1, position_2, heading_2 in zip(
            positions_1, headings_1, positions_2, headings_2, strict=False
        ):
            if np.linalg.norm(position_2 - position_1) > first.LENGTH:
                continue
            if highway_utils.rotated_rectangles_intersect(
                (position_1, 1.5 * first.LENGTH, 0.9 * first.WIDTH, heading_1),
                (position_2, 1.5 * second.LENGTH, 0.9 * second.WIDTH, heading_2),
            ):
                return True
        return False


class FlatKinematics(ObservationType):
    """highway-env's ``Kinematics`` features (absolute, unnormalized) of the ego and its
    ``vehicles_count - 1`` nearest vehicles by Euclidean distance, flattened and clipped to
    :data:`FEATURE_BOUNDS`: float32 ``(7 * vehicles_count,)``.

    highway-env's own ``Kinematics`` sorts by distance along the ego's current lane and drops
    vehicles behind it, which hides crossing traffic once the ego is in its turn."""

    def __init__(self, env: HighwayEnvIntersection, vehicles_count: int) -> None:
        super().__init__(env)
        self.vehicles_count = vehicles_count
        self.low, self.high = observation_bounds(vehicles_count)

    def space(self) -> spaces.Box:
        return spaces.Box(self.low, self.high, dtype=np.float32)

    def observe(self) -> np.ndarray:
        rows = np.zeros((self.vehicles_count, len(FEATURES)))
        ego = self.observer_vehicle
        if self.env.road is not None and ego is not None:
            distances = {
                id(vehicle): float(np.linalg.norm(vehicle.position - ego.position))
                for vehicle in self.env.road.vehicles
            }
            others = sorted(
                (v for v in self.env.road.vehicles if v is not ego),
                key=lambda vehicle: distances[id(vehicle)],
            )[: self.vehicles_count - 1]
            for row, vehicle in zip(rows, [ego, *others], strict=False):
                row[:] = (1.0, *vehicle.position, *vehicle.velocity, *vehicle.direction)
        return np.clip(rows.reshape(-1), self.low, self.high).astype(np.float32)


class _Simulator(HighwayEnvIntersection):
    """highway-env's intersection with the caching road and the numpy observation."""

    road: RegulatedRoad  # built by _make_road

    def __init__(
        self, config: dict[str, Any], vehicles_count: int, render_mode: str | None = None
    ) -> None:
        self._vehicles_count = vehicles_count
        super().__init__(config=config, render_mode=render_mode)

    def define_spaces(self) -> None:
        super().define_spaces()
        self.observation_type = FlatKinematics(self, self._vehicles_count)
        self.observation_space = self.observation_type.space()

    def _make_road(self) -> None:
        super()._make_road()
        built = self.road
        self.road = ConflictCachingRoad(
            network=built.network,
            np_random=built.np_random,
            record_history=built.record_history,
            neighbour_vehicles_connected_lanes=built.neighbour_vehicles_connected_lanes,
        )


def _highway_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """The highway-env config of a validated :class:`HighwayIntersectionEnv` config."""
    return {
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
        "duration": float(config["duration"]),
        "policy_frequency": config["policy_frequency"],
        "simulation_frequency": config["simulation_frequency"],
        "initial_vehicle_count": config["initial_vehicle_count"],
        "spawn_probability": float(config["spawn_probability"]),
        "destination": config["destination"],
        "offscreen_rendering": True,
    }


class HighwayIntersectionEnv(gym.Env):
    """highway-env's intersection with continuous actions and flat kinematics observations.

    Args:
        config: overrides of :data:`DEFAULT_CONFIG` (unknown keys or bad values raise a
            ``ValueError`` naming the key).
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns highway-env's top
            view, (600, 600, 3) uint8, drawn off-screen); ``ValueError`` for another mode.

    Observation: float32 ``(7 * vehicles_count,)`` (56 by default), see the module docstring.
    Action: float32 ``(2,)`` ``[acceleration, steering]`` in [-1, 1].
    ``reset(seed=s)`` reproduces the episode of seed ``s`` for the same actions.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": DEFAULT_CONFIG["policy_frequency"]}

    def __init__(
        self, config: Mapping[str, Any] | None = None, render_mode: str | None = None
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']} (drawn "
                f"off-screen), got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.config = validate_config(config)
        self._sim = _Simulator(
            _highway_config(self.config), self.config["vehicles_count"], render_mode=render_mode
        )
        self.observation_space = self._sim.observation_space
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """A new scene drawn from this env's generator; ``options`` are not supported."""
        super().reset(seed=seed)
        if options:
            raise ValueError(
                f"HighwayIntersectionEnv.reset takes no options, got {sorted(options)}"
            )
        self._sim.np_random = self.np_random  # one generator drives the whole scene
        observation, _ = self._sim.reset()
        return observation, self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` for ``1 / policy_frequency`` s; ``ValueError`` for a non-finite
        action or one of another shape than ``(2,)``."""
        array = np.asarray(action, dtype=np.float64)
        if array.shape != (2,) or not np.all(np.isfinite(array)):
            raise ValueError(f"action must be 2 finite numbers, got {action!r}")
        observation, reward, terminated, truncated, _ = self._sim.step(np.clip(array, -1.0, 1.0))
        return observation, float(reward), bool(terminated), bool(truncated), self._info()

    def _info(self) -> dict[str, Any]:
        ego = self._sim.vehicle
        crashed = bool(ego.crashed)
        arrived = (
            bool(self._sim.has_arrived(ego)) and ego.lane_index[1] == self.config["destination"]
        )
        return {
            "crashed": crashed,
            "arrived": arrived,
            "success": arrived and not crashed,
            "speed": float(ego.speed),
        }

    def render(self) -> np.ndarray | None:
        """The top view as (600, 600, 3) uint8 with ``render_mode="rgb_array"``, else None."""
        if self.render_mode is None:
            return None
        return self._sim.render()

    def close(self) -> None:
        self._sim.close()


# ---------------------------------------------------------------------- scripted expert
IDM_DECELERATION = 5.0
"""IDM comfortable deceleration [m/s²] (``-IDMVehicle.COMFORT_ACC_MIN`` default)."""
IDM_JAM_DISTANCE = 10.0
"""IDM centre-to-centre jam distance [m] (``IDMVehicle.DISTANCE_WANTED`` default, 5 m + a car)."""
IDM_TIME_GAP = 1.5
"""IDM desired time gap [s] (``IDMVehicle.TIME_WANTED``)."""
IDM_EXPONENT = 4.0
"""IDM velocity exponent (``IDMVehicle.DELTA``)."""
ACCELERATION_RANGE = 5.0
"""Acceleration of action +-1 [m/s²] (highway-env's ``ContinuousAction.ACCELERATION_RANGE``)."""
STEERING_RANGE = math.pi / 4
"""Steering angle of action +-1 [rad] (``ContinuousAction.STEERING_RANGE``)."""
STOP_MARGIN = 1.5
"""A yielding ego stops with its front this far before the junction [m]."""
COMMIT_DISTANCE = 2.0
"""The ego stops yielding once it cannot stop with its front this far into the junction [m]."""
CONFLICT_BOX = (1.5 * Vehicle.LENGTH, 1.2 * Vehicle.WIDTH)
"""(length, width) [m] of the boxes around two predicted vehicles whose overlap is a conflict:
1.5 times a car's length (as highway-env's right-of-way rule), 1.2 times its width (traffic on
the adjacent lane, 4 m away, is clear)."""
PATH_HALF_WIDTH = 2.5
"""A vehicle is on the ego's path when its centre is this close to the route's centre line [m]."""


@functools.cache
def _road_network() -> Any:
    """The (fixed) road network of the intersection scene."""
    simulator = _Simulator(_highway_config(DEFAULT_CONFIG), 1)
    try:
        return simulator.road.network
    finally:
        simulator.close()


class HighwayIntersectionExpert(ScriptedExpert):
    """Scripted driver of :class:`HighwayIntersectionEnv` from its observations alone.

    Lateral: highway-env's route-following controller (``ControlledVehicle.steering_control``)
    on the ego's route lanes. Longitudinal: the IDM of highway-env's ``IDMVehicle`` (its default
    parameters) behind the nearest vehicle on the route ahead; before entering the junction the
    ego also yields, stopping at the junction's entry, whenever a vehicle extrapolated at
    constant velocity would overlap the ego's box (:data:`CONFLICT_BOX`) on its route over the
    next ``horizon`` seconds (the ego assumed to accelerate to ``target_speed`` at
    ``acceleration``), and commits once it cannot stop before :data:`COMMIT_DISTANCE` into the
    junction any more.

    Args:
        config: the env's config (:data:`DEFAULT_CONFIG` keys); sets the observation size and
            the destination.
        target_speed: cruising speed [m/s] (9: the top of highway-env's speed-reward range).
        horizon: look-ahead of the yield rule [s].
        acceleration: the IDM's maximum acceleration, also assumed by the yield rule [m/s²]
            (highway-env's ``IDMVehicle`` uses 3; 4 takes gaps in the cross traffic sooner).
        heading_gain: gain of the steering controller's heading loop [1/s]; highway-env's 5
            (``ControlledVehicle.KP_HEADING``) oscillates when the steering is held for 0.2 s.

    Actions: float32 ``(B, 2)`` in [-1, 1], deterministic.
    """

    def __init__(
        self,
        config: Mapping[str, Any] | None = None,
        target_speed: float = 9.0,
        horizon: float = 4.0,
        acceleration: float = 4.0,
        heading_gain: float = 2.5,
    ) -> None:
        config = validate_config(config)
        low, high = observation_bounds(config["vehicles_count"])
        super().__init__(
            spaces.Box(low, high, dtype=np.float32),
            spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32),
        )
        self.config = config
        self.target_speed = float(target_speed)
        self.acceleration = float(acceleration)
        self.times = np.arange(0.0, float(horizon) + 1e-9, 0.25)
        network = _road_network()
        path = network.shortest_path(EGO_START_LANE[1], self.config["destination"])
        self.route = [EGO_START_LANE] + [
            (a, b, 0) for a, b in zip(path[:-1], path[1:], strict=True)
        ]
        self.lanes = [network.get_lane(index) for index in self.route]
        self.offsets = np.cumsum([0.0] + [lane.length for lane in self.lanes[:-1]])
        self.stop_position = self.offsets[1] - Vehicle.LENGTH / 2
        """Route coordinate of the ego's centre when its front reaches the junction [m]."""
        self._driver = ControlledVehicle(Road(network=network), np.zeros(2))
        self._driver.KP_HEADING = heading_gain

    def act(self, observations: np.ndarray) -> np.ndarray:
        return np.array([self._act_one(row) for row in observations], dtype=np.float32)

    def _locate(self, position: np.ndarray) -> tuple[int, float]:
        """(index of the route lane closest to ``position``, route coordinate [m])."""
        distances = [lane.distance(position) for lane in self.lanes]
        k = int(np.argmin(distances))
        return k, float(self.offsets[k] + self.lanes[k].local_coordinates(position)[0])

    def _route_pose(self, coordinate: float) -> tuple[np.ndarray, float]:
        """(position [m], heading [rad]) of the route's centre line at route coordinate
        ``coordinate`` [m]."""
        k = np.searchsorted(self.offsets, coordinate, side="right") - 1
        k = int(np.clip(k, 0, len(self.lanes) - 1))
        longitudinal = coordinate - self.offsets[k]
        return self.lanes[k].position(longitudinal, 0.0), self.lanes[k].heading_at(longitudinal)

    def _on_route(self, position: np.ndarray, first_lane: int) -> tuple[float, int] | None:
        """(route coordinate, lane) of a vehicle on the ego's path from lane ``first_lane`` on."""
        for k in range(first_lane, len(self.lanes)):
            longitudinal, lateral = self.lanes[k].local_coordinates(position)
            if abs(lateral) < PATH_HALF_WIDTH and 0.0 <= longitudinal <= self.lanes[k].length:
                return float(self.offsets[k] + longitudinal), k
        return None

    def _travels_along_route(self, position: np.ndarray, heading: float) -> bool:
        """Whether a vehicle is on the ego's route and heads along it (within 45 degrees)."""
        found = self._on_route(position, 0)
        if found is None:
            return False
        coordinate, k = found
        lane_heading = self.lanes[k].heading_at(coordinate - self.offsets[k])
        return math.cos(heading - lane_heading) > math.cos(math.pi / 4)

    def _act_one(self, observation: np.ndarray) -> tuple[float, float]:
        rows = observation.reshape(-1, len(FEATURES))
        _, x, y, vx, vy, cos_h, sin_h = rows[0]
        position, heading = np.array([x, y]), math.atan2(sin_h, cos_h)
        speed = vx * cos_h + vy * sin_h
        lane, coordinate = self._locate(position)

        # Lateral: highway-env's steering controller on the current (or, past its end, next) lane.
        if lane + 1 < len(self.lanes) and self.lanes[lane].after_end(position):
            lane += 1
        self._driver.position, self._driver.heading, self._driver.speed = position, heading, speed
        steering = self._driver.steering_control(self.route[lane])

        # Longitudinal: IDM behind the nearest vehicle on the path ahead (or the junction entry).
        others = rows[1:][rows[1:, 0] > 0.5]
        gap, lead_speed = math.inf, 0.0
        for other in others:
            found = self._on_route(other[1:3], lane)
            if found is not None and found[0] > coordinate and found[0] - coordinate < gap:
                gap = found[0] - coordinate
                lane_heading = self.lanes[found[1]].heading_at(found[0] - self.offsets[found[1]])
                lead_speed = other[3] * math.cos(lane_heading) + other[4] * math.sin(lane_heading)
        to_entry = self.stop_position - coordinate
        can_stop = speed**2 <= 2 * ACCELERATION_RANGE * (to_entry + COMMIT_DISTANCE)
        if can_stop and self._must_yield(coordinate, speed, others):
            gap, lead_speed = min(gap, to_entry - STOP_MARGIN + IDM_JAM_DISTANCE), 0.0
        # Stop at zero speed rather than reverse.
        acceleration = max(
            self._idm(speed, gap, lead_speed), -speed * self.config["policy_frequency"]
        )
        return (
            float(np.clip(acceleration / ACCELERATION_RANGE, -1.0, 1.0)),
            float(np.clip(steering / STEERING_RANGE, -1.0, 1.0)),
        )

    def _must_yield(self, coordinate: float, speed: float, others: np.ndarray) -> bool:
        """Whether a vehicle's box meets the ego's (:data:`CONFLICT_BOX`) while the ego crosses."""
        if len(others) == 0:
            return False
        t = self.times
        speed = max(speed, 0.0)
        ramp = max(self.target_speed - speed, 0.0) / self.acceleration
        accelerating = np.minimum(t, ramp)
        travelled = speed * accelerating + 0.5 * self.acceleration * accelerating**2
        travelled += max(speed, self.target_speed) * np.maximum(t - ramp, 0.0)
        ego_coordinates = coordinate + travelled
        in_junction = ego_coordinates >= self.stop_position
        if not in_junction.any():
            return False
        ego_poses = [self._route_pose(c) for c in ego_coordinates[in_junction]]
        ego_length, ego_width = CONFLICT_BOX
        for other in others:
            other_heading = math.atan2(other[6], other[5])
            if self._travels_along_route(other[1:3], other_heading):
                continue  # the IDM follows it, or it follows the ego (IDM traffic brakes)
            predicted = other[1:3] + np.outer(t[in_junction], other[3:5])
            for (ego_position, ego_heading), position in zip(ego_poses, predicted, strict=True):
                if np.linalg.norm(position - ego_position) > ego_length:
                    continue
                if highway_utils.rotated_rectangles_intersect(
                    (ego_position, ego_length, ego_width, ego_heading),
                    (position, ego_length, ego_width, other_heading),
                ):
                    return True
        return False

    def _idm(self, speed: float, gap: float, lead_speed: float) -> float:
        """IDM acceleration [m/s²] at ``speed`` behind a vehicle ``gap`` m ahead (centres)."""
        free = 1.0 - (max(speed, 0.0) / self.target_speed) ** IDM_EXPONENT
        if not math.isfinite(gap):
            return self.acceleration * free
        desired = (
            IDM_JAM_DISTANCE
            + speed * IDM_TIME_GAP
            + speed * (speed - lead_speed) / (2 * math.sqrt(self.acceleration * IDM_DECELERATION))
        )
        return self.acceleration * (free - (max(desired, 0.0) / max(gap, 1e-2)) ** 2)
