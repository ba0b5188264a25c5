"""Photoreal test bed: path-traced scenes in the `sfm synth` layout, rendered by Blender's Cycles on the CPU.

Run inside Blender (Debian's `blender` 3.4, headless):

    blender -b --factory-startup -P scripts/photoreal/generate.py -- --scene facade_walk_wide --out DIR
    blender -b --factory-startup -P scripts/photoreal/generate.py -- --list
    ... -- --scene NAME --out DIR --views 3 --samples 8      (a quick preview: fewer views and samples)

Writes, like `sfm synth`: `images/NAME.png` (8-bit sRGB), `depth/NAME.npy` (float32 H x W z-depth along the
camera's optical axis at each pixel centre, 0 where the ray meets the sky), `sparse/` (COLMAP text model:
one PINHOLE camera, the true `cam_from_world` of every view, no points), `surface.npy` (N x 3 points sampled
on the true surface, area-weighted) and `scene.json` (the scene's axes, seed, settings and render times).

Every scene is deterministic from its seed: geometry, materials, camera path and Cycles' sampling seed all
come from one `random.Random`. Each scene varies one axis of what real captures vary (focal length, motion,
depth range, materials, path-tracing noise, exposure, lighting); `SCENES` says which and which half
(`tuning` or `check`) it belongs to. Defaults are chosen on the tuning half only.

The colour image is rendered with the scene's sample count, no denoiser and a 1.5 px Blackman-Harris pixel
filter; the depth is a second render with one sample per pixel through the pixel centre (filter width
0.01 px), so depth is exact at the centres and never mixes two surfaces.
"""

import array
import json
import math
import os
import random
import shutil
import struct
import sys
import time

import bpy
from mathutils import Matrix, Vector

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
TEXTURES = os.path.join(REPO, "crates", "core", "assets", "textures")

# name: (half, axis it tests, builder, settings). Settings: views, hfov_deg, width, height, samples, and
# optional exposure_stops (per-view exposure jitter, +-), shake_deg (handheld rotation jitter).
SCENES = {
    # -- 640x480 --
    "facade_walk_wide": ("tuning", "wide lens on a sideways walk along a facade with repeated windows",
                         "facade", dict(views=12, hfov_deg=74, samples=32, motion="walk")),
    "facade_walk_narrow": ("check", "narrow lens (HFOV 35) on a sideways walk along a facade",
                           "facade", dict(views=14, hfov_deg=35, samples=32, motion="walk", distance_m=24)),
    "object_forward_flat": ("tuning", "little-textured flat-shaded objects, forward motion",
                            "flat_objects", dict(views=40, hfov_deg=60, samples=24, motion="forward")),
    "object_orbit_flat": ("check", "little-textured flat-shaded objects, orbit",
                          "flat_objects", dict(views=30, hfov_deg=55, samples=24, motion="orbit")),
    "room_glossy_blank": ("check", "room with glossy objects and two blank walls, handheld walk",
                          "room", dict(views=16, hfov_deg=65, samples=48, motion="walk", shake_deg=1.5)),
    "room_textured_wide": ("tuning", "textured room, HFOV 95, forward motion with turning",
                           "room", dict(views=18, hfov_deg=95, samples=48, motion="forward", blank_walls=False)),
    "orbit_two_rings": ("tuning", "360 degree two-ring orbit of objects on textured ground",
                        "ground_objects", dict(views=24, hfov_deg=50, samples=32, motion="two_rings")),
    "ground_to_horizon": ("check", "objects on ground receding to buildings at 60 m, sky",
                          "ground_objects", dict(views=24, hfov_deg=70, samples=32, motion="forward",
                                                 far_buildings=True)),
    "tabletop_orbit": ("tuning", "table top at 1 m, photo-textured objects, orbit",
                       "tabletop", dict(views=20, hfov_deg=45, samples=32, motion="orbit")),
    "tabletop_noisy": ("check", "table top, 4 samples per pixel, no denoiser (path-tracing noise)",
                       "tabletop", dict(views=16, hfov_deg=50, samples=4, motion="orbit")),
    "street_exposure": ("tuning", "street to 60 m with exposure changing per view, handheld",
                        "street", dict(views=20, hfov_deg=65, samples=32, motion="forward",
                                       exposure_stops=0.8, shake_deg=1.0)),
    "street_telephoto": ("check", "HFOV 30 arc around a street corner at 30 m",
                         "street", dict(views=12, hfov_deg=30, samples=32, motion="arc")),
    "tiles_repeated": ("check", "repeated floor tiles and windows, sideways walk",
                       "courtyard", dict(views=15, hfov_deg=55, samples=32, motion="walk")),
    "drone_survey": ("tuning", "top-down lawnmower survey over ground and buildings at 40 m",
                     "ground_objects", dict(views=20, hfov_deg=70, samples=24, motion="survey",
                                            far_buildings=True)),
    # -- 1600x1200 --
    "facade_hires": ("tuning", "facade walk at 1600x1200", "facade",
                     dict(views=10, hfov_deg=60, samples=24, motion="walk", width=1600, height=1200)),
    "tabletop_hires": ("check", "table top orbit at 1600x1200", "tabletop",
                       dict(views=10, hfov_deg=45, samples=24, motion="orbit", width=1600, height=1200)),
    "room_hires": ("check", "room with glossy objects at 1600x1200", "room",
                   dict(views=10, hfov_deg=65, samples=32, motion="walk", width=1600, height=1200)),
    # -- the small scene the integration test reads (committed) --
    "test_facade_small": ("test", "small facade walk for the integration test", "facade",
                          dict(views=8, hfov_deg=60, samples=16, motion="walk", width=320, height=240)),
}
SEEDS = {name: 1000 + i for i, name in enumerate(SCENES)}


# ---------------------------------------------------------------- materials


def _principled(name):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    return mat, nodes, mat.node_tree.links, nodes["Principled BSDF"]


def mat_flat(rgb, roughness=0.9):
    mat, _, _, bsdf = _principled("flat")
    bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Specular"].default_value = 0.2
    return mat


def mat_glossy(rgb, roughness, metallic):
    mat, _, _, bsdf = _principled("glossy")
    bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Metallic"].default_value = metallic
    return mat


def _uv_mapping(nodes, links, scale, offset):
    coord = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = (scale, scale, scale)
    mapping.inputs["Location"].default_value = (*offset, 0.0)
    links.new(coord.outputs["UV"], mapping.inputs["Vector"])
    return mapping


def mat_photo(file, scale, rng, roughness=0.7, tint_noise=True, aperiodic=False):
    """A shipped CC0 photograph, tiled `scale` times over the UV square, its tint varied by a low-frequency
    procedural noise. A tint does not change SIFT descriptors, so the tiles still repeat exactly for a
    matcher; with `aperiodic` the lookup is also displaced by a procedural noise of about the tile's size
    (domain warping, up to about half a tile), so that no two tiles are alike. Ground planes seen up close
    need it: tiled 2-3 m apart, a gravel photograph gave consistent false matches on 70-99 % of an orbit's
    ground keypoints."""
    mat, nodes, links, bsdf = _principled("photo")
    mapping = _uv_mapping(nodes, links, scale, (rng.random(), rng.random()))
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = bpy.data.images.load(os.path.join(TEXTURES, file), check_existing=True)
    tex.extension = "REPEAT"
    lookup = mapping.outputs["Vector"]
    if aperiodic:
        warp = nodes.new("ShaderNodeTexNoise")
        warp.noise_dimensions = "4D"
        warp.inputs["W"].default_value = rng.random() * 100
        warp.inputs["Scale"].default_value = 0.9
        warp.inputs["Detail"].default_value = 3.0
        links.new(mapping.outputs["Vector"], warp.inputs["Vector"])
        centred = nodes.new("ShaderNodeVectorMath")
        centred.operation = "SUBTRACT"
        centred.inputs[1].default_value = (0.5, 0.5, 0.5)
        links.new(warp.outputs["Color"], centred.inputs[0])
        scaled = nodes.new("ShaderNodeVectorMath")
        scaled.operation = "SCALE"
        scaled.inputs["Scale"].default_value = 1.5
        links.new(centred.outputs["Vector"], scaled.inputs[0])
        shifted = nodes.new("ShaderNodeVectorMath")
        shifted.operation = "ADD"
        links.new(mapping.outputs["Vector"], shifted.inputs[0])
        links.new(scaled.outputs["Vector"], shifted.inputs[1])
        lookup = shifted.outputs["Vector"]
    links.new(lookup, tex.inputs["Vector"])
    out = tex.outputs["Color"]
    if tint_noise:
        noise = nodes.new("ShaderNodeTexNoise")
        noise.inputs["Scale"].default_value = 1.5
        noise.inputs["W"].default_value = rng.random() * 100
        noise.noise_dimensions = "4D"
        mix = nodes.new("ShaderNodeMixRGB")
        mix.blend_type = "MULTIPLY"
        mix.inputs["Fac"].default_value = 0.6
        links.new(out, mix.inputs["Color1"])
        links.new(noise.outputs["Color"], mix.inputs["Color2"])
        out = mix.outputs["Color"]
    links.new(out, bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = roughness
    return mat


def mat_procedural(rng, kind=None, scale=None):
    """Procedural texture: noise, voronoi or musgrave through a two-colour ramp, with bump."""
    kind = kind or rng.choice(["noise", "voronoi", "musgrave"])
    mat, nodes, links, bsdf = _principled("proc_" + kind)
    coord = nodes.new("ShaderNodeTexCoord")
    if kind == "noise":
        tex = nodes.new("ShaderNodeTexNoise")
        tex.inputs["Detail"].default_value = 8.0
        fac = tex.outputs["Fac"]
    elif kind == "voronoi":
        tex = nodes.new("ShaderNodeTexVoronoi")
        fac = tex.outputs["Distance"]
    else:
        tex = nodes.new("ShaderNodeTexMusgrave")
        tex.inputs["Detail"].default_value = 6.0
        fac = tex.outputs["Fac"]
    tex.inputs["Scale"].default_value = scale or rng.uniform(3, 12)
    links.new(coord.outputs["Object"], tex.inputs["Vector"])
    ramp = nodes.new("ShaderNodeValToRGB")
    c0 = [rng.uniform(0.05, 0.5) for _ in range(3)]
    c1 = [min(1.0, c + rng.uniform(0.3, 0.5)) for c in c0]
    ramp.color_ramp.elements[0].color = (*c0, 1)
    ramp.color_ramp.elements[1].color = (*c1, 1)
    links.new(fac, ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    bump = nodes.new("ShaderNodeBump")
    bump.inputs["Strength"].default_value = 0.3
    links.new(fac, bump.inputs["Height"])
    links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
    bsdf.inputs["Roughness"].default_value = rng.uniform(0.4, 0.9)
    return mat


def mat_bricks(rng, scale, mortar=0.02, tiles=False):
    """Brick or tile pattern (repeated structure) from Blender's brick texture, with colour variation."""
    mat, nodes, links, bsdf = _principled("tiles" if tiles else "bricks")
    mapping = _uv_mapping(nodes, links, scale, (rng.random(), rng.random()))
    tex = nodes.new("ShaderNodeTexBrick")
    tex.offset = 0.0 if tiles else 0.5
    tex.inputs["Mortar Size"].default_value = mortar
    tex.inputs["Brick Width"].default_value = 1.0 if tiles else 0.5
    tex.inputs["Row Height"].default_value = 1.0 if tiles else 0.25
    base = [rng.uniform(0.3, 0.7) for _ in range(3)]
    tex.inputs["Color1"].default_value = (*base, 1)
    tex.inputs["Color2"].default_value = (*[b * 0.7 for b in base], 1)
    tex.inputs["Mortar"].default_value = (0.85, 0.85, 0.82, 1)
    links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.25 if tiles else 0.8
    return mat


# ---------------------------------------------------------------- geometry


def _assign(obj, mat):
    obj.data.materials.clear()
    obj.data.materials.append(mat)
    return obj


def add_plane(size, location, rotation, mat, size_y=None):
    bpy.ops.mesh.primitive_plane_add(size=1.0, location=location, rotation=rotation)
    obj = bpy.context.active_object
    obj.scale = (size, size_y or size, 1.0)
    return _assign(obj, mat)


def add_box(dims, location, mat, rotation_z=0.0):
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=location, rotation=(0, 0, rotation_z))
    obj = bpy.context.active_object
    obj.scale = dims
    return _assign(obj, mat)


def add_shape(rng, location, size, mat, smooth):
    kind = rng.choice(["ico", "cyl", "cone", "torus", "box", "uv"])
    loc = (location[0], location[1], location[2] + size / 2)
    if kind == "ico":
        bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=1 if not smooth else 3, radius=size / 2, location=loc)
    elif kind == "cyl":
        bpy.ops.mesh.primitive_cylinder_add(vertices=8 if not smooth else 32, radius=size / 2.5, depth=size,
                                            location=loc)
    elif kind == "cone":
        bpy.ops.mesh.primitive_cone_add(vertices=7 if not smooth else 32, radius1=size / 2, depth=size,
                                        location=loc)
    elif kind == "torus":
        bpy.ops.mesh.primitive_torus_add(major_radius=size / 2.5, minor_radius=size / 7,
                                         major_segments=12 if not smooth else 48,
                                         minor_segments=6 if not smooth else 16,
                                         location=(loc[0], loc[1], location[2] + size / 7))
    elif kind == "box":
        bpy.ops.mesh.primitive_cube_add(size=size * 0.8, location=(loc[0], loc[1], location[2] + size * 0.4))
    else:
        bpy.ops.mesh.primitive_uv_sphere_add(segments=10 if not smooth else 32, ring_count=6 if not smooth else 16,
                                             radius=size / 2, location=loc)
    obj = bpy.context.active_object
    obj.rotation_euler[2] = rng.uniform(0, 2 * math.pi)
    if smooth:
        bpy.ops.object.shade_smooth()
    else:
        bpy.ops.object.shade_flat()
    return _assign(obj, mat)


def building(rng, x0, y0, width, depth, height, facing_y, window_mat, wall_mat, floor_h=3.0):
    """A block with a grid of identical recessed windows on the face that looks along -y (facing_y < 0)
    or +y: repeated structure, as on real facades."""
    add_box((width, depth, height), (x0, y0, height / 2), wall_mat)
    face_y = y0 + facing_y * depth / 2
    cols = max(1, int(width / 2.5))
    rows = max(1, int((height - 1.0) / floor_h))
    for r in range(rows):
        for c in range(cols):
            x = x0 - width / 2 + (c + 0.5) * width / cols
            z = 1.2 + r * floor_h + floor_h * 0.35
            add_box((1.1, 0.12, 1.5), (x, face_y + facing_y * 0.03, z), window_mat)


# ---------------------------------------------------------------- worlds and lights


def world_sky(rng, strength=1.0):
    world = bpy.data.worlds.new("sky")
    bpy.context.scene.world = world
    world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    sky = nodes.new("ShaderNodeTexSky")
    sky.sky_type = "NISHITA"
    sky.sun_elevation = math.radians(rng.uniform(25, 55))
    sky.sun_rotation = rng.uniform(0, 2 * math.pi)
    sky.air_density = rng.uniform(0.8, 2.0)
    sky.dust_density = rng.uniform(0.5, 3.0)
    sky.sun_disc = False  # the sun is a lamp (sharp shadows, less noise); the sky lights the rest
    bg = nodes["Background"]
    bg.inputs["Strength"].default_value = 0.25 * strength
    links.new(sky.outputs["Color"], bg.inputs["Color"])
    return sky


def add_sun(direction_deg, energy):
    bpy.ops.object.light_add(type="SUN", rotation=tuple(math.radians(a) for a in direction_deg))
    bpy.context.active_object.data.energy = energy
    bpy.context.active_object.data.angle = math.radians(1.0)


def add_area(location, size, energy):
    bpy.ops.object.light_add(type="AREA", location=location)
    light = bpy.context.active_object
    light.data.size = size
    light.data.energy = energy
    return light


# ---------------------------------------------------------------- scenes


def build_facade(rng, s):
    world_sky(rng)
    add_sun((rng.uniform(40, 60), 0, rng.uniform(-60, 60)), 3.0)
    ground = add_plane(200, (0, 0, 0), (0, 0, 0), mat_photo("gravel.jpg", 60, rng))
    ground.data.uv_layers.active.name = "UV"
    window = mat_glossy((0.05, 0.07, 0.1), 0.05, 0.0)
    for i, x in enumerate([-24, -8, 8, 24]):
        wall = mat_bricks(rng, 6) if i % 2 == 0 else mat_photo(rng.choice(["brick.jpg", "gravel.jpg"]), 5, rng)
        building(rng, x, 10, 15.5, 8, rng.uniform(9, 16), -1, window, wall)
    # (mat_bricks(rng, 6) on a 15.5 m face: bricks of ~1.3 m x 0.6 m, coarse as on large blocks.)
    for k in range(6):
        add_shape(rng, (rng.uniform(-20, 20), rng.uniform(2, 5), 0), rng.uniform(0.6, 1.4),
                  mat_procedural(rng), smooth=True)
    return dict(center=Vector((0, 10, 4)), distance=s.get("distance_m", 14))


def build_flat_objects(rng, s):
    world_sky(rng, 0.8)
    add_sun((50, 0, 30), 2.5)
    add_plane(60, (0, 0, 0), (0, 0, 0), mat_flat((0.55, 0.55, 0.5)))
    palette = [(0.8, 0.2, 0.15), (0.2, 0.5, 0.8), (0.9, 0.8, 0.3), (0.3, 0.7, 0.35), (0.7, 0.7, 0.75),
               (0.45, 0.3, 0.6)]
    for k in range(14):
        ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 3.5)
        add_shape(rng, (r * math.cos(ang), r * math.sin(ang), 0), rng.uniform(0.4, 1.2),
                  mat_flat(rng.choice(palette)), smooth=False)
    return dict(center=Vector((0, 0, 0.5)), distance=7)


def build_room(rng, s):
    world_sky(rng, 0.3)
    w, d, h = 7.0, 6.0, 2.8
    blank = s.get("blank_walls", True)
    floor = mat_photo("gravel.jpg", 6, rng) if not blank else mat_bricks(rng, 8, tiles=True)
    add_plane(w, (0, 0, 0), (0, 0, 0), floor, size_y=d)
    add_plane(w, (0, 0, h), (math.pi, 0, 0), mat_flat((0.9, 0.9, 0.88)), size_y=d)
    white = mat_flat((0.85, 0.85, 0.82))
    walls = [((0, d / 2, h / 2), (math.pi / 2, 0, 0), w), ((0, -d / 2, h / 2), (-math.pi / 2, 0, 0), w),
             ((w / 2, 0, h / 2), (math.pi / 2, 0, math.pi / 2), d), ((-w / 2, 0, h / 2), (math.pi / 2, 0, -math.pi / 2), d)]
    for i, (loc, rot, size) in enumerate(walls):
        mat = white if (blank and i in (1, 2)) else (mat_photo(rng.choice(["brick.jpg", "coffee.jpg", "chelsea.jpg"]), 2, rng)
                                                      if i % 2 == 0 else mat_procedural(rng, scale=2))
        add_plane(size, loc, rot, mat, size_y=h)
    # A window opening's light and ceiling lamps.
    add_area((0, 0, h - 0.05), 2.0, 300)
    add_area((-2, 1.5, h - 0.05), 1.0, 120)
    # Furniture: a table, boxes with photos, glossy and metallic objects.
    add_box((1.6, 0.9, 0.05), (0.8, 1.2, 0.75), mat_photo("coffee.jpg", 1, rng, tint_noise=False))
    for lx, ly in [(0.1, 0.85), (1.5, 0.85), (0.1, 1.55), (1.5, 1.55)]:
        add_box((0.05, 0.05, 0.75), (lx, ly, 0.375), mat_flat((0.2, 0.15, 0.1)))
    for k in range(5):
        add_shape(rng, (rng.uniform(0.2, 1.4), rng.uniform(0.9, 1.5), 0.775), rng.uniform(0.12, 0.3),
                  mat_glossy([rng.uniform(0.2, 0.9) for _ in range(3)], rng.uniform(0.03, 0.15),
                             rng.choice([0.0, 1.0])), smooth=True)
    for k in range(4):
        add_box((rng.uniform(0.4, 0.8), rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.9)),
                (rng.uniform(-3, -1.5), rng.uniform(-2.5, 2.5), 0.3),
                mat_photo(rng.choice(["astronaut.jpg", "rocket.jpg", "chelsea.jpg"]), 1, rng, tint_noise=False))
    return dict(center=Vector((0, 0, 1.3)), distance=2.5, room=(w, d, h))


def build_ground_objects(rng, s):
    world_sky(rng)
    add_sun((rng.uniform(35, 55), 0, rng.uniform(0, 360)), 3.5)
    add_plane(400, (0, 0, 0), (0, 0, 0), mat_photo("grass.jpg", 120, rng, aperiodic=True))
    add_plane(12, (0, 0, 0.01), (0, 0, 0), mat_photo("gravel.jpg", 6, rng, aperiodic=True))
    for k in range(10):
        ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(0.5, 4.5)
        add_shape(rng, (r * math.cos(ang), r * math.sin(ang), 0.01), rng.uniform(0.5, 1.5),
                  mat_procedural(rng) if k % 2 else mat_photo(rng.choice(["astronaut.jpg", "coffee.jpg",
                                                                          "rocket.jpg"]), 1, rng), smooth=True)
    if s.get("far_buildings"):
        window = mat_glossy((0.05, 0.07, 0.1), 0.05, 0.0)
        near, far = (14, 30) if s["motion"] == "survey" else (35, 60)
        for k in range(8):
            ang = 2 * math.pi * k / 8 + rng.uniform(-0.2, 0.2)
            r = rng.uniform(near, far)
            building(rng, r * math.cos(ang), r * math.sin(ang), rng.uniform(8, 14), 8, rng.uniform(8, 20), -1,
                     window, mat_bricks(rng, 16) if k % 2 else mat_procedural(rng, scale=2.5))
    return dict(center=Vector((0, 0, 0.5)), distance=8)


def build_tabletop(rng, s):
    world_sky(rng, 0.5)
    add_area((0.5, -0.5, 2.0), 1.5, 200)
    add_area((-1.0, 1.0, 1.8), 0.8, 60)
    add_plane(8, (0, 0, 0), (0, 0, 0), mat_flat((0.6, 0.6, 0.6)))
    add_box((1.2, 0.8, 0.04), (0, 0, 0.73), mat_photo("coffee.jpg", 2, rng))
    top = 0.75
    for k in range(9):
        ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(0.02, 0.32)
        mat = (mat_photo(rng.choice(["astronaut.jpg", "chelsea.jpg", "rocket.jpg", "brick.jpg"]), 1, rng)
               if k % 3 else mat_procedural(rng, scale=30))
        add_shape(rng, (r * math.cos(ang), 0.7 * r * math.sin(ang), top), rng.uniform(0.06, 0.16), mat,
                  smooth=k % 2 == 0)
    return dict(center=Vector((0, 0, top + 0.05)), distance=0.9)


def build_street(rng, s):
    world_sky(rng)
    add_sun((rng.uniform(35, 60), 0, rng.uniform(0, 360)), 3.5)
    add_plane(300, (0, 0, 0), (0, 0, 0), mat_photo("gravel.jpg", 80, rng, aperiodic=True))
    add_plane(8, (0, 30, 0.01), (0, 0, 0), mat_bricks(rng, 40, tiles=True), size_y=80)
    window = mat_glossy((0.05, 0.07, 0.1), 0.05, 0.0)
    for side in (-1, 1):
        y = 0.0
        while y < 70:
            wdt = rng.uniform(8, 14)
            building(rng, side * 12, y + wdt / 2, 8, wdt, rng.uniform(8, 20), 1, window,
                     mat_bricks(rng, 16) if rng.random() < 0.5 else mat_procedural(rng, scale=2.5))
            y += wdt + rng.uniform(0.5, 3)
    for k in range(8):
        add_shape(rng, (rng.uniform(-3.5, 3.5), rng.uniform(4, 50), 0.01), rng.uniform(0.5, 1.2),
                  mat_procedural(rng), smooth=True)
    return dict(center=Vector((0, 30, 3)), distance=30)


def build_courtyard(rng, s):
    world_sky(rng)
    add_sun((50, 0, 120), 3.0)
    add_plane(40, (0, 0, 0), (0, 0, 0), mat_bricks(rng, 30, mortar=0.04, tiles=True))
    window = mat_glossy((0.1, 0.12, 0.15), 0.1, 0.0)
    building(rng, 0, 9, 24, 4, 9, -1, window, mat_bricks(rng, 14, tiles=True))
    building(rng, -13, 0, 4, 20, 9, 1, window, mat_bricks(rng, 16))
    for k in range(5):
        add_box((0.5, 0.5, 0.5), (rng.uniform(-6, 6), rng.uniform(1, 5), 0.25), mat_bricks(rng, 2, tiles=True))
    return dict(center=Vector((0, 9, 1.0)), distance=10)


BUILDERS = dict(facade=build_facade, flat_objects=build_flat_objects, room=build_room,
                ground_objects=build_ground_objects, tabletop=build_tabletop, street=build_street,
                courtyard=build_courtyard)


# ---------------------------------------------------------------- camera paths


def look_at(eye, target):
    direction = Vector(target) - Vector(eye)
    return direction.to_track_quat("-Z", "Y").to_matrix().to_4x4()


def camera_path(rng, builder, s, info):
    """(eye, target) per view for the scene's motion, in world metres."""
    n, c, dist = s["views"], info["center"], info["distance"]
    motion = s["motion"]
    path = []
    for i in range(n):
        t = i / max(1, n - 1)
        if builder == "room":
            w, d, h = info["room"]
            if motion == "walk":
                eye = Vector((-1.5 + 3.0 * t, -1.8, 1.5))
                target = Vector((0.2 + 1.0 * t, 1.5, 0.9))
            else:
                ang = -0.6 + 1.6 * t
                eye = Vector((-2.2 + 2.5 * t, -2.0 + 1.2 * t, 1.45))
                target = eye + Vector((math.sin(ang), math.cos(ang), -0.25)) * 2
        elif motion == "walk":
            # The camera pans towards the middle as it walks (about +-15 degrees at the ends), as a person
            # filming a facade does. A pure translation would leave the focal length unobservable: scaling
            # f and every depth together changes no image.
            span = 0.9 * dist
            eye = Vector((c.x - span / 2 + span * t, c.y - dist, 1.7))
            target = Vector((c.x + 0.4 * (eye.x - c.x), c.y, min(c.z, 3.0)))
        elif motion == "forward":
            if builder == "street":
                # Looking around while walking (yaw about +-8 degrees), not a pure translation.
                eye = Vector((rng.uniform(-0.3, 0.3), 2 + 18 * t, 1.6))
                target = Vector((3.0 * math.sin(1.5 * math.pi * t), eye.y + 20, 1.8))
            elif builder == "ground_objects":
                eye = Vector((0.0, -14 + 8 * t, 1.7))
                target = Vector((4.0 * math.sin(2 * math.pi * t), 40.0, 1.0))
            else:
                eye = Vector((0.3 * math.sin(3 * t), -dist - 1.0 + 4.0 * t, 1.2))
                target = Vector((0.0, 4.0, 0.3))
        elif motion == "orbit":
            ang = 2 * math.pi * i / n
            eye = c + Vector((dist * math.cos(ang), dist * math.sin(ang), 0.45 * dist))
            target = c
        elif motion == "two_rings":
            half = n // 2
            ring = 0 if i < half else 1
            k = i if ring == 0 else i - half
            ang = 2 * math.pi * k / half + ring * math.pi / half
            r, z = (dist, 0.35 * dist) if ring == 0 else (0.75 * dist, 0.8 * dist)
            eye = c + Vector((r * math.cos(ang), r * math.sin(ang), z))
            target = c
        elif motion == "arc":
            # +-10 degrees at 30 m keeps the eye inside the street (|x| < 6 m; the buildings start at 8 m).
            ang = math.radians(-10 + 20 * t)
            eye = c + Vector((dist * math.sin(ang), -dist * math.cos(ang), -1.2))
            target = c
        elif motion == "survey":
            # ~70 % overlap between strips and along them at 35 m (HFOV 70: a 49 m x 37 m footprint).
            cols = 4
            row, col = divmod(i, cols)
            if row % 2:
                col = cols - 1 - col
            eye = Vector((-21 + 14 * col, -20 + 10 * row, 35.0))
            target = eye + Vector((0.05, 0.25, -1.0))
        else:
            raise ValueError(f"unknown motion {motion}")
        path.append((eye, target))
    return path


def solid_containing(eye):
    """The name of the first box-like mesh (extent > 5 cm on every axis) whose world bounding box holds
    `eye`, or None: a camera inside a building renders black frames and no error."""
    for obj in bpy.data.objects:
        if obj.type != "MESH":
            continue
        corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
        lo = [min(c[k] for c in corners) for k in range(3)]
        hi = [max(c[k] for c in corners) for k in range(3)]
        if all(hi[k] - lo[k] > 0.05 for k in range(3)) and all(lo[k] < eye[k] < hi[k] for k in range(3)):
            return obj.name
    return None


def cam_from_world_colmap(matrix_world):
    """COLMAP's world-to-camera (x right, y down, z forward) of a Blender camera (x right, y up, -z view)."""
    r_world_from_cam = matrix_world.to_3x3()
    flip = Matrix(((1, 0, 0), (0, -1, 0), (0, 0, -1)))
    r = flip @ r_world_from_cam.transposed()
    t = -(r @ matrix_world.translation)
    return r, t


# ---------------------------------------------------------------- output


def write_npy_f32(path, rows, cols, values):
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (%d, %d), }" % (rows, cols)
    pad = 64 - (10 + len(header) + 1) % 64
    header = header + " " * pad + "\n"
    # Written beside and renamed, so a render stopped mid-write leaves no truncated file to resume from.
    with open(path + ".part", "wb") as f:
        f.write(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode("latin1"))
        f.write(array.array("f", values).tobytes())
    os.replace(path + ".part", path)


def write_colmap_model(dir_, width, height, fx, poses, names):
    os.makedirs(dir_, exist_ok=True)
    with open(os.path.join(dir_, "cameras.txt"), "w") as f:
        f.write("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        f.write(f"1 PINHOLE {width} {height} {fx:.10g} {fx:.10g} {width / 2:.10g} {height / 2:.10g}\n")
    with open(os.path.join(dir_, "images.txt"), "w") as f:
        f.write("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[] as (X, Y, POINT3D_ID)\n")
        for i, ((r, t), name) in enumerate(zip(poses, names)):
            q = r.to_quaternion()
            if q.w < 0:
                q = -q
            f.write(f"{i + 1} {q.w:.12g} {q.x:.12g} {q.y:.12g} {q.z:.12g} {t.x:.12g} {t.y:.12g} {t.z:.12g} 1 {name}\n\n")
    with open(os.path.join(dir_, "points3D.txt"), "w") as f:
        f.write("# 3D point list with one line of data per point:\n")


def sample_surface(rng, count):
    """Area-weighted points on every mesh's triangles, world coordinates (the true surface for cloud scores)."""
    tris = []
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for obj in bpy.context.scene.objects:
        if obj.type != "MESH":
            continue
        mesh = obj.evaluated_get(depsgraph).to_mesh()
        mesh.calc_loop_triangles()
        mw = obj.matrix_world
        verts = [mw @ v.co for v in mesh.vertices]
        for tri in mesh.loop_triangles:
            a, b, c = (verts[k] for k in tri.vertices)
            area = (b - a).cross(c - a).length / 2
            if area > 0:
                tris.append((area, a, b, c))
        obj.evaluated_get(depsgraph).to_mesh_clear()
    total = sum(t[0] for t in tris)
    cumulative, acc = [], 0.0
    for t in tris:
        acc += t[0] / total
        cumulative.append(acc)
    import bisect
    out = []
    for _ in range(count):
        _, a, b, c = tris[min(len(tris) - 1, bisect.bisect_left(cumulative, rng.random()))]
        u, v = rng.random(), rng.random()
        if u + v > 1:
            u, v = 1 - u, 1 - v
        p = a + (b - a) * u + (c - a) * v
        out.extend((p.x, p.y, p.z))
    return out


def read_depth_exr(path, width, height):
    img = bpy.data.images.load(path)
    pixels = array.array("f", [0.0]) * (width * height * 4)
    img.pixels.foreach_get(pixels)
    bpy.data.images.remove(img)
    rows = []
    for y in range(height - 1, -1, -1):  # Blender's rows run bottom to top.
        row = pixels[y * width * 4:(y + 1) * width * 4:4]
        rows.extend(0.0 if (d > 1.0e6 or d != d) else d for d in row)
    return rows


def setup_render(scene, width, height):
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.render.resolution_x = width
    scene.render.resolution_y = height
    scene.render.resolution_percentage = 100
    scene.render.use_persistent_data = True
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.max_bounces = 4
    scene.cycles.diffuse_bounces = 2
    scene.cycles.glossy_bounces = 2
    scene.cycles.transmission_bounces = 0
    scene.cycles.caustics_reflective = False
    scene.cycles.caustics_refractive = False
    scene.view_settings.view_transform = "Filmic"
    scene.view_settings.look = "None"
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.color_depth = "8"
    scene.view_layers[0].use_pass_z = True


def depth_nodes(scene, tmp_dir):
    scene.use_nodes = True
    tree = scene.node_tree
    for n in list(tree.nodes):
        tree.nodes.remove(n)
    rl = tree.nodes.new("CompositorNodeRLayers")
    comp = tree.nodes.new("CompositorNodeComposite")
    tree.links.new(rl.outputs["Image"], comp.inputs["Image"])
    out = tree.nodes.new("CompositorNodeOutputFile")
    out.base_path = tmp_dir
    out.format.file_format = "OPEN_EXR"
    out.format.color_depth = "32"
    out.format.color_mode = "RGB"
    out.file_slots[0].path = "depth_"
    tree.links.new(rl.outputs["Depth"], out.inputs[0])
    return out


def render_scene(name, out_dir, overrides):
    half, axis, builder, s = SCENES[name]
    s = dict(s, **overrides)
    seed = SEEDS[name]
    rng = random.Random(seed)
    width, height = s.get("width", 640), s.get("height", 480)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    setup_render(scene, width, height)
    info = BUILDERS[builder](rng, s)
    cam_data = bpy.data.cameras.new("cam")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = 36.0
    cam_data.lens = 18.0 / math.tan(math.radians(s["hfov_deg"]) / 2)
    cam_data.clip_start = 0.02
    cam_data.clip_end = 1.0e4
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    fx = cam_data.lens / cam_data.sensor_width * width

    for sub in ("images", "depth", "sparse"):
        os.makedirs(os.path.join(out_dir, sub), exist_ok=True)
    tmp_dir = os.path.join(out_dir, ".tmp")
    os.makedirs(tmp_dir, exist_ok=True)
    out_node = depth_nodes(scene, tmp_dir)

    shake = s.get("shake_deg", 0.0)
    exposure = s.get("exposure_stops", 0.0)
    poses, names, exposures, times = [], [], [], []
    for i, (eye, target) in enumerate(camera_path(rng, builder, s, info)):
        m = look_at(eye, target)
        if shake:
            jitter = Matrix.Rotation(math.radians(rng.gauss(0, shake)), 4, "X") @ \
                     Matrix.Rotation(math.radians(rng.gauss(0, shake)), 4, "Y") @ \
                     Matrix.Rotation(math.radians(rng.gauss(0, shake / 2)), 4, "Z")
            m = m @ jitter
            eye = eye + Vector((rng.gauss(0, 0.02), rng.gauss(0, 0.02), rng.gauss(0, 0.02))) * info["distance"]
        m.translation = eye
        inside = solid_containing(eye)
        if inside is not None:
            raise SystemExit(f"{name}: view {i} at {tuple(round(v, 2) for v in eye)} is inside {inside}")
        cam.matrix_world = m
        bpy.context.view_layer.update()
        image_name = f"frame_{i:04d}"
        names.append(image_name + ".png")
        poses.append(cam_from_world_colmap(cam.matrix_world))
        ev = rng.uniform(-exposure, exposure) if exposure else 0.0
        exposures.append(ev)
        depth_path = os.path.join(out_dir, "depth", image_name + ".npy")
        time_path = os.path.join(tmp_dir, f"seconds_{i:04d}.txt")
        if os.path.exists(depth_path) and os.path.exists(time_path):
            # Resumed: this view was rendered by an earlier, stopped run (the depth is written last).
            with open(time_path) as f:
                times.append(float(f.read()))
            print(f"[photoreal] {name} view {i + 1}/{s['views']}: kept from an earlier run", flush=True)
            continue
        start = time.time()
        # Colour: the scene's samples, 1.5 px filter, its exposure.
        scene.cycles.samples = s["samples"]
        scene.cycles.seed = seed * 1000 + i
        scene.cycles.filter_width = 1.5
        scene.view_settings.exposure = ev
        out_node.mute = True
        scene.render.filepath = os.path.join(out_dir, "images", image_name + ".png")
        bpy.ops.render.render(write_still=True)
        # Depth: one sample through each pixel centre.
        scene.cycles.samples = 1
        scene.cycles.filter_width = 0.01
        out_node.mute = False
        scene.render.filepath = os.path.join(tmp_dir, "discard.png")
        bpy.ops.render.render(write_still=False)
        exr = os.path.join(tmp_dir, "depth_%04d.exr" % scene.frame_current)
        depth = read_depth_exr(exr, width, height)
        os.remove(exr)
        times.append(time.time() - start)
        with open(time_path, "w") as f:
            f.write(f"{times[-1]:.2f}")
        write_npy_f32(depth_path, height, width, depth)
        print(f"[photoreal] {name} view {i + 1}/{s['views']}: {times[-1]:.1f} s", flush=True)

    write_colmap_model(os.path.join(out_dir, "sparse"), width, height, fx, poses, names)
    surface = sample_surface(rng, 100_000)
    write_npy_f32(os.path.join(out_dir, "surface.npy"), len(surface) // 3, 3, surface)
    meta = dict(scene=name, half=half, axis=axis, builder=builder, seed=seed, width=width, height=height,
                hfov_deg=s["hfov_deg"], focal_px=fx, samples=s["samples"], motion=s["motion"],
                exposure_ev=exposures, shake_deg=shake, views=s["views"],
                seconds_per_view=[round(t, 2) for t in times], blender=bpy.app.version_string)
    with open(os.path.join(out_dir, "scene.json"), "w") as f:
        json.dump(meta, f, indent=1)
    shutil.rmtree(tmp_dir, ignore_errors=True)


def main():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    if "--list" in argv:
        for name, (half, axis, builder, s) in SCENES.items():
            print(f"{name}\t{half}\t{s.get('width', 640)}x{s.get('height', 480)}\t{s['views']}\t{axis}")
        return
    args = dict(zip(argv[::2], argv[1::2]))
    if "--scene" not in args or "--out" not in args:
        sys.exit("usage: blender -b -P generate.py -- --scene NAME --out DIR   (or -- --list)")
    if args["--scene"] not in SCENES:
        sys.exit(f"unknown scene {args['--scene']}; --list shows them")
    overrides = {k: int(args["--" + k]) for k in ("views", "samples") if "--" + k in args}
    render_scene(args["--scene"], os.path.abspath(args["--out"]), overrides)


if __name__ == "__main__":
    main()
