"""Real pixels from MeshRenderer on a headless EGL context (Mesa llvmpipe here)."""

import cv2
import numpy as np
import pytest

from tests.viewer.meshes import face_mesh, open_jaw
from viewer.hud import heat_colors
from viewer.render import BACKGROUND_RGB, MeshRenderer, OrbitView, project_to_pixels, vertex_normals

W, H = 240, 200


@pytest.fixture(scope="module")
def mesh():
    return face_mesh()


@pytest.fixture(scope="module")
def renderer(mesh):
    rest, triangles = mesh
    with MeshRenderer(triangles, W, H, samples=0) as r:  # no MSAA: pixel-exact coverage rules
        r.fit(rest)
        yield r


def foreground(picture: np.ndarray) -> np.ndarray:
    background = np.round(np.asarray(BACKGROUND_RGB) * 255).astype(np.int16)
    return np.abs(picture.astype(np.int16) - background).max(axis=2) > 6


def interior(picture: np.ndarray) -> np.ndarray:
    """Foreground minus a 2-pixel rim, where antialiasing mixes in the background."""
    return cv2.erode(foreground(picture).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


def projected_silhouette(vertices, triangles, view) -> np.ndarray:
    px = project_to_pixels(vertices, view, W, H)
    mask = np.zeros((H, W), np.uint8)
    # Pixel centres sit at +0.5; fillPoly's integer grid is the pixel corner, so shift by half a pixel.
    polys = np.round((px[triangles] - 0.5) * 16).astype(np.int32)
    cv2.fillPoly(mask, list(polys), 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def assert_same_silhouette(drawn: np.ndarray, expected: np.ndarray) -> None:
    """Equal up to one pixel along the outline (rasterisation rules and antialiasing differ there)."""
    kernel = np.ones((3, 3), np.uint8)
    extra = drawn & ~cv2.dilate(expected.astype(np.uint8), kernel).astype(bool)
    missing = cv2.erode(expected.astype(np.uint8), kernel).astype(bool) & ~drawn
    assert extra.sum() <= 0.002 * expected.sum(), f"{extra.sum()} drawn pixels outside the projection"
    assert missing.sum() <= 0.002 * expected.sum(), f"{missing.sum()} projected pixels not drawn"
    iou = (drawn & expected).sum() / (drawn | expected).sum()
    assert iou > 0.93, f"silhouette IoU {iou:.3f}"


@pytest.mark.parametrize("yaw_deg, pitch_deg, zoom", [(0, 0, 1.0), (35, 15, 1.3), (-60, -20, 0.8)])
def test_silhouette_matches_projected_vertices(renderer, mesh, yaw_deg, pitch_deg, zoom):
    rest, triangles = mesh
    view = renderer.default_view.orbited(yaw_deg, pitch_deg).zoomed(zoom)
    picture = renderer.render(rest, view=view)
    assert picture.shape == (H, W, 3) and picture.dtype == np.uint8
    drawn = foreground(picture)
    assert_same_silhouette(drawn, projected_silhouette(rest, triangles, view))
    # Every vertex projects onto drawn pixels (row 0 at the top: a vertical flip would fail here).
    px = np.floor(project_to_pixels(rest, view, W, H)).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    assert inside.all()
    dilated = cv2.dilate(drawn.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert dilated[px[:, 1], px[:, 0]].mean() > 0.995


def test_fitted_view_frames_the_whole_mesh_with_a_margin(renderer, mesh):
    rest, _ = mesh
    px = project_to_pixels(rest, renderer.default_view, W, H)
    assert px[:, 0].min() > 2 and px[:, 0].max() < W - 2 and px[:, 1].min() > 2 and px[:, 1].max() < H - 2
    assert px[:, 1].max() - px[:, 1].min() > 0.6 * H  # and fills a good part of the picture


def test_jaw_open_and_closed_give_different_pictures_where_the_jaw_is(renderer, mesh):
    rest, triangles = mesh
    closed = renderer.render(rest)
    opened_vertices = open_jaw(rest, 25.0)
    opened = renderer.render(opened_vertices)
    changed = np.abs(closed.astype(int) - opened.astype(int)).max(axis=2) > 20
    assert changed.sum() > 500
    hinge_row = project_to_pixels(np.array([[0.0, -1.0, 6.0]]), renderer.default_view, W, H)[0, 1]
    rows = np.nonzero(changed)[0]
    assert np.mean(rows > hinge_row - 3) > 0.95, "changes must lie below the jaw hinge"
    # The opened mesh's silhouette follows its own projection, so the per-frame upload is really used.
    assert_same_silhouette(foreground(opened), projected_silhouette(opened_vertices, triangles, renderer.default_view))


def test_antialiased_silhouette_matches_too(mesh):
    rest, triangles = mesh
    with MeshRenderer(triangles, W, H, samples=4) as r:
        view = r.fit(rest).orbited(20, 10)
        assert r.samples in (0, 4)
        assert_same_silhouette(foreground(r.render(rest, view=view)), projected_silhouette(rest, triangles, view))


def test_per_frame_normals_change_the_shading(renderer, mesh):
    rest, _ = mesh
    flat = rest.copy()
    flat[:, 2] = 0.0  # a flat sheet facing the camera is lit evenly; the dome is not
    dome_pic, flat_pic = renderer.render(rest), renderer.render(flat)
    dome_std = dome_pic[interior(dome_pic)].astype(float).mean(axis=1).std()
    flat_std = flat_pic[interior(flat_pic)].astype(float).mean(axis=1).std()
    assert flat_std < 2.0 and dome_std > 10.0


def test_vertex_normals_point_outwards_and_are_unit(mesh):
    rest, triangles = mesh
    normals = vertex_normals(rest, triangles)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    centre = np.array([0.0, 0.0, -3.0])
    assert (np.sum(normals * (rest - centre), axis=1) > 0).mean() > 0.98


def test_vertex_colours_wireframe_and_overlay_show_up(renderer, mesh):
    rest, _ = mesh
    plain = renderer.render(rest)
    fg = foreground(plain)
    red = renderer.render(rest, colors=heat_colors(np.full(len(rest), 10.0), 3.0))
    assert red[fg][:, 0].mean() > 2 * red[fg][:, 2].mean()  # turbo's top end is red
    wire = renderer.render(rest, wireframe=True)
    assert wire[fg].mean() < plain[fg].mean() - 5  # dark lines over the skin
    overlay = renderer.render(rest, overlay=rest + np.float32([0, 0, 0.3]))
    assert overlay[fg][:, 1].mean() > plain[fg][:, 1].mean() + 5  # green tint


def test_bad_inputs_are_refused_with_what_was_expected(renderer):
    with pytest.raises(ValueError, match=r"expected \(1280, 3\) vertices"):
        renderer.render(np.zeros((10, 3), np.float32))
    with pytest.raises(ValueError, match="per-vertex RGB"):
        renderer.render(np.zeros((1280, 3), np.float32), colors=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="triangles"):
        MeshRenderer(np.zeros((0, 3), int), 10, 10)


def test_orbit_view_stays_valid_at_the_poles():
    view = OrbitView.fit(np.array([[0, 0, 0], [1, 1, 1]], np.float32)).orbited(0, 200)
    assert view.pitch_deg == 89.0
    assert np.isfinite(view.view_matrix()).all()


def test_synthetic_face_jaw_open_changes_the_mouth_region_only():
    from trainer.synth.face import FaceModel

    face = FaceModel(seed=0)
    weights = np.zeros(len(face.control_names), np.float32)
    closed = face.evaluate(weights)
    weights[face.control_names.index("jaw_open")] = 1.0
    opened = face.evaluate(weights)
    mouth = face.template.regions["mouth"]
    with MeshRenderer(face.template.triangles, W, H, samples=0) as r:
        view = r.fit(face.template.vertices)
        a, b = r.render(closed), r.render(opened)
        drawn = foreground(b)
        expected = projected_silhouette(opened, face.template.triangles.astype(np.int64), view)
    changed = np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 25
    assert changed.sum() > 150
    rows, cols = np.nonzero(changed)
    mouth_px = project_to_pixels(closed[mouth], view, W, H)
    top = mouth_px[:, 1].min() - 4
    assert np.mean(rows >= top) > 0.95, "a jaw opening changes nothing above the mouth"
    assert_same_silhouette(drawn, expected)


def test_two_standalone_renderers_interleave_without_disturbing_each_other(renderer, mesh):
    rest, _ = mesh
    first = renderer.render(rest)
    from trainer.synth.face import FaceModel

    face = FaceModel(seed=0)
    with MeshRenderer(face.template.triangles, 64, 48, samples=0) as other:
        other_picture = other.render(face.template.vertices)
        again = renderer.render(rest)
        assert foreground(other_picture).mean() > 0.1
    after = renderer.render(rest)  # the other context is gone now
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, after)
