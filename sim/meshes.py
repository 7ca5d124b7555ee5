"""Triangle meshes written as OBJ, and the round shapes URDF has no element for (or that a reader lacks).

Shared by the MJCF converter (sim.mjcf: capsule and ellipsoid geoms) and the URDF loader (sim.articulated:
``<capsule>`` visuals and collisions, which SAPIEN, Drake and PyBullet read but yourdfpy does not).
"""

from __future__ import annotations

import numpy as np

CAPSULE_SEGMENTS = 32  # around the axis
CAPSULE_RINGS = 8  # per half sphere
CREASE_ANGLE = np.radians(30)  # [rad] mesh normals are smoothed across edges flatter than this, kept sharp above


def obj_text(vertices: np.ndarray, faces: np.ndarray, vertex_normals: np.ndarray | None = None) -> str:
    """OBJ of a triangle mesh, (V, 3) vertices and (F, 3) faces, with a normal per face corner: the (V, 3)
    vertex_normals of a smooth surface where given, else smoothed across edges flatter than CREASE_ANGLE."""
    if vertex_normals is None:
        normals, corner_normals = _corner_normals(np.asarray(vertices, dtype=np.float64), faces)
    else:
        normals, corner_normals = vertex_normals, faces
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals]
    lines += [
        f"f {a + 1}//{na + 1} {b + 1}//{nb + 1} {c + 1}//{nc + 1}"
        for (a, b, c), (na, nb, nc) in zip(faces, corner_normals, strict=True)
    ]
    return "\n".join(lines) + "\n"


def _corner_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth normals that keep sharp edges: each face corner averages the normals of the faces around its vertex
    that turn less than CREASE_ANGLE from its own face, weighted by their angles at the vertex. Returns (N, 3)
    unique unit normals and (F, 3) the normal index of each corner. (MuJoCo's compiled mesh_normal is not used:
    for some meshes it holds one normal for every vertex.)"""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)
    unit = face_normals / np.maximum(np.linalg.norm(face_normals, axis=1, keepdims=True), 1e-300)
    corner_angle = np.stack([_angle(b - a, c - a), _angle(c - b, a - b), _angle(a - c, b - c)], axis=1).ravel()
    corner_vertex, corner_face = faces.ravel(), np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(corner_vertex, kind="stable")  # corners grouped by their vertex
    group_start = np.flatnonzero(np.r_[True, corner_vertex[order][1:] != corner_vertex[order][:-1]])
    group_size = np.diff(np.r_[group_start, len(order)])
    size_of = np.repeat(group_size, group_size)  # per sorted corner: how many corners share its vertex
    start_of = np.repeat(group_start, group_size)
    first = np.repeat(np.arange(len(order)), size_of)  # every (corner, corner of the same vertex) pair
    second = start_of[first] + np.arange(len(first)) - np.repeat(np.cumsum(size_of) - size_of, size_of)
    face_i, face_j = corner_face[order[first]], corner_face[order[second]]
    smooth = np.einsum("ij,ij->i", unit[face_i], unit[face_j]) >= np.cos(CREASE_ANGLE)
    normals = np.zeros((len(order), 3))
    weight = corner_angle[order[second[smooth]], None]
    np.add.at(normals, order[first[smooth]], unit[face_j[smooth]] * weight)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.maximum(length, 1e-300), [0.0, 0.0, 1.0])
    unique, index = np.unique(np.round(normals, 6), axis=0, return_inverse=True)
    return unique, index.reshape(-1, 3)


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,) [rad] angles between the rows of u and v."""
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), np.einsum("ij,ij->i", u, v))


def _revolution(profile: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed surface of revolution about z from a (K, 2) profile (rho, z) running from the top pole (rho 0)
    down to the bottom pole (rho 0); returns (V, 3) vertices and (F, 3) outward-wound faces."""
    phi = 2 * np.pi * np.arange(segments) / segments
    rings = profile[1:-1]
    ring_vertices = np.stack(
        [np.outer(rings[:, 0], np.cos(phi)), np.outer(rings[:, 0], np.sin(phi)), np.repeat(rings[:, 1:], segments, 1)],
        axis=-1,
    ).reshape(-1, 3)
    vertices = np.vstack([[0.0, 0.0, profile[0, 1]], ring_vertices, [0.0, 0.0, profile[-1, 1]]])
    top, bottom = 0, len(vertices) - 1
    j, j_next = np.arange(segments), (np.arange(segments) + 1) % segments
    faces = [np.stack([np.full(segments, top), 1 + j, 1 + j_next], axis=1)]
    for ring in range(len(rings) - 1):
        upper, lower = 1 + ring * segments, 1 + (ring + 1) * segments
        faces.append(np.stack([upper + j, lower + j, lower + j_next], axis=1))
        faces.append(np.stack([upper + j, lower + j_next, upper + j_next], axis=1))
    last = 1 + (len(rings) - 1) * segments
    faces.append(np.stack([last + j, np.full(segments, bottom), last + j_next], axis=1))
    return vertices, np.vstack(faces)


def capsule_mesh(radius: float, half_length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A capsule along z: a cylinder of the given radius and half length capped by half spheres; returns
    (V, 3) vertices, (F, 3) faces and (V, 3) its exact unit normals at the vertices."""
    theta = np.linspace(0, np.pi / 2, CAPSULE_RINGS + 1)
    top = np.stack([radius * np.sin(theta), half_length + radius * np.cos(theta)], axis=1)
    bottom = np.stack([radius * np.cos(theta), -half_length - radius * np.sin(theta)], axis=1)
    vertices, faces = _revolution(np.vstack([top, bottom]), CAPSULE_SEGMENTS)
    on_axis = np.zeros_like(vertices)
    on_axis[:, 2] = np.clip(vertices[:, 2], -half_length, half_length)  # nearest point of the capsule's segment
    return vertices, faces, (vertices - on_axis) / radius


def ellipsoid_mesh(radii) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An ellipsoid with the given (3,) semi-axes; returns vertices, faces and exact unit normals as above."""
    theta = np.linspace(0, np.pi, 2 * CAPSULE_RINGS + 1)
    unit_sphere, faces = _revolution(np.stack([np.sin(theta), np.cos(theta)], axis=1), CAPSULE_SEGMENTS)
    normals = unit_sphere / np.asarray(radii)  # the gradient of sum((x / r)^2), up to a factor
    return unit_sphere * np.asarray(radii), faces, normals / np.linalg.norm(normals, axis=1, keepdims=True)
