"""Object meshes -> visualization_msgs Marker / MarkerArray for RViz."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point, Vector3
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from .errors import ArrayFormatError
from .header import copy_header
from .poses import pose_msg


def mesh_marker(
    vertices_m: np.ndarray,
    faces: np.ndarray,
    R_m2c: np.ndarray,
    t_m2c: np.ndarray,
    header: Header,
    *,
    ns: str,
    marker_id: int = 0,
    color: Sequence[float] = (0.1, 0.8, 0.2, 0.6),
    max_triangles: int = 2000,
    lifetime_s: float = 0.5,
) -> Marker:
    """A TRIANGLE_LIST marker of a mesh in the model frame, placed at (R, t).

    The triangles travel inside the message, so RViz needs no access to the mesh
    file. Meshes with more than ``max_triangles`` faces are thinned to every k-th
    face: the marker is for looking, not for measuring.

    Args:
        vertices_m: V x 3 vertices in the model frame [m].
        faces: F x 3 vertex indices.
        lifetime_s: how long RViz keeps the marker without an update; 0 = forever.
    """
    v = np.asarray(vertices_m, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ArrayFormatError(f"vertices_m must be V x 3, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ArrayFormatError(f"faces must be an integer F x 3 array, got shape {f.shape} dtype {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ArrayFormatError(f"faces index vertices 0..{len(v) - 1}, got range {f.min()}..{f.max()}")
    if len(color) != 4:
        raise ArrayFormatError(f"color must be (r, g, b, a), got {tuple(color)}")
    if len(f) > max_triangles:
        f = f[:: int(np.ceil(len(f) / max_triangles))]
    tri = v[f.reshape(-1)]
    secs = int(lifetime_s)
    return Marker(
        header=copy_header(header),
        ns=ns,
        id=int(marker_id),
        type=Marker.TRIANGLE_LIST,
        action=Marker.ADD,
        pose=pose_msg(R_m2c, t_m2c),
        scale=Vector3(x=1.0, y=1.0, z=1.0),
        color=ColorRGBA(r=float(color[0]), g=float(color[1]), b=float(color[2]), a=float(color[3])),
        lifetime=Duration(sec=secs, nanosec=round((lifetime_s - secs) * 1e9)),
        points=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in tri],
    )


def marker_array(markers: Iterable[Marker], clear_first: bool = True) -> MarkerArray:
    """MarkerArray; by default led by a DELETEALL so objects no longer seen vanish."""
    out = [Marker(action=Marker.DELETEALL)] if clear_first else []
    return MarkerArray(markers=out + list(markers))
