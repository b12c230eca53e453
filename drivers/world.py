"""The simulated lab: one world, one clock, read by every simulator.

The world holds the rotary stage's mechanical axis (a motion model driven by
the stage simulator's firmware), the as-built target on the stage, the camera
on its tracked support with a hidden ``T_support_cam``, the calibration marker
field, and the mocap's world frame. The stage, mocap and camera simulators all
read the same world at the same clock, so a simulated session is consistent end
to end and its ground truth is known. Only tests and the simulation report read
the hidden truths (:meth:`SimWorld.truths`); algorithms and processing never do.

Frames (all metres / radians):

* ``world``   mocap frame, z up.
* ``stage``   fixed base of the rotary stage, z along the rotation axis.
* ``platter`` the turning part: ``T_stage_platter = rot_z(angle)``.
* ``target``  tracked body frame of the target: ``T_platter_target`` fixed, with
  the target's long axis tilted ``axis_tilt_deg`` from the rotation axis.
* ``support`` the camera's tracked support frame; ``cam`` its optical frame,
  ``T_support_cam`` hidden.

Reference geometry (Chiodini et al., Sec. III): target 1630 mm from the camera,
rotation axis tilted 30 deg from the CubeSat's long side, 1.5 deg/s.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rigcore import geometry as g
from rigcore.optics import CameraModel, zed_hd1080_nominal
from rigcore.viewplan import calibration_views, view_camera_pose

Array = NDArray[np.float64]


# =========================================================================== clock


class SimClock:
    """The simulated world's clock: runs ``time_scale`` times faster than the host's monotonic clock.

    Every simulator and, in a simulated rig, every driver uses :meth:`now` as its
    host clock, so an accelerated sweep stays consistent. ``sleep(dt)`` sleeps
    ``dt`` simulated seconds (``dt / time_scale`` real seconds).
    """

    def __init__(self, time_scale: float = 1.0, start_s: float = 0.0,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.time_scale = float(time_scale)
        self._mono = monotonic
        self._t0_real = monotonic()
        self._t0_sim = float(start_s)

    def now(self) -> float:
        """Simulated seconds."""
        return self._t0_sim + (self._mono() - self._t0_real) * self.time_scale

    def sleep(self, dt_s: float) -> None:
        """Sleep ``dt_s`` simulated seconds."""
        if dt_s > 0:
            time.sleep(dt_s / self.time_scale)

    def real_seconds(self, dt_sim_s: float) -> float:
        """Real seconds that ``dt_sim_s`` simulated seconds take."""
        return dt_sim_s / self.time_scale


class ManualClock:
    """A clock that only moves when told to (for deterministic tests)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self.t = float(start_s)
        self.time_scale = 1.0
        self._lock = threading.Lock()

    def now(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        with self._lock:
            self.t += dt_s

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            self.advance(dt_s)
        else:
            time.sleep(0)

    def real_seconds(self, dt_sim_s: float) -> float:
        return 0.0


# =========================================================================== stage axis


@dataclass
class _Segment:
    t0: float  # start time, s
    p0: float  # position at t0, rad
    v0: float  # velocity at t0, rad/s
    a: float  # constant acceleration, rad/s^2
    t1: float  # end time (inf for the last one)


class StageAxis:
    """Motion model of a rotary stage axis: trapezoidal profiles on the world clock.

    Positions in radians (continuous, not wrapped), velocities in rad/s. A new
    command re-plans from the present state. An absolute move started while
    turning first decelerates to rest (as simple controllers do), then runs a
    trapezoid. ``limits_rad`` (None for a continuous rotation stage) stops the
    axis at the limit and raises the limit flag.
    """

    def __init__(self, clock: SimClock | ManualClock, *, max_velocity_rad_s: float = math.radians(10),
                 acceleration_rad_s2: float = math.radians(10), initial_rad: float = 0.0,
                 homed: bool = False, limits_rad: tuple[float, float] | None = None,
                 home_velocity_rad_s: float = math.radians(10)) -> None:
        self.clock = clock
        self.max_velocity = float(max_velocity_rad_s)
        self.acceleration = float(acceleration_rad_s2)
        self.home_velocity = float(home_velocity_rad_s)
        self.limits = limits_rad
        self._lock = threading.RLock()
        self._segments: list[_Segment] = [_Segment(clock.now(), float(initial_rad), 0.0, 0.0, math.inf)]
        self._homed = homed
        self._homing_done_at: float | None = None
        self._home_offset = 0.0
        self.limit_hit: str | None = None
        self.enabled = True
        self.stalled = False  # a fault: the axis does not move whatever it is told

    # ---------------------------------------------------------------- evaluation
    def _state_at(self, t: float) -> tuple[float, float, float]:
        segs = self._segments
        s = segs[-1]
        for seg in segs:
            if t < seg.t1:
                s = seg
                break
        dt = max(0.0, t - s.t0)
        p = s.p0 + s.v0 * dt + 0.5 * s.a * dt * dt
        v = s.v0 + s.a * dt
        return p, v, s.a

    def _finish_homing(self, t: float) -> None:
        if self._homing_done_at is not None and t >= self._homing_done_at:
            # the home switch zeroes the position counter
            p, _, _ = self._state_at(self._homing_done_at)
            self._home_offset += p
            self._segments = [_Segment(self._homing_done_at, 0.0, 0.0, 0.0, math.inf)]
            self._homed = True
            self._homing_done_at = None

    def _check_limits(self, t: float) -> None:
        if self.limits is None:
            return
        lo, hi = self.limits
        p, v, _ = self._state_at(t)
        if p < lo or p > hi:
            # find the crossing time by bisection, stop there immediately
            a_t, b_t = self._segments[0].t0, t
            bound = lo if p < lo else hi
            for _ in range(60):
                m = 0.5 * (a_t + b_t)
                pm, _, _ = self._state_at(m)
                if (pm < lo) if p < lo else (pm > hi):
                    b_t = m
                else:
                    a_t = m
            self._segments = [_Segment(b_t, bound, 0.0, 0.0, math.inf)]
            self.limit_hit = "low" if p < lo else "high"

    def state(self, t: float | None = None) -> tuple[float, float]:
        """(position_rad, velocity_rad_s) at world time ``t`` (default: now)."""
        with self._lock:
            t = self.clock.now() if t is None else t
            self._finish_homing(t)
            self._check_limits(t)
            p, v, _ = self._state_at(t)
            return p, v

    def mechanical_angle_rad(self, t: float | None = None) -> float:
        """Physical angle of the platter (independent of homing), rad."""
        with self._lock:
            p, _ = self.state(t)
            return p + self._home_offset

    def is_moving(self, t: float | None = None) -> bool:
        with self._lock:
            t = self.clock.now() if t is None else t
            p, v = self.state(t)
            last = self._segments[-1]
            return abs(v) > 1e-12 or t < last.t0 or self._homing_done_at is not None

    @property
    def homed(self) -> bool:
        with self._lock:
            self._finish_homing(self.clock.now())
            return self._homed

    @property
    def homing(self) -> bool:
        with self._lock:
            self._finish_homing(self.clock.now())
            return self._homing_done_at is not None

    def motion_end_time(self) -> float:
        """World time at which the present plan comes to rest (inf for a velocity move)."""
        with self._lock:
            last = self._segments[-1]
            return last.t0 if last.v0 == 0 and last.a == 0 else math.inf

    # ---------------------------------------------------------------- planning
    def _replan(self, t: float, segments: list[_Segment]) -> None:
        if self.stalled:
            p, _, _ = self._state_at(t)
            self._segments = [_Segment(t, p, 0.0, 0.0, math.inf)]
            return
        self._segments = segments
        self.limit_hit = None

    def _stop_segments(self, t: float, p: float, v: float) -> tuple[list[_Segment], float, float]:
        if abs(v) < 1e-15:
            return [], t, p
        a = -math.copysign(self.acceleration, v)
        dt = abs(v) / self.acceleration
        p1 = p + v * dt + 0.5 * a * dt * dt
        return [_Segment(t, p, v, a, t + dt)], t + dt, p1

    def _trapezoid(self, t: float, p: float, target: float, vmax: float) -> list[_Segment]:
        d = target - p
        s = 1.0 if d >= 0 else -1.0
        d = abs(d)
        a = self.acceleration
        if d < 1e-15:
            return [_Segment(t, target, 0.0, 0.0, math.inf)]
        if d <= vmax * vmax / a:
            vp = math.sqrt(d * a)
            ta = vp / a
            return [
                _Segment(t, p, 0.0, s * a, t + ta),
                _Segment(t + ta, p + s * 0.5 * a * ta * ta, s * vp, -s * a, t + 2 * ta),
                _Segment(t + 2 * ta, target, 0.0, 0.0, math.inf),
            ]
        ta = vmax / a
        da = 0.5 * a * ta * ta
        tc = (d - 2 * da) / vmax
        return [
            _Segment(t, p, 0.0, s * a, t + ta),
            _Segment(t + ta, p + s * da, s * vmax, 0.0, t + ta + tc),
            _Segment(t + ta + tc, p + s * (da + vmax * tc), s * vmax, -s * a, t + 2 * ta + tc),
            _Segment(t + 2 * ta + tc, target, 0.0, 0.0, math.inf),
        ]

    def move_to(self, target_rad: float, velocity_rad_s: float | None = None) -> float:
        """Start an absolute move; returns the world time it will end."""
        with self._lock:
            t = self.clock.now()
            p, v = self.state(t)
            vmax = abs(velocity_rad_s) if velocity_rad_s else self.max_velocity
            stop, t1, p1 = self._stop_segments(t, p, v)
            self._replan(t, stop + self._trapezoid(t1, p1, float(target_rad), vmax))
            return self.motion_end_time()

    def move_by(self, delta_rad: float, velocity_rad_s: float | None = None) -> float:
        """Start a relative move; returns the world time it will end."""
        with self._lock:
            p, _ = self.state()
            return self.move_to(p + delta_rad, velocity_rad_s)

    def move_velocity(self, velocity_rad_s: float) -> None:
        """Accelerate to a constant signed velocity and keep turning."""
        with self._lock:
            t = self.clock.now()
            p, v = self.state(t)
            vt = float(np.clip(velocity_rad_s, -self.max_velocity, self.max_velocity))
            dv = vt - v
            segs = []
            if abs(dv) > 1e-15:
                a = math.copysign(self.acceleration, dv)
                dt = abs(dv) / self.acceleration
                segs.append(_Segment(t, p, v, a, t + dt))
                t, p, v = t + dt, p + v * dt + 0.5 * a * dt * dt, vt
            segs.append(_Segment(t, p, v, 0.0, math.inf))
            self._replan(t, segs)

    def stop(self, immediate: bool = False) -> float:
        """Stop (profiled deceleration, or at once); returns the world time of rest."""
        with self._lock:
            t = self.clock.now()
            p, v = self.state(t)
            self._homing_done_at = None
            if immediate:
                self._segments = [_Segment(t, p, 0.0, 0.0, math.inf)]
                return t
            stop, t1, p1 = self._stop_segments(t, p, v)
            self._segments = stop + [_Segment(t1, p1, 0.0, 0.0, math.inf)]
            return t1

    def home(self) -> float:
        """Start homing: turn to the mechanical home (mechanical angle 0 mod 2 pi); returns end time."""
        with self._lock:
            t = self.clock.now()
            mech = self.mechanical_angle_rad(t)
            p, _ = self.state(t)
            # home switch reached turning in the positive direction
            to_go = (-mech) % (2 * math.pi)
            stop, t1, p1 = self._stop_segments(t, p, self._state_at(t)[1])
            segs = stop + self._trapezoid(t1, p1, p1 + to_go, self.home_velocity)
            self._replan(t, segs)
            self._homing_done_at = self.motion_end_time()
            self._homed = False
            return self._homing_done_at


# =========================================================================== world


@dataclass
class WorldGeometry:
    """Fixed transforms of the simulated lab (metres)."""

    T_world_stage: Array
    T_platter_target: Array
    T_world_support: Array
    T_support_cam: Array
    marker_field_world: Array  # (M, 3) calibration marker centres, world frame
    marker_radius_m: float = 0.007


def reference_geometry(
    target_distance_m: float = 1.63,
    axis_tilt_rad: float = math.radians(30.0),
    camera_height_m: float = 0.0,
    rng: np.random.Generator | int | None = 0,
    *,
    camera_elevation_rad: float = 0.0,
) -> WorldGeometry:
    """The reference set-up (Chiodini et al., Sec. III) with seeded small imperfections.

    The stage stands at the world origin with a vertical axis; the target's
    centre sits 0.25 m above the platter, its long axis tilted from the rotation
    axis; the camera looks at the target centre from ``target_distance_m`` along
    world -y, raised by ``camera_elevation_rad`` (the eye on the sphere of that
    radius, looking down; 0: horizontal) and then by ``camera_height_m``.
    ``T_support_cam`` is a plausible bracket offset (a few cm, a degree or two)
    drawn from ``rng``: hidden from processing.
    """
    r = np.random.default_rng(rng)
    T_world_stage = g.make_transform(np.eye(3), [0.0, 0.0, 0.8])
    centre_height = 0.25
    T_platter_target = g.compose(
        g.translation([0.0, 0.0, centre_height]),
        g.rot_y(axis_tilt_rad),
        g.rot_z(math.radians(15.0)),
    )
    target_w = g.transform_points(T_world_stage, [0.0, 0.0, centre_height])
    d, el = float(target_distance_m), float(camera_elevation_rad)
    eye = target_w + np.array([0.0, -d * math.cos(el), d * math.sin(el) + camera_height_m])
    T_cam_world = g.look_at(eye, target_w, up_w=(0.0, 0.0, 1.0))
    # the bracket: camera optical centre a few cm in front of/below the support origin
    T_support_cam = g.compose(
        g.translation(r.normal(0, 1, 3) * [0.02, 0.02, 0.02] + [0.0, 0.05, -0.03]),
        g.from_rotvec(np.radians(r.normal(0, 1.0, 3))),
    )
    T_world_cam = g.invert(T_cam_world)
    T_world_support = T_world_cam @ g.invert(T_support_cam)
    # calibration marker field: 12 markers on staggered posts in the scene centre
    # (not coplanar), seeded; roughly where the target stands, spread over ~0.8 x 0.5 m
    k = 12
    xs = r.uniform(-0.4, 0.4, k)
    ys = r.uniform(-0.25, 0.25, k)
    zs = r.uniform(-0.25, 0.25, k)
    markers = target_w + np.column_stack([xs, ys, zs])
    return WorldGeometry(T_world_stage, T_platter_target, T_world_support, T_support_cam, markers)


@dataclass
class RenderRecord:
    """The exact state behind one rendered frame (for tests and the simulation report)."""

    frame_counter: int
    exposure_mid_s: float
    stage_angle_rad: float
    T_cam_model: Array
    T_world_support: Array
    T_world_target: Array


@dataclass
class SimWorld:
    """The simulated lab (see the module docstring).

    Attributes
    ----------
    clock : the one clock of the world (simulated seconds).
    stage : the rotary stage's axis, driven by the stage simulator.
    camera : the camera's TRUE intrinsics (the session records the factory ones).
    geometry : fixed transforms, including the hidden ``T_support_cam``.
    target_nominal, target_as_built : TargetModel (``rigcore.target``); the
        simulator renders the as-built one, the algorithms use the nominal one.
    """

    clock: SimClock | ManualClock
    stage: StageAxis
    camera: CameraModel
    geometry: WorldGeometry
    target_nominal: object = None
    target_as_built: object = None
    seed: int = 0
    support_schedule: list[tuple[float, Array]] = field(default_factory=list)
    renders: list[RenderRecord] = field(default_factory=list)
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)

    # ---------------------------------------------------------------- factory
    @classmethod
    def create(
        cls,
        *,
        time_scale: float = 1.0,
        seed: int = 0,
        target: str = "cubesat_2u",
        target_distance_m: float = 1.63,
        axis_tilt_rad: float = math.radians(30.0),
        camera_height_m: float = 0.0,
        camera_elevation_rad: float = 0.0,
        camera: CameraModel | None = None,
        clock: SimClock | ManualClock | None = None,
        stage_max_velocity_rad_s: float = math.radians(10.0),
        stage_acceleration_rad_s2: float = math.radians(10.0),
        stage_homed: bool = False,
    ) -> SimWorld:
        """A world in the reference geometry, seeded."""
        from rigcore.target import as_built, load_target  # base layer; imported lazily

        rng = np.random.default_rng(seed)
        clock = clock or SimClock(time_scale)
        stage = StageAxis(
            clock,
            max_velocity_rad_s=stage_max_velocity_rad_s,
            acceleration_rad_s2=stage_acceleration_rad_s2,
            initial_rad=float(rng.uniform(0, 2 * math.pi)) if not stage_homed else 0.0,
            homed=stage_homed,
        )
        geom = reference_geometry(target_distance_m, axis_tilt_rad, camera_height_m, rng,
                                  camera_elevation_rad=camera_elevation_rad)
        nominal = load_target(target)
        built = as_built(nominal, rng)
        cam = camera or zed_hd1080_nominal()
        return cls(clock, stage, cam, geom, nominal, built, seed)

    @classmethod
    def from_config(cls, cfg, clock: SimClock | ManualClock | None = None) -> SimWorld:
        """A world from a :class:`rigcore.config.RigConfig` (its ``simulation`` section)."""
        s = cfg.simulation
        a = cfg.acquisition
        return cls.create(
            time_scale=s.time_scale,
            seed=s.seed,
            target=cfg.target,
            target_distance_m=s.target_distance_mm / 1000.0,
            axis_tilt_rad=math.radians(s.axis_tilt_deg),
            camera_height_m=s.camera_height_mm / 1000.0,
            camera_elevation_rad=math.radians(s.camera_elevation_deg),
            clock=clock,
            stage_acceleration_rad_s2=math.radians(a.acceleration_deg_s2),
            stage_homed=getattr(s, "stage_homed", False),
        )

    # ---------------------------------------------------------------- poses at time t
    def stage_angle_rad(self, t: float | None = None) -> float:
        """Mechanical platter angle at world time ``t``, rad."""
        return self.stage.mechanical_angle_rad(t)

    def T_world_target(self, t: float | None = None) -> Array:
        """Pose of the target's tracked body frame in the world at time ``t``."""
        ang = self.stage_angle_rad(t)
        G = self.geometry
        return G.T_world_stage @ g.rot_z(ang) @ G.T_platter_target

    def T_world_support(self, t: float | None = None) -> Array:
        """Pose of the camera support in the world (moved only by calibration plans)."""
        with self._lock:
            t = self.clock.now() if t is None else t
            T = self.geometry.T_world_support
            for t_k, T_k in self.support_schedule:
                if t_k <= t:
                    T = T_k
            return T

    def T_world_cam(self, t: float | None = None) -> Array:
        return self.T_world_support(t) @ self.geometry.T_support_cam

    def T_cam_model(self, t: float | None = None) -> Array:
        """The exact pose of the (nominal) model frame in the camera frame at time ``t``."""
        T_target_model = np.asarray(getattr(self.target_nominal, "T_target_model", np.eye(4)))
        return g.invert(self.T_world_cam(t)) @ self.T_world_target(t) @ T_target_model

    def move_support(self, T_world_support: Array, at_s: float | None = None) -> None:
        """Place the camera support (calibration plans move it between images)."""
        with self._lock:
            t = self.clock.now() if at_s is None else at_s
            self.support_schedule.append((t, np.asarray(T_world_support, dtype=float)))

    def calibration_support_poses(self, n: int, rng: np.random.Generator | int | None = None) -> list[Array]:
        """``n`` support poses of the calibration plan (:func:`rigcore.viewplan.calibration_views`).

        The views put the marker field in the middle, the corners and at the edges of
        the image, at 0.7 to 1.3 times the nominal distance, seen from up to 30 deg
        aside and rolled up to 90 deg, scattered (jitter 0.5, seeded) as an operator
        would place them: a set in which the camera model's errors are observable.
        """
        r = np.random.default_rng(self.seed + 1 if rng is None else rng)
        G = self.geometry
        T_world_cam0 = G.T_world_support @ G.T_support_cam
        cam = self.camera
        T_cam_support = g.invert(G.T_support_cam)
        return [view_camera_pose(v, T_world_cam0, G.marker_field_world, cam) @ T_cam_support
                for v in calibration_views(n, r, jitter=0.5)]

    # ---------------------------------------------------------------- truths
    def record_render(self, rec: RenderRecord) -> None:
        with self._lock:
            self.renders.append(rec)

    def render_record(self, frame_counter: int) -> RenderRecord | None:
        with self._lock:
            for rec in reversed(self.renders):
                if rec.frame_counter == frame_counter:
                    return rec
        return None

    def truths(self) -> dict:
        """The hidden truths of the world, as plain data (for tests and simulation reports)."""
        G = self.geometry
        return {
            "T_support_cam": G.T_support_cam.tolist(),
            "T_world_stage": G.T_world_stage.tolist(),
            "T_platter_target": G.T_platter_target.tolist(),
            "camera_true": self.camera.to_dict(),
            "marker_field_world_m": G.marker_field_world.tolist(),
            "seed": self.seed,
        }


def calibration_truth(seed: int, n_images: int, n_markers: int | None = None,
                      ) -> tuple[CameraModel, list[Array], Array, Array]:
    """The truths of a calibration session in the seeded reference world: (the nominal ZED
    camera, ``n_images`` support poses ``T_world_support`` from
    :meth:`SimWorld.calibration_support_poses`, the hidden ``T_support_cam``, the first
    ``n_markers`` markers of the lab's field in the world frame, metres), for
    :func:`calibration.synthetic.simulate_calibration` (the benchmark's and the tests' rigs)."""
    cam = zed_hd1080_nominal()
    geo = reference_geometry(rng=seed)
    clock = ManualClock()
    world = SimWorld(clock, StageAxis(clock), cam, geo, seed=seed)
    markers = geo.marker_field_world if n_markers is None else geo.marker_field_world[:n_markers]
    return cam, world.calibration_support_poses(n_images), geo.T_support_cam, markers
