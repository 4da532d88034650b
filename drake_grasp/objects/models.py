"""The household object model database: generation, files on disk, and the loader API.

Each model lives in ``models/objects/<name>/`` as

* ``<name>.obj``: the watertight surface mesh in metres, in the object frame O (origin at the centre of
  the footprint on the table, lowest point at z = 0, z up; z is the symmetry axis of a rotationally
  symmetric model; a mug's or pitcher's handle points along +x);
* ``<name>.sdf``: an SDFormat 1.9 model with one link (:data:`LINK_NAME`) whose mass and inertia are
  computed from the mesh at the class's density, a visual and a rigid-hydroelastic collision both
  referencing the OBJ;
* ``meta.json``: class, symmetry, dimensions, widths, mass properties, generator parameters and the
  mesh's SHA-256.

``models/objects/manifest.json`` lists every model and the fixed 25-model test set (the rest is the
training set). Regenerate everything, byte for byte, with::

    python -m drake_grasp.objects.models --regenerate [--out DIR]
"""

from __future__ import annotations

import argparse
import difflib
import functools
import hashlib
import json
import math
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError

from drake_grasp import paths
from drake_grasp.objects import shapes as sg

FORMAT_VERSION = 1
GENERATOR = "drake_grasp.objects.models"
#: Name of the single link of every object model SDF.
LINK_NAME = "body"
#: Maximum opening of the PR2 gripper (m); an object is graspable across if some width fits.
GRIPPER_MAX_OPENING = 0.09
#: Decimal places of vertex coordinates in the OBJ files (0.1 micrometre).
OBJ_DIGITS = 7
#: Decimal places of the vertex normals in the OBJ files.
NORMAL_DIGITS = 3
#: Lowest height (m) at which a horizontal section counts for ``min_section_width`` (half a pad).
SECTION_MIN_HEIGHT = 0.012

MANIFEST_NAME = "manifest.json"
META_NAME = "meta.json"


# ---------------------------------------------------------------------------------------------------
# Errors


class ModelDatabaseError(ValueError):
    """A manifest.json or meta.json is missing or malformed (the message names the file)."""


class UnknownModelError(KeyError):
    """No model of that name; the message lists the closest names."""

    def __init__(self, name: str, known: Iterable[str]):
        known = sorted(known)
        self.name = name
        self.suggestions = difflib.get_close_matches(name, known, n=5, cutoff=0.4)
        if self.suggestions:
            hint = "did you mean " + ", ".join(repr(s) for s in self.suggestions) + "?"
        else:
            hint = f"{len(known)} models are known, e.g. " + ", ".join(known[:5])
        self.message = f"unknown object model {name!r}; {hint}"
        super().__init__(self.message)

    def __str__(self) -> str:  # KeyError would quote the whole message
        return self.message


# ---------------------------------------------------------------------------------------------------
# Classes and the catalogue


@dataclass(frozen=True)
class ClassInfo:
    """Physical defaults of an object class."""

    density: float  # kg/m^3 (effective: contents included for filled containers)
    material: str
    mu_static: float
    mu_dynamic: float
    rgba: tuple[float, float, float, float]


CLASSES: dict[str, ClassInfo] = {
    "can": ClassInfo(1000.0, "steel can, filled (effective density)", 0.5, 0.4, (0.78, 0.16, 0.12, 1.0)),
    "bottle": ClassInfo(850.0, "plastic or glass bottle, partly filled (effective)", 0.5, 0.4, (0.20, 0.55, 0.32, 1.0)),
    "jar": ClassInfo(1000.0, "glass jar with lid, filled (effective)", 0.5, 0.4, (0.80, 0.58, 0.25, 1.0)),
    "mug": ClassInfo(2300.0, "ceramic", 0.6, 0.5, (0.92, 0.90, 0.84, 1.0)),
    "cup": ClassInfo(700.0, "paper or plastic (effective, thick wall)", 0.6, 0.5, (0.86, 0.76, 0.56, 1.0)),
    "tumbler": ClassInfo(2500.0, "glass", 0.5, 0.4, (0.66, 0.82, 0.88, 1.0)),
    "wine_glass": ClassInfo(2500.0, "glass", 0.5, 0.4, (0.74, 0.84, 0.94, 1.0)),
    "bowl": ClassInfo(2300.0, "ceramic", 0.6, 0.5, (0.34, 0.50, 0.76, 1.0)),
    "box": ClassInfo(200.0, "cardboard box with contents (effective)", 0.6, 0.5, (0.82, 0.66, 0.40, 1.0)),
    "vase": ClassInfo(2000.0, "ceramic", 0.6, 0.5, (0.60, 0.30, 0.50, 1.0)),
    "pitcher": ClassInfo(1200.0, "plastic", 0.5, 0.4, (0.50, 0.72, 0.80, 1.0)),
}


@dataclass(frozen=True)
class ModelSpec:
    """One catalogue entry: which generator, with which parameters, at which density."""

    name: str
    object_class: str
    generator: str  # function name in drake_grasp.objects.shapes
    parameters: Mapping[str, Any]
    density: float | None = None  # None: the class default
    description: str = ""


def _can(name, radius, height, desc, density=None):
    return ModelSpec(name, "can", "can", dict(radius=radius, height=height), density, desc)


def _bottle(name, r, h, sz, sl, rn, rc, hc, desc, waist=0.0, density=None):
    p = dict(radius=r, height=h, shoulder_z=sz, shoulder_length=sl, neck_radius=rn, cap_radius=rc, cap_height=hc, waist=waist)
    return ModelSpec(name, "bottle", "bottle", p, density, desc)


def _jar(name, r, h, sz, rn, rl, hl, desc, belly=0.0, density=None):
    p = dict(radius=r, height=h, shoulder_z=sz, neck_radius=rn, lid_radius=rl, lid_height=hl, belly=belly)
    return ModelSpec(name, "jar", "jar", p, density, desc)


def _box(name, dx, dy, dz, edge, density, desc):
    return ModelSpec(name, "box", "box", dict(dx=dx, dy=dy, dz=dz, edge_radius=edge), density, desc)


def _open(name, cls, zs, rs, wall, base, desc, density=None, **kw):
    p = dict(knots_z=list(zs), knots_r=list(rs), wall=wall, base=base, **kw)
    return ModelSpec(name, cls, "open_container", p, density, desc)


def _cup(name, rb, rt, h, desc, **kw):
    kw = {"recess": 0.006, "recess_inset": 0.003, "base_round": 0.0015, **kw}
    return _open(name, "cup", [0.0, h], [rb, rt], kw.pop("wall", 0.003), kw.pop("base", 0.009), desc, **kw)


def _tumbler(name, zs, rs, base, desc, **kw):
    kw = {"base_round": 0.002, "inner_fillet": 0.006, **kw}
    return _open(name, "tumbler", zs, rs, kw.pop("wall", 0.0035), base, desc, **kw)


def _bowl(name, rb, rim, h, desc, wall=0.005, **kw):
    zs = [0.0, 0.15 * h, 0.45 * h, h]
    rs = [rb, rb + 0.45 * (rim - rb), rb + 0.85 * (rim - rb), rim]
    kw = {"recess": 0.003, "recess_inset": 0.005, "inner_fillet": 0.01, **kw}
    return _open(name, "bowl", zs, rs, wall, kw.pop("base", 0.007), desc, **kw)


def _vase(name, zs, rs, desc, density=None, wall=0.004):
    return _open(name, "vase", zs, rs, wall, 0.008, desc, density, recess=0.002, recess_inset=0.004)


def _handled(name, cls, zs, rs, wall, base, top, bottom, reach, thick, width, desc, density=None, **kw):
    p = dict(
        knots_z=list(zs),
        knots_r=list(rs),
        wall=wall,
        base=base,
        handle_top=top,
        handle_bottom=bottom,
        handle_reach=reach,
        handle_thickness=thick,
        handle_width=width,
        **kw,
    )
    return ModelSpec(name, cls, "handled_container", p, density, desc)


def _mug(name, zs, rs, top, bottom, reach, desc, wall=0.005, base=0.008, thick=0.009, width=0.013, **kw):
    kw = {"recess": 0.003, "recess_inset": 0.004, **kw}
    return _handled(name, "mug", zs, rs, wall, base, top, bottom, reach, thick, width, desc, **kw)


def _pitcher(name, zs, rs, top, bottom, reach, desc, density=None, spout=0.01, thick=0.011, width=0.016):
    return _handled(
        name, "pitcher", zs, rs, 0.0045, 0.007, top, bottom, reach, thick, width, desc, density,
        spout=spout, recess=0.002, recess_inset=0.004,
    )


def _wine(name, rf, stem_r, stem_h, rb, depth, rim, desc, foot_t=0.004):
    p = dict(
        foot_radius=rf, foot_thickness=foot_t, stem_radius=stem_r, stem_height=stem_h,
        bowl_radius=rb, bowl_depth=depth, rim_fraction=rim, wall=0.003,
    )
    return ModelSpec(name, "wine_glass", "wine_glass", p, None, desc)


CATALOGUE: tuple[ModelSpec, ...] = (
    # cans: radius, height
    _can("can_tuna", 0.043, 0.040, "flat tuna can"),
    _can("can_pet_food", 0.0375, 0.038, "small flat pet-food can"),
    _can("can_tomato_paste", 0.027, 0.083, "small tomato-paste can"),
    _can("can_soup", 0.0335, 0.101, "soup can"),
    _can("can_beans", 0.0375, 0.110, "15 oz bean can"),
    _can("can_soda", 0.033, 0.122, "355 ml soda can"),
    _can("can_soda_sleek", 0.029, 0.146, "330 ml sleek can"),
    _can("can_energy_slim", 0.0265, 0.135, "250 ml slim can"),
    _can("can_tallboy", 0.033, 0.157, "473 ml tall can"),
    _can("can_coffee", 0.050, 0.140, "ground-coffee can, too wide to grasp across", density=550.0),
    # bottles: radius, height, shoulder z, shoulder length, neck radius, cap radius, cap height
    _bottle("bottle_water_small", 0.029, 0.165, 0.105, 0.035, 0.013, 0.0145, 0.016, "330 ml water bottle", waist=0.0015),
    _bottle("bottle_water", 0.0325, 0.215, 0.135, 0.050, 0.013, 0.015, 0.018, "500 ml water bottle", waist=0.002),
    _bottle("bottle_water_large", 0.042, 0.270, 0.175, 0.060, 0.0145, 0.0165, 0.020, "1 l water bottle, half full", waist=0.0025, density=650.0),
    _bottle("bottle_sports", 0.036, 0.235, 0.140, 0.050, 0.018, 0.0195, 0.025, "sports drink bottle", waist=0.004),
    _bottle("bottle_juice", 0.038, 0.220, 0.150, 0.040, 0.019, 0.021, 0.020, "juice bottle"),
    _bottle("bottle_ketchup", 0.034, 0.195, 0.120, 0.045, 0.012, 0.021, 0.028, "sauce bottle with flip cap"),
    _bottle("bottle_wine", 0.0375, 0.300, 0.180, 0.060, 0.0145, 0.0155, 0.045, "empty wine bottle", density=450.0),
    _bottle("bottle_beer", 0.030, 0.230, 0.120, 0.060, 0.012, 0.0135, 0.012, "330 ml beer bottle", density=1100.0),
    _bottle("bottle_sauce_small", 0.024, 0.140, 0.085, 0.030, 0.010, 0.0115, 0.015, "small hot-sauce bottle", density=1100.0),
    _bottle("bottle_soy", 0.027, 0.180, 0.110, 0.045, 0.011, 0.0125, 0.020, "soy-sauce bottle"),
    # jars: radius, height, shoulder z, neck radius, lid radius, lid height
    _jar("jar_spice", 0.022, 0.100, 0.080, 0.019, 0.0205, 0.014, "spice jar", density=700.0),
    _jar("jar_baby_food", 0.030, 0.065, 0.045, 0.026, 0.0275, 0.010, "baby-food jar"),
    _jar("jar_jam_small", 0.029, 0.075, 0.055, 0.025, 0.027, 0.011, "small jam jar", density=1200.0),
    _jar("jar_jam", 0.034, 0.095, 0.070, 0.030, 0.032, 0.012, "jam jar", density=1200.0),
    _jar("jar_honey", 0.033, 0.110, 0.075, 0.025, 0.027, 0.014, "bellied honey jar", belly=0.004, density=1300.0),
    _jar("jar_mason_half", 0.036, 0.095, 0.070, 0.032, 0.0345, 0.013, "half-pint mason jar"),
    _jar("jar_mason", 0.039, 0.130, 0.100, 0.034, 0.0355, 0.014, "pint mason jar"),
    _jar("jar_peanut_butter", 0.044, 0.120, 0.095, 0.040, 0.0425, 0.018, "peanut-butter jar", density=850.0),
    _jar("jar_pickle_large", 0.055, 0.170, 0.135, 0.048, 0.050, 0.020, "large pickle jar, too wide to grasp across", density=500.0),
    # mugs: wall knots, handle top / bottom attachment heights, handle reach beyond the wall
    _mug("mug_classic", [0.0, 0.095], [0.041, 0.041], 0.075, 0.020, 0.025, "classic straight mug"),
    _mug("mug_small", [0.0, 0.060], [0.029, 0.031], 0.047, 0.016, 0.018, "espresso cup with handle", wall=0.004, base=0.006, thick=0.007, width=0.010, recess=0.002),
    _mug("mug_kids", [0.0, 0.080], [0.034, 0.035], 0.062, 0.020, 0.022, "small mug", wall=0.0045, base=0.007, thick=0.008, width=0.012, recess=0.002),
    _mug("mug_tall", [0.0, 0.120], [0.039, 0.040], 0.100, 0.030, 0.028, "tall latte mug", thick=0.0095, width=0.014),
    _mug("mug_tapered", [0.0, 0.100], [0.035, 0.043], 0.080, 0.025, 0.026, "mug flaring towards the rim"),
    _mug("mug_squat", [0.0, 0.075], [0.044, 0.044], 0.058, 0.020, 0.022, "squat mug"),
    _mug("mug_wide", [0.0, 0.090], [0.047, 0.047], 0.070, 0.022, 0.026, "wide mug, too wide to grasp across the body"),
    _mug("mug_thin", [0.0, 0.100], [0.038, 0.038], 0.080, 0.024, 0.024, "thin-walled porcelain mug", wall=0.0035, base=0.006, thick=0.007, width=0.011),
    _mug("mug_barrel", [0.0, 0.050, 0.100], [0.037, 0.042, 0.038], 0.080, 0.025, 0.025, "barrel-shaped mug"),
    # cups (no handle): bottom radius, top radius, height
    _cup("cup_paper_small", 0.026, 0.036, 0.085, "8 oz paper cup"),
    _cup("cup_paper", 0.029, 0.040, 0.110, "12 oz paper cup"),
    _cup("cup_paper_large", 0.030, 0.044, 0.135, "16 oz paper cup"),
    _cup("cup_plastic", 0.030, 0.046, 0.120, "party cup, rim wider than the gripper"),
    _cup("cup_straight", 0.034, 0.037, 0.090, "straight plastic cup"),
    _cup("cup_tall", 0.028, 0.036, 0.150, "tall plastic cup"),
    _open("cup_tea", "cup", [0.0, 0.030, 0.060], [0.024, 0.034, 0.040], 0.004, 0.006, "handleless ceramic tea cup", density=2300.0, recess=0.002, recess_inset=0.003),
    # tumblers (glass): wall knots, base thickness
    _tumbler("tumbler_shot", [0.0, 0.060], [0.021, 0.025], 0.012, "shot glass"),
    _tumbler("tumbler_juice", [0.0, 0.095], [0.029, 0.032], 0.010, "juice glass"),
    _tumbler("tumbler_rocks", [0.0, 0.085], [0.037, 0.041], 0.012, "rocks glass"),
    _tumbler("tumbler_water", [0.0, 0.115], [0.033, 0.038], 0.010, "water glass"),
    _tumbler("tumbler_highball", [0.0, 0.150], [0.031, 0.034], 0.012, "highball glass"),
    _tumbler("tumbler_pint", [0.0, 0.150], [0.030, 0.043], 0.010, "pint glass"),
    _tumbler("tumbler_stemless", [0.0, 0.040, 0.120], [0.028, 0.042, 0.034], 0.008, "stemless wine glass"),
    # wine glasses: foot radius, stem radius, stem height, bowl radius, bowl depth, rim fraction
    _wine("wine_glass_red", 0.040, 0.0045, 0.075, 0.045, 0.110, 0.45, "red-wine glass"),
    _wine("wine_glass_white", 0.035, 0.004, 0.070, 0.038, 0.090, 0.50, "white-wine glass"),
    _wine("wine_glass_flute", 0.033, 0.004, 0.080, 0.027, 0.110, 0.60, "champagne flute"),
    _wine("wine_glass_coupe", 0.036, 0.0045, 0.090, 0.050, 0.040, 0.0, "champagne coupe"),
    _wine("wine_glass_port", 0.030, 0.004, 0.050, 0.030, 0.070, 0.50, "small port glass"),
    _wine("wine_glass_goblet", 0.040, 0.007, 0.050, 0.045, 0.090, 0.30, "goblet with a thick stem", foot_t=0.005),
    # bowls: base radius, rim radius, height
    _bowl("bowl_dip", 0.022, 0.0375, 0.035, "small dipping bowl", wall=0.004, base=0.006, recess=0.002),
    _open("bowl_ramekin", "bowl", [0.0, 0.045], [0.040, 0.043], 0.005, 0.007, "ramekin", recess=0.002, recess_inset=0.004),
    _bowl("bowl_small", 0.030, 0.055, 0.050, "small bowl"),
    _bowl("bowl_rice", 0.030, 0.060, 0.060, "rice bowl"),
    _bowl("bowl_deep", 0.035, 0.070, 0.085, "deep bowl"),
    _bowl("bowl_cereal", 0.038, 0.075, 0.065, "cereal bowl"),
    _bowl("bowl_soup", 0.040, 0.080, 0.055, "wide soup bowl"),
    _bowl("bowl_serving", 0.050, 0.095, 0.080, "serving bowl", wall=0.0055),
    # boxes: dx, dy, dz, edge radius, effective density
    _box("box_gelatin", 0.085, 0.070, 0.028, 0.0, 580.0, "gelatin box"),
    _box("box_pudding", 0.110, 0.089, 0.035, 0.0, 550.0, "pudding box"),
    _box("box_tea", 0.130, 0.075, 0.070, 0.003, 150.0, "tea box"),
    _box("box_butter", 0.125, 0.065, 0.065, 0.0, 470.0, "butter box"),
    _box("box_sugar", 0.090, 0.040, 0.175, 0.0, 800.0, "sugar box"),
    _box("box_cracker", 0.160, 0.060, 0.210, 0.004, 205.0, "cracker box"),
    _box("box_cereal_small", 0.140, 0.050, 0.200, 0.004, 200.0, "small cereal box"),
    _box("box_cereal", 0.190, 0.070, 0.280, 0.005, 130.0, "cereal box"),
    _box("box_tissue", 0.115, 0.115, 0.130, 0.008, 80.0, "tissue box, too wide to grasp across"),
    _box("box_large", 0.150, 0.120, 0.100, 0.006, 250.0, "large box, too wide to grasp across"),
    # vases: wall knots
    _vase("vase_bud", [0.0, 0.040, 0.110, 0.150], [0.025, 0.030, 0.012, 0.016], "bud vase"),
    _vase("vase_squat", [0.0, 0.050, 0.100, 0.120], [0.040, 0.050, 0.030, 0.032], "squat vase"),
    _vase("vase_cylinder", [0.0, 0.200], [0.040, 0.040], "glass cylinder vase", density=2500.0),
    _vase("vase_round", [0.0, 0.070, 0.150, 0.180], [0.035, 0.060, 0.025, 0.035], "round vase with a narrow neck"),
    _vase("vase_tall", [0.0, 0.080, 0.200, 0.250], [0.035, 0.045, 0.025, 0.035], "tall vase", wall=0.0035),
    _vase("vase_trumpet", [0.0, 0.060, 0.200], [0.035, 0.025, 0.050], "trumpet vase"),
    # pitchers: wall knots, handle top / bottom, reach
    _pitcher("pitcher_creamer", [0.0, 0.040, 0.100], [0.035, 0.038, 0.036], 0.080, 0.035, 0.022, "ceramic creamer", density=2300.0, spout=0.008, thick=0.008, width=0.011),
    _pitcher("pitcher_milk", [0.0, 0.060, 0.160], [0.042, 0.044, 0.042], 0.135, 0.060, 0.030, "milk jug"),
    _pitcher("pitcher_jug", [0.0, 0.050, 0.120, 0.180], [0.050, 0.056, 0.048, 0.050], 0.155, 0.085, 0.030, "bellied jug, too wide to grasp across"),
    _pitcher("pitcher_water", [0.0, 0.060, 0.140, 0.200, 0.220], [0.060, 0.066, 0.056, 0.056, 0.060], 0.190, 0.120, 0.035, "large water pitcher, too wide to grasp across"),
    _pitcher("pitcher_beer", [0.0, 0.200], [0.050, 0.052], 0.165, 0.075, 0.040, "glass beer pitcher, too wide to grasp across", density=2500.0),
)

#: The fixed test set (25 models covering every class). Everything else is the training set.
TEST_SET: tuple[str, ...] = (
    "can_soup", "can_tuna", "can_soda_sleek",
    "bottle_water", "bottle_beer", "bottle_ketchup",
    "jar_jam", "jar_mason",
    "mug_classic", "mug_tall", "mug_tapered",
    "cup_paper", "cup_plastic",
    "tumbler_water", "tumbler_pint",
    "wine_glass_white", "wine_glass_goblet",
    "bowl_cereal", "bowl_small",
    "box_cracker", "box_tea", "box_large",
    "vase_tall", "vase_round",
    "pitcher_milk",
)


def catalogue() -> dict[str, ModelSpec]:
    """The catalogue of generated models, by name."""
    return {spec.name: spec for spec in CATALOGUE}


# ---------------------------------------------------------------------------------------------------
# Deterministic formatting


def _num(x: float, sig: int = 9) -> float:
    """A float rounded to ``sig`` significant digits (for stable JSON); -0.0 becomes 0.0."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"non-finite number {x}")
    if x == 0.0:
        return 0.0
    return float(f"{x:.{sig}g}") + 0.0


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _num(obj)
    return obj


def dump_json(obj: Any) -> str:
    """Stable JSON text: sorted keys, 2-space indent, floats at 9 significant digits, final newline."""
    return json.dumps(_jsonable(obj), sort_keys=True, indent=2, ensure_ascii=True) + "\n"


def _f(x: float) -> str:
    return f"{_num(x):.9g}"


def quantize_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh with vertices rounded to :data:`OBJ_DIGITS` decimals, exactly as the OBJ will store it."""
    verts = np.round(np.asarray(mesh.vertices, dtype=np.float64), OBJ_DIGITS) + 0.0
    return trimesh.Trimesh(verts, np.asarray(mesh.faces, dtype=np.int64), process=False)


def obj_text(mesh: trimesh.Trimesh, name: str) -> str:
    """OBJ text of a (quantized) mesh: vertices, per-vertex normals and triangles, fixed precision.

    Drake's VTK renderer refuses OBJ files without normals, so every vertex carries its (area-weighted)
    normal; faces reference the normal of the same index (``f a//a b//b c//c``).
    """
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    normals = np.round(np.asarray(mesh.vertex_normals, dtype=np.float64), NORMAL_DIGITS) + 0.0
    faces = np.asarray(mesh.faces, dtype=np.int64) + 1
    vfmt = f"v %.{OBJ_DIGITS}f %.{OBJ_DIGITS}f %.{OBJ_DIGITS}f"
    nfmt = f"vn %.{NORMAL_DIGITS}f %.{NORMAL_DIGITS}f %.{NORMAL_DIGITS}f"
    lines = [f"# drake_grasp object model {name} (metres, object frame O)"]
    lines += [vfmt % tuple(v) for v in verts.tolist()]
    lines += [nfmt % tuple(n) for n in normals.tolist()]
    lines += ["f %d//%d %d//%d %d//%d" % (a, a, b, b, c, c) for a, b, c in faces.tolist()]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------
# Geometry facts recorded in meta.json


def _hull_widths(points_xy: np.ndarray) -> tuple[float, float]:
    """(min, max) width over all horizontal directions of a 2-D point set."""
    pts = np.unique(np.round(np.asarray(points_xy, dtype=np.float64), 9), axis=0)
    if len(pts) < 3:
        span = float(np.ptp(pts, axis=0).max()) if len(pts) else 0.0
        return 0.0, span
    try:
        hull = ConvexHull(pts)
    except QhullError:  # collinear
        span = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        return 0.0, span
    h = pts[hull.vertices]
    edges = np.roll(h, -1, axis=0) - h
    normals = np.column_stack([-edges[:, 1], edges[:, 0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    proj = h @ normals.T
    min_width = float((proj.max(axis=0) - proj.min(axis=0)).min())
    diff = h[:, None, :] - h[None, :, :]
    max_width = float(np.sqrt((diff**2).sum(-1)).max())
    return min_width, max_width


def horizontal_widths(mesh: trimesh.Trimesh) -> tuple[float, float]:
    """(min, max) over horizontal directions of the width of the mesh's projection onto the table."""
    return _hull_widths(np.asarray(mesh.vertices)[:, :2])


def min_section_width(mesh: trimesh.Trimesh, step: float = 0.005) -> float:
    """Smallest width of a horizontal cross-section between :data:`SECTION_MIN_HEIGHT` and the top.

    This is what a side grasp closes on (a wine glass's stem, a tapered cup's lower part).
    """
    top = float(mesh.bounds[1, 2])
    lo = min(SECTION_MIN_HEIGHT, 0.5 * top)
    heights = np.arange(lo, top - 0.002, step)
    if len(heights) == 0:
        heights = np.array([0.5 * top])
    best = math.inf
    for z in heights:
        try:
            seg = trimesh.intersections.mesh_plane(mesh, [0.0, 0.0, 1.0], [0.0, 0.0, float(z)])
        except (AssertionError, ValueError, IndexError):  # degenerate triangles exactly on the plane
            continue
        if len(seg) < 2:
            continue
        w, _ = _hull_widths(seg.reshape(-1, 3)[:, :2])
        if w > 0:
            best = min(best, w)
    return float(best if math.isfinite(best) else horizontal_widths(mesh)[0])


def mesh_sha256(obj_bytes: bytes) -> str:
    return hashlib.sha256(obj_bytes).hexdigest()


def physical_properties(mesh: trimesh.Trimesh, density: float) -> dict[str, Any]:
    """Mass, volume, centre of mass and inertia about it (axes of O) of a closed mesh."""
    props = trimesh.triangles.mass_properties(mesh.triangles, density=density)
    mass = float(props["mass"])
    volume = float(props["volume"])
    if not (volume > 0 and mass > 0):
        raise ValueError("mesh encloses no positive volume")
    # snap round-off (e.g. the off-axis centre of mass of a symmetric model) to exact zeros
    com = np.asarray(props["center_mass"], float)
    com[np.abs(com) < 1e-7 * float(np.max(mesh.extents))] = 0.0
    inertia = np.asarray(props["inertia"], float)
    inertia[np.abs(inertia) < 1e-7 * float(np.trace(inertia))] = 0.0
    return {
        "mass": mass,
        "volume": volume,
        "center_of_mass": (com + 0.0).tolist(),
        "inertia": (inertia + 0.0).tolist(),
    }


# ---------------------------------------------------------------------------------------------------
# Writing a model folder (shared with drake_grasp.objects.user_mesh)


def sdf_text(
    name: str,
    mass: float,
    center_of_mass: Sequence[float],
    inertia: Sequence[Sequence[float]],
    rgba: Sequence[float],
    mu_static: float,
    mu_dynamic: float,
) -> str:
    """SDFormat 1.9 model: one link, inertia at the centre of mass, mesh visual and hydroelastic collision."""
    i = np.asarray(inertia, float)
    c = center_of_mass
    uri = f"{name}.obj"
    return f"""<?xml version="1.0"?>
<sdf version="1.9" xmlns:drake="http://drake.mit.edu">
  <model name="{name}">
    <link name="{LINK_NAME}">
      <inertial>
        <pose>{_f(c[0])} {_f(c[1])} {_f(c[2])} 0 0 0</pose>
        <mass>{_f(mass)}</mass>
        <inertia>
          <ixx>{_f(i[0, 0])}</ixx>
          <ixy>{_f(i[0, 1])}</ixy>
          <ixz>{_f(i[0, 2])}</ixz>
          <iyy>{_f(i[1, 1])}</iyy>
          <iyz>{_f(i[1, 2])}</iyz>
          <izz>{_f(i[2, 2])}</izz>
        </inertia>
      </inertial>
      <visual name="visual">
        <geometry>
          <mesh>
            <uri>{uri}</uri>
          </mesh>
        </geometry>
        <material>
          <diffuse>{" ".join(_f(v) for v in rgba)}</diffuse>
        </material>
      </visual>
      <collision name="collision">
        <geometry>
          <mesh>
            <uri>{uri}</uri>
          </mesh>
        </geometry>
        <drake:proximity_properties>
          <drake:rigid_hydroelastic/>
          <drake:mu_dynamic>{_f(mu_dynamic)}</drake:mu_dynamic>
          <drake:mu_static>{_f(mu_static)}</drake:mu_static>
        </drake:proximity_properties>
      </collision>
    </link>
  </model>
</sdf>
"""


def write_model(
    directory: Path,
    name: str,
    mesh: trimesh.Trimesh,
    object_class: str,
    density: float,
    symmetric: bool,
    *,
    open_top: bool = False,
    wall_thickness: float | None = None,
    material: str = "",
    mu_static: float = 0.5,
    mu_dynamic: float = 0.4,
    rgba: Sequence[float] = (0.7, 0.7, 0.7, 1.0),
    description: str = "",
    generator: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``<name>.obj``, ``<name>.sdf`` and ``meta.json`` for a closed mesh already in frame O.

    The mesh is quantized to the OBJ's precision first, so every recorded number (mass, inertia,
    widths, hash) describes exactly the stored file. Returns the meta dictionary.
    """
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name):
        raise ValueError(f"invalid model name {name!r} (letters, digits, '_', '-', '.')")
    if mu_static < mu_dynamic:
        raise ValueError("mu_static must be >= mu_dynamic")
    mesh = quantize_mesh(mesh)
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise ValueError(f"{name}: mesh is not a closed, outward-wound volume")
    obj = obj_text(mesh, name).encode("ascii")
    phys = physical_properties(mesh, density)
    lo, hi = mesh.bounds
    min_w, max_w = horizontal_widths(mesh)
    sec_w = min_section_width(mesh)
    meta: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "name": name,
        "object_class": object_class,
        "description": description,
        "symmetric": bool(symmetric),
        "symmetry_axis": [0.0, 0.0, 1.0] if symmetric else None,
        "dimensions": (hi - lo).tolist(),
        "bounds": [lo.tolist(), hi.tolist()],
        "max_horizontal_width": max_w,
        "min_horizontal_width": min_w,
        "min_section_width": sec_w,
        "gripper_max_opening": GRIPPER_MAX_OPENING,
        "graspable_width": bool(sec_w <= GRIPPER_MAX_OPENING),
        "open_top": bool(open_top),
        "wall_thickness": wall_thickness,
        "rim_pinchable": bool(open_top and wall_thickness is not None and wall_thickness <= GRIPPER_MAX_OPENING),
        "material": material,
        "density": density,
        "mass": phys["mass"],
        "volume": phys["volume"],
        "center_of_mass": phys["center_of_mass"],
        "inertia": phys["inertia"],
        "friction": {"mu_static": mu_static, "mu_dynamic": mu_dynamic},
        "rgba": list(rgba),
        "mesh": {
            "file": f"{name}.obj",
            "sha256": mesh_sha256(obj),
            "vertices": int(len(mesh.vertices)),
            "faces": int(len(mesh.faces)),
        },
        "sdf": f"{name}.sdf",
        "link_name": LINK_NAME,
        "generator": dict(generator or {}),
    }
    if extra:
        meta.update(extra)
    sdf = sdf_text(name, phys["mass"], phys["center_of_mass"], phys["inertia"], rgba, mu_static, mu_dynamic)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / f"{name}.obj").write_bytes(obj)
    (directory / f"{name}.sdf").write_bytes(sdf.encode("ascii"))
    meta_text = dump_json(meta)
    (directory / META_NAME).write_bytes(meta_text.encode("ascii"))
    return json.loads(meta_text)


# ---------------------------------------------------------------------------------------------------
# Generation


def build_mesh(spec: ModelSpec) -> sg.Shape:
    """Run the generator of a catalogue entry."""
    fn = getattr(sg, spec.generator)
    return fn(**spec.parameters)


def generate_model(spec: ModelSpec, out_dir: Path, test: bool = False) -> "ObjectModel":
    """Generate one catalogue model into ``out_dir/<name>/``."""
    info = CLASSES[spec.object_class]
    shape = build_mesh(spec)
    density = spec.density if spec.density is not None else info.density
    material = info.material if spec.density is None else f"{info.material}; density set per model"
    directory = Path(out_dir) / spec.name
    meta = write_model(
        directory,
        spec.name,
        shape.mesh,
        spec.object_class,
        density,
        shape.symmetric,
        open_top=shape.open_top,
        wall_thickness=shape.wall_thickness,
        material=material,
        mu_static=info.mu_static,
        mu_dynamic=info.mu_dynamic,
        rgba=info.rgba,
        description=spec.description,
        generator={"module": GENERATOR, "function": f"shape_generators.{spec.generator}", "parameters": dict(spec.parameters)},
    )
    return ObjectModel.from_meta(meta, directory, test_set=test)


def manifest_dict(models: Sequence["ObjectModel"]) -> dict[str, Any]:
    names = sorted(m.name for m in models)
    test = sorted(TEST_SET)
    classes: dict[str, list[str]] = {}
    for m in sorted(models, key=lambda m: m.name):
        classes.setdefault(m.object_class, []).append(m.name)
    return {
        "format_version": FORMAT_VERSION,
        "generator": GENERATOR,
        "gripper_max_opening": GRIPPER_MAX_OPENING,
        "models": [
            {"name": m.name, "object_class": m.object_class, "directory": m.name, "test_set": m.name in TEST_SET}
            for m in sorted(models, key=lambda m: m.name)
        ],
        "classes": classes,
        "test_set": test,
        "train_set": [n for n in names if n not in TEST_SET],
    }


def generate_database(out_dir: Path | None = None, names: Iterable[str] | None = None) -> list["ObjectModel"]:
    """Generate every catalogue model (or only ``names``) and the manifest into ``out_dir``.

    ``out_dir`` defaults to the repository's ``models/objects``. Model folders in ``out_dir`` that hold a
    ``meta.json`` written by this generator but are no longer in the catalogue are removed. With
    ``names`` only those models are written, and the manifest is left alone.
    """
    out_dir = Path(out_dir) if out_dir is not None else default_objects_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = catalogue()
    missing = set(TEST_SET) - set(specs)
    if missing:
        raise RuntimeError(f"test set names not in the catalogue: {sorted(missing)}")
    if names is not None:
        chosen = []
        for n in names:
            if n not in specs:
                raise UnknownModelError(n, specs)
            chosen.append(specs[n])
    else:
        chosen = list(specs.values())
    models = [generate_model(spec, out_dir, spec.name in TEST_SET) for spec in chosen]
    if names is None:
        for child in sorted(out_dir.iterdir()):
            meta_path = child / META_NAME
            if child.is_dir() and child.name not in specs and meta_path.is_file():
                try:
                    stale = json.loads(meta_path.read_text()).get("generator", {}).get("module") == GENERATOR
                except (OSError, ValueError, AttributeError):
                    stale = False
                if stale:
                    shutil.rmtree(child)
        (out_dir / MANIFEST_NAME).write_bytes(dump_json(manifest_dict(models)).encode("ascii"))
    load_database.cache_clear()
    return models


def default_objects_dir() -> Path:
    """``paths.objects_dir()``, or the checkout's ``models/objects`` if the database does not exist yet."""
    try:
        return paths.objects_dir()
    except FileNotFoundError:
        return Path(paths.__file__).resolve().parent.parent / "models" / "objects"


# ---------------------------------------------------------------------------------------------------
# Loader API


@dataclass(frozen=True)
class ObjectModel:
    """A model of the database (or a prepared user mesh): its facts and where its files are."""

    name: str
    object_class: str
    symmetric: bool
    symmetry_axis: tuple[float, float, float] | None
    dimensions: tuple[float, float, float]
    mass: float
    test_set: bool
    directory: Path
    min_horizontal_width: float = field(default=math.nan, compare=False)
    max_horizontal_width: float = field(default=math.nan, compare=False)
    graspable_width: bool = field(default=True, compare=False)
    open_top: bool = field(default=False, compare=False)

    @property
    def mesh_path(self) -> Path:
        return self.directory / f"{self.name}.obj"

    @property
    def sdf_path(self) -> Path:
        return self.directory / f"{self.name}.sdf"

    @property
    def meta_path(self) -> Path:
        return self.directory / META_NAME

    @property
    def link_name(self) -> str:
        return LINK_NAME

    def meta(self) -> dict[str, Any]:
        """The full meta.json of the model."""
        return _read_meta(self.meta_path)

    def load_mesh(self) -> trimesh.Trimesh:
        """The model's mesh in frame O (vertices and faces exactly as stored)."""
        try:
            mesh = trimesh.load(self.mesh_path, file_type="obj", force="mesh", process=False)
        except FileNotFoundError:
            raise ModelDatabaseError(f"{self.mesh_path}: mesh file is missing") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ModelDatabaseError(f"{self.mesh_path}: no triangles in the mesh file")
        return mesh

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], directory: Path, test_set: bool = False, source: Path | None = None) -> "ObjectModel":
        where = source or Path(directory) / META_NAME
        try:
            axis = meta["symmetry_axis"]
            return cls(
                name=str(meta["name"]),
                object_class=str(meta["object_class"]),
                symmetric=bool(meta["symmetric"]),
                symmetry_axis=None if axis is None else tuple(float(a) for a in axis),
                dimensions=tuple(float(d) for d in meta["dimensions"]),
                mass=float(meta["mass"]),
                test_set=bool(test_set),
                directory=Path(directory),
                min_horizontal_width=float(meta.get("min_horizontal_width", math.nan)),
                max_horizontal_width=float(meta.get("max_horizontal_width", math.nan)),
                graspable_width=bool(meta.get("graspable_width", True)),
                open_top=bool(meta.get("open_top", False)),
            )
        except KeyError as exc:
            raise ModelDatabaseError(f"{where}: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ModelDatabaseError(f"{where}: malformed field ({exc})") from None

    @classmethod
    def from_directory(cls, directory: Path, test_set: bool = False) -> "ObjectModel":
        """Load a model folder (``meta.json`` beside the OBJ and SDF) without a manifest."""
        directory = Path(directory)
        meta = _read_meta(directory / META_NAME)
        model = cls.from_meta(meta, directory, test_set)
        for p in (model.mesh_path, model.sdf_path):
            if not p.is_file():
                raise ModelDatabaseError(f"{directory / META_NAME}: names model {model.name!r} but {p.name} is missing")
        return model


def _read_json(path: Path, what: str) -> Any:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ModelDatabaseError(
            f"{path}: {what} not found (regenerate with `python -m drake_grasp.objects.models --regenerate`)"
        ) from None
    except OSError as exc:
        raise ModelDatabaseError(f"{path}: cannot read {what}: {exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelDatabaseError(f"{path}: {what} is not valid JSON ({exc})") from None


def _read_meta(path: Path) -> dict[str, Any]:
    meta = _read_json(path, "model meta.json")
    if not isinstance(meta, dict):
        raise ModelDatabaseError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def _root(root: Path | None) -> Path:
    return Path(root) if root is not None else paths.objects_dir()


@functools.lru_cache(maxsize=8)
def _load_database_cached(root: str, stamp: int) -> dict[str, ObjectModel]:
    root_path = Path(root)
    manifest_path = root_path / MANIFEST_NAME
    manifest = _read_json(manifest_path, "object model manifest")
    if not isinstance(manifest, dict):
        raise ModelDatabaseError(f"{manifest_path}: expected a JSON object")
    for key in ("models", "test_set", "train_set"):
        if not isinstance(manifest.get(key), list):
            raise ModelDatabaseError(f"{manifest_path}: missing or non-list field {key!r}")
    test = set(manifest["test_set"])
    models: dict[str, ObjectModel] = {}
    for i, entry in enumerate(manifest["models"]):
        if not isinstance(entry, dict) or "name" not in entry:
            raise ModelDatabaseError(f"{manifest_path}: models[{i}] has no 'name'")
        name = str(entry["name"])
        directory = root_path / str(entry.get("directory", name))
        meta_path = directory / META_NAME
        meta = _read_meta(meta_path)
        model = ObjectModel.from_meta(meta, directory, name in test, source=meta_path)
        if model.name != name:
            raise ModelDatabaseError(f"{meta_path}: name {model.name!r} does not match the manifest entry {name!r}")
        models[name] = model
    unknown = (test | set(manifest["train_set"])) - set(models)
    if unknown:
        raise ModelDatabaseError(f"{manifest_path}: test/train sets name unknown models {sorted(unknown)}")
    return models


def load_database(root: Path | None = None, *, include_user: bool | None = None) -> dict[str, ObjectModel]:
    """All models of the database, by name (cached; reloaded if the manifest changes).

    ``root`` is the folder holding ``manifest.json``; it defaults to :func:`paths.objects_dir`.
    ``include_user`` (default: when ``root`` is None) adds the user's own models
    (:mod:`drake_grasp.objects.user_models`) after the built-in ones; a user model never replaces a
    built-in model of the same name.
    """
    root_path = _root(root).resolve()
    try:
        stamp = (root_path / MANIFEST_NAME).stat().st_mtime_ns
    except FileNotFoundError:
        stamp = -1
    models = dict(_load_database_cached(str(root_path), stamp))
    # Issue 16: the user database joins the built-in one (built-in first, never shadowed).
    if include_user if include_user is not None else root is None:
        from drake_grasp.objects.user_models import load_user_database

        for name, model in load_user_database().items():
            models.setdefault(name, model)
    return models


load_database.cache_clear = _load_database_cached.cache_clear  # type: ignore[attr-defined]


def get_model(name: str, root: Path | None = None) -> ObjectModel:
    """One model by name; :class:`UnknownModelError` (listing the closest names) if there is none."""
    db = load_database(root)
    try:
        return db[name]
    except KeyError:
        raise UnknownModelError(name, db) from None


def model_names(root: Path | None = None) -> list[str]:
    return sorted(load_database(root))


def test_set(root: Path | None = None) -> list[str]:
    """Names of the fixed 25-model test set."""
    return sorted(n for n, m in load_database(root).items() if m.test_set)


def train_set(root: Path | None = None) -> list[str]:
    """Names of every built-in model not in the test set (user models never enter the calibrations)."""
    return sorted(n for n, m in load_database(root, include_user=False).items() if not m.test_set)


def siblings(name: str, root: Path | None = None) -> list[str]:
    """Other models of the same class as ``name``."""
    model = get_model(name, root)
    return sorted(n for n, m in load_database(root).items() if m.object_class == model.object_class and n != name)


def classes(root: Path | None = None) -> dict[str, list[str]]:
    """Model names by class."""
    out: dict[str, list[str]] = {}
    for n, m in sorted(load_database(root).items()):
        out.setdefault(m.object_class, []).append(n)
    return out


# ---------------------------------------------------------------------------------------------------
# Command line


def _summary(models: Sequence[ObjectModel]) -> str:
    lines = [f"{'name':22s} {'class':11s} {'sym':3s} {'dx':>6s} {'dy':>6s} {'dz':>6s} {'mass':>6s} {'minw':>6s} grasp test"]
    for m in sorted(models, key=lambda m: m.name):
        dx, dy, dz = m.dimensions
        lines.append(
            f"{m.name:22s} {m.object_class:11s} {'yes' if m.symmetric else 'no':3s} {dx:6.3f} {dy:6.3f} {dz:6.3f} "
            f"{m.mass:6.3f} {m.min_horizontal_width:6.3f} {'yes' if m.graspable_width else 'no':5s} {'yes' if m.test_set else ''}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m drake_grasp.objects.models", description=__doc__.split("\n")[0])
    parser.add_argument("--regenerate", action="store_true", help="generate every model and the manifest")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: the repository's models/objects)")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="with --regenerate: only these models (manifest untouched)")
    parser.add_argument("--list", action="store_true", help="print a table of the models in the database")
    args = parser.parse_args(argv)
    if args.regenerate:
        out = args.out if args.out is not None else default_objects_dir()
        t0 = time.perf_counter()
        models = generate_database(out, args.only)
        dt = time.perf_counter() - t0
        print(_summary(models))
        print(f"wrote {len(models)} models to {out} in {dt:.1f} s")
        return 0
    if args.list:
        print(_summary(list(load_database(args.out).values())))
        return 0
    parser.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
