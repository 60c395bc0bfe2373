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

Lightmaps (``texels=N``): every Mesh with ``st`` coordinates (face-varying or vertex) gets an
``N x N`` EXR next to the layer (``<out>_lightmaps/<mesh>_<light>.exr``, one per frame with
``frames``): channels ``visibility``, ``R G B`` (irradiance) and ``coverage`` (1 where the texel's
centre lies on the mesh in uv space, 0 and NaN values elsewhere), receivers at the texel centres
mapped onto the surface (:func:`texel_receivers`). A material under ``/WarpshadowLightmaps`` reads
the first light's map through ``UsdUVTexture`` (``inputs:file`` time-sampled with frames) into a
``UsdPreviewSurface``'s ``diffuseColor``; it is bound to the mesh only where the stage binds no
material of its own (a bake adds, it does not replace).

Animated stages (``frames=(a, b)``): the stage is evaluated at every time code and the primvars
are written as time samples.

Deterministic: baking twice writes identical files. Nothing is written when the stage, a light
or the method is wrong: everything is computed first, and the layer is written to a temporary
file and moved into place (lightmaps are written just before it).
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
from .workitems import ITEM_RAYS, LocalRunner, assemble, check_method, prim_blocks, texel_tiles

__all__ = ["bake", "texel_receivers"]

_INSTANCE = re.compile(r"^(?P<proto>[^\[]*)\[instance (?P<i>\d+)(?: of (?P<inst>[^\]]+))?\](?P<rest>.*)$")


def _name(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", path.rstrip("/").split("/")[-1]) or "light"


def bake(stage_path, out_path, *, lights=None, method: str = "auto", samples: int = 64, seed: int = 0,
         frames: tuple[int, int] | None = None, texels: int | None = None, threads: int | None = None,
         progress=None, client=None, item_rays: int | None = None) -> dict:
    """Bake visibility and irradiance of ``lights`` (prim paths; default all) into ``out_path``.

    ``frames=(a, b)`` bakes every time code ``a .. b`` (the stage evaluated there, moved geometry
    and lights included) and writes the primvars as time samples; otherwise one bake at the
    stage's default time, written as default values. ``texels=N`` also bakes an ``N x N``
    lightmap of every Mesh with ``st`` coordinates (see :func:`texel_receivers` and the module
    docstring).

    The shadows are computed as work items, one ``(light, frame, block of receivers)`` each (whole
    prims of vertex receivers, or square tiles of a lightmap, about ``item_rays`` shadow rays each,
    default :data:`ITEM_RAYS`), by :func:`warpshadow.workitems.bake_item`, here or, with ``client`` (a
    ``distributed.Client``), on a Dask cluster (:mod:`warpshadow.distributed`). Every receiver
    takes the same light samples whatever its block, so the files are the same byte for byte
    either way.

    ``progress``: ``progress(label)`` returns the ``callback(done, total)`` for one light and
    frame (a bar each, as the CLI draws them), called with items done of items.

    Returns a summary: per light the method(s) and seconds of work, prims written by kind, seconds
    by stage, work items and the workers that ran them (with ``client``: bytes moved too).

    Raises:
        SceneError: a missing or empty stage, an unknown light.
        ValueError: a bad method, sample count or output path.
    """
    from pxr import Sdf, Usd

    from .usd import load_usd

    stage_path, out_path = pathlib.Path(stage_path), pathlib.Path(out_path)
    if out_path.resolve() == stage_path.resolve():
        raise ValueError("the output must be a new file, not the source stage")
    if out_path.suffix not in (".usda", ".usd", ".usdc"):
        raise ValueError(f"output must be a .usda, .usd or .usdc file, got {out_path.name}")
    if texels is not None and (int(texels) < 1 or int(texels) > 8192):
        raise ValueError(f"texels must be in [1, 8192], got {texels!r}")
    item_rays = ITEM_RAYS if item_rays is None else int(item_rays)
    if item_rays < 1:
        raise ValueError(f"item_rays must be positive, got {item_rays!r}")
    check_method(method)
    if int(samples) != samples or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples!r}")
    if frames is not None:
        a, b = (int(x) for x in frames)
        if b < a:
            raise ValueError(f"frames must run forwards, got {a}:{b}")
        codes = list(range(a, b + 1))
    else:
        codes = [None]
    times = {"load": 0.0, "shadows": 0.0}
    opts = {"method": method, "samples": samples, "seed": seed, "threads": threads}
    if client is None:
        runner = LocalRunner(opts)
    else:
        from .distributed import DaskRunner

        runner = DaskRunner(client, opts)
    baked, names, scene, n_rec, planned = [], None, None, 0, []
    t0 = time.perf_counter()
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
        tex = _texel_sets(stage_path, scene, code, int(texels)) if texels else {}
        times["load"] += time.perf_counter() - t1
        handle = runner.scene(scene)
        for path in names:
            light = scene.lights[path]
            label = path if code is None else f"{path} frame {code}"
            rays = samples if light.is_area else 1
            blocks = [(None, idx) for idx in prim_blocks(scene, rec, item_rays // rays)]
            for mesh, (texel, _) in tex.items():
                blocks += [(mesh, idx) for idx in texel_tiles(texel, int(texels), item_rays // rays)]
            runner.submit(label, handle, light,
                          [((f, path, mesh), idx, (rec if mesh is None else tex[mesh][1])) for mesh, idx in blocks],
                          progress)
        runner.frame_done()
        planned.append((code, rec, tex, len(scene.points)))
    sizes = {(f, path, mesh): len(r) for f, (_, rec, tex, _) in enumerate(planned) for path in names
             for mesh, r in [(None, rec)] + [(m, t[1]) for m, t in tex.items()]}
    arrays, summary_lights = assemble(sizes, runner.results())
    times["shadows"] = time.perf_counter() - t0 - times["load"]
    for f, (code, rec, tex, n_points) in enumerate(planned):
        per_light = {}
        for path in names:
            vis = np.zeros(n_points, np.float32)
            ir = np.zeros((n_points, 3), np.float32)
            vis[rec.vertex], ir[rec.vertex] = arrays[(f, path, None)]
            used = np.zeros(n_points, bool)
            used[rec.vertex] = True
            per_light[path] = (vis, ir, used)
        maps = _lightmap_arrays(tex, names, arrays, f, int(texels)) if texels else {}
        baked.append((code, per_light, maps))
    t2 = time.perf_counter()
    src = Usd.Stage.Open(str(stage_path))
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=out_path.suffix, dir=out_path.parent)
    os.close(fd)
    try:
        # the temporary file has the output's suffix, so its format follows it (.usd: binary crate)
        layer = Sdf.Layer.CreateNew(tmp)
        layer.subLayerPaths.append(os.path.relpath(stage_path.resolve(), out_path.resolve().parent))
        stage = Usd.Stage.Open(layer)
        stage.SetEditTarget(Usd.EditTarget(layer))
        written = collections.Counter()
        groups = _groups(scene, src)
        for code, per_light, maps in baked:
            when = Usd.TimeCode.Default() if code is None else Usd.TimeCode(code)
            for path in names:
                _write(stage, groups, per_light[path], "warpshadow:" if len(names) == 1 else f"warpshadow:{_name(path)}:",
                       when, written if code == baked[0][0] else collections.Counter())
            _write_lightmaps(stage, src, maps, out_path, code, when, written if code == baked[0][0] else None)
        layer.Save()
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; a baked layer is an ordinary file
        os.replace(tmp, out_path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    times["write"] = time.perf_counter() - t2
    times.update(runner.times)
    return {"lights": summary_lights, "written": dict(written), "receivers": n_rec, "frames": len(codes),
            "seconds": times, **runner.summary()}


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


# --- lightmaps ---------------------------------------------------------------------------------------


def texel_receivers(prim, time_code, n: int, offset: float):
    """Receivers at the centres of an ``n x n`` lightmap of a Mesh with ``st`` texture coordinates.

    Row 0 of the map is ``v = 1`` (images run top down), column 0 ``u = 0``. Each texel centre
    inside a triangle of the fan-triangulated faces (in uv space) maps to the same barycentric
    point of the triangle in world space, moved ``offset`` along its geometric normal (the side
    the mesh's winding faces); texels outside every triangle get none.

    Returns:
        ``(texel (K,) flat indices row * n + col, points (K, 3), normals (K, 3))``, or ``None``
        when the mesh has no usable ``st``.
    """
    from pxr import UsdGeom

    mesh = UsdGeom.Mesh(prim)
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
    if not pv or not pv.HasValue():
        return None
    st = np.asarray(pv.ComputeFlattened(time_code), np.float64).reshape(-1, 2)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(time_code), np.int64)
    fvi = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time_code), np.int64)
    pts = np.asarray(mesh.GetPointsAttr().Get(time_code), np.float64).reshape(-1, 3)
    interp = pv.GetInterpolation()
    if interp == UsdGeom.Tokens.faceVarying and len(st) == len(fvi):
        uv_of_corner = st
    elif interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(st) == len(pts):
        uv_of_corner = st[fvi]
    else:
        return None
    m = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time_code), np.float64)
    world = pts @ m[:3, :3] + m[3, :3]
    flip = (np.linalg.det(m[:3, :3]) < 0) != (mesh.GetOrientationAttr().Get(time_code) == UsdGeom.Tokens.leftHanded)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    corners = [(s, s + j, s + j + 1) for s, c in zip(starts, counts) for j in range(1, c - 1)]
    texel, points, normals = [], [], []
    taken = np.zeros(n * n, bool)
    for c0, c1, c2 in corners:
        ua, ub, uc = uv_of_corner[c0], uv_of_corner[c1], uv_of_corner[c2]
        pa, pb, pc = world[fvi[c0]], world[fvi[c1]], world[fvi[c2]]
        nrm = np.cross(pb - pa, pc - pa)
        length = np.linalg.norm(nrm)
        det = (ub[0] - ua[0]) * (uc[1] - ua[1]) - (uc[0] - ua[0]) * (ub[1] - ua[1])
        if length == 0 or det == 0:
            continue
        nrm = (-nrm if flip else nrm) / length
        lo = np.floor(np.minimum(np.minimum(ua, ub), uc) * n - 0.5).astype(int)
        hi = np.ceil(np.maximum(np.maximum(ua, ub), uc) * n - 0.5).astype(int)
        cols = np.arange(max(lo[0], 0), min(hi[0], n - 1) + 1)
        rows_v = np.arange(max(lo[1], 0), min(hi[1], n - 1) + 1)  # v index, 0 at the bottom
        if not len(cols) or not len(rows_v):
            continue
        cu, cv = np.meshgrid((cols + 0.5) / n, (rows_v + 0.5) / n)
        # barycentrics of the texel centres in uv space
        w1 = ((cu - ua[0]) * (uc[1] - ua[1]) - (uc[0] - ua[0]) * (cv - ua[1])) / det
        w2 = ((ub[0] - ua[0]) * (cv - ua[1]) - (cu - ua[0]) * (ub[1] - ua[1])) / det
        inside = (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
        flat = ((n - 1 - np.meshgrid(cols, rows_v)[1]) * n + np.meshgrid(cols, rows_v)[0])[inside]
        fresh = ~taken[flat]
        flat = flat[fresh]
        taken[flat] = True
        w1, w2 = w1[inside][fresh], w2[inside][fresh]
        p = pa + w1[:, None] * (pb - pa) + w2[:, None] * (pc - pa)
        texel.append(flat)
        points.append(p + offset * nrm)
        normals.append(np.broadcast_to(nrm, p.shape))
    if not texel:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(texel), np.concatenate(points), np.concatenate(normals)


def _texel_sets(stage_path, scene, code, n) -> dict:
    """``{mesh path: (texel (K,) flat indices, Receivers (K,))}``: the lightmap receivers of every
    Mesh with ``st`` (see :func:`texel_receivers`), before any light."""
    from pxr import Usd, UsdGeom

    from .receivers import Receivers, receiver_offset

    src = Usd.Stage.Open(str(stage_path))
    t = Usd.TimeCode.Default() if code is None else Usd.TimeCode(code)
    out = {}
    for label in scene.prim_paths:
        prim = src.GetPrimAtPath(label) if "[" not in label else None
        if prim is None or not prim.IsValid() or prim.IsInstanceProxy() or not prim.IsA(UsdGeom.Mesh):
            continue
        tr = texel_receivers(prim, t, n, receiver_offset(scene))
        if tr is None:
            continue
        texel, pts, nrm = tr
        out[label] = (texel, Receivers.from_points(pts, nrm) if len(pts) else Receivers.from_points(np.zeros((0, 3))))
    return out


def _lightmap_arrays(tex, names, arrays, f, n) -> dict:
    """``{(mesh path, light path): (visibility (n, n), irradiance (n, n, 3), coverage (n, n))}`` of
    frame ``f`` from the work items' results."""
    out = {}
    for label, (texel, _) in tex.items():
        for path in names:
            vis = np.full(n * n, np.nan, np.float32)
            ir = np.full((n * n, 3), np.nan, np.float32)
            cov = np.zeros(n * n, np.float32)
            vis[texel], ir[texel] = arrays[(f, path, label)]
            cov[texel] = 1.0
            out[(label, path)] = (vis.reshape(n, n), ir.reshape(n, n, 3), cov.reshape(n, n))
    return out


def _write_lightmaps(stage, src, maps, out_path, code, when, written) -> None:
    """EXR files next to the layer, and a material reading each mesh's first lightmap."""
    from pxr import Sdf, UsdGeom, UsdShade

    from .io.exr import write_exr

    folder = out_path.parent / f"{out_path.stem}_lightmaps"
    bound = set()
    for (mesh_path, light_path), (vis, ir, cov) in sorted(maps.items()):
        tag = _name(mesh_path.replace("/", "_")) + "_" + _name(light_path)
        name = f"{tag}.exr" if code is None else f"{tag}.{int(code):04d}.exr"
        write_exr(folder / name, {"visibility": vis, "R": ir[..., 0], "G": ir[..., 1], "B": ir[..., 2],
                                  "coverage": cov},
                  attributes={"warpshadow:mesh": mesh_path, "warpshadow:light": light_path})
        if mesh_path in bound:
            continue
        bound.add(mesh_path)
        UsdGeom.Scope.Define(stage, "/WarpshadowLightmaps")
        mat = UsdShade.Material.Define(stage, f"/WarpshadowLightmaps/{tag}")
        surf = UsdShade.Shader.Define(stage, f"/WarpshadowLightmaps/{tag}/Surface")
        surf.CreateIdAttr("UsdPreviewSurface")
        tex = UsdShade.Shader.Define(stage, f"/WarpshadowLightmaps/{tag}/Lightmap")
        tex.CreateIdAttr("UsdUVTexture")
        reader = UsdShade.Shader.Define(stage, f"/WarpshadowLightmaps/{tag}/st")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        rel = f"./{folder.name}/{name}"
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(rel), when)
        surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(tex.ConnectableAPI(), "rgb")
        mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
        prim = stage.GetPrimAtPath(mesh_path)
        # bind only where the stage binds no material of its own: a bake adds, it does not replace
        if not UsdShade.MaterialBindingAPI(src.GetPrimAtPath(mesh_path)).GetDirectBinding().GetMaterial():
            UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)
            if written is not None:
                written["lightmap binding"] += 1
        if written is not None:
            written["lightmap"] += 1
