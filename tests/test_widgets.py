"""Notebook widgets: viewers update the same pythreejs/ipywidgets objects in place; static fallbacks draw what
they claim (checked against analytic shapes); bad input gives one-line poclab errors."""

import numpy as np
import pytest
import trimesh
from matplotlib.contour import ContourSet

from conftest import sphere_sdf_grid
from poclab.errors import MaskError, MeshError, PoclabError, SDFError
from poclab.geometry.grid import cell_centers
from poclab.widgets import (
    ErrorLine,
    MaskViewer,
    MeshViewer,
    PointsViewer,
    SliceViewer,
    TileGridViewer,
    TileOverlay,
    known_surface,
    linked_viewers,
    plot_sdf_slice,
    plot_tile_mask,
    show_errors,
)
from poclab.widgets.viewers.buffers import capacity_for
from poclab.widgets.plots.static import sdf_slice
from poclab.widgets.viewers.tile_grid import tile_cubes

N = 32


@pytest.fixture(scope="module")
def sphere_sdf():
    """Analytic SDF of a sphere of radius 0.5 on the cell-centred N^3 grid."""
    return sphere_sdf_grid(N, 0.5)


def test_import_is_light():
    import subprocess
    import sys

    code = "import sys, poclab.widgets; print(any(m in sys.modules for m in ('pythreejs', 'torch', 'ipywidgets')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_mesh_viewer_updates_same_buffers_in_place():
    viewer = MeshViewer(trimesh.creation.icosphere(subdivisions=2))
    geometry, mesh, renderer = viewer.buffers.geometry, viewer.mesh, viewer.renderer
    position = geometry.attributes["position"]
    before = position.array.copy()
    smaller = trimesh.creation.icosphere(subdivisions=1, radius=0.3)
    viewer.set_mesh(smaller)
    assert geometry is viewer.mesh.geometry and mesh is viewer.mesh and renderer is viewer.renderer
    assert geometry.attributes["position"] is position  # fits the capacity: same attribute, new contents
    assert not np.array_equal(position.array, before)
    np.testing.assert_allclose(position.array[: len(smaller.vertices)], smaller.vertices, atol=1e-6)
    assert position.array.dtype == np.float32 and geometry.index.array.dtype == np.uint32
    # Padded triangles are degenerate (0, 0, 0) and the real ones index the new vertices.
    index = geometry.index.array.reshape(-1, 3)
    np.testing.assert_array_equal(index[: len(smaller.faces)], smaller.faces)
    assert not index[len(smaller.faces) :].any()
    assert repr(viewer) == f"MeshViewer({len(smaller.vertices)} vertices, {len(smaller.faces)} faces)"


def test_mesh_viewer_normals_are_unit_and_outward_on_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.8)
    viewer = MeshViewer(sphere)
    v = viewer.buffers.vertex_count
    normals = viewer.buffers.geometry.attributes["normal"].array[:v]
    positions = viewer.buffers.geometry.attributes["position"].array[:v]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert np.min(np.sum(normals * positions / 0.8, axis=1)) > 0.99


def test_mesh_viewer_grows_into_a_new_geometry_on_the_same_mesh():
    viewer = MeshViewer((np.eye(3), np.array([[0, 1, 2]])))
    mesh, geometry = viewer.mesh, viewer.buffers.geometry
    big = trimesh.creation.icosphere(subdivisions=4)
    viewer.set_mesh(big)
    # The browser cannot take new attributes on a geometry it has: growth builds a new one, set on the same mesh.
    assert viewer.mesh is mesh and viewer.mesh.geometry is viewer.buffers.geometry is not geometry
    assert viewer.buffers.vertex_capacity == capacity_for(len(big.vertices)) >= len(big.vertices)
    assert viewer.buffers.vertex_count == len(big.vertices)
    np.testing.assert_allclose(mesh.geometry.attributes["position"].array[: len(big.vertices)], big.vertices, atol=1e-6)


def test_capacity_is_a_power_of_two_that_fits():
    for count in (0, 1, 64, 65, 1000, 4096, 4097):
        c = capacity_for(count)
        assert c >= max(count, 64) and c & (c - 1) == 0 and (c == 64 or c // 2 < count)


def test_bad_meshes_raise_mesh_error():
    with pytest.raises(MeshError, match="trimesh.Trimesh"):
        MeshViewer("bunny.obj")
    with pytest.raises(MeshError, match="outside"):
        MeshViewer((np.zeros((3, 3)), np.array([[0, 1, 5]])))


def test_linked_viewers_look_through_one_camera():
    a, b, c = MeshViewer(), MeshViewer(), MeshViewer()
    layout = linked_viewers(a, b, c)
    assert layout.widget.children == (a.widget, b.widget, c.widget)
    # One camera object for every renderer: linked views cannot drift apart.
    assert a.camera is b.camera is c.camera
    assert all(v.renderer.camera is a.camera and list(v.renderer.controls) == [v.controls] for v in (a, b, c))
    assert all(v.controls.controlling is a.camera for v in (a, b, c))
    # The camera is in no scene (an object has one parent), so each scene carries its own lights.
    assert all(a.camera not in v.scene.children for v in (a, b, c))
    pairs = {(link.source[0], link.source[1], link.target[0], link.target[1]) for link in a.camera_links}
    assert pairs == {(a.controls, "target", b.controls, "target"), (a.controls, "target", c.controls, "target")}


def test_linked_viewers_need_one_size():
    with pytest.raises(ValueError, match="one size"):
        MeshViewer(width=300, height=300).link_camera(MeshViewer(width=200, height=300))


def test_linking_closes_the_replaced_models_and_links_each_viewer_once():
    a, b, c = MeshViewer(), MeshViewer(), MeshViewer()
    replaced = (b.renderer, b.controls, b.camera)
    a.link_camera(b)
    assert all(widget.comm is None for widget in replaced)  # closed: no browser-side model left behind
    assert a.camera.comm is not None and b.renderer.comm is not None
    for source, target in ((a, b), (c, b), (b, c), (a, a)):  # b twice, b's camera is a's, a with itself
        with pytest.raises(ValueError, match="already linked"):
            source.link_camera(target)
    a.link_camera(c)  # a third viewer still joins
    assert c.camera is a.camera


def test_directional_lights_carry_their_target_and_shadow():
    # Left "uninitialized", these two make the browser log "Error setting state: t.on is not a function".
    import pythreejs as three

    lights = [light for light in MeshViewer().scene.children if isinstance(light, three.DirectionalLight)]
    assert len(lights) == 2
    assert all(isinstance(light.target, three.Object3D) and isinstance(light.shadow, three.LightShadow) for light in lights)


def test_slice_orientation_puts_plane_axes_on_the_page():
    grid = np.arange(N**3, dtype=float).reshape(N, N, N)
    # Across z: rows follow y (vertical), columns follow x (horizontal).
    np.testing.assert_array_equal(sdf_slice(grid, 2, 5), grid[:, :, 5].T)
    # Across x: horizontal z, vertical y, so +y is still up.
    np.testing.assert_array_equal(sdf_slice(grid, 0, 7), grid[7, :, :])
    np.testing.assert_array_equal(sdf_slice(grid, 1, 3), grid[:, 3, :].T)


def test_static_slice_draws_the_zero_contour_of_a_sphere(sphere_sdf):
    fig = plot_sdf_slice(sphere_sdf, axis=2, index=N // 2)
    ax = fig.axes[0]
    contours = [c for c in ax.collections if isinstance(c, ContourSet)]
    assert len(contours) == 1 and list(contours[0].levels) == [0.0]
    points = np.concatenate(contours[0].allsegs[0])
    z = cell_centers(N)[N // 2]
    # The zero level of the slice is the circle of radius sqrt(0.5^2 - z^2), to within the linear interpolation.
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), np.sqrt(0.25 - z * z), atol=0.01)
    # Diverging map centred on 0: inside is red-ish, outside blue-ish.
    image = ax.images[0]
    inside, outside = image.cmap(image.norm(-0.4)), image.cmap(image.norm(0.4))
    assert inside[0] > inside[2] and outside[2] > outside[0]


def test_static_slice_has_no_contour_when_level_misses(sphere_sdf):
    fig = plot_sdf_slice(sphere_sdf, axis=1, index=0, level=-0.45)  # the sphere does not reach the border slice
    assert not [c for c in fig.axes[0].collections if isinstance(c, ContourSet)]


def test_slice_viewer_updates_one_image_in_place(sphere_sdf):
    viewer = SliceViewer(sphere_sdf, level_slider=True, tiles_per_axis=4)
    image, first = viewer.image, bytes(viewer.image.value)
    assert first.startswith(b"\x89PNG")
    viewer.index_slider.value = 2
    assert viewer.image is image and bytes(image.value) != first
    after_index = bytes(image.value)
    viewer.axis_buttons.value = 0
    viewer.index_slider.value = 15
    viewer.level_slider.value = 0.2
    assert viewer.widget.children[-1] is image and bytes(image.value) != after_index
    assert repr(viewer) == "SliceViewer(32^3 grid, axis x, index 15)"
    contour = [c for c in viewer.figure().axes[0].collections if isinstance(c, ContourSet)][0]
    assert list(contour.levels) == [pytest.approx(0.2)]


def test_slice_viewer_rejects_bad_grids(sphere_sdf):
    with pytest.raises(SDFError, match="N, N, N"):
        SliceViewer(np.zeros((4, 4)))
    with pytest.raises(SDFError, match="NaN"):
        SliceViewer(np.full((4, 4, 4), np.nan))
    with pytest.raises(SDFError, match="outside"):
        plot_sdf_slice(sphere_sdf, axis=2, index=N)


def test_tile_cubes_sit_inside_their_tiles():
    cubes = tile_cubes(np.array([0, 63]), 4)
    assert len(cubes.faces) == 24
    lo, hi = cubes.vertices.min(axis=0), cubes.vertices.max(axis=0)
    np.testing.assert_allclose(lo, -1 + 0.5 * (1 - 0.86) / 2)
    np.testing.assert_allclose(hi, 1 - 0.5 * (1 - 0.86) / 2)


def test_tile_grid_viewer_recolours_in_place():
    mask = np.zeros(64, dtype=int)
    viewer = TileGridViewer(mask)
    known_position = viewer.known.geometry.attributes["position"]
    masked_position = viewer.masked.geometry.attributes["position"]
    assert viewer.known.face_count == 64 * 12 and viewer.masked.face_count == 0
    mask[:40] = 1
    viewer.set_mask(mask)
    assert viewer.known.geometry.attributes["position"] is known_position
    assert viewer.masked.geometry.attributes["position"] is masked_position
    assert viewer.known.face_count == 24 * 12 and viewer.masked.face_count == 40 * 12
    assert repr(viewer) == "TileGridViewer(24 of 64 tiles known)"
    with pytest.raises(MaskError, match="T\\^3"):
        viewer.set_mask(np.zeros(10))


def test_tile_overlay_moves_highlight_by_position():
    overlay = TileOverlay(4, (0, 0, 0))
    box = overlay.highlight
    overlay.select((3, 1, 2))
    assert overlay.highlight is box and box.position == pytest.approx((0.75, -0.25, 0.25))
    overlay.select(None)
    assert not box.visible
    with pytest.raises(MaskError, match="outside"):
        overlay.select((4, 0, 0))


def test_known_surface_keeps_faces_of_known_tiles_only():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.7)
    mask = np.ones(64, dtype=int)
    t = np.arange(64)
    mask[(t // 4) % 4 < 2] = 0  # bottom half (low y) known
    partial = known_surface(sphere, mask)
    assert partial.vertices[:, 1].max() < 0.7 / 3  # faces with centroid y < 0, within one face size
    assert 0.4 < len(partial.faces) / len(sphere.faces) < 0.6
    assert len(known_surface(sphere, np.ones(64)).faces) == 0


def test_mask_viewer_and_static_mask_figure():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    mask = np.zeros(64, dtype=int)
    viewer = MaskViewer(sphere, mask)
    geometry = viewer.partial.buffers.geometry
    mask[32:] = 1
    viewer.set_mask(mask)
    assert viewer.partial.buffers.geometry is geometry
    assert viewer.partial.buffers.face_count < len(sphere.faces)
    fig = plot_tile_mask(mask, known_surface(sphere, mask))
    assert len(fig.axes) == 2 and fig.axes[0].get_title() == "32 of 64 tiles given"


def test_points_viewer_colours_by_sign():
    points = np.array([[0.0, 0, 0], [0.5, 0, 0], [0.0, 0.5, 0]])
    viewer = PointsViewer(points, np.array([-1.0, 0.0, 1.0]))
    colors = viewer.geometry.attributes["color"].array
    assert colors[0, 0] > colors[0, 2]  # inside: red
    assert colors[2, 2] > colors[2, 0]  # outside: blue
    assert np.all(colors[1] > 0.9)  # surface: near white
    position = viewer.geometry.attributes["position"]
    viewer.set_points(points[::-1], np.array([1.0, 0.0, -1.0]))
    assert viewer.geometry.attributes["position"] is position
    # drawn around the centre of the points' bounding box, (0.25, 0.25, 0), where the camera looks
    np.testing.assert_allclose(position.array[:3], points[::-1] - np.array([0.25, 0.25, 0.0]))
    np.testing.assert_allclose(viewer.controls.target, (0.0, 0.0, 0.0))
    far = points + np.array([0.5, -0.5, 0.5])  # another tile's samples fill the view the same way
    viewer.set_points(far, np.zeros(3))
    np.testing.assert_allclose(position.array[:3], points - np.array([0.25, 0.25, 0.0]), atol=1e-6)
    with pytest.raises(SDFError, match="one value per point"):
        viewer.set_points(points, np.zeros(2))


def test_show_errors_displays_one_line_and_swallows_only_poclab_errors(capsys):
    with show_errors():
        raise MeshError("mesh file 'x.obj' not found; check the path")
    assert capsys.readouterr().out.strip() == "poclab: error: mesh file 'x.obj' not found; check the path"
    with pytest.raises(KeyError):
        with show_errors():
            raise KeyError("a genuine bug")
    assert "<pre" in ErrorLine("a < b")._repr_mimebundle_()["text/html"]
    assert issubclass(MeshError, PoclabError)


def test_a_camera_with_a_target_starts_turned_towards_it():
    # three.js turns a camera to its orbit target only on the first drag; until then it looks down -z
    from scipy.spatial.transform import Rotation

    from poclab.widgets.viewers.mesh_viewer import look_at_quaternion, make_camera

    for eye, target in (((2.0, 1.5, 3.0), (0.5, 0.25, 0.5)), ((-1.0, 2.0, -3.0), (0.2, -0.1, 0.4))):
        rotation = Rotation.from_quat(look_at_quaternion(eye, target))  # (x, y, z, w), as pythreejs stores it
        view = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
        np.testing.assert_allclose(rotation.apply([0.0, 0.0, -1.0]), view, atol=1e-12)
        assert abs(rotation.apply([1.0, 0.0, 0.0])[1]) < 1e-12  # no roll: the camera's x axis stays level
    camera = make_camera(1.0, position=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(camera.quaternion, (0.0, 0.0, 0.0, 1.0), atol=1e-12)
    # the Euler form (three.js's intrinsic XYZ order) is the same rotation
    from scipy.spatial.transform import Rotation as R

    camera = make_camera(1.0, position=(2.0, 1.5, 3.0), target=(0.5, 0.25, 0.5))
    *angles, order = camera.rotation
    np.testing.assert_allclose(R.from_euler("XYZ", angles).as_quat(), camera.quaternion, atol=1e-9)
