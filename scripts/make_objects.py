"""Generate the built-in object meshes and their metadata in ``objects/``.

Run ``python scripts/make_objects.py`` (optionally ``--out DIR``). The script is deterministic
and idempotent: running it twice writes byte-identical files.

Every mesh is written in its OBJECT frame, which for the built-in objects is the end-effector
frame E at the nominal (true) grasp: z = approach direction (out of the hand), y = finger
closing axis (fingers at y = +-grasp_width/2), x completes the right-handed frame; the hand
plane is x-z. So ``T_ee_obj_nominal`` is the identity for all three. Units: metres.

Objects (dimensions from the SCOPE paper, Sec. "Experimental setup"):

- ``hex_key``: an L of hexagonal bar, inradius 5 mm (flats facing +-y, so the fingers squeeze
  across flats), long arm 70 mm along x, short arm 40 mm along +z (both measured outside the
  bend, i.e. as bounding-box lengths), mitred corner. Grasped 20 mm from the free end of the
  long arm: the origin is on the long arm's axis, 20 mm from its free end.
- ``wrench``: an open-end wrench 100 x 25 x 10 mm (x length, z height, y thickness): a
  12 mm-tall handle with a rounded end and a 25 mm round head with a 10 mm U-shaped jaw
  opening along +x. Origin at the centre of mass (uniform density).
- ``poker``: a 4 mm radius rod along +z with a hemispherical tip, apex at z = 110 mm, plus
  the disk the paper adds at the hand centre (radius 10 mm, 10 mm thick along y, centred at
  the origin) so the rigidly mounted poker can be treated as grasped. Contact region: the
  last 20 mm of the rod.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

import manifold3d
import numpy as np
import trimesh

from scope_torch._paths import objects_dir
from scope_torch.objects import mesh_content_hash, radius_of_gyration

# circle tessellation for curved parts: 64 segments keep the facet error under
# r (1 - cos(pi / 64)) = 1.2e-3 r, i.e. < 0.02 mm for the parts below.
SEGMENTS = 64

HEX_INRADIUS = 0.005
HEX_LONG = 0.070
HEX_SHORT = 0.040
HEX_GRASP_FROM_END = 0.020

WRENCH_LENGTH = 0.100
WRENCH_HEIGHT = 0.025
WRENCH_THICKNESS = 0.010
WRENCH_HANDLE_HEIGHT = 0.012
WRENCH_JAW_OPENING = 0.010
WRENCH_JAW_DEPTH = 0.013  # from the jaw tips to the bottom of the U

POKER_RADIUS = 0.004
POKER_LENGTH = 0.110  # origin (disk centre) to tip apex
POKER_TIP_REGION = 0.020
POKER_DISK_RADIUS = 0.010
POKER_DISK_THICKNESS = 0.010


def _trimesh_from_manifold(m: manifold3d.Manifold) -> trimesh.Trimesh:
    mesh64 = m.to_mesh64()
    verts = np.asarray(mesh64.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh64.tri_verts, dtype=np.int64)
    return trimesh.Trimesh(verts, faces, process=True)


def make_hex_key() -> trimesh.Trimesh:
    """L-shaped hexagonal bar swept along a polyline with a mitred 90 degree bend.

    Cross-section in (u, y), u being the in-plane offset from the bar's axis (+z on the long
    arm, the inside of the bend): flats at y = +-inradius, corners at u = +-circumradius.
    The bend turns about y, so the flats keep facing +-y on both arms and the two prisms
    meet exactly on the 45 degree mitre plane: three rings of six vertices, all quads.
    """
    r_c = HEX_INRADIUS * 2.0 / math.sqrt(3.0)  # circumradius
    ang = np.deg2rad(np.arange(6) * 60.0)
    u = r_c * np.cos(ang)
    y = r_c * np.sin(ang)
    x_free = -HEX_GRASP_FROM_END
    x_corner = x_free + HEX_LONG - r_c  # axis of the short arm; its outer corner at x_free+70mm
    z_top = HEX_SHORT - r_c  # short arm's end; the long arm's outer face is at z = -r_c
    ring_free = np.stack([np.full(6, x_free), y, u], axis=1)
    ring_mitre = np.stack([x_corner - u, y, u], axis=1)
    ring_top = np.stack([x_corner - u, y, np.full(6, z_top)], axis=1)
    verts = np.concatenate(
        [ring_free, ring_mitre, ring_top, [[x_free, 0, 0], [x_corner, 0, z_top]]]
    )
    faces = []
    for a, b in ((0, 6), (6, 12)):
        for i in range(6):
            j = (i + 1) % 6
            faces += [[a + i, b + i, b + j], [a + i, b + j, a + j]]
    c0, c1 = 18, 19
    for i in range(6):
        j = (i + 1) % 6
        faces.append([c0, i, j])  # free-end cap, normal -x
        faces.append([c1, 12 + j, 12 + i])  # top cap, normal +z
    mesh = trimesh.Trimesh(verts, np.array(faces), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _arc(cx, cy, r, a0, a1, n):
    """n points on a circular arc, plus the arc's axis-extreme points (exact bounding box)."""
    t = np.linspace(a0, a1, n)
    lo, hi = min(a0, a1), max(a0, a1)
    quarter = np.pi / 2 * np.arange(math.ceil(lo / (np.pi / 2)), math.floor(hi / (np.pi / 2)) + 1)
    t = np.unique(np.round(np.concatenate([t, quarter]), 15))
    t = t if a1 >= a0 else t[::-1]
    # exact cos/sin at multiples of 90 degrees (np.cos(pi / 2) is 6e-17, not 0)
    c, s = np.cos(t), np.sin(t)
    k = np.isclose(t / (np.pi / 2), np.round(t / (np.pi / 2)), rtol=0, atol=1e-12)
    c[k], s[k] = np.round(c[k]), np.round(s[k])
    return np.stack([cx + r * c, cy + r * s], axis=1)


def make_wrench() -> trimesh.Trimesh:
    """Open-end wrench: 2-D profile in the x-z plane, extruded 10 mm along y."""
    r_head = WRENCH_HEIGHT / 2.0
    h_open = WRENCH_JAW_OPENING / 2.0
    # the jaw tips (where the slot edges z = +-h_open meet the head circle) sit at x = length
    tip_dx = math.sqrt(r_head**2 - h_open**2)
    cx_head = WRENCH_LENGTH - tip_dx
    a_tip = math.asin(h_open / r_head)
    # head: the circle from the upper jaw tip round to the lower one, then the U-shaped slot
    # (straight sides, semicircular bottom of radius h_open) back to the upper tip
    x_bottom = WRENCH_LENGTH - WRENCH_JAW_DEPTH + h_open  # centre of the U's round bottom
    head = np.concatenate(
        [
            _arc(cx_head, 0.0, r_head, a_tip, 2 * math.pi - a_tip, SEGMENTS + 1),
            _arc(x_bottom, 0.0, h_open, -math.pi / 2, -3 * math.pi / 2, SEGMENTS // 2 + 1),
        ]
    )
    # handle: rectangle into the head, with a semicircular end at x = 0
    r_h = WRENCH_HANDLE_HEIGHT / 2.0
    # ends inside the head (short of the U's bottom); the union removes the overlap
    x_handle_end = cx_head - r_head / 2.0
    handle = np.concatenate(
        [
            [[x_handle_end, -r_h], [x_handle_end, r_h]],
            _arc(r_h, 0.0, r_h, math.pi / 2, 3 * math.pi / 2, SEGMENTS // 2 + 1),
        ]
    )
    section = manifold3d.CrossSection([head]) + manifold3d.CrossSection([handle])
    solid = manifold3d.Manifold.extrude(section, WRENCH_THICKNESS)
    mesh = _trimesh_from_manifold(solid)
    # profile (X, Y) -> (x, z), extrusion Z -> -y: a proper rotation about x by +90 deg
    rot = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
    mesh.apply_transform(rot)
    mesh.apply_translation([0.0, WRENCH_THICKNESS / 2.0, 0.0])
    # origin at the centre of mass (the grasp is in line with it); it lies in the handle
    # (the profile is symmetric about z = 0 and the extrusion about y = 0: shift along x only)
    com = mesh.center_mass
    assert abs(com[1]) < 1e-9 and abs(com[2]) < 1e-6, com
    mesh.apply_translation([-com[0], 0.0, 0.0])
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def make_poker() -> trimesh.Trimesh:
    """Rod with a hemispherical tip along +z, unioned with the hand-centre disk (axis y)."""
    r = POKER_RADIUS
    z_cyl = POKER_LENGTH - r
    # half profile (radius, z), revolved about z: exact apex at z = POKER_LENGTH
    tip = _arc(0.0, z_cyl, r, 0.0, math.pi / 2, SEGMENTS // 4 + 1)
    tip[-1, 0] = 0.0
    profile = np.concatenate([[[0.0, 0.0], [r, 0.0]], tip])
    rod = manifold3d.CrossSection([profile]).revolve(SEGMENTS)
    disk = manifold3d.Manifold.cylinder(
        POKER_DISK_THICKNESS, POKER_DISK_RADIUS, POKER_DISK_RADIUS, SEGMENTS, True
    ).rotate((90.0, 0.0, 0.0))
    mesh = _trimesh_from_manifold(rod + disk)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _write_obj(mesh: trimesh.Trimesh, path: Path, title: str) -> None:
    text = trimesh.exchange.obj.export_obj(
        mesh,
        include_normals=False,
        include_color=False,
        include_texture=False,
        digits=9,
        header=f"{title}; generated by scripts/make_objects.py; metres, object frame = E",
    )
    path.write_text(text)


def _r(x, nd=9):
    """Round for JSON (nanometre precision) so the files are stable and readable."""
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_r(v, nd) for v in x]
    v = round(float(x), nd)
    return 0.0 if v == 0 else v


def _dumps(meta: dict) -> str:
    """JSON with each list of numbers on one line (matrix rows stay readable)."""
    text = json.dumps(meta, indent=2)
    text = re.sub(
        r"\[\s*([-0-9.e+]+(?:,\s*[-0-9.e+]+)*)\s*\]",
        lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]",
        text,
    )
    return text + "\n"


def build_all(out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    eye = np.eye(4)
    specs = {
        "hex_key": dict(
            make=make_hex_key,
            grasp_width=2 * HEX_INRADIUS,
            paper_rg=None,
            contact_region={"type": "all"},
            description=(
                "L-shaped hex key (hexagonal bar, inradius 5 mm, flats facing +-y), long arm "
                "70 mm along x, short arm 40 mm along +z at the long arm's +x end, mitred "
                "corner. Grasped across flats 20 mm from the free end of the long arm: the "
                "origin is on the long arm's axis, 20 mm from its free end (x = -0.02)."
            ),
            dimensions={
                "long_arm": HEX_LONG,
                "short_arm": HEX_SHORT,
                "inradius": HEX_INRADIUS,
                "across_corners": 4 * HEX_INRADIUS / math.sqrt(3.0),
                "grasp_from_free_end": HEX_GRASP_FROM_END,
                "lengths_measured": "outside the bend (bounding box)",
            },
        ),
        "wrench": dict(
            make=make_wrench,
            grasp_width=WRENCH_THICKNESS,
            paper_rg=0.05,
            contact_region={"type": "all"},
            description=(
                "Open-end wrench 100 x 25 x 10 mm (x length, z height, y thickness): a 12 mm "
                "tall handle with a rounded end at -x and a 25 mm round head at +x with a "
                "10 mm wide, 13 mm deep U-shaped jaw opening along +x. Grasped across its "
                "thickness in line with its centre of mass: the origin is the centre of mass "
                "(uniform density), which lies in the handle. Centred on the grasp, the head "
                "reaches z = -12.5 mm, but only at x > 23 mm, well clear of the finger pads."
            ),
            dimensions={
                "length": WRENCH_LENGTH,
                "height": WRENCH_HEIGHT,
                "thickness": WRENCH_THICKNESS,
                "handle_height": WRENCH_HANDLE_HEIGHT,
                "jaw_opening": WRENCH_JAW_OPENING,
                "jaw_depth": WRENCH_JAW_DEPTH,
            },
        ),
        "poker": dict(
            make=make_poker,
            grasp_width=POKER_DISK_THICKNESS,
            paper_rg=0.0525,
            contact_region={
                "type": "box",
                "min": [-0.05, -0.05, POKER_LENGTH - POKER_TIP_REGION],
                "max": [0.05, 0.05, POKER_LENGTH + 0.05],
                "note": "the rod's last 20 mm, hemispherical tip included",
            },
            description=(
                "Poker: a 4 mm radius rod along +z from the origin with a hemispherical tip "
                "(apex at z = 0.11 m), plus the disk the paper adds at the hand centre "
                "(radius 10 mm, 10 mm thick along y, centred at the origin) so the rigidly "
                "mounted poker can be treated as grasped. The disk is the only part reaching "
                "z = -0.01 m. Contacts only on the last 20 mm of the rod."
            ),
            dimensions={
                "rod_radius": POKER_RADIUS,
                "length": POKER_LENGTH,
                "tip_region": POKER_TIP_REGION,
                "disk_radius": POKER_DISK_RADIUS,
                "disk_thickness": POKER_DISK_THICKNESS,
            },
        ),
    }
    summary = {}
    for name, spec in specs.items():
        mesh = spec["make"]()
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, name
        mesh_file = f"{name}.obj"
        _write_obj(mesh, out / mesh_file, name)
        # metadata from the mesh as written (what load_object will see)
        shipped = trimesh.load(out / mesh_file, force="mesh", process=True)
        rg = radius_of_gyration(shipped, eye)
        lo, hi = shipped.bounds
        dims = dict(spec["dimensions"])
        dims["bounding_box"] = {"min": _r(lo), "max": _r(hi)}
        meta = {
            "name": name,
            "mesh": mesh_file,
            "T_ee_obj_nominal": eye.tolist(),
            "grasp_width": _r(spec["grasp_width"]),
            "radius_of_gyration": _r(spec["paper_rg"] if spec["paper_rg"] else rg, 6),
            "radius_of_gyration_source": "paper" if spec["paper_rg"] else "computed",
            "radius_of_gyration_computed": _r(rg, 6),
            "radius_of_gyration_definition": (
                "sqrt(I_yy / m) of the uniform-density solid about the E frame's y axis "
                "(normal to the hand plane) through the grasp point (the E origin)"
            ),
            "contact_region": spec["contact_region"],
            "description": spec["description"],
            "dimensions": {k: (_r(v) if isinstance(v, float) else v) for k, v in dims.items()},
            "mesh_sha256": mesh_content_hash(shipped),
        }
        (out / f"{name}.json").write_text(_dumps(meta))
        summary[name] = meta
    return summary


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=None, help="output folder (default: objects/)")
    args = p.parse_args(argv)
    out = args.out if args.out is not None else objects_dir()
    summary = build_all(out)
    for name, meta in summary.items():
        bb = meta["dimensions"]["bounding_box"]
        ext = np.subtract(bb["max"], bb["min"]) * 1000
        print(
            f"{name:8s} bbox {ext.round(2).tolist()} mm, grasp width {meta['grasp_width']} m, "
            f"r_G {meta['radius_of_gyration']} m (computed {meta['radius_of_gyration_computed']})"
        )


if __name__ == "__main__":
    main()
