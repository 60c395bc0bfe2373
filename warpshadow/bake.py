"""USD stage shadow baking: per-vertex visibility and irradiance written into a new layer.

``bake(stage, out, lights=None, method="auto", samples=64)`` opens ``stage``, computes for every
light (all of the stage's lights by default) visibility and direct irradiance (thesis Eq. 2.6,
:mod:`warpshadow.shading`) at every mesh vertex (:func:`receivers_from_vertices`: each vertex
moved off its surface along its normal), and writes them into ``out``, a new layer whose only
sublayer is the source (by a path relative to ``out``): the source is never modified.

What is written, per light (names carry the light's prim name when there are several lights,
``primvars:warpshadow:<name>:visibility``, else ``primvars:warpshadow:visibility``):

- a ``Mesh``: ``primvars:warpshadow:visibility`` (``float[]``) and ``...:irradiance``
  (``color3f[]``), ``vertex`` interpolation, one value per point of the mesh (points no triangle
  uses get 0);
- a ``Cube`` or ``Sphere`` gprim (tessellated here, so it has no points of its own): the same
  primvars with ``constant`` interpolation, the mean over its tessellation's vertices;
- geometry inside an *instance* (an instanceable reference): per-instance results cannot be
  written into a shared prototype without de-instancing, so each instance gets ``constant``
  primvars on its instance prim (inherited by the prototype's gprims), the mean over the
  instance's vertices;
- geometry of a ``PointInstancer``: per-instance primvars on the instancer (``vertex``
  interpolation, one value per instance, the mean over the instance's vertices; 0 for masked
  instances).

Deterministic: baking twice writes identical files. Nothing is written when the stage, a light
or the method is wrong (the layer is written to a temporary file and moved into place).
"""

from __future__ import annotations

import collections
import os
import pathlib
import re
import tempfile
import time

import numpy as np

from .receivers import receivers_from_vertices
from .scene import SceneError

__all__ = ["bake"]

_INSTANCE = re.compile(r"^(?P<proto>[^\[]*)\[instance (?P<i>\d+)(?: of (?P<inst>[^\]]+))?\](?P<rest>.*)$")


def _name(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", path.rstrip("/").split("/")[-1]) or "light"


def bake(stage_path, out_path, *, lights=None, method: str = "auto", samples: int = 64, seed: int = 0,
         frames: tuple[int, int] | None = None, threads: int | None = None, progress=None) -> dict:
    """Bake visibility and irradiance of ``lights`` (prim paths; default all) into ``out_path``.

    ``frames=(a, b)`` bakes every time code ``a .. b`` (the stage evaluated there, moved geometry
    and lights included) and writes the primvars as time samples; otherwise one bake at the
    stage's default time, written as default values.

    Returns a summary: per light the method and seconds, prims written by kind, seconds by stage.

    Raises:
        SceneError: a missing or empty stage, an unknown light.
        ValueError: a bad method, sample count or output path.
    """
    from pxr import Sdf, Usd

    from .select import shadows
    from .shading import direct_irradiance
    from .usd import load_usd

    stage_path, out_path = pathlib.Path(stage_path), pathlib.Path(out_path)
    if out_path.resolve() == stage_path.resolve():
        raise ValueError("the output must be a new file, not the source stage")
    if out_path.suffix not in (".usda", ".usd", ".usdc"):
        raise ValueError(f"output must be a .usda, .usd or .usdc file, got {out_path.name}")
    if frames is not None:
        a, b = (int(x) for x in frames)
        if b < a:
            raise ValueError(f"frames must run forwards, got {a}:{b}")
        codes = list(range(a, b + 1))
    else:
        codes = [None]
    times = {"load": 0.0, "shadows": 0.0}
    baked, summary_lights, names, scene, n_rec = [], {}, None, None, 0
    for f, code in enumerate(codes):
        t1 = time.perf_counter()
        scene = load_usd(stage_path, time=code)
        if names is None:
            names = list(scene.lights) if lights is None else list(lights)
            for path in names:
                if path not in scene.lights:
                    raise SceneError(f"{stage_path}: no light {path!r}; lights: {', '.join(scene.lights) or 'none'}")
            if not names:
                raise SceneError(f"{stage_path}: the stage has no lights to bake")
        rec = receivers_from_vertices(scene)
        n_rec = len(rec)
        times["load"] += time.perf_counter() - t1
        per_light = {}
        for k, path in enumerate(names):
            t1 = time.perf_counter()
            light = scene.lights[path]

            def step(done, total, k=k, f=f):
                if progress is not None:
                    progress((f * len(names) + k) * total + done, len(codes) * len(names) * total)

            res = shadows(scene, rec, light, method=method, samples=samples, seed=seed, threads=threads,
                          progress=step)
            irr = direct_irradiance(rec, light, res, seed=seed)
            vis = np.zeros(len(scene.points), np.float32)
            ir = np.zeros((len(scene.points), 3), np.float32)
            vis[rec.vertex] = res.visibility
            ir[rec.vertex] = irr
            used = np.zeros(len(scene.points), bool)
            used[rec.vertex] = True
            per_light[path] = (vis, ir, used)
            info = summary_lights.setdefault(path, {"method": res.method, "seconds": 0.0,
                                                    "choice": (res.choice or {}).get("reason")})
            info["seconds"] += time.perf_counter() - t1
        baked.append((code, per_light))
    times["shadows"] = sum(v["seconds"] for v in summary_lights.values())
    t2 = time.perf_counter()
    src = Usd.Stage.Open(str(stage_path))
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=out_path.suffix, dir=out_path.parent)
    os.close(fd)
    try:
        layer = Sdf.Layer.CreateNew(tmp) if out_path.suffix == ".usda" else Sdf.Layer.CreateNew(tmp, args={"format": out_path.suffix[1:]})
        layer.subLayerPaths.append(os.path.relpath(stage_path.resolve(), out_path.resolve().parent))
        stage = Usd.Stage.Open(layer)
        stage.SetEditTarget(Usd.EditTarget(layer))
        written = collections.Counter()
        groups = _groups(scene, src)
        for code, per_light in baked:
            when = Usd.TimeCode.Default() if code is None else Usd.TimeCode(code)
            for path in names:
                _write(stage, groups, per_light[path], "warpshadow:" if len(names) == 1 else f"warpshadow:{_name(path)}:",
                       when, written if code == baked[0][0] else collections.Counter())
        layer.Save()
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; a baked layer is an ordinary file
        os.replace(tmp, out_path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    times["write"] = time.perf_counter() - t2
    return {"lights": summary_lights, "written": dict(written), "receivers": n_rec, "frames": len(codes),
            "seconds": times}


def _write(stage, groups, values, prefix, when, written) -> None:
    """One light's primvars on every group's prim, at time ``when``."""
    from pxr import Sdf, UsdGeom, Vt

    vis, ir, used = values
    for (kind, prim_path), members in sorted(groups.items()):
        prim = stage.GetPrimAtPath(prim_path)
        api = UsdGeom.PrimvarsAPI(prim)
        if kind == "mesh":
            (lo, hi), = members
            v = np.where(used[lo:hi], vis[lo:hi], 0.0)
            c = np.where(used[lo:hi, None], ir[lo:hi], 0.0)
            interp = UsdGeom.Tokens.vertex
        elif kind == "instancer":
            n_inst = len(UsdGeom.PointInstancer(prim).GetProtoIndicesAttr().Get() or [])
            v, c = np.zeros(n_inst, np.float32), np.zeros((n_inst, 3), np.float32)
            for i, ranges in members.items():
                m = _mean(vis, ir, used, ranges)
                if m is not None and i < n_inst:
                    v[i], c[i] = m
            interp = UsdGeom.Tokens.vertex
        else:  # constant: a Cube/Sphere gprim, or an instance of an instanceable reference
            m = _mean(vis, ir, used, members)
            if m is None:
                continue
            v, c = np.array([m[0]], np.float32), m[1][None, :]
            interp = UsdGeom.Tokens.constant
        api.CreatePrimvar(prefix + "visibility", Sdf.ValueTypeNames.FloatArray, interp).Set(
            Vt.FloatArray([float(x) for x in v]), when)
        api.CreatePrimvar(prefix + "irradiance", Sdf.ValueTypeNames.Color3fArray, interp).Set(
            Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(c, np.float32)), when)
        written[kind] += 1


def _mean(vis, ir, used, ranges):
    idx = np.concatenate([np.arange(lo, hi) for lo, hi in ranges])
    idx = idx[used[idx]]
    if not len(idx):
        return None
    return float(vis[idx].mean()), ir[idx].mean(axis=0)


def _groups(scene, stage) -> dict:
    """Where each prim entry's results go: ``(kind, prim path) -> point ranges`` (for an
    instancer: ``{instance: ranges}``)."""
    groups: dict = {}
    for k, label in enumerate(scene.prim_paths):
        lo, hi = (int(x) for x in scene.prim_points[k])
        m = _INSTANCE.match(label)
        if m:
            proto = stage.GetPrimAtPath(m["proto"])
            inst = m["inst"]
            if inst is None:  # the prototype lives under its instancer
                p = proto
                while p and p.IsValid() and p.GetTypeName() != "PointInstancer":
                    p = p.GetParent()
                inst = str(p.GetPath()) if p and p.IsValid() else None
            if inst is None or "[instance" in m["rest"]:
                continue  # nested point instancing: not written (documented)
            groups.setdefault(("instancer", inst), {}).setdefault(int(m["i"]), []).append((lo, hi))
            continue
        prim = stage.GetPrimAtPath(label)
        if not prim.IsValid():
            continue
        if prim.IsInstanceProxy():
            p = prim
            while not p.IsInstance():
                p = p.GetParent()
            groups.setdefault(("instance", str(p.GetPath())), []).append((lo, hi))
        elif prim.GetTypeName() == "Mesh":
            groups[("mesh", label)] = [(lo, hi)]
        else:
            groups.setdefault(("gprim", label), []).append((lo, hi))
    return groups
