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

Lights and links: dome, soft-sun and cylinder lights bake through :mod:`warpshadow.environment`
(visibility by raycast, irradiance by :func:`warpshadow.environment.irradiance`); a light's
``shadowLink`` limits its casters and its ``lightLink`` the receivers it lights (others get 0;
:func:`warpshadow.usd.light_links`). ``add_lights`` (the CLI's ``--sky`` and ``--sun``) adds lights the
stage lacks and authors them under ``/WarpshadowLights``. The layer carries the source root layer's
stage metadata (:data:`LAYER_METADATA`); nested point instances are written on the outermost
instancer.

Deterministic: baking twice writes identical files. Nothing is written when the stage, a light
or the method is wrong: everything is computed first, and the layer is written to a temporary
file and moved into place (lightmaps are written just before it).
"""

from __future__ import annotations

import collections
import math
import os
import pathlib
import re
import tempfile
import time

import numpy as np

from .receivers import receivers_from_vertices
from .scene import SceneError
from .workitems import ITEM_RAYS, LocalRunner, assemble, check_method, prim_blocks, texel_tiles

__all__ = ["bake", "check_output", "light_values", "sky_light", "sun_light", "texel_receivers"]

_INSTANCE = re.compile(r"\[instance (?P<i>\d+)(?: of (?P<inst>[^\]]+))?\]")

#: Root-layer metadata the baked layer carries over from the source's root layer (a stage opened
#: from the baked layer reads these from its own root layer, not from the sublayer).
LAYER_METADATA = ("metersPerUnit", "upAxis", "defaultPrim", "timeCodesPerSecond", "framesPerSecond",
                  "startTimeCode", "endTimeCode")
#: Where lights added by ``add_lights`` (``--sky``, ``--sun``) are authored in the baked layer.
ADDED_LIGHTS_ROOT = "/WarpshadowLights"


def _name(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", path.rstrip("/").split("/")[-1]) or "light"


def bake(stage_path, out_path, *, lights=None, add_lights=None, method: str = "auto", samples: int = 64,
         seed: int = 0, frames: tuple[int, int] | None = None, texels: int | None = None,
         threads: int | None = None, progress=None, client=None, item_rays: int | None = None) -> dict:
    """Bake visibility and irradiance of ``lights`` (prim paths; default all) into ``out_path``.

    ``add_lights``: ``{name: Light}`` lit as well and authored into the baked layer under
    ``/WarpshadowLights/<name>`` (a ``DomeLight`` or ``DistantLight``; see :func:`sky_light`,
    :func:`sun_light`), so the result says what lit it; for stages with no lights of their own.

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
    either way. A light's shadow link limits the casters of its items' scene; its light link
    zeroes the receivers it does not light once the items are back (:func:`light_values`).

    ``progress``: ``progress(label)`` returns the ``callback(done, total)`` for one light and
    frame (a bar each, as the CLI draws them), called with items done of items.

    Returns a summary: per light the method(s) and seconds of work, prims written by kind, seconds
    by stage, work items and the workers that ran them (with ``client``: bytes moved too).

    Raises:
        SceneError: a missing or empty stage, an unknown light, no light at all.
        ValueError: a bad method, sample count or output path (the message names the path given).
    """
    from .select import keep_triangles

    stage_path, out_path = pathlib.Path(stage_path), pathlib.Path(out_path)
    check_output(out_path, stage_path)
    added = _added_lights(add_lights)
    if texels is not None and (int(texels) < 1 or int(texels) > 8192):
        raise ValueError(f"texels must be in [1, 8192], got {texels!r}")
    item_rays = ITEM_RAYS if item_rays is None else int(item_rays)
    if item_rays < 1:
        raise ValueError(f"item_rays must be positive, got {item_rays!r}")
    check_method(method)
    if int(samples) != samples or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples!r}")
    codes = _time_codes(frames)
    times = {"load": 0.0, "shadows": 0.0}
    opts = {"method": method, "samples": samples, "seed": seed, "threads": threads}
    if client is None:
        runner = LocalRunner(opts)
    else:
        from .distributed import DaskRunner

        runner = DaskRunner(client, opts)
    names, scene, n_rec, planned = None, None, 0, []
    t0 = time.perf_counter()
    for f, code in enumerate(codes):
        t1 = time.perf_counter()
        scene = _load(stage_path, code, added)
        if names is None:
            names = _light_names(stage_path, scene, lights)
        rec = receivers_from_vertices(scene)
        n_rec = len(rec)
        tex = _texel_sets(stage_path, scene, code, int(texels)) if texels else {}
        links = {path: _links(stage_path, scene, path, code, added) for path in names}
        times["load"] += time.perf_counter() - t1
        handle, linked = runner.scene(scene), {}
        for path in names:
            light, casters = scene.lights[path], links[path].casters
            if casters is None:
                item_scene = handle
            else:  # one scene per distinct set of linked casters, sent once
                key = np.packbits(casters).tobytes()
                if key not in linked:
                    linked[key] = runner.scene(keep_triangles(scene, casters[scene.tri_prim]))
                item_scene = linked[key]
            label = path if code is None else f"{path} frame {code}"
            rays = samples if light.is_area else 1
            blocks = [(None, idx) for idx in prim_blocks(scene, rec, item_rays // rays)]
            for mesh, (texel, _) in tex.items():
                blocks += [(mesh, idx) for idx in texel_tiles(texel, int(texels), item_rays // rays)]
            runner.submit(label, item_scene, light,
                          [((f, path, mesh), idx, (rec if mesh is None else tex[mesh][1])) for mesh, idx in blocks],
                          progress)
        runner.frame_done()
        planned.append((code, rec, tex, len(scene.points), _vertex_prims(scene, rec), links,
                        {mesh: scene.prim_paths.index(mesh) for mesh in tex}))
    sizes = {(f, path, mesh): len(r) for f, (_, rec, tex, *_) in enumerate(planned) for path in names
             for mesh, r in [(None, rec)] + [(m, t[1]) for m, t in tex.items()]}
    arrays, summary_lights = assemble(sizes, runner.results())
    times["shadows"] = time.perf_counter() - t0 - times["load"]
    baked = []
    for f, (code, rec, tex, n_points, vertex_prims, links, mesh_prims) in enumerate(planned):
        for path in names:  # receivers a light-linked light does not light: 0 and 0
            _unlink(arrays[(f, path, None)], links[path], vertex_prims)
            for mesh in tex:
                _unlink(arrays[(f, path, mesh)], links[path], np.full(len(tex[mesh][1]), mesh_prims[mesh]))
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
    written = _write_layer(stage_path, out_path, scene, names, baked, added)
    times["write"] = time.perf_counter() - t2
    times.update(runner.times)
    return {"lights": summary_lights, "written": dict(written), "receivers": n_rec, "frames": len(codes),
            "seconds": times, **runner.summary()}


def check_output(out_path: pathlib.Path, stage_path: pathlib.Path | None = None) -> None:
    """Refuse, before any work, an output that cannot be written: the source itself, a wrong
    suffix, a folder in the way, a parent that is a file, a place without write permission.
    Raises ``ValueError`` naming the path as given."""
    out_path = pathlib.Path(out_path)
    if stage_path is not None and out_path.resolve() == pathlib.Path(stage_path).resolve():
        raise ValueError(f"output {out_path} is the source stage; the output must be a new file")
    if out_path.suffix not in (".usda", ".usd", ".usdc"):
        raise ValueError(f"output {out_path} must be a .usda, .usd or .usdc file")
    if out_path.is_dir():
        raise ValueError(f"output {out_path} is a folder")
    parent = out_path.absolute().parent
    while not parent.exists():  # the folders bake would create: the first existing one decides
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"output {out_path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"output {out_path}: no permission to write in {parent}")


def _time_codes(frames) -> list:
    if frames is None:
        return [None]
    a, b = (int(x) for x in frames)
    if b < a:
        raise ValueError(f"frames must run forwards, got {a}:{b}")
    return list(range(a, b + 1))


def _added_lights(add_lights) -> dict:
    from .lights import DirectionalLight, DomeLight, Light

    added = {}
    for name, light in (add_lights or {}).items():
        if not isinstance(light, (DomeLight, DirectionalLight)) or not isinstance(light, Light):
            raise ValueError(f"add_lights takes DomeLight and DirectionalLight, "
                             f"got {type(light).__name__} for {name!r}")
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", str(name)):
            raise ValueError(f"added light name {name!r} must be a USD identifier")
        added[f"{ADDED_LIGHTS_ROOT}/{name}"] = light
    return added


def _load(stage_path, code, added):
    from .usd import load_usd

    scene = load_usd(stage_path, time=code)
    for path, light in added.items():
        if path in scene.lights:
            raise SceneError(f"{stage_path}: already has a light {path}")
        scene.lights[path] = light
    return scene


def _light_names(stage_path, scene, lights) -> list:
    names = list(scene.lights) if lights is None else list(lights)
    for path in names:
        if path not in scene.lights:
            raise SceneError(f"{stage_path}: no light {path!r}; lights: {', '.join(scene.lights) or 'none'}")
    if not names:
        raise SceneError(f"{stage_path}: the stage has no lights to bake (add one: --sky or --sun)")
    return names


def _links(stage_path, scene, path, code, added):
    from .usd import LightLinks, light_links

    if path in added:
        return LightLinks(casters=None, receivers=None)
    return light_links(stage_path, scene, path, time=code)


def _vertex_prims(scene, rec) -> np.ndarray:
    """The prim entry (index into ``scene.prim_paths``) of each vertex receiver."""
    owner = np.zeros(len(scene.points), np.int64)
    for k, (lo, hi) in enumerate(scene.prim_points):
        owner[lo:hi] = k
    return owner[rec.vertex]


def light_values(scene, rec, light, links, receiver_prims, *, method, samples, seed, threads, progress=None):
    """``(result, visibility (N,), irradiance (N, 3))`` of one light at receivers ``rec`` whose prim
    entries are ``receiver_prims`` ``(N,)``: only the linked casters cast, and receivers the light
    does not light get visibility 0 and irradiance 0 (``links``, :class:`warpshadow.usd.LightLinks`)."""
    from .environment import irradiance
    from .select import keep_triangles, shadows

    casting = scene
    if links.casters is not None:
        casting = keep_triangles(scene, links.casters[scene.tri_prim])
    res = shadows(casting, rec, light, method=method, samples=samples, seed=seed, threads=threads, progress=progress)
    vis = np.array(res.visibility, np.float32)
    irr = irradiance(rec, light, res, seed=seed) if len(rec) else np.zeros((0, 3), np.float32)
    if links.receivers is not None:
        unlit = ~links.receivers[receiver_prims]
        vis[unlit], irr[unlit] = 0.0, 0.0
    return res, vis, irr


def _unlink(values, links, receiver_prims) -> None:
    """Zero, in place, the visibility and irradiance ``values`` of receivers (prim entries
    ``receiver_prims``) that ``links`` says the light does not light."""
    if links.receivers is None or not len(receiver_prims):
        return
    unlit = ~links.receivers[receiver_prims]
    vis, irr = values
    vis[unlit], irr[unlit] = 0.0, 0.0


def _write_layer(stage_path, out_path, scene, names, baked, added) -> collections.Counter:
    """The baked layer: written to a temporary file beside ``out_path`` and moved into place, so
    an error leaves nothing; a failure to write names ``out_path``, not the temporary file."""
    from pxr import Sdf, Tf, Usd

    src = Usd.Stage.Open(str(stage_path))
    try:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=out_path.suffix, dir=out_path.parent)
        os.close(fd)
    except OSError as exc:
        raise ValueError(f"output {out_path}: cannot write there ({exc.strerror or exc})") from None
    try:
        # the temporary file has the output's suffix, so its format follows it (.usd: binary crate)
        layer = Sdf.Layer.CreateNew(tmp)
        _copy_metadata(src.GetRootLayer(), layer)
        layer.subLayerPaths.append(os.path.relpath(stage_path.resolve(), out_path.resolve().parent))
        stage = Usd.Stage.Open(layer)
        stage.SetEditTarget(Usd.EditTarget(layer))
        _author_lights(stage, added, scene.up_axis)
        written = collections.Counter()
        groups = _groups(scene, src)
        for code, per_light, maps in baked:
            when = Usd.TimeCode.Default() if code is None else Usd.TimeCode(code)
            first = code == baked[0][0]
            for path in names:
                prefix = "warpshadow:" if len(names) == 1 else f"warpshadow:{_name(path)}:"
                _write(stage, groups, per_light[path], prefix, when, written if first else collections.Counter())
            _write_lightmaps(stage, src, maps, out_path, code, when, written if first else None)
        if not layer.Save():
            raise ValueError(f"output {out_path}: the layer could not be saved")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; a baked layer is an ordinary file
        os.replace(tmp, out_path)
    except OSError as exc:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise ValueError(f"output {out_path}: cannot write there ({exc.strerror or exc})") from None
    except Tf.ErrorException as exc:  # USD's own failure to write names the temporary file: name ours
        pathlib.Path(tmp).unlink(missing_ok=True)
        reason = "; ".join(re.findall(r": '([^']*)'", str(exc))).replace(tmp, str(out_path)) or "USD error"
        raise ValueError(f"output {out_path}: the layer could not be written ({reason})") from None
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return written


def _copy_metadata(src_layer, layer) -> None:
    """The source root layer's stage metadata (:data:`LAYER_METADATA`), where it authors them."""
    for key in LAYER_METADATA:
        if src_layer.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))


def sky_light(intensity: float = 1.0):
    """A uniform white dome of radiance ``intensity`` (``--sky [INTENSITY]``)."""
    from .lights import DomeLight

    return DomeLight(intensity=float(intensity))


def sun_light(azimuth_deg: float, elevation_deg: float, angle_deg: float = 0.53, *, up_axis: str = "Y",
              intensity: float = 1.0):
    """A sun (``--sun AZIMUTH,ELEVATION[,ANGLE]``), degrees: ``elevation`` above the horizon,
    ``azimuth`` counter-clockwise about the stage's up axis from +X (Y up: 90 is -Z; Z up: +Y);
    ``angle`` its angular diameter (0.53, UsdLux's fallback and the real sun's; 0 is hard)."""
    from .lights import DirectionalLight

    az, el = math.radians(float(azimuth_deg)), math.radians(float(elevation_deg))
    if not -90.0 <= float(elevation_deg) <= 90.0:
        raise ValueError(f"sun elevation must be in [-90, 90] degrees, got {elevation_deg!r}")
    up, e1, e2 = _up_frame(up_axis)
    toward = math.cos(el) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(el) * up
    return DirectionalLight(direction=-toward, angle_deg=float(angle_deg), intensity=float(intensity))


def _up_frame(up_axis: str):
    if up_axis == "Z":
        return np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    return np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])


def _author_lights(stage, added, up_axis) -> None:
    """Author the added lights as UsdLux prims whose values read back to the same lights."""
    from pxr import Gf, UsdGeom, UsdLux

    from .lights import DomeLight

    if added:
        UsdGeom.Scope.Define(stage, ADDED_LIGHTS_ROOT)
    for path, light in added.items():
        if isinstance(light, DomeLight):
            prim = UsdLux.DomeLight.Define(stage, path)
            # the dome's pole is its +Y: turned onto a Z up axis (a uniform dome looks the same)
            rows = np.eye(3) if up_axis == "Y" else np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
        else:
            prim = UsdLux.DistantLight.Define(stage, path)
            prim.CreateAngleAttr(float(light.angle_deg))
            ez = -np.asarray(light.direction, np.float64)  # a DistantLight shines along its -Z
            helper = np.array([0.0, 1.0, 0.0]) if abs(ez[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
            ex = np.cross(helper, ez)
            ex /= np.linalg.norm(ex)
            rows = np.stack([ex, np.cross(ez, ex), ez])
        prim.CreateIntensityAttr(float(light.intensity))
        prim.CreateColorAttr(Gf.Vec3f(*light.color))
        m = np.eye(4)
        m[:3, :3] = rows
        UsdGeom.Xformable(prim).AddTransformOp().Set(Gf.Matrix4d(m.tolist()))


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


def _outermost_instance(stage, label: str):
    """``(instancer path, instance index)`` of the outermost point instancer placing ``label``
    (brackets run innermost first), or ``None``. Each level's instancer is the one its bracket
    names (``of /World/Trees``) or else the nearest PointInstancer above the path reached so far."""
    path = label.split("[", 1)[0]
    found = None
    for m in _INSTANCE.finditer(label):
        inst = m["inst"]
        if inst is None:
            p = stage.GetPrimAtPath(path)
            if found is not None:  # above the instancer of the level below
                p = p.GetParent()
            while p and p.IsValid() and p.GetTypeName() != "PointInstancer":
                p = p.GetParent()
            if not (p and p.IsValid()):
                return None
            inst = str(p.GetPath())
        found, path = (inst, int(m["i"])), inst
    return found


def _groups(scene, stage) -> dict:
    """Where each prim entry's results go: ``(kind, prim path) -> point ranges`` (for an
    instancer: ``{instance: ranges}``). Point instances, nested ones too, go to the outermost
    instancer's instance: an inner instancer's prototype is shared by every outer instance."""
    groups: dict = {}
    for k, label in enumerate(scene.prim_paths):
        lo, hi = (int(x) for x in scene.prim_points[k])
        if "[instance" in label:
            where = _outermost_instance(stage, label)
            if where is not None:
                groups.setdefault(("instancer", where[0]), {}).setdefault(where[1], []).append((lo, hi))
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
