"""The scenario's world around the Go2, built with ``mujoco.MjSpec`` and compiled once.

* ``terrain_kind = "flat"``: the ground top is z = 0. ``"pegs"``: the ground lies far below
  (z = −0.5 m) and the pegs are the only supports.
* Ground: a plane when there are no patches. With patches the ground is tiled by boxes whose
  tops are all exactly at the ground height: the patches are cells of that tiling with their
  own friction, so a foot on a patch touches only the patch (no overlapping floor contact,
  no step at the edge). Terrain geoms have a higher ``priority`` than the feet, so the
  terrain's friction governs each contact (see ``go2.model``).
* Pegs: mocap bodies with one cylinder each, top at ``z``, reaching down to the ground; they
  wait ``PEG_HIDE_DEPTH`` below their place until :func:`set_pegs_visible` raises them.
* Payload: a body welded to the base (no joint, no collision) with the extra mass as a small
  solid sphere's inertia at ``payload_pos_m`` in the base frame; the controller's own model
  (``go2.model.build_robot``) does not know it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from go2.model import RobotConfig, add_floor, add_terrain_geom, robot_spec


class SceneError(ValueError):
    """Root exception of the scene builder: one-line message naming field, value, allowed."""


TERRAIN_KINDS = ("flat", "pegs")
#: Ground height per terrain kind [m].
GROUND_Z = {"flat": 0.0, "pegs": -0.5}
#: How far below its place a peg waits before it appears [m].
PEG_HIDE_DEPTH = 5.0
#: Half-extent of the tiled ground when there are patches [m]; half-thickness of its boxes [m].
GROUND_HALF_EXTENT = 50.0
GROUND_HALF_THICKNESS = 0.05
#: Payload modelled as a solid sphere of this radius for its inertia [m].
PAYLOAD_RADIUS = 0.05
#: Shortest peg allowed (top above the ground) [m].
PEG_MIN_HEIGHT = 0.002


@dataclass(frozen=True)
class PegSpec:
    """One peg: id, centre (x, y) [m], top height z [m, world], radius [m], appearance time [s]."""

    id: int
    x: float
    y: float
    z: float
    radius: float
    t_appear: float

    def __post_init__(self) -> None:
        for name in ("x", "y", "z", "t_appear"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise SceneError(f"peg {self.id} {name}: {v!r} is not allowed (finite)")
        if not (math.isfinite(self.radius) and self.radius > 0.0):
            raise SceneError(f"peg {self.id} radius: {self.radius!r} is not allowed (finite, > 0 m)")


@dataclass(frozen=True)
class PatchSpec:
    """A ground area x ∈ [x0, x1], y ∈ [y0, y1] [m] with its own sliding friction."""

    x: tuple[float, float]
    y: tuple[float, float]
    friction: float

    def __post_init__(self) -> None:
        for name in ("x", "y"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise SceneError(f"patch {name}: {(lo, hi)!r} is not allowed (finite, lo < hi)")
            if max(abs(lo), abs(hi)) >= GROUND_HALF_EXTENT:
                raise SceneError(
                    f"patch {name}: {(lo, hi)!r} is not allowed (inside ±{GROUND_HALF_EXTENT} m)"
                )
        if not (math.isfinite(self.friction) and self.friction >= 0.0):
            raise SceneError(f"patch friction: {self.friction!r} is not allowed (finite, >= 0)")


@dataclass(frozen=True)
class SceneSpec:
    """Everything the world needs: terrain, friction, patches, pegs, payload, robot parameters."""

    terrain_kind: str = "flat"
    friction: float = 0.8
    patches: tuple[PatchSpec, ...] = ()
    pegs: tuple[PegSpec, ...] = ()
    payload_kg: float = 0.0
    payload_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.08)
    robot: RobotConfig = field(default_factory=RobotConfig)

    def __post_init__(self) -> None:
        if self.terrain_kind not in TERRAIN_KINDS:
            raise SceneError(f"terrain_kind: {self.terrain_kind!r} is not one of {', '.join(TERRAIN_KINDS)}")
        if not (math.isfinite(self.friction) and self.friction >= 0.0):
            raise SceneError(f"friction: {self.friction!r} is not allowed (finite, >= 0)")
        if not (math.isfinite(self.payload_kg) and self.payload_kg >= 0.0):
            raise SceneError(f"payload_kg: {self.payload_kg!r} is not allowed (finite, >= 0 kg)")
        if len(self.payload_pos_m) != 3 or not all(math.isfinite(v) for v in self.payload_pos_m):
            raise SceneError(f"payload_pos_m: {self.payload_pos_m!r} is not allowed (3 finite values, m)")
        ids = [p.id for p in self.pegs]
        if len(set(ids)) != len(ids):
            raise SceneError(f"pegs id: {ids!r} is not allowed (unique ids)")
        z0 = GROUND_Z[self.terrain_kind]
        for p in self.pegs:
            if p.z < z0 + PEG_MIN_HEIGHT:
                raise SceneError(
                    f"peg {p.id} z: {p.z!r} is not allowed "
                    f"(>= {z0 + PEG_MIN_HEIGHT} m on {self.terrain_kind} terrain)"
                )

    @property
    def ground_z(self) -> float:
        """Top of the ground [m, world]."""
        return GROUND_Z[self.terrain_kind]


@dataclass(frozen=True)
class SceneHandles:
    """Ids into the compiled scene model (pegs in ``SceneSpec.pegs`` order)."""

    peg_ids: np.ndarray  # (n,) peg ids
    peg_mocap: np.ndarray  # (n,) mocap index of each peg
    peg_body: np.ndarray  # (n,) body id
    peg_geom: np.ndarray  # (n,) geom id
    peg_pos_visible: np.ndarray  # (n, 3) mocap position when in place [m, world]
    peg_pos_hidden: np.ndarray  # (n, 3) mocap position while waiting [m, world]
    ground_geoms: np.ndarray  # geom ids of the ground (plane or boxes, patches included)
    #: Per patch: geom ids of its boxes (empty if later patches cover it entirely).
    patch_geoms: tuple[np.ndarray, ...]
    payload_body: int  # -1 without payload


def _ground_cells(spec: SceneSpec) -> list[tuple[float, float, float, float, float, int]]:
    """Tile the ground into rectangles (x0, x1, y0, y1, friction, patch index or −1).

    Grid on every patch edge; a cell takes the last listed patch that covers it, else the
    ground's friction; equal neighbours along x merge into one box.
    """
    big = GROUND_HALF_EXTENT
    xs = sorted({-big, big, *(v for p in spec.patches for v in p.x)})
    ys = sorted({-big, big, *(v for p in spec.patches for v in p.y)})
    cells = []
    for j in range(len(ys) - 1):
        y0, y1 = ys[j], ys[j + 1]
        yc = 0.5 * (y0 + y1)
        run: list | None = None
        for i in range(len(xs) - 1):
            x0, x1 = xs[i], xs[i + 1]
            xc = 0.5 * (x0 + x1)
            owner = -1
            for k, p in enumerate(spec.patches):
                if p.x[0] <= xc <= p.x[1] and p.y[0] <= yc <= p.y[1]:
                    owner = k
            if run is not None and run[5] == owner:
                run[1] = x1
            else:
                if run is not None:
                    cells.append(tuple(run))
                mu = spec.patches[owner].friction if owner >= 0 else spec.friction
                run = [x0, x1, y0, y1, mu, owner]
        cells.append(tuple(run))
    return cells


def build_scene(spec: SceneSpec) -> tuple[mujoco.MjModel, SceneHandles]:
    """Compile the robot in its scenario world once; return the model and its handles."""
    ms = robot_spec(spec.robot)
    z0 = spec.ground_z

    patch_boxes: dict[int, list[str]] = {k: [] for k in range(len(spec.patches))}
    ground_names: list[str] = []
    if not spec.patches:
        add_floor(ms, z=z0, friction=spec.friction)
        ground_names.append("floor")
    else:
        for n, (x0, x1, y0, y1, mu, owner) in enumerate(_ground_cells(spec)):
            name = f"patch{owner}_{n}" if owner >= 0 else f"ground_{n}"
            g = add_terrain_geom(
                ms.worldbody,
                name,
                mujoco.mjtGeom.mjGEOM_BOX,
                mu,
                size=(0.5 * (x1 - x0), 0.5 * (y1 - y0), GROUND_HALF_THICKNESS),
                pos=(0.5 * (x0 + x1), 0.5 * (y0 + y1), z0 - GROUND_HALF_THICKNESS),
            )
            if owner >= 0:
                g.rgba = (0.4, 0.6, 0.9, 1.0)
                patch_boxes[owner].append(name)
            ground_names.append(name)

    vis, hid = [], []
    for p in spec.pegs:
        half = 0.5 * (p.z - z0)
        pos_vis = (p.x, p.y, p.z - half)
        pos_hid = (p.x, p.y, p.z - half - PEG_HIDE_DEPTH)
        body = ms.worldbody.add_body(name=f"peg{p.id}", pos=pos_hid, mocap=1)
        add_terrain_geom(
            body,
            f"peg{p.id}_geom",
            mujoco.mjtGeom.mjGEOM_CYLINDER,
            spec.friction,
            size=(p.radius, half, 0.0),
            rgba=(0.8, 0.5, 0.2, 1.0),
        )
        vis.append(pos_vis)
        hid.append(pos_hid)

    if spec.payload_kg > 0.0:
        base = ms.body("base")
        pay = base.add_body(name="payload", pos=tuple(float(v) for v in spec.payload_pos_m))
        pay.explicitinertial = 1
        pay.ipos = (0.0, 0.0, 0.0)  # the mass sits at the body origin (MjSpec otherwise repeats pos here)
        pay.iquat = (1.0, 0.0, 0.0, 0.0)
        pay.mass = spec.payload_kg
        i_sphere = 0.4 * spec.payload_kg * PAYLOAD_RADIUS**2
        pay.inertia = (i_sphere, i_sphere, i_sphere)
        g = pay.add_geom(name="payload_vis", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=(PAYLOAD_RADIUS, 0, 0))
        g.contype = 0
        g.conaffinity = 0
        g.rgba = (0.9, 0.2, 0.2, 0.6)

    try:
        model = ms.compile()
    except ValueError as exc:  # mujoco reports compile errors as ValueError
        raise SceneError(f"scene compile: {exc}") from exc

    def gid(name: str) -> int:
        return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name))

    peg_body = np.array(
        [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"peg{p.id}") for p in spec.pegs], dtype=np.int64
    )
    handles = SceneHandles(
        peg_ids=np.array([p.id for p in spec.pegs], dtype=np.int64),
        peg_mocap=np.array([model.body_mocapid[b] for b in peg_body], dtype=np.int64),
        peg_body=peg_body,
        peg_geom=np.array([gid(f"peg{p.id}_geom") for p in spec.pegs], dtype=np.int64),
        peg_pos_visible=np.array(vis, dtype=float).reshape(-1, 3),
        peg_pos_hidden=np.array(hid, dtype=float).reshape(-1, 3),
        ground_geoms=np.array([gid(n) for n in ground_names], dtype=np.int64),
        patch_geoms=tuple(
            np.array([gid(n) for n in patch_boxes[k]], dtype=np.int64) for k in sorted(patch_boxes)
        ),
        payload_body=int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "payload")),
    )
    return model, handles


def set_pegs_visible(
    model: mujoco.MjModel, data: mujoco.MjData, handles: SceneHandles, spec: SceneSpec, t: float
) -> list[int]:
    """Put every peg with ``t_appear <= t`` [s] in place and the others in hiding; return the ids in place.

    Writes ``data.mocap_pos`` only (takes effect at the next ``mj_step``/``mj_forward``).
    """
    if len(spec.pegs) != len(handles.peg_mocap):
        raise SceneError(
            f"pegs: {len(spec.pegs)} in spec, {len(handles.peg_mocap)} in the model (same spec needed)"
        )
    shown: list[int] = []
    for k, p in enumerate(spec.pegs):
        m = handles.peg_mocap[k]
        if p.t_appear <= t:
            data.mocap_pos[m] = handles.peg_pos_visible[k]
            shown.append(p.id)
        else:
            data.mocap_pos[m] = handles.peg_pos_hidden[k]
    return shown


__all__ = [
    "GROUND_Z",
    "PEG_HIDE_DEPTH",
    "PatchSpec",
    "PegSpec",
    "SceneError",
    "SceneHandles",
    "SceneSpec",
    "build_scene",
    "set_pegs_visible",
]
