"""The scene of a sequence folder in meshcat: static geometry, ego trajectory, 3D boxes, one LiDAR frame.

    viewer = SceneViewer("out/seq3", frame=0)      # serves http://127.0.0.1:7000/static/
    viewer.show_frame(12)                          # another frame's LiDAR, boxes and ego pose
    viewer.stop()

What is drawn, in world coordinates shifted so that the first shown frame's ego is at the origin
(meshcat orbits its camera about the origin):

- ``static``: the street's static mesh (road, markings, sidewalks, buildings, trees, poles, parked
  cars, in the generator's albedo) when the folder was made by ``data_synth`` (directly, or as the
  source of a pseudo-labelled or annotated folder): its ``meta.json`` keeps the generator's config
  and a config rebuilds the same street (``SceneBuilder``; checked against the first ego pose).
  Otherwise (or with ``static="points"``) the LiDAR points of the non-movable classes of every
  frame, accumulated in the world frame on a 0.3 m voxel grid.
- ``trajectory``: the ego positions of every frame, as a line and a dot per frame.
- ``ego``: the chosen frame's ego pose as an axis triad.
- ``boxes``: the chosen frame's 3D boxes as wireframes in their class colour.
- ``lidar``: the chosen frame's LiDAR points, coloured by semantic class.

Server. meshcat's own ``meshcat-server`` listens on every interface and picks its own ports, so
the viewer runs meshcat's ``ZMQWebSocketBridge`` in a thread of this process, with the web server
bound to ``host`` (127.0.0.1 by default) on ``port`` and the ZeroMQ socket on ``host`` too, and
draws through an ordinary ``meshcat.Visualizer`` connected to it.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import socket
import threading

import numpy as np

from . import check_sequence_dir


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _source_extra(extra: dict) -> dict:
    """The generator's ``extra`` of a folder, following pseudo-label and annotation provenance."""
    for _ in range(4):
        if extra.get("generator") == "data_synth":
            return extra
        if "pseudo_labels" in extra:
            extra = extra["pseudo_labels"].get("source") or {}
        elif "annotation" in extra:
            extra = extra["annotation"].get("source_extra") or {}
        else:
            break
    return {}


def static_mesh(sequence):
    """(vertices (V, 3), triangles (T, 3), colours (T, 3) in [0, 1]) of the street's static mesh in
    the world frame, rebuilt from the generator config in ``sequence.extra``; None when the folder
    does not come from this generator or the config does not rebuild its street."""
    from data_synth.config import SceneConfig
    from data_synth.generate import GENERATOR_VERSION, SceneBuilder

    ex = _source_extra(sequence.extra)
    if not ex or ex.get("generator_version") != GENERATOR_VERSION or "config" not in ex:
        return None
    try:
        builder = SceneBuilder(SceneConfig.from_dict(ex["config"]))
    except (TypeError, ValueError, KeyError):
        return None
    if not np.allclose(builder.ego.pose(0.0), sequence.frames[0].lidar_to_world, atol=1e-4):
        return None  # not the street of this sequence (edited frames, other generator code)
    r = builder.renderer
    return r.static_scene_vertices, r.static_scene_triangles, r.tab_color[:r.n_static]


def background_points(sequence, voxel: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """World-frame LiDAR points of the non-movable classes of every frame, one per ``voxel``, and
    their semantic classes."""
    from data_synth.classes import MOVABLE_CLASS_IDS

    pts, sem = [], []
    for f in sequence.frames:
        keep = ~np.isin(f.point_semantic, MOVABLE_CLASS_IDS)
        p = np.asarray(f.points, np.float64)[keep]
        pts.append(p @ f.lidar_to_world[:3, :3].T + f.lidar_to_world[:3, 3])
        sem.append(np.asarray(f.point_semantic)[keep])
    P, S = np.concatenate(pts), np.concatenate(sem)
    _, first = np.unique(np.floor(P / voxel).astype(np.int64), axis=0, return_index=True)
    return P[first], S[first]


def box_edges(boxes: np.ndarray) -> np.ndarray:
    """(M * 24, 3): the 12 edges of each (M, 9) box as segment end points, in the boxes' frame."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64) / 2
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.sum(corners[a] != corners[b]) == 1]
    out = []
    for _, _, cx, cy, cz, ln, wd, ht, yaw in np.asarray(boxes, np.float64).reshape(-1, 9):
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        k = (corners * (ln, wd, ht)) @ R.T + (cx, cy, cz)
        out += [k[i] for e in edges for i in e]
    return np.asarray(out, np.float64).reshape(-1, 3)


def _class_rgb(ids) -> np.ndarray:
    from data_synth.classes import color_lut

    lut = color_lut().astype(np.float32) / 255.0
    return lut[np.clip(np.asarray(ids, np.int64), 0, len(lut) - 1)]


class SceneViewer:
    """A meshcat view of a sequence folder (see the module docstring).

    Arguments:
      sequence_dir: a sequence folder (DESIGN.md's format).
      frame: the frame whose LiDAR, boxes and ego pose are shown first.
      host: the address the web and ZeroMQ servers bind (127.0.0.1: this machine only).
      port: the web server's port (the page is ``http://HOST:PORT/static/``).
      zmq_port: the ZeroMQ port (default: a free one).
      static: ``"auto"`` (the mesh when it can be rebuilt, else points), ``"mesh"``, ``"points"`` or ``"none"``.
    """

    def __init__(self, sequence_dir, *, frame: int = 0, host: str = "127.0.0.1", port: int = 7000,
                 zmq_port: int | None = None, static: str = "auto"):
        from data_synth import load_sequence

        if static not in ("auto", "mesh", "points", "none"):
            raise ValueError(f"static must be 'auto', 'mesh', 'points' or 'none', got {static!r}")
        self.sequence_dir = check_sequence_dir(sequence_dir, "sequence_dir")
        self.sequence = load_sequence(self.sequence_dir)
        self._check_frame(frame)
        self.host, self.port = host, int(port)
        self.origin = np.asarray(self.sequence.frames[frame].lidar_to_world[:3, 3], np.float64).copy()
        self._bridge = None
        self._thread = None
        self._start(zmq_port if zmq_port is not None else free_port(host))
        self.frame = int(frame)
        self.static = self.draw_static(static)
        self.draw_trajectory()
        self.show_frame(frame)
        self.set_camera()
        self.vis["/Grid"].set_property("visible", False)  # meshcat's grid would float at the LiDAR's height

    # -------------------------------------------------------------------------- server
    def _start(self, zmq_port: int) -> None:
        import meshcat
        from meshcat.servers.zmqserver import ZMQWebSocketBridge

        host, port = self.host, self.port
        zmq_url = f"tcp://{host}:{zmq_port}"

        class Bridge(ZMQWebSocketBridge):
            def make_app(self):  # meshcat's app.listen(port) would bind every interface
                app = super().make_app()
                listen = app.listen
                app.listen = lambda p, **kw: setattr(self, "http_server", listen(p, address=host, **kw))
                return app

        ready, failed = threading.Event(), []

        def run():
            asyncio.set_event_loop(asyncio.new_event_loop())
            try:
                self._bridge = Bridge(zmq_url=zmq_url, host=host, port=port)
            except Exception as e:  # noqa: BLE001 (re-raised in the caller's thread)
                failed.append(e)
                ready.set()
                return
            ready.set()
            self._bridge.run()

        self._thread = threading.Thread(target=run, name="meshcat-bridge", daemon=True)
        self._thread.start()
        ready.wait(30)
        if failed:
            e = failed[0]
            if isinstance(e, OSError):
                raise ValueError(f"port: cannot listen on {host}:{port} ({e}); pass another port") from e
            raise e
        with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints its URL; so does the CLI
            self.vis = meshcat.Visualizer(zmq_url=zmq_url)
        self.url = self.vis.url()

    def stop(self) -> None:
        """Close the connection and the servers (the thread ends)."""
        b = self._bridge
        if b is None:
            return
        self.vis.window.zmq_socket.close(linger=0)

        def shutdown():
            if getattr(b, "http_server", None) is not None:
                b.http_server.stop()
            for ws in list(b.websocket_pool):
                ws.close()
            b.zmq_stream.close()
            b.ioloop.stop()
        b.ioloop.add_callback(shutdown)
        self._thread.join(10)
        self._bridge = None

    # -------------------------------------------------------------------------- drawing
    def _check_frame(self, frame) -> None:
        n = self.sequence.num_frames
        if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or not 0 <= frame < n:
            raise ValueError(f"frame must be an int in [0, {n - 1}], got {frame!r}")

    def _world(self, T_world_from_x: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Points of a frame x into the shifted world frame the viewer draws in."""
        return np.asarray(pts, np.float64) @ T_world_from_x[:3, :3].T + T_world_from_x[:3, 3] - self.origin

    def draw_static(self, static: str = "auto") -> str:
        """Draw the static geometry; returns what was drawn ("mesh", "points" or "none")."""
        import meshcat.geometry as g

        node = self.vis["static"]
        node.delete()
        mesh = static_mesh(self.sequence) if static in ("auto", "mesh") else None
        if static == "mesh" and mesh is None:
            raise ValueError(f"static: {self.sequence_dir} has no generator config to rebuild its mesh from; "
                             "use 'points'")
        if mesh is not None:
            V, F, C = mesh
            tri = (V[F].reshape(-1, 3) - self.origin).astype(np.float32)  # one vertex per corner: flat colours
            col = np.repeat(np.asarray(C, np.float32), 3, axis=0)
            geom = g.TriangularMeshGeometry(tri, np.arange(len(tri), dtype=np.uint32).reshape(-1, 3), color=col)
            node.set_object(geom, g.MeshLambertMaterial(vertexColors=True))
            return "mesh"
        if static == "none":
            return "none"
        P, S = background_points(self.sequence)
        node.set_object(g.PointCloud((P - self.origin).T.astype(np.float32), (0.6 * _class_rgb(S)).T.astype(np.float32),
                                     size=0.15))
        return "points"

    def draw_trajectory(self) -> None:
        import meshcat.geometry as g

        P = np.stack([f.lidar_to_world[:3, 3] for f in self.sequence.frames]) - self.origin
        P = P.T.astype(np.float32)
        self.vis["trajectory/line"].set_object(g.Line(g.PointsGeometry(P), g.LineBasicMaterial(color=0xff2020)))
        red = np.tile(np.array([[1.0], [0.1], [0.1]], np.float32), (1, P.shape[1]))
        self.vis["trajectory/poses"].set_object(g.PointCloud(P, red, size=0.6))

    def show_frame(self, frame: int) -> None:
        """Show ``frame``'s LiDAR (by class), its boxes and the ego pose."""
        import meshcat.geometry as g

        self._check_frame(frame)
        self.frame = int(frame)
        f = self.sequence.frames[frame]
        L = np.asarray(f.lidar_to_world, np.float64)
        pts = self._world(L, f.points).T.astype(np.float32)
        self.vis["lidar"].set_object(g.PointCloud(pts, _class_rgb(f.point_semantic).T.astype(np.float32), size=0.2))
        T = L.copy()
        T[:3, 3] -= self.origin
        self.vis["ego"].set_object(g.triad(3.0))
        self.vis["ego"].set_transform(T)
        boxes = np.asarray(f.boxes, np.float64).reshape(-1, 9)
        if len(boxes):
            seg = self._world(L, box_edges(boxes)).T.astype(np.float32)
            col = np.repeat(_class_rgb(boxes[:, 1]), 24, axis=0).T.astype(np.float32)
            self.vis["boxes"].set_object(g.LineSegments(g.PointsGeometry(seg, col),
                                                        g.LineBasicMaterial(vertexColors=True)))
        else:
            self.vis["boxes"].delete()

    def set_camera(self, behind: float = 28.0, up: float = 20.0) -> None:
        """Look at the shown frame's ego from ``behind`` metres back along its heading and ``up`` metres up."""
        import meshcat.transformations as tf

        L = self.sequence.frames[self.frame].lidar_to_world
        target = L[:3, 3] - self.origin
        fwd = L[:3, 0]
        self.vis["/Cameras/default"].set_transform(tf.translation_matrix(target))
        eye = -behind * fwd + np.array([0.0, 0.0, up])
        # the camera sits in a child frame rotated +90 deg about x (three.js is y-up): world
        # (x, y, z) is (x, z, -y) there
        self.vis["/Cameras/default/rotated/<object>"].set_property("position", [float(eye[0]), float(eye[2]),
                                                                                float(-eye[1])])


def serve_scene(sequence_dir, *, frame: int = 0, host: str = "127.0.0.1", port: int = 7000,
                static: str = "auto") -> SceneViewer:
    """Start the meshcat viewer on ``sequence_dir`` and return it (``viewer.url``, ``viewer.stop()``)."""
    return SceneViewer(sequence_dir, frame=frame, host=host, port=port, static=static)
