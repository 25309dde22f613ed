"""Wavefront OBJ + MTL text of a textured mesh with one UV and normal per vertex (as glTF stores them).

Shape key: M vertices, F faces.
"""

from __future__ import annotations

import numpy as np


def _rows(prefix: str, array: np.ndarray, fmt: str) -> str:
    """One ``prefix fmt`` line per row of ``array`` [N,K] (``fmt`` has K fields), formatted in one
    %-operation: the same text as ``np.savetxt`` at 2-3x its speed (a 150k-triangle textured OBJ was 1.5 s
    of savetxt).

    >>> _rows("v", np.array([[1.0, 2.5], [3.0, 4.0]]), "%.7g %.7g").splitlines()
    ['v 1 2.5', 'v 3 4']
    """
    array = np.asarray(array)
    return (f"{prefix} {fmt}\n" * len(array)) % tuple(array.ravel().tolist())


def textured_obj_text(vertices: np.ndarray, uvs: np.ndarray, normals: np.ndarray, faces: np.ndarray,
                      mtl_name: str, material: str = "textured") -> str:
    """OBJ text of vertices [M,3], uvs [M,2] (v = 0 at the texture's bottom), normals [M,3] and faces
    [F,3] (0-based; written 1-based as ``f a/a/a b/b/b c/c/c``) using ``material`` from ``mtl_name``.

    >>> print(textured_obj_text(np.eye(3), np.zeros((3, 2)), np.ones((3, 3)), np.array([[0, 1, 2]]), "m.mtl"))
    ... # doctest: +ELLIPSIS
    # textured mesh written by mvs-recon
    mtllib m.mtl
    usemtl textured
    v 1 0 0
    ...
    f 1/1/1 2/2/2 3/3/3
    <BLANKLINE>
    """
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    m = len(vertices)
    if uvs.shape != (m, 2) or normals.shape != (m, 3) or (len(faces) and (faces.min() < 0 or faces.max() >= m)):
        raise ValueError(f"vertices [M,3], uvs [M,2], normals [M,3] and faces indexing them expected, got "
                         f"{np.shape(vertices)}, {uvs.shape}, {normals.shape}, faces up to "
                         f"{faces.max() if len(faces) else None}")
    head = f"# textured mesh written by mvs-recon\nmtllib {mtl_name}\nusemtl {material}\n"
    f1 = np.repeat(faces + 1, 3, axis=1)
    return (head + _rows("v", vertices, "%.7g %.7g %.7g") + _rows("vt", uvs, "%.7g %.7g")
            + _rows("vn", normals, "%.4g %.4g %.4g") + _rows("f", f1, "%d/%d/%d %d/%d/%d %d/%d/%d"))


def mtl_text(texture_name: str, material: str = "textured") -> str:
    """MTL text: the texture as the diffuse map, white Kd (the MTL rules multiply map_Kd by Kd) and no
    specular highlight (the photos already hold their lighting).

    >>> mtl_text("t.png").splitlines()[-1]
    'map_Kd t.png'
    """
    return (f"# textured mesh written by mvs-recon\nnewmtl {material}\n"
            "Ka 1.0 1.0 1.0\nKd 1.0 1.0 1.0\nKs 0.0 0.0 0.0\nNs 1.0\nd 1.0\nillum 1\n"
            f"map_Kd {texture_name}\n")
