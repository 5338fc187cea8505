"""USD point caches: the solved face as one UsdGeomMesh with time-sampled points, which Unreal, Houdini,
Maya, Blender and Omniverse import as an animated geometry cache (needs usd-core, the `usd` extra).

Layout: default prim `/Face` (a Mesh: triangles, rest points as the default value, one `points` and
`extent` sample per frame at time codes start_frame + i), stage timeCodesPerSecond = the footage's fps,
metersPerUnit 0.01 (positions stay in cm, as everywhere in facecap), upAxis Y, and the model id and
topology hash in the layer's customLayerData. When the model has a rig, the same file also holds the face as
UsdSkel blend shapes: `/FaceRig` (a SkelRoot) with `/FaceRig/Face` (the rest mesh, bound to the skeleton,
one UsdSkelBlendShape child per target: its offsets in cm), `/FaceRig/Skeleton` (no joints) and
`/FaceRig/Skeleton/Animation` (a SkelAnimation whose `blendShapeWeights` has one time sample per frame
at the same time codes); the skeleton's animationSource points at it. The file is written as
`<stem>.partial.usdc` (USD picks the format from the extension, so the usual `.partial` suffix cannot be
used) and renamed when complete; must never leave a final-named file that is incomplete.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.atomic import commit, fsync_file, partial_path
from formats.mesh import Mesh
from formats.pointcache import PointCacheError

PRIM_PATH = "/Face"
RIG_ROOT = "/FaceRig"
METERS_PER_UNIT = 0.01  # facecap positions are centimetres
# USD's crate writer keeps every sample of a layer in memory until it is saved: above this, refuse and
# point at the streaming formats instead of swapping a farm node to death on an hours-long input.
MAX_IN_MEMORY_BYTES = 4 << 30


class UsdUnavailable(PointCacheError):
    """usd-core is not installed."""


@dataclass(frozen=True)
class BlendShapes:
    """A rig's targets and their weights per frame, for write_usd."""

    names: list[str]
    deltas: np.ndarray  # (N, V, 3) float32 cm
    weights: np.ndarray  # (T, N) float32, one row per frame of the cache


def _pxr():
    try:
        from pxr import Usd, UsdGeom, Vt
    except ImportError:
        raise UsdUnavailable(
            "USD output needs usd-core: pip install 'facecap[usd]' (or choose pc2, npy, obj)"
        ) from None
    return Usd, UsdGeom, Vt


def require_usd(frame_count: int, vertex_count: int, what: str) -> None:
    """Fail before any work is done when a USD cache of this size cannot be written here."""
    _pxr()
    needed = frame_count * vertex_count * 12
    if needed > MAX_IN_MEMORY_BYTES:
        raise PointCacheError(
            f"{what}: a USD cache of {frame_count} frames x {vertex_count} vertices needs "
            f"{needed / 2**30:.1f} GiB of memory while it is written (limit "
            f"{MAX_IN_MEMORY_BYTES / 2**30:.0f} GiB); use pc2 or npy, or split the footage"
        )


def usd_partial_path(path) -> Path:
    """`face.usdc` -> `face.partial.usdc`: USD chooses the file format from the extension."""
    return partial_path(path, keep_suffix=True)


def write_usd(
    path,
    vertices,
    mesh: Mesh,
    fps: float,
    start_frame: int = 0,
    metadata: dict[str, str] | None = None,
    blend_shapes: BlendShapes | None = None,
) -> None:
    """Write (T, V, 3) cm positions (an array or memory map, read a frame at a time) as a USD mesh cache."""
    Usd, UsdGeom, Vt = _pxr()
    path = Path(path)
    if path.suffix not in (".usd", ".usdc", ".usda"):
        raise PointCacheError(f"{path}: a USD cache must be named .usd, .usdc or .usda")
    frame_count, vertex_count = len(vertices), len(mesh.vertices)
    if np.shape(vertices)[1:] != (vertex_count, 3):
        raise PointCacheError(
            f"{path}: vertices must be (T, {vertex_count}, 3) for this mesh, got {np.shape(vertices)}"
        )
    if not fps > 0:
        raise PointCacheError(f"{path}: fps must be > 0, got {fps}")
    require_usd(frame_count, vertex_count, str(path))
    if blend_shapes is not None and (
        np.shape(blend_shapes.weights) != (frame_count, len(blend_shapes.names))
        or np.shape(blend_shapes.deltas) != (len(blend_shapes.names), vertex_count, 3)
    ):
        raise PointCacheError(
            f"{path}: blend shapes need weights ({frame_count}, N) and deltas (N, {vertex_count}, 3), got "
            f"{np.shape(blend_shapes.weights)} and {np.shape(blend_shapes.deltas)}"
        )
    tmp = usd_partial_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()  # left by a crash: nothing in it can be trusted
    stage = Usd.Stage.CreateNew(str(tmp))
    try:
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, METERS_PER_UNIT)
        stage.SetTimeCodesPerSecond(float(fps))
        stage.SetFramesPerSecond(float(fps))
        stage.SetStartTimeCode(start_frame)
        stage.SetEndTimeCode(start_frame + max(frame_count - 1, 0))
        face = UsdGeom.Mesh.Define(stage, PRIM_PATH)
        stage.SetDefaultPrim(face.GetPrim())
        triangles = np.asarray(mesh.triangles, np.int32)
        face.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(triangles), 3, np.int32)))
        face.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(triangles.ravel())))
        face.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # a tracked cage, not a subdivision surface
        rest = np.ascontiguousarray(mesh.vertices, np.float32)
        points = face.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(rest))
        extent = face.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([rest.min(0), rest.max(0)])))
        for i in range(frame_count):
            frame = np.ascontiguousarray(vertices[i], np.float32)
            if not np.isfinite(frame).all():
                raise PointCacheError(f"{path}: frame {i} has non-finite positions")
            time = Usd.TimeCode(start_frame + i)
            points.Set(Vt.Vec3fArray.FromNumpy(frame), time)
            extent.Set(Vt.Vec3fArray.FromNumpy(np.stack([frame.min(0), frame.max(0)])), time)
        if blend_shapes is not None:
            _define_blend_shapes(stage, mesh, blend_shapes, start_frame)
        layer = stage.GetRootLayer()
        layer.customLayerData = {"facecap": {str(k): str(v) for k, v in (metadata or {}).items()}}
        if not layer.Save():
            raise PointCacheError(f"{tmp}: USD could not save the layer")
        del stage, layer
        fsync_file(tmp)  # USD does not fsync; the rename must not outlive the data
        commit(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _define_blend_shapes(stage, mesh: Mesh, shapes: BlendShapes, start_frame: int) -> None:
    from pxr import Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt

    UsdSkel.Root.Define(stage, RIG_ROOT)
    face = UsdGeom.Mesh.Define(stage, f"{RIG_ROOT}/Face")
    triangles = np.asarray(mesh.triangles, np.int32)
    face.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(triangles), 3, np.int32)))
    face.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(triangles.ravel())))
    face.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    rest = np.ascontiguousarray(mesh.vertices, np.float32)
    face.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(rest))
    skeleton = UsdSkel.Skeleton.Define(stage, f"{RIG_ROOT}/Skeleton")
    skeleton.CreateJointsAttr(Vt.TokenArray([]))
    animation = UsdSkel.Animation.Define(stage, f"{RIG_ROOT}/Skeleton/Animation")
    names = Vt.TokenArray(list(shapes.names))
    animation.CreateBlendShapesAttr(names)
    UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([animation.GetPath()])
    binding = UsdSkel.BindingAPI.Apply(face.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skeleton.GetPath()])
    binding.CreateBlendShapesAttr(names)
    targets, used = [], set()
    for name, delta in zip(shapes.names, shapes.deltas, strict=True):
        prim_name = Tf.MakeValidIdentifier(name)
        while prim_name in used:  # two names that differ only in characters USD paths cannot hold
            prim_name += "_"
        used.add(prim_name)
        shape = UsdSkel.BlendShape.Define(stage, face.GetPath().AppendChild(prim_name))
        shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(delta, np.float32)))
        targets.append(Sdf.Path(shape.GetPath()))
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    weights = animation.CreateBlendShapeWeightsAttr()
    for i, row in enumerate(np.asarray(shapes.weights, np.float32)):
        weights.Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(row)), Usd.TimeCode(start_frame + i))


def read_usd_blend_shapes(path) -> tuple[list[str], np.ndarray, np.ndarray, float]:
    """(names, offsets (N, V, 3), weights (T, N) in time order, time codes per second) of write_usd's rig."""
    Usd, _, _ = _pxr()
    from pxr import UsdSkel

    stage = Usd.Stage.Open(str(path))
    face = stage.GetPrimAtPath(f"{RIG_ROOT}/Face") if stage else None
    if not face:
        raise PointCacheError(f"{path}: no blend-shape face at {RIG_ROOT}/Face")
    binding = UsdSkel.BindingAPI(face)
    names = list(binding.GetBlendShapesAttr().Get())
    offsets = np.stack(
        [np.asarray(UsdSkel.BlendShape(stage.GetPrimAtPath(t)).GetOffsetsAttr().Get(), np.float32)
         for t in binding.GetBlendShapeTargetsRel().GetTargets()]
    )  # fmt: skip
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(binding.GetSkeletonRel().GetTargets()[0]))
    source = UsdSkel.BindingAPI(skeleton.GetPrim()).GetAnimationSourceRel().GetTargets()[0]
    animation = UsdSkel.Animation(stage.GetPrimAtPath(source))
    if list(animation.GetBlendShapesAttr().Get()) != names:
        raise PointCacheError(f"{path}: the animation's blendShapes differ from the face's")
    attr = animation.GetBlendShapeWeightsAttr()
    weights = np.stack([np.asarray(attr.Get(t), np.float32) for t in attr.GetTimeSamples()])
    return names, offsets, weights, float(stage.GetTimeCodesPerSecond())


def read_usd(path) -> tuple[np.ndarray, float]:
    """(points (T, V, 3) float32 cm in time order, time codes per second) of a cache write_usd made."""
    stage, points_attr = _open_points(path)
    samples = [np.asarray(points_attr.Get(t), np.float32) for t in points_attr.GetTimeSamples()]
    points = np.stack(samples) if samples else np.zeros((0, len(points_attr.Get() or []), 3), np.float32)
    return points, float(stage.GetTimeCodesPerSecond())


def usd_sample_count(path) -> int:
    """How many frames a USD cache holds (its points' time samples), without reading them."""
    stage, points_attr = _open_points(path)  # the stage must outlive the attribute
    return points_attr.GetNumTimeSamples()


def _open_points(path):
    Usd, UsdGeom, _ = _pxr()
    try:
        stage = Usd.Stage.Open(str(path))
    except RuntimeError as error:  # pxr.Tf.ErrorException: a truncated or foreign file
        raise PointCacheError(f"{path}: not a readable USD file ({str(error).strip().splitlines()[-1]})") from None
    if stage is None:
        raise PointCacheError(f"{path}: not a readable USD file")
    face = UsdGeom.Mesh(stage.GetPrimAtPath(PRIM_PATH))
    if not face:
        raise PointCacheError(f"{path}: no mesh at {PRIM_PATH}")
    return stage, face.GetPointsAttr()
