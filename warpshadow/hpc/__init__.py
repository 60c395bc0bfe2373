"""Hierarchical penumbra casting: soft shadows by casting each triangle into the receivers.

Modules: :mod:`.volumes` (shadow volumes, the per-triangle set-up, cluster tests), :mod:`.traversal`
(clusters and triangles down the receiver tree), :mod:`.storage` (the receiver tree, node masks,
the on-demand pool), :mod:`.schedule` (the threads' queue of set-ups and casts), :mod:`.hpc`
(configuration, chunks, the entry point).

Laine & Aila, "Hierarchical Penumbra Casting", Eurographics 2005 (notes: research/afsm_hpc.md,
section 2). Ray casting asks, per receiver and light sample, which triangle blocks the segment;
HPC asks, per triangle, which (receiver, sample) pairs it blocks. There is no structure over the
triangles: they are streamed in chunks, and memory does not grow with their number.

Hierarchies.

- Receivers: a 3D kd-tree (splits at the highest differing bit of 30-bit Morton codes, tight boxes
  per node). It is cut into work units (disjoint subtrees), a few per thread: each unit takes every
  triangle of a chunk in turn, so no two threads ever write the same word (Warp's CPU atomics are
  plain read-modify-writes) and the result does not depend on the schedule.
- Light samples: three levels, the whole light, groups of 32 consecutive sample indices (one
  ``uint32`` word each; the samples are stratified and Morton-ordered, so a group covers a compact
  patch of the light), and single samples. Each group is bounded by an oriented box in the light's
  frame (8 corners, as thick as the float32 samples are off the light's plane).

Volumes of a triangle ``T`` and a set of light points on one side of its plane, at least
``level`` from it (a group's box clipped there; for one sample, the planes through it; all in
float64, positive inside):

- ``t``, the triangle's plane: the shadow lies on the side away from the points;
- per edge, the *penumbra* plane (the widest of the planes through the edge and a vertex of the
  clipped set: the union of the samples' shadow wedges) and the *umbra* plane (the narrowest:
  their intersection). In the plane across the edge the wedges are nested, so the extremes are at
  vertices of the convex set and found by one ratio per vertex.

A node box is OUT when it lies on the points' side of ``t`` or outside one penumbra plane, IN (all
those samples blocked for every receiver in it) when it lies beyond ``t`` and inside the three
umbra planes, every decision with a margin (``MARGIN_REL`` of the extent) far above the rounding
of the predicate. A group whose samples lie on both sides of ``t`` (a triangle whose plane
crosses the light) is cast as two sets, one per side; samples within ``NEAR_REL`` of the extent
from the plane (or closer than ``HpcConfig.low_fraction`` of their side's farthest) go down one
by one with their own hard shadow volumes, or receiver by receiver where even that cannot cull.

A second OUT test holds for any sample set, whatever side of ``t`` it is on: for a box wholly
farther from the light's plane than the triangle, project the triangle's vertices from the box's
corners onto the light's plane; if the 2D bounds miss the set's rectangle on the light, no segment
from the box to a sample meets the triangle (:func:`proj_out`). It is what culls triangles whose
plane passes through the light (a wall under a sky light), whose penumbra planes are loose.

Set-up per chunk (one kernel over the chunk, nothing in it depends on the receivers but one box):
each triangle's unit normal, which sides of its plane hold samples, its volumes against the whole
light and its vertices in the light's frame; then a triangle whose whole-light volumes or
projection miss the box of all receivers is dropped (``hpc/triangles dropped at set-up``).

Clusters. The triangles left are sorted by the 30-bit Morton code of their centroids (within the
chunk, so memory still does not grow with the number of triangles) and cut into runs of
``HpcConfig.cluster_size``: neighbouring triangles, whose shadows fall on neighbouring receivers.
A cluster descends each unit's subtree once with a conservative test for all its triangles
(:func:`volumes.cluster_out`: its box misses the box of the node and the light, or the corners of
its box projected from the node's corners onto the light's plane miss the light); only at nodes
of ``HpcConfig.cluster_split`` receivers or fewer that the cluster may shadow, or at larger ones
no wider than the cluster where the test culls neither child (its frontier), do its triangles go
on one by one, each from every frontier node in turn (``hpc/triangle casts``: one
per triangle and start node; ``hpc/cluster-unit pairs``,
``hpc/clusters culled at unit roots``, ``hpc/cluster node culls``, ``hpc/cluster volume tests``).
Nothing is decided blocked at the cluster level: umbrae stay per triangle, so exactness rests on
the per-triangle tests below. Clusters are cast in order of the largest share of the light their
triangles may cover (projected area over squared distance to the light's centre), so that big
occluders fill the masks early.

Traversal per (frontier node, triangle): the whole light's volumes descend the receiver tree until
nodes hold ``HpcConfig.split_size`` receivers or fewer; a node whose receivers all lie outside
them is dropped. At each node those volumes leave partial (and at every node of a triangle
without them) the triangle's vertices projected from the node's box onto the
light's plane bound the light points a segment from the box through the triangle can reach
(:func:`volumes.proj_bounds`): a group whose rectangle misses them is skipped there, and only its
samples inside them go on. A group with ``HpcConfig.sample_cutoff`` such samples or fewer sends
them straight to the receivers below the node where it holds ``HpcConfig.sample_direct`` receivers
or fewer (every node where the descent stops, by default: the predicate at each receiver, a
leaf's receivers for all those samples in one call, four a vector, the samples known blocked at a
node on the way left out; ``hpc/groups cast to their receivers directly``), else down one by one,
each with its own hard shadow volume (a small triangle under a large light: a few samples per
node, each meeting a few leaves); the others take
the group's volumes from there. At a leaf the samples outside the leaf's own projection bounds are dropped, then the
receivers outside the group's volume, each sample's hard shadow volume is tested against the box
of the rest (or, with ``DIRECT_RECEIVERS`` or fewer left, skipped), and where it is partial the
predicate of ``geom.py`` decides the receivers one by one. Where a node's receivers are few
against the samples its box can reach and a receiver is estimated to keep few of them
(``HpcConfig.point_receivers``, ``HpcConfig.point_candidates``), the node goes receiver by
receiver instead: the triangle projected from the receiver itself onto the light's plane
(:func:`volumes.point_bounds`) keeps the few samples its segments can reach, a receiver left with
some is dropped if it lies outside the whole light's volumes, and the predicate decides the
samples of the rest (``hpc/point receivers``: the receivers bounded one by one); a small
triangle then costs no group or sample volumes. A triangle small against the light's spread of
its penumbra may instead cast sample by sample below nodes of ``HpcConfig.small_split`` receivers
(``HpcConfig.small_edge``, off by default: it was slower on every dense bench row). The paper's
optimisations: per-node blocked masks (one word per group) end the descent where the path to a
node already blocks every sample it carries (``hpc/early terminations``); a node passes down which
planes it is already inside; group and sample volumes are built only when a traversal first needs
them, once per unit and triangle; after each chunk a node's mask takes the AND of its children's.

Threads (:mod:`.schedule`). Every thread takes its next task from one queue: the set-up of the
next chunk while fewer than ``HpcConfig.chunks_in_flight`` are set up and not yet cast by every
unit, else the cast of one work unit on its next chunk (one launch; the unit furthest behind
first, the heaviest on its last chunk among equals). A unit takes its chunks in order on one
thread at a time, so no two threads ever write the same word and its work, counters included,
does not depend on the schedule; there is no barrier between chunks, and the receiver tree is
built (in kernels: ``trees.build_kd_forest``, ``trees.sort_keys``) on the calling thread while the
others set the first chunks up.

Bit storage. A node's mask holds the decisions made for the whole node. Per-receiver words exist
only for (leaf, group) pairs where some receiver was found blocked one by one: blocks of one word
per receiver of the leaf, allocated on demand from a pool that each work unit owns a stretch of
(by default as long as its receivers' dense words, reserved zeroed so that on the CPU the pages
no block reaches take no memory; ``storage.POOL_START_DIVISOR``).
A stretch that runs out flags its unit, which stops; once no cast is running the pool grows and
the unit casts the chunk again (the writes only set bits, so doing them twice changes nothing).
Fully lit receivers take no storage, umbrae live in node masks; ``hpc/bit storage bytes`` reports
masks, slots and the pool's words in use (one small triangle over 490k receivers at M = 1024: peak
RSS 380.2 MiB with the whole 60 MiB pool reserved, 378.4 with a quarter of it; the counters include
the work of re-cast chunks). Why this scheme: it keeps allocation inside the kernels without atomics, and in soft shadows most receivers are lit or in an umbra. The result is then
expanded into the dense ``(N, ceil(M / 32))`` words every method returns; streaming callers that
cannot hold those should cut the receivers into batches.

Where it is slow: many small triangles under a large light. A triangle's penumbra then covers
many receivers while it blocks few of their samples, and the work per triangle (the nodes in its
penumbra, and a few sample descents at each) does not shrink with the receivers; clusters share
only the upper levels of the descent (see the HPC section of docs/benchmark_history.md). The receiver-by-receiver cast
cuts the bunny's node visits a triangle 256 -> 94 (1.4x faster), but where the penumbra of a
triangle covers hundreds of receivers that it blocks for almost no sample (the blobs, the spheres:
250-1,800 receivers a triangle) each receiver costs more than the volumes' descent. There the few
samples a group has left at a small node went down with hard shadow volumes, a third of the
blobs' cycles (about 690 a sample, by a cycle-counter build); tested at every receiver directly
instead, the blobs took 1.48 -> 1.05 s and ``spheres200k:2`` 1.42 -> 1.08 s at one thread (wall,
medians of 5 alternated in one locked process), the city and the bunny unchanged.

Guarantee: exact. ``blocked_bits`` equal :func:`warpshadow.raycast.raycast` with the same samples
bit for bit: every bit set comes from the predicate or from a node strictly inside an umbra, and
every cull is strictly outside every sample's shadow, both with the margin.
"""

from __future__ import annotations

from .hpc import HpcConfig, HpcSession, hpc

__all__ = ["HpcConfig", "HpcSession", "hpc"]
