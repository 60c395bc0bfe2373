"""Alias-free shadow maps: exact hard shadows by rasterizing casters at the receivers themselves.

Aila & Laine, "Alias-Free Shadow Maps", EGSR 2004 (notes: research/afsm_hpc.md, section 1).

The receivers are projected into the light's image plane without snapping to a grid: six cube faces
around a point or spot light (each receiver in exactly one face, so none is missed; a spot light's
first face looks down its axis), one orthographic plane for a directional light. A 2D kd-tree over
the projected receivers (axis-aligned splits at the highest differing bit of their Morton codes;
the keys carry the receiver index in their low bits, so one sort orders them, and the tree is
built in a one-thread kernel, nodes in preorder: ``trees.build_kd_forest``) holds, per node, the
2D bounds of its receivers, their 3D box (which bounds their depth range, and is tested against
the caster's plane rather than against a depth interval: a tighter test for the same cost), and how
many of them are already fully shadowed. Each caster is clipped to the near plane of each face it
can reach, projected, and binned to the work units (subtrees dealt out to threads) whose rectangles
its projected box overlaps, by walking the top of the face's tree, so that a unit touches only its
own casters; the walk also finds, per unit, the deepest node that holds the caster's overlap, where
its rasterization starts. There, nodes are culled by bounds, by depth (every receiver in front of
the caster's plane), by an edge of the projected caster, or because all their receivers are
already fully shadowed; nodes wholly inside the caster and wholly behind it are shadowed at once; a
leaf's receivers are culled by the same tests, ``simd.LANES`` at once in float vectors (float32,
with the same margins), and the rest are decided by the shared predicate of ``geom.py``. Only
the faces that hold receivers get casters; after the rasterization each node's cover and depth
are pushed down the tree in one pass, and each receiver's visibility is read at its leaf.

Modules: ``forest`` (receivers, keys, trees, bounds), ``casters`` (set-up and binning), ``raster``
(rasterization and the visibility write), ``simd`` (the leaf cull, the projection and the leaf bounds in vectors), ``method``
(:func:`afsm` and :class:`AfsmConfig`).

Guarantee: exact. Every culling and every whole-node decision holds with a margin far above the
rounding of the projection, so the result is the predicate's, bit for bit equal to ``raycast``
(semi-transparent casters included: node and receiver optical depths are summed as the same
fixed-point integers). Known costs, not failures: receivers clustered in light space (grazing
light) make deep trees; casters passing within ``NEAR_REL * scene.scale`` of a point light cannot
be bounded in the image plane and are tested against every receiver of every face they reach
(counted as ``afsm/near-light triangles``).
"""

from .casters import NEAR_REL
from .method import AfsmConfig, afsm

__all__ = ["AfsmConfig", "afsm", "NEAR_REL"]
