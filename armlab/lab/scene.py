"""A MuJoCo model drawn in a viser scene: bodies, every geom type, tendons, a target ghost.

Built from the compiled MJCF alone (nothing here knows it is an elbow). The scene keeps its own
``MjData`` for kinematics — it is told the joint angle by a snapshot and never touches the
simulation's data. One node per body is moved each frame; geoms hang under their body.
Tendons follow their wrap path (arcs around wrapping geoms) and are coloured by activation
like MuJoCo's viewer: from (0.2, 0.25, 0.2) at rest to (0.9, 0.4, 0.2) fully active.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import viser
from viser import _messages as viser_messages

from ..plant import PlantIndex

REST_RGB = np.array([0.2, 0.25, 0.2])
ACTIVE_RGB = np.array([0.9, 0.4, 0.2])
GHOST_OPACITY = 0.22
GHOST_RGB = (90, 170, 255)
UNKNOWN_PAYLOAD_RGB = (190, 40, 160)  # a payload EPC is not told about: magenta, never the ghost's blue
SKELETON_OPACITY = 0.45  # see-through bones: the tendons run inside the upper arm's capsule
DIAL_STEP_DEG = 30  # angle labels around the joint every this many degrees
TENDON_POINTS = 16  # every tendon drawn as this many points, so the line node keeps its size
# (the elbow's paths: 2 ends, 2 tangent points and an arc of ARC_POINTS; a longer path is
# resampled by length, a shorter one padded: each point costs every frame on the wire)
ARC_POINTS = 12  # points on each arc around a wrapping geom
STILL_RAD = 3e-4  # a joint moving less than this (0.017°, 0.1 mm at the hand) since the last frame is not redrawn


_REST, _SPAN = REST_RGB.tolist(), (ACTIVE_RGB - REST_RGB).tolist()  # as floats: drawn twice a frame


def activation_rgb(a: float) -> tuple[int, int, int]:
    """MuJoCo viewer colour of a muscle at activation ``a`` ∈ [0, 1], as 0–255 RGB."""
    a = min(1.0, max(0.0, a))
    return tuple(round(255 * (r + a * d)) for r, d in zip(_REST, _SPAN))


def _capsule_mesh(radius: float, half_length: float, n_lat: int = 16, n_lon: int = 24):
    """A capsule along z (a sphere when ``half_length`` is 0): hemispheres apart by 2·half_length."""
    rows = [(math.pi * i / n_lat, half_length) for i in range(n_lat // 2 + 1)]
    rows += [(math.pi * i / n_lat, -half_length) for i in range(n_lat // 2, n_lat + 1)]
    phi = 2 * math.pi * np.arange(n_lon) / n_lon
    verts = np.concatenate([
        np.stack([radius * math.sin(th) * np.cos(phi), radius * math.sin(th) * np.sin(phi),
                  np.full(n_lon, radius * math.cos(th) + shift)], axis=1)
        for th, shift in rows
    ])
    faces = []
    for r in range(len(rows) - 1):
        for j in range(n_lon):
            a, b = r * n_lon + j, r * n_lon + (j + 1) % n_lon
            faces += [(a, a + n_lon, b), (b, a + n_lon, b + n_lon)]
    return verts.astype(np.float32), np.asarray(faces, dtype=np.uint32)


def _set_pose(h, position: np.ndarray, wxyz: np.ndarray) -> None:
    """``h.position, h.wxyz = position, wxyz`` as viser's setters queue them but without their
    cast and closeness test (measured: 30 µs a setter, most of a frame's cost when forty tabs
    are drawn under one GIL), and only the part that changed: a forearm turning about its own
    origin sends its orientation alone."""
    impl = getattr(h, "_impl", None)
    if impl is None or not hasattr(impl.api, "_queue_scene_message"):  # another viser: the public way
        h.position, h.wxyz = position, wxyz
        return
    pos, quat = position.tolist(), wxyz.tolist()
    if pos != impl.position.tolist():
        impl.position[:] = pos
        impl.api._queue_scene_message(viser_messages.SetPositionMessage(impl.name, tuple(pos)))
    if quat != impl.wxyz.tolist():
        impl.wxyz[:] = quat
        impl.api._queue_scene_message(viser_messages.SetOrientationMessage(impl.name, tuple(quat)))


def _set_array(h, name: str, value: np.ndarray) -> None:
    """``h.<name> = value`` (a line node's points or colours: a fresh array of the node's dtype,
    known to differ, never changed after) as viser's setter queues it, without its cast,
    comparison and two copies."""
    impl = getattr(h, "_impl", None)
    if impl is None or not hasattr(h, "_queue_update"):
        setattr(h, name, value)
        return
    setattr(impl.props, name, value)
    h._queue_update(name, value)


def _rgb(rgba: np.ndarray) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in rgba[:3])


class MujocoScene:
    """Viser nodes mirroring one MuJoCo model; call :meth:`update` with the joint angle."""

    def __init__(self, server: viser.ViserServer | viser.ClientHandle, model: mujoco.MjModel,
                 index: PlantIndex, root: str = "/arm", camera=None):
        # ``server`` is where the nodes go: the server (every browser) or one client (one tab).
        # ``camera`` is the initial camera to aim (default: the server's own).
        self.server, self.model, self.index, self.root = server, model, index, root
        self.camera = camera if camera is not None or not isinstance(server, viser.ViserServer) \
            else server.initial_camera
        self.data = mujoco.MjData(model)
        self.ghost_data = mujoco.MjData(model)
        self.moving = [b for b in range(model.nbody) if self._moves(b)]
        self.payload_bodies = self._subtree(index.payload_body) if index.payload_body >= 0 else set()
        server.scene.set_up_direction("+z")
        self.bodies = {b: server.scene.add_frame(self._body_name(b), show_axes=False)
                       for b in range(1, model.nbody)}
        self.ghosts = {b: server.scene.add_frame(self._body_name(b, ghost=True), show_axes=False)
                       for b in self.moving if b not in self.payload_bodies}
        self.geoms: dict[int, list] = {}
        for g in range(model.ngeom):
            b = int(model.geom_bodyid[g])
            if model.geom_rgba[g, 3] == 0 and model.geom_matid[g] < 0:
                continue  # invisible in MuJoCo too
            handles = [self._add_geom(g, self._body_name(b) if b else root)]
            if b in self.ghosts:
                handles.append(self._add_geom(g, self._body_name(b, ghost=True), ghost=True))
            self.geoms[g] = handles
        self.tendons = {
            t: server.scene.add_line_segments(
                f"{root}/tendon_{self._name(mujoco.mjtObj.mjOBJ_TENDON, t)}",
                points=np.zeros((TENDON_POINTS - 1, 2, 3), np.float32),
                colors=np.zeros((TENDON_POINTS - 1, 2, 3), np.uint8),
                thickness=max(2.0 * float(model.tendon_width[t]), 0.012),
            )
            for t in range(model.ntendon)
        }
        self.tendon_labels = {
            t: server.scene.add_label(f"{root}/tendon_label_{self._name(mujoco.mjtObj.mjOBJ_TENDON, t)}",
                                      self._name(mujoco.mjtObj.mjOBJ_TENDON, t), font_screen_scale=0.7)
            for t in range(model.ntendon)
        }
        self.target_label = server.scene.add_label(f"{root}/target_label", "target", font_screen_scale=0.9)
        self._payload_visible: tuple[bool, bool] | None = None  # (shown, unknown to EPC)
        self._drawn_angle: float | None = None  # the joint angle the arm was last posed at
        self._tendon_rgb: dict[int, tuple] = {}  # the colour each tendon was last sent in
        self._label_at: dict[int, tuple] = {}  # where each tendon's label was last placed
        self._posed_static = False
        self._ghost_at: float | None = None  # the target angle the ghost is posed at
        self._reach_geoms = [g for g in self.geoms if int(model.geom_bodyid[g]) in self.ghosts]
        # each tendon and where its muscle's activation is in a snapshot (None: not a muscle's)
        self._activation_of = [(t, index.tendons.index(t) if t in index.tendons else None) for t in self.tendons]
        # the arrays a tendon path is read from, viewed once (an MjData attribute is a new view
        # at every read; the memory under them stays the data's)
        d = self.data
        self._wrap = (d.ten_wrapadr, d.ten_wrapnum, d.wrap_xpos.reshape(-1, 3), d.wrap_obj.reshape(-1))
        self._geom_frame = (d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3))
        self._geom_type = model.geom_type.tolist()
        self._add_dial()
        self.frame_camera()
        self._drag_frame = self._hinge_frame()

    # --- building ------------------------------------------------------------------------------
    def _name(self, kind, i: int) -> str:
        return mujoco.mj_id2name(self.model, kind, i) or f"{i}"

    def _body_name(self, b: int, ghost: bool = False) -> str:
        return f"{self.root}/{'ghost' if ghost else 'body'}_{self._name(mujoco.mjtObj.mjOBJ_BODY, b)}"

    def _moves(self, b: int) -> bool:
        m = self.model
        while b > 0:
            if m.body_jntnum[b] > 0:
                return True
            b = int(m.body_parentid[b])
        return False

    def _subtree(self, root: int) -> set[int]:
        return {b for b in range(self.model.nbody) if self._descends(b, root)}

    def _descends(self, b: int, root: int) -> bool:
        while b > 0 and b != root:
            b = int(self.model.body_parentid[b])
        return b == root

    def _add_geom(self, g: int, parent: str, ghost: bool = False):
        m = self.model
        kind, size = int(m.geom_type[g]), m.geom_size[g]
        rgba = m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g]
        color = GHOST_RGB if ghost else _rgb(rgba)
        opacity = GHOST_OPACITY if ghost else min(float(rgba[3]), SKELETON_OPACITY)
        name = f"{parent}/geom_{self._name(mujoco.mjtObj.mjOBJ_GEOM, g)}"
        pose = dict(position=tuple(m.geom_pos[g]), wxyz=tuple(m.geom_quat[g]))
        sc = self.server.scene
        T = mujoco.mjtGeom
        if kind == T.mjGEOM_SPHERE:
            return sc.add_icosphere(name, radius=float(size[0]), color=color, opacity=opacity, **pose)
        if kind == T.mjGEOM_ELLIPSOID:
            return sc.add_icosphere(name, radius=1.0, scale=tuple(float(s) for s in size[:3]),
                                    color=color, opacity=opacity, **pose)
        if kind == T.mjGEOM_BOX:
            return sc.add_box(name, dimensions=tuple(2 * size[:3]), color=color, opacity=opacity, **pose)
        if kind == T.mjGEOM_CYLINDER:
            return sc.add_cylinder(name, radius=float(size[0]), height=2 * float(size[1]),
                                   color=color, opacity=opacity, **pose)
        if kind == T.mjGEOM_CAPSULE:
            v, f = _capsule_mesh(float(size[0]), float(size[1]))
            return sc.add_mesh_simple(name, v, f, color=color, opacity=opacity, **pose)
        if kind == T.mjGEOM_MESH:
            mid = int(m.geom_dataid[g])
            v0, nv = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
            f0, nf = m.mesh_faceadr[mid], m.mesh_facenum[mid]
            return sc.add_mesh_simple(name, m.mesh_vert[v0:v0 + nv].astype(np.float32),
                                      m.mesh_face[f0:f0 + nf].astype(np.uint32),
                                      color=color, opacity=opacity, **pose)
        if kind == T.mjGEOM_PLANE:
            w = 2 * float(size[0]) if size[0] > 0 else 2.0
            h = 2 * float(size[1]) if size[1] > 0 else 2.0
            return sc.add_grid(name, width=w, height=h, cell_size=max(w, h) / 20, **pose)
        # hfield, sdf, flex: not drawn, but say so once rather than fail
        return sc.add_label(name, f"(geom type {kind} not drawn)", **pose)

    def _reach(self, data: mujoco.MjData, angle_rad: float) -> np.ndarray:
        """World position of the moving part farthest from the joint, at ``angle_rad``."""
        data.qpos[self.index.qpos] = angle_rad
        mujoco.mj_kinematics(self.model, data)
        return self._tip(data)

    def _tip(self, data: mujoco.MjData) -> np.ndarray:
        """The moving part farthest from the joint, as posed in ``data`` (the joint anchor if none)."""
        anchor = data.xanchor[self.index.joint]
        if not self._reach_geoms:
            return anchor.copy()
        pts = data.geom_xpos[self._reach_geoms]
        return pts[np.argmax(np.linalg.norm(pts - anchor, axis=1))].copy()

    def _add_dial(self) -> None:
        """Faint angle labels around the joint, every DIAL_STEP_DEG over its range."""
        lo, hi = (math.degrees(x) for x in self.index.range_rad)
        if hi - lo > 360:
            return
        scratch = self.ghost_data  # posed again by the first update
        for deg in np.arange(math.ceil(lo / DIAL_STEP_DEG) * DIAL_STEP_DEG, hi + 1e-9, DIAL_STEP_DEG):
            tip = self._reach(scratch, math.radians(deg))
            anchor = scratch.xanchor[self.index.joint].copy()
            at = anchor + 1.18 * (tip - anchor)
            self.server.scene.add_label(f"{self.root}/dial/{int(deg)}", f"{deg:.0f}°", position=tuple(at),
                                        font_screen_scale=0.7)

    def frame_camera(self) -> None:
        """Open on the model's first camera if it has one, else a side view, distanced so the
        whole range of motion fits the view."""
        m, d = self.model, self.data
        mujoco.mj_forward(m, d)  # kinematics and cameras
        lo, hi = self.index.range_rad
        scratch = self.ghost_data  # posed again by the first update
        swept = [self._reach(scratch, a) for a in np.linspace(max(lo, -math.pi), min(hi, math.pi), 7)]
        pts = np.concatenate([d.geom_xpos, np.asarray(swept)])
        centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        radius = max(float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) / 2, 0.1)
        cam = self.camera
        if m.ncam:
            forward = -d.cam_xmat[0].reshape(3, 3)[:, 2]
        else:
            forward = np.array([-0.3, 1.0, -0.15]) / np.linalg.norm([-0.3, 1.0, -0.15])
        # 1.7: the view is usually narrower than tall, between the two panels
        fov = float(cam.fov) if cam is not None else math.radians(50.0)
        distance = 1.7 * radius / math.tan(0.5 * fov)
        if cam is not None:
            cam.position, cam.look_at, cam.up = tuple(centre - distance * forward), tuple(centre), (0.0, 0.0, 1.0)
        self._add_backdrop(centre, radius, centre - distance * forward)

    def _add_backdrop(self, centre: np.ndarray, radius: float, eye: np.ndarray) -> None:
        """A light grid in the plane of motion, behind the model as the camera sees it."""
        m, d = self.model, self.data
        axis = d.xaxis[self.index.joint] / np.linalg.norm(d.xaxis[self.index.joint])
        if np.dot(eye - centre, axis) > 0:
            axis = -axis  # the grid goes on the far side
        depth = float(np.max(np.dot(d.geom_xpos - centre, axis) + m.geom_rbound)) if m.ngeom else 0.0
        quat = np.empty(4)
        mujoco.mju_quatZ2Vec(quat, axis)
        cell = _nice(radius / 6)  # e.g. 5 cm cells for the elbow
        self.server.scene.add_grid(
            f"{self.root}/backdrop", width=3 * radius, height=3 * radius, plane="xy", wxyz=tuple(quat),
            position=tuple(centre + (max(depth, 0.0) + 0.02) * axis), cell_size=cell,
            section_size=5 * cell, cell_color=(230, 230, 230), section_color=(200, 200, 200))

    # --- dragging ------------------------------------------------------------------------------
    def on_drag(self, callback) -> None:
        """Call ``callback(event)`` (viser's SceneNodeDragEvent) when a moving part is dragged."""
        for g, handles in self.geoms.items():
            if int(self.model.geom_bodyid[g]) in self.moving and hasattr(handles[0], "on_drag"):
                handles[0].on_drag(callback)

    def _hinge_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(anchor, unit axis, moving part's direction at angle 0 in the plane of motion), world;
        fixed by the model, so computed once rather than in every drag callback."""
        scratch = mujoco.MjData(self.model)
        tip0 = self._reach(scratch, 0.0)
        anchor, axis = scratch.xanchor[self.index.joint].copy(), scratch.xaxis[self.index.joint].copy()
        axis = axis / np.linalg.norm(axis)
        d0 = tip0 - anchor
        return anchor, axis, d0 - np.dot(d0, axis) * axis

    def angle_of(self, point) -> float:
        """The joint angle (rad) at which the moving part's direction from the hinge points at
        ``point`` (world), measured in the plane of motion: where a pointer pulls the arm to."""
        anchor, axis, d0 = self._drag_frame
        v = np.asarray(point, dtype=float) - anchor
        v = v - np.dot(v, axis) * axis
        return math.atan2(float(np.dot(axis, np.cross(d0, v))), float(np.dot(d0, v)))

    # --- per frame -----------------------------------------------------------------------------
    def update(self, angle_rad: float, target_rad: float, activations: tuple[float, ...],
               payload_visible: bool, payload_unknown: bool = False) -> bool:
        """Pose the arm at ``angle_rad``, the ghost at ``target_rad``, tint tendons by activation;
        the payload shows when it has mass, magenta when (part of) it is the model error.

        Only what changed is sent: a joint that moved less than :data:`STILL_RAD`, a tendon
        colour or a label that is the same, a ghost whose target did not move, cost nothing on
        the wire. Returns whether the arm itself was redrawn (a scene frame)."""
        m, d, g = self.model, self.data, self.ghost_data
        moved = self._drawn_angle is None or abs(angle_rad - self._drawn_angle) >= STILL_RAD
        tints = {t: activation_rgb(activations[k] if k is not None else 0.0) for t, k in self._activation_of}
        retint = tints != self._tendon_rgb
        payload = (payload_visible, payload_unknown) != self._payload_visible
        if not (moved or retint or payload or target_rad != self._ghost_at):
            return False
        with self.server.atomic():
            if moved:
                self._drawn_angle = angle_rad
                d.qpos[self.index.qpos] = angle_rad
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
                mujoco.mj_tendon(m, d)
                # Bodies that cannot move are posed once; the rest when the joint moves, a
                # hidden payload not at all (posed when it shows).
                hidden = self.payload_bodies if self._payload_visible and not self._payload_visible[0] else ()
                for b in (self.moving if self._posed_static else self.bodies):
                    if b not in hidden:
                        _set_pose(self.bodies[b], d.xpos[b], d.xquat[b])
                self._posed_static = True
            if target_rad != self._ghost_at:  # the ghost moves only with the target
                self._ghost_at = target_rad
                g.qpos[self.index.qpos] = target_rad
                mujoco.mj_kinematics(m, g)
                for b, h in self.ghosts.items():
                    h.position, h.wxyz = g.xpos[b], g.xquat[b]
                if self._reach_geoms:
                    anchor = g.xanchor[self.index.joint]
                    self.target_label.position = anchor + 1.05 * (self._tip(g) - anchor)
                    self.target_label.text = f"target {math.degrees(target_rad):.1f}°"
            for t, h in self.tendons.items():
                if moved:
                    pts = self._tendon_path(t)
                    segments = np.empty((len(pts) - 1, 2, 3), np.float32)  # (a, b) per segment
                    segments[:, 0], segments[:, 1] = pts[:-1], pts[1:]
                    _set_array(h, "points", segments)
                    origin = tuple(pts[0].tolist())  # the origin end: it names the muscle
                    if origin != self._label_at.get(t):
                        self._label_at[t] = origin
                        self.tendon_labels[t].position = origin
                if tints[t] != self._tendon_rgb.get(t):
                    _set_array(h, "colors", np.broadcast_to(np.array(tints[t], np.uint8), (TENDON_POINTS - 1, 2, 3)).copy())
            self._tendon_rgb = tints
            if payload:
                self._payload_visible = (payload_visible, payload_unknown)
                if payload_visible:  # it was not posed while hidden
                    for b in self.payload_bodies & set(self.bodies):
                        _set_pose(self.bodies[b], d.xpos[b], d.xquat[b])
                for geom, handles in self.geoms.items():
                    if int(m.geom_bodyid[geom]) in self.payload_bodies:
                        rgba = m.mat_rgba[m.geom_matid[geom]] if m.geom_matid[geom] >= 0 else m.geom_rgba[geom]
                        for h in handles:
                            h.visible = payload_visible
                            if hasattr(h, "color"):
                                h.color = UNKNOWN_PAYLOAD_RGB if payload_unknown else _rgb(rgba)
        # no server.flush(): it only shortens viser's 1/60 s pause after a window, and frames
        # come 50 ms apart; it cost a wake-up of viser's loop (a syscall) per frame
        return moved

    def _tendon_path(self, t: int) -> np.ndarray:
        """The tendon's wrap path with arcs around wrapping geoms, as TENDON_POINTS points."""
        wrapadr, wrapnum, wrap_xpos, wrap_obj = self._wrap
        adr, num = int(wrapadr[t]), int(wrapnum[t])
        xs = wrap_xpos[adr:adr + num]
        objs = wrap_obj[adr:adr + num].tolist()  # (n, 2) in MuJoCo 4: flatten like wrap_xpos
        pieces = []
        for i in range(num):
            if objs[i] == -2:  # pulley: a break in the path; keep drawing the next branch
                continue
            pieces.append(xs[i:i + 1])
            if i + 1 < num and objs[i] >= 0 and objs[i + 1] == objs[i]:
                pieces.append(self._arc(objs[i], xs[i], xs[i + 1]))
        path = np.concatenate(pieces) if pieces else np.empty((0, 3))
        if len(path) < 2:
            path = np.stack([self.data.xpos[0], self.data.xpos[0]])
        return _fixed_length(path, TENDON_POINTS)

    def _arc(self, geom: int, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """(k, 3) points strictly between p0 and p1 along the surface of a wrapping sphere or
        cylinder (k = ARC_POINTS, or 0 where the two coincide on a sphere)."""
        xpos, xmat = self._geom_frame
        c, R = xpos[geom], xmat[geom]
        s = _ARC_S
        if self._geom_type[geom] == mujoco.mjtGeom.mjGEOM_CYLINDER:  # angle around the axis, height along it
            # the ends in the cylinder's frame (R.T @ (p - c)) in scalar arithmetic: two 3-vectors
            # cost less as floats than as numpy calls
            (cx, cy, cz), rows = c.tolist(), R.tolist()
            u, w = [p - q for p, q in zip(p0.tolist(), (cx, cy, cz))], [p - q for p, q in zip(p1.tolist(), (cx, cy, cz))]
            ax, ay, az = (rows[0][j] * u[0] + rows[1][j] * u[1] + rows[2][j] * u[2] for j in range(3))
            bx, by, bz = (rows[0][j] * w[0] + rows[1][j] * w[1] + rows[2][j] * w[2] for j in range(3))
            ra, rb = math.hypot(ax, ay), math.hypot(bx, by)
            ta, tb = math.atan2(ay, ax), math.atan2(by, bx)
            dt = (tb - ta + math.pi) % (2 * math.pi) - math.pi  # the short way round
            th, r = ta + _ARC_S1 * dt, ra + _ARC_S1 * (rb - ra)
            local = np.empty((ARC_POINTS, 3))
            local[:, 0], local[:, 1], local[:, 2] = r * np.cos(th), r * np.sin(th), az + _ARC_S1 * (bz - az)
        else:
            a, b = R.T @ (p0 - c), R.T @ (p1 - c)
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            omega = math.acos(float(np.clip(np.dot(a, b) / (na * nb + 1e-12), -1, 1)))
            if omega < 1e-6:
                return np.empty((0, 3))
            v = (np.sin((1 - s) * omega) * (a / na) + np.sin(s * omega) * (b / nb)) / math.sin(omega)
            local = v * (na + s * (nb - na))
        return local @ R.T + c


_ARC_S = np.linspace(0, 1, ARC_POINTS + 2)[1:-1, None]  # (ARC_POINTS, 1): where along an arc
_ARC_S1 = _ARC_S[:, 0].copy()  # the same, (ARC_POINTS,)


def _nice(x: float) -> float:
    """The 1-2-5 series value nearest below ``x`` (grid spacing)."""
    p = 10 ** math.floor(math.log10(x))
    return max(m * p for m in (1, 2, 5) if m * p <= x)


def _fixed_length(path: np.ndarray, n: int) -> np.ndarray:
    """Exactly ``n`` points: short paths padded with their end point (zero-length segments draw
    nothing), long ones resampled evenly by length."""
    if len(path) == n:
        return path
    if len(path) < n:
        return np.concatenate([path, np.repeat(path[-1:], n - len(path), axis=0)])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0, s[-1], n)
    return np.stack([np.interp(u, s, path[:, k]) for k in range(3)], axis=1)
