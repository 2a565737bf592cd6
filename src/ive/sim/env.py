"""`TabletopEnv`: the VIMA-like PyBullet tabletop that implements `ive.world.Robot` for the agent.

The robot is a **floating suction end-effector** (no arm model): a pick-place primitive finds the
topmost body under the pick point (a vertical ray, as if the cup descended until contact), attaches
it with a fixed constraint, lifts it with physics running (objects on top of it ride along or slide
off), carries it over the place point (a teleport, see below), descends with physics until it
touches something, releases, and lets the scene settle. Stacking and toppling therefore happen by
physics. The env also provides ground truth for evaluation only (`object_poses`, `contacts`,
`evaluation_graph`); the agent must see only `observe()` and `objects`.

Speed settings (`PhysicsConfig`) and what they trade (the figures are in BENCHMARKS.md, from
`benchmarks/bench_sim.py` and `benchmarks/bench_carry.py`):

- 240 Hz steps with 20 solver iterations (PyBullet's default is 50): objects woken after a primitive
  drift a fraction of a millimetre in the next second, a tower of five blocks stands. Chaotic outcomes
  (a drop onto an edge) differ between settings, as they would between runs of a real robot.
- No arm, and no physics while the held object travels through free space: it is teleported from
  the lift height to just above the highest surface under the place point (objects resting on it
  travel rigidly with it), so nothing can be swept aside in transit. Physics runs only while lifting
  (0.06 m), descending (from 1.5 cm above the support) and settling.
- Settling runs at least 12 steps (50 ms), then stops as soon as every object is slower than 3 mm/s
  and 0.03 rad/s (checked every 4 steps), at most 1.5 s of simulated time; then every object is put
  to sleep (Bullet skips sleeping bodies until an active one touches them), so a step costs only what
  the moving objects cost. A body creeping slower than that is frozen where a full simulation would
  let it creep on (`benchmarks/bench_sim.py` measures how far objects still move); one still moving
  after 1.5 s (a disk rolling on its rim) is reported where it is and moves on during the next primitive.
- Reset rebuilds the world with `resetSimulation` (history-free, so a seed always gives the same
  scene bit for bit) from cached mesh files; objects start resting on the table, so no settling.
- Cameras use the TinyRenderer (CPU, headless) without shadows, and draw the table analytically
  (`ive.sim.camera`) rather than rasterising a table-sized box, which cost more than the objects.

Exact state (`save_state` / `restore_state`, what makes a resumed run equal an uninterrupted one): the
state is the layout seed of the last reset and every command since (pick-places, hand placements,
restored poses), and restoring it re-runs them on a fresh reset. PyBullet's own snapshots do not
suffice: after `restoreState` (in memory or from a `saveBullet` file) positions and velocities are
identical, yet the next primitive differs slightly and the ones after it diverge entirely, because the
order of the contact manifolds (which orders the solver's rows) and the bodies' sleep timers are not
part of a snapshot. Re-running from a reset reproduces them bit for bit; the state carries every
object's pose and velocity as saved, and `restore_state` checks them.
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ive.scene.graph import SceneGraph
from ive.world import (
    BACKGROUND_ID,
    DEFAULT_WORKSPACE,
    CameraView,
    Observation,
    PickPlaceResult,
    Workspace,
    as_quaternion,
    as_xyz,
    check_image_size,
)

from ._bullet import pybullet as p
from .bodies import ShapeCache, create_object, create_table, set_asleep
from .camera import CameraConfig, CameraModel, front_camera, resized, top_camera
from .oracle import (
    CONTACT_TOLERANCE,
    DEFAULT_ORACLE,
    TABLE,
    Contact,
    ObjectPose,
    Oracle,
    evaluation_graph,
    oracle_named,
)
from .scene import ObjectSpec, PlacedObject, SceneError, choose_objects, place_objects, preset_objects
from .shapes import shape_geometry

COLLISION_MARGIN = 0.001
"""PyBullet's margin around convex-hull shapes: resting objects float this far (m) above their support."""

HOLD_FORCE = 50.0
"""Strength (N) of the suction's fixed constraint."""

REACH_MARGIN = 0.25
"""The suction reaches this far (m) beyond the workspace bounds, so objects can be put off the table."""

STATE_FORMAT = "ive.sim.TabletopEnv/1"
"""What `TabletopEnv.save_state` writes: zlib-compressed JSON naming this format."""

MAX_COMMANDS = 10_000
"""Commands kept since the last reset for `save_state`; past this many (an episode of more interactions,
or a caller restoring poses again and again) the env keeps none and has no exact state until its next
reset (about 60 bytes each: at most a few hundred kB)."""


class StateError(SceneError):
    """A saved state that is not this env's, or that re-running did not reproduce exactly."""


@dataclass(frozen=True)
class PhysicsConfig:
    """Physics and primitive settings; the defaults reach the speed targets (see the module docstring).

    `carry` is how the held object travels from the pick to the place point: ``teleport`` (the
    default, see the module docstring) or ``swept``: with physics running, up to `travel_height`
    above the table (VimaBench's primitive travels 0.32 m up), across at `travel_speed` m/s while
    turning, and down until contact, so objects resting on it ride by friction alone and anything in
    its way is pushed (what `benchmarks/bench_carry.py` measures the teleport against).
    """

    timestep: float = 1 / 240
    solver_iterations: int = 20
    gravity: float = -9.81
    lift_height: float = 0.06
    lift_speed: float = 0.6
    drop_clearance: float = 0.015
    descend_speed: float = 0.4
    max_descend: float = 0.3
    settle_linear: float = 0.003
    settle_angular: float = 0.03
    settle_check_every: int = 4
    min_settle_steps: int = 12
    max_settle_steps: int = 360
    moved_threshold: float = 0.01
    topple_threshold: float = math.radians(30)
    carry: str = "teleport"
    travel_height: float = 0.32
    travel_speed: float = 0.6

    def __post_init__(self) -> None:
        if self.carry not in ("teleport", "swept"):
            raise ValueError(f"carry must be 'teleport' or 'swept', got {self.carry!r}")


DEFAULT_PHYSICS = PhysicsConfig()


class PickPlaceError(ValueError):
    """A pick-place command the robot cannot execute (not finite, or out of reach)."""


@dataclass
class _Object:
    spec: ObjectSpec
    body: int
    vertices: np.ndarray = field(repr=False)


class TabletopEnv:
    """A VIMA-like tabletop with a floating suction gripper; implements `ive.world.Robot`.

    Args:
        preset: a named scene (``"vima5"``, ``"vima4"``); overrides `n_objects`, `shapes`, `colours`.
        n_objects: number of random objects (3-8) when no preset or `objects` is given.
        seed: seed of the first scene; `reset(seed)` picks another, `reset()` the next in sequence.
        shapes, colours: the names random scenes draw from (default: all of `SHAPES`, `COLOURS`).
        objects: an explicit object list instead of a random choice (placement is still seeded).
        image_size: (height, width) of both cameras (default VimaBench's 128 x 256).
        cameras: explicit camera configurations instead of the default top and front ones.
        physics: physics and primitive settings.
        oracle: the evaluation oracle (a name of `ive.sim.oracle.ORACLES`, or an `Oracle`).
        workspace: the tabletop region (VimaBench's bounds by default).

    Use: `observe()` for camera views, `pick_place(pick_xy, place_xy, rotation)` to act, and for
    evaluation only `evaluation_graph()`, `object_poses()` and `contacts()`. Call `close()` when done.
    """

    def __init__(
        self,
        preset: str | None = None,
        n_objects: int = 5,
        seed: int = 0,
        *,
        shapes: Sequence[str] | None = None,
        colours: Sequence[str] | None = None,
        objects: Sequence[ObjectSpec] | None = None,
        image_size: tuple[int, int] = (128, 256),
        cameras: Sequence[CameraConfig] | None = None,
        physics: PhysicsConfig = DEFAULT_PHYSICS,
        oracle: str | Oracle = DEFAULT_ORACLE,
        workspace: Workspace = DEFAULT_WORKSPACE,
    ) -> None:
        self._fixed_objects = tuple(objects) if objects is not None else (preset_objects(preset) if preset else None)
        if self._fixed_objects is not None and len({o.name for o in self._fixed_objects}) != len(self._fixed_objects):
            raise SceneError(f"object names must be unique, got {[o.name for o in self._fixed_objects]}")
        self._n_objects = n_objects
        self._shapes = tuple(shapes) if shapes is not None else None
        self._colours = tuple(colours) if colours is not None else None
        height, width = image_size
        configs = cameras if cameras is not None else (top_camera(height, width), front_camera(height, width))
        self._cameras = tuple(CameraModel.from_config(c, workspace) for c in configs)
        self._sized_cameras: dict[tuple[int, int], tuple[CameraModel, ...]] = {}  # render_views(size)'s
        self.physics = physics
        self.oracle = oracle_named(oracle)
        self.workspace = workspace
        self._client = p.connect(p.DIRECT)
        self._seeds = np.random.default_rng(seed)
        self._objects: list[_Object] = []
        self._commands: list[list[Any]] | None = []  # state-changing commands since the last reset (save_state)
        self._observation: Observation | None = None
        self.seed = seed
        self.reset(seed)

    # --- lifecycle ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> Observation:
        """Build a new scene from `seed` (or the next seed of this env's sequence); returns `observe()`."""
        if seed is None:
            seed = int(self._seeds.integers(2**31 - 1))
        self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        specs = self._fixed_objects or choose_objects(rng, self._n_objects, self._shapes, self._colours)
        placed = place_objects(rng, specs, self.workspace)
        self._build_world(placed)
        self._commands = []
        return self.observe()

    def close(self) -> None:
        if self._client >= 0 and p.isConnected(self._client):
            p.disconnect(self._client)
        self._client = -1

    def __enter__(self) -> TabletopEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _build_world(self, placed: Sequence[PlacedObject]) -> None:
        c = self._client
        p.resetSimulation(physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.physics.timestep,
            numSolverIterations=self.physics.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        p.setGravity(0, 0, self.physics.gravity, physicsClientId=c)
        ws = self.workspace
        self._table = create_table(c)
        cache = ShapeCache(c)
        self._objects = []
        for item in placed:
            geometry = shape_geometry(item.spec.shape)
            z = ws.table_z + COLLISION_MARGIN - float(geometry.vertices[:, 2].min())
            orientation = p.getQuaternionFromEuler((0, 0, item.yaw))
            body = create_object(cache, item.spec.shape, item.spec.colour, (item.x, item.y, z), orientation)
            self._objects.append(_Object(item.spec, body, geometry.vertices))
        lut = np.full(max(o.body for o in self._objects) + 2, BACKGROUND_ID, dtype=np.int32)
        for index, obj in enumerate(self._objects):
            lut[obj.body + 1] = index
        self._object_of_body = lut
        set_asleep(c, [o.body for o in self._objects], True)  # they start at rest
        self._observation = None

    def restore_poses(self, poses: Mapping[str, tuple[Sequence[float], Sequence[float]] | ObjectPose]) -> None:
        """Put the named objects at recorded poses, at rest, so a resumed run continues where it was left.

        Each value is (position xyz in m, orientation quaternion xyzw), or an `ObjectPose` as returned
        by `object_poses()`; objects not named keep their pose. Nothing is simulated, so the poses hold
        exactly; every object is left asleep with zero velocity, as after a settled primitive, and
        anything the poses leave interpenetrating or unsupported is resolved by the next `pick_place`.

        Raises:
            SceneError: for a name not in `objects` or a malformed pose (nothing is changed then).
        """
        index = self.object_ids
        checked: list[tuple[int, tuple[float, ...], tuple[float, ...]]] = []
        for name, pose in poses.items():
            if name not in index:
                raise SceneError(f"cannot restore unknown object {name!r}; the scene has {list(self.objects)}")
            try:
                position, orientation = (pose.position, pose.orientation) if isinstance(pose, ObjectPose) else pose
            except (TypeError, ValueError):
                raise SceneError(f"{name!r}: expected (position xyz, orientation xyzw), got {pose!r}") from None
            checked.append((index[name], _vector(name, "position", position, 3), _quaternion(name, orientation)))
        c = self._client
        names = self.objects
        self._log(["restore_poses", [[names[i], list(pos), list(orn)] for i, pos, orn in checked]])
        for i, position, orientation in checked:
            p.resetBasePositionAndOrientation(self._objects[i].body, position, orientation, physicsClientId=c)
        for obj in self._objects:
            p.resetBaseVelocity(obj.body, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        set_asleep(c, [o.body for o in self._objects], True)
        p.performCollisionDetection(physicsClientId=c)  # fresh contact points for the next primitive's riders
        self._observation = None

    # --- exact state ---------------------------------------------------------------------------

    def save_state(self) -> bytes:
        """The env's exact state as bytes (`STATE_FORMAT`): the layout seed, every command since the last
        reset, and every object's pose and velocity now (what `restore_state` checks).

        Costs a JSON encoding of the commands since the last reset (about 60 bytes each before
        compression), so it grows with the episode; see the module docstring for why this is not a
        PyBullet snapshot.

        Raises:
            StateError: more than `MAX_COMMANDS` commands since the last reset: no exact state is kept.
        """
        if self._commands is None:
            raise StateError(f"more than {MAX_COMMANDS:,} commands since the last reset: no exact state is kept")
        record = {
            "format": STATE_FORMAT,
            "seed": self.seed,
            "objects": list(self.objects),
            "commands": self._commands,
            "bodies": self._body_states(),
        }
        return zlib.compress(json.dumps(record, separators=(",", ":")).encode(), 6)

    def restore_state(self, state: bytes) -> None:
        """Put the env exactly where `save_state` found it: reset to the saved layout and re-run the saved
        commands (as long as the episode was when saved, in primitives), then check every object's pose and
        velocity against the saved ones, bit for bit.

        Raises:
            StateError: for bytes that are not a state of this env's objects, or when re-running did not
                reproduce the saved poses and velocities (another PyBullet build, say); the env is then
                where re-running left it.
        """
        try:
            record = json.loads(zlib.decompress(state))
            seed, commands, saved = int(record["seed"]), list(record["commands"]), record["bodies"]
            if record.get("format") != STATE_FORMAT:
                raise ValueError(f"format {record.get('format')!r}")
        except (zlib.error, ValueError, TypeError, KeyError) as error:
            raise StateError(f"not a saved state of a TabletopEnv ({STATE_FORMAT}): {error}") from None
        self.reset(seed)
        if list(record.get("objects", [])) != list(self.objects):
            raise StateError(f"the saved state is of the objects {record.get('objects')}, not {list(self.objects)}")
        for command in commands:
            self._rerun(command)
        now = self._body_states()
        if now != saved:
            off = max(abs(a - b) for x, y in zip(now, saved, strict=True) for a, b in zip(x, y, strict=True))
            raise StateError(
                f"re-running {len(commands)} commands did not reproduce the saved state (off by up to {off:.3g}): "
                "the simulation is not deterministic here"
            )

    def _log(self, command: list[Any]) -> None:
        if self._commands is not None:
            self._commands.append(command)
            if len(self._commands) > MAX_COMMANDS:
                self._commands = None

    def _rerun(self, command: Sequence[Any]) -> None:
        kind, *args = command
        if kind == "pick_place":
            self.pick_place(tuple(args[0]), tuple(args[1]), float(args[2]))
        elif kind == "hand_place":
            self.hand_place(str(args[0]), tuple(args[1]), float(args[2]))
        elif kind == "restore_poses":
            self.restore_poses({name: (position, orientation) for name, position, orientation in args[0]})
        else:
            raise StateError(f"the saved state holds an unknown command {kind!r}")

    def _body_states(self) -> list[list[float]]:
        """Every object's position, orientation, linear and angular velocity, as 13 floats."""
        c = self._client
        states = []
        for obj in self._objects:
            position, orientation = p.getBasePositionAndOrientation(obj.body, physicsClientId=c)
            linear, angular = p.getBaseVelocity(obj.body, physicsClientId=c)
            states.append([float(v) for v in (*position, *orientation, *linear, *angular)])
        return states

    # --- the Robot protocol ------------------------------------------------------------------

    @property
    def objects(self) -> tuple[str, ...]:
        """Names of the objects in the scene, in id order (id = index)."""
        return tuple(o.spec.name for o in self._objects)

    @property
    def object_ids(self) -> dict[str, int]:
        return {o.spec.name: i for i, o in enumerate(self._objects)}

    def observe(self) -> Observation:
        """Both camera views (RGB, metric depth, object-id segmentation); cached until the scene changes."""
        if self._observation is None:
            self._observation = Observation(views=self.render_views(), objects=self.object_ids)
        return self._observation

    def render_views(self, size: tuple[int, int] | None = None) -> dict[str, CameraView]:
        """Render every camera now (uncached), at its own image size or at `size` (height, width): the same
        cameras at another resolution (`ive.world.RendersViews`; what a model is shown with `--image-size`),
        the vertical view grown for an image narrower than the camera's own so the table still fits."""
        cameras = self._cameras if size is None else self._cameras_at(check_image_size(size))
        return {cam.config.name: cam.render(self._client, self._object_of_body) for cam in cameras}

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the first camera's images, those `observe()` gives."""
        config = self._cameras[0].config
        return (config.height, config.width)

    def _cameras_at(self, size: tuple[int, int]) -> tuple[CameraModel, ...]:
        if size not in self._sized_cameras:
            self._sized_cameras[size] = tuple(
                cam
                if (cam.config.height, cam.config.width) == size
                else CameraModel.from_config(resized(cam.config, *size), self.workspace)
                for cam in self._cameras
            )
        return self._sized_cameras[size]

    def pick_place(
        self, pick_xy: tuple[float, float], place_xy: tuple[float, float], rotation: float = 0.0
    ) -> PickPlaceResult:
        """Suction pick at `pick_xy`, place at `place_xy` turned by `rotation` rad about z; settle; report.

        Raises:
            PickPlaceError: if a point is not finite or beyond the robot's reach.
        """
        pick = self._checked_point("pick", pick_xy)
        place = self._checked_point("place", place_xy)
        if not math.isfinite(rotation):
            raise PickPlaceError(f"rotation must be a finite angle in radians, got {rotation!r}")
        self._log(["pick_place", list(pick), list(place), float(rotation)])
        index = self._topmost_object(pick)
        if index is None:
            return PickPlaceResult(None, pick, place, rotation=rotation)
        self._observation = None
        before = self._raw_poses()
        _Primitive(self, index).run(place, rotation, grip=pick)
        return self._report(index, pick, place, before, rotation)

    def hand_place(self, name: str, place_xy: tuple[float, float], rotation: float = 0.0) -> PickPlaceResult:
        """Move object `name` by hand, no robot: lift it (what rests on it rides along or slides off),
        carry it over `place_xy` turned by `rotation` rad, lower it until it touches, let go, settle.

        Unlike `pick_place`, any object can be taken, covered or not (a person's "moved by hand"
        baseline of the paper). Not part of the `Robot` protocol: a real robot cannot do it.

        Raises:
            SceneError: for an unknown object; PickPlaceError: for a point that is not finite or out of reach.
        """
        if name not in self.object_ids:
            raise SceneError(f"no object {name!r}; the scene has {list(self.objects)}")
        place = self._checked_point("place", place_xy)
        if not math.isfinite(rotation):
            raise PickPlaceError(f"rotation must be a finite angle in radians, got {rotation!r}")
        self._log(["hand_place", name, list(place), float(rotation)])
        index = self.object_ids[name]
        position = p.getBasePositionAndOrientation(self._objects[index].body, physicsClientId=self._client)[0]
        self._observation = None
        before = self._raw_poses()
        _Primitive(self, index).run(place, rotation)
        return self._report(index, (float(position[0]), float(position[1])), place, before, rotation)

    # --- ground truth (evaluation only) -----------------------------------------------------

    def object_poses(self) -> dict[str, ObjectPose]:
        """Ground-truth pose and axis-aligned extent of every object, by name (never show the agent)."""
        poses = {}
        for obj in self._objects:
            position, orientation = p.getBasePositionAndOrientation(obj.body, physicsClientId=self._client)
            rotation = np.reshape(p.getMatrixFromQuaternion(orientation), (3, 3))
            corners = obj.vertices @ rotation.T + position
            poses[obj.spec.name] = ObjectPose(
                as_xyz(position), as_quaternion(orientation), as_xyz(corners.min(axis=0)), as_xyz(corners.max(axis=0))
            )
        return poses

    def contacts(self) -> list[Contact]:
        """Pairs of objects (and object-table pairs) whose surfaces are within `CONTACT_TOLERANCE`."""
        found = []
        bodies = [(o.spec.name, o.body) for o in self._objects] + [(TABLE, self._table)]
        for i, (name_a, body_a) in enumerate(bodies):
            for name_b, body_b in bodies[i + 1 :]:
                points = p.getClosestPoints(body_a, body_b, CONTACT_TOLERANCE, physicsClientId=self._client)
                if points:
                    closest = min(points, key=lambda q: q[8])
                    found.append(Contact(name_a, name_b, tuple(closest[6]), tuple(closest[7])))
        return found

    def evaluation_graph(self, oracle: str | Oracle | None = None) -> SceneGraph:
        """The evaluation scene graph from ground truth under `oracle` (default: the env's; `ive.sim.oracle`);
        never show it to the agent."""
        return evaluation_graph(self.object_poses(), self.contacts(), oracle or self.oracle)

    # --- internals --------------------------------------------------------------------------

    def _checked_point(self, what: str, xy: Sequence[float]) -> tuple[float, float]:
        try:
            x, y = (float(v) for v in xy)
        except (TypeError, ValueError):
            raise PickPlaceError(f"{what} point must be two numbers (x, y), got {xy!r}") from None
        ws = self.workspace
        reach = (ws.x_min - REACH_MARGIN, ws.x_max + REACH_MARGIN, ws.y_min - REACH_MARGIN, ws.y_max + REACH_MARGIN)
        if not (math.isfinite(x) and math.isfinite(y)) or not (reach[0] <= x <= reach[1] and reach[2] <= y <= reach[3]):
            raise PickPlaceError(
                f"{what} point ({x}, {y}) is out of reach: x must be in [{reach[0]:.2f}, {reach[1]:.2f}], "
                f"y in [{reach[2]:.2f}, {reach[3]:.2f}]"
            )
        return (x, y)

    def _topmost_object(self, xy: tuple[float, float]) -> int | None:
        hit = p.rayTest((xy[0], xy[1], 1.0), (xy[0], xy[1], -0.01), physicsClientId=self._client)[0]
        body = hit[0]
        if body < 0 or body + 1 >= len(self._object_of_body):
            return None
        index = int(self._object_of_body[body + 1])
        return None if index == BACKGROUND_ID else index

    def _raw_poses(self) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        return [p.getBasePositionAndOrientation(o.body, physicsClientId=self._client) for o in self._objects]

    def _report(
        self, index: int, pick: tuple[float, float], place: tuple[float, float], before: list, rotation: float
    ) -> PickPlaceResult:
        after = self._raw_poses()
        names = self.objects
        moved, toppled, left = [], [], []
        for i, ((p0, q0), (p1, q1)) in enumerate(zip(before, after, strict=True)):
            if i != index and math.dist(p0, p1) > self.physics.moved_threshold:
                moved.append(names[i])
            if _tilt_change(q0, q1) > self.physics.topple_threshold:
                toppled.append(names[i])
            if not self.workspace.contains(p1[0], p1[1]) or p1[2] < self.workspace.table_z - 0.05:
                left.append(names[i])
        rest = as_xyz(after[index][0])
        return PickPlaceResult(names[index], pick, place, rest, tuple(left), tuple(toppled), tuple(moved), rotation)


def _vector(name: str, what: str, values: Any, size: int) -> tuple[float, ...]:
    try:
        vector = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        vector = ()
    if len(vector) != size or not all(math.isfinite(v) for v in vector):
        raise SceneError(f"{name!r}: {what} must be {size} finite numbers, got {values!r}")
    return vector


def _quaternion(name: str, values: object) -> tuple[float, ...]:
    """A unit quaternion (x, y, z, w) from `values`: normalised if rounding left it off unit length."""
    q = _vector(name, "orientation (quaternion x, y, z, w)", values, 4)
    norm = math.sqrt(sum(v * v for v in q))
    if norm < 1e-6:
        raise SceneError(f"{name!r}: orientation quaternion must not be zero, got {values!r}")
    return q if abs(norm - 1.0) < 1e-9 else tuple(v / norm for v in q)


def _tilt_change(q0: Sequence[float], q1: Sequence[float]) -> float:
    """Angle (rad) between an object's up axis before and after."""
    z0 = np.reshape(p.getMatrixFromQuaternion(q0), (3, 3))[:, 2]
    z1 = np.reshape(p.getMatrixFromQuaternion(q1), (3, 3))[:, 2]
    return float(math.acos(max(-1.0, min(1.0, float(np.dot(z0, z1))))))


class _Primitive:
    """One suction pick-place of object `index` in `env`: attach, lift, carry, descend, release, settle."""

    def __init__(self, env: TabletopEnv, index: int) -> None:
        self.env = env
        self.client = env._client
        self.cfg = env.physics
        self.body = env._objects[index].body
        self.others = [o.body for i, o in enumerate(env._objects) if i != index]

    def run(self, place: tuple[float, float], rotation: float, grip: tuple[float, float] | None = None) -> None:
        """Attach, lift, carry the grip point over `place` (the cup's point: the object keeps its offset from
        the cup, turned by `rotation`; `grip` None grips the object's centre), descend, release, settle."""
        position, orientation = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        self.grip_offset = (0.0, 0.0) if grip is None else (position[0] - grip[0], position[1] - grip[1])
        set_asleep(self.client, [self.body], False)
        constraint = p.createConstraint(
            self.body,
            -1,
            -1,
            -1,
            p.JOINT_FIXED,
            (0, 0, 0),
            (0, 0, 0),
            position,
            (0, 0, 0, 1),
            orientation,
            physicsClientId=self.client,
        )
        try:
            target = (position[0], position[1], position[2] + self.cfg.lift_height)
            self._move(constraint, position, target, orientation, self.cfg.lift_speed, stop_on_contact=False)
            if self.cfg.carry == "swept":
                start, orientation = self._sweep(constraint, place, rotation)
                end = (start[0], start[1], self.env.workspace.table_z - 0.05)
            else:
                start, orientation = self._carry(place, rotation)
                end = (start[0], start[1], start[2] - self.cfg.max_descend)
            self._hold(constraint, start, orientation)
            self._move(constraint, start, end, orientation, self.cfg.descend_speed, stop_on_contact=True)
        finally:
            p.removeConstraint(constraint, physicsClientId=self.client)
        self._settle()

    def _move(self, constraint: int, start, end, orientation, speed: float, stop_on_contact: bool) -> None:
        distance = math.dist(start, end)
        steps = max(1, math.ceil(distance / (speed * self.cfg.timestep)))
        riders = set(self._riders()) if stop_on_contact else set()
        for k in range(1, steps + 1):
            t = k / steps
            pivot = tuple(a + (b - a) * t for a, b in zip(start, end, strict=True))
            self._hold(constraint, pivot, orientation)
            p.stepSimulation(physicsClientId=self.client)
            if stop_on_contact and self._touches_support(riders):
                return

    def _hold(self, constraint: int, pivot, orientation) -> None:
        p.changeConstraint(
            constraint,
            jointChildPivot=pivot,
            jointChildFrameOrientation=orientation,
            maxForce=HOLD_FORCE,
            physicsClientId=self.client,
        )

    def _touches_support(self, riders: set[int]) -> bool:
        return any(point[2] not in riders for point in p.getContactPoints(bodyA=self.body, physicsClientId=self.client))

    def _riders(self) -> list[int]:
        """Objects resting on the held one (touching it, centre higher): they travel with it."""
        own_z = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)[0][2]
        riders = []
        for body in self.others:
            touching = p.getContactPoints(self.body, body, physicsClientId=self.client)
            if touching and p.getBasePositionAndOrientation(body, physicsClientId=self.client)[0][2] > own_z:
                riders.append(body)
        return riders

    def _carry(self, place: tuple[float, float], rotation: float):
        """Teleport the held object (and its riders) so the cup's point is over `place`, the object turned by
        `rotation` about it, just above the support."""
        c = self.client
        held_pos, held_orn = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        dx, dy = self.grip_offset
        cos, sin = math.cos(rotation), math.sin(rotation)
        place = (place[0] + cos * dx - sin * dy, place[1] + sin * dx + cos * dy)  # where the object's centre goes
        turn = p.getQuaternionFromEuler((0, 0, rotation))
        new_orn = p.multiplyTransforms((0, 0, 0), turn, (0, 0, 0), held_orn)[1]
        group = [self.body, *self._riders()]
        inverse = p.invertTransform(held_pos, held_orn)
        relative = [
            p.multiplyTransforms(*inverse, *p.getBasePositionAndOrientation(b, physicsClientId=c)) for b in group
        ]
        bottom, footprint = self._group_extent(group, relative, (place[0], place[1], 0.0), new_orn)
        support = self._support_height(footprint, set(group))
        origin = (place[0], place[1], support + self.cfg.drop_clearance - bottom)
        for body, (rel_pos, rel_orn) in zip(group, relative, strict=True):
            pos, orn = p.multiplyTransforms(origin, new_orn, rel_pos, rel_orn)
            p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=c)
            p.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        return origin, new_orn

    def _sweep(self, constraint: int, place: tuple[float, float], rotation: float):
        """Carry the held object with physics running: up to the travel height, across (turning), to just
        above `place` (the cup's point, offset as `_carry` keeps it); returns the pivot and orientation."""
        c = self.client
        held_pos, held_orn = p.getBasePositionAndOrientation(self.body, physicsClientId=c)
        dx, dy = self.grip_offset
        cos, sin = math.cos(rotation), math.sin(rotation)
        centre = (place[0] + cos * dx - sin * dy, place[1] + sin * dx + cos * dy)
        turn = p.getQuaternionFromEuler((0, 0, rotation))
        new_orn = p.multiplyTransforms((0, 0, 0), turn, (0, 0, 0), held_orn)[1]
        height = max(held_pos[2], self.env.workspace.table_z + self.cfg.travel_height)
        up = (held_pos[0], held_pos[1], height)
        self._move(constraint, held_pos, up, held_orn, self.cfg.lift_speed, stop_on_contact=False)
        over = (centre[0], centre[1], height)
        steps = max(1, math.ceil(math.dist(up, over) / (self.cfg.travel_speed * self.cfg.timestep)))
        for k in range(1, steps + 1):
            t = k / steps
            pivot = tuple(a + (b - a) * t for a, b in zip(up, over, strict=True))
            self._hold(constraint, pivot, p.getQuaternionSlerp(held_orn, new_orn, t))
            p.stepSimulation(physicsClientId=c)
        return over, new_orn

    def _group_extent(self, group, relative, origin, orientation):
        """Lowest z and xy box of the group if the held object's frame were at `origin` (z relative to it)."""
        by_body = {o.body: o.vertices for o in self.env._objects}
        corners = []
        for body, (rel_pos, rel_orn) in zip(group, relative, strict=True):
            pos, orn = p.multiplyTransforms(origin, orientation, rel_pos, rel_orn)
            rotation = np.reshape(p.getMatrixFromQuaternion(orn), (3, 3))
            corners.append(by_body[body] @ rotation.T + pos)
        points = np.concatenate(corners)
        lo, hi = points.min(axis=0), points.max(axis=0)
        return float(lo[2] - origin[2]), (lo[0], hi[0], lo[1], hi[1])

    def _support_height(self, footprint, exclude: set[int]) -> float:
        """Highest top of any other object whose extent overlaps `footprint` (the table if none)."""
        x0, x1, y0, y1 = footprint
        top = self.env.workspace.table_z
        poses = self.env.object_poses()
        for obj in self.env._objects:
            if obj.body in exclude:
                continue
            pose = poses[obj.spec.name]
            (ax, ay, _), (bx, by, bz) = pose.extent_min, pose.extent_max
            if ax <= x1 and bx >= x0 and ay <= y1 and by >= y0:
                top = max(top, bz)
        return top

    def _settle(self) -> None:
        cfg = self.cfg
        bodies = [o.body for o in self.env._objects]
        for step in range(1, cfg.max_settle_steps + 1):
            p.stepSimulation(physicsClientId=self.client)
            if step >= cfg.min_settle_steps and step % cfg.settle_check_every == 0 and self._still(bodies):
                set_asleep(self.client, bodies, True)
                return

    def _still(self, bodies: list[int]) -> bool:
        for body in bodies:
            linear, angular = p.getBaseVelocity(body, physicsClientId=self.client)
            if math.hypot(*linear) > self.cfg.settle_linear or math.hypot(*angular) > self.cfg.settle_angular:
                return False
        return True
