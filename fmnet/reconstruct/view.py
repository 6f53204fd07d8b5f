"""A 3D look at a reconstruction: the cameras, the trajectory and the fused cloud, in viser's web viewer (served from
this machine, no network needed) or as one ``.glb`` scene (trimesh) that any 3D viewer opens.

:func:`load_scene` reads ``OUT`` (``trajectory.txt``, ``summary.json`` for the camera, ``fused.ply``, or the COLMAP
model's points when there is no fused cloud); :func:`export_glb` and :func:`serve` show it.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ReconstructionScene", "load_scene", "frustum_lines", "export_glb", "initial_view", "serve"]

log = logging.getLogger("fmnet.reconstruct")


@dataclass
class ReconstructionScene:
    """What :func:`load_scene` reads.

    Attributes:
        cam2world: ``(N, 4, 4)`` keyframe poses; ``names``: their frames.
        K: ``(3, 3)`` intrinsics; ``size``: ``(W, H)``.
        points: ``(M, 3)`` float32 cloud; ``colors``: ``(M, 3)`` uint8; ``cloud``: which file it came from.
        folder: the reconstruction folder.
    """

    cam2world: np.ndarray
    names: list[str]
    K: np.ndarray
    size: tuple[int, int]
    points: np.ndarray
    colors: np.ndarray
    cloud: str
    folder: Path

    @property
    def frustum_scale(self) -> float:
        """A frustum depth that suits the scene: a third of the median keyframe spacing, at least 1% of its size."""
        c = self.cam2world[:, :3, 3]
        step = float(np.median(np.linalg.norm(np.diff(c, axis=0), axis=1))) if len(c) > 1 else 0.0
        extent = float(np.ptp(self.points, axis=0).max()) if len(self.points) else float(np.ptp(c, axis=0).max())
        return max(step / 3.0, 0.01 * extent, 1e-3)


def load_scene(out: str | os.PathLike, max_points: int | None = 500_000) -> ReconstructionScene:
    """Read a reconstruction folder written by ``fmd reconstruct``.

    Args:
        out: the folder.
        max_points: keep at most this many cloud points (a regular subsample); None keeps all.

    Raises:
        FileNotFoundError: no ``trajectory.txt`` / ``summary.json`` there.
    """
    from fmnet.io import read_ply
    from fmnet.reconstruct.trajectory_eval import read_trajectory

    folder = Path(out)
    traj, summary_path = folder / "trajectory.txt", folder / "summary.json"
    for p in (traj, summary_path):
        if not p.is_file():
            raise FileNotFoundError(f"{str(folder)!r} is not an fmd reconstruct result: {p.name} is missing")
    summary = json.loads(summary_path.read_text())
    _, c2w = read_trajectory(traj)
    names = [k["name"] for k in summary.get("keyframes", [])] or [str(i) for i in range(len(c2w))]
    points, colors, cloud = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), "none"
    if (folder / "fused.ply").is_file():
        points, colors = read_ply(folder / "fused.ply")
        cloud = "fused.ply"
    elif (folder / "colmap").is_dir():
        import pycolmap

        rec = pycolmap.Reconstruction(str(folder / "colmap"))
        if rec.num_points3D():
            pts = list(rec.points3D.values())
            points = np.array([p.xyz for p in pts], np.float32)
            colors = np.array([p.color for p in pts], np.uint8)
            cloud = "colmap"
    if max_points is not None and len(points) > max_points:
        sel = np.linspace(0, len(points) - 1, max_points).astype(np.int64)
        points, colors = points[sel], colors[sel]
    return ReconstructionScene(c2w, names, np.asarray(summary["K"], np.float64), tuple(summary["image_size"]),
                               np.asarray(points, np.float32), np.asarray(colors, np.uint8), cloud, folder)


def frustum_lines(cam2world: np.ndarray, K: np.ndarray, size: tuple[int, int], scale: float) -> np.ndarray:
    """Line segments of the cameras' frustums in the world: ``(N * 8, 2, 3)`` (4 edges to the apex, 4 of the
    image rectangle at depth ``scale``)."""
    W, H = size
    corners = np.array([[0, 0, 1], [W - 1, 0, 1], [W - 1, H - 1, 1], [0, H - 1, 1]], np.float64)
    rays = corners @ np.linalg.inv(K).T * scale
    segs = []
    for T in cam2world:
        c = T[:3, 3]
        q = rays @ T[:3, :3].T + c
        for a in range(4):
            segs.append([c, q[a]])
            segs.append([q[a], q[(a + 1) % 4]])
    return np.array(segs, np.float64).reshape(-1, 2, 3)


def export_glb(scene: ReconstructionScene, path: str | os.PathLike) -> Path:
    """Write the cloud, the frustums and the trajectory as one binary glTF (``.glb``) through trimesh.

    Returns:
        ``path``; ``trimesh.load(path)`` reads it back (a ``trimesh.Scene`` with the geometries ``cloud``,
        ``cameras`` and ``trajectory``).
    """
    import trimesh

    path = Path(path)
    out = trimesh.Scene()
    if len(scene.points):
        rgba = np.concatenate([scene.colors, np.full((len(scene.colors), 1), 255, np.uint8)], 1)
        out.add_geometry(trimesh.PointCloud(scene.points.astype(np.float64), colors=rgba), geom_name="cloud")
    segs = frustum_lines(scene.cam2world, scene.K, scene.size, scene.frustum_scale)
    out.add_geometry(trimesh.load_path(segs), geom_name="cameras")
    c = scene.cam2world[:, :3, 3]
    if len(c) > 1:
        out.add_geometry(trimesh.load_path(np.stack([c[:-1], c[1:]], 1)), geom_name="trajectory")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(out.export(file_type="glb"))
    return path


def _wxyz(R: np.ndarray) -> np.ndarray:
    import torch

    import fmgeo

    return fmgeo.matrix_to_quaternion(torch.from_numpy(np.ascontiguousarray(R))).numpy()


def initial_view(scene: ReconstructionScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the viewer's camera starts: ``(position, look_at, up)`` in the world. It looks at the cloud's median
    point (the cameras' centre without a cloud) from half that distance behind the first keyframe, with the
    first keyframe's up (OpenCV axes: its ``-y``), so the cloud is seen about as the first keyframe saw it."""
    T = scene.cam2world[0]
    c = T[:3, 3]
    target = (np.median(scene.points, axis=0).astype(np.float64) if len(scene.points)
              else scene.cam2world[:, :3, 3].mean(0))
    dist = float(np.linalg.norm(target - c))
    if dist < 1e-9:
        dist = max(scene.frustum_scale * 3.0, 1e-3)
        target = c + T[:3, 2] * dist
    direction = (target - c) / np.linalg.norm(target - c)
    return c - direction * dist * 0.5, target, -T[:3, 1]


def serve(scene: ReconstructionScene, host: str = "127.0.0.1", port: int = 8080, point_size: float | None = None):
    """Start viser's web viewer with the scene (returns the ``viser.ViserServer``; its page is
    ``http://HOST:PORT``; ``server.stop()`` ends it).

    The client is served from the viser package itself: nothing is fetched from the network.
    """
    import viser

    server = viser.ViserServer(host=host, port=port, verbose=False)
    s = scene.frustum_scale
    position, look_at, up = initial_view(scene)
    server.initial_camera.position = tuple(position)
    server.initial_camera.look_at = tuple(look_at)
    server.initial_camera.up = tuple(up)
    if len(scene.points):
        server.scene.add_point_cloud("/cloud", scene.points, scene.colors, point_size=point_size or s / 20)
    W, H = scene.size
    fov = 2 * np.arctan2(H / 2, scene.K[1, 1])
    for i, (T, name) in enumerate(zip(scene.cam2world, scene.names)):
        server.scene.add_camera_frustum(f"/cameras/{i:04d}", fov=float(fov), aspect=W / H, scale=s,
                                        wxyz=_wxyz(T[:3, :3]), position=T[:3, 3], color=(230, 60, 40))
    c = scene.cam2world[:, :3, 3]
    if len(c) > 1:
        server.scene.add_line_segments("/trajectory", np.stack([c[:-1], c[1:]], 1).astype(np.float32),
                                       colors=(40, 120, 230), thickness=2.0, thickness_units="screen")
    log.info("viewer at http://%s:%d (%d cameras, %d points from %s); Ctrl-C ends it", host, server.get_port(),
             len(c), len(scene.points), scene.cloud)
    return server
